//! Open-Cabinet (paper Tab. "Open-Cabinet"): pull a drawer open by its handle to
//! d_max = 0.22 m. Episode 50 steps, N_interv 5, N_noise 5.
//!
//! Scene: a cabinet (a mocap body, so its pose can be drawn per episode) stands in front of the
//! robot, its front face (x ~ 0.66..0.72) facing the robot. Its top drawer slides on a damped
//! joint toward the robot (range 0..0.25 m, so d_max is reachable). The handle is a horizontal
//! bar along the drawer front, standing 8.5 cm off it so an open 2F-85 finger fits between bar
//! and front. Reset draws the front face's x in [0.66, 0.72], y in [-0.08, 0.08], a height
//! offset in [-0.01, 0.02] (handle at 0.08..0.11 m) and a yaw in [-0.25, 0.25] rad.
//!
//! Observation (17): paper state `p_tcp` (3), `q_tcp` (4, w x y z), `g` (1, measured finger
//! closure, 0 open .. 1 closed), `d_door` (3, drawer displacement in metres, replicated x3),
//! then privileged `p_handle` (3, centre of the handle bar) and `open_dir` (3, world-frame
//! horizontal unit vector along which the drawer opens; it fixes the cabinet's yaw).
//! Action (7): `dp` (3), `dr` (3, world-frame rotation vector) in [-1, 1], gripper (1: 0 open,
//! 1 close), as in Pick-Cube.
//!
//! Success: drawer displacement >= d_max. Dense reward (appendix "Built-in Expert Model"):
//! r = 0.3 exp(-5 ||p_tcp - p_handle||) + 0.7 min(d_door / d_max, 1).
//!
//! Disturbance (appendix "Rule-based External Disturbances"): from the first contact between
//! a robot geom and any cabinet, drawer or handle geom, N_noise steps of either Gaussian action
//! noise or a forced move away from the handle with the gripper open (Env applies both; this
//! task says what contact is and which way is away).
//!
//! Home: the wrist a quarter turn from Pick-Cube's, so the open fingers already straddle a
//! square-on bar (the grasp turns only by the cabinet's yaw).
//!
//! Expert (Markovian, from the observation alone): turn the gripper square to the bar so the
//! fingers close across it, hover over the bar, descend once nearly turned, close, then
//! pull along `open_dir`. Closed but not on the bar (a slip, a forced move): open, rise and
//! start over.

use std::f64::consts::FRAC_PI_2;

use glam::{DQuat, DVec3};
use mujoco_rs::prelude::MjtObjBase;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::sim::{GeomOwner, PANDA_HOME, PoseTarget, Sim, SimError};
use crate::task::{
    DisturbanceKind, POS_STEP, ROT_STEP, Reader, Spread, Task, TaskEval, TaskSpec, Writer,
    delta_target, down_quat, rotation_between,
};

/// Cabinet frame: origin at the bottom of the front face, +x into the cabinet (away from the
/// robot). The drawer joint's axis is -x, so its qpos is the opening displacement.
///
/// No noslip pass (unlike Pick-Cube): the finger behind the bar pulls by normal force, so
/// slip hardly matters, and leaving it out makes a control step ~15 % cheaper.
pub const SCENE: &str = r#"<mujoco model="open-cabinet">
  <option timestep="0.002"/>
  <default>
    <default class="cab">
      <geom type="box" rgba="0.55 0.4 0.25 1" friction="0.6"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor" size="3 3 0.01" type="plane"/>
    <body name="cabinet" pos="0.69 0 0" mocap="true">
      <geom class="cab" name="cab_top" pos="0.15 0 0.165" size="0.15 0.2 0.01"/>
      <geom class="cab" name="cab_left" pos="0.15 0.19 0.03" size="0.15 0.01 0.125"/>
      <geom class="cab" name="cab_right" pos="0.15 -0.19 0.03" size="0.15 0.01 0.125"/>
      <geom class="cab" name="cab_base" pos="0.15 0 -0.04" size="0.15 0.18 0.065"/>
      <geom class="cab" name="cab_back" pos="0.295 0 0.09" size="0.005 0.18 0.065"/>
      <body name="drawer">
        <joint name="drawer" type="slide" axis="-1 0 0" range="0 0.25" damping="8"
               frictionloss="1" armature="0.05"/>
        <geom class="cab" name="drawer_front" pos="0.01 0 0.09" size="0.01 0.17 0.06" mass="0.5"
              rgba="0.7 0.55 0.35 1"/>
        <geom class="cab" name="drawer_bottom" pos="0.14 0 0.035" size="0.12 0.16 0.005" mass="0.1"/>
        <geom class="cab" name="drawer_left" pos="0.14 0.155 0.07" size="0.12 0.005 0.035" mass="0.1"/>
        <geom class="cab" name="drawer_right" pos="0.14 -0.155 0.07" size="0.12 0.005 0.035" mass="0.1"/>
        <geom class="cab" name="drawer_rear" pos="0.255 0 0.07" size="0.005 0.15 0.035" mass="0.1"/>
        <geom class="cab" name="handle_post_l" pos="-0.0425 0.07 0.09" size="0.0425 0.006 0.008"
              mass="0.03" rgba="0.75 0.75 0.78 1"/>
        <geom class="cab" name="handle_post_r" pos="-0.0425 -0.07 0.09" size="0.0425 0.006 0.008"
              mass="0.03" rgba="0.75 0.75 0.78 1"/>
        <geom class="cab" name="handle_bar" type="capsule" fromto="-0.085 -0.085 0.09 -0.085 0.085 0.09"
              size="0.01" mass="0.05" rgba="0.75 0.75 0.78 1"/>
        <site name="handle" pos="-0.085 0 0.09" size="0.005"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="world" body2="cabinet"/>
    <exclude body1="cabinet" body2="drawer"/>
  </contact>
</mujoco>"#;

/// The task's facts are `hilrm`'s.
pub use hilrm::tasks::open_cabinet::SPEC;

/// Opening at which the task succeeds (paper: d_max = 0.22 m).
pub const D_MAX: f64 = 0.22;
/// Controller target box: a margin beyond the workspace.
const BOUNDS: ([f64; 3], [f64; 3]) = ([0.15, -0.4, 0.005], [0.8, 0.4, 0.5]);

/// Radians per unit of rotational action per control step: half of [`ROT_STEP`]. With the
/// fingers already across the bar at home a grasp turns at most the cabinet's yaw (0.25 rad),
/// and the expert's episodes are as long at either step. At the full step uniformly random
/// actions drive the wrist past its velocity limit in 47 of 200 episodes, at half of it in 6
/// (`gains expert --random`): early exploration is not spent on 4-step episodes.
pub const OC_ROT_STEP: f64 = 0.5 * ROT_STEP;

/// Home with the wrist a quarter turn from [`PANDA_HOME`]: the open fingers already straddle
/// a square-on bar, so a grasp needs only the cabinet's yaw (±0.25 rad) turned, not 90°.
pub const HOME: [f64; 7] = {
    let mut q = PANDA_HOME;
    q[6] -= FRAC_PI_2;
    q
};

pub fn build() -> Result<(Sim, Box<dyn Task>), SimError> {
    let mut sim = Sim::from_scene("open-cabinet", SCENE)?;
    sim.set_home(HOME);
    let task = OpenCabinet::new(&sim)?;
    Ok((sim, Box::new(task)))
}

pub struct OpenCabinet {
    cabinet_mocap: usize,
    drawer_body: usize,
    drawer_qpos: usize,
    handle_site: usize,
    /// Per geom: belongs to the cabinet or its drawer (contact trigger).
    cabinet_geom: Vec<bool>,
}

impl OpenCabinet {
    pub fn new(sim: &Sim) -> Result<Self, SimError> {
        let cabinet = sim.id(MjtObjBase::mjOBJ_BODY, "cabinet")?;
        let drawer_body = sim.id(MjtObjBase::mjOBJ_BODY, "drawer")?;
        let joint = sim.id(MjtObjBase::mjOBJ_JOINT, "drawer")?;
        let cabinet_mocap = usize::try_from(sim.model.body_mocapid()[cabinet]).map_err(|_| {
            SimError::MissingName {
                kind: "mocap body",
                name: "cabinet".into(),
            }
        })?;
        let cabinet_geom = sim
            .model
            .geom_bodyid()
            .iter()
            .map(|&b| b as usize == cabinet || b as usize == drawer_body)
            .collect();
        Ok(Self {
            cabinet_mocap,
            drawer_body,
            drawer_qpos: sim.joint_qpos_adr(joint),
            handle_site: sim.id(MjtObjBase::mjOBJ_SITE, "handle")?,
            cabinet_geom,
        })
    }

    fn displacement(&self, sim: &Sim) -> f64 {
        sim.data.qpos()[self.drawer_qpos]
    }

    fn handle_pos(&self, sim: &Sim) -> DVec3 {
        DVec3::from_array(sim.data.site_xpos()[self.handle_site])
    }

    /// World direction the drawer opens in (the cabinet frame's -x).
    fn open_dir(&self, sim: &Sim) -> DVec3 {
        sim.body_quat(self.drawer_body) * DVec3::NEG_X
    }
}

/// Gripper pointing down with its fingers closing along `open_dir` (across the bar), so the
/// finger behind the bar pulls the drawer by contact force, not by friction alone. Of the two
/// symmetric choices this is the one at [`HOME`], continuous in the cabinet yaw.
fn grasp_quat(open_dir: DVec3) -> DQuat {
    let yaw = (-open_dir.y).atan2(-open_dir.x);
    DQuat::from_rotation_z(yaw + FRAC_PI_2) * down_quat()
}

impl Task for OpenCabinet {
    fn spec(&self) -> &TaskSpec {
        &SPEC
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng, _spread: Spread) {
        let x = rng.random_range(0.66..0.72);
        let y = rng.random_range(-0.08..0.08);
        let z = rng.random_range(-0.01..0.02);
        let yaw: f64 = rng.random_range(-0.25..0.25);
        let q = DQuat::from_rotation_z(yaw);
        sim.data.mocap_pos_mut()[self.cabinet_mocap] = [x, y, z];
        sim.data.mocap_quat_mut()[self.cabinet_mocap] = [q.w, q.x, q.y, q.z];
        sim.data.qpos_mut()[self.drawer_qpos] = 0.0;
    }

    fn command(&self, sim: &Sim, a: &[f32]) -> PoseTarget {
        let dpos = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        let drot = DVec3::new(a[3] as f64, a[4] as f64, a[5] as f64) * OC_ROT_STEP;
        delta_target(sim, dpos, Some(drot), a[6] as f64, &BOUNDS)
    }

    fn observe(&self, sim: &Sim, obs: &mut [f32]) {
        let d = self.displacement(sim);
        let mut w = Writer::new(obs);
        w.extend(sim.tcp_pos().to_array());
        w.quat(sim.tcp_quat());
        w.push(sim.gripper_closure());
        w.extend([d, d, d]);
        w.extend(self.handle_pos(sim).to_array());
        w.extend(self.open_dir(sim).to_array());
    }

    fn evaluate(&mut self, sim: &Sim) -> TaskEval {
        let d = self.displacement(sim);
        let dist = (sim.tcp_pos() - self.handle_pos(sim)).length();
        // Appendix: r = 0.3 d_handle + 0.7 d_door / d_max.
        let dense = 0.3 * (-5.0 * dist).exp() + 0.7 * (d / D_MAX).clamp(0.0, 1.0);
        TaskEval {
            success: d >= D_MAX,
            dense_reward: dense,
        }
    }

    fn expert(&self, obs: &[f32], action: &mut [f32]) {
        let o = Reader::new(obs, &SPEC);
        let tcp = o.vec3("p_tcp");
        let q_tcp = o.quat("q_tcp");
        let g = o.scalar("g");
        let handle = o.vec3("p_handle");
        let u = o.vec3("open_dir");

        let rot = rotation_between(q_tcp, grasp_quat(u));
        // A yaw error turns the open fingers partly along the bar, and they still straddle it
        // up to ~60 degrees: descend while still turning, close once nearly square.
        let (turned, rot_ok) = (rot.length() < 0.5, rot.length() < 0.35);
        // TCP offset in the handle frame: along the pull (a), along the bar (b), up (h).
        let bar = DVec3::Z.cross(u);
        let e = tcp - handle;
        let (a, b, h) = (e.dot(u), e.dot(bar), e.z);
        let over = a.abs() < 0.01 && b.abs() < 0.03;
        let near = over && h.abs() < 0.012;
        // Closed on the bar (g ~ 0.81 on it, ~1.0 on nothing); loose bounds while pulling.
        let holding = g > 0.3 && g < 0.95 && a.abs() < 0.025 && b.abs() < 0.04 && h.abs() < 0.025;
        let hover = handle + DVec3::Z * 0.04;

        let (goal, grip) = if holding {
            // Pull along the slide; keep the TCP on the bar across and vertically.
            (handle + u * 0.08, 1.0)
        } else if g > 0.3 {
            // Closed on nothing or lost the bar: open and back off upwards.
            (DVec3::new(tcp.x, tcp.y, tcp.z.max(hover.z)), 0.0)
        } else if near && rot_ok {
            (handle, 1.0)
        } else if h < 0.03 && (a.abs() > 0.02 || b.abs() > 0.04) {
            // Low and off the bar: rise first so no finger sweeps into bar or drawer.
            (DVec3::new(tcp.x, tcp.y, hover.z), 0.0)
        } else if over && turned && g < 0.15 {
            (handle, 0.0)
        } else if h < 0.03 {
            // Slightly off while low: correct across the bar at this height.
            (DVec3::new(handle.x, handle.y, tcp.z), 0.0)
        } else {
            (hover, 0.0)
        };
        let dp = (goal - tcp) / POS_STEP;
        // Limit the rotation by its norm, not per axis: a full turn about three axes at once
        // drives the wrist past its velocity limit.
        let dr = (rot / OC_ROT_STEP * 2.0).clamp_length_max(1.0);
        for i in 0..3 {
            action[i] = (dp[i] as f32 * 1.5).clamp(-1.0, 1.0);
            action[i + 3] = (dr[i] as f32).clamp(-1.0, 1.0);
        }
        action[6] = grip;
    }

    fn disturbance(&self) -> DisturbanceKind {
        DisturbanceKind::CabinetContact
    }

    fn disturbance_contact(&self, sim: &Sim) -> bool {
        let cab = &self.cabinet_geom;
        sim.in_contact(
            |g| sim.geom_owner(g) != GeomOwner::World,
            |g| cab.get(g).copied().unwrap_or(false),
        )
    }

    fn away_direction(&self, sim: &Sim) -> DVec3 {
        // Away from the bar and always somewhat up, so the open fingers lift off it instead
        // of dragging the drawer.
        let mut v = sim.tcp_pos() - self.handle_pos(sim);
        v.z = v.z.max(0.0) + 0.05;
        v.normalize_or_zero()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grasp_quat_turns_fingers_across_the_bar() {
        // Home fingers close along world y; facing the robot they must close along x.
        let q = grasp_quat(DVec3::NEG_X);
        let y = q * DVec3::Y;
        assert!(y.x.abs() > 0.999, "{y:?}");
        let yawed = DQuat::from_rotation_z(0.2) * DVec3::NEG_X;
        let y = grasp_quat(yawed) * DVec3::Y;
        assert!(y.dot(yawed).abs() > 0.999, "{y:?}");
    }
}
