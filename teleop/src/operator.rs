//! Simulated operators: people who decide *when* to take over (the HIL-RM protocol; the
//! expert supplies *what*). The paper's premise (introduction, Fig. 1) is that this timing
//! is late and inconsistent: two operators marked the same 100 failure videos five times
//! each; for the first over 50 % of repeated marks differ by more than 10 frames at 30 fps,
//! for the second 39 % differ by 20–50 frames and 13 % by more than 100.
//!
//! A model is three parts, all seeded:
//! - a **trigger** (when a person would see the policy failing): the task's progress measure
//!   (dense reward) has not reached a new best for `stall_steps` steps in which the arm was
//!   not heading where the expert would head (`follow_cos`: a person watching the arm travel
//!   to the next box does not call that a stall; without this an ideal operator holds 75 %
//!   of the Arrange-Boxes expert's own steps); a safety violation is
//!   imminent (the TCP, moving on, would leave the workspace through a wall or the ceiling
//!   within `lookahead` steps — not the floor: the work is on the table — or a speed is
//!   within `speed_frac` of its limit); or the applied motion has pointed away from
//!   the expert's for `deviation_steps` steps;
//! - a **reaction delay**, drawn per event: lognormal(median, σ) + uniform(0, `judge_s`)
//!   (how long this person waits to be sure) + with probability `lapse_p` a lapse of
//!   uniform(`lapse_min_s`, `lapse_max_s`) (looked away, missed the first cue). Once decided
//!   the person presses even if the cue has passed;
//! - a **release rule**: hand back once the expert has recovered the situation (progress
//!   `recover_gain` above the best the policy had reached, after at least `min_hold` steps)
//!   or after `max_hold` steps, again after a (shorter) drawn delay.

use std::str::FromStr;

use anyhow::{Result, bail};
use hilrm::TaskSpec;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use shm_schema::config::SimOperatorOverrides;
use shm_schema::{Frame, Source, frame};

use crate::Operator;

/// Seconds per control step (every HIL-RM task runs at 10 Hz).
pub const CONTROL_DT: f64 = hilrm::CONTROL_DT;

/// A drawn delay in seconds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Delay {
    /// Median of the lognormal reaction part (0 = none).
    pub median_s: f64,
    /// σ of its logarithm.
    pub sigma: f64,
    /// Uniform(0, judge_s) added: the person waits to be sure.
    pub judge_s: f64,
    /// Probability of a lapse, which adds uniform(lapse_min_s, lapse_max_s).
    pub lapse_p: f64,
    pub lapse_min_s: f64,
    pub lapse_max_s: f64,
}

impl Delay {
    pub const NONE: Delay = Delay {
        median_s: 0.0,
        sigma: 0.0,
        judge_s: 0.0,
        lapse_p: 0.0,
        lapse_min_s: 0.0,
        lapse_max_s: 0.0,
    };

    pub fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        let mut d = 0.0;
        if self.median_s > 0.0 {
            let z: f64 = StandardNormal.sample(rng);
            d += self.median_s * (self.sigma * z).exp();
        }
        if self.judge_s > 0.0 {
            d += rng.random_range(0.0..self.judge_s);
        }
        if self.lapse_p > 0.0 && rng.random_bool(self.lapse_p.clamp(0.0, 1.0)) {
            d += rng.random_range(self.lapse_min_s..=self.lapse_max_s.max(self.lapse_min_s));
        }
        d
    }

    /// Whole control steps until a person who decided now acts (0 = this step).
    pub fn sample_steps(&self, rng: &mut ChaCha8Rng) -> u32 {
        (self.sample(rng) / CONTROL_DT - 1e-9).ceil().max(0.0) as u32
    }
}

/// A `follow_cos` that turns the stall's following rule off (the rule before 2026-12-22).
pub const FOLLOW_OFF: f32 = 2.0;

/// Every parameter of a simulated operator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SimParams {
    pub stall_steps: u32,
    /// A new best progress must beat the old one by this much.
    pub progress_eps: f32,
    /// Imminent exit: the TCP, moving on for `lookahead` steps, would come within
    /// `margin_m` of a workspace wall.
    pub lookahead: f64,
    pub margin_m: f64,
    /// Imminent over-speed: joint or TCP speed above this fraction of its limit.
    pub speed_frac: f64,
    /// Deviation: the applied translation's cosine with the expert's below `deviation_cos`
    /// for `deviation_steps` consecutive steps (0 = off), while the expert wants to move.
    pub deviation_steps: u32,
    pub deviation_cos: f32,
    /// Stall: a step without progress whose applied translation has at least this cosine
    /// with the expert's (both moving) is not counted; above 1 every such step counts (the
    /// rule before 2026-12-22).
    pub follow_cos: f32,
    pub reaction: Delay,
    pub release: Delay,
    pub min_hold: u32,
    pub max_hold: u32,
    pub recover_gain: f32,
}

/// The named models (docs/operators.md, "Simulated operators").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// Reacts at the step the trigger fires and hands back at once when recovered.
    Ideal,
    /// Fig. 1's first operator: lognormal(0.8 s, σ 0.5), no lapses.
    Consistent,
    /// Fig. 1's second operator: lognormal(0.5 s, σ 0.3) + uniform(0, 2.2 s), and a lapse
    /// of 4–8 s with probability 0.075.
    Inconsistent,
}

impl FromStr for Preset {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "sim-ideal" => Preset::Ideal,
            "sim-consistent" => Preset::Consistent,
            "sim-inconsistent" => Preset::Inconsistent,
            other => bail!(
                "unknown simulated operator {other:?} (sim-ideal | sim-consistent | \
                 sim-inconsistent)"
            ),
        })
    }
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Ideal => "sim-ideal",
            Preset::Consistent => "sim-consistent",
            Preset::Inconsistent => "sim-inconsistent",
        }
    }

    pub fn params(self) -> SimParams {
        let base = SimParams {
            stall_steps: 5,
            progress_eps: 1e-3,
            lookahead: 2.0,
            margin_m: 0.01,
            speed_frac: 0.9,
            deviation_steps: 4,
            deviation_cos: 0.0,
            follow_cos: 0.5,
            reaction: Delay::NONE,
            release: Delay::NONE,
            min_hold: 5,
            max_hold: 20,
            recover_gain: 0.25,
        };
        match self {
            Preset::Ideal => base,
            Preset::Consistent => SimParams {
                reaction: Delay {
                    median_s: 0.8,
                    sigma: 0.5,
                    ..Delay::NONE
                },
                release: Delay {
                    median_s: 0.4,
                    sigma: 0.5,
                    ..Delay::NONE
                },
                ..base
            },
            Preset::Inconsistent => SimParams {
                reaction: Delay {
                    median_s: 0.5,
                    sigma: 0.3,
                    judge_s: 2.2,
                    lapse_p: 0.075,
                    lapse_min_s: 4.0,
                    lapse_max_s: 8.0,
                },
                release: Delay {
                    median_s: 0.4,
                    sigma: 0.5,
                    judge_s: 1.0,
                    ..Delay::NONE
                },
                ..base
            },
        }
    }
}

impl SimParams {
    /// The preset with `[teleop.sim]` applied; a value that would make no person (negative
    /// or non-finite times, a probability outside [0, 1], a lapse or hold range upside
    /// down) is refused with its key named.
    pub fn with_overrides(mut self, o: &SimOperatorOverrides) -> Result<Self> {
        fn set<T: Copy>(dst: &mut T, v: Option<T>) {
            if let Some(v) = v {
                *dst = v;
            }
        }
        let r = &mut self.reaction;
        set(&mut self.stall_steps, o.stall_steps);
        set(&mut r.median_s, o.delay_median_s);
        set(&mut r.sigma, o.delay_sigma);
        set(&mut r.judge_s, o.delay_judge_s);
        set(&mut r.lapse_p, o.lapse_p);
        set(&mut r.lapse_min_s, o.lapse_min_s);
        set(&mut r.lapse_max_s, o.lapse_max_s);
        set(&mut self.min_hold, o.min_hold);
        set(&mut self.max_hold, o.max_hold);
        set(&mut self.recover_gain, o.recover_gain);
        set(&mut self.follow_cos, o.follow_cos);
        if !self.follow_cos.is_finite() || self.follow_cos < -1.0 {
            bail!(
                "[teleop.sim] follow_cos = {}: a cosine in [-1, 1] (above 1: off)",
                self.follow_cos
            );
        }
        let r = &self.reaction;
        for (key, v) in [
            ("delay_median_s", r.median_s),
            ("delay_sigma", r.sigma),
            ("delay_judge_s", r.judge_s),
            ("lapse_min_s", r.lapse_min_s),
            ("lapse_max_s", r.lapse_max_s),
            ("recover_gain", f64::from(self.recover_gain)),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("[teleop.sim] {key} = {v}: must be a finite number >= 0");
            }
        }
        if !(0.0..=1.0).contains(&r.lapse_p) {
            bail!(
                "[teleop.sim] lapse_p = {}: a probability, in [0, 1]",
                r.lapse_p
            );
        }
        if r.lapse_p > 0.0 && r.lapse_min_s > r.lapse_max_s {
            bail!(
                "[teleop.sim] lapse_min_s = {} is above lapse_max_s = {}",
                r.lapse_min_s,
                r.lapse_max_s
            );
        }
        if self.stall_steps == 0 {
            bail!("[teleop.sim] stall_steps = 0: at least one step without progress");
        }
        if self.max_hold == 0 || self.min_hold > self.max_hold {
            bail!(
                "[teleop.sim] min_hold = {}, max_hold = {}: need 1 <= max_hold and min_hold <= max_hold",
                self.min_hold,
                self.max_hold
            );
        }
        Ok(self)
    }
}

/// Why the operator decided to take over.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Cue {
    Stall,
    ImminentViolation,
    Deviation,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    Watching,
    /// Decided at a cue; presses at step `at`.
    Reacting {
        at: u32,
    },
    /// In control since `since`; recovered once progress reaches `target`.
    InControl {
        since: u32,
        target: f32,
    },
    /// Decided to hand back; lets go at step `at`.
    Releasing {
        at: u32,
    },
}

/// A seeded simulated person (see the module comment).
pub struct SimOperator {
    p: SimParams,
    spec: TaskSpec,
    rng: ChaCha8Rng,
    phase: Phase,
    best: f32,
    since_best: u32,
    deviating: u32,
    prev_expert: [f32; 3],
    has_prev: bool,
    prev_tcp: [f64; 3],
    /// `prev_tcp` is a real position (a FIRST frame's facts are the reset's, not a step's).
    has_tcp: bool,
    /// Which imminent violation was seen last (for the log).
    imminent_what: &'static str,
    pub last_cue: Option<Cue>,
}

impl SimOperator {
    pub fn new(p: SimParams, spec: TaskSpec, seed: u64) -> Self {
        Self {
            p,
            spec,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6f70_6572_6174_6f72),
            phase: Phase::Watching,
            best: f32::MIN,
            since_best: 0,
            deviating: 0,
            prev_expert: [0.0; 3],
            has_prev: false,
            prev_tcp: [0.0; 3],
            has_tcp: false,
            imminent_what: "",
            last_cue: None,
        }
    }

    pub fn params(&self) -> &SimParams {
        &self.p
    }

    fn n_trans(&self) -> usize {
        self.spec.action.continuous.len().min(3)
    }

    /// The cue this frame gives, if any (updates the progress and deviation trackers).
    fn cue(&mut self, f: &Frame) -> Option<Cue> {
        // The motion that led here against what the expert wanted there, as (cosine, speed
        // ratio): `None` unless both move (the expert by more than 0.3 of full scale).
        let n = self.n_trans();
        let agreement = self.has_prev.then(|| {
            let (mut dot, mut na, mut ne) = (0.0f32, 0.0f32, 0.0f32);
            for i in 0..n {
                dot += f.applied[i] * self.prev_expert[i];
                na += f.applied[i] * f.applied[i];
                ne += self.prev_expert[i] * self.prev_expert[i];
            }
            let (na, ne) = (na.sqrt(), ne.sqrt());
            (ne > 0.3 && na > 1e-3).then(|| (dot / (na * ne), na / ne))
        });
        let agreement = agreement.flatten();
        let level = self.level(f);
        // Following: heading where the expert heads, at a third of its speed or more.
        let following =
            agreement.is_some_and(|(cos, speed)| cos >= self.p.follow_cos && speed >= 1.0 / 3.0);
        if level > self.best + self.p.progress_eps {
            self.best = level;
            self.since_best = 0;
        } else if !following {
            self.since_best += 1;
        }
        if self.has_prev && self.p.deviation_steps > 0 {
            if agreement.is_some_and(|(cos, _)| cos < self.p.deviation_cos) {
                self.deviating += 1;
            } else {
                self.deviating = 0;
            }
        }
        let tcp = tcp_mid(f);
        let imminent = if self.has_tcp {
            self.imminent(f, tcp)
        } else {
            None
        };
        self.prev_tcp = tcp;
        self.has_tcp = !f.has(frame::FIRST);
        if let Some(what) = imminent {
            tracing::info!(
                step = f.id.step,
                what,
                tcp = ?tcp,
                joint_vel_ratio = f.facts.joint_vel_ratio,
                tcp_speed = f.facts.tcp_speed,
                "imminent violation seen"
            );
            self.imminent_what = what;
            Some(Cue::ImminentViolation)
        } else if self.p.stall_steps > 0 && self.since_best >= self.p.stall_steps {
            Some(Cue::Stall)
        } else if self.p.deviation_steps > 0 && self.deviating >= self.p.deviation_steps {
            Some(Cue::Deviation)
        } else {
            None
        }
    }

    /// Which imminent violation the frame shows, if any.
    fn imminent(&self, f: &Frame, tcp: [f64; 3]) -> Option<&'static str> {
        let s = &self.spec.safety;
        if f.facts.joint_vel_ratio >= self.p.speed_frac * s.joint_vel_fraction {
            return Some("imminent_joint_speed");
        }
        if f.facts.tcp_speed >= self.p.speed_frac * s.tcp_speed_max {
            return Some("imminent_tcp_speed");
        }
        let w = &s.workspace;
        // Not the floor: every HIL-RM task works on the table, so heading down to it is
        // normal (grasping), and the controller's target box stops short of it anyway.
        const EXIT: [&str; 3] = ["imminent_exit_x", "imminent_exit_y", "imminent_exit_z"];
        (0..3)
            .find(|&i| {
                let v = tcp[i] - self.prev_tcp[i];
                let ahead = tcp[i] + self.p.lookahead * v;
                (i < 2 && v < 0.0 && ahead < w.min[i] + self.p.margin_m)
                    || (v > 0.0 && ahead > w.max[i] - self.p.margin_m)
            })
            .map(|i| EXIT[i])
    }

    /// The progress the operator watches: the task's level where its dense reward is a
    /// per-step change (Arrange-Boxes, Straighten-Rope: `TaskId::progress_level`), else the
    /// dense reward (a level already).
    fn level(&self, f: &Frame) -> f32 {
        self.spec
            .id
            .progress_level(f.obs())
            .unwrap_or(f.dense_reward)
    }

    fn reset_watch(&mut self, f: &Frame) {
        self.best = self.level(f);
        self.since_best = 0;
        self.deviating = 0;
    }
}

fn tcp_mid(f: &Frame) -> [f64; 3] {
    let (a, b) = (f.facts.tcp_min, f.facts.tcp_max);
    [
        (a[0] + b[0]) / 2.0,
        (a[1] + b[1]) / 2.0,
        (a[2] + b[2]) / 2.0,
    ]
}

impl Operator for SimOperator {
    fn wants_expert(&self) -> bool {
        // The deviation cue and the stall's following rule compare the applied motion with
        // the expert's.
        self.p.deviation_steps > 0 || self.p.follow_cos < FOLLOW_OFF
    }

    fn cause(&self) -> &'static str {
        match self.last_cue {
            Some(Cue::Stall) => "stall",
            Some(Cue::ImminentViolation) => self.imminent_what,
            Some(Cue::Deviation) => "deviation",
            None => "",
        }
    }

    fn decide(&mut self, f: &Frame, expert: &[f32]) -> bool {
        let step = f.id.step;
        if f.has(frame::FIRST) {
            self.phase = Phase::Watching;
            self.best = f32::MIN;
            self.has_prev = false;
            // The last episode's TCP is no reference: the reset moved the arm.
            self.has_tcp = false;
            self.last_cue = None;
        }
        let cue = self.cue(f);
        let n = self.n_trans().min(expert.len());
        self.prev_expert = [0.0; 3];
        self.prev_expert[..n].copy_from_slice(&expert[..n]);
        self.has_prev = true;
        if f.has(frame::DONE) {
            self.phase = Phase::Watching;
            return false;
        }
        // The watchdog refused the segment (limit reached): let go and watch again.
        let refused = matches!(
            self.phase,
            Phase::InControl { .. } | Phase::Releasing { .. }
        ) && f.applied_source != Source::Intervention as u32;
        if refused {
            self.phase = Phase::Watching;
            self.reset_watch(f);
            return false;
        }
        loop {
            match self.phase {
                Phase::Watching => {
                    let Some(c) = cue else { return false };
                    self.last_cue = Some(c);
                    let d = self.p.reaction.sample_steps(&mut self.rng);
                    self.phase = Phase::Reacting { at: step + d };
                }
                Phase::Reacting { at } => {
                    if step < at {
                        return false;
                    }
                    // Recovered = clearly beyond the best the policy had reached.
                    let target = self.best.max(self.level(f)) + self.p.recover_gain;
                    self.phase = Phase::InControl {
                        since: step,
                        target,
                    };
                    return true;
                }
                Phase::InControl { since, target } => {
                    let held = step - since;
                    let recovered = held >= self.p.min_hold && self.level(f) >= target;
                    if !(recovered || held >= self.p.max_hold) {
                        return true;
                    }
                    let d = self.p.release.sample_steps(&mut self.rng);
                    self.phase = Phase::Releasing { at: step + d };
                }
                Phase::Releasing { at } => {
                    if step < at {
                        return true;
                    }
                    self.phase = Phase::Watching;
                    self.reset_watch(f);
                    return false;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilrm::TaskId;

    #[test]
    fn overrides_apply_and_impossible_people_are_refused() {
        let o = SimOperatorOverrides {
            delay_median_s: Some(1.5),
            lapse_p: Some(0.0),
            max_hold: Some(30),
            recover_gain: Some(0.1),
            ..Default::default()
        };
        let p = Preset::Inconsistent.params().with_overrides(&o).unwrap();
        assert_eq!(p.reaction.median_s, 1.5);
        assert_eq!(p.reaction.lapse_p, 0.0);
        assert_eq!(p.max_hold, 30);
        assert_eq!(p.recover_gain, 0.1);
        // Untouched keys keep the preset's values.
        assert_eq!(p.reaction.judge_s, 2.2);
        for (o, key) in [
            (
                SimOperatorOverrides {
                    delay_sigma: Some(-0.1),
                    ..Default::default()
                },
                "delay_sigma",
            ),
            (
                SimOperatorOverrides {
                    delay_judge_s: Some(f64::NAN),
                    ..Default::default()
                },
                "delay_judge_s",
            ),
            (
                SimOperatorOverrides {
                    lapse_min_s: Some(9.0),
                    ..Default::default()
                },
                "lapse_min_s",
            ),
            (
                SimOperatorOverrides {
                    recover_gain: Some(-0.5),
                    ..Default::default()
                },
                "recover_gain",
            ),
            (
                SimOperatorOverrides {
                    stall_steps: Some(0),
                    ..Default::default()
                },
                "stall_steps",
            ),
        ] {
            let err = Preset::Inconsistent
                .params()
                .with_overrides(&o)
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{err}");
        }
    }

    fn spec() -> TaskSpec {
        *TaskId::PickCube.spec()
    }

    /// The share of steps `p`'s operator holds control while the task's own expert drives
    /// the real environment (the expert's action is applied whoever is in control): the
    /// intervention ratio a policy as good as the expert would see.
    fn expert_taken_over(task: TaskId, p: SimParams, episodes: u64) -> f64 {
        use shm_schema::{Command, Verdict};
        use simhost::process::Plant;
        let mut plant = Plant::new(simhost::EnvConfig::new(task, 7), 1).unwrap();
        let mut o = SimOperator::new(p, *task.spec(), 3);
        plant.reset(shm_schema::EpisodeEnd::None, shm_schema::Reason::None);
        let mut expert = vec![0.0f32; task.spec().action.dim()];
        let (mut steps, mut held, mut done) = (0u32, 0u32, 0);
        while done < episodes {
            plant.env.expert_action(&mut expert);
            let in_control = o.decide(&plant.frame, &expert);
            let mut c = Command::zeroed();
            c.id = plant.frame.id;
            if plant.frame.has(frame::DONE) {
                c.verdict = Verdict::Reset as u32;
                done += 1;
            } else {
                c.verdict = Verdict::Apply as u32;
                c.source = if in_control {
                    Source::Intervention
                } else {
                    Source::Policy
                } as u32;
                c.action[..expert.len()].copy_from_slice(&expert);
                steps += 1;
                held += u32::from(in_control);
            }
            assert!(plant.apply(&c).unwrap());
        }
        f64::from(held) / f64::from(steps)
    }

    #[test]
    fn the_operator_leaves_the_expert_alone_on_every_task() {
        for task in TaskId::ALL {
            let share = expert_taken_over(task, Preset::Ideal.params(), 3);
            assert!(
                share < 0.05,
                "{}: the operator holds {:.0} % of the expert's own steps",
                task.name(),
                100.0 * share
            );
        }
        // Without the following rule the travel between boxes, and to the rope's next
        // grip, is a stall (75 % and 66 % of the expert's steps held when measured).
        let mut old = Preset::Ideal.params();
        old.follow_cos = FOLLOW_OFF;
        for task in [TaskId::ArrangeBoxes, TaskId::StraightenRope] {
            let share = expert_taken_over(task, old, 3);
            assert!(
                share > 0.2,
                "{}: old rule held {:.0} %",
                task.name(),
                100.0 * share
            );
        }
    }

    /// An ideal operator (no deviation cue) that has seen an episode's first frame, the
    /// workspace, and a frame to go on with (flags cleared).
    fn watching_ideal() -> (SimOperator, hilrm::Workspace, Frame) {
        let p = no_deviation(Preset::Ideal.params());
        let mut o = SimOperator::new(p, spec(), 1);
        let w = spec().safety.workspace;
        let mut f = frame(0, 0.0, frame::FIRST, Source::None);
        o.decide(&f, &[]);
        f.flags = 0;
        (o, w, f)
    }

    fn frame(step: u32, dense: f32, flags: u32, src: Source) -> Frame {
        let mut f = Frame::zeroed();
        f.id.step = step;
        f.dense_reward = dense;
        f.flags = flags;
        f.applied_source = src as u32;
        // Mid-workspace, at rest.
        let w = spec().safety.workspace;
        for i in 0..3 {
            let c = (w.min[i] + w.max[i]) / 2.0;
            f.facts.tcp_min[i] = c;
            f.facts.tcp_max[i] = c;
        }
        f
    }

    fn no_deviation(mut p: SimParams) -> SimParams {
        p.deviation_steps = 0;
        p
    }

    #[test]
    fn ideal_takes_over_at_the_stall_and_hands_back_when_recovered() {
        let mut p = no_deviation(Preset::Ideal.params());
        p.stall_steps = 3;
        p.min_hold = 2;
        let mut o = SimOperator::new(p, spec(), 1);
        assert!(!o.decide(&frame(0, 0.1, frame::FIRST, Source::None), &[]));
        for s in 1..3 {
            assert!(!o.decide(&frame(s, 0.1, 0, Source::Policy), &[]));
        }
        // Third step without progress: the ideal operator is in control at once.
        assert!(o.decide(&frame(3, 0.1, 0, Source::Policy), &[]));
        assert_eq!(o.last_cue, Some(Cue::Stall));
        // Held for min_hold, but not recovered (needs 0.1 + 0.25).
        for s in 4..7 {
            assert!(o.decide(&frame(s, 0.2, 0, Source::Intervention), &[]));
        }
        assert!(!o.decide(&frame(7, 0.4, 0, Source::Intervention), &[]));
    }

    /// An Arrange-Boxes frame: the TCP mid-workspace, box 0 `d0` m short of its pad (the
    /// others on theirs), and the appendix's dense reward (a per-step change).
    fn boxes_frame(step: u32, d0: f32, dense: f32, flags: u32) -> Frame {
        let spec = *TaskId::ArrangeBoxes.spec();
        let mut f = frame(step, dense, flags, Source::Policy);
        f.obs_dim = spec.obs_dim() as u32;
        let off = spec.obs_offset("p_box").unwrap();
        for (i, t) in hilrm::tasks::arrange_boxes::TARGETS.iter().enumerate() {
            let x = t[0] as f32 - if i == 0 { d0 } else { 0.0 };
            for k in 0..2 {
                let b = off + 6 * i + 3 * k;
                f.obs[b..b + 3].copy_from_slice(&[x, t[1] as f32, 0.02]);
            }
        }
        f
    }

    #[test]
    fn on_arrange_boxes_steady_pushing_is_progress_and_standing_still_a_stall() {
        let spec = *TaskId::ArrangeBoxes.spec();
        let p = no_deviation(Preset::Ideal.params());
        // Box 0 pushed 1 cm a step towards its pad: the dense reward is 0.01 every step,
        // never a new best, but the boxes are closer every step.
        let mut o = SimOperator::new(p, spec, 1);
        o.decide(&boxes_frame(0, 0.2, -0.1, frame::FIRST), &[]);
        for s in 1..15 {
            let d0 = 0.2 - 0.01 * s as f32;
            assert!(
                !o.decide(&boxes_frame(s, d0, 0.01, 0), &[]),
                "step {s}: steady pushing taken over"
            );
        }
        // The boxes stand still (dense -0.1): taken over after stall_steps.
        let mut o = SimOperator::new(p, spec, 1);
        o.decide(&boxes_frame(0, 0.2, -0.1, frame::FIRST), &[]);
        let first = (1..40)
            .find(|&s| o.decide(&boxes_frame(s, 0.2, -0.1, 0), &[]))
            .unwrap();
        assert_eq!(first, p.stall_steps);
        assert_eq!(o.last_cue, Some(Cue::Stall));
    }

    #[test]
    fn the_reaction_delay_postpones_the_takeover_by_the_drawn_steps() {
        let mut p = no_deviation(Preset::Ideal.params());
        p.stall_steps = 2;
        p.reaction = Delay {
            median_s: 0.0,
            sigma: 0.0,
            judge_s: 0.0,
            lapse_p: 1.0,
            lapse_min_s: 0.7,
            lapse_max_s: 0.7,
        };
        let mut o = SimOperator::new(p, spec(), 1);
        o.decide(&frame(0, 0.0, frame::FIRST, Source::None), &[]);
        let first = (1..40)
            .find(|&s| o.decide(&frame(s, 0.0, 0, Source::Policy), &[]))
            .unwrap();
        // Cue at step 2 (two steps without a new best), 0.7 s = 7 steps later.
        assert_eq!(first, 9);
    }

    #[test]
    fn a_refused_segment_makes_the_operator_let_go() {
        let mut p = no_deviation(Preset::Ideal.params());
        p.stall_steps = 1;
        let mut o = SimOperator::new(p, spec(), 1);
        o.decide(&frame(0, 0.0, frame::FIRST, Source::None), &[]);
        assert!(o.decide(&frame(1, 0.0, 0, Source::Policy), &[]));
        assert!(!o.decide(&frame(2, 0.0, 0, Source::Policy), &[]));
    }

    #[test]
    fn moving_towards_a_wall_is_an_imminent_violation() {
        let p = no_deviation(Preset::Ideal.params());
        let mut o = SimOperator::new(p, spec(), 1);
        let w = spec().safety.workspace;
        let mut f = frame(0, 0.0, frame::FIRST, Source::None);
        f.facts.tcp_min[0] = w.max[0] - 0.07;
        f.facts.tcp_max[0] = w.max[0] - 0.07;
        o.decide(&f, &[]);
        // 1 cm a step towards the upper x wall: not yet imminent 6 cm away.
        f.flags = 0;
        f.id.step = 1;
        f.dense_reward = 1.0;
        f.facts.tcp_min[0] = w.max[0] - 0.06;
        f.facts.tcp_max[0] = w.max[0] - 0.06;
        assert!(
            !o.decide(&f, &[]),
            "6 cm away at 1 cm a step is not imminent"
        );
        // 3 cm a step, 3 cm away: in 2 steps it is outside.
        f.id.step = 2;
        f.dense_reward = 2.0;
        f.facts.tcp_min[0] = w.max[0] - 0.03;
        f.facts.tcp_max[0] = w.max[0] - 0.03;
        assert!(o.decide(&f, &[]));
        assert_eq!(o.last_cue, Some(Cue::ImminentViolation));
    }

    #[test]
    fn a_new_episode_is_not_an_imminent_violation() {
        let (mut o, w, mut f) = watching_ideal();
        f.id.step = 1;
        f.facts.tcp_min[0] = w.max[0] - 0.1;
        f.facts.tcp_max[0] = w.max[0] - 0.1;
        assert!(!o.decide(&f, &[]));
        // The next episode's FIRST frame carries the reset's (zero) facts: no jump to judge.
        let g = frame(0, 0.0, frame::FIRST, Source::None);
        let mut g = g;
        g.facts = shm_schema::Facts::default();
        g.id.episode = 1;
        assert!(!o.decide(&g, &[]));
        assert_eq!(o.last_cue, None);
    }

    #[test]
    fn heading_down_to_the_table_is_not_an_imminent_violation() {
        let (mut o, w, mut f) = watching_ideal();
        // 3 cm a step down, 3 cm above the floor: grasping, not a danger.
        for (s, z) in [(1u32, 0.09), (2, 0.06), (3, 0.03)] {
            f.id.step = s;
            f.dense_reward = s as f32;
            f.facts.tcp_min[2] = w.min[2] + z;
            f.facts.tcp_max[2] = w.min[2] + z;
            assert!(!o.decide(&f, &[]), "step {s}");
        }
        // Heading for the ceiling is.
        f.id.step = 4;
        f.dense_reward = 4.0;
        f.facts.tcp_min[2] = w.max[2] - 0.03;
        f.facts.tcp_max[2] = w.max[2] - 0.03;
        assert!(o.decide(&f, &[]));
        assert_eq!(o.last_cue, Some(Cue::ImminentViolation));
    }

    #[test]
    fn moving_against_the_expert_is_a_deviation() {
        let mut p = Preset::Ideal.params();
        p.stall_steps = 0;
        p.deviation_steps = 3;
        let mut o = SimOperator::new(p, spec(), 1);
        let expert = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        o.decide(&frame(0, 0.0, frame::FIRST, Source::None), &expert);
        let mut decided = None;
        for s in 1..10 {
            let mut f = frame(s, 0.0, 0, Source::Policy);
            f.applied[0] = -0.5;
            if o.decide(&f, &expert) {
                decided = Some(s);
                break;
            }
        }
        assert_eq!(decided, Some(3));
        assert_eq!(o.last_cue, Some(Cue::Deviation));
    }

    #[test]
    fn delays_are_reproducible_per_seed_and_differ_between_seeds() {
        let d = Preset::Inconsistent.params().reaction;
        let draw = |seed| {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            (0..20).map(|_| d.sample_steps(&mut r)).collect::<Vec<_>>()
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        assert!(draw(3).iter().all(|&s| s < 120));
    }
}
