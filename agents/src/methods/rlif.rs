//! RLIF (Luo et al., "RLIF: Interactive Imitation Learning as Reinforcement Learning", ICLR
//! 2024).
//!
//! Off-policy RL (the shared SAC update with scalar critics) whose reward comes from the
//! intervention signal: -1 on the transition immediately before an intervention.
//! - [`RlifVariant::Original`]: that is the only reward, as published.
//! - [`RlifVariant::Fair`] (the GAINS paper's setting): it also keeps the success reward and
//!   the safety penalty, i.e. the paper's common reward.

use crate::buffer::flags;
use crate::config::{AgentConfig, RlifVariant};
use crate::sac::{Algorithm, paper_reward};

#[derive(Debug)]
pub struct Rlif;

impl Algorithm for Rlif {
    fn reward(&self, cfg: &AgentConfig, r: f32, f: u32) -> f32 {
        match cfg.rlif.variant {
            RlifVariant::Original => {
                if f & flags::PRE_INTERVENTION != 0 {
                    -1.0
                } else {
                    0.0
                }
            }
            RlifVariant::Fair => paper_reward(r, f),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_differ_exactly_in_task_and_safety_terms() {
        let reward = |c: &AgentConfig, r, f| Rlif.reward(c, r, f);
        let mut c = AgentConfig::default();
        c.rlif.variant = RlifVariant::Original;
        assert_eq!(reward(&c, 10.0, flags::SUCCESS), 0.0);
        assert_eq!(reward(&c, 0.0, flags::SAFETY_VIOLATION), 0.0);
        assert_eq!(reward(&c, 0.0, flags::PRE_INTERVENTION), -1.0);
        c.rlif.variant = RlifVariant::Fair;
        assert_eq!(reward(&c, 10.0, flags::SUCCESS), 10.0);
        assert_eq!(
            reward(&c, 0.0, flags::SAFETY_VIOLATION | flags::PRE_INTERVENTION),
            -2.0
        );
    }
}
