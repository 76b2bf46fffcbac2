//! Straighten-Rope (paper Tab. "Straighten-Rope"): push a rope lying on the table
//! straight along a fixed target line. The task's facts; its scene, physics, expert and
//! disturbance are simhost's (`simhost/src/tasks/straighten_rope.rs`).

use crate::reward::SUCCESS_REWARD;
use crate::safety::{SafetyLimits, Workspace};
use crate::task::{ActionSpec, ObsField, TaskId, TaskSpec, field, privileged};

/// Rope segments (capsules) and nodes (the segment joints plus both ends): the observation
/// carries the x, y of every node.
pub const N_SEG: usize = 12;
pub const N_NODES: usize = N_SEG + 1;

const OBS: &[ObsField] = &[
    field("p_tcp", 3),
    field("q_tcp", 4),
    privileged("rope_xy", 2 * N_NODES),
];

pub const SPEC: TaskSpec = TaskSpec {
    id: TaskId::StraightenRope,
    episode_len: 70,
    n_interv: 10,
    n_noise: 2,
    obs: OBS,
    action: ActionSpec {
        continuous: &["dx", "dy"],
        discrete: Some("z"),
        ignored_standard: 0,
    },
    safety: SafetyLimits {
        workspace: Workspace {
            min: [0.25, -0.35, 0.0],
            max: [0.8, 0.35, 0.3],
        },
        joint_vel_fraction: 1.0,
        tcp_speed_max: 1.0,
    },
    tau_th: 0.5,
    success_reward: SUCCESS_REWARD,
};

/// The target line x = X_LINE (m), along world y (simhost's scene draws it here).
pub const X_LINE: f64 = 0.5;

/// Progress as a level: minus the mean |x - X_LINE| (m) of the rope's nodes, read from the
/// observation (`rope_xy`). `None` for a short `obs`.
pub fn progress_level(obs: &[f32]) -> Option<f32> {
    let off = SPEC.obs_offset("rope_xy")?;
    let xy = obs.get(off..off + 2 * N_NODES)?;
    let dev: f64 = xy
        .chunks_exact(2)
        .map(|n| (f64::from(n[0]) - X_LINE).abs())
        .sum::<f64>()
        / N_NODES as f64;
    Some(-dev as f32)
}
