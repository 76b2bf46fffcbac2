//! HIL-SERL (Luo et al., "Precise and Dexterous Robotic Manipulation via Human-in-the-Loop
//! Reinforcement Learning", 2024/2025).
//!
//! SAC with an ensemble of 2 scalar critics (LayerNorm MLPs), clipped double-Q target,
//! automatic temperature, 50/50 online/intervention sampling and a Double-DQN gripper critic:
//! all of it is the shared update's default. What is HIL-SERL's own is the reward: the task
//! reward and the safety penalty, but no penalty for being intervened on (HIL-SERL uses
//! interventions as data, not as a signal).

use crate::buffer::flags;
use crate::config::AgentConfig;
use crate::sac::Algorithm;

#[derive(Debug)]
pub struct HilSerl;

impl Algorithm for HilSerl {
    fn reward(&self, _cfg: &AgentConfig, r: f32, f: u32) -> f32 {
        reward(r, f)
    }
}

/// The task reward and -1 on a safety violation.
pub(crate) fn reward(r: f32, f: u32) -> f32 {
    if f & flags::SAFETY_VIOLATION != 0 {
        r - 1.0
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ignores_the_intervention_penalty() {
        let c = AgentConfig::default();
        assert_eq!(HilSerl.reward(&c, 10.0, flags::PRE_INTERVENTION), 10.0);
        assert_eq!(HilSerl.reward(&c, 0.0, flags::SAFETY_VIOLATION), -1.0);
    }
}
