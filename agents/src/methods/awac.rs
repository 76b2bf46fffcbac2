//! AWAC (Nair et al., "AWAC: Accelerating Online Reinforcement Learning with Offline
//! Datasets", 2020).
//!
//! Twin scalar critics trained by TD with `a' ~ pi(.|s')` and no entropy bonus; the actor is
//! an advantage-weighted regression onto buffer actions:
//! `L = -E[ exp(A(s, a) / beta) log pi(a | s) ]`, `A(s, a) = Q_min(s, a) - Q_min(s, a_pi)`,
//! the weight clipped at `max_weight` (as common implementations do). No temperature.

use candle_core::Tensor;

use crate::Error;
use crate::sac::{Agent, Algorithm, BatchTensors, log_prob_of};

#[derive(Debug)]
pub struct Awac;

impl Algorithm for Awac {
    fn entropy_in_target(&self) -> bool {
        false
    }

    fn learns_temperature(&self) -> bool {
        false
    }

    /// The advantage-weighted loss, and `log pi` of fresh samples (a diagnostic only).
    fn actor_loss(
        &self,
        agent: &mut Agent,
        bt: &BatchTensors,
    ) -> Result<(Tensor, Vec<f32>), Error> {
        let cfg = &agent.config().awac;
        let (beta, max_weight) = (cfg.beta as f64, cfg.max_weight);
        let (a_pi, lp) = agent.sample_actions(&bt.s)?;
        let v = agent.q_min(&bt.s, &a_pi.detach())?.detach();
        let q = agent.q_min(&bt.s, &bt.a)?.detach();
        let w = ((q - v)? / beta)?.exp()?.clamp(0.0, max_weight)?;
        let out = agent.nets().actor.forward(&bt.s)?;
        let logp = log_prob_of(&out, &bt.a, agent.config().act_dim)?;
        let loss = (w * logp)?.mean_all()?.neg()?;
        Ok((loss, lp.to_vec1::<f32>()?))
    }

    fn splits(&self) -> bool {
        false
    }
}
