//! GAINS (Zhang et al., "GAINS: Leveraging Inconsistent Human Intervention Signals in
//! Reinforcement Learning"), read top to bottom beside the paper's Preliminary and Method
//! sections, plus the learner machinery the baselines in `baselines/` reuse.
//!
//! One [`Agent::update`]:
//! 1. critic step: TQC target (sort the M*K target atoms, drop the largest d, Eq. tqc_Q),
//!    reward-scaled quantile Huber loss (Eq. critic_loss with kappa = R);
//! 2. discrete (gripper) critic step: Double DQN (Eq. ddqn_q_loss);
//! 3. actor step: `alpha log pi - Q_min` (Eq. actor loss), `Q^m` = mean of its K atoms;
//! 4. temperature step (SAC's automatic entropy tuning);
//! 5. Polyak update of both target networks;
//! 6. the averaged actor and gripper critic evaluation acts with (`policy_average`, not in
//!    the paper; off by default, on in task runs).
//!
//! Decisions (pessimistic exploration, Eq. of the same name) run on a [`Policy`], the
//! inference copy the learner publishes to the actor.

use std::mem::MaybeUninit;

use candle_core::{Device, Tensor, Var, backprop::GradStore};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Error;
use crate::baselines::{awac, hil_serl, ibrl, rlif, sirius};
use crate::buffer::{Batch, flags};
use crate::config::{AgentConfig, Method};
use crate::nn::{HiddenCopy, Mlp, MlpWeights, Precision, Scratch, normal_fill};
use crate::ops::{self, AdamCoeffs, Moments};

pub(crate) const ADAM_BETA1: f32 = 0.9;
pub(crate) const ADAM_BETA2: f32 = 0.999;
pub(crate) const ADAM_EPS: f32 = 1e-8;

/// Trainable parameters with their Adam state (one `torch.optim.Adam` of the peer).
#[derive(Debug)]
pub(crate) struct ParamGroup {
    pub(crate) names: Vec<String>,
    /// Named blocks of each tensor (`theta` holds a whole MLP), for per-parameter reports.
    pub(crate) segments: Vec<Vec<(String, std::ops::Range<usize>)>>,
    pub(crate) vars: Vec<Var>,
    pub(crate) moments: Vec<Moments>,
    /// Adam step count t.
    pub(crate) t: u64,
}

impl ParamGroup {
    pub(crate) fn new(nets: &[&Mlp]) -> Self {
        let (mut names, mut vars, mut moments, mut segments) = (vec![], vec![], vec![], vec![]);
        for net in nets {
            for (n, v) in net.vars() {
                moments.push(Moments::zeros(v.elem_count()));
                names.push(n);
                vars.push(v.clone());
                let segs = net.dims().segments();
                segments.push(
                    segs.into_iter()
                        .map(|(s, r, _)| (format!("{}.{s}", net.name()), r))
                        .collect(),
                );
            }
        }
        Self {
            names,
            segments,
            vars,
            moments,
            t: 0,
        }
    }

    /// Advances the step count and returns the coefficients of that step.
    pub(crate) fn next_coeffs(&mut self, lr: f32) -> AdamCoeffs {
        self.t += 1;
        let t = self.t as i32;
        AdamCoeffs {
            lr,
            beta1: ADAM_BETA1,
            beta2: ADAM_BETA2,
            eps: ADAM_EPS,
            bc1: 1.0 - ADAM_BETA1.powi(t),
            bc2: 1.0 - ADAM_BETA2.powi(t),
        }
    }

    /// One Adam step on every parameter; a parameter the loss did not reach is an error.
    pub(crate) fn step(&mut self, grads: &GradStore, lr: f32) -> Result<(), Error> {
        let c = self.next_coeffs(lr);
        for ((v, m), n) in self.vars.iter().zip(&mut self.moments).zip(&self.names) {
            adam_var(v, m, n, &[grads], c)?;
        }
        Ok(())
    }

    /// L2 norm of the gradient of each parameter block (every weight matrix, bias, gamma
    /// and beta separately); 0 when the loss did not reach it.
    pub(crate) fn grad_norms(&self, grads: &GradStore) -> Result<Vec<(String, f32)>, Error> {
        let mut out = vec![];
        for (v, segs) in self.vars.iter().zip(&self.segments) {
            let g = match grads.get(v.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                None => vec![0.0; v.elem_count()],
            };
            for (name, r) in segs {
                let h = r.len() / 3;
                // LayerNorm blocks hold three parameters: report each.
                if name.ends_with(".ln") {
                    for (i, part) in ["bias", "gamma", "beta"].iter().enumerate() {
                        let s = &g[r.start + i * h..r.start + (i + 1) * h];
                        out.push((
                            format!("{name}.{part}"),
                            s.iter().map(|x| x * x).sum::<f32>().sqrt(),
                        ));
                    }
                } else {
                    out.push((
                        name.clone(),
                        g[r.clone()].iter().map(|x| x * x).sum::<f32>().sqrt(),
                    ));
                }
            }
        }
        Ok(out)
    }
}

/// Adam on one parameter with the sum of its gradients in `grads` (the batch halves of a
/// split update); a parameter the loss did not reach is an error.
pub(crate) fn adam_var(
    v: &Var,
    m: &mut Moments,
    name: &str,
    grads: &[&GradStore],
    c: AdamCoeffs,
) -> Result<(), Error> {
    fn get<'g>(g: &'g GradStore, v: &Var, name: &str) -> Result<&'g Tensor, Error> {
        g.get(v.as_tensor())
            .ok_or_else(|| Error::MissingGradient(name.to_string()))
    }
    let get = |g| get(g, v, name);
    match grads {
        [g] => ops::adam_step(v.as_tensor(), get(g)?, m, c)?,
        [g0, g1] => ops::adam_step_sum(v.as_tensor(), get(g0)?, get(g1)?, m, c)?,
        _ => return Err(Error::Config("adam: one or two gradient stores".into())),
    }
    Ok(())
}

/// All networks of a learner. Which exist depends on the method (Sirius has no critics,
/// IBRL adds a behaviour-cloned policy `bc`).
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
    /// Pessimistic exploration's score: `min_m` of the mean of the atoms with tau <= tau_th.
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

/// Batch fields as tensors plus the method's rewards.
pub(crate) struct BatchTensors {
    pub(crate) b: usize,
    pub(crate) s: Tensor,
    pub(crate) a: Tensor,
    pub(crate) s2: Tensor,
    /// Reward of the continuous critics, by the method's reward rule.
    pub(crate) r: Vec<f32>,
    /// Reward of the discrete critic: `r` minus the gripper-change penalty.
    pub(crate) r_grip: Vec<f32>,
    pub(crate) done: Vec<f32>,
    pub(crate) grip: Vec<u32>,
    pub(crate) flags: Vec<u32>,
}

impl BatchTensors {
    /// Rows `start..start + len` (a contiguous view of the tensors).
    pub(crate) fn rows(&self, start: usize, len: usize) -> Result<Self, Error> {
        let r = start..start + len;
        Ok(Self {
            b: len,
            s: self.s.narrow(0, start, len)?,
            a: self.a.narrow(0, start, len)?,
            s2: self.s2.narrow(0, start, len)?,
            r: self.r[r.clone()].to_vec(),
            r_grip: self.r_grip[r.clone()].to_vec(),
            done: self.done[r.clone()].to_vec(),
            grip: self.grip[r.clone()].to_vec(),
            flags: self.flags[r].to_vec(),
        })
    }
}

/// One half of a split update's batch with its rows of the noise.
struct Half {
    bt: BatchTensors,
    eps2: Tensor,
    eps: Tensor,
    /// Share of the batch's rows.
    frac: f64,
}

/// One parameter's Adam step in a split update: the parameter, its moments, its name, the
/// Polyak target network, the step's coefficients, and the two halves' gradients.
type AdamJob<'a> = (
    &'a Var,
    &'a mut Moments,
    &'a str,
    &'a Mlp,
    AdamCoeffs,
    [&'a GradStore; 2],
);

/// What [`Agent::half_critics`] hands to the rest of a split update.
struct HalfCritics {
    critic_loss: f32,
    critic_grads: GradStore,
    gripper_loss: f32,
    grip_grads: Option<GradStore>,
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
        let has_critics = cfg.method != Method::Sirius;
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
        let bc = if cfg.method == Method::Ibrl {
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

    // -----------------------------------------------------------------------------------------
    // Rewards
    // -----------------------------------------------------------------------------------------

    /// The paper's reward (Problem Formulation): the task reward, -1 on a safety violation and
    /// -1 on the transition before an intervention. HIL-SERL and RLIF use their own rules.
    pub(crate) fn reward(&self, r: f32, f: u32) -> f32 {
        match self.cfg.method {
            Method::HilSerl => hil_serl::reward(&self.cfg, r, f),
            // The same reward without the intervention penalty.
            Method::Gains if !self.cfg.ablation.intervention_penalty => {
                hil_serl::reward(&self.cfg, r, f)
            }
            Method::Rlif => rlif::reward(&self.cfg, r, f),
            _ => paper_reward(&self.cfg, r, f),
        }
    }

    pub(crate) fn tensors(&self, batch: &Batch) -> Result<BatchTensors, Error> {
        let (o, a) = (self.cfg.obs_dim, self.cfg.act_dim);
        let b = batch.len();
        if b == 0
            || batch.obs.len() != b * o
            || batch.next_obs.len() != b * o
            || batch.act.len() != b * a
            || batch.done.len() != b
            || batch.gripper.len() != b
            || batch.flags.len() != b
        {
            return Err(Error::Input(format!(
                "batch of {b} does not match obs {o} / act {a}"
            )));
        }
        if let Some(&g) = batch
            .gripper
            .iter()
            .find(|&&g| g as usize >= self.cfg.gripper_actions.max(1))
        {
            return Err(Error::Input(format!("gripper action {g} out of range")));
        }
        let dev = Device::Cpu;
        let norm = |x: &[f32]| {
            let mut v = Vec::with_capacity(x.len());
            self.cfg.normalize_obs(x, &mut v);
            v
        };
        let r: Vec<f32> = batch
            .reward
            .iter()
            .zip(&batch.flags)
            .map(|(&r, &f)| self.reward(r, f))
            .collect();
        let r_grip = r
            .iter()
            .zip(&batch.flags)
            .map(|(&r, &f)| {
                if f & flags::GRIPPER_CHANGED != 0 {
                    r - self.cfg.gripper_change_penalty
                } else {
                    r
                }
            })
            .collect();
        Ok(BatchTensors {
            b,
            s: Tensor::from_vec(norm(&batch.obs), (b, o), &dev)?,
            a: Tensor::from_slice(&batch.act, (b, a), &dev)?,
            s2: Tensor::from_vec(norm(&batch.next_obs), (b, o), &dev)?,
            r,
            r_grip,
            done: batch.done.clone(),
            grip: batch.gripper.clone(),
            flags: batch.flags.clone(),
        })
    }

    pub(crate) fn noise(&mut self, rows: usize) -> Result<Tensor, Error> {
        let mut e = vec![0.0f32; rows * self.cfg.act_dim];
        normal_fill(&mut self.rng, &mut e);
        Ok(Tensor::from_vec(e, (rows, self.cfg.act_dim), &Device::Cpu)?)
    }

    /// `(a, log pi(a|s))` with `a ~ pi(.|s)` reparameterised: `[B, A]` and `[B]`.
    pub(crate) fn sample_actions(&mut self, s: &Tensor) -> Result<(Tensor, Tensor), Error> {
        let eps = self.noise(s.dim(0)?)?;
        self.sample_with(s, &eps)
    }

    /// As [`Agent::sample_actions`] with given standard-normal noise `eps: [B, A]`.
    pub(crate) fn sample_with(&self, s: &Tensor, eps: &Tensor) -> Result<(Tensor, Tensor), Error> {
        let ap = ops::tanh_gaussian(&self.nets.actor.forward(s)?, eps)?;
        let a = self.cfg.act_dim;
        Ok((ap.narrow(1, 0, a)?, ap.narrow(1, a, 1)?.squeeze(1)?))
    }

    // -----------------------------------------------------------------------------------------
    // Critic step
    // -----------------------------------------------------------------------------------------

    /// Target critics' atoms `[B, M * atoms]` at `(s, a)`.
    pub(crate) fn target_atoms(&self, s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
        critic_atoms(&self.nets.critics_t, s, a)
    }

    /// Bellman targets `y`: `[B, M*K - d]` for quantile critics (Eq. tqc_Q with the terminal
    /// mask and the entropy term the paper omits for clarity), `[B, 1]` for scalar critics
    /// (clipped double Q). The next action comes from the method's target policy.
    pub(crate) fn critic_target(&mut self, bt: &BatchTensors) -> Result<Tensor, Error> {
        let (a2, lp2) = match self.cfg.method {
            Method::Ibrl => ibrl::target_action(self, &bt.s2)?,
            _ => self.sample_actions(&bt.s2)?,
        };
        self.critic_target_from(bt, &a2, &lp2)
    }

    /// [`Agent::critic_target`] for a given next action `a2` and its `log pi` `lp2`.
    pub(crate) fn critic_target_from(
        &self,
        bt: &BatchTensors,
        a2: &Tensor,
        lp2: &Tensor,
    ) -> Result<Tensor, Error> {
        // AWAC's critic is a plain Q-function: no entropy bonus in its target.
        let alpha = if self.cfg.method == Method::Awac {
            0.0
        } else {
            self.alpha()
        };
        let z = self
            .target_atoms(&bt.s2, a2)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let lp2 = lp2.to_vec1::<f32>()?;
        let mk = self.cfg.critics * self.cfg.atoms();
        let (y, width) = if self.cfg.distributional() {
            let keep = self.cfg.kept_atoms();
            (
                truncated_targets(&z, mk, keep, &bt.r, &bt.done, &lp2, alpha, self.cfg.gamma),
                keep,
            )
        } else {
            (
                clipped_double_q_targets(&z, mk, &bt.r, &bt.done, &lp2, alpha, self.cfg.gamma),
                1,
            )
        };
        Ok(Tensor::from_vec(y, (bt.b, width), &Device::Cpu)?)
    }

    /// Quantile critics: the reward-scaled quantile Huber loss (Eq. critic_loss, kappa = R).
    /// Scalar critics: mean squared TD error over the ensemble.
    pub(crate) fn critic_loss(&self, bt: &BatchTensors, y: &Tensor) -> Result<Tensor, Error> {
        let z = critic_atoms(&self.nets.critics, &bt.s, &bt.a)?;
        if self.cfg.distributional() {
            Ok(ops::quantile_huber(
                &z,
                y,
                self.cfg.atoms(),
                self.cfg.kappa(),
            )?)
        } else {
            Ok(z.broadcast_sub(y)?.sqr()?.mean_all()?)
        }
    }

    // -----------------------------------------------------------------------------------------
    // Discrete (gripper) critic step
    // -----------------------------------------------------------------------------------------

    /// Double DQN (Eq. ddqn_q_loss): `y = r + gamma (1 - done) Q_target(s', argmax_a Q(s', a))`,
    /// loss `mean (Q(s, g) - y)^2`, with -0.05 in `r` when the gripper state changed.
    pub(crate) fn gripper_loss(&self, bt: &BatchTensors) -> Result<Option<Tensor>, Error> {
        let (Some(g), Some(gt)) = (&self.nets.grip, &self.nets.grip_t) else {
            return Ok(None);
        };
        let n = self.cfg.gripper_actions;
        let q_online = g.forward(&bt.s2)?.flatten_all()?.to_vec1::<f32>()?;
        let q_target = gt.forward(&bt.s2)?.flatten_all()?.to_vec1::<f32>()?;
        let y = double_dqn_targets(
            &q_online,
            &q_target,
            n,
            &bt.r_grip,
            &bt.done,
            self.cfg.gamma,
        );
        let y = Tensor::from_vec(y, bt.b, &Device::Cpu)?;
        let q = g.forward(&bt.s)?;
        let onehot = one_hot(&bt.grip, n)?;
        let q_sa = (q * onehot)?.sum(1)?;
        Ok(Some((q_sa - y)?.sqr()?.mean_all()?))
    }

    // -----------------------------------------------------------------------------------------
    // Actor and temperature
    // -----------------------------------------------------------------------------------------

    /// `Q_min(s, a) = min_m (1/K) sum_k z_k^m(s, a)`: `[B]`.
    /// The critics are constants here: gradients flow only into `a`.
    pub(crate) fn q_min(&self, s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
        q_min_of(&self.nets.critics, s, a)
    }

    /// The Q of the SAC actor loss: [`Agent::q_min`], or under `actor_min = false` the mean
    /// over the critics, `(1/MK) sum_m sum_k z_k^m(s, a)` (TQC).
    pub(crate) fn q_actor(&self, s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
        if self.cfg.ablation.actor_min {
            return self.q_min(s, a);
        }
        let means = critic_means_frozen(&self.nets.critics, s, a)?;
        let m = means.len() as f64;
        Ok((Tensor::stack(&means, 0)?.sum(0)? / m)?)
    }

    /// Eq. actor loss: `E_s[alpha log pi(a_pi|s) - Q_min(s, a_pi)]`. Returns the loss and
    /// the batch's log pi (detached) for the temperature step.
    pub(crate) fn sac_actor_loss(
        &mut self,
        bt: &BatchTensors,
    ) -> Result<(Tensor, Vec<f32>), Error> {
        let (a_pi, lp) = self.sample_actions(&bt.s)?;
        let q = self.q_actor(&bt.s, &a_pi)?;
        let loss = ((&lp * self.alpha() as f64)? - q)?.mean_all()?;
        Ok((loss, lp.to_vec1::<f32>()?))
    }

    /// SAC's temperature loss `-log alpha (log pi + target_entropy)`: its gradient wrt
    /// log alpha is `-mean(log pi + target_entropy)`, stepped with Adam like the peer.
    pub(crate) fn temperature_step(&mut self, log_pi: &[f32]) {
        let h = self.cfg.target_entropy();
        let g = -(log_pi.iter().map(|&l| (l + h) as f64).sum::<f64>() / log_pi.len().max(1) as f64)
            as f32;
        self.alpha_t += 1;
        let t = self.alpha_t as i32;
        let (m, v) = (&mut self.alpha_moments.m[0], &mut self.alpha_moments.v[0]);
        *m = ADAM_BETA1 * *m + (1.0 - ADAM_BETA1) * g;
        *v = ADAM_BETA2 * *v + (1.0 - ADAM_BETA2) * g * g;
        let mhat = *m / (1.0 - ADAM_BETA1.powi(t));
        let vhat = *v / (1.0 - ADAM_BETA2.powi(t));
        self.log_alpha -= self.cfg.learning_rate * mhat / (vhat.sqrt() + ADAM_EPS);
    }

    /// `target <- target + tau (online - target)` for the critics and the gripper critic.
    pub(crate) fn polyak(&self) -> Result<(), Error> {
        let tau = self.cfg.polyak_tau;
        let mut pairs: Vec<(&Mlp, &Mlp)> =
            self.nets.critics_t.iter().zip(&self.nets.critics).collect();
        if let (Some(gt), Some(g)) = (&self.nets.grip_t, &self.nets.grip) {
            pairs.push((gt, g));
        }
        for (t, o) in pairs {
            for ((_, tv), (_, ov)) in t.vars().into_iter().zip(o.vars()) {
                ops::polyak(tv.as_tensor(), ov.as_tensor(), tau)?;
            }
        }
        Ok(())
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
        let lr = self.cfg.learning_rate;
        self.invalidate_policy();
        let mut st = UpdateStats::default();
        if self.cfg.method == Method::Sirius {
            st = sirius::update(self, &bt)?;
            self.counters.updates += 1;
            return Ok(st);
        }
        if self.splits_update(bt.b) {
            st = self.update_split(&bt)?;
            self.counters.updates += 1;
            return Ok(st);
        }
        // 1. critics
        let y = self.critic_target(&bt)?;
        st.target_mean = y.mean_all()?.to_scalar::<f32>()?;
        let closs = self.critic_loss(&bt, &y)?;
        st.critic_loss = closs.to_scalar::<f32>()?;
        let grads = closs.backward()?;
        self.opt_critic.step(&grads, lr)?;
        // 2. discrete critic
        if let Some(gl) = self.gripper_loss(&bt)? {
            st.gripper_loss = gl.to_scalar::<f32>()?;
            let grads = gl.backward()?;
            if let Some(opt) = &mut self.opt_grip {
                opt.step(&grads, lr)?;
            }
        }
        if !self.critic_only() {
            // 3. actor (AWAC: advantage-weighted; IBRL: SAC actor beside its BC policy)
            let (aloss, log_pi) = match self.cfg.method {
                Method::Awac => awac::actor_loss(self, &bt)?,
                _ => self.sac_actor_loss(&bt)?,
            };
            st.actor_loss = aloss.to_scalar::<f32>()?;
            let grads = aloss.backward()?;
            self.opt_actor.step(&grads, lr)?;
            // 4. temperature (AWAC has none)
            if self.cfg.method != Method::Awac {
                self.temperature_step(&log_pi);
            }
            st.log_pi = log_pi.iter().sum::<f32>() / log_pi.len().max(1) as f32;
        }
        st.alpha = self.alpha();
        // 5. target networks
        self.polyak()?;
        self.counters.updates += 1;
        Ok(st)
    }

    /// Whether this update trains the critics alone (`actor_every`): all but every
    /// `actor_every`-th update, counted from the update counter (so a resumed learner keeps
    /// the phase).
    fn critic_only(&self) -> bool {
        let k = u64::from(self.cfg.actor_every.max(1));
        k > 1 && !(self.counters.updates + 1).is_multiple_of(k)
    }

    /// Whether [`Agent::update`] takes [`Agent::update_split`]: two or more threads, and a
    /// method whose update is the SAC/GAINS one (AWAC, IBRL and Sirius stay serial).
    pub(crate) fn splits_update(&self, rows: usize) -> bool {
        !self.force_serial
            && crate::threads() >= 2
            && rows >= 2
            && matches!(
                self.cfg.method,
                Method::Gains | Method::HilSerl | Method::Rlif
            )
    }

    /// The update of [`Agent::update`] on two threads: each half of the batch runs the
    /// critic, gripper and actor losses on its own core with single-threaded kernels, and the
    /// halves' gradients are summed into the same Adam steps. Same math as the serial update:
    /// every loss is a mean over rows, so each half's loss is weighted by its share of the
    /// rows, and the noise is drawn in the serial order; only float summation order differs.
    /// Barriers: after the critic/gripper gradients, after their Adam + Polyak (the actor
    /// loss reads the updated critics, as in the serial update), after the actor gradients.
    pub(crate) fn update_split(&mut self, bt: &BatchTensors) -> Result<UpdateStats, Error> {
        let (b, lr) = (bt.b, self.cfg.learning_rate);
        let eps2 = self.noise(b)?;
        let eps = self.noise(b)?;
        let cut = b.div_ceil(2);
        let half = |start: usize, len: usize| -> Result<Half, Error> {
            Ok(Half {
                bt: bt.rows(start, len)?,
                eps2: eps2.narrow(0, start, len)?,
                eps: eps.narrow(0, start, len)?,
                frac: len as f64 / b as f64,
            })
        };
        let (h0, h1) = (half(0, cut)?, half(cut, b - cut)?);
        // 1-2. critic and gripper gradients of each half.
        let this = &*self;
        let (c0, c1) = crate::pair::join(|| this.half_critics(&h0), || this.half_critics(&h1));
        let (c0, c1) = (c0?, c1?);
        let mut st = UpdateStats {
            critic_loss: c0.critic_loss + c1.critic_loss,
            gripper_loss: c0.gripper_loss + c1.gripper_loss,
            ..Default::default()
        };
        // Adam on the critics and the gripper critic, then their Polyak steps (the targets
        // are not read again in this update), parameters dealt alternately to the threads.
        let cc = self.opt_critic.next_coeffs(lr);
        let mut jobs: Vec<AdamJob> = vec![];
        for (((v, m), n), t) in self
            .opt_critic
            .vars
            .iter()
            .zip(&mut self.opt_critic.moments)
            .zip(&self.opt_critic.names)
            .zip(&self.nets.critics_t)
        {
            jobs.push((v, m, n, t, cc, [&c0.critic_grads, &c1.critic_grads]));
        }
        if let (Some(opt), Some(gt), Some(g0), Some(g1)) = (
            &mut self.opt_grip,
            &self.nets.grip_t,
            &c0.grip_grads,
            &c1.grip_grads,
        ) {
            let gc = opt.next_coeffs(lr);
            for ((v, m), n) in opt.vars.iter().zip(&mut opt.moments).zip(&opt.names) {
                jobs.push((v, m, n, gt, gc, [g0, g1]));
            }
        }
        let tau = self.cfg.polyak_tau;
        let (mut ja, mut jb) = (vec![], vec![]);
        for (i, j) in jobs.into_iter().enumerate() {
            if i % 2 == 0 { ja.push(j) } else { jb.push(j) }
        }
        let run = |js: Vec<AdamJob>| {
            for (v, m, n, t, c, g) in js {
                adam_var(v, m, n, &g, c)?;
                ops::polyak(t.theta().as_tensor(), v.as_tensor(), tau)?;
            }
            Ok::<(), Error>(())
        };
        let (ra, rb) = crate::pair::join(|| run(ja), || run(jb));
        ra?;
        rb?;
        if !self.critic_only() {
            // 3. actor gradients of each half at the updated critics.
            let this = &*self;
            let (a0, a1) = crate::pair::join(|| this.half_actor(&h0), || this.half_actor(&h1));
            let (a0, a1) = (a0?, a1?);
            let ac = self.opt_actor.next_coeffs(lr);
            for ((v, m), n) in self
                .opt_actor
                .vars
                .iter()
                .zip(&mut self.opt_actor.moments)
                .zip(&self.opt_actor.names)
            {
                adam_var(v, m, n, &[&a0.0, &a1.0], ac)?;
            }
            st.actor_loss = a0.1 + a1.1;
            // 4. temperature on the whole batch's log pi, in row order.
            let mut log_pi = a0.2;
            log_pi.extend(a1.2);
            self.temperature_step(&log_pi);
            st.log_pi = log_pi.iter().sum::<f32>() / log_pi.len().max(1) as f32;
        }
        st.alpha = self.alpha();
        Ok(st)
    }

    /// One half's critic and gripper gradients (losses weighted by the half's share of the
    /// rows).
    fn half_critics(&self, h: &Half) -> Result<HalfCritics, Error> {
        let bt = &h.bt;
        let (a2, lp2) = self.sample_with(&bt.s2, &h.eps2)?;
        let y = self.critic_target_from(bt, &a2, &lp2)?;
        let closs = (self.critic_loss(bt, &y)? * h.frac)?;
        let critic_loss = closs.to_scalar::<f32>()?;
        let critic_grads = closs.backward()?;
        let (gripper_loss, grip_grads) = match self.gripper_loss(bt)? {
            Some(gl) => {
                let gl = (gl * h.frac)?;
                (gl.to_scalar::<f32>()?, Some(gl.backward()?))
            }
            None => (0.0, None),
        };
        Ok(HalfCritics {
            critic_loss,
            critic_grads,
            gripper_loss,
            grip_grads,
        })
    }

    /// One half's actor gradient (loss weighted by its share), weighted loss, and log pi.
    fn half_actor(&self, h: &Half) -> Result<(GradStore, f32, Vec<f32>), Error> {
        // The actor's sample here, not beside the critic gradients: a critic-only update
        // (`actor_every`) never needs it.
        let (a_pi, lp) = self.sample_with(&h.bt.s, &h.eps)?;
        let q = self.q_actor(&h.bt.s, &a_pi)?;
        let loss = ((((&lp * self.alpha() as f64)? - q)?.mean_all()?) * h.frac)?;
        Ok((
            loss.backward()?,
            loss.to_scalar::<f32>()?,
            lp.to_vec1::<f32>()?,
        ))
    }

    /// Gradient norm of every parameter under the loss that trains it, without stepping
    /// (for the test that every parameter of every network receives a gradient).
    pub fn grad_norms(&mut self, batch: &Batch) -> Result<Vec<(String, f32)>, Error> {
        let bt = self.tensors(batch)?;
        let mut out = vec![];
        if self.cfg.method == Method::Sirius {
            return sirius::grad_norms(self, &bt);
        }
        let y = self.critic_target(&bt)?;
        let g = self.critic_loss(&bt, &y)?.backward()?;
        out.extend(self.opt_critic.grad_norms(&g)?);
        if let (Some(gl), Some(opt)) = (self.gripper_loss(&bt)?, &self.opt_grip) {
            out.extend(opt.grad_norms(&gl.backward()?)?);
        }
        let (aloss, lp) = match self.cfg.method {
            Method::Awac => awac::actor_loss(self, &bt)?,
            _ => self.sac_actor_loss(&bt)?,
        };
        out.extend(self.opt_actor.grad_norms(&aloss.backward()?)?);
        if self.cfg.method != Method::Awac {
            let h = self.cfg.target_entropy();
            out.push((
                "log_alpha".into(),
                (lp.iter().map(|l| l + h).sum::<f32>() / lp.len() as f32).abs(),
            ));
        }
        if let Some(opt) = &self.opt_bc {
            let l = ibrl::bc_loss(self, &bt)?;
            out.extend(opt.grad_norms(&l.backward()?)?);
        }
        Ok(out)
    }

    /// IBRL's behaviour-cloning step (pre-training on intervention/demonstration data).
    pub fn bc_update(&mut self, batch: &Batch) -> Result<f32, Error> {
        let bt = self.tensors(batch)?;
        let loss = ibrl::bc_loss(self, &bt)?;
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
        let z = critic_atoms(&self.nets.critics, &s, &a_t)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let k = self.cfg.atoms();
        let (mut q, mut lo, mut sum) = (f32::INFINITY, f32::INFINITY, 0.0f32);
        let mut lanes = Vec::new();
        for c in z.chunks_exact(k) {
            let m = c.iter().sum::<f32>() / k as f32;
            q = q.min(m);
            sum += m;
            // The policy's own score (one candidate row).
            lower_tail_min(
                c,
                k,
                self.cfg.lower_tail_atoms(),
                &mut lanes,
                std::slice::from_mut(&mut lo),
            );
        }
        let target = if self.cfg.distributional() {
            // The critic step's truncation with r = 0, no discount: the kept pool itself.
            let keep = self.cfg.kept_atoms();
            let y = truncated_targets(&z, z.len(), keep, &[0.0], &[0.0], &[0.0], 0.0, 1.0);
            y.iter().sum::<f32>() / keep as f32
        } else {
            q
        };
        Ok(CriticReadout {
            q,
            lower_tail: lo,
            mean: sum / self.nets.critics.len() as f32,
            target,
        })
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

/// The paper's reward: task reward, -1 on safety violation, -1 before an intervention.
pub(crate) fn paper_reward(_cfg: &AgentConfig, r: f32, f: u32) -> f32 {
    let mut r = r;
    if f & flags::SAFETY_VIOLATION != 0 {
        r -= 1.0;
    }
    if f & flags::PRE_INTERVENTION != 0 {
        r -= 1.0;
    }
    r
}

pub(crate) fn critic_atoms(critics: &[Mlp], s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
    let x = Tensor::cat(&[s, a], 1)?;
    let outs = critics
        .iter()
        .map(|c| c.forward(&x))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Tensor::cat(&outs, 1)?)
}

/// `min_m mean_k z_k^m(s, a)` over the given critics: `[B]`. The critics are frozen (no
/// parameter gradient; the actor loss only needs dQ/da).
pub(crate) fn q_min_of(critics: &[Mlp], s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
    let mut q: Option<Tensor> = None;
    for qm in critic_means_frozen(critics, s, a)? {
        q = Some(match q {
            None => qm,
            Some(p) => p.minimum(&qm)?,
        });
    }
    q.ok_or_else(|| Error::Config("method has no critics".into()))
}

/// `mean_k z_k^m(s, a)` of each critic, frozen (gradients flow only into `a`): M x `[B]`.
fn critic_means_frozen(critics: &[Mlp], s: &Tensor, a: &Tensor) -> Result<Vec<Tensor>, Error> {
    let x = Tensor::cat(&[s, a], 1)?;
    critics
        .iter()
        .map(|c| Ok(c.forward_frozen(&x)?.mean(1)?))
        .collect()
}

/// `log pi(a|s)` of given actions under the tanh-Gaussian head `out: [B, 2A]`: `[B]`
/// (Gaussian density of `atanh(a)` with the tanh change of variables).
pub(crate) fn log_prob_of(out: &Tensor, a: &Tensor, act_dim: usize) -> Result<Tensor, Error> {
    let av = a.flatten_all()?.to_vec1::<f32>()?;
    let (u, jac): (Vec<f32>, Vec<f32>) = av
        .iter()
        .map(|&x| {
            let x = x.clamp(-1.0 + 1e-6, 1.0 - 1e-6);
            (x.atanh(), -(1.0 - x * x + 1e-6).ln() - 0.918_938_5)
        })
        .unzip();
    let shape = a.shape();
    let u = Tensor::from_vec(u, shape, &Device::Cpu)?;
    let jac = Tensor::from_vec(jac, shape, &Device::Cpu)?;
    let mu = out.narrow(1, 0, act_dim)?;
    let ls = out
        .narrow(1, act_dim, act_dim)?
        .clamp(ops::LOG_STD_MIN, ops::LOG_STD_MAX)?;
    let zs = ((u - mu)? * ls.neg()?.exp()?)?;
    let lp = (((zs.sqr()? * -0.5)? - ls)? + jac)?;
    Ok(lp.sum(1)?)
}

pub(crate) fn one_hot(idx: &[u32], n: usize) -> Result<Tensor, Error> {
    let mut v = vec![0.0f32; idx.len() * n];
    for (r, &i) in idx.iter().enumerate() {
        v[r * n + i as usize] = 1.0;
    }
    Ok(Tensor::from_vec(v, (idx.len(), n), &Device::Cpu)?)
}

/// Eq. tqc_Q: per row, sort the M*K target atoms ascending, keep the lowest `keep` = M*K - d,
/// and form `y_j = r + gamma (1 - done) (z_j - alpha log pi(a'|s'))`.
#[allow(clippy::too_many_arguments)]
pub fn truncated_targets(
    z: &[f32],
    mk: usize,
    keep: usize,
    r: &[f32],
    done: &[f32],
    log_pi: &[f32],
    alpha: f32,
    gamma: f32,
) -> Vec<f32> {
    let mut y = Vec::with_capacity(r.len() * keep);
    let mut row = vec![0.0f32; mk];
    for b in 0..r.len() {
        row.copy_from_slice(&z[b * mk..(b + 1) * mk]);
        row.sort_unstable_by(f32::total_cmp);
        let g = gamma * (1.0 - done[b]);
        y.extend(
            row[..keep]
                .iter()
                .map(|&zj| r[b] + g * (zj - alpha * log_pi[b])),
        );
    }
    y
}

/// Scalar critics: `y = r + gamma (1 - done) (min_m Q_target^m - alpha log pi)`.
pub fn clipped_double_q_targets(
    q: &[f32],
    m: usize,
    r: &[f32],
    done: &[f32],
    log_pi: &[f32],
    alpha: f32,
    gamma: f32,
) -> Vec<f32> {
    (0..r.len())
        .map(|b| {
            let qmin = q[b * m..(b + 1) * m]
                .iter()
                .copied()
                .fold(f32::INFINITY, f32::min);
            r[b] + gamma * (1.0 - done[b]) * (qmin - alpha * log_pi[b])
        })
        .collect()
}

/// Double DQN target: the online network picks `argmax_a Q(s', a)`, the target network
/// values it.
pub fn double_dqn_targets(
    q_online: &[f32],
    q_target: &[f32],
    n: usize,
    r: &[f32],
    done: &[f32],
    gamma: f32,
) -> Vec<f32> {
    (0..r.len())
        .map(|b| {
            let row = &q_online[b * n..(b + 1) * n];
            let best = argmax(row);
            r[b] + gamma * (1.0 - done[b]) * q_target[b * n + best]
        })
        .collect()
}

crate::simd::multiversion! {
/// `score[c] = min(score[c], mean of the lower smallest atoms of z[c])` (z: [n][k]), 16
/// candidates at a time: their atoms transposed into lanes and sorted by an odd-even
/// transposition network (k rounds of lane-wise min/max), so 16 sorts are the same vector
/// ops. The sum runs over the sorted atoms in ascending order, as after a sort of each row.
fn lower_tail_min(z: &[f32], k: usize, lower: usize, lanes: &mut Vec<[f32; 16]>, score: &mut [f32]) {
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

fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

// ---------------------------------------------------------------------------------------------
// Policy: the actor-side inference path
// ---------------------------------------------------------------------------------------------

/// Weights a learner publishes to actors (policy, critics for pessimistic exploration, the
/// discrete critic, IBRL's BC policy), versioned by the learner's update count.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyWeights {
    pub version: u64,
    pub actor: MlpWeights,
    pub critics: Vec<MlpWeights>,
    pub grip: Option<MlpWeights>,
    pub bc: Option<MlpWeights>,
}

/// The five header words of a [`PolicyWeights::to_flat`] blob.
struct FlatHeader {
    version: u64,
    critics: usize,
    has_grip: bool,
    has_bc: bool,
}

impl FlatHeader {
    /// Words before the first network's parameters.
    const LEN: usize = 5;

    /// `[version_lo, version_hi, n_critics, has_grip, has_bc]` as f32 bit patterns.
    fn words(&self) -> [f32; Self::LEN] {
        [
            f32::from_bits(self.version as u32),
            f32::from_bits((self.version >> 32) as u32),
            f32::from_bits(self.critics as u32),
            f32::from_bits(self.has_grip as u32),
            f32::from_bits(self.has_bc as u32),
        ]
    }

    fn parse(v: &[f32]) -> Result<Self, Error> {
        if v.len() < Self::LEN {
            return Err(Error::Input("policy weights: too short".into()));
        }
        Ok(Self {
            version: v[0].to_bits() as u64 | ((v[1].to_bits() as u64) << 32),
            critics: v[2].to_bits() as usize,
            has_grip: v[3].to_bits() == 1,
            has_bc: v[4].to_bits() == 1,
        })
    }
}

impl PolicyWeights {
    /// Flattens into one f32 slice for a shared-memory weights channel:
    /// `[version_lo, version_hi, n_critics, has_grip, has_bc]` (as f32 bit patterns) then each
    /// network's `theta` in the order actor, critics, grip, bc. Dimensions are not stored:
    /// both sides build them from the same config.
    pub fn to_flat(&self) -> Vec<f32> {
        let mut v = FlatHeader {
            version: self.version,
            critics: self.critics.len(),
            has_grip: self.grip.is_some(),
            has_bc: self.bc.is_some(),
        }
        .words()
        .to_vec();
        v.extend_from_slice(&self.actor.theta);
        for c in &self.critics {
            v.extend_from_slice(&c.theta);
        }
        for n in self.grip.iter().chain(self.bc.iter()) {
            v.extend_from_slice(&n.theta);
        }
        v
    }

    /// Inverse of [`PolicyWeights::to_flat`] for an agent built from `cfg`.
    pub fn from_flat(cfg: &AgentConfig, v: &[f32]) -> Result<Self, Error> {
        let bad = |m: &str| Error::Input(format!("policy weights: {m}"));
        let hdr = FlatHeader::parse(v)?;
        let (o, a, h) = (cfg.obs_dim, cfg.act_dim, cfg.hidden);
        let dims = |inp, out| crate::nn::MlpDims {
            inp,
            hidden: h,
            out,
        };
        let mut at = FlatHeader::LEN;
        let mut next = |d: crate::nn::MlpDims| -> Result<MlpWeights, Error> {
            let end = at + d.len();
            let s = v
                .get(at..end)
                .ok_or_else(|| bad("too short for the config's shapes"))?;
            at = end;
            MlpWeights::from_theta(d, s.to_vec())
        };
        let actor = next(dims(o, 2 * a))?;
        let critics = (0..hdr.critics)
            .map(|_| next(dims(o + a, cfg.atoms())))
            .collect::<Result<Vec<_>, _>>()?;
        let grip = if hdr.has_grip {
            Some(next(dims(o, cfg.gripper_actions))?)
        } else {
            None
        };
        let bc = if hdr.has_bc {
            Some(next(dims(o, a))?)
        } else {
            None
        };
        if at != v.len() {
            return Err(bad("longer than the config's shapes"));
        }
        Ok(Self {
            version: hdr.version,
            actor,
            critics,
            grip,
            bc,
        })
    }
}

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
enum Selection {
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
        let selection = match cfg.method {
            Method::Gains if cfg.ablation.pessimistic_exploration => Selection::Pessimistic,
            Method::Ibrl => Selection::Ibrl,
            _ => Selection::Single,
        };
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
            lanes: vec![[0.0; 16]; cfg.atoms()],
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
    /// exploration); IBRL and the other baselines as in [`Selection`]. Eval: `tanh(mu)`.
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
            let bc = self
                .w
                .bc
                .as_ref()
                .ok_or_else(|| Error::Config("IBRL policy without BC weights".into()))?;
            // The BC action lands in the second candidate's row (its tanh in place).
            let row = &mut self.x[oa..2 * oa];
            row[..o].copy_from_slice(obs);
            bc.forward(obs, 1, &mut self.scratch, &mut row[o..]);
            row[o..].iter_mut().for_each(|v| *v = v.tanh());
        }
        self.score_candidates(n);
        let best = argmax(&self.score[..n]);
        action.copy_from_slice(&self.x[best * oa + o..(best + 1) * oa]);
        Ok(gripper)
    }

    /// `score[c] = min_m mean(sort(z^m(s, a_c))[..lower])`.
    fn score_candidates(&mut self, n: usize) {
        let k = self.atoms;
        self.score[..n].fill(f32::INFINITY);
        for ((c, z), h) in self
            .w
            .critics
            .iter()
            .zip(&mut self.z)
            .zip(&self.critics_hidden)
        {
            // Every candidate row starts with the same observation.
            c.forward_with(&self.x, n, &mut self.scratch, z, h, self.obs_dim);
            lower_tail_min(
                &z[..n * k],
                k,
                self.lower,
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
