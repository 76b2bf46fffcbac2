//! Arrange-Boxes (paper Tab. "Arrange-Boxes"): push three boxes onto their three target
//! pads. Episode 200 steps, N_interv 15, N_noise 10.
//!
//! Scene: three 4 cm cubes (0.1 kg; red, green, blue) on the floor and three fixed 10 cm
//! target pads of matching colour (visual only) at x = 0.60, y = -0.15 / 0 / +0.15. Box `i`
//! belongs on pad `i`. The gripper is kept closed, pointing down, as a compact pusher.
//!
//! Observation (24, paper state only): `p_tcp` (6: the TCP position x y z, twice), `p_box`
//! (18: for box 0, 1, 2 in turn its centre x y z, twice: `b0 b0 b1 b1 b2 b2`). The targets
//! are fixed and box yaw does not enter success or reward, so no privileged fields are needed.
//! Action (3): `dp` = `dx dy dz` in [-1, 1] (x `POS_STEP` metres); no rotation, gripper
//! always closed.
//!
//! Success: every box centre within 3 cm (xy) of its pad centre and resting on the floor
//! (centre below 3.5 cm, i.e. not on top of another box). A 4 cm box within 3 cm of a
//! 10 cm pad's centre lies at least half on the pad.
//!
//! Dense reward (appendix "Built-in Expert Model", Arrange-Boxes):
//! `r_t = sum_i (d_i^(t-1) - d_i^(t))`, `d_i` the xy distance of box `i` to its pad centre,
//! minus 0.1 when no progress is made (`sum_i (d_i^(t-1) - d_i^(t)) <= 1 mm`). The previous
//! distances are task state, set at reset.
//!
//! Reset: box positions and yaws drawn from the episode rng (rejection sampling) in
//! x in [0.34, 0.47], y in [-0.22, 0.22], with >= 8 cm between boxes, >= 9 cm from every pad,
//! a push direction within 30 degrees of +x (a push much further off a finger face's normal
//! leaves the friction cone and the box slides sideways off the line), and each box's push
//! corridor (pre-push point to its pad) clear of the boxes still to be pushed and of the
//! pads already filled.
//!
//! Disturbance: Gaussian action noise for N_noise steps from a random step
//! (`DisturbanceKind::NoiseAtRandomStep`, applied by `Env`).
//!
//! Expert (Markovian: box choice and phase come from the observation alone). A box is done
//! within 1.2 cm of its pad. For each open box it plans a push: straight to the pad if no
//! other box lies in the corridor, else to a staging point in front of the pad
//! (x = 0.47) or back out to that line, with a pre-push point 7 cm behind the box opposite
//! the push. It keeps pushing the box the TCP is lined up behind, else takes the first box
//! whose pre-push point and corridor are free. Phases: lift to travel height (fingertips
//! ~5 cm up), move above the pre-push point, descend, push along the box-to-goal line
//! (slowing near the goal) while steering the TCP back onto that line; re-align low when
//! close behind the box, otherwise lift again, so it never drags through placed boxes.
//! Its goals stay 2 cm inside the safety workspace and outside the zone near the base the
//! arm cannot reach low (0.29 m); a box whose pre-push point falls outside is left alone.
//!
//! Figures (expert, 100 episodes per `EnvConfig` seed; tuned on seed 7, checked on 99 and
//! 12345): 100 % success nominal and 100 % with the disturbance on each seed, no safety
//! violations, 103-106 steps per episode nominal, 112-114 disturbed. From 100 scrambled
//! states (boxes anywhere in x 0.30-0.66, y +-0.25) it succeeds in 74 %: boxes within
//! ~0.33 m of the base cannot be pushed from behind, and boxes wedged between filled pads
//! are not always worked free.

use glam::{DQuat, DVec2, DVec3};
use mujoco_rs::prelude::MjtObjBase;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::sim::{PoseTarget, Sim, SimError};
use crate::task::{
    DisturbanceKind, POS_STEP, Reader, Spread, Task, TaskEval, TaskSpec, Writer, delta_target,
};

pub const SCENE: &str = r#"<mujoco model="arrange-boxes">
  <!-- No noslip pass (Pick-Cube needs it for grasps): pushing does not, and it costs
       about a third of the step here. -->
  <option timestep="0.002"/>
  <default>
    <default class="box">
      <geom type="box" size="0.02 0.02 0.02" mass="0.1"/>
    </default>
    <default class="pad">
      <geom type="box" size="0.05 0.05 0.0005" contype="0" conaffinity="0"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor" size="3 3 0.01" type="plane"/>
    <geom name="target0" class="pad" pos="0.60 -0.15 0.0005" rgba="0.9 0.4 0.4 0.5"/>
    <geom name="target1" class="pad" pos="0.60 0 0.0005" rgba="0.4 0.9 0.4 0.5"/>
    <geom name="target2" class="pad" pos="0.60 0.15 0.0005" rgba="0.4 0.4 0.9 0.5"/>
    <body name="box0" pos="0.40 -0.15 0.02">
      <freejoint name="box0"/>
      <geom name="box0" class="box" rgba="0.8 0.1 0.1 1"/>
    </body>
    <body name="box1" pos="0.40 0 0.02">
      <freejoint name="box1"/>
      <geom name="box1" class="box" rgba="0.1 0.7 0.1 1"/>
    </body>
    <body name="box2" pos="0.40 0.15 0.02">
      <freejoint name="box2"/>
      <geom name="box2" class="box" rgba="0.1 0.1 0.8 1"/>
    </body>
  </worldbody>
</mujoco>"#;

/// The task's facts are `hilrm`'s.
pub use hilrm::tasks::arrange_boxes::SPEC;

pub const N_BOXES: usize = 3;
/// Pad centres (xy, metres); box `i` belongs on pad `i`.
pub const TARGETS: [[f64; 2]; N_BOXES] = hilrm::tasks::arrange_boxes::TARGETS;
/// Box half size (4 cm cubes).
pub const HALF: f64 = 0.02;
/// Success: box centre within this xy distance of its pad centre.
pub const SUCCESS_TOL: f64 = 0.03;
/// Success: box centre below this height (resting on the floor, not on another box).
const ON_FLOOR_Z: f64 = 0.035;
/// Dense reward: less total progress than this (m) in a step counts as none.
const PROGRESS_EPS: f64 = 1e-3;
const NO_PROGRESS_PENALTY: f64 = 0.1;

/// Controller target box: a margin beyond the workspace in x, y and up; down only to a TCP
/// height where the closed fingertips (about 1.8 cm below the TCP) stay off the floor, so no
/// action presses into it.
const BOUNDS: ([f64; 3], [f64; 3]) = ([0.17, -0.37, 0.02], [0.77, 0.37, 0.35]);

// Reset sampling region and rules.
const X_RANGE: (f64, f64) = (0.34, 0.47);
const Y_RANGE: (f64, f64) = (-0.22, 0.22);
const MIN_BOX_SEP: f64 = 0.08;
const MIN_PAD_DIST: f64 = 0.09;
const MAX_PUSH_ANGLE: f64 = 30.0 * std::f64::consts::PI / 180.0;
/// Half width of a push corridor plus another box's half diagonal, with a margin.
const CORRIDOR_CLEAR: f64 = 0.065;
const MAX_TRIES: usize = 10_000;

// Expert geometry (TCP heights; the fingertips are ~1.8 cm lower).
/// Pushing height: fingertips ~6 mm above the floor.
const Z_PUSH: f64 = 0.024;
/// Travel height: fingertips ~5 cm above the floor, clear of the 4 cm boxes.
const Z_TRAVEL: f64 = 0.085;
/// Below this the TCP counts as low (pushing); above `Z_CLEAR` it may travel.
const Z_LOW: f64 = Z_PUSH + 0.012;
const Z_CLEAR: f64 = Z_TRAVEL - 0.015;
/// Pre-push point: this far behind the box centre (box half diagonal 2.8 cm + pusher
/// half width up to 2.5 cm + clearance).
const BEHIND: f64 = 0.07;
/// The expert is done with a box within this distance of its pad (tighter than success,
/// so a placed box has margin against small knocks).
const EXPERT_TOL: f64 = 0.012;
/// Push phase: the TCP's lateral offset from the box-to-pad line stays below this.
const LAT_TOL: f64 = 0.015;
/// A box this close (xy) to another box's pre-push point blocks the pusher's descent
/// (pusher half width 2.5 cm + box half diagonal 2.8 cm).
const BLOCKED: f64 = 0.055;
/// Closest (xy distance from the base) the TCP gets to the floor pointing down (measured:
/// 0.28 m straight ahead), with a margin.
const MIN_REACH: f64 = 0.29;
/// The expert keeps its xy goals this far inside the safety workspace.
const REACH_MARGIN: f64 = 0.02;
const BOX_HALF_DIAG: f64 = HALF * std::f64::consts::SQRT_2;
/// Closed-gripper half extents (xy) at box height, measured by contact.
const PUSHER_HALF: [f64; 2] = [0.011, 0.025];
/// Staging points: in front of each pad (x), from where a straight +x push reaches it.
const STAGING_X: f64 = 0.47;
/// A box this close to its staging point counts as staged.
const STAGING_TOL: f64 = 0.02;
/// Above the pre-push point within this xy distance: descend.
const NEAR_PRE: f64 = 0.012;

pub fn build() -> Result<(Sim, Box<dyn Task>), SimError> {
    let sim = Sim::from_scene("arrange-boxes", SCENE)?;
    let task = ArrangeBoxes::new(&sim)?;
    Ok((sim, Box::new(task)))
}

pub struct ArrangeBoxes {
    boxes: [usize; N_BOXES],
    /// The boxes' free joints in qpos.
    box_qpos: [usize; N_BOXES],
    /// Box-to-pad distances after the last evaluation (or reset): the dense reward's d^(t-1).
    prev_dist: [f64; N_BOXES],
}

const JOINTS: [&str; N_BOXES] = ["box0", "box1", "box2"];

impl ArrangeBoxes {
    pub fn new(sim: &Sim) -> Result<Self, SimError> {
        let (mut boxes, mut box_qpos) = ([0; N_BOXES], [0; N_BOXES]);
        for ((b, q), name) in boxes.iter_mut().zip(&mut box_qpos).zip(JOINTS) {
            *b = sim.id(MjtObjBase::mjOBJ_BODY, name)?;
            *q = sim.joint_qpos_adr(sim.id(MjtObjBase::mjOBJ_JOINT, name)?);
        }
        Ok(Self {
            boxes,
            box_qpos,
            prev_dist: [0.0; N_BOXES],
        })
    }

    /// xy distance of each box to its pad.
    pub fn distances(&self, sim: &Sim) -> [f64; N_BOXES] {
        std::array::from_fn(|i| dist_to_target(i, sim.body_pos(self.boxes[i]).truncate()))
    }
}

fn target(i: usize) -> DVec2 {
    DVec2::from_array(TARGETS[i])
}

fn dist_to_target(i: usize, p: DVec2) -> f64 {
    (target(i) - p).length()
}

/// Distance from `p` to the segment `a`-`b`.
fn seg_dist(p: DVec2, a: DVec2, b: DVec2) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (a + ab * t - p).length()
}

/// Whether box start positions give a layout whose boxes can be pushed in the order 0, 1, 2
/// (see the module doc).
fn layout_ok(b: &[DVec2; N_BOXES]) -> bool {
    for i in 0..N_BOXES {
        let to = target(i) - b[i];
        if to.y.abs().atan2(to.x) > MAX_PUSH_ANGLE {
            return false;
        }
        if (0..N_BOXES).any(|j| dist_to_target(j, b[i]) < MIN_PAD_DIST) {
            return false;
        }
        if (0..i).any(|j| (b[i] - b[j]).length() < MIN_BOX_SEP) {
            return false;
        }
        let pre = b[i] - to.normalize() * BEHIND;
        let later_box_in_way =
            (i + 1..N_BOXES).any(|j| seg_dist(b[j], pre, target(i)) < CORRIDOR_CLEAR);
        let placed_in_way = (0..i).any(|j| seg_dist(target(j), pre, target(i)) < CORRIDOR_CLEAR);
        if later_box_in_way || placed_in_way {
            return false;
        }
    }
    true
}

/// How far the closed gripper reaches from the TCP in direction `u` (xy).
fn pusher_support(u: DVec2) -> f64 {
    PUSHER_HALF[0] * u.x.abs() + PUSHER_HALF[1] * u.y.abs()
}

/// `p` clamped (xy) into the safety workspace less `REACH_MARGIN`, and out of the region
/// near the base the arm cannot reach low with the gripper pointing down.
fn clamp_reach(p: DVec2) -> DVec2 {
    let w = SPEC.safety.workspace;
    let m = REACH_MARGIN;
    let p = p.clamp(
        DVec2::new(w.min[0] + m, w.min[1] + m),
        DVec2::new(w.max[0] - m, w.max[1] - m),
    );
    let r = p.length();
    if r < MIN_REACH && r > 1e-9 {
        p * (MIN_REACH / r)
    } else {
        p
    }
}

/// The TCP (xy) is behind box `b` on its line to `goal`, close enough to push it.
fn in_push_pose(tcp: DVec2, b: DVec2, goal: DVec2) -> bool {
    let u = (goal - b).normalize_or_zero();
    let rel = tcp - b;
    let along = rel.dot(u);
    along < -0.015 && along > -(BEHIND + 0.025) && rel.dot(u.perp()).abs() < LAT_TOL
}

/// One box's next push, planned from the box positions alone.
#[derive(Clone, Copy, Debug)]
struct Push {
    /// Where this push takes the box: its pad, or a staging point in front of the pad when
    /// the straight way is blocked.
    goal: DVec2,
    /// Where the pusher comes down: behind the box, opposite `goal`, inside the workspace.
    pre: DVec2,
    /// The pusher clears the box at `pre` (false when the workspace edge cuts it off).
    reachable: bool,
    /// No other box where the pusher comes down.
    pre_free: bool,
    /// No other box in the corridor the box sweeps on its way to `goal`.
    path_free: bool,
}

fn plan(boxes: &[DVec2; N_BOXES], i: usize) -> Push {
    let b = boxes[i];
    let others = || (0..N_BOXES).filter(move |&j| j != i).map(|j| boxes[j]);
    let push_to = |goal: DVec2| {
        let u = (goal - b).normalize_or_zero();
        let pre = clamp_reach(b - u * BEHIND);
        Push {
            goal,
            pre,
            reachable: (b - pre).dot(u) > BOX_HALF_DIAG + pusher_support(u) + 0.003,
            pre_free: others().all(|o| (o - pre).length() >= BLOCKED),
            path_free: others().all(|o| seg_dist(o, b, goal) >= CORRIDOR_CLEAR),
        }
    };
    // The pad itself; else a staging point in front of the pad; else back out to the
    // staging line first (a box wedged between the pads).
    let direct = push_to(target(i));
    if direct.path_free {
        return direct;
    }
    let detours = [
        DVec2::new(STAGING_X, TARGETS[i][1]),
        DVec2::new(STAGING_X, b.y),
    ];
    detours
        .into_iter()
        .filter(|&g| (g - b).length() > STAGING_TOL)
        .map(push_to)
        .find(|p| p.reachable && p.pre_free && p.path_free)
        .unwrap_or(direct)
}

/// Box start positions by rejection sampling; `None` if `MAX_TRIES` draws all fail.
fn sample_layout(rng: &mut ChaCha8Rng) -> Option<[DVec2; N_BOXES]> {
    (0..MAX_TRIES).find_map(|_| {
        let cand: [DVec2; N_BOXES] = std::array::from_fn(|_| {
            DVec2::new(
                rng.random_range(X_RANGE.0..X_RANGE.1),
                rng.random_range(Y_RANGE.0..Y_RANGE.1),
            )
        });
        layout_ok(&cand).then_some(cand)
    })
}

/// A layout that satisfies `layout_ok`, used if sampling ever runs out of tries.
const FALLBACK: [[f64; 2]; N_BOXES] = [[0.40, -0.15], [0.40, 0.0], [0.40, 0.15]];

impl Task for ArrangeBoxes {
    fn spec(&self) -> &TaskSpec {
        &SPEC
    }

    fn reset(&mut self, sim: &mut Sim, rng: &mut ChaCha8Rng, _spread: Spread) {
        let pos = sample_layout(rng).unwrap_or(FALLBACK.map(DVec2::from_array));
        let quarter = std::f64::consts::FRAC_PI_4;
        for (i, p) in pos.iter().enumerate() {
            // A cube looks the same every quarter turn: +-45 degrees covers all yaws.
            let yaw = rng.random_range(-quarter..quarter);
            sim.set_free_joint_at(
                self.box_qpos[i],
                p.extend(HALF),
                DQuat::from_rotation_z(yaw),
            );
            self.prev_dist[i] = dist_to_target(i, *p);
        }
    }

    fn command(&self, sim: &Sim, a: &[f32]) -> PoseTarget {
        let dpos = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        delta_target(sim, dpos, None, 1.0, &BOUNDS)
    }

    fn observe(&self, sim: &Sim, obs: &mut [f32]) {
        let mut w = Writer::new(obs);
        let tcp = sim.tcp_pos().to_array();
        w.extend(tcp);
        w.extend(tcp);
        for &b in &self.boxes {
            let p = sim.body_pos(b).to_array();
            w.extend(p);
            w.extend(p);
        }
    }

    fn evaluate(&mut self, sim: &Sim) -> TaskEval {
        let d = self.distances(sim);
        let progress: f64 = (0..N_BOXES).map(|i| self.prev_dist[i] - d[i]).sum();
        self.prev_dist = d;
        let dense = if progress > PROGRESS_EPS {
            progress
        } else {
            progress - NO_PROGRESS_PENALTY
        };
        let success =
            (0..N_BOXES).all(|i| d[i] <= SUCCESS_TOL && sim.body_pos(self.boxes[i]).z < ON_FLOOR_Z);
        TaskEval {
            success,
            dense_reward: dense,
        }
    }

    fn expert(&self, obs: &[f32], action: &mut [f32]) {
        let o = Reader::new(obs, &SPEC);
        let tcp = o.vec3("p_tcp");
        let p_box = o.slice("p_box");
        let box_xy = |i: usize| DVec2::new(p_box[6 * i] as f64, p_box[6 * i + 1] as f64);
        let boxes: [DVec2; N_BOXES] = std::array::from_fn(box_xy);
        let plans: [Push; N_BOXES] = std::array::from_fn(|i| plan(&boxes, i));
        let open = |i: usize| dist_to_target(i, boxes[i]) > EXPERT_TOL && plans[i].reachable;
        let low = tcp.z < Z_LOW;
        // Keep pushing the box the pusher is already lined up behind; else prefer a box
        // that can be pushed now without disturbing the others.
        let engaged = |i: usize| low && in_push_pose(tcp.truncate(), boxes[i], plans[i].goal);
        let pick = |ok: &dyn Fn(&Push) -> bool| (0..N_BOXES).find(|&i| open(i) && ok(&plans[i]));
        let chosen = (0..N_BOXES)
            .find(|&i| open(i) && engaged(i))
            .or_else(|| pick(&|p| p.pre_free && p.path_free))
            .or_else(|| pick(&|p| p.pre_free))
            .or_else(|| pick(&|_| true));
        let Some(i) = chosen else {
            // Nothing left that can be pushed: wait at travel height.
            action.fill(0.0);
            action[2] = ((Z_TRAVEL - tcp.z) / POS_STEP).clamp(-1.0, 1.0) as f32;
            return;
        };
        let Push { goal, pre, .. } = plans[i];
        let b = boxes[i];
        let to = goal - b;
        let d = to.length();
        let u = to / d;
        let n = u.perp();
        let rel = tcp.truncate() - b;
        let along = rel.dot(u);
        let lat = rel.dot(n);
        let to_pre = pre - tcp.truncate();

        // Commanded displacement this step (metres).
        let step = if engaged(i) {
            // Push: along the box-to-pad line, slowing near the pad, steering the TCP back
            // onto the line through the box centre.
            let speed = d.clamp(0.008, 0.025);
            let xy = u * speed - n * lat;
            xy.extend(Z_PUSH - tcp.z)
        } else if to_pre.length() < NEAR_PRE {
            to_pre.extend(Z_PUSH - tcp.z)
        } else if low && along < -0.025 && to_pre.length() < 0.05 {
            // Close behind the box but off the line: re-align without lifting.
            to_pre.extend(Z_PUSH - tcp.z)
        } else if tcp.z < Z_CLEAR {
            DVec3::new(0.0, 0.0, Z_TRAVEL - tcp.z)
        } else {
            to_pre.extend(Z_TRAVEL - tcp.z)
        };
        // Never ask for a TCP position outside the workspace (less a margin).
        let tcp_goal = clamp_reach((tcp + step).truncate()).extend(tcp.z + step.z);
        let a = (tcp_goal - tcp) / POS_STEP * 1.5;
        for k in 0..3 {
            action[k] = (a[k] as f32).clamp(-1.0, 1.0);
        }
    }

    fn disturbance(&self) -> DisturbanceKind {
        DisturbanceKind::NoiseAtRandomStep
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fallback_layout_is_valid() {
        assert!(layout_ok(&FALLBACK.map(DVec2::from_array)));
    }

    #[test]
    fn sampling_finds_layouts_quickly() {
        for seed in 0..200 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let layout = sample_layout(&mut rng).expect("a layout within MAX_TRIES");
            assert!(layout_ok(&layout));
        }
    }
}
