//! The plant: a compiled MuJoCo scene with the Panda + 2F-85, its operational-space
//! controller and the raw safety facts gathered over every physics substep.
//!
//! Hot path (`Sim::control_step`) is allocation-free: MuJoCo is called through its C API with
//! buffers sized once at load.

use std::sync::Arc;

use glam::{DQuat, DVec3};
use mujoco_rs::mujoco_c as ffi;
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use nalgebra::{SMatrix, SVector};

use crate::assets::{self, AssetError};
use crate::safety::SafetyFacts;

/// Physics step (paper: 2 ms) and control period (10 Hz, `hilrm`'s).
pub const PHYSICS_DT: f64 = 0.002;
pub use hilrm::CONTROL_DT;
pub const N_SUBSTEPS: usize = 50;

/// Panda home configuration (gym-hil's, TCP above the table pointing down).
pub const PANDA_HOME: [f64; 7] = [0.0, 0.195, 0.0, -2.43, 0.0, 2.62, 0.785];
/// Driver joint range of the 2F-85: 0 open, 0.8 closed.
const DRIVER_CLOSED: f64 = 0.8;
/// Gripper actuator command range (0 open, 255 closed).
const GRIPPER_CTRL_MAX: f64 = 255.0;

type Mat6x7 = SMatrix<f64, 6, 7>;
type Mat7 = SMatrix<f64, 7, 7>;
type Mat6 = SMatrix<f64, 6, 6>;
type Vec7 = SVector<f64, 7>;
type Vec6 = SVector<f64, 6>;

/// Gains of the operational-space controller (gym-hil's `opspace` defaults).
#[derive(Clone, Copy, Debug)]
pub struct OscGains {
    pub kp_pos: f64,
    pub kp_ori: f64,
    pub damping_ratio: f64,
    pub kp_null: f64,
}

impl Default for OscGains {
    fn default() -> Self {
        Self {
            kp_pos: 200.0,
            kp_ori: 200.0,
            damping_ratio: 1.0,
            kp_null: 0.5,
        }
    }
}

/// What the controller tracks during one control step.
#[derive(Clone, Copy, Debug)]
pub struct PoseTarget {
    pub pos: DVec3,
    pub quat: DQuat,
    /// Gripper command in [0, 1] (0 open, 1 closed).
    pub grip: f64,
}

/// Body classes used to tell robot, gripper and world geoms apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GeomOwner {
    World,
    Arm,
    Gripper,
}

/// Error building a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Asset(#[from] AssetError),
    #[error("task `{0}` is not available in this build")]
    NotBuilt(&'static str),
    #[error("the scene has no {kind} named `{name}`")]
    MissingName { kind: &'static str, name: String },
}

pub struct Sim {
    pub model: Arc<MjModel>,
    pub data: MjData<Arc<MjModel>>,
    arm_qpos: [usize; 7],
    arm_dof: [usize; 7],
    arm_act: [usize; 7],
    grip_act: usize,
    driver_qpos: usize,
    pinch_site: usize,
    geom_owner: Vec<GeomOwner>,
    gains: OscGains,
    /// Joint configuration of `reset_home` and of the controller's null-space pull.
    home: [f64; 7],
    nv: usize,
    jacp: Vec<f64>,
    jacr: Vec<f64>,
    mfull: Vec<f64>,
    /// Offer the core to other runnable tasks every this many substeps (0: never). The
    /// simhost process sets it: on a control core shared with the actor, a weight swap then
    /// waits a few substeps, not the rest of a ~2 ms control period.
    pub yield_every: usize,
}

impl Sim {
    /// Compiles `scene` (MJCF without the robot) with the Panda spliced in.
    pub fn from_scene(name: &str, scene: &str) -> Result<Self, SimError> {
        let assets = assets::assets_dir_in(&assets::deps_dir())?;
        let xml = assets::compose_scene(&assets, scene)?;
        let model = MjModel::from_xml_string(&xml).map_err(|e| AssetError::Compile {
            scene: name.to_string(),
            message: e.to_string(),
        })?;
        Self::from_model(Arc::new(model))
    }

    fn from_model(model: Arc<MjModel>) -> Result<Self, SimError> {
        let id = |kind: MjtObjBase, k: &'static str, name: &str| {
            model
                .name_to_id(kind, name)
                .ok_or_else(|| SimError::MissingName {
                    kind: k,
                    name: name.to_string(),
                })
        };
        let m = model.ffi();
        let mut arm_qpos = [0; 7];
        let mut arm_dof = [0; 7];
        let mut arm_act = [0; 7];
        for i in 0..7 {
            let j = id(MjtObjBase::mjOBJ_JOINT, "joint", &format!("joint{}", i + 1))?;
            // SAFETY: j < njnt, checked by name lookup.
            unsafe {
                arm_qpos[i] = *m.jnt_qposadr.add(j) as usize;
                arm_dof[i] = *m.jnt_dofadr.add(j) as usize;
            }
            arm_act[i] = id(
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                &format!("actuator{}", i + 1),
            )?;
        }
        let grip_act = id(MjtObjBase::mjOBJ_ACTUATOR, "actuator", "fingers_actuator")?;
        let driver = id(MjtObjBase::mjOBJ_JOINT, "joint", "right_driver_joint")?;
        let driver_qpos = unsafe { *m.jnt_qposadr.add(driver) as usize };
        let pinch_site = id(MjtObjBase::mjOBJ_SITE, "site", "pinch")?;
        let link0 = id(MjtObjBase::mjOBJ_BODY, "body", "link0")?;
        let gripper_root = id(MjtObjBase::mjOBJ_BODY, "body", "base_mount")?;

        let nbody = m.nbody as usize;
        let ngeom = m.ngeom as usize;
        let mut body_owner = vec![GeomOwner::World; nbody];
        for (b, owner) in body_owner.iter_mut().enumerate() {
            let mut cur = b;
            loop {
                if cur == gripper_root {
                    *owner = GeomOwner::Gripper;
                    break;
                }
                if cur == link0 {
                    *owner = GeomOwner::Arm;
                    break;
                }
                if cur == 0 {
                    break;
                }
                cur = unsafe { *m.body_parentid.add(cur) as usize };
            }
        }
        let geom_owner = (0..ngeom)
            .map(|g| body_owner[unsafe { *m.geom_bodyid.add(g) as usize }])
            .collect();
        let nv = m.nv as usize;
        let data = MjData::new(model.clone());
        Ok(Self {
            model,
            data,
            arm_qpos,
            arm_dof,
            arm_act,
            grip_act,
            driver_qpos,
            pinch_site,
            geom_owner,
            gains: OscGains::default(),
            home: PANDA_HOME,
            nv,
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
            mfull: vec![0.0; nv * nv],
            yield_every: 0,
        })
    }

    fn m(&self) -> *const ffi::mjModel {
        self.model.ffi()
    }

    fn d(&mut self) -> *mut ffi::mjData {
        // SAFETY: exclusive borrow of self; MuJoCo calls below keep the data consistent.
        unsafe { self.data.ffi_mut() }
    }

    /// A task's own home configuration (default [`PANDA_HOME`]).
    pub fn set_home(&mut self, home: [f64; 7]) {
        self.home = home;
    }

    /// Resets to the home pose with an open gripper, then recomputes kinematics.
    pub fn reset_home(&mut self) {
        let (m, d) = (self.m(), self.d());
        unsafe { ffi::mj_resetData(m, d) };
        let home = self.home;
        let qpos = self.data.qpos_mut();
        for (i, &a) in self.arm_qpos.iter().enumerate() {
            qpos[a] = home[i];
        }
        self.forward();
    }

    /// Sets arm joint positions and velocities (constructed states), then runs forward.
    pub fn set_arm(&mut self, q: [f64; 7], qd: [f64; 7]) {
        for i in 0..7 {
            self.data.qpos_mut()[self.arm_qpos[i]] = q[i];
            self.data.qvel_mut()[self.arm_dof[i]] = qd[i];
        }
        self.forward();
    }

    /// Full forward pass (after editing qpos/qvel directly).
    pub fn forward(&mut self) {
        let (m, d) = (self.m(), self.d());
        unsafe { ffi::mj_forward(m, d) };
    }

    /// Positions of a free joint's body: writes (pos, quat w-first) into qpos.
    pub fn set_free_joint(&mut self, joint: &str, pos: DVec3, quat: DQuat) -> Result<(), SimError> {
        let j = self.id(MjtObjBase::mjOBJ_JOINT, joint)?;
        self.set_free_joint_at(self.joint_qpos_adr(j), pos, quat);
        Ok(())
    }

    /// [`Sim::set_free_joint`] by the joint's qpos address ([`Sim::joint_qpos_adr`]): a reset
    /// looks no name up (a lookup allocates the C string).
    pub fn set_free_joint_at(&mut self, adr: usize, pos: DVec3, quat: DQuat) {
        let q = self.data.qpos_mut();
        q[adr..adr + 3].copy_from_slice(&pos.to_array());
        q[adr + 3..adr + 7].copy_from_slice(&[quat.w, quat.x, quat.y, quat.z]);
    }

    pub fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, SimError> {
        self.model
            .name_to_id(kind, name)
            .ok_or_else(|| SimError::MissingName {
                kind: match kind {
                    MjtObjBase::mjOBJ_BODY => "body",
                    MjtObjBase::mjOBJ_JOINT => "joint",
                    MjtObjBase::mjOBJ_GEOM => "geom",
                    MjtObjBase::mjOBJ_SITE => "site",
                    _ => "object",
                },
                name: name.to_string(),
            })
    }

    pub fn joint_qpos_adr(&self, joint: usize) -> usize {
        unsafe { *self.model.ffi().jnt_qposadr.add(joint) as usize }
    }

    pub fn joint_dof_adr(&self, joint: usize) -> usize {
        unsafe { *self.model.ffi().jnt_dofadr.add(joint) as usize }
    }

    pub fn tcp_pos(&self) -> DVec3 {
        DVec3::from_array(self.data.site_xpos()[self.pinch_site])
    }

    pub fn tcp_quat(&self) -> DQuat {
        mat_to_quat(&self.data.site_xmat()[self.pinch_site])
    }

    pub fn body_pos(&self, body: usize) -> DVec3 {
        DVec3::from_array(self.data.xpos()[body])
    }

    pub fn body_quat(&self, body: usize) -> DQuat {
        let q = self.data.xquat()[body];
        DQuat::from_xyzw(q[1], q[2], q[3], q[0])
    }

    pub fn arm_q(&self) -> [f64; 7] {
        let q = self.data.qpos();
        self.arm_qpos.map(|a| q[a])
    }

    pub fn arm_qd(&self) -> [f64; 7] {
        let v = self.data.qvel();
        self.arm_dof.map(|a| v[a])
    }

    /// Measured finger closure in [0, 1] (0 open).
    pub fn gripper_closure(&self) -> f64 {
        (self.data.qpos()[self.driver_qpos] / DRIVER_CLOSED).clamp(0.0, 1.0)
    }

    /// Current gripper command in [0, 1].
    pub fn gripper_command(&self) -> f64 {
        self.data.ctrl()[self.grip_act] / GRIPPER_CTRL_MAX
    }

    pub fn geom_owner(&self, geom: usize) -> GeomOwner {
        self.geom_owner[geom]
    }

    pub fn time(&self) -> f64 {
        self.data.ffi().time
    }

    /// Contacts of the last collision pass as (geom1, geom2, dist).
    pub fn contacts(&self) -> impl Iterator<Item = (usize, usize, f64)> + '_ {
        let d = self.data.ffi();
        let n = d.ncon.max(0) as usize;
        (0..n).map(move |i| {
            // SAFETY: i < ncon, contact buffer holds ncon entries.
            let c = unsafe { &*d.contact.add(i) };
            (c.geom[0] as usize, c.geom[1] as usize, c.dist)
        })
    }

    /// True if any contact touches a geom for which `a` holds and one for which `b` holds.
    pub fn in_contact(&self, a: impl Fn(usize) -> bool, b: impl Fn(usize) -> bool) -> bool {
        self.contacts()
            .any(|(g1, g2, _)| (a(g1) && b(g2)) || (a(g2) && b(g1)))
    }

    /// One control period: the controller tracks `target` for every substep; the safety
    /// facts are the worst over all substeps.
    pub fn control_step(&mut self, target: &PoseTarget, facts: &mut SafetyFacts) {
        self.control_step_with(target, facts, N_SUBSTEPS);
    }

    pub fn control_step_with(
        &mut self,
        target: &PoseTarget,
        facts: &mut SafetyFacts,
        substeps: usize,
    ) {
        *facts = SafetyFacts::default();
        let grip = target.grip.clamp(0.0, 1.0) * GRIPPER_CTRL_MAX;
        self.data.ctrl_mut()[self.grip_act] = grip;
        for i in 0..substeps {
            if self.yield_every > 0 && i > 0 && i % self.yield_every == 0 {
                std::thread::yield_now();
            }
            let (m, d) = (self.m(), self.d());
            // Position and velocity stages: fresh kinematics, inertia and bias for the controller.
            unsafe { ffi::mj_step1(m, d) };
            let (tau, tcp_speed) = self.osc(target);
            let ctrl = self.data.ctrl_mut();
            for (i, &a) in self.arm_act.iter().enumerate() {
                ctrl[a] = tau[i];
            }
            self.accumulate_facts(facts, tcp_speed);
            let (m, d) = (self.m(), self.d());
            unsafe { ffi::mj_step2(m, d) };
        }
        let (m, d) = (self.m(), self.d());
        // Observations read body/site poses: bring kinematics up to the integrated state.
        unsafe {
            ffi::mj_kinematics(m, d);
            ffi::mj_comPos(m, d);
        }
        self.accumulate_position_facts(facts);
    }

    /// Everything integration depends on (qpos, qvel, act, ctrl, warm start, ...).
    pub fn save_state(&self, out: &mut Vec<f64>) {
        let sig = ffi::mjtState::mjSTATE_INTEGRATION as i32;
        let m = self.m();
        let n = unsafe { ffi::mj_stateSize(m, sig) } as usize;
        out.resize(n, 0.0);
        unsafe { ffi::mj_getState(m, self.data.ffi(), out.as_mut_ptr(), sig) };
    }

    /// Restores a state from `save_state` of this same model.
    pub fn load_state(&mut self, state: &[f64]) {
        let sig = ffi::mjtState::mjSTATE_INTEGRATION as i32;
        let (m, d) = (self.m(), self.d());
        assert_eq!(state.len(), unsafe { ffi::mj_stateSize(m, sig) } as usize);
        unsafe { ffi::mj_setState(m, d, state.as_ptr(), sig) };
    }

    /// Physics alone for the same number of substeps (benchmark baseline).
    pub fn physics_only_step(&mut self, substeps: usize) {
        for _ in 0..substeps {
            let (m, d) = (self.m(), self.d());
            unsafe { ffi::mj_step(m, d) };
        }
    }

    fn accumulate_facts(&self, facts: &mut SafetyFacts, tcp_speed: f64) {
        let qd = self.arm_qd();
        facts.observe_joint_velocities(&qd);
        facts.tcp_speed = facts.tcp_speed.max(tcp_speed);
        self.accumulate_position_facts(facts);
    }

    fn accumulate_position_facts(&self, facts: &mut SafetyFacts) {
        let p = self.tcp_pos();
        facts.observe_tcp(p);
        for (g1, g2, dist) in self.contacts() {
            let (o1, o2) = (self.geom_owner[g1], self.geom_owner[g2]);
            if o1 == GeomOwner::World || o2 == GeomOwner::World {
                continue;
            }
            // Gripper-internal contacts (pads touching each other, linkage) are normal.
            if o1 == GeomOwner::Gripper && o2 == GeomOwner::Gripper {
                continue;
            }
            if dist < 0.0 {
                facts.self_collision = true;
                facts.collision_pair = [g1 as i32, g2 as i32];
            }
        }
    }

    /// Operational-space control (gym-hil `opspace`, Khatib 1987): task-space PD on the pinch
    /// site, dynamically consistent null-space pull to home, gravity/Coriolis compensation.
    /// Returns the arm torques and the TCP linear speed.
    fn osc(&mut self, t: &PoseTarget) -> ([f64; 7], f64) {
        let m = self.m();
        let d = self.data.ffi() as *const ffi::mjData;
        unsafe {
            ffi::mj_jacSite(
                m,
                d,
                self.jacp.as_mut_ptr(),
                self.jacr.as_mut_ptr(),
                self.pinch_site as i32,
            );
            ffi::mj_fullM(m, d, self.mfull.as_mut_ptr());
        }
        let nv = self.nv;
        let jac = Mat6x7::from_fn(|r, c| {
            let col = self.arm_dof[c];
            if r < 3 {
                self.jacp[r * nv + col]
            } else {
                self.jacr[(r - 3) * nv + col]
            }
        });
        let mass = Mat7::from_fn(|r, c| self.mfull[self.arm_dof[r] * nv + self.arm_dof[c]]);
        let q = Vec7::from(self.arm_q());
        let dq = Vec7::from(self.arm_qd());
        let twist = jac * dq;

        let g = self.gains;
        let kd_pos = g.damping_ratio * 2.0 * g.kp_pos.sqrt();
        let kd_ori = g.damping_ratio * 2.0 * g.kp_ori.sqrt();
        let kd_null = g.damping_ratio * 2.0 * g.kp_null.sqrt();

        let x = self.tcp_pos();
        let mut quat = self.tcp_quat();
        if quat.dot(t.quat) < 0.0 {
            quat = -quat;
        }
        let pos_err = x - t.pos;
        let ori_err = quat_to_axis_angle(quat * t.quat.conjugate());
        let mut acc = Vec6::zeros();
        for i in 0..3 {
            acc[i] = -g.kp_pos * pos_err[i] - kd_pos * twist[i];
            acc[i + 3] = -g.kp_ori * ori_err[i] - kd_ori * twist[i + 3];
        }

        // X = M^-1 J^T by Cholesky solves (M is SPD); no explicit 7x7 inverse.
        let Some(m_chol) = mass.cholesky() else {
            return (self.arm_bias(), twist.fixed_rows::<3>(0).norm());
        };
        let x_mat = m_chol.solve(&jac.transpose()); // 7x6
        let mx_inv: Mat6 = jac * x_mat;
        // gym-hil: inverse when |det| >= 1e-2, else pseudo-inverse with rcond 1e-2.
        let mx = match mx_inv.cholesky() {
            Some(c) if c.l_dirty().diagonal().product().powi(2) >= 1e-2 => c.inverse(),
            _ => mx_inv.pseudo_inverse(1e-2).unwrap_or(Mat6::zeros()),
        };
        let f = mx * acc; // task-space force
        let mut tau = jac.transpose() * f;

        // Null-space torque (I - J^T Jbar^T) ddq with Jbar = M^-1 J^T Mx.
        let home = Vec7::from(self.home);
        let ddq = -g.kp_null * (q - home) - kd_null * dq;
        let jbar_t_ddq = mx * (x_mat.transpose() * ddq);
        tau += ddq - jac.transpose() * jbar_t_ddq;

        let bias = self.data.qfrc_bias();
        let mut out = [0.0; 7];
        for i in 0..7 {
            out[i] = tau[i] + bias[self.arm_dof[i]];
        }
        (out, twist.fixed_rows::<3>(0).norm())
    }

    fn arm_bias(&self) -> [f64; 7] {
        let bias = self.data.qfrc_bias();
        self.arm_dof.map(|d| bias[d])
    }
}

/// MuJoCo row-major rotation matrix to a unit quaternion.
pub fn mat_to_quat(m: &[f64; 9]) -> DQuat {
    let mat = glam::DMat3::from_cols_array(&[m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8]]);
    DQuat::from_mat3(&mat).normalize()
}

/// Rotation vector (angle * axis) of a unit quaternion, angle in [0, pi].
pub fn quat_to_axis_angle(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let (axis, angle) = q.to_axis_angle();
    if angle.is_finite() && axis.is_finite() {
        axis * angle
    } else {
        DVec3::ZERO
    }
}
