//! Pick-Cube (paper Tab. "Pick-Cube"): lift a 4 cm cube 0.1 m. Episode 50 steps,
//! N_interv 5, N_noise 5.
//!
//! Observation (29): paper state `q` (7), `qd` (7), `p_tcp` (3), `g` (1, measured finger
//! closure, 0 open .. 1 closed), then privileged `p_cube` (3), `q_cube` (4, w x y z),
//! `q_tcp` (4, w x y z). Action (7): `dp` (3), `dr` (3, world-frame rotation vector) in
//! [-1, 1], gripper (1: 0 open, 1 close). With the standard spread `dr` is ignored and the
//! TCP held pointing down (gym-hil's PandaPickCube); the wide spread applies it.

use glam::{DQuat, DVec3};
use mujoco_rs::prelude::MjtObjBase;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::sim::{PoseTarget, Sim, SimError};
use crate::task::{
    DisturbanceKind, POS_STEP, ROT_STEP, Reader, Spread, Task, TaskEval, TaskSpec, Writer,
    delta_target, down_quat, rotation_between,
};

pub const SCENE: &str = r#"<mujoco model="pick-cube">
  <option timestep="0.002" noslip_iterations="5" noslip_tolerance="0"/>
  <worldbody>
    <geom name="floor" size="3 3 0.01" type="plane"/>
    <body name="cube" pos="0.5 0 0.02">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.02 0.02 0.02" mass="0.1" rgba="0.6 0.3 0.6 1"/>
    </body>
  </worldbody>
</mujoco>"#;

/// The task's facts are `hilrm`'s.
pub use hilrm::tasks::pick_cube::SPEC;

const HALF: f64 = 0.02;
const LIFT: f64 = 0.1;
/// Controller target box: a margin beyond the workspace.
const BOUNDS: ([f64; 3], [f64; 3]) = ([0.15, -0.4, 0.005], [0.8, 0.4, 0.5]);

pub fn build() -> Result<(Sim, Box<dyn Task>), SimError> {
    let sim = Sim::from_scene("pick-cube", SCENE)?;
    let task = PickCube::new(&sim)?;
    Ok((sim, Box::new(task)))
}

pub struct PickCube {
    cube_body: usize,
    /// The cube's free joint in qpos.
    cube_qpos: usize,
    z_init: f64,
    /// The last reset's spread: `Standard` holds the TCP pointing down and ignores the
    /// rotation commands, as gym-hil's PandaPickCube does (its 7-dim action and 18-dim state
    /// are the paper's table); `Wide` applies them, since a yawed cube needs a turned grasp.
    spread: Spread,
}

impl PickCube {
    pub fn new(sim: &Sim) -> Result<Self, SimError> {
        Ok(Self {
            cube_body: sim.id(MjtObjBase::mjOBJ_BODY, "cube")?,
            cube_qpos: sim.joint_qpos_adr(sim.id(MjtObjBase::mjOBJ_JOINT, "cube")?),
            z_init: HALF,
            spread: Spread::Standard,
        })
    }
}

/// Yaw (about world z) of the cube folded into [-pi/4, pi/4]: a cube looks the same every
/// quarter turn, so the gripper never turns more than 45 degrees.
fn grasp_yaw(q_cube: DQuat) -> f64 {
    let x = q_cube * DVec3::X;
    let yaw = x.y.atan2(x.x);
    let quarter = std::f64::consts::FRAC_PI_2;
    yaw - quarter * (yaw / quarter).round()
}

impl Task for PickCube {
    fn spec(&self) -> &TaskSpec {
        &SPEC
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng, spread: Spread) {
        let (x, y, yaw) = match spread {
            Spread::Standard => (
                rng.random_range(0.3..0.5),
                rng.random_range(-0.15..0.15),
                0.0,
            ),
            Spread::Wide => (
                rng.random_range(0.35..0.55),
                rng.random_range(-0.12..0.12),
                rng.random_range(-0.7..0.7),
            ),
        };
        let pos = DVec3::new(x, y, HALF);
        sim.set_free_joint_at(self.cube_qpos, pos, DQuat::from_rotation_z(yaw));
        self.z_init = HALF;
        self.spread = spread;
    }

    fn command(&self, sim: &Sim, a: &[f32]) -> PoseTarget {
        let dpos = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        // The spec says which components this spread applies (and sizes the agent by it).
        let drot = (SPEC.action.driven(self.spread) == SPEC.action.continuous.len())
            .then(|| DVec3::new(a[3] as f64, a[4] as f64, a[5] as f64) * ROT_STEP);
        delta_target(sim, dpos, drot, a[6] as f64, &BOUNDS)
    }

    fn observe(&self, sim: &Sim, obs: &mut [f32]) {
        let mut w = Writer::new(obs);
        w.extend(sim.arm_q());
        w.extend(sim.arm_qd());
        w.extend(sim.tcp_pos().to_array());
        w.push(sim.gripper_closure());
        w.extend(sim.body_pos(self.cube_body).to_array());
        w.quat(sim.body_quat(self.cube_body));
        w.quat(sim.tcp_quat());
    }

    fn evaluate(&mut self, sim: &Sim) -> TaskEval {
        let cube = sim.body_pos(self.cube_body);
        let tcp = sim.tcp_pos();
        let lift = cube.z - self.z_init;
        let dist = (cube - tcp).length();
        // Appendix: r = 0.3 d_reach + 0.7 d_lift.
        let dense = 0.3 * (-20.0 * dist).exp() + 0.7 * (lift / LIFT).clamp(0.0, 1.0);
        TaskEval {
            success: lift >= LIFT && dist < 0.05,
            dense_reward: dense,
        }
    }

    fn expert(&self, obs: &[f32], action: &mut [f32]) {
        let o = Reader::new(obs, &SPEC);
        let tcp = o.vec3("p_tcp");
        let g = o.scalar("g");
        let cube = o.vec3("p_cube");
        let q_cube = o.quat("q_cube");
        let q_tcp = o.quat("q_tcp");

        let target_quat = DQuat::from_rotation_z(grasp_yaw(q_cube)) * down_quat();
        let rot = rotation_between(q_tcp, target_quat);
        let d = cube - tcp;
        let dxy = (d.x * d.x + d.y * d.y).sqrt();
        let near = dxy < 0.015 && d.z.abs() < 0.015;
        // Closed on something cube-sized (an empty close reaches ~1.0).
        let holding = g > 0.25 && g < 0.9 && near;

        let (goal, grip) = if holding {
            (DVec3::new(cube.x, cube.y, self.z_init + LIFT + 0.06), 1.0)
        } else if g > 0.25 && !near {
            // Closed on nothing, or the cube slipped: open and back off upwards.
            (DVec3::new(tcp.x, tcp.y, tcp.z.max(cube.z + 0.08)), 0.0)
        } else if near && rot.length() < 0.12 {
            (cube, 1.0)
        } else if dxy > 0.012 || rot.length() > 0.12 {
            // Align above the cube first; rise if low so the fingers clear it.
            let z = if dxy > 0.03 && tcp.z < cube.z + 0.04 {
                cube.z + 0.07
            } else {
                cube.z + 0.05
            };
            (DVec3::new(cube.x, cube.y, z), 0.0)
        } else {
            (cube, 0.0)
        };
        let dp = (goal - tcp) / POS_STEP;
        let dr = rot / ROT_STEP;
        for i in 0..3 {
            action[i] = (dp[i] as f32 * 1.5).clamp(-1.0, 1.0);
            action[i + 3] = (dr[i] as f32).clamp(-1.0, 1.0);
        }
        action[6] = grip;
    }

    fn disturbance(&self) -> DisturbanceKind {
        DisturbanceKind::NoiseAtRandomStep
    }
}
