//! Sirius (Liu et al., "Robot Learning on the Job: Human-in-the-Loop Autonomy and Learning
//! During Deployment", RSS 2023).
//!
//! Weighted behaviour cloning: every sample carries a label (demo, rollout, intervention,
//! pre-intervention = the `pre_intervention_steps` steps before an intervention starts, set
//! by the replay buffer) and the label's weight scales its log-likelihood. As the GAINS paper
//! adapts it: frequent online updates (one per learner update) and the same networks (the
//! actor MLP; the gripper head is trained by weighted cross-entropy on the gripper network).
//! No critics, no targets, no temperature.

use candle_core::{Device, Tensor};

use crate::Error;
use crate::buffer::flags;
use crate::config::SiriusConfig;
use crate::gains::{Agent, BatchTensors, UpdateStats, log_prob_of, one_hot};

/// Weight of a sample from its label bits (demo > intervention > pre-intervention > rollout
/// in precedence).
pub(crate) fn weight(c: &SiriusConfig, f: u32) -> f32 {
    if f & flags::DEMO != 0 {
        c.weight_demo
    } else if f & flags::INTERVENTION != 0 {
        c.weight_intervention
    } else if f & flags::PRE_INTERVENTION_WINDOW != 0 {
        c.weight_pre_intervention
    } else {
        c.weight_rollout
    }
}

fn losses(agent: &Agent, bt: &BatchTensors) -> Result<(Tensor, Option<Tensor>), Error> {
    let w: Vec<f32> = bt
        .flags
        .iter()
        .map(|&f| weight(&agent.cfg.sirius, f))
        .collect();
    let w = Tensor::from_vec(w, bt.b, &Device::Cpu)?;
    let out = agent.nets.actor.forward(&bt.s)?;
    let logp = log_prob_of(&out, &bt.a, agent.cfg.act_dim)?;
    let actor = (&w * logp)?.mean_all()?.neg()?;
    let grip = match &agent.nets.grip {
        Some(g) => {
            let logits = g.forward(&bt.s)?;
            let lsm = candle_nn::ops::log_softmax(&logits, 1)?;
            let ll = (lsm * one_hot(&bt.grip, agent.cfg.gripper_actions)?)?.sum(1)?;
            Some((w * ll)?.mean_all()?.neg()?)
        }
        None => None,
    };
    Ok((actor, grip))
}

pub(crate) fn update(agent: &mut Agent, bt: &BatchTensors) -> Result<UpdateStats, Error> {
    let lr = agent.cfg.learning_rate;
    let (actor, grip) = losses(agent, bt)?;
    let mut st = UpdateStats {
        actor_loss: actor.to_scalar::<f32>()?,
        ..Default::default()
    };
    agent.opt_actor.step(&actor.backward()?, lr)?;
    if let (Some(gl), Some(opt)) = (grip, &mut agent.opt_grip) {
        st.gripper_loss = gl.to_scalar::<f32>()?;
        opt.step(&gl.backward()?, lr)?;
    }
    Ok(st)
}

pub(crate) fn grad_norms(
    agent: &mut Agent,
    bt: &BatchTensors,
) -> Result<Vec<(String, f32)>, Error> {
    let (actor, grip) = losses(agent, bt)?;
    let mut out = agent.opt_actor.grad_norms(&actor.backward()?)?;
    if let (Some(gl), Some(opt)) = (grip, &agent.opt_grip) {
        out.extend(opt.grad_norms(&gl.backward()?)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_map_to_their_weights() {
        let c = SiriusConfig {
            weight_demo: 3.0,
            weight_rollout: 1.0,
            weight_intervention: 2.0,
            weight_pre_intervention: 0.5,
            pre_intervention_steps: 15,
        };
        assert_eq!(weight(&c, flags::DEMO | flags::INTERVENTION), 3.0);
        assert_eq!(weight(&c, flags::INTERVENTION), 2.0);
        assert_eq!(weight(&c, flags::PRE_INTERVENTION_WINDOW), 0.5);
        assert_eq!(weight(&c, 0), 1.0);
    }
}
