//! The paper's rewards: +R (10) for success, -1 for a safety violation (and for the step
//! before an intervention, which the agent adds from the transition's flag), 0 otherwise;
//! -0.05 per step on real robots. [`step_reward`] is the one place a step's success and
//! violation become rewards, for `Env`, the simhost role and `train --in-process` alike.

use serde::{Deserialize, Serialize};

use crate::safety::Violation;

/// The paper's success reward R, the same for every task (each task's
/// [`crate::TaskSpec::success_reward`] is this).
pub const SUCCESS_REWARD: f32 = 10.0;
/// The step reward of a safety violation, and the penalty the agent adds to a transition
/// flagged with one.
pub const VIOLATION_REWARD: f32 = -1.0;
/// Per-step reward of every other step in the real-robot setting.
pub const TIME_PENALTY: f32 = -0.05;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardMode {
    /// +10 / -1 / 0 (simulation, as in the paper).
    #[default]
    Sparse,
    /// +10 / -1 / -0.05 per other step (real-robot setting).
    SparseTimePenalty,
    /// The appendix's dense expert reward.
    Dense,
}

/// What one control step earns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReward {
    /// The step's reward: R on success (success wins over a violation in the same step),
    /// [`VIOLATION_REWARD`] on a violation, else the time penalty or 0; the dense reward in
    /// [`RewardMode::Dense`].
    pub reward: f32,
    /// What a transition stores: the task reward without the violation's penalty, which the
    /// agent adds from the transition's safety-violation flag (so methods that treat
    /// violations their own way can). On a violation: 0 (sparse), the time penalty
    /// (sparse with time penalty), the dense reward (dense).
    pub task: f32,
}

/// The reward of a step that succeeded or not and broke a rule or not, under `mode`, for a
/// task whose success reward is `success_reward` ([`crate::TaskSpec::success_reward`]).
pub fn step_reward(
    mode: RewardMode,
    success_reward: f32,
    success: bool,
    violation: Option<Violation>,
    dense: f32,
) -> StepReward {
    let reward = match mode {
        RewardMode::Dense => dense,
        mode => {
            if success {
                success_reward
            } else if violation.is_some() {
                VIOLATION_REWARD
            } else if mode == RewardMode::SparseTimePenalty {
                TIME_PENALTY
            } else {
                0.0
            }
        }
    };
    let task = match (violation, mode) {
        (Some(_), RewardMode::Sparse) => 0.0,
        (Some(_), RewardMode::SparseTimePenalty) => TIME_PENALTY,
        _ => reward,
    };
    StepReward { reward, task }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V: Option<Violation> = Some(Violation::WorkspaceExit);

    #[test]
    fn the_papers_sparse_rewards() {
        let r = |success, violation| step_reward(RewardMode::Sparse, 10.0, success, violation, 0.3);
        assert_eq!(
            r(true, None),
            StepReward {
                reward: 10.0,
                task: 10.0
            }
        );
        assert_eq!(
            r(false, V),
            StepReward {
                reward: -1.0,
                task: 0.0
            }
        );
        assert_eq!(
            r(false, None),
            StepReward {
                reward: 0.0,
                task: 0.0
            }
        );
        // Success wins in the step's reward; the transition's violation flag brings the -1.
        assert_eq!(
            r(true, V),
            StepReward {
                reward: 10.0,
                task: 0.0
            }
        );
    }

    #[test]
    fn time_penalty_and_dense() {
        let t = |success, violation| {
            step_reward(RewardMode::SparseTimePenalty, 10.0, success, violation, 0.3)
        };
        assert_eq!(t(false, None).reward, TIME_PENALTY);
        assert_eq!(
            t(false, V),
            StepReward {
                reward: -1.0,
                task: TIME_PENALTY
            }
        );
        let d = step_reward(RewardMode::Dense, 10.0, true, V, 0.3);
        assert_eq!(
            d,
            StepReward {
                reward: 0.3,
                task: 0.3
            }
        );
    }
}
