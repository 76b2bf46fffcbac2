//! The shared SAC/TQC machinery every method builds on (the paper's Preliminary section and
//! the parts of its Method section that are not GAINS's own): networks, optimisers, the
//! critic, discrete-critic, actor and temperature steps, Polyak averaging, the two-thread
//! update, critic readouts and the weights the learner publishes. A method changes it only
//! through the hooks of [`Algorithm`] (`methods/`, one file per method).
//!
//! One [`Agent::update`] (the default [`Algorithm::train`], `steps.rs`):
//! 1. critic step: scalar twin critics with a clipped double-Q target, or quantile critics
//!    with the truncated target (Eq. tqc_Q) and the reward-scaled quantile Huber loss (Eq.
//!    critic_loss, kappa = R) when the method is distributional;
//! 2. discrete (gripper) critic step: Double DQN (Eq. ddqn_q_loss);
//! 3. actor step: the method's actor loss (SAC's `alpha log pi - Q_min`, Eq. actor loss);
//! 4. temperature step (SAC's automatic entropy tuning);
//! 5. Polyak update of both target networks;
//! 6. the averaged actor and gripper critic evaluation acts with (`policy_average`, not in
//!    the paper; off by default, on in task runs).

mod algorithm;
mod math;
pub(crate) mod optim;
mod split;
mod steps;

use std::mem::MaybeUninit;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub use algorithm::{Algorithm, Group, Steps, paper_reward};
pub use math::{clipped_double_q_targets, double_dqn_targets, truncated_targets};
pub(crate) use math::{critic_atoms, log_prob_of, one_hot, q_min_of};
pub(crate) use optim::ParamGroup;
pub use steps::BatchTensors;

use crate::Error;
use crate::blob::{FlatHeader, PolicyWeights};
use crate::buffer::Batch;
use crate::config::{AgentConfig, ExploreScore};
use crate::nn::Mlp;
use crate::ops::{self, Moments};
use crate::policy::{Decision, Mode, Policy, lower_tail_min};

/// All networks of a learner. Which exist depends on the method ([`Algorithm::has_critics`],
/// [`Algorithm::has_bc`]).
#[derive(Debug)]
pub struct Nets {
    pub actor: Mlp,
    pub critics: Vec<Mlp>,
    pub critics_t: Vec<Mlp>,
    pub grip: Option<Mlp>,
    pub grip_t: Option<Mlp>,
    pub bc: Option<Mlp>,
    /// The averaged actor and gripper critic evaluation acts with
    /// ([`AgentConfig::policy_average`]; `None` when it is 0).
    pub actor_avg: Option<Mlp>,
    pub grip_avg: Option<Mlp>,
}

/// Counters a resumed run continues from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub updates: u64,
    pub bc_updates: u64,
    /// Environment steps, advanced by the trainer/learner through [`Agent::count_env_steps`].
    pub env_steps: u64,
}

/// [`Agent::critic_readout`]: the critics' view of one action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CriticReadout {
    /// The actor's Q: `min_m mean_k z_k^m`.
    pub q: f32,
    /// Pessimistic exploration's score: `min_m` of the mean of the atoms with tau <= tau_th
    /// (`explore_score = "pooled"`: the mean of the pooled atoms with tau <= tau_th).
    pub lower_tail: f32,
    /// The critics' average, `(1/M) sum_m mean_k z_k^m`.
    pub mean: f32,
    /// What a Bellman target takes of this action: the mean of the pooled atoms left after
    /// truncation (Eq. tqc_Q; the lowest `M*K - d`), the minimum over the critics for scalar
    /// ones (clipped double Q). `mean - target` is the pessimism one backup adds.
    pub target: f32,
}

/// Losses and diagnostics of one update.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub gripper_loss: f32,
    pub actor_loss: f32,
    pub alpha: f32,
    pub log_pi: f32,
    /// Mean Bellman target of the continuous critics (the scale of the learned Q).
    pub target_mean: f32,
}

/// The learner: networks, optimisers, temperature, counters, and a cached [`Policy`].
#[derive(Debug)]
pub struct Agent {
    pub(crate) cfg: AgentConfig,
    pub(crate) nets: Nets,
    pub(crate) opt_actor: ParamGroup,
    pub(crate) opt_critic: ParamGroup,
    pub(crate) opt_grip: Option<ParamGroup>,
    pub(crate) opt_bc: Option<ParamGroup>,
    /// log alpha, the entropy temperature's logarithm, with its Adam state.
    pub(crate) log_alpha: f32,
    pub(crate) alpha_moments: Moments,
    pub(crate) alpha_t: u64,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) counters: Counters,
    policy: Option<Policy>,
    /// The same for `Mode::Eval`: the averaged weights ([`Agent::eval_weights`]).
    eval_policy: Option<Policy>,
    /// Tests: keep the serial update at any thread count.
    pub(crate) force_serial: bool,
}

impl Agent {
    /// Builds the networks. Also calls [`crate::tune_allocator`] once per process: without it
    /// glibc hands freed tensors back to the kernel and each update re-faults them (~10-20%).
    pub fn new(cfg: &AgentConfig) -> Result<Self, Error> {
        cfg.validate()?;
        static TUNE: std::sync::Once = std::sync::Once::new();
        TUNE.call_once(crate::tune_allocator);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let (o, a, h) = (cfg.obs_dim, cfg.act_dim, cfg.hidden);
        let actor = Mlp::new("actor", o, h, 2 * a, &mut rng)?;
        let alg = cfg.method.algorithm();
        let has_critics = alg.has_critics();
        let m = if has_critics { cfg.critics } else { 0 };
        let critics = (0..m)
            .map(|i| Mlp::new(&format!("critic{i}"), o + a, h, cfg.atoms(), &mut rng))
            .collect::<Result<Vec<_>, _>>()?;
        let critics_t = (0..m)
            .map(|i| {
                let t = Mlp::new(
                    &format!("critic{i}_target"),
                    o + a,
                    h,
                    cfg.atoms(),
                    &mut rng,
                )?;
                t.copy_from(&critics[i])?;
                Ok(t)
            })
            .collect::<Result<Vec<_>, Error>>()?;
        let (grip, grip_t) = if cfg.gripper_actions > 0 {
            let g = Mlp::new("grip", o, h, cfg.gripper_actions, &mut rng)?;
            let gt = Mlp::new("grip_target", o, h, cfg.gripper_actions, &mut rng)?;
            gt.copy_from(&g)?;
            (Some(g), Some(gt))
        } else {
            (None, None)
        };
        let bc = if alg.has_bc() {
            Some(Mlp::new("bc", o, h, a, &mut rng)?)
        } else {
            None
        };
        // Copies, not fresh draws: the init RNG's stream stays what it was without them.
        let averaged = cfg.policy_average > 0.0;
        let actor_avg = averaged.then(|| actor.duplicate("actor_avg")).transpose()?;
        let grip_avg = match (&grip, averaged) {
            (Some(g), true) => Some(g.duplicate("grip_avg")?),
            _ => None,
        };
        let opt_actor = ParamGroup::new(&[&actor]);
        let opt_critic = ParamGroup::new(&critics.iter().collect::<Vec<_>>());
        let opt_grip = grip.as_ref().map(|g| ParamGroup::new(&[g]));
        let opt_bc = bc.as_ref().map(|b| ParamGroup::new(&[b]));
        Ok(Self {
            cfg: cfg.clone(),
            nets: Nets {
                actor,
                critics,
                critics_t,
                grip,
                grip_t,
                bc,
                actor_avg,
                grip_avg,
            },
            opt_actor,
            opt_critic,
            opt_grip,
            opt_bc,
            log_alpha: cfg.init_temperature.ln(),
            alpha_moments: Moments::zeros(1),
            alpha_t: 0,
            rng,
            counters: Counters::default(),
            policy: None,
            eval_policy: None,
            force_serial: false,
        })
    }

    /// Sets the observation normalisation (see [`AgentConfig::obs_shift`]); policies built
    /// afterwards use it too.
    pub fn set_obs_normalization(&mut self, shift: Vec<f32>, scale: Vec<f32>) -> Result<(), Error> {
        let mut cfg = self.cfg.clone();
        cfg.obs_shift = shift;
        cfg.obs_scale = scale;
        cfg.validate()?;
        self.cfg = cfg;
        self.invalidate_policy();
        Ok(())
    }

    pub(crate) fn invalidate_policy(&mut self) {
        self.policy = None;
        self.eval_policy = None;
    }

    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    pub fn count_env_steps(&mut self, n: u64) {
        self.counters.env_steps += n;
    }

    /// Entropy temperature alpha.
    pub fn alpha(&self) -> f32 {
        self.log_alpha.exp()
    }

    pub fn nets(&self) -> &Nets {
        &self.nets
    }

    /// The method's hooks ([`Algorithm`]).
    pub fn algorithm(&self) -> &'static dyn Algorithm {
        self.cfg.method.algorithm()
    }

    /// The Adam state of one parameter group (an error if the method has no such networks).
    pub(crate) fn group_mut(&mut self, g: Group) -> Result<&mut ParamGroup, Error> {
        let none = || Error::Config(format!("method has no {g:?} networks"));
        match g {
            Group::Actor => Ok(&mut self.opt_actor),
            Group::Critics => Ok(&mut self.opt_critic),
            Group::Grip => self.opt_grip.as_mut().ok_or_else(none),
            Group::Bc => self.opt_bc.as_mut().ok_or_else(none),
        }
    }

    // -----------------------------------------------------------------------------------------
    // The update
    // -----------------------------------------------------------------------------------------

    /// One learner update on `batch` (see the module docs for the steps), then the step of
    /// the averaged policy ([`AgentConfig::policy_average`]).
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats, Error> {
        let steps = |a: &Self| (a.opt_actor.t, a.opt_grip.as_ref().map_or(0, |o| o.t));
        let before = steps(self);
        let st = self.update_networks(batch)?;
        let after = steps(self);
        if let Some(avg) = &self.nets.actor_avg {
            self.average_towards(avg, &self.nets.actor, before.0, after.0)?;
        }
        if let (Some(avg), Some(g)) = (&self.nets.grip_avg, &self.nets.grip) {
            self.average_towards(avg, g, before.1, after.1)?;
        }
        Ok(st)
    }

    /// `avg <- avg + r (theta - avg)` if `net`'s Adam step count moved from `before` to
    /// `n` in this update (a critic-only update leaves the actor's alone), with `r =
    /// max(policy_average, 1 / n)`: the mean of every step so far until `n = 1 /
    /// policy_average`, an exponential average after that.
    fn average_towards(&self, avg: &Mlp, net: &Mlp, before: u64, n: u64) -> Result<(), Error> {
        if n > before {
            let r = self.cfg.policy_average.max(1.0 / n as f32);
            ops::polyak(avg.theta().as_tensor(), net.theta().as_tensor(), r)?;
        }
        Ok(())
    }

    fn update_networks(&mut self, batch: &Batch) -> Result<UpdateStats, Error> {
        let bt = self.tensors(batch)?;
        self.invalidate_policy();
        let st = if self.splits_update(bt.b) {
            self.update_split(&bt)?
        } else {
            let mut train = Train {
                lr: self.cfg.learning_rate,
            };
            self.algorithm().train(self, &bt, &mut train)?
        };
        self.counters.updates += 1;
        Ok(st)
    }

    /// Whether this update trains the critics alone (`actor_every`): all but every
    /// `actor_every`-th update, counted from the update counter (so a resumed learner keeps
    /// the phase).
    pub(crate) fn critic_only(&self) -> bool {
        let k = u64::from(self.cfg.actor_every.max(1));
        k > 1 && !(self.counters.updates + 1).is_multiple_of(k)
    }

    /// Whether [`Agent::update`] takes [`Agent::update_split`]: two or more threads, and a
    /// method whose update is the shared one ([`Algorithm::splits`]).
    pub(crate) fn splits_update(&self, rows: usize) -> bool {
        !self.force_serial && crate::threads() >= 2 && rows >= 2 && self.algorithm().splits()
    }
    /// Gradient norm of every parameter under the loss that trains it, without stepping
    /// (for the test that every parameter of every network receives a gradient): the
    /// method's [`Algorithm::train`] with each loss recorded instead of stepped.
    pub fn grad_norms(&mut self, batch: &Batch) -> Result<Vec<(String, f32)>, Error> {
        let bt = self.tensors(batch)?;
        let alg = self.algorithm();
        let mut rec = Record::default();
        alg.train(self, &bt, &mut rec)?;
        if alg.has_bc() {
            let l = alg.bc_loss(self, &bt)?;
            rec.step(self, Group::Bc, &l)?;
        }
        Ok(rec.out)
    }

    /// The behaviour-cloning step of a method with a BC policy (IBRL's pre-training on
    /// intervention/demonstration data).
    pub fn bc_update(&mut self, batch: &Batch) -> Result<f32, Error> {
        let bt = self.tensors(batch)?;
        let loss = self.algorithm().bc_loss(self, &bt)?;
        let v = loss.to_scalar::<f32>()?;
        let grads = loss.backward()?;
        let lr = self.cfg.learning_rate;
        match &mut self.opt_bc {
            Some(opt) => opt.step(&grads, lr)?,
            None => return Err(Error::Config("bc_update: method has no BC policy".into())),
        }
        self.counters.bc_updates += 1;
        self.invalidate_policy();
        Ok(v)
    }

    // -----------------------------------------------------------------------------------------
    // Decisions
    // -----------------------------------------------------------------------------------------

    /// What the critics make of `act` (continuous part, `act_dim`) in the raw observation
    /// `obs`, for diagnosis (`gains eval --trace`): the actor's Q (Eq. actor loss: the
    /// minimum over critics of the atoms' mean) and the pessimistic score (the minimum over
    /// critics of the mean of the atoms with tau <= tau_th). Scalar critics: both are the
    /// minimum over the critics.
    pub fn critic_readout(&self, obs: &[f32], act: &[f32]) -> Result<CriticReadout, Error> {
        Ok(self.readout_of_atoms(&self.critic_atoms_at(obs, act)?))
    }

    /// [`Agent::critic_readout`] of atoms already read (`critic_atoms_at`'s), without a
    /// second pass through the critics.
    pub fn readout_of_atoms(&self, z: &[f32]) -> CriticReadout {
        let k = self.cfg.atoms();
        let (mut q, mut lo, mut sum) = (f32::INFINITY, f32::INFINITY, 0.0f32);
        let mut lanes = Vec::new();
        for c in z.chunks_exact(k) {
            let m = c.iter().sum::<f32>() / k as f32;
            q = q.min(m);
            sum += m;
            // The policy's own score (one candidate row).
            if self.cfg.explore_score == ExploreScore::PerCritic {
                lower_tail_min(
                    c,
                    k,
                    self.cfg.lower_tail_atoms(),
                    &mut lanes,
                    std::slice::from_mut(&mut lo),
                );
            }
        }
        if self.cfg.explore_score == ExploreScore::Pooled {
            let pooled = self.cfg.pooled_lower_tail_atoms();
            lower_tail_min(
                z,
                z.len(),
                pooled,
                &mut lanes,
                std::slice::from_mut(&mut lo),
            );
        }
        let target = if self.cfg.distributional() {
            // The critic step's truncation with r = 0, no discount: the kept pool itself.
            let keep = self.cfg.kept_atoms();
            let y = truncated_targets(z, z.len(), keep, &[0.0], &[0.0], &[0.0], 0.0, 1.0);
            y.iter().sum::<f32>() / keep as f32
        } else {
            q
        };
        CriticReadout {
            q,
            lower_tail: lo,
            mean: sum / self.nets.critics.len() as f32,
            target,
        }
    }

    /// Every critic's atoms at (`obs`, `act`) (raw observation, continuous part `act_dim`),
    /// critic after critic, each in its heads' order (`atoms()` of them; one for scalar
    /// critics): the value distribution `gains report` draws.
    pub fn critic_atoms_at(&self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>, Error> {
        let (o, a) = (self.cfg.obs_dim, self.cfg.act_dim);
        if obs.len() != o || act.len() != a {
            return Err(Error::Input(format!(
                "critic readout: obs {} / act {} for obs_dim {o} / act_dim {a}",
                obs.len(),
                act.len()
            )));
        }
        if self.nets.critics.is_empty() {
            return Err(Error::Config("method has no critics".into()));
        }
        let mut s = Vec::with_capacity(o);
        self.cfg.normalize_obs(obs, &mut s);
        let s = Tensor::from_vec(s, (1, o), &Device::Cpu)?;
        let a_t = Tensor::from_slice(act, (1, a), &Device::Cpu)?;
        Ok(critic_atoms(&self.nets.critics, &s, &a_t)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// The inference copy of the current weights (what the learner publishes).
    pub fn policy(&self) -> Result<Policy, Error> {
        self.policy_from(self.weights()?)
    }

    fn policy_from(&self, w: PolicyWeights) -> Result<Policy, Error> {
        Policy::new(&self.cfg, w, self.cfg.seed ^ 0x9e37_79b9)
    }

    pub fn weights(&self) -> Result<PolicyWeights, Error> {
        Ok(PolicyWeights {
            version: self.counters.updates,
            actor: self.nets.actor.snapshot()?,
            critics: self
                .nets
                .critics
                .iter()
                .map(|c| c.snapshot())
                .collect::<Result<_, _>>()?,
            grip: self.nets.grip.as_ref().map(|g| g.snapshot()).transpose()?,
            bc: self.nets.bc.as_ref().map(|g| g.snapshot()).transpose()?,
        })
    }

    /// [`Agent::weights`] with the averaged actor and gripper critic in place of the latest
    /// ones ([`AgentConfig::policy_average`]; the latest ones when it is 0): what the
    /// deterministic evaluation policy acts with.
    pub fn eval_weights(&self) -> Result<PolicyWeights, Error> {
        let mut w = self.weights()?;
        if let Some(a) = &self.nets.actor_avg {
            w.actor = a.snapshot()?;
        }
        if let Some(g) = &self.nets.grip_avg {
            w.grip = Some(g.snapshot()?);
        }
        Ok(w)
    }

    /// What a policy acting in `mode` runs: [`Agent::eval_weights`] for `Mode::Eval`, the
    /// latest [`Agent::weights`] for `Mode::Explore`.
    pub fn weights_for(&self, mode: Mode) -> Result<PolicyWeights, Error> {
        match mode {
            Mode::Eval => self.eval_weights(),
            Mode::Explore => self.weights(),
        }
    }

    /// Words of this agent's [`PolicyWeights::to_flat`] blob.
    pub fn flat_len(&self) -> usize {
        FlatHeader::LEN + self.blob_nets().map(|m| m.dims().len()).sum::<usize>()
    }

    /// `self.weights()?.to_flat()` written straight into `out`, the learner's loaned
    /// shared-memory sample: no snapshot, no allocation, one copy of the parameters.
    pub fn write_flat(&self, out: &mut [MaybeUninit<f32>]) -> Result<(), Error> {
        if out.len() != self.flat_len() {
            return Err(Error::Input(format!(
                "weights blob: room for {} words, the networks have {}",
                out.len(),
                self.flat_len()
            )));
        }
        let v = self.counters.updates;
        let n = &self.nets;
        let header = FlatHeader {
            version: v,
            critics: n.critics.len(),
            has_grip: n.grip.is_some(),
            has_bc: n.bc.is_some(),
        }
        .words();
        let mut at = 0;
        let mut put = |src: &[f32]| {
            let dst = &mut out[at..at + src.len()];
            // SAFETY: `dst` has exactly `src.len()` elements and MaybeUninit<f32> has
            // f32's layout; the two slices cannot overlap (one is borrowed mutably).
            unsafe {
                std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast(), src.len())
            };
            at += src.len();
        };
        put(&header);
        for m in self.blob_nets() {
            m.with_theta(&mut put)?;
        }
        debug_assert_eq!(at, out.len());
        Ok(())
    }

    /// The networks of the weights blob, in its order (actor, critics, grip, bc).
    fn blob_nets(&self) -> impl Iterator<Item = &Mlp> {
        let n = &self.nets;
        std::iter::once(&n.actor)
            .chain(&n.critics)
            .chain(&n.grip)
            .chain(&n.bc)
    }

    /// Acts with the current weights (refreshing the cached [`Policy`] after updates):
    /// `Mode::Explore` with the latest ones, `Mode::Eval` with [`Agent::eval_weights`].
    pub fn act(&mut self, obs: &[f32], mode: Mode) -> Result<Decision, Error> {
        if self.policy_slot(mode).is_none() {
            let mut p = self.policy_from(self.weights_for(mode)?)?;
            p.rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ self.counters.updates ^ 0x5eed);
            *self.policy_slot(mode) = Some(p);
        }
        match self.policy_slot(mode) {
            Some(p) => p.act(obs, mode),
            None => Err(Error::Config("policy unavailable".into())),
        }
    }

    /// The cached policy [`Agent::act`] uses in `mode`.
    fn policy_slot(&mut self, mode: Mode) -> &mut Option<Policy> {
        match mode {
            Mode::Eval => &mut self.eval_policy,
            Mode::Explore => &mut self.policy,
        }
    }
}

/// [`Steps`] of [`Agent::update`]: Adam on each loss, SAC's temperature step, Polyak.
struct Train {
    lr: f32,
}

impl Steps for Train {
    fn step(&mut self, agent: &mut Agent, group: Group, loss: &Tensor) -> Result<(), Error> {
        let grads = loss.backward()?;
        agent.group_mut(group)?.step(&grads, self.lr)
    }

    fn temperature(&mut self, agent: &mut Agent, log_pi: &[f32]) {
        agent.temperature_step(log_pi);
    }

    fn polyak(&mut self, agent: &Agent) -> Result<(), Error> {
        agent.polyak()
    }

    fn every_loss(&self) -> bool {
        false
    }
}

/// [`Steps`] of [`Agent::grad_norms`]: each parameter's gradient norm, nothing stepped.
#[derive(Default)]
struct Record {
    out: Vec<(String, f32)>,
}

impl Steps for Record {
    fn step(&mut self, agent: &mut Agent, group: Group, loss: &Tensor) -> Result<(), Error> {
        let grads = loss.backward()?;
        self.out.extend(agent.group_mut(group)?.grad_norms(&grads)?);
        Ok(())
    }

    /// The gradient of SAC's temperature loss wrt log alpha: `-mean(log pi + H_target)`.
    fn temperature(&mut self, agent: &mut Agent, lp: &[f32]) {
        let h = agent.cfg.target_entropy();
        self.out.push((
            "log_alpha".into(),
            (lp.iter().map(|l| l + h).sum::<f32>() / lp.len() as f32).abs(),
        ));
    }

    fn polyak(&mut self, _agent: &Agent) -> Result<(), Error> {
        Ok(())
    }

    fn every_loss(&self) -> bool {
        true
    }
}
