//! AWAC (Nair et al., "AWAC: Accelerating Online Reinforcement Learning with Offline
//! Datasets", 2020).
//!
//! Twin scalar critics trained by TD with `a' ~ pi(.|s')` and no entropy bonus; the actor is
//! an advantage-weighted regression onto buffer actions:
//! `L = -E[ exp(A(s, a) / beta) log pi(a | s) ]`, `A(s, a) = Q_min(s, a) - Q_min(s, a_pi)`,
//! the weight clipped at `max_weight` (as common implementations do). No temperature.

use candle_core::Tensor;

use crate::Error;
use crate::gains::{Agent, BatchTensors, log_prob_of};

/// Returns the actor loss and log pi of fresh samples (a diagnostic only; AWAC has no
/// temperature step).
pub(crate) fn actor_loss(
    agent: &mut Agent,
    bt: &BatchTensors,
) -> Result<(Tensor, Vec<f32>), Error> {
    let beta = agent.cfg.awac.beta as f64;
    let (a_pi, lp) = agent.sample_actions(&bt.s)?;
    let v = agent.q_min(&bt.s, &a_pi.detach())?.detach();
    let q = agent.q_min(&bt.s, &bt.a)?.detach();
    let w = ((q - v)? / beta)?
        .exp()?
        .clamp(0.0, agent.cfg.awac.max_weight)?;
    let out = agent.nets.actor.forward(&bt.s)?;
    let logp = log_prob_of(&out, &bt.a, agent.cfg.act_dim)?;
    let loss = (w * logp)?.mean_all()?.neg()?;
    Ok((loss, lp.to_vec1::<f32>()?))
}
