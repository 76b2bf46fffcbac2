//! The steps of the shared update (the default [`Algorithm::train`]): the batch as tensors
//! with the method's rewards, the critic step, the discrete critic step, the actor and
//! temperature steps and Polyak averaging.

use candle_core::{Device, Tensor};

use super::math::{
    clipped_double_q_targets, critic_atoms, critic_means_frozen, double_dqn_targets, one_hot,
    q_min_of, truncated_targets,
};
use super::optim::{ADAM_BETA1, ADAM_BETA2, ADAM_EPS};
use super::{Agent, Group, Steps, UpdateStats};
use crate::Error;
use crate::buffer::{Batch, flags};
use crate::nn::{Mlp, normal_fill};
use crate::ops;

/// Batch fields as tensors plus the method's rewards.
pub struct BatchTensors {
    pub b: usize,
    pub s: Tensor,
    pub a: Tensor,
    pub s2: Tensor,
    /// Reward of the continuous critics, by the method's reward rule.
    pub r: Vec<f32>,
    /// Reward of the discrete critic: `r` minus the gripper-change penalty.
    pub r_grip: Vec<f32>,
    pub done: Vec<f32>,
    pub grip: Vec<u32>,
    pub flags: Vec<u32>,
}

impl BatchTensors {
    /// Rows `start..start + len` (a contiguous view of the tensors).
    pub fn rows(&self, start: usize, len: usize) -> Result<Self, Error> {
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

impl Agent {
    // -----------------------------------------------------------------------------------------
    // Rewards
    // -----------------------------------------------------------------------------------------

    /// The continuous critics' reward: the method's rule ([`Algorithm::reward`]).
    pub(crate) fn reward(&self, r: f32, f: u32) -> f32 {
        self.algorithm().reward(&self.cfg, r, f)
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
            // `intervention_ends_episode`: the takeover is a terminal state for the agent.
            done: if self.cfg.intervention_ends_episode {
                batch
                    .done
                    .iter()
                    .zip(&batch.flags)
                    .map(|(&d, &f)| {
                        if f & flags::PRE_INTERVENTION != 0 {
                            1.0
                        } else {
                            d
                        }
                    })
                    .collect()
            } else {
                batch.done.clone()
            },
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
    pub fn sample_actions(&mut self, s: &Tensor) -> Result<(Tensor, Tensor), Error> {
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
        let (a2, lp2) = self.algorithm().target_action(self, &bt.s2)?;
        self.critic_target_from(bt, &a2, &lp2)
    }

    /// [`Agent::critic_target`] for a given next action `a2` and its `log pi` `lp2`.
    pub(crate) fn critic_target_from(
        &self,
        bt: &BatchTensors,
        a2: &Tensor,
        lp2: &Tensor,
    ) -> Result<Tensor, Error> {
        let alpha = if self.algorithm().entropy_in_target() {
            self.alpha()
        } else {
            0.0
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
    pub fn q_min(&self, s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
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
    pub fn sac_actor_loss(&mut self, bt: &BatchTensors) -> Result<(Tensor, Vec<f32>), Error> {
        let (a_pi, lp) = self.sample_actions(&bt.s)?;
        let loss = self.actor_objective(bt, &a_pi, &lp)?;
        Ok((loss, lp.to_vec1::<f32>()?))
    }

    /// The SAC actor's loss for sampled `a_pi` with `log pi` `lp`: Eq. actor loss, plus the
    /// Q-filtered behaviour cloning term when `q_filter_bc > 0`.
    pub(crate) fn actor_objective(
        &self,
        bt: &BatchTensors,
        a_pi: &Tensor,
        lp: &Tensor,
    ) -> Result<Tensor, Error> {
        let q = self.q_actor(&bt.s, a_pi)?;
        let bc = self.q_filter_bc(bt, a_pi, &q)?;
        let loss = ((lp * self.alpha() as f64)? - q)?.mean_all()?;
        Ok(match bc {
            Some(bc) => (loss + bc)?,
            None => loss,
        })
    }

    /// Q-filtered behaviour cloning (Nair et al. 2018, "Overcoming Exploration in RL with
    /// Demonstrations"; not in the GAINS paper): on the operator's rows (intervention or
    /// demonstration) where the critics rate the operator's action above pi's sample,
    /// `q_filter_bc * |a_pi - a|^2`, averaged over the batch. The SAC actor follows its
    /// critics' gradient only locally; this lets it reach an operator's action the critics
    /// prefer but that lies across a valley of Q (hovering against lifting to travel).
    fn q_filter_bc(
        &self,
        bt: &BatchTensors,
        a_pi: &Tensor,
        q_pi: &Tensor,
    ) -> Result<Option<Tensor>, Error> {
        let w = self.cfg.q_filter_bc;
        if w <= 0.0 {
            return Ok(None);
        }
        let q_data = self.q_actor(&bt.s, &bt.a)?.to_vec1::<f32>()?;
        let q_pi = q_pi.detach().to_vec1::<f32>()?;
        let operator = flags::INTERVENTION | flags::DEMO;
        let mask: Vec<f32> = (0..bt.b)
            .map(|i| (bt.flags[i] & operator != 0 && q_data[i] > q_pi[i]) as u32 as f32)
            .collect();
        let mask = Tensor::from_vec(mask, (bt.b, 1), &Device::Cpu)?;
        let d = (a_pi - &bt.a)?.sqr()?.broadcast_mul(&mask)?.sum_all()?;
        Ok(Some((d * (f64::from(w) / bt.b as f64))?))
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

    /// The shared update (module docs of [`crate::sac`]), each loss handed to `steps`.
    pub(crate) fn sac_train(
        &mut self,
        bt: &BatchTensors,
        steps: &mut dyn Steps,
    ) -> Result<UpdateStats, Error> {
        let alg = self.algorithm();
        let mut st = UpdateStats::default();
        // 1. critics
        let y = self.critic_target(bt)?;
        st.target_mean = y.mean_all()?.to_scalar::<f32>()?;
        let closs = self.critic_loss(bt, &y)?;
        st.critic_loss = closs.to_scalar::<f32>()?;
        steps.step(self, Group::Critics, &closs)?;
        // 2. discrete critic
        if let Some(gl) = self.gripper_loss(bt)? {
            st.gripper_loss = gl.to_scalar::<f32>()?;
            steps.step(self, Group::Grip, &gl)?;
        }
        if steps.every_loss() || !self.critic_only() {
            // 3. actor, 4. temperature
            let (aloss, log_pi) = alg.actor_loss(self, bt)?;
            st.actor_loss = aloss.to_scalar::<f32>()?;
            steps.step(self, Group::Actor, &aloss)?;
            if alg.learns_temperature() {
                steps.temperature(self, &log_pi);
            }
            st.log_pi = log_pi.iter().sum::<f32>() / log_pi.len().max(1) as f32;
        }
        st.alpha = self.alpha();
        // 5. target networks
        steps.polyak(self)?;
        Ok(st)
    }
}
