//! The `Task` abstraction: what differs between the four HIL-RM tasks (scene, reset
//! randomisation, action → controller target, observation, success, dense reward, expert,
//! disturbance trigger). Everything else (stepping, rewards, safety, episodes) is `Env`'s.
//! What is fixed about a task (`TaskId`, `TaskSpec`, ...) is `hilrm`'s, re-exported here.

use glam::{DQuat, DVec3};
use rand_chacha::ChaCha8Rng;

pub use hilrm::task::{
    ActionSpec, MAX_ACTION_DIM, ObsField, Spread, TaskId, TaskSpec, field, privileged, spec,
};

use crate::sim::{PoseTarget, Sim, SimError};

/// Outcome of the task's own checks after a control step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TaskEval {
    pub success: bool,
    /// The appendix's dense expert reward for this step.
    pub dense_reward: f64,
}

/// Which disturbance a task uses (appendix "Rule-based External Disturbances").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DisturbanceKind {
    /// Gaussian action noise for N_noise steps from a random step (Pick-Cube, Arrange-Boxes).
    NoiseAtRandomStep,
    /// After first robot-cabinet contact: noise, or a forced move away from the handle.
    CabinetContact,
    /// After first robot-rope contact: motion x2, and in half the episodes inverted z.
    RopeContact,
}

pub trait Task: Send {
    fn spec(&self) -> &TaskSpec;

    /// Places the objects for a new episode; the robot is already at home. Tasks whose
    /// objects the observation shows in full ignore `spread`.
    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng, spread: Spread);

    /// Controller target for a (validated, possibly disturbed) action. Disturbed continuous
    /// components may exceed 1 (the rope's motion x2).
    fn command(&self, sim: &Sim, action: &[f32]) -> PoseTarget;

    /// Writes the observation (layout `spec().obs`).
    fn observe(&self, sim: &Sim, obs: &mut [f32]);

    fn evaluate(&mut self, sim: &Sim) -> TaskEval;

    /// The built-in expert: Markovian, a function of the observation alone, so it can take
    /// over at any step. `action` has `spec().action.dim()` entries.
    fn expert(&self, obs: &[f32], action: &mut [f32]);

    fn disturbance(&self) -> DisturbanceKind;

    /// For contact-triggered disturbances: is the robot touching the object now?
    fn disturbance_contact(&self, _sim: &Sim) -> bool {
        false
    }

    /// A unit direction (world frame) that moves the TCP away from the task's contact
    /// point: the Open-Cabinet forced move. Others return zero.
    fn away_direction(&self, _sim: &Sim) -> DVec3 {
        DVec3::ZERO
    }
}

/// Metres per unit of positional action per control step.
pub const POS_STEP: f64 = 0.04;
/// Radians per unit of rotational action per control step (Pick-Cube; a task may use its own).
pub const ROT_STEP: f64 = 0.15;

/// Gripper pointing straight down, fingers closing along world y (the home orientation).
pub fn down_quat() -> DQuat {
    DQuat::from_rotation_x(std::f64::consts::PI)
}

/// End-effector delta command: target = current TCP pose + delta, clamped to `bounds`
/// (a box somewhat larger than the safety workspace, so a policy can still leave the
/// workspace and be judged for it, but never commands the arm far away). `dpos` is in
/// action units (scaled by [`POS_STEP`]); `drot` is the turn itself (world-frame scaled axis,
/// radians: the task scales its action by its own rotation step), `None` holds the TCP
/// pointing down.
pub fn delta_target(
    sim: &Sim,
    dpos: DVec3,
    drot: Option<DVec3>,
    grip: f64,
    bounds: &([f64; 3], [f64; 3]),
) -> PoseTarget {
    let p = sim.tcp_pos() + dpos * POS_STEP;
    let pos = p.clamp(DVec3::from_array(bounds.0), DVec3::from_array(bounds.1));
    let quat = match drot {
        Some(r) => {
            let dq = if r.length() > 1e-12 {
                DQuat::from_scaled_axis(r)
            } else {
                DQuat::IDENTITY
            };
            (dq * sim.tcp_quat()).normalize()
        }
        None => down_quat(),
    };
    PoseTarget { pos, quat, grip }
}

/// Rotation (world frame, scaled axis) that takes `from` to `to`.
pub fn rotation_between(from: DQuat, to: DQuat) -> DVec3 {
    crate::sim::quat_to_axis_angle(to * from.conjugate())
}

/// Builds the simulation of a task and the task bound to it.
pub fn build(id: TaskId) -> Result<(Sim, Box<dyn Task>), SimError> {
    match id {
        TaskId::PickCube => crate::tasks::pick_cube::build(),
        TaskId::OpenCabinet => crate::tasks::open_cabinet::build(),
        TaskId::ArrangeBoxes => crate::tasks::arrange_boxes::build(),
        TaskId::StraightenRope => crate::tasks::straighten_rope::build(),
    }
}

/// Sequential writer of f32 observations from f64 physics.
pub struct Writer<'a> {
    out: &'a mut [f32],
    at: usize,
}

impl<'a> Writer<'a> {
    pub fn new(out: &'a mut [f32]) -> Self {
        Self { out, at: 0 }
    }
    pub fn push(&mut self, v: f64) {
        self.out[self.at] = v as f32;
        self.at += 1;
    }
    pub fn extend<const N: usize>(&mut self, v: [f64; N]) {
        for x in v {
            self.push(x);
        }
    }
    /// w, x, y, z (MuJoCo order).
    pub fn quat(&mut self, q: DQuat) {
        self.extend([q.w, q.x, q.y, q.z]);
    }
}

/// Named access into an observation vector by the task's layout.
pub struct Reader<'a> {
    obs: &'a [f32],
    spec: &'a TaskSpec,
}

impl<'a> Reader<'a> {
    pub fn new(obs: &'a [f32], spec: &'a TaskSpec) -> Self {
        Self { obs, spec }
    }
    pub fn slice(&self, name: &str) -> &'a [f32] {
        let off = self.spec.obs_offset(name).expect("field in task layout");
        let dim = self
            .spec
            .obs
            .iter()
            .find(|f| f.name == name)
            .map_or(0, |f| f.dim);
        &self.obs[off..off + dim]
    }
    pub fn scalar(&self, name: &str) -> f64 {
        self.slice(name)[0] as f64
    }
    pub fn vec3(&self, name: &str) -> DVec3 {
        let s = self.slice(name);
        DVec3::new(s[0] as f64, s[1] as f64, s[2] as f64)
    }
    pub fn quat(&self, name: &str) -> DQuat {
        let s = self.slice(name);
        DQuat::from_xyzw(s[1] as f64, s[2] as f64, s[3] as f64, s[0] as f64).normalize()
    }
}
