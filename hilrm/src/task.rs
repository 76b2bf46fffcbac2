//! What identifies a task and everything fixed about it: [`TaskId`], [`TaskSpec`] (the
//! paper's per-task table: episode length, N_interv, N_noise, observation and action layout,
//! safety limits, τ_th, the success reward R) and [`spec`], the one map from one to the other.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::safety::SafetyLimits;
use crate::tasks;

/// Largest action vector of any task (Pick-Cube / Open-Cabinet: p, r, g).
pub const MAX_ACTION_DIM: usize = 7;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskId {
    PickCube,
    OpenCabinet,
    ArrangeBoxes,
    StraightenRope,
}

impl TaskId {
    pub const ALL: [TaskId; 4] = [
        TaskId::PickCube,
        TaskId::OpenCabinet,
        TaskId::ArrangeBoxes,
        TaskId::StraightenRope,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TaskId::PickCube => "pick-cube",
            TaskId::OpenCabinet => "open-cabinet",
            TaskId::ArrangeBoxes => "arrange-boxes",
            TaskId::StraightenRope => "straighten-rope",
        }
    }

    /// The task's spec (no simulator is built).
    pub fn spec(self) -> &'static TaskSpec {
        spec(self)
    }

    /// How far the task has come in the state `obs` shows, as a level that rises with
    /// progress and falls when it is undone, for the simulated operators' "no new best for
    /// `stall_steps`" trigger and their recovery target. `None` where the dense reward is
    /// already such a level (Pick-Cube, Open-Cabinet: reach + lift / open). Arrange-Boxes'
    /// and Straighten-Rope's dense rewards (the appendix's) are per-step *changes*, so "no
    /// new best" of them means "not faster than the fastest step so far": an operator
    /// watching them stalls after `stall_steps` whatever the policy does.
    pub fn progress_level(self, obs: &[f32]) -> Option<f32> {
        match self {
            TaskId::PickCube | TaskId::OpenCabinet => None,
            TaskId::ArrangeBoxes => tasks::arrange_boxes::progress_level(obs),
            TaskId::StraightenRope => tasks::straighten_rope::progress_level(obs),
        }
    }
}

/// The spec of a task: the one map from a [`TaskId`] to its facts.
pub fn spec(task: TaskId) -> &'static TaskSpec {
    match task {
        TaskId::PickCube => &tasks::pick_cube::SPEC,
        TaskId::OpenCabinet => &tasks::open_cabinet::SPEC,
        TaskId::ArrangeBoxes => &tasks::arrange_boxes::SPEC,
        TaskId::StraightenRope => &tasks::straighten_rope::SPEC,
    }
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskId {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        TaskId::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = TaskId::ALL.iter().map(|t| t.name()).collect();
                format!("unknown task `{s}` (expected one of: {})", names.join(", "))
            })
    }
}

/// One named block of the observation vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ObsField {
    pub name: &'static str,
    pub dim: usize,
    /// Not in the paper's state table: object state a policy needs without cameras.
    pub privileged: bool,
}

pub const fn field(name: &'static str, dim: usize) -> ObsField {
    ObsField {
        name,
        dim,
        privileged: false,
    }
}

pub const fn privileged(name: &'static str, dim: usize) -> ObsField {
    ObsField {
        name,
        dim,
        privileged: true,
    }
}

/// Action layout: continuous components in [-1, 1], then at most one discrete component
/// carried as 0.0 or 1.0 (gripper open/close, or the rope's z down/up).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ActionSpec {
    pub continuous: &'static [&'static str],
    pub discrete: Option<&'static str>,
    /// Trailing continuous components that the standard spread ignores (Pick-Cube's rotation,
    /// held as gym-hil does). An agent need not learn over inputs that change nothing.
    pub ignored_standard: usize,
}

impl ActionSpec {
    pub fn dim(&self) -> usize {
        self.continuous.len() + usize::from(self.discrete.is_some())
    }

    /// Leading continuous components the task applies under `spread`; the others are ignored.
    pub fn driven(&self, spread: Spread) -> usize {
        match spread {
            Spread::Standard => self.continuous.len() - self.ignored_standard,
            Spread::Wide => self.continuous.len(),
        }
    }
}

/// Everything fixed about a task (paper tables per task).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TaskSpec {
    pub id: TaskId,
    pub episode_len: u32,
    /// Most intervention segments per episode.
    pub n_interv: u32,
    /// Consecutive disturbance steps in robustness evaluation.
    pub n_noise: u32,
    pub obs: &'static [ObsField],
    pub action: ActionSpec,
    pub safety: SafetyLimits,
    /// Pessimistic exploration threshold τ_th (paper's hyper-parameter table: 0.5 for
    /// Pick-Cube and Straighten-Rope, 0.7 for Open-Cabinet and Arrange-Boxes).
    pub tau_th: f32,
    /// The success reward R (the Huber threshold κ follows it unless ablated).
    pub success_reward: f32,
}

impl TaskSpec {
    pub fn obs_dim(&self) -> usize {
        self.obs.iter().map(|f| f.dim).sum()
    }

    /// Size of the paper's (non-privileged) state.
    pub fn paper_obs_dim(&self) -> usize {
        self.obs
            .iter()
            .filter(|f| !f.privileged)
            .map(|f| f.dim)
            .sum()
    }

    /// Offset of a named observation block.
    pub fn obs_offset(&self, name: &str) -> Option<usize> {
        let mut off = 0;
        for f in self.obs {
            if f.name == name {
                return Some(off);
            }
            off += f.dim;
        }
        None
    }
}

/// How widely a reset scatters the objects.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Spread {
    /// The paper's benchmark. Pick-Cube: gym-hil's own randomisation
    /// (`random_block_position`: x in [0.3, 0.5], y in [-0.15, 0.15] m, no yaw); the paper's
    /// Pick-Cube state (q, qd, p_tcp, g) is gym-hil's and observes no cube pose.
    #[default]
    Standard,
    /// Harder than the paper. Pick-Cube: x in [0.35, 0.55], y in [-0.12, 0.12] m and yaw in
    /// [-0.7, 0.7] rad, so a grasp must also turn the gripper.
    Wide,
}

impl Spread {
    pub fn name(self) -> &'static str {
        match self {
            Spread::Standard => "standard",
            Spread::Wide => "wide",
        }
    }
}

impl FromStr for Spread {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "standard" => Ok(Spread::Standard),
            "wide" => Ok(Spread::Wide),
            _ => Err(format!("unknown spread {s:?} (standard | wide)")),
        }
    }
}

impl fmt::Display for Spread {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_maps_to_its_own_spec_and_name() {
        for t in TaskId::ALL {
            assert_eq!(spec(t).id, t);
            assert_eq!(t.name().parse::<TaskId>(), Ok(t));
            assert!(spec(t).action.dim() <= MAX_ACTION_DIM);
        }
    }

    #[test]
    fn the_papers_per_task_constants() {
        let tau = |t: TaskId| t.spec().tau_th;
        assert_eq!(tau(TaskId::PickCube), 0.5);
        assert_eq!(tau(TaskId::StraightenRope), 0.5);
        assert_eq!(tau(TaskId::OpenCabinet), 0.7);
        assert_eq!(tau(TaskId::ArrangeBoxes), 0.7);
        for t in TaskId::ALL {
            assert_eq!(t.spec().success_reward, crate::reward::SUCCESS_REWARD);
        }
    }
}
