//! The actor side: the inference-only [`Policy`] the learner's weights run in (plain slices,
//! no allocation per decision) and its action selection, pessimistic exploration among
//! them (Eq. pessimistic exploration). With `blob.rs` this is what the actor links; it knows
//! the method only through [`crate::sac::Algorithm::selection`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Error;
use crate::blob::{FlatHeader, PolicyWeights};
use crate::config::{AgentConfig, ExploreScore};
use crate::nn::{HiddenCopy, MlpWeights, Precision, Scratch, normal_fill};
use crate::ops;

/// Exploration (training episodes) or the deterministic evaluation policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Explore,
    Eval,
}

/// One decision: the continuous action and the discrete (gripper) action.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: Vec<f32>,
    pub gripper: Option<u32>,
}

/// How an exploring policy picks among samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    /// GAINS: best of N candidates by the lower-tail score (once the critics have been
    /// updated, unless `pessimistic_untrained`: see `Policy::act_normalized`).
    Pessimistic,
    /// IBRL: the RL sample or the BC action, whichever has the higher Q_min.
    Ibrl,
    /// One sample of pi.
    Single,
}

/// Inference-only policy with preallocated buffers: no allocation per decision.
#[derive(Debug)]
pub struct Policy {
    w: PolicyWeights,
    obs_dim: usize,
    act_dim: usize,
    candidates: usize,
    atoms: usize,
    lower: usize,
    /// `ExploreScore::Pooled`: the lower-tail count among the M*K atoms, and each
    /// candidate's atoms of all critics side by side ([n][M*K]).
    pooled: Option<(usize, Vec<f32>)>,
    selection: Selection,
    /// Pessimistic selection waits for the first update (weights version > 0).
    sample_untrained: bool,
    pub(crate) rng: ChaCha8Rng,
    scratch: Scratch,
    head: Vec<f32>,
    eps: Vec<f32>,
    /// The actor's standard deviations of one decision.
    sigma: Vec<f32>,
    x: Vec<f32>,
    z: Vec<Vec<f32>>,
    score: Vec<f32>,
    grip_q: Vec<f32>,
    grip_epsilon: f32,
    grip_hold: u32,
    obs_shift: Vec<f32>,
    obs_scale: Vec<f32>,
    nobs: Vec<f32>,
    /// The random discrete action being held while exploring, and for how many more steps.
    held_grip: Option<(u32, u32)>,
    grip_margin: f32,
    /// The discrete action of the previous decision in this episode.
    last_grip: Option<u32>,
    /// The hidden layers' copies for exploration (`explore_precision`).
    critics_hidden: Vec<HiddenCopy>,
    actor_hidden: HiddenCopy,
    grip_hidden: HiddenCopy,
    precision: Precision,
    /// Atoms transposed for [`lower_tail_min`].
    lanes: Vec<[f32; 16]>,
}

impl Policy {
    pub fn new(cfg: &AgentConfig, w: PolicyWeights, seed: u64) -> Result<Self, Error> {
        let (o, a) = (cfg.obs_dim, cfg.act_dim);
        if w.actor.dims.inp != o || w.actor.dims.out != 2 * a {
            return Err(Error::Config(format!(
                "policy weights are for obs {} / act {}, config says {o} / {a}",
                w.actor.dims.inp,
                w.actor.dims.out / 2
            )));
        }
        // Every network the decisions run must fit the buffers sized from `cfg` below.
        let fits = |n: &MlpWeights, inp: usize, out: usize, what: &str| {
            if n.dims.inp == inp && n.dims.out == out {
                Ok(())
            } else {
                Err(Error::Config(format!(
                    "policy weights: {what} maps {} -> {}, the config needs {inp} -> {out}",
                    n.dims.inp, n.dims.out
                )))
            }
        };
        for c in &w.critics {
            fits(c, o + a, cfg.atoms(), "a critic")?;
        }
        match (&w.grip, cfg.gripper_actions) {
            (Some(g), n) => fits(g, o, n, "the discrete critic")?,
            (None, 0) => {}
            (None, _) => return Err(Error::Config("policy weights: no discrete critic".into())),
        }
        if let Some(b) = &w.bc {
            fits(b, o, a, "the BC policy")?;
        }
        let selection = cfg.method.algorithm().selection(cfg);
        if selection != Selection::Single && w.critics.is_empty() {
            return Err(Error::Config(
                "policy weights: no critic to score with".into(),
            ));
        }
        if selection == Selection::Ibrl && w.bc.is_none() {
            return Err(Error::Config(
                "policy weights: IBRL without its BC policy".into(),
            ));
        }
        let n = match selection {
            Selection::Pessimistic => cfg.candidates,
            Selection::Ibrl => 2,
            Selection::Single => 1,
        };
        let m = w.critics.len();
        let mut p = Self {
            obs_dim: o,
            act_dim: a,
            candidates: n,
            atoms: cfg.atoms(),
            lower: cfg.lower_tail_atoms(),
            pooled: (cfg.explore_score == ExploreScore::Pooled).then(|| {
                (
                    cfg.pooled_lower_tail_atoms(),
                    vec![0.0; n * m * cfg.atoms()],
                )
            }),
            selection,
            sample_untrained: !cfg.pessimistic_untrained,
            rng: ChaCha8Rng::seed_from_u64(seed),
            scratch: Scratch::default(),
            head: vec![0.0; 2 * a],
            eps: vec![0.0; n * a],
            sigma: vec![0.0; a],
            x: vec![0.0; n * (o + a)],
            z: vec![vec![0.0; n * cfg.atoms()]; m],
            score: vec![0.0; n],
            grip_q: vec![0.0; cfg.gripper_actions],
            grip_epsilon: cfg.gripper_epsilon,
            grip_hold: cfg.gripper_explore_hold,
            obs_shift: cfg.obs_shift.clone(),
            obs_scale: cfg.obs_scale.clone(),
            nobs: vec![0.0; o],
            held_grip: None,
            grip_margin: cfg.gripper_margin,
            last_grip: None,
            critics_hidden: vec![HiddenCopy::F32; m],
            lanes: vec![[0.0; 16]; m.max(1) * cfg.atoms()],
            actor_hidden: HiddenCopy::F32,
            grip_hidden: HiddenCopy::F32,
            precision: cfg.explore_precision(),
            w,
        };
        p.repack();
        Ok(p)
    }

    /// Precision of the critics' hidden layers: they score candidates only under
    /// pessimistic exploration.
    fn critics_precision(&self) -> Precision {
        if self.selection == Selection::Pessimistic {
            self.precision
        } else {
            Precision::F32
        }
    }

    /// Rebuilds the reduced-precision copies of the hidden layers after the weights changed.
    fn repack(&mut self) {
        let critics = self.critics_precision();
        for (c, h) in self.w.critics.iter().zip(&mut self.critics_hidden) {
            c.hidden_copy(critics, h);
        }
        self.repack_actor_and_grip();
    }

    /// The actor's and the gripper critic's copies (the deterministic policy also runs
    /// their f32 weights, so those are always kept).
    fn repack_actor_and_grip(&mut self) {
        let p = self.precision;
        self.w.actor.hidden_copy(p, &mut self.actor_hidden);
        match &self.w.grip {
            Some(g) => g.hidden_copy(p, &mut self.grip_hidden),
            None => self.grip_hidden = HiddenCopy::F32,
        }
    }

    pub fn version(&self) -> u64 {
        self.w.version
    }

    /// Whether `v` is a blob [`Policy::load_flat`] takes (header and length; nothing is
    /// copied): its version, or why not.
    pub fn check_flat(&self, v: &[f32]) -> Result<u64, Error> {
        let bad = |m: &str| Error::Input(format!("policy weights: {m}"));
        let hdr = FlatHeader::parse(v)?;
        let w = &self.w;
        if hdr.critics != w.critics.len()
            || hdr.has_grip != w.grip.is_some()
            || hdr.has_bc != w.bc.is_some()
        {
            return Err(bad("other networks than this policy's"));
        }
        let nets = std::iter::once(&w.actor)
            .chain(&w.critics)
            .chain(&w.grip)
            .chain(&w.bc);
        if v.len() != FlatHeader::LEN + nets.map(|n| n.theta.len()).sum::<usize>() {
            return Err(bad("length does not match this policy's shapes"));
        }
        Ok(hdr.version)
    }

    /// Takes newer weights of the same shapes, keeping the RNG and any held exploratory
    /// discrete action (an actor swapping weights mid-episode).
    /// Copies a blob in [`PolicyWeights::to_flat`]'s layout into this policy's weights in
    /// place: no allocation, so an actor swaps versions at a step boundary for the cost of
    /// one copy. The networks must have this policy's shapes.
    ///
    /// The critics' hidden layers are packed straight from `v`; where that copy is the one
    /// the scores run (int8 / bf16 under pessimistic exploration) their f32 weights are
    /// not copied at all, since nothing reads them: 0.5 MB of the 1.26 MB Pick-Cube blob
    /// less to move per swap.
    pub fn load_flat(&mut self, v: &[f32]) -> Result<(), Error> {
        let version = self.check_flat(v)?;
        let critics_p = self.critics_precision();
        let w = &mut self.w;
        let mut at = FlatHeader::LEN;
        let mut take = |n: usize| {
            let src = &v[at..at + n];
            at += n;
            src
        };
        let n = w.actor.theta.len();
        w.actor.theta.copy_from_slice(take(n));
        for (c, h) in w.critics.iter_mut().zip(&mut self.critics_hidden) {
            let src = take(c.theta.len());
            MlpWeights::hidden_copy_of(c.dims, src, critics_p, h);
            if h.is_reduced() {
                let w1 = c.dims.segments()[2].1.clone();
                c.theta[..w1.start].copy_from_slice(&src[..w1.start]);
                c.theta[w1.end..].copy_from_slice(&src[w1.end..]);
            } else {
                c.theta.copy_from_slice(src);
            }
        }
        for n in w.grip.iter_mut().chain(w.bc.iter_mut()) {
            let len = n.theta.len();
            n.theta.copy_from_slice(take(len));
        }
        w.version = version;
        self.repack_actor_and_grip();
        Ok(())
    }

    pub fn set_weights(&mut self, w: PolicyWeights) -> Result<(), Error> {
        let same = w.actor.dims == self.w.actor.dims
            && w.critics.len() == self.w.critics.len()
            && w.critics
                .iter()
                .zip(&self.w.critics)
                .all(|(a, b)| a.dims == b.dims)
            && w.grip.as_ref().map(|g| g.dims) == self.w.grip.as_ref().map(|g| g.dims)
            && w.bc.as_ref().map(|g| g.dims) == self.w.bc.as_ref().map(|g| g.dims);
        if !same {
            return Err(Error::Config("policy weights of other shapes".into()));
        }
        self.w = w; // same shapes (checked above): the copies' buffers fit as they are
        self.repack();
        Ok(())
    }

    /// Explore: GAINS samples N candidates from pi, scores each by the mean of its sorted
    /// atoms with tau_j <= tau_th (min over critics) and executes the best (Eq. pessimistic
    /// exploration); IBRL and the other baselines as in [`Selection`]. Eval: `tanh(mu)`, for
    /// IBRL the better of it and the BC action by the critics.
    /// The gripper action is the discrete critic's argmax.
    pub fn act(&mut self, obs: &[f32], mode: Mode) -> Result<Decision, Error> {
        let mut action = vec![0.0; self.act_dim];
        let gripper = self.act_into(obs, mode, &mut action)?;
        Ok(Decision { action, gripper })
    }

    /// [`Policy::act`] without allocating (the actor's control path): writes the continuous
    /// action into `action` (`act_dim` values) and returns the discrete one.
    pub fn act_into(
        &mut self,
        obs: &[f32],
        mode: Mode,
        action: &mut [f32],
    ) -> Result<Option<u32>, Error> {
        let o = self.obs_dim;
        if obs.len() != o {
            return Err(Error::Input(format!(
                "observation has {} values, policy wants {o}",
                obs.len()
            )));
        }
        if action.len() != self.act_dim {
            return Err(Error::Input(format!(
                "room for {} action values, the policy has {}",
                action.len(),
                self.act_dim
            )));
        }
        if obs.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input("observation is not finite".into()));
        }
        let mut nobs = std::mem::take(&mut self.nobs);
        self.normalize(obs, &mut nobs);
        let d = self.act_normalized(&nobs, mode, action);
        self.nobs = nobs;
        d
    }

    fn normalize(&self, obs: &[f32], out: &mut [f32]) {
        out.copy_from_slice(obs);
        if !self.obs_scale.is_empty() {
            for ((x, m), s) in out.iter_mut().zip(&self.obs_shift).zip(&self.obs_scale) {
                *x = (*x - m) * s;
            }
        }
    }

    fn act_normalized(
        &mut self,
        obs: &[f32],
        mode: Mode,
        action: &mut [f32],
    ) -> Result<Option<u32>, Error> {
        let (o, a) = (self.obs_dim, self.act_dim);
        // Exploration may run the hidden layers in int8 or bf16; the deterministic policy
        // never does.
        let explore = mode == Mode::Explore;
        let hidden = if explore {
            &self.actor_hidden
        } else {
            &HiddenCopy::F32
        };
        self.w
            .actor
            .forward_with(obs, 1, &mut self.scratch, &mut self.head, hidden, 0);
        let mut gripper = self.gripper(obs, explore);
        if explore && let Some(g) = gripper.as_mut() {
            match self.held_grip {
                Some((h, left)) if left > 0 => {
                    *g = h;
                    self.held_grip = Some((h, left - 1));
                }
                _ => {
                    self.held_grip = None;
                    if self.rng.random::<f32>() < self.grip_epsilon {
                        *g = self.rng.random_range(0..self.grip_q.len() as u32);
                        self.held_grip = Some((*g, self.grip_hold - 1));
                    }
                }
            }
        }
        self.last_grip = gripper;
        if mode == Mode::Eval {
            for (d, m) in action.iter_mut().zip(&self.head[..a]) {
                *d = m.tanh();
            }
            if self.selection == Selection::Ibrl {
                self.ibrl_eval_choice(obs, action)?;
            }
            return Ok(gripper);
        }
        let n = self.candidates;
        let samples = if self.selection == Selection::Ibrl {
            1
        } else {
            n
        };
        normal_fill(&mut self.rng, &mut self.eps[..samples * a]);
        let oa = o + a;
        // a_c = tanh(mu + sigma eps_c): sigma once, the 16 x 6 tanh at once.
        let (mu, log_std) = self.head[..2 * a].split_at(a);
        for (s, &ls) in self.sigma.iter_mut().zip(log_std) {
            *s = ls.clamp(ops::LOG_STD_MIN, ops::LOG_STD_MAX).exp();
        }
        let pre = &mut self.eps[..samples * a];
        for e in pre.chunks_exact_mut(a) {
            for ((e, &m), &s) in e.iter_mut().zip(mu).zip(&self.sigma) {
                *e = m + s * *e;
            }
        }
        crate::smallmm::tanh_in_place(pre);
        for (row, act) in self.x.chunks_exact_mut(oa).zip(pre.chunks_exact(a)) {
            row[..o].copy_from_slice(obs);
            row[o..].copy_from_slice(act);
        }
        // Untrained critics (version 0: no update yet) carry no lower tail to be pessimistic
        // about, and a random network's argmax over actions is one fixed direction per
        // state: picking by it drives every warm-up episode the same way, into the workspace
        // wall or the wrist's velocity limit. So GAINS samples pi until its first update.
        let untrained = self.selection == Selection::Pessimistic
            && self.sample_untrained
            && self.w.version == 0;
        if self.selection == Selection::Single || untrained {
            action.copy_from_slice(&self.x[o..oa]);
            return Ok(gripper);
        }
        if self.selection == Selection::Ibrl {
            self.bc_into_second_row(obs)?;
        }
        self.score_candidates(n);
        let best = argmax(&self.score[..n]);
        action.copy_from_slice(&self.x[best * oa + o..(best + 1) * oa]);
        Ok(gripper)
    }

    /// IBRL evaluates with its own choice too (Hu et al. 2023): the RL actor's `tanh(mu)`
    /// (in `action`) or the BC policy's action, whichever the critics rate higher.
    fn ibrl_eval_choice(&mut self, obs: &[f32], action: &mut [f32]) -> Result<(), Error> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let oa = o + a;
        self.x[..o].copy_from_slice(obs);
        self.x[o..oa].copy_from_slice(action);
        self.bc_into_second_row(obs)?;
        self.score_candidates(2);
        if self.score[1] > self.score[0] {
            action.copy_from_slice(&self.x[oa + o..2 * oa]);
        }
        Ok(())
    }

    /// IBRL's BC action, `tanh` of the BC policy, with `obs` into the second candidate row.
    fn bc_into_second_row(&mut self, obs: &[f32]) -> Result<(), Error> {
        let (o, oa) = (self.obs_dim, self.obs_dim + self.act_dim);
        let bc = self
            .w
            .bc
            .as_ref()
            .ok_or_else(|| Error::Config("IBRL policy without BC weights".into()))?;
        let row = &mut self.x[oa..2 * oa];
        row[..o].copy_from_slice(obs);
        bc.forward(obs, 1, &mut self.scratch, &mut row[o..]);
        row[o..].iter_mut().for_each(|v| *v = v.tanh());
        Ok(())
    }

    /// `score[c] = min_m mean(sort(z^m(s, a_c))[..lower])`, or with `ExploreScore::Pooled`
    /// `mean(sort(z^1 ++ ... ++ z^M)[..lower_pooled])`.
    fn score_candidates(&mut self, n: usize) {
        let k = self.atoms;
        self.score[..n].fill(f32::INFINITY);
        let mk = k * self.w.critics.len();
        for (m, ((c, z), h)) in self
            .w
            .critics
            .iter()
            .zip(&mut self.z)
            .zip(&self.critics_hidden)
            .enumerate()
        {
            // Every candidate row starts with the same observation.
            c.forward_with(&self.x, n, &mut self.scratch, z, h, self.obs_dim);
            match &mut self.pooled {
                None => lower_tail_min(
                    &z[..n * k],
                    k,
                    self.lower,
                    &mut self.lanes,
                    &mut self.score[..n],
                ),
                Some((_, all)) => {
                    for (row, atoms) in all.chunks_exact_mut(mk).zip(z.chunks_exact(k)).take(n) {
                        row[m * k..(m + 1) * k].copy_from_slice(atoms);
                    }
                }
            }
        }
        if let Some((lower, all)) = &self.pooled {
            lower_tail_min(
                &all[..n * mk],
                mk,
                *lower,
                &mut self.lanes,
                &mut self.score[..n],
            );
        }
    }

    fn gripper(&mut self, obs: &[f32], explore: bool) -> Option<u32> {
        let g = self.w.grip.as_ref()?;
        let hidden = if explore {
            &self.grip_hidden
        } else {
            &HiddenCopy::F32
        };
        g.forward_with(obs, 1, &mut self.scratch, &mut self.grip_q, hidden, 0);
        let best = argmax(&self.grip_q);
        Some(match self.last_grip {
            Some(l) if self.grip_q[best] - self.grip_q[l as usize] < self.grip_margin => l,
            _ => best as u32,
        })
    }

    /// Forget the previous decision (call at every episode start).
    pub fn new_episode(&mut self) {
        self.last_grip = None;
        self.held_grip = None;
    }

    /// Scores the given candidate actions (rows of `actions`) as exploration would:
    /// returns the index it would execute. For tests and diagnostics.
    pub fn pick_among(&mut self, obs: &[f32], actions: &[f32]) -> Result<usize, Error> {
        let n = self.score_among(obs, actions)?.len();
        Ok(argmax(&self.score[..n]))
    }

    /// The lower-tail scores exploration gives the candidate actions (rows of `actions`).
    pub fn score_among(&mut self, obs: &[f32], actions: &[f32]) -> Result<&[f32], Error> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let n = actions.len() / a;
        if obs.len() != o || n == 0 || n * a != actions.len() {
            return Err(Error::Input("pick_among: bad shapes".into()));
        }
        // Grow only: `act` relies on room for its N candidates.
        if self.x.len() < n * (o + a) {
            self.x.resize(n * (o + a), 0.0);
            self.score.resize(n, 0.0);
            for z in &mut self.z {
                z.resize(n * self.atoms, 0.0);
            }
            if let Some((_, all)) = &mut self.pooled {
                all.resize(n * self.atoms * self.w.critics.len(), 0.0);
            }
        }
        let mut nobs = std::mem::take(&mut self.nobs);
        self.normalize(obs, &mut nobs);
        for c in 0..n {
            let row = &mut self.x[c * (o + a)..(c + 1) * (o + a)];
            row[..o].copy_from_slice(&nobs);
            row[o..].copy_from_slice(&actions[c * a..(c + 1) * a]);
        }
        self.nobs = nobs;
        self.score_candidates(n);
        Ok(&self.score[..n])
    }
}

crate::simd::multiversion! {
/// `score[c] = min(score[c], mean of the lower smallest atoms of z[c])` (z: [n][k]), 16
/// candidates at a time: their atoms transposed into lanes and sorted by an odd-even
/// transposition network (k rounds of lane-wise min/max), so 16 sorts are the same vector
/// ops. The sum runs over the sorted atoms in ascending order, as after a sort of each row.
pub(crate) fn lower_tail_min(z: &[f32], k: usize, lower: usize, lanes: &mut Vec<[f32; 16]>, score: &mut [f32]) {
    lanes.resize(k, [0.0; 16]);
    for (b, out) in score.chunks_mut(16).enumerate() {
        for (j, lane) in lanes.iter_mut().enumerate() {
            for (r, v) in lane.iter_mut().enumerate() {
                *v = if r < out.len() { z[(16 * b + r) * k + j] } else { 0.0 };
            }
        }
        for round in 0..k {
            let mut j = round % 2;
            while j + 1 < k {
                let (lo, hi) = lanes.split_at_mut(j + 1);
                let (a, c) = (&mut lo[j], &mut hi[0]);
                for (x, y) in a.iter_mut().zip(c.iter_mut()) {
                    let (p, q) = (*x, *y);
                    *x = p.min(q);
                    *y = p.max(q);
                }
                j += 2;
            }
        }
        let mut sum = [0.0f32; 16];
        for lane in &lanes[..lower] {
            for (s, v) in sum.iter_mut().zip(lane) {
                *s += v;
            }
        }
        for (o, s) in out.iter_mut().zip(sum) {
            *o = o.min(s / lower as f32);
        }
    }
}
}

pub(crate) fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod lower_tail_tests {
    use rand::{Rng, SeedableRng};

    #[test]
    fn lower_tail_min_matches_sorting_each_row() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for &(n, k, lower) in &[(16, 25, 13), (19, 25, 18), (3, 7, 1), (16, 25, 25)] {
            let z: Vec<f32> = (0..n * k).map(|_| rng.random_range(-10.0..10.0)).collect();
            let start: Vec<f32> = (0..n)
                .map(|i| if i % 3 == 0 { -1.0 } else { f32::INFINITY })
                .collect();
            let mut got = start.clone();
            super::lower_tail_min(&z, k, lower, &mut Vec::new(), &mut got);
            for (c, row) in z.chunks_exact(k).enumerate() {
                let mut r = row.to_vec();
                r.sort_by(f32::total_cmp);
                let want = start[c].min(r[..lower].iter().sum::<f32>() / lower as f32);
                assert_eq!(got[c], want, "n {n} k {k} lower {lower} row {c}");
            }
        }
    }
}
