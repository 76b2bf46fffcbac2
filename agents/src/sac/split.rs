//! The shared update on two threads ([`Agent::update_split`]): the batch in halves, one per
//! core, their gradients summed into the same Adam steps.

use candle_core::{Tensor, Var, backprop::GradStore};

use super::optim::adam_var;
use super::{Agent, BatchTensors, UpdateStats};
use crate::Error;
use crate::nn::Mlp;
use crate::ops::{self, AdamCoeffs, Moments};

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
    /// Mean of the half's Bellman targets, weighted by its share of the rows.
    target_mean: f32,
    critic_grads: GradStore,
    gripper_loss: f32,
    grip_grads: Option<GradStore>,
}

impl Agent {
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
            target_mean: c0.target_mean + c1.target_mean,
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
        let target_mean = y.mean_all()?.to_scalar::<f32>()? * h.frac as f32;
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
            target_mean,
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
        let loss = (self.actor_objective(&h.bt, &a_pi, &lp)? * h.frac)?;
        Ok((
            loss.backward()?,
            loss.to_scalar::<f32>()?,
            lp.to_vec1::<f32>()?,
        ))
    }
}
