//! IBRL (Hu et al., "Imitation Bootstrapped Reinforcement Learning", RSS 2024).
//!
//! A behaviour-cloned policy `mu_bc` (pre-trained on intervention/demonstration data for
//! `ibrl.bc_pretrain_steps` steps, then used frozen) proposes an action beside the RL actor:
//! - acting: execute whichever of `{a_rl ~ pi(s), mu_bc(s)}` has the higher `Q_min`
//!   ([`Selection::Ibrl`]);
//! - bootstrapping: `y = r + gamma (1 - done) max(Q'_min(s', a_rl'), Q'_min(s', mu_bc(s')))`
//!   with the target critics. As in IBRL's TD3 backbone the target carries no entropy term;
//!   the RL actor itself is the shared SAC actor.

use candle_core::{DType, Device, Tensor};

use crate::Error;
use crate::buffer::flags;
use crate::config::AgentConfig;
use crate::policy::Selection;
use crate::sac::{Agent, Algorithm, BatchTensors, q_min_of};

#[derive(Debug)]
pub struct Ibrl;

impl Algorithm for Ibrl {
    fn has_bc(&self) -> bool {
        true
    }

    fn pretrain_steps(&self, cfg: &AgentConfig) -> u64 {
        cfg.ibrl.bc_pretrain_steps as u64
    }

    fn selection(&self, _cfg: &AgentConfig) -> Selection {
        Selection::Ibrl
    }

    /// Per row, the RL sample or the BC action, whichever the target critics value more,
    /// with a zero `log pi` (no entropy in IBRL's target).
    fn target_action(&self, agent: &mut Agent, s2: &Tensor) -> Result<(Tensor, Tensor), Error> {
        let (a_rl, _) = agent.sample_actions(s2)?;
        let nets = agent.nets();
        let a_bc = bc_of(agent)?.forward(s2)?.tanh()?;
        let q_rl = q_min_of(&nets.critics_t, s2, &a_rl)?;
        let q_bc = q_min_of(&nets.critics_t, s2, &a_bc)?;
        let pick_bc = q_bc.gt(&q_rl)?.to_dtype(DType::F32)?.unsqueeze(1)?;
        let a = (a_bc.broadcast_mul(&pick_bc)? + a_rl.broadcast_mul(&(1.0 - pick_bc)?)?)?;
        let b = s2.dim(0)?;
        Ok((a.detach(), Tensor::zeros(b, DType::F32, &Device::Cpu)?))
    }

    /// Behaviour cloning: mean squared error between `tanh(bc(s))` and the human/demo actions
    /// of the batch (all rows when the batch holds none).
    fn bc_loss(&self, agent: &Agent, bt: &BatchTensors) -> Result<Tensor, Error> {
        let human = |f: u32| f & (flags::INTERVENTION | flags::DEMO) != 0;
        let any = bt.flags.iter().any(|&f| human(f));
        let mask: Vec<f32> = bt
            .flags
            .iter()
            .map(|&f| if !any || human(f) { 1.0 } else { 0.0 })
            .collect();
        let n: f32 = mask.iter().sum();
        let mask = Tensor::from_vec(mask, (bt.b, 1), &Device::Cpu)?;
        let err = (bc_of(agent)?.forward(&bt.s)?.tanh()? - &bt.a)?
            .sqr()?
            .broadcast_mul(&mask)?;
        Ok((err.sum_all()? / (n as f64 * agent.config().act_dim as f64))?)
    }

    fn splits(&self) -> bool {
        false
    }
}

fn bc_of(agent: &Agent) -> Result<&crate::nn::Mlp, Error> {
    agent
        .nets()
        .bc
        .as_ref()
        .ok_or_else(|| Error::Config("IBRL without BC policy".into()))
}
