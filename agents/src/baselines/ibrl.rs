//! IBRL (Hu et al., "Imitation Bootstrapped Reinforcement Learning", RSS 2024).
//!
//! A behaviour-cloned policy `mu_bc` (trained on intervention/demonstration data with
//! [`crate::gains::Agent::bc_update`], then used frozen) proposes an action beside the RL actor:
//! - acting: execute whichever of `{a_rl ~ pi(s), mu_bc(s)}` has the higher `Q_min`
//!   (see `Policy::act`);
//! - bootstrapping: `y = r + gamma (1 - done) max(Q'_min(s', a_rl'), Q'_min(s', mu_bc(s')))`
//!   with the target critics. As in IBRL's TD3 backbone the target carries no entropy term;
//!   the RL actor itself is our SAC actor.

use candle_core::{Device, Tensor};

use crate::Error;
use crate::buffer::flags;
use crate::gains::{Agent, BatchTensors, q_min_of};

/// The next action for the target and a zero log pi (no entropy in IBRL's target): per row,
/// the RL sample or the BC action, whichever the target critics value more.
pub(crate) fn target_action(agent: &mut Agent, s2: &Tensor) -> Result<(Tensor, Tensor), Error> {
    let (a_rl, _) = agent.sample_actions(s2)?;
    let bc = agent
        .nets
        .bc
        .as_ref()
        .ok_or_else(|| Error::Config("IBRL without BC policy".into()))?;
    let a_bc = bc.forward(s2)?.tanh()?;
    let q_rl = q_min_of(&agent.nets.critics_t, s2, &a_rl)?;
    let q_bc = q_min_of(&agent.nets.critics_t, s2, &a_bc)?;
    let pick_bc = q_bc
        .gt(&q_rl)?
        .to_dtype(candle_core::DType::F32)?
        .unsqueeze(1)?;
    let a = (a_bc.broadcast_mul(&pick_bc)? + a_rl.broadcast_mul(&(1.0 - pick_bc)?)?)?.detach();
    let b = s2.dim(0)?;
    Ok((a, Tensor::zeros(b, candle_core::DType::F32, &Device::Cpu)?))
}

/// Behaviour cloning: mean squared error between `tanh(bc(s))` and the human/demo actions of
/// the batch (all rows when the batch holds none).
pub(crate) fn bc_loss(agent: &Agent, bt: &BatchTensors) -> Result<Tensor, Error> {
    let bc = agent
        .nets
        .bc
        .as_ref()
        .ok_or_else(|| Error::Config("IBRL without BC policy".into()))?;
    let human = |f: u32| f & (flags::INTERVENTION | flags::DEMO) != 0;
    let any = bt.flags.iter().any(|&f| human(f));
    let mask: Vec<f32> = bt
        .flags
        .iter()
        .map(|&f| if !any || human(f) { 1.0 } else { 0.0 })
        .collect();
    let n: f32 = mask.iter().sum();
    let mask = Tensor::from_vec(mask, (bt.b, 1), &Device::Cpu)?;
    let err = (bc.forward(&bt.s)?.tanh()? - &bt.a)?
        .sqr()?
        .broadcast_mul(&mask)?;
    Ok((err.sum_all()? / (n as f64 * agent.cfg.act_dim as f64))?)
}
