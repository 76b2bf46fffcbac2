//! Sirius (Liu et al., "Robot Learning on the Job: Human-in-the-Loop Autonomy and Learning
//! During Deployment", RSS 2023).
//!
//! Weighted behaviour cloning: every sample carries a label (demo, rollout, intervention,
//! pre-intervention = the `pre_intervention_steps` steps before an intervention starts, set
//! by the replay buffer) and the label's weight scales its log-likelihood. As the GAINS paper
//! adapts it: frequent online updates (one per learner update) and the same networks (the
//! actor MLP; the gripper head is trained by weighted cross-entropy on the gripper network).
//! No critics, no targets, no temperature: its [`Algorithm::train`] replaces the shared one.

use candle_core::{Device, Tensor};

use crate::Error;
use crate::buffer::flags;
use crate::config::SiriusConfig;
use crate::sac::{Agent, Algorithm, BatchTensors, Group, Steps, UpdateStats, log_prob_of, one_hot};

#[derive(Debug)]
pub struct Sirius;

impl Algorithm for Sirius {
    fn has_critics(&self) -> bool {
        false
    }

    fn train(
        &self,
        agent: &mut Agent,
        bt: &BatchTensors,
        steps: &mut dyn Steps,
    ) -> Result<UpdateStats, Error> {
        let cfg = agent.config();
        let w: Vec<f32> = bt.flags.iter().map(|&f| weight(&cfg.sirius, f)).collect();
        let w = Tensor::from_vec(w, bt.b, &Device::Cpu)?;
        let out = agent.nets().actor.forward(&bt.s)?;
        let logp = log_prob_of(&out, &bt.a, cfg.act_dim)?;
        let actor = (&w * logp)?.mean_all()?.neg()?;
        let grip = match &agent.nets().grip {
            Some(g) => {
                let logits = g.forward(&bt.s)?;
                let lsm = candle_nn::ops::log_softmax(&logits, 1)?;
                let ll = (lsm * one_hot(&bt.grip, cfg.gripper_actions)?)?.sum(1)?;
                Some((w * ll)?.mean_all()?.neg()?)
            }
            None => None,
        };
        let mut st = UpdateStats {
            actor_loss: actor.to_scalar::<f32>()?,
            ..Default::default()
        };
        steps.step(agent, Group::Actor, &actor)?;
        if let Some(gl) = grip {
            st.gripper_loss = gl.to_scalar::<f32>()?;
            steps.step(agent, Group::Grip, &gl)?;
        }
        Ok(st)
    }

    fn splits(&self) -> bool {
        false
    }
}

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
