//! Open-Cabinet (paper Tab. "Open-Cabinet"): pull a drawer open by its handle to
//! d_max = 0.22 m. The task's facts; its scene, physics, expert and disturbance are
//! simhost's (`simhost/src/tasks/open_cabinet.rs`).

use crate::reward::SUCCESS_REWARD;
use crate::safety::{SafetyLimits, Workspace};
use crate::task::{ActionSpec, ObsField, TaskId, TaskSpec, field, privileged};

const OBS: &[ObsField] = &[
    field("p_tcp", 3),
    field("q_tcp", 4),
    field("g", 1),
    field("d_door", 3),
    privileged("p_handle", 3),
    privileged("open_dir", 3),
];

pub const SPEC: TaskSpec = TaskSpec {
    id: TaskId::OpenCabinet,
    episode_len: 50,
    n_interv: 5,
    n_noise: 5,
    obs: OBS,
    action: ActionSpec {
        continuous: &["dx", "dy", "dz", "drx", "dry", "drz"],
        discrete: Some("gripper"),
        ignored_standard: 0,
    },
    safety: SafetyLimits {
        workspace: Workspace {
            min: [0.2, -0.35, 0.0],
            max: [0.75, 0.35, 0.45],
        },
        joint_vel_fraction: 1.0,
        tcp_speed_max: 1.0,
    },
    tau_th: 0.7,
    success_reward: SUCCESS_REWARD,
};
