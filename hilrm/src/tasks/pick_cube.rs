//! Pick-Cube (paper Tab. "Pick-Cube"): lift a 4 cm cube 0.1 m. The task's facts; its scene,
//! physics, expert and disturbance are simhost's (`simhost/src/tasks/pick_cube.rs`).

use crate::reward::SUCCESS_REWARD;
use crate::safety::{SafetyLimits, Workspace};
use crate::task::{ActionSpec, ObsField, TaskId, TaskSpec, field, privileged};

const OBS: &[ObsField] = &[
    field("q", 7),
    field("qd", 7),
    field("p_tcp", 3),
    field("g", 1),
    privileged("p_cube", 3),
    privileged("q_cube", 4),
    privileged("q_tcp", 4),
];

pub const SPEC: TaskSpec = TaskSpec {
    id: TaskId::PickCube,
    episode_len: 50,
    n_interv: 5,
    n_noise: 5,
    obs: OBS,
    action: ActionSpec {
        continuous: &["dx", "dy", "dz", "drx", "dry", "drz"],
        discrete: Some("gripper"),
        ignored_standard: 3,
    },
    safety: SafetyLimits {
        workspace: Workspace {
            min: [0.2, -0.35, 0.0],
            max: [0.75, 0.35, 0.45],
        },
        joint_vel_fraction: 1.0,
        tcp_speed_max: 1.0,
    },
    tau_th: 0.5,
    success_reward: SUCCESS_REWARD,
};
