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

/// The target pads' centres (x, y), box i on pad i (simhost's scene draws them here).
pub const TARGETS: [[f64; 2]; 3] = [[0.60, -0.15], [0.60, 0.0], [0.60, 0.15]];

/// Progress as a level: minus the summed xy distance (m) of the boxes from their pads,
/// read from the observation (`p_box`: each box's x y z twice). `None` for a short `obs`.
pub fn progress_level(obs: &[f32]) -> Option<f32> {
    let off = SPEC.obs_offset("p_box")?;
    let p_box = obs.get(off..off + 18)?;
    let sum: f64 = TARGETS
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let dx = f64::from(p_box[6 * i]) - t[0];
            let dy = f64::from(p_box[6 * i + 1]) - t[1];
            dx.hypot(dy)
        })
        .sum();
    Some(-sum as f32)
}
