//! Raw safety facts (what simhost measures) and the rules that judge them (what the
//! watchdog enforces). The rules live here, beside the facts and with no physics, so the
//! standalone environment, the in-process trainer and the watchdog process apply exactly
//! the same ones.

use serde::{Deserialize, Serialize};

/// Franka Panda joint velocity limits (rad/s, datasheet).
pub const PANDA_JOINT_VEL_LIMITS: [f64; 7] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];

/// Worst values seen over the physics substeps of one control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[repr(C)]
pub struct SafetyFacts {
    /// max_i |qd_i| / limit_i over the step (> 1 means a limit was exceeded).
    pub joint_vel_ratio: f64,
    /// Index of the joint that set `joint_vel_ratio`.
    pub joint_vel_worst: i32,
    /// Peak TCP linear speed (m/s).
    pub tcp_speed: f64,
    /// TCP positions bounding the step (component-wise min and max).
    pub tcp_min: [f64; 3],
    pub tcp_max: [f64; 3],
    /// Penetrating contact between two robot geoms (gripper-internal contacts excluded).
    pub self_collision: bool,
    /// The geoms of the last self-collision seen (-1 if none).
    pub collision_pair: [i32; 2],
    tcp_seen: bool,
}

impl SafetyFacts {
    pub fn observe_joint_velocities(&mut self, qd: &[f64; 7]) {
        for (i, (v, lim)) in qd.iter().zip(PANDA_JOINT_VEL_LIMITS).enumerate() {
            let r = v.abs() / lim;
            if r > self.joint_vel_ratio {
                self.joint_vel_ratio = r;
                self.joint_vel_worst = i as i32;
            }
        }
    }

    /// A TCP position (world frame, metres): an array, or simhost's `glam::DVec3`.
    pub fn observe_tcp(&mut self, p: impl Into<[f64; 3]>) {
        let p: [f64; 3] = p.into();
        if !self.tcp_seen {
            self.tcp_min = p;
            self.tcp_max = p;
            self.tcp_seen = true;
            self.collision_pair = [-1, -1];
            return;
        }
        for (i, v) in p.into_iter().enumerate() {
            self.tcp_min[i] = self.tcp_min[i].min(v);
            self.tcp_max[i] = self.tcp_max[i].max(v);
        }
    }
}

/// Axis-aligned workspace box for the TCP (metres, world frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Workspace {
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

/// The limits the rules check; per task (workspace) plus robot-wide limits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SafetyLimits {
    pub workspace: Workspace,
    /// Fraction of the datasheet joint velocity limits allowed.
    pub joint_vel_fraction: f64,
    /// TCP linear speed limit (m/s).
    pub tcp_speed_max: f64,
}

/// Which rule a step broke, in order of precedence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Violation {
    WorkspaceExit = 1,
    JointVelocity = 2,
    TcpVelocity = 3,
    SelfCollision = 4,
}

impl Violation {
    pub fn name(self) -> &'static str {
        match self {
            Violation::WorkspaceExit => "workspace_exit",
            Violation::JointVelocity => "joint_velocity",
            Violation::TcpVelocity => "tcp_velocity",
            Violation::SelfCollision => "self_collision",
        }
    }
}

impl SafetyLimits {
    /// The first rule the facts break, if any.
    pub fn judge(&self, f: &SafetyFacts) -> Option<Violation> {
        if !self.workspace.contains(f.tcp_min) || !self.workspace.contains(f.tcp_max) {
            return Some(Violation::WorkspaceExit);
        }
        if f.joint_vel_ratio > self.joint_vel_fraction {
            return Some(Violation::JointVelocity);
        }
        if f.tcp_speed > self.tcp_speed_max {
            return Some(Violation::TcpVelocity);
        }
        if f.self_collision {
            return Some(Violation::SelfCollision);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> SafetyLimits {
        SafetyLimits {
            workspace: Workspace {
                min: [0.0, -0.5, 0.0],
                max: [1.0, 0.5, 1.0],
            },
            joint_vel_fraction: 1.0,
            tcp_speed_max: 1.0,
        }
    }

    fn inside() -> SafetyFacts {
        let mut f = SafetyFacts::default();
        f.observe_tcp([0.5, 0.0, 0.5]);
        f
    }

    #[test]
    fn each_rule_fires_on_its_fact() {
        let l = limits();
        assert_eq!(l.judge(&inside()), None);

        let mut f = inside();
        f.observe_tcp([0.5, 0.6, 0.5]);
        assert_eq!(l.judge(&f), Some(Violation::WorkspaceExit));

        let mut f = inside();
        f.observe_joint_velocities(&[0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 0.0]);
        assert_eq!(f.joint_vel_worst, 5);
        assert_eq!(l.judge(&f), Some(Violation::JointVelocity));

        let mut f = inside();
        f.tcp_speed = 1.5;
        assert_eq!(l.judge(&f), Some(Violation::TcpVelocity));

        let mut f = inside();
        f.self_collision = true;
        assert_eq!(l.judge(&f), Some(Violation::SelfCollision));
    }

    #[test]
    fn a_momentary_exit_within_the_step_counts() {
        let mut f = inside();
        f.observe_tcp([0.5, 0.0, -0.01]);
        f.observe_tcp([0.5, 0.0, 0.5]);
        assert_eq!(limits().judge(&f), Some(Violation::WorkspaceExit));
    }
}
