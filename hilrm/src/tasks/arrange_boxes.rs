//! Arrange-Boxes (paper Tab. "Arrange-Boxes"): push three boxes onto their three target
//! pads. The task's facts; its scene, physics, expert and disturbance are simhost's
//! (`simhost/src/tasks/arrange_boxes.rs`).

use crate::reward::SUCCESS_REWARD;
use crate::safety::{SafetyLimits, Workspace};
use crate::task::{ActionSpec, ObsField, TaskId, TaskSpec, field};

const OBS: &[ObsField] = &[field("p_tcp", 6), field("p_box", 18)];

pub const SPEC: TaskSpec = TaskSpec {
    id: TaskId::ArrangeBoxes,
    episode_len: 200,
    n_interv: 15,
    n_noise: 10,
    obs: OBS,
    action: ActionSpec {
        continuous: &["dx", "dy", "dz"],
        discrete: None,
        ignored_standard: 0,
    },
    safety: SafetyLimits {
        workspace: Workspace {
            min: [0.22, -0.32, 0.0],
            max: [0.72, 0.32, 0.3],
        },
        joint_vel_fraction: 1.0,
        tcp_speed_max: 1.0,
    },
    tau_th: 0.7,
    success_reward: SUCCESS_REWARD,
};
