//! Straighten-Rope (paper Tab. "Straighten-Rope"): push a rope lying on the table straight
//! along a fixed target line. Episode 70 steps, N_interv 10, N_noise 2.
//!
//! Rope: 12 capsules (3 cm long, 1 cm radius, 10 g each: L = 0.36 m, 0.12 kg) chained by
//! hinges about the vertical, under a root with x, y, z slides and a yaw hinge. The hinges
//! have Coulomb friction (`frictionloss`) and damping but no stiffness, so the rope is
//! plastic: it keeps the shape it is pushed into, and a push drags two or three neighbouring
//! segments along (a soft wire rather than a string). The chain is planar and cannot roll:
//! with vertical hinges the capsules rolled under a push and the rope crept afterwards, and
//! with a free root a straightened rope rolled away like a pencil. Rope self-collision is
//! off. 15 rope dofs, 24 rope-floor contacts; no plugin (a MuJoCo `cable` needs the
//! elasticity plugin and grows cubically with segments). Step cost: 1.35x Pick-Cube's
//! (2.8 vs 2.1 ms CPU per control step with the expert, on a shared 2-core machine).
//!
//! Target line: x = [`X_LINE`] (0.5 m), along world y. Reset: a smooth random bend (heading
//! `yaw + a sin(2 pi f s + phi)`, flattened until the end-to-end span is >= 0.93 L, since
//! pushing cannot pull the ends apart), the rope turned by up to 0.35 rad from the line and
//! its node centroid offset 3-7 cm to either side of it (so it never starts solved) and
//! +-3 cm along it; all from the episode rng.
//!
//! Observation (33): paper state `p_tcp` (3), `q_tcp` (4, w x y z), then privileged
//! `rope_xy` (26: x, y of the 13 rope nodes, the 11 segment joints plus both ends, from one
//! end to the other). Action (3): `dx`, `dy` in [-1, 1] (TCP xy delta, [`POS_STEP`] m per
//! unit), then discrete `z` in {0, 1}: 0 = lowered (TCP at [`Z_LOW`], fingertips 7.5 mm above
//! the table, below the rope's centre line: pushing height), 1 = raised (TCP at [`Z_HIGH`],
//! fingertips 2.2 cm above the rope's top: travel height). The z component is an absolute
//! height target, not a delta. Gripper always closed, pointing straight down.
//!
//! Success: mean node deviation |x - X_LINE| at most [`SUCCESS_DEV`] (1.5 cm) AND an
//! end-to-end span of at least [`SUCCESS_SPAN`] L (a bunched rope on the line is not
//! straight).
//!
//! Dense reward (appendix "Built-in Expert Model"): r_t = clip(50 (d_{t-1} - d_t), 0, 1),
//! d_t the mean node deviation from the line.
//!
//! Disturbance ([`DisturbanceKind::RopeContact`]): from the first step at which the robot
//! touches the rope (a contact, or the fingertips within [`TOUCH_SLACK`] of it: a pushed
//! rope often separates by the end of a control step), `Env` doubles `dx`, `dy` for N_noise
//! steps and in half of the episodes inverts `z`.
//!
//! Lowering onto the rope does not wedge or jam: the fingertips rest on its top (TCP at
//! ~3.7 cm), slowly squeeze it out sideways (~3 mm per step), drag it along when moved, and
//! raising frees them.
//!
//! Expert (Markovian, from the observation alone): if lowered with an off-line node
//! between the fingertips and the line, push straight toward the line (x only: following
//! the node along y drags the rope lengthwise and bunches it). Otherwise pick the node with
//! the largest deviation smoothed over its same-side neighbours (a long off-line stretch is
//! pushed in its middle), raise, travel to a point beyond it (away from the line, clear of
//! every segment), lower and push.

use std::f64::consts::FRAC_PI_2;
use std::fmt::Write as _;

use glam::DVec3;
use mujoco_rs::prelude::MjtObjBase;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::sim::{GeomOwner, PoseTarget, Sim, SimError};
use crate::task::{
    DisturbanceKind, POS_STEP, Reader, Spread, Task, TaskEval, TaskSpec, Writer, delta_target,
};

/// Rope segments (capsule bodies) and nodes (`N_SEG + 1`): `hilrm`'s, since the observation
/// counts the nodes.
pub use hilrm::tasks::straighten_rope::{N_NODES, N_SEG};
pub const SEG_LEN: f64 = 0.03;
pub const ROPE_LEN: f64 = SEG_LEN * N_SEG as f64;
pub const ROPE_RADIUS: f64 = 0.01;
/// The target line: x = X_LINE, along world y.
pub const X_LINE: f64 = hilrm::tasks::straighten_rope::X_LINE;

/// Success: mean node deviation from the line at most this (m) ...
pub const SUCCESS_DEV: f64 = 0.015;
/// ... and end-to-end span at least this fraction of the rope length.
pub const SUCCESS_SPAN: f64 = 0.9;

/// TCP heights of the discrete z action (0: pushing, 1: travel).
pub const Z_LOW: f64 = 0.025;
pub const Z_HIGH: f64 = 0.06;
/// Half-extent of the closed fingertips along world x (pad width).
pub const FINGER_HALF: f64 = 0.011;
/// Fingertip-to-rope gap that still counts as touching for the disturbance trigger.
pub const TOUCH_SLACK: f64 = 0.003;
/// How far the closed fingertips reach below the TCP (measured: they touch the floor at
/// TCP z = 0.0175).
pub const TIP_BELOW_TCP: f64 = 0.0175;

pub const SEG_MASS: f64 = 0.01;
/// Bending friction (N m) per joint: about the floor-friction torque of two segments, so a
/// push bends the rope locally instead of sliding it whole.
pub const BEND_FRICTIONLOSS: f64 = 0.004;
pub const BEND_DAMPING: f64 = 0.002;

/// The MJCF scene: floor, line marker and the rope (nested bodies, generated).
pub fn scene() -> String {
    let mut s = String::new();
    s.push_str(
        r#"<mujoco model="straighten-rope">
  <option timestep="0.002" integrator="implicitfast"/>
  <worldbody>
    <geom name="floor" size="3 3 0.01" type="plane" friction="0.6"/>
"#,
    );
    // The target line, drawn only (sites do not collide).
    let _ = writeln!(
        s,
        r#"<site name="line" type="box" pos="{X_LINE} 0 0.0005" size="0.003 0.25 0.0005" rgba="0 0.8 0 0.5"/>"#
    );
    let geom = |s: &mut String, i: usize| {
        let _ = writeln!(
            s,
            r#"<geom name="rope{i}" type="capsule" fromto="0 0 0 {SEG_LEN} 0 0" size="{ROPE_RADIUS}" mass="{SEG_MASS}" friction="0.6" contype="2" conaffinity="1" rgba="0.8 0.5 0.2 1"/>"#
        );
    };
    // Root: x, y, z slides and yaw, no roll or pitch: a straight rigid chain would otherwise
    // roll away like a pencil when pushed sideways.
    let _ = writeln!(s, r#"<body name="rope0" pos="0 0 {ROPE_RADIUS}">"#);
    for (name, kind, axis) in [
        ("rope_x", "slide", "1 0 0"),
        ("rope_y", "slide", "0 1 0"),
        ("rope_z", "slide", "0 0 1"),
        ("rope_yaw", "hinge", "0 0 1"),
    ] {
        let _ = writeln!(s, r#"<joint name="{name}" type="{kind}" axis="{axis}"/>"#);
    }
    geom(&mut s, 0);
    for i in 1..N_SEG {
        let _ = writeln!(s, r#"<body name="rope{i}" pos="{SEG_LEN} 0 0">"#);
        let _ = writeln!(
            s,
            r#"<joint name="rope_bend{i}" type="hinge" axis="0 0 1" range="-1.2 1.2" damping="{BEND_DAMPING}" frictionloss="{BEND_FRICTIONLOSS}" armature="1e-5"/>"#
        );
        geom(&mut s, i);
    }
    let _ = writeln!(s, r#"<site name="rope_end" pos="{SEG_LEN} 0 0"/>"#);
    for _ in 0..N_SEG {
        s.push_str("</body>\n");
    }
    s.push_str("  </worldbody>\n</mujoco>\n");
    s
}

/// The task's facts are `hilrm`'s.
pub use hilrm::tasks::straighten_rope::SPEC;

const BOUNDS: ([f64; 3], [f64; 3]) = ([0.2, -0.4, 0.005], [0.85, 0.4, 0.35]);

pub fn build() -> Result<(Sim, Box<dyn Task>), SimError> {
    let sim = Sim::from_scene("straighten-rope", &scene())?;
    let task = StraightenRope::new(&sim)?;
    Ok((sim, Box::new(task)))
}

/// qpos addresses of the rope's joints.
#[derive(Clone, Copy, Debug)]
pub struct RopeJoints {
    /// Root x, y, z slides and yaw hinge.
    root: [usize; 4],
    /// Bend hinge of segment k (relative to segment k - 1); entry 0 unused.
    bend: [usize; N_SEG],
    /// First of the rope's ROPE_DOFS contiguous velocity entries (one subtree).
    dof0: usize,
}

/// Root slides and yaw, then one bend hinge per joint between segments.
const ROPE_DOFS: usize = 4 + N_SEG - 1;

impl RopeJoints {
    pub fn new(sim: &Sim) -> Result<Self, SimError> {
        let adr = |name: &str| -> Result<usize, SimError> {
            Ok(sim.joint_qpos_adr(sim.id(MjtObjBase::mjOBJ_JOINT, name)?))
        };
        let mut bend = [0; N_SEG];
        for (k, b) in bend.iter_mut().enumerate().skip(1) {
            *b = adr(&format!("rope_bend{k}"))?;
        }
        // The rope is one subtree of 1-dof joints, so qpos and dof entries run together.
        debug_assert_eq!(bend[N_SEG - 1], adr("rope_x")? + ROPE_DOFS - 1);
        Ok(Self {
            root: [
                adr("rope_x")?,
                adr("rope_y")?,
                adr("rope_z")?,
                adr("rope_yaw")?,
            ],
            bend,
            dof0: sim.joint_dof_adr(sim.id(MjtObjBase::mjOBJ_JOINT, "rope_x")?),
        })
    }

    /// Lays the rope flat on the table from node 0 at `start` (xy), segment k heading
    /// `headings[k]` (world yaw), at rest; then recomputes kinematics.
    pub fn lay(&self, sim: &mut Sim, start: (f64, f64), headings: &[f64; N_SEG]) {
        let q = sim.data.qpos_mut();
        let [x, y, z, yaw] = self.root;
        q[x] = start.0;
        q[y] = start.1;
        q[z] = 0.0;
        q[yaw] = headings[0];
        for k in 1..N_SEG {
            q[self.bend[k]] = headings[k] - headings[k - 1];
        }
        sim.data.qvel_mut()[self.dof0..self.dof0 + ROPE_DOFS].fill(0.0);
        sim.forward();
    }
}

pub struct StraightenRope {
    bodies: [usize; N_SEG],
    end_site: usize,
    joints: RopeJoints,
    is_rope_geom: Vec<bool>,
    d_prev: f64,
}

impl StraightenRope {
    pub fn new(sim: &Sim) -> Result<Self, SimError> {
        let mut bodies = [0; N_SEG];
        let ngeom = sim.model.ffi().ngeom as usize;
        let mut is_rope_geom = vec![false; ngeom];
        for (i, b) in bodies.iter_mut().enumerate() {
            *b = sim.id(MjtObjBase::mjOBJ_BODY, &format!("rope{i}"))?;
            is_rope_geom[sim.id(MjtObjBase::mjOBJ_GEOM, &format!("rope{i}"))?] = true;
        }
        Ok(Self {
            bodies,
            end_site: sim.id(MjtObjBase::mjOBJ_SITE, "rope_end")?,
            joints: RopeJoints::new(sim)?,
            is_rope_geom,
            d_prev: 0.0,
        })
    }

    /// World positions of the rope's nodes (segment joints plus the free end).
    pub fn nodes(&self, sim: &Sim) -> [DVec3; N_NODES] {
        let mut out = [DVec3::ZERO; N_NODES];
        for (o, &b) in out.iter_mut().zip(&self.bodies) {
            *o = sim.body_pos(b);
        }
        out[N_SEG] = DVec3::from_array(sim.data.site_xpos()[self.end_site]);
        out
    }
}

/// Mean |x - X_LINE| over the nodes, and the end-to-end span (xy).
pub fn shape_metrics(xy: impl Fn(usize) -> (f64, f64)) -> (f64, f64) {
    let mut dev = 0.0;
    for k in 0..N_NODES {
        dev += (xy(k).0 - X_LINE).abs();
    }
    let (a, b) = (xy(0), xy(N_SEG));
    let span = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    (dev / N_NODES as f64, span)
}

/// Segment headings of a reset shape.
fn headings(rng: &mut ChaCha8Rng) -> [f64; N_SEG] {
    let yaw = FRAC_PI_2 + rng.random_range(-0.35..0.35);
    let amp = rng.random_range(0.2..0.6);
    let freq = rng.random_range(0.5..1.3);
    let phase = rng.random_range(0.0..std::f64::consts::TAU);
    let mut h = [0.0; N_SEG];
    for (k, hk) in h.iter_mut().enumerate() {
        let s = (k as f64 + 0.5) / N_SEG as f64;
        *hk = yaw + amp * (std::f64::consts::TAU * freq * s + phase).sin();
    }
    h
}

fn span_of(h: &[f64; N_SEG]) -> f64 {
    let (x, y) = h
        .iter()
        .fold((0.0, 0.0), |(x, y), a| (x + a.cos(), y + a.sin()));
    SEG_LEN * (x * x + y * y).sqrt()
}

impl Task for StraightenRope {
    fn spec(&self) -> &TaskSpec {
        &SPEC
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng, _spread: Spread) {
        let mut h = headings(rng);
        // Flatten the bend until the span is >= 0.93 L (pushing cannot pull the ends apart).
        let mean = h.iter().sum::<f64>() / N_SEG as f64;
        for _ in 0..8 {
            if span_of(&h) >= 0.93 * ROPE_LEN {
                break;
            }
            for a in &mut h {
                *a = mean + 0.7 * (*a - mean);
            }
        }
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let offset = sign * rng.random_range(0.03..0.07);
        let y_off = rng.random_range(-0.03..0.03);
        // Nodes relative to node 0, then shifted so the node centroid sits at the offset.
        let mut pts = [(0.0, 0.0); N_NODES];
        for k in 0..N_SEG {
            pts[k + 1] = (
                pts[k].0 + SEG_LEN * h[k].cos(),
                pts[k].1 + SEG_LEN * h[k].sin(),
            );
        }
        let cx = pts.iter().map(|p| p.0).sum::<f64>() / N_NODES as f64;
        let cy = pts.iter().map(|p| p.1).sum::<f64>() / N_NODES as f64;
        self.joints.lay(sim, (X_LINE + offset - cx, y_off - cy), &h);
        let nodes = self.nodes(sim);
        self.d_prev = shape_metrics(|k| (nodes[k].x, nodes[k].y)).0;
    }

    fn command(&self, sim: &Sim, a: &[f32]) -> PoseTarget {
        let z = if a[2] >= 0.5 { Z_HIGH } else { Z_LOW };
        let dz = (z - sim.tcp_pos().z) / POS_STEP;
        let dpos = DVec3::new(a[0] as f64, a[1] as f64, dz);
        delta_target(sim, dpos, None, 1.0, &BOUNDS)
    }

    fn observe(&self, sim: &Sim, obs: &mut [f32]) {
        let mut w = Writer::new(obs);
        w.extend(sim.tcp_pos().to_array());
        w.quat(sim.tcp_quat());
        for n in self.nodes(sim) {
            w.extend([n.x, n.y]);
        }
    }

    fn evaluate(&mut self, sim: &Sim) -> TaskEval {
        let nodes = self.nodes(sim);
        let (dev, span) = shape_metrics(|k| (nodes[k].x, nodes[k].y));
        let dense = (50.0 * (self.d_prev - dev)).clamp(0.0, 1.0);
        self.d_prev = dev;
        TaskEval {
            success: dev <= SUCCESS_DEV && span >= SUCCESS_SPAN * ROPE_LEN,
            dense_reward: dense,
        }
    }

    fn expert(&self, obs: &[f32], action: &mut [f32]) {
        let o = Reader::new(obs, &SPEC);
        let tcp = o.vec3("p_tcp");
        let xy = o.slice("rope_xy");
        let mut nodes = [(0.0, 0.0); N_NODES];
        for (k, n) in nodes.iter_mut().enumerate() {
            *n = (xy[2 * k] as f64, xy[2 * k + 1] as f64);
        }
        let (goal, z) = expert_goal(tcp, &nodes);
        let dx = ((goal.0 - tcp.x) / POS_STEP * EXPERT_GAIN).clamp(-1.0, 1.0);
        let dy = ((goal.1 - tcp.y) / POS_STEP * EXPERT_GAIN).clamp(-1.0, 1.0);
        action[0] = dx as f32;
        action[1] = dy as f32;
        action[2] = z;
    }

    fn disturbance(&self) -> DisturbanceKind {
        DisturbanceKind::RopeContact
    }

    fn disturbance_contact(&self, sim: &Sim) -> bool {
        let rope = |g: usize| self.is_rope_geom.get(g).copied().unwrap_or(false);
        let robot = |g: usize| sim.geom_owner(g) != GeomOwner::World;
        if sim.in_contact(robot, rope) {
            return true;
        }
        // A light rope pushed by the fingertips often separates by the end of a control
        // step, so also count fingertips within TOUCH_SLACK of it.
        let tcp = sim.tcp_pos();
        if tcp.z - TIP_BELOW_TCP > 2.0 * ROPE_RADIUS + TOUCH_SLACK {
            return false;
        }
        let nodes = self.nodes(sim).map(|n| (n.x, n.y));
        rope_dist((tcp.x, tcp.y), &nodes) < ROPE_RADIUS + FINGER_HALF + TOUCH_SLACK
    }
}

const EXPERT_GAIN: f64 = 1.5;
/// Score penalty per metre of travel to a node (m of deviation per m).
const TRAVEL_COST: f64 = 0.1;
/// Node deviation below which a node needs no push.
const TOL: f64 = 0.006;
/// Lateral reach (y) within which a node counts as in front of the fingertips.
const REACH_Y: f64 = 0.02;

fn seg_dist(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (vx, vy) = (b.0 - a.0, b.1 - a.1);
    let (wx, wy) = (p.0 - a.0, p.1 - a.1);
    let l2 = vx * vx + vy * vy;
    let t = if l2 > 1e-12 {
        ((wx * vx + wy * vy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (dx, dy) = (wx - t * vx, wy - t * vy);
    (dx * dx + dy * dy).sqrt()
}

fn rope_dist(p: (f64, f64), nodes: &[(f64, f64); N_NODES]) -> f64 {
    (0..N_SEG)
        .map(|k| seg_dist(p, nodes[k], nodes[k + 1]))
        .fold(f64::INFINITY, f64::min)
}

/// The expert's xy goal and discrete z (0 lowered, 1 raised) for this observation.
fn expert_goal(tcp: DVec3, nodes: &[(f64, f64); N_NODES]) -> ((f64, f64), f32) {
    let lowered = tcp.z < Z_LOW + 0.008;
    // Fingertips clear of the rope's top: safe to travel.
    let clear = tcp.z > 2.0 * ROPE_RADIUS + TIP_BELOW_TCP + 0.006;
    let contact_x = ROPE_RADIUS + FINGER_HALF;
    // Continue a push: a deviating node lies between the fingertips and the line. Pure x
    // motion: following the node along y would drag the rope lengthwise and bunch it.
    if lowered {
        let s = (tcp.x - X_LINE).signum();
        let ahead = nodes.iter().any(|&(x, y)| {
            s * (tcp.x - x) > 0.0 && (y - tcp.y).abs() < REACH_Y && s * (x - X_LINE) > TOL
        });
        if ahead {
            return ((X_LINE + s * contact_x, tcp.y), 0.0);
        }
    }
    // Next node: the largest deviation smoothed over its same-side neighbours, so a long
    // off-line stretch is pushed in its middle rather than at its tip.
    let e = nodes.map(|n| n.0 - X_LINE);
    let score = |k: usize| {
        let lo = k.saturating_sub(2);
        let hi = (k + 2).min(N_SEG);
        let same: f64 = (lo..=hi)
            .filter(|&i| e[i] * e[k] > 0.0)
            .map(|i| e[i].abs())
            .sum();
        let travel = ((nodes[k].0 - tcp.x).powi(2) + (nodes[k].1 - tcp.y).powi(2)).sqrt();
        e[k].abs() + 0.25 * same - TRAVEL_COST * travel
    };
    let j = (0..N_NODES)
        .max_by(|&a, &b| score(a).total_cmp(&score(b)))
        .unwrap_or(0);
    let (xj, yj) = nodes[j];
    let s = (xj - X_LINE).signum();
    // Approach point beyond the node, clear of every segment.
    let start = [0.02, 0.03, 0.045]
        .map(|c| (xj + s * (contact_x + c), yj))
        .into_iter()
        .find(|&p| rope_dist(p, nodes) > contact_x + 0.006)
        .unwrap_or((xj + s * (contact_x + 0.045), yj));
    let d = ((tcp.x - start.0).powi(2) + (tcp.y - start.1).powi(2)).sqrt();
    if d < 0.015 {
        // Near the approach point: lower while the last few millimetres close.
        (start, 0.0)
    } else if !clear {
        // Rise in place before travelling so the fingertips never drag the rope.
        ((tcp.x, tcp.y), 1.0)
    } else {
        (start, 1.0)
    }
}
