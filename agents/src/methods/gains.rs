//! GAINS (Zhang et al., "GAINS: Leveraging Inconsistent Human Intervention Signals in
//! Reinforcement Learning"), read beside the paper's Method section. On top of the shared
//! update ([`crate::sac`]) GAINS changes three things:
//! 1. **truncated distributional critics**: M critics of K quantile atoms, the target pools
//!    the M*K target atoms, sorts them and drops the largest d (Eq. tqc_Q), the loss is the
//!    reward-scaled quantile Huber loss with kappa = R (Eq. critic_loss); the SAC actor
//!    maximises `Q_min = min_m mean_k z_k^m` (Eq. actor loss). The shared update does all of
//!    this once [`Algorithm::distributional`] says so;
//! 2. **pessimistic exploration**: N candidates from pi, the one with the best mean of its
//!    lower atoms (tau <= tau_th, min over critics) is executed (Eq. pessimistic
//!    exploration; `Policy`, [`Selection::Pessimistic`]);
//! 3. **the intervention signal as a reward**: -1 on the transition before an intervention,
//!    besides -1 on a safety violation (the default [`Algorithm::reward`]).
//!
//! The double-DQN gripper critic (Eq. ddqn_q_loss), online + intervention buffers and the
//! asynchronous actor/learner are the shared machinery's.
//!
//! **Ablations** (`[ablation]`, all `true` = GAINS; the paper's "Ablation Studies"):
//! `pessimistic_exploration = false` executes one sample of pi; `distributional = false`
//! gives scalar critics (clipped double Q, squared loss); `reward_scaled_huber = false` sets
//! kappa = 1 ([`AgentConfig::kappa`]). Two diagnostics not in the paper:
//! `intervention_penalty = false` drops the -1 before an intervention (the reward HIL-SERL
//! uses), `actor_min = false` gives the actor the critics' mean (TQC's actor).

use crate::config::AgentConfig;
use crate::methods::hil_serl;
use crate::policy::Selection;
use crate::sac::{Algorithm, paper_reward};

#[derive(Debug)]
pub struct Gains;

impl Algorithm for Gains {
    fn reward(&self, cfg: &AgentConfig, r: f32, f: u32) -> f32 {
        if cfg.ablation.intervention_penalty {
            paper_reward(r, f)
        } else {
            hil_serl::reward(r, f)
        }
    }

    fn distributional(&self, cfg: &AgentConfig) -> bool {
        cfg.ablation.distributional
    }

    fn selection(&self, cfg: &AgentConfig) -> Selection {
        if cfg.ablation.pessimistic_exploration {
            Selection::Pessimistic
        } else {
            Selection::Single
        }
    }
}
