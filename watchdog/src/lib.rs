//! The watchdog: the only path from an actor's action to the plant. It judges each step's
//! safety facts, validates actions, enforces the intervention-segment limit N_interv,
//! answers missed deadlines (real-time) with a hold and latches an e-stop, and watches every
//! process's heartbeat. It never computes an action; at most it falls back to the policy's.
//!
//! [`Judge`] is the decision core: pure (time comes in as `now` in ns), allocation-free and
//! unit-tested on constructed frames. [`run`] is the process loop around it.
//!
//! Rules for one frame, in order (the first that applies decides):
//!
//! 1. e-stop latched → `EStop` (until an operator `RESET` request; the episode that was
//!    stopped then ends with `Terminate(EStop)`).
//! 2. `FIRST` frame → `EpisodeStart`, segment count := 0 (its facts come from the reset and
//!    are not judged).
//! 3. `DONE` + `SUCCESS` → `Reset`, `EpisodeEnd(Success)`. Success wins over a violation in
//!    the same step, as in `simhost::Env::step`.
//! 4. a safety violation in the facts → `Terminate(reason)`, `Violation` + `EpisodeEnd(Terminated)`.
//! 5. `DONE` → `Reset`, `EpisodeEnd(Truncated)`.
//! 6. an intervention that starts a segment when N_interv are used → the policy's action,
//!    `SegmentRefused` (once; the rest of that segment silently gets the policy's action too).
//! 7. an invalid chosen action → `Hold`, `Veto(reason)`.
//! 8. otherwise `Apply`.
//!
//! Operator requests act when the intervention message arrives: `E_STOP` latches at once;
//! `RESET` while latched unlatches (`FaultReset`) and ends the stopped episode with
//! `Terminate(EStop)`: sent at once for the frame answered with `EStop` (the plant is
//! waiting on it), else with the next frame of a running episode. Without a latched fault,
//! `MARK_FAILURE`, `MARK_SUCCESS` and `RESET` (in that order of precedence) end the episode
//! the message names with the next command for one of its frames: `Terminate` with
//! `OperatorFailure`, `OperatorSuccess` or `OperatorReset`, and `EpisodeEnd` reporting it as
//! terminated, a success or a truncation ([`Reason::terminated_as`]). A mark for an episode
//! that already ended (or ends by itself at that frame: `DONE`) is dropped, and so is a
//! success or failure mark on a `FIRST` frame (nothing happened yet to label); a reset there
//! starts another episode. In real-time mode a frame
//! with no action by its deadline gets `Hold(MissedDeadline)`; `estop_after_misses` misses in
//! a row latch the e-stop, and a late action for an answered frame is dropped.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use hilrm::safety::{SafetyFacts, SafetyLimits, Violation};
use hilrm::{TaskId, TaskSpec};
use iceoryx2::prelude::Service;
use shm_schema::config::{Mode, WatchdogSection};
use shm_schema::process::{HeartbeatSender, RoleCtx};
use shm_schema::{
    ActionMsg, Channel, Command, EpisodeEnd, Event, EventKind, Facts, Frame, Heartbeat,
    Intervention, MAX_ACT, Reason, Role, Source, StepId, Verdict, WatchdogCounters, frame,
    intervention, now_ns,
};

/// One control period of the HIL-RM tasks (`hilrm::CONTROL_DT`, 10 Hz): the default
/// real-time deadline.
pub const CONTROL_PERIOD: Duration = Duration::from_nanos((hilrm::CONTROL_DT * 1e9 + 0.5) as u64);
/// Longest sleep of the loop, so the stop flag and lost heartbeats are seen promptly.
pub const MAX_WAIT: Duration = Duration::from_millis(50);
/// Events queued between two drains (one loop turn: a step's few plus every lost heartbeat).
const MAX_EVENTS: usize = 32;

/// The wire facts as `hilrm`'s `SafetyFacts`, so the same `SafetyLimits::judge` decides as
/// in `simhost::Env`.
pub fn safety_facts(f: &Facts) -> SafetyFacts {
    let mut s = SafetyFacts::default();
    s.joint_vel_ratio = f.joint_vel_ratio;
    s.joint_vel_worst = f.joint_vel_worst;
    s.tcp_speed = f.tcp_speed;
    s.tcp_min = f.tcp_min;
    s.tcp_max = f.tcp_max;
    s.self_collision = f.self_collision != 0;
    s.collision_pair = f.collision_pair;
    s
}

pub fn violation_reason(v: Violation) -> Reason {
    match v {
        Violation::WorkspaceExit => Reason::WorkspaceExit,
        Violation::JointVelocity => Reason::JointVelocity,
        Violation::TcpVelocity => Reason::TcpVelocity,
        Violation::SelfCollision => Reason::SelfCollision,
    }
}

pub fn kind_name(k: EventKind) -> &'static str {
    match k {
        EventKind::EpisodeStart => "episode_start",
        EventKind::EpisodeEnd => "episode_end",
        EventKind::Violation => "violation",
        EventKind::Veto => "veto",
        EventKind::SegmentRefused => "segment_refused",
        EventKind::Hold => "hold",
        EventKind::EStop => "e_stop",
        EventKind::FaultReset => "fault_reset",
        EventKind::HeartbeatLost => "heartbeat_lost",
    }
}

/// What the watchdog counted (the first eight, with the latched e-stop from
/// [`Judge::counters`], go into its heartbeat as
/// `shm_schema::WatchdogCounters`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    pub commands: u64,
    pub vetoes: u64,
    pub violations: u64,
    pub segments_refused: u64,
    pub holds: u64,
    pub missed_deadlines: u64,
    pub e_stops: u64,
    pub heartbeats_lost: u64,
    /// Actions for a frame already answered (held) or no longer current.
    pub late_actions: u64,
    /// Real-time: frames replaced by the next one before any action or deadline.
    pub superseded_frames: u64,
    pub fault_resets: u64,
    pub segments: u64,
    /// Episodes the operator ended (success / failure marks, resets).
    pub operator_ends: u64,
}

impl Stats {
    pub fn counters(&self) -> WatchdogCounters {
        WatchdogCounters {
            commands: self.commands,
            vetoes: self.vetoes,
            violations: self.violations,
            segments_refused: self.segments_refused,
            holds: self.holds,
            missed_deadlines: self.missed_deadlines,
            e_stops: self.e_stops,
            heartbeats_lost: self.heartbeats_lost,
            e_stop_latched: 0,
        }
    }
}

/// Fixed-capacity event list (no allocation on the control path).
#[derive(Clone, Copy)]
struct EventBuf {
    items: [Event; MAX_EVENTS],
    len: usize,
}

/// The watchdog's decision core. Feed it frames, interventions, actions, heartbeats and the
/// time; it returns the commands to send and queues the events (see [`Judge::drain_events`]).
pub struct Judge {
    limits: SafetyLimits,
    act_dim: usize,
    n_continuous: usize,
    has_discrete: bool,
    realtime: bool,
    deadline_ns: u64,
    estop_after_misses: u32,
    heartbeat_timeout_ns: u64,

    frame: Frame,
    have_frame: bool,
    /// The current frame still waits for its command.
    pending: bool,
    frame_ns: u64,

    segments: u32,
    /// The last step applied in this episode was an intervention (holds are transparent).
    in_segment: bool,
    /// The current intervention segment was refused: keep applying the policy until it ends.
    refusing: bool,
    latched: bool,
    /// Why the latched e-stop latched (`Reason::None` while none is).
    latched_why: Reason,
    /// A fault reset ends the stopped episode with the next command.
    terminate_next: bool,
    consecutive_misses: u32,
    /// The current frame was answered with `EStop` (the plant waits for the reset).
    stopped_here: bool,
    /// The operator's end of an episode (success / failure mark, reset), waiting for the next
    /// command for a frame of the episode it names.
    marked: Option<(StepId, Reason)>,

    last_beat: [u64; 5],
    lost: [bool; 5],

    counts: [u64; 10],
    stats: Stats,
    events: EventBuf,
}

impl Judge {
    pub fn new(spec: &TaskSpec, wd: &WatchdogSection, mode: Mode) -> Self {
        // Half a period by default: the hold must reach the plant before its next tick,
        // or the plant holds on its own and the watchdog's verdict arrives too late.
        let deadline = if wd.deadline_ms == 0 {
            CONTROL_PERIOD / 2
        } else {
            Duration::from_millis(wd.deadline_ms)
        };
        Self {
            limits: spec.safety,
            act_dim: spec.action.dim(),
            n_continuous: spec.action.continuous.len(),
            has_discrete: spec.action.discrete.is_some(),
            realtime: mode == Mode::Realtime,
            deadline_ns: deadline.as_nanos() as u64,
            estop_after_misses: wd.estop_after_misses,
            heartbeat_timeout_ns: wd.heartbeat_timeout_ms.saturating_mul(1_000_000),
            frame: Frame::zeroed(),
            have_frame: false,
            pending: false,
            frame_ns: 0,
            segments: 0,
            in_segment: false,
            refusing: false,
            latched: false,
            latched_why: Reason::None,
            terminate_next: false,
            consecutive_misses: 0,
            stopped_here: false,
            marked: None,
            last_beat: [0; 5],
            lost: [false; 5],
            counts: [0; 10],
            stats: Stats::default(),
            events: EventBuf {
                items: [Event::zeroed(); MAX_EVENTS],
                len: 0,
            },
        }
    }

    pub fn stats(&self) -> &Stats {
        &self.stats
    }
    pub fn latched(&self) -> bool {
        self.latched
    }

    /// The heartbeat's counters: [`Stats::counters`] and the e-stop latched now (its reason),
    /// so the supervisor can tell a latched plant from a slow one.
    pub fn counters(&self) -> WatchdogCounters {
        WatchdogCounters {
            e_stop_latched: if self.latched {
                self.latched_why as u64
            } else {
                0
            },
            ..self.stats.counters()
        }
    }
    /// Intervention segments started in the current episode.
    pub fn segments(&self) -> u32 {
        self.segments
    }
    pub fn current(&self) -> Option<&Frame> {
        self.have_frame.then_some(&self.frame)
    }
    pub fn pending(&self) -> bool {
        self.pending
    }

    /// Real-time: when the pending frame's action is due (CLOCK_MONOTONIC ns).
    pub fn deadline(&self) -> Option<u64> {
        (self.realtime && self.pending).then(|| self.frame_ns + self.deadline_ns)
    }

    /// Hands every queued event to `f`, oldest first, and clears the queue.
    pub fn drain_events(&mut self, mut f: impl FnMut(&Event)) {
        for e in &self.events.items[..self.events.len] {
            f(e);
        }
        self.events.len = 0;
    }

    fn event(&mut self, kind: EventKind, reason: Reason, detail: u32, now: u64) {
        let k = kind as usize;
        self.counts[k] += 1;
        let mut e = Event::zeroed();
        e.id = self.frame.id;
        e.t_ns = now;
        e.count = self.counts[k];
        e.kind = kind as u32;
        e.reason = reason as u32;
        e.detail = detail;
        if self.events.len < MAX_EVENTS {
            self.events.items[self.events.len] = e;
            self.events.len += 1;
        }
    }

    /// A new frame: becomes the one the next action must answer.
    pub fn on_frame(&mut self, f: &Frame, now: u64) {
        if self.have_frame && f.id.same_step(&self.frame.id) {
            return; // the latest value seen again
        }
        if self.pending {
            // Real-time: the plant moved on without a command: as good as a missed deadline.
            self.stats.superseded_frames += 1;
            if self.realtime {
                self.stats.missed_deadlines += 1;
                self.consecutive_misses += 1;
                self.check_miss_latch(now);
            }
        }
        self.frame = *f;
        self.have_frame = true;
        self.pending = true;
        self.frame_ns = now;
        self.stopped_here = false;
        if f.has(frame::FIRST) {
            self.segments = 0;
            self.in_segment = false;
            self.refusing = false;
            self.event(EventKind::EpisodeStart, Reason::None, 0, now);
        }
    }

    /// Operator request bits act at once (an e-stop must not wait for the actor). Returns a
    /// command when a fault reset ends an episode whose frame was already answered with
    /// `EStop` (the plant is waiting for it).
    pub fn on_intervention(&mut self, i: &Intervention, now: u64) -> Option<Command> {
        if i.requests & intervention::E_STOP != 0 {
            if !self.latched {
                self.latch(Reason::Operator, now);
            }
            return None;
        }
        if i.requests & intervention::RESET != 0 && self.latched {
            self.latched = false;
            self.latched_why = Reason::None;
            self.consecutive_misses = 0;
            self.stats.fault_resets += 1;
            self.event(EventKind::FaultReset, Reason::Operator, i.operator, now);
            self.terminate_next = true;
            if self.stopped_here {
                return Some(self.terminate_after_reset(now));
            }
            return None;
        }
        let r = i.requests;
        let why = if r & intervention::MARK_FAILURE != 0 {
            Reason::OperatorFailure
        } else if r & intervention::MARK_SUCCESS != 0 {
            Reason::OperatorSuccess
        } else if r & intervention::RESET != 0 {
            Reason::OperatorReset
        } else {
            return None;
        };
        // A stopped plant only ends its episode through a fault reset; the first mark of an
        // episode stands (a repeated message carries it again).
        if !self.latched && self.marked.is_none() {
            self.marked = Some((i.id, why));
        }
        None
    }

    /// The operator's end for frame `f`, if one is waiting for it (see the crate docs).
    fn take_mark(&mut self, f: &Frame) -> Option<Reason> {
        let (id, why) = self.marked?;
        if id.run == f.id.run && id.episode > f.id.episode {
            return None; // for an episode this watchdog has not seen yet: keep it
        }
        self.marked = None;
        let ours = id.run == f.id.run && id.episode == f.id.episode;
        let started = !f.has(frame::FIRST) || why == Reason::OperatorReset;
        (ours && started && !f.has(frame::DONE)).then_some(why)
    }

    fn latch(&mut self, why: Reason, now: u64) {
        self.latched = true;
        self.latched_why = why;
        self.stats.e_stops += 1;
        self.event(EventKind::EStop, why, 0, now);
    }

    fn check_miss_latch(&mut self, now: u64) {
        if !self.latched
            && self.estop_after_misses > 0
            && self.consecutive_misses >= self.estop_after_misses
        {
            self.latch(Reason::MissedDeadline, now);
        }
    }

    /// The actor's action: answers the current frame if it is for it and still pending.
    pub fn on_action(&mut self, a: &ActionMsg, now: u64) -> Option<Command> {
        if !self.pending || !a.id.same_step(&self.frame.id) {
            self.stats.late_actions += 1;
            return None;
        }
        self.consecutive_misses = 0;
        Some(self.decide(a, now))
    }

    /// Real-time: answers the pending frame with a hold once its deadline has passed;
    /// `estop_after_misses` consecutive misses latch an e-stop.
    pub fn poll(&mut self, now: u64) -> Option<Command> {
        let due = self.deadline()?;
        if now < due {
            return None;
        }
        self.pending = false;
        self.stats.missed_deadlines += 1;
        self.consecutive_misses += 1;
        self.check_miss_latch(now);
        let c = if self.latched {
            self.estop_command()
        } else {
            self.stats.holds += 1;
            self.event(EventKind::Hold, Reason::MissedDeadline, 0, now);
            self.hold_command(Verdict::Hold, Reason::MissedDeadline)
        };
        Some(self.sent(c))
    }

    pub fn on_heartbeat(&mut self, hb: &Heartbeat, now: u64) {
        let Some(role) = Role::from_u32(hb.role) else {
            return;
        };
        let r = role as usize;
        self.last_beat[r] = now;
        if self.lost[r] {
            self.lost[r] = false;
            tracing::info!(role = role.name(), "heartbeat back");
        }
    }

    /// Reports (once) every role seen before whose heartbeat is older than the timeout.
    pub fn check_heartbeats(&mut self, now: u64) {
        for role in Role::ALL {
            let r = role as usize;
            if role == Role::Watchdog || self.last_beat[r] == 0 || self.lost[r] {
                continue;
            }
            if now.saturating_sub(self.last_beat[r]) > self.heartbeat_timeout_ns {
                self.lost[r] = true;
                self.stats.heartbeats_lost += 1;
                self.event(
                    EventKind::HeartbeatLost,
                    Reason::HeartbeatLost,
                    role as u32,
                    now,
                );
            }
        }
    }

    /// The command for the current frame given the actor's action (rules in the crate docs).
    pub fn decide(&mut self, a: &ActionMsg, now: u64) -> Command {
        self.pending = false;
        let f = self.frame;
        if self.latched {
            let c = self.estop_command();
            return self.sent(c);
        }
        if self.terminate_next {
            // Only a running episode needs ending; a fresh or finished one goes on as usual.
            if f.has(frame::FIRST) || f.has(frame::DONE) {
                self.terminate_next = false;
            } else {
                return self.terminate_after_reset(now);
            }
        }
        if let Some(why) = self.take_mark(&f) {
            self.stats.operator_ends += 1;
            return self.end(Verdict::Terminate, why.terminated_as(), why, now);
        }
        if !f.has(frame::FIRST) {
            if f.has(frame::DONE) && f.has(frame::SUCCESS) {
                return self.end(Verdict::Reset, EpisodeEnd::Success, Reason::None, now);
            }
            if let Some(v) = self.limits.judge(&safety_facts(&f.facts)) {
                let reason = violation_reason(v);
                self.stats.violations += 1;
                self.event(EventKind::Violation, reason, 0, now);
                return self.end(Verdict::Terminate, EpisodeEnd::Terminated, reason, now);
            }
            if f.has(frame::DONE) {
                return self.end(Verdict::Reset, EpisodeEnd::Truncated, Reason::None, now);
            }
        }

        let (mut action, mut source) = match Source::from_u32(a.source) {
            Source::Policy => (&a.policy, Source::Policy),
            Source::Intervention => (&a.intervention, Source::Intervention),
            // The actor asked for nothing on a live frame: hold, never guess.
            _ => {
                self.stats.holds += 1;
                self.event(EventKind::Hold, Reason::None, 0, now);
                let c = self.hold_command(Verdict::Hold, Reason::None);
                return self.sent(c);
            }
        };
        let mut starts_segment = false;
        if source == Source::Intervention {
            // The echo covers a restarted watchdog; our own record covers holds in between.
            let continuing = !f.has(frame::FIRST)
                && (self.in_segment || f.applied_source == Source::Intervention as u32);
            if self.refusing && continuing {
                (action, source) = (&a.policy, Source::Policy);
            } else if !continuing && self.segments >= f.n_interv {
                self.refusing = true;
                // The operator's segment goes on (refused) even if this step gets vetoed.
                self.in_segment = true;
                self.stats.segments_refused += 1;
                self.event(EventKind::SegmentRefused, Reason::SegmentLimit, 0, now);
                (action, source) = (&a.policy, Source::Policy);
            } else {
                self.refusing = false;
                starts_segment = !continuing;
            }
        } else {
            // The operator let go: the segment ended, even if this step gets vetoed.
            self.refusing = false;
            self.in_segment = false;
        }

        if let Err(reason) = self.validate(action, a.dim as usize) {
            self.stats.vetoes += 1;
            self.event(EventKind::Veto, reason, source as u32, now);
            let c = self.hold_command(Verdict::Hold, reason);
            return self.sent(c);
        }
        if starts_segment {
            self.segments += 1;
            self.stats.segments += 1;
        }
        // The operator's segment (refused or not) lasts until they let go.
        self.in_segment = a.source == Source::Intervention as u32;
        let mut c = self.base_command();
        c.verdict = Verdict::Apply as u32;
        c.source = source as u32;
        c.action[..self.act_dim].copy_from_slice(&action[..self.act_dim]);
        self.sent(c)
    }

    /// Checks length, finiteness and range against the task's action layout.
    pub fn validate(&self, action: &[f32; MAX_ACT], dim: usize) -> Result<(), Reason> {
        if dim != self.act_dim || dim != self.frame.act_dim as usize || dim > MAX_ACT {
            return Err(Reason::WrongActionLength);
        }
        let a = &action[..dim];
        if a.iter().any(|v| !v.is_finite()) {
            return Err(Reason::NonFiniteAction);
        }
        let (cont, disc) = a.split_at(self.n_continuous);
        if cont.iter().any(|v| !(-1.0..=1.0).contains(v)) {
            return Err(Reason::OutOfRangeAction);
        }
        if self.has_discrete && disc.iter().any(|&v| v != 0.0 && v != 1.0) {
            return Err(Reason::OutOfRangeAction);
        }
        Ok(())
    }

    fn terminate_after_reset(&mut self, now: u64) -> Command {
        self.terminate_next = false;
        self.pending = false;
        self.end(
            Verdict::Terminate,
            EpisodeEnd::Terminated,
            Reason::EStop,
            now,
        )
    }

    fn end(&mut self, verdict: Verdict, how: EpisodeEnd, reason: Reason, now: u64) -> Command {
        self.event(EventKind::EpisodeEnd, reason, how as u32, now);
        let mut c = self.base_command();
        c.verdict = verdict as u32;
        c.source = Source::None as u32;
        c.reason = reason as u32;
        self.sent(c)
    }

    fn base_command(&self) -> Command {
        let mut c = Command::zeroed();
        c.id = self.frame.id;
        c.frame_publish_ns = self.frame.publish_ns;
        c.dim = self.act_dim as u32;
        c
    }

    /// Zero motion, gripper (discrete part) as last applied.
    fn hold_command(&self, verdict: Verdict, reason: Reason) -> Command {
        let mut c = self.base_command();
        c.verdict = verdict as u32;
        c.source = Source::Hold as u32;
        c.reason = reason as u32;
        if self.has_discrete && self.act_dim > 0 {
            let g = self.frame.applied[self.act_dim - 1];
            c.action[self.act_dim - 1] = if g == 1.0 { 1.0 } else { 0.0 };
        }
        c
    }

    fn estop_command(&self) -> Command {
        self.hold_command(Verdict::EStop, Reason::EStop)
    }

    fn sent(&mut self, c: Command) -> Command {
        self.stats.commands += 1;
        self.stopped_here = c.verdict == Verdict::EStop as u32;
        c
    }
}

/// `<run>/events.csv`: one line per event, appended (a restarted watchdog continues it).
pub struct EventLog {
    out: BufWriter<File>,
}

impl EventLog {
    pub const HEADER: &'static str = "t_ns,episode,step,kind,reason,detail";

    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let empty = file.metadata().map(|m| m.len() == 0).unwrap_or(true);
        let mut out = BufWriter::with_capacity(64 * 1024, file);
        if empty {
            writeln!(out, "{}", Self::HEADER)?;
        }
        Ok(Self { out })
    }

    pub fn write(&mut self, e: &Event) -> std::io::Result<()> {
        let kind = EventKind::from_u32(e.kind);
        let detail = match kind {
            Some(EventKind::EpisodeEnd) => match EpisodeEnd::from_u32(e.detail) {
                EpisodeEnd::Success => "success",
                EpisodeEnd::Truncated => "truncated",
                EpisodeEnd::Terminated => "terminated",
                EpisodeEnd::None => "",
            },
            Some(EventKind::HeartbeatLost) => Role::from_u32(e.detail).map_or("", Role::name),
            Some(EventKind::Veto) => source_name(Source::from_u32(e.detail)),
            _ => "",
        };
        writeln!(
            self.out,
            "{},{},{},{},{},{}",
            e.t_ns,
            e.id.episode,
            e.id.step,
            kind.map_or("unknown", kind_name),
            Reason::from_u32(e.reason).name(),
            detail
        )
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

fn source_name(s: Source) -> &'static str {
    match s {
        Source::None => "",
        Source::Policy => "policy",
        Source::Intervention => "intervention",
        Source::Hold => "hold",
    }
}

/// Logs an event at a level fitting its weight; repeated ones are thinned (1..10, then
/// powers of two) so a broken actor cannot flood the log.
fn log_event(e: &Event) {
    let Some(kind) = EventKind::from_u32(e.kind) else {
        return;
    };
    let reason = Reason::from_u32(e.reason).name();
    let (ep, step, n) = (e.id.episode, e.id.step, e.count);
    match kind {
        EventKind::EpisodeStart | EventKind::EpisodeEnd => {
            tracing::debug!(kind = kind_name(kind), reason, ep, step, n)
        }
        EventKind::EStop | EventKind::FaultReset => {
            tracing::warn!(kind = kind_name(kind), reason, ep, step, n)
        }
        EventKind::HeartbeatLost => {
            let role = Role::from_u32(e.detail).map_or("?", Role::name);
            tracing::warn!(role, n, "heartbeat lost")
        }
        _ if n <= 10 || n.is_power_of_two() => {
            tracing::warn!(kind = kind_name(kind), reason, ep, step, n)
        }
        _ => {}
    }
}

fn ipc_err<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow::anyhow!("{what}: {e:?}")
}

/// The watchdog's process loop (see the crate docs for the rules). Returns when the stop
/// flag is set.
pub fn run<S: Service>(ctx: &RoleCtx) -> anyhow::Result<()> {
    let task: TaskId = ctx
        .cfg
        .run
        .task
        .parse()
        .map_err(anyhow::Error::msg)
        .context("run.task")?;
    let spec = task.spec();
    let mut judge = Judge::new(spec, &ctx.cfg.watchdog, ctx.cfg.run.mode);

    let bus = ctx.bus::<S>()?;
    let frames = bus.subscriber::<Frame>(Channel::Frame)?;
    let actions = bus.subscriber::<ActionMsg>(Channel::Action)?;
    let interventions = bus.subscriber::<Intervention>(Channel::Intervention)?;
    let beats = bus.subscriber::<Heartbeat>(Channel::Heartbeat)?;
    let commands = bus.publisher::<Command>(Channel::Command)?;
    let events = bus.publisher::<Event>(Channel::Events)?;
    let wake_simhost = bus.notifier(Role::Simhost)?;
    let wake_all = [
        bus.notifier(Role::Actor)?,
        bus.notifier(Role::Teleop)?,
        bus.notifier(Role::Learner)?,
        bus.notifier(Role::Simhost)?,
    ];
    let listener = bus.listener(Role::Watchdog)?;
    let mut heartbeat = HeartbeatSender::new(&bus, Role::Watchdog, ctx.cfg.run.run_id)?;
    let mut log = EventLog::open(&ctx.run_dir.join("events.csv"))?;
    tracing::info!(
        task = task.name(),
        mode = ?ctx.cfg.run.mode,
        n_interv = spec.n_interv,
        "watchdog up"
    );

    let send = |c: Command| -> anyhow::Result<()> {
        commands.send_copy(c).map_err(ipc_err("sending command"))?;
        wake_simhost.notify().map_err(ipc_err("waking simhost"))?;
        shm_schema::hand_off();
        Ok(())
    };

    while !ctx.stopping() {
        let now = now_ns();
        let timeout = judge
            .deadline()
            .map_or(MAX_WAIT, |d| Duration::from_nanos(d.saturating_sub(now)))
            .min(MAX_WAIT);
        shm_schema::wait(&listener, timeout)?;
        let now = now_ns();

        while let Some(s) = beats.receive().map_err(ipc_err("heartbeat"))? {
            judge.on_heartbeat(&s, now);
        }
        // Frames before interventions and actions: those answer the newest frame.
        while let Some(s) = frames.receive().map_err(ipc_err("frame"))? {
            judge.on_frame(&s, now);
        }
        while let Some(s) = interventions.receive().map_err(ipc_err("intervention"))? {
            if let Some(c) = judge.on_intervention(&s, now) {
                send(c)?;
            }
        }
        while let Some(s) = actions.receive().map_err(ipc_err("action"))? {
            if judge.current().is_none_or(|f| !f.id.same_step(&s.id)) {
                // The plant, teleop and actor can outrun this loop between the frame drain
                // above and here: take the frame this action answers before judging it.
                while let Some(f) = frames.receive().map_err(ipc_err("frame"))? {
                    judge.on_frame(&f, now);
                }
            }
            if let Some(c) = judge.on_action(&s, now) {
                send(c)?;
            }
        }
        if let Some(c) = judge.poll(now_ns()) {
            send(c)?;
        }
        judge.check_heartbeats(now);

        let mut failed = None;
        let (mut any, mut flush) = (false, false);
        judge.drain_events(|e| {
            any = true;
            log_event(e);
            if let Err(err) = events.send_copy(*e) {
                failed.get_or_insert(format!("sending event: {err:?}"));
            }
            if let Err(err) = log.write(e) {
                failed.get_or_insert(format!("writing events.csv: {err}"));
            }
            flush |= matches!(
                EventKind::from_u32(e.kind),
                Some(EventKind::EpisodeEnd | EventKind::EStop)
            );
        });
        if let Some(msg) = failed {
            anyhow::bail!(msg);
        }
        if any {
            for n in &wake_all {
                n.notify().map_err(ipc_err("waking event readers"))?;
            }
        }
        if flush {
            log.flush().context("flushing events.csv")?;
        }
        *heartbeat.counters() = judge.counters();
        heartbeat.tick()?;
    }
    log.flush().context("flushing events.csv")?;
    let s = judge.stats();
    tracing::info!(?s, "watchdog stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::local;
    use shm_schema::Bus;
    use shm_schema::config::RunConfig;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    const MS: u64 = 1_000_000;
    const SPEC: &TaskSpec = &hilrm::tasks::pick_cube::SPEC;

    fn judge(mode: Mode) -> Judge {
        Judge::new(SPEC, &WatchdogSection::default(), mode)
    }

    #[test]
    fn the_default_deadline_is_the_tasks_control_period() {
        assert_eq!(CONTROL_PERIOD, Duration::from_millis(100));
    }

    /// A frame of pick-cube with the TCP well inside the workspace.
    fn frame(episode: u64, step: u32, flags: u32) -> Frame {
        let mut f = Frame::zeroed();
        f.id = StepId {
            run: 1,
            episode,
            step,
            _pad: 0,
        };
        f.flags = flags;
        f.act_dim = 7;
        f.n_interv = SPEC.n_interv;
        f.facts.tcp_min = [0.5, 0.0, 0.2];
        f.facts.tcp_max = [0.5, 0.0, 0.2];
        f.applied_source = Source::Policy as u32;
        f
    }

    fn action(f: &Frame, source: Source) -> ActionMsg {
        let mut a = ActionMsg::zeroed();
        a.id = f.id;
        a.dim = 7;
        a.source = source as u32;
        a.policy[..7].copy_from_slice(&[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]);
        a.intervention[..7].copy_from_slice(&[-0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        a
    }

    fn events(j: &mut Judge) -> Vec<Event> {
        let mut v = Vec::new();
        j.drain_events(|e| v.push(*e));
        v
    }

    fn kinds(j: &mut Judge) -> Vec<(EventKind, Reason)> {
        events(j)
            .iter()
            .map(|e| {
                (
                    EventKind::from_u32(e.kind).unwrap(),
                    Reason::from_u32(e.reason),
                )
            })
            .collect()
    }

    /// Frame + action → command, for one step.
    fn step(j: &mut Judge, f: &Frame, a: &ActionMsg) -> Command {
        j.on_frame(f, 0);
        j.on_action(a, 0).expect("a pending frame is answered")
    }

    fn verdict(c: &Command) -> Verdict {
        Verdict::from_u32(c.verdict).unwrap()
    }

    #[test]
    fn a_valid_policy_action_is_applied_and_the_first_frame_starts_an_episode() {
        let mut j = judge(Mode::Lockstep);
        let f = frame(1, 0, frame::FIRST);
        let c = step(&mut j, &f, &action(&f, Source::Policy));
        assert_eq!(verdict(&c), Verdict::Apply);
        assert_eq!(c.source, Source::Policy as u32);
        assert_eq!(c.action[..7], action(&f, Source::Policy).policy[..7]);
        assert!(c.id.same_step(&f.id));
        assert_eq!(kinds(&mut j), [(EventKind::EpisodeStart, Reason::None)]);
        assert_eq!(j.stats().commands, 1);
    }

    #[test]
    fn nan_action_is_vetoed_and_counted() {
        let mut j = judge(Mode::Lockstep);
        for step_no in 1..=2 {
            let f = frame(1, step_no, 0);
            let mut a = action(&f, Source::Policy);
            a.policy[2] = f32::NAN;
            let c = step(&mut j, &f, &a);
            assert_eq!(verdict(&c), Verdict::Hold);
            assert_eq!(Reason::from_u32(c.reason), Reason::NonFiniteAction);
            assert_eq!(c.source, Source::Hold as u32);
            let ev = events(&mut j);
            assert_eq!(ev.len(), 1);
            assert_eq!(ev[0].kind, EventKind::Veto as u32);
            assert_eq!(ev[0].count, step_no as u64);
        }
        assert_eq!(j.stats().vetoes, 2);
    }

    #[test]
    fn out_of_range_and_wrong_length_actions_are_vetoed() {
        let mut j = judge(Mode::Lockstep);
        type Spoil = fn(&mut ActionMsg);
        let cases: [(Spoil, Reason); 4] = [
            (|a| a.policy[0] = 1.5, Reason::OutOfRangeAction),
            (|a| a.policy[6] = 0.5, Reason::OutOfRangeAction), // gripper is 0 or 1
            (|a| a.policy[6] = f32::INFINITY, Reason::NonFiniteAction),
            (|a| a.dim = 6, Reason::WrongActionLength),
        ];
        for (i, (spoil, reason)) in cases.into_iter().enumerate() {
            let f = frame(1, i as u32 + 1, 0);
            let mut a = action(&f, Source::Policy);
            spoil(&mut a);
            let c = step(&mut j, &f, &a);
            assert_eq!(verdict(&c), Verdict::Hold, "case {i}");
            assert_eq!(Reason::from_u32(c.reason), reason, "case {i}");
        }
        assert_eq!(j.stats().vetoes, 4);
        // A frame that disagrees with the task about the action length is refused too.
        let mut f = frame(1, 9, 0);
        f.act_dim = 4;
        let c = step(&mut j, &f, &action(&f, Source::Policy));
        assert_eq!(Reason::from_u32(c.reason), Reason::WrongActionLength);
    }

    #[test]
    fn hold_keeps_the_gripper_and_stops_motion() {
        let mut j = judge(Mode::Lockstep);
        let mut f = frame(1, 3, 0);
        f.applied[..7].copy_from_slice(&[0.3, 0.3, 0.3, 0.0, 0.0, 0.0, 1.0]);
        let mut a = action(&f, Source::Policy);
        a.policy[0] = f32::NAN;
        let c = step(&mut j, &f, &a);
        assert_eq!(c.action[..7], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn workspace_exit_terminates_with_its_reason() {
        let mut j = judge(Mode::Lockstep);
        let mut f = frame(1, 4, 0);
        f.facts.tcp_min[2] = -0.01; // below the table for a moment within the step
        let c = step(&mut j, &f, &action(&f, Source::Policy));
        assert_eq!(verdict(&c), Verdict::Terminate);
        assert_eq!(Reason::from_u32(c.reason), Reason::WorkspaceExit);
        let ev = events(&mut j);
        assert_eq!(ev[0].kind, EventKind::Violation as u32);
        assert_eq!(ev[0].reason, Reason::WorkspaceExit as u32);
        assert_eq!(ev[0].count, 1);
        assert_eq!(ev[1].kind, EventKind::EpisodeEnd as u32);
        assert_eq!(ev[1].detail, EpisodeEnd::Terminated as u32);
        assert_eq!(j.stats().violations, 1);

        // The other rules map to their reasons.
        type Spoil = fn(&mut Facts);
        let spoil: [(Spoil, Reason); 3] = [
            (|x| x.joint_vel_ratio = 1.2, Reason::JointVelocity),
            (|x| x.tcp_speed = 2.0, Reason::TcpVelocity),
            (|x| x.self_collision = 1, Reason::SelfCollision),
        ];
        for (i, (s, reason)) in spoil.into_iter().enumerate() {
            let mut f = frame(2 + i as u64, 1, 0);
            s(&mut f.facts);
            let c = step(&mut j, &f, &action(&f, Source::Policy));
            assert_eq!(Reason::from_u32(c.reason), reason);
        }
    }

    #[test]
    fn first_frames_are_not_judged() {
        let mut j = judge(Mode::Lockstep);
        let mut f = frame(1, 0, frame::FIRST);
        f.facts = Facts::default(); // TCP at the origin: outside, but these are reset facts
        let c = step(&mut j, &f, &action(&f, Source::Policy));
        assert_eq!(verdict(&c), Verdict::Apply);
    }

    #[test]
    fn done_frames_reset_and_report_how_the_episode_ended() {
        let mut j = judge(Mode::Lockstep);
        let f = frame(1, 20, frame::DONE | frame::SUCCESS);
        // Success wins over a violation in the same step (as in simhost::Env).
        let mut g = f;
        g.facts.tcp_speed = 5.0;
        let c = step(&mut j, &g, &action(&g, Source::None));
        assert_eq!(verdict(&c), Verdict::Reset);
        let ev = events(&mut j);
        assert_eq!(ev.len(), 1);
        assert_eq!(ev[0].detail, EpisodeEnd::Success as u32);

        let f = frame(2, 50, frame::DONE | frame::TRUNCATED);
        let c = step(&mut j, &f, &action(&f, Source::None));
        assert_eq!(verdict(&c), Verdict::Reset);
        let ev = events(&mut j);
        assert_eq!(ev[0].detail, EpisodeEnd::Truncated as u32);
        assert_eq!(ev[0].count, 2);
    }

    /// Steps `len` intervention steps then `gap` policy steps from `*t`.
    fn segment(j: &mut Judge, t: &mut u32, len: u32, gap: u32) -> Vec<Command> {
        let mut out = Vec::new();
        for k in 0..len + gap {
            let src = if k < len {
                Source::Intervention
            } else {
                Source::Policy
            };
            let mut f = frame(1, *t, 0);
            // The plant's echo of the last command (a policy step between calls).
            f.applied_source = out
                .last()
                .map_or(Source::Policy as u32, |c: &Command| c.source);
            out.push(step(j, &f, &action(&f, src)));
            *t += 1;
        }
        out
    }

    #[test]
    fn the_segment_after_n_interv_is_refused_and_the_policy_applied() {
        let mut j = judge(Mode::Lockstep);
        let mut t = 1;
        let first = frame(1, 0, frame::FIRST);
        step(&mut j, &first, &action(&first, Source::Policy));
        for _ in 0..SPEC.n_interv {
            let cs = segment(&mut j, &mut t, 3, 2);
            assert!(
                cs[..3]
                    .iter()
                    .all(|c| c.source == Source::Intervention as u32)
            );
        }
        assert_eq!(j.segments(), SPEC.n_interv);
        events(&mut j);

        let cs = segment(&mut j, &mut t, 3, 1);
        for c in &cs[..3] {
            assert_eq!(verdict(c), Verdict::Apply);
            assert_eq!(c.source, Source::Policy as u32);
            assert_eq!(c.action[..7], action(&first, Source::Policy).policy[..7]);
        }
        // Refused once per segment, not once per step.
        assert_eq!(
            kinds(&mut j),
            [(EventKind::SegmentRefused, Reason::SegmentLimit)]
        );
        segment(&mut j, &mut t, 2, 1);
        assert_eq!(j.stats().segments_refused, 2);

        // A new episode gives the operator N_interv segments again.
        let f = frame(2, 0, frame::FIRST);
        let c = step(&mut j, &f, &action(&f, Source::Intervention));
        assert_eq!(c.source, Source::Intervention as u32);
        assert_eq!(j.segments(), 1);
    }

    #[test]
    fn a_hold_inside_a_segment_does_not_start_another() {
        let mut j = judge(Mode::Lockstep);
        let f = frame(1, 1, 0);
        step(&mut j, &f, &action(&f, Source::Intervention));
        let mut f = frame(1, 2, 0);
        f.applied_source = Source::Intervention as u32;
        let mut a = action(&f, Source::Intervention);
        a.intervention[0] = 7.0;
        assert_eq!(verdict(&step(&mut j, &f, &a)), Verdict::Hold);
        let mut f = frame(1, 3, 0);
        f.applied_source = Source::Hold as u32;
        step(&mut j, &f, &action(&f, Source::Intervention));
        assert_eq!(j.segments(), 1);
    }

    fn operator(f: &Frame, requests: u32) -> Intervention {
        let mut i = Intervention::zeroed();
        i.id = f.id;
        i.requests = requests;
        i
    }

    #[test]
    fn e_stop_latches_until_an_explicit_reset() {
        let mut j = judge(Mode::Lockstep);
        let f = frame(1, 5, 0);
        j.on_frame(&f, 0);
        assert!(
            j.on_intervention(&operator(&f, intervention::E_STOP), 0)
                .is_none()
        );
        assert!(j.latched());
        // The heartbeat says so, with its reason (the supervisor's progress watch reads it).
        assert_eq!(j.counters().e_stop_latched, Reason::Operator as u64);
        let c = j.on_action(&action(&f, Source::Policy), 0).unwrap();
        assert_eq!(verdict(&c), Verdict::EStop);
        assert_eq!(Reason::from_u32(c.reason), Reason::EStop);
        assert_eq!(kinds(&mut j), [(EventKind::EStop, Reason::Operator)]);

        // Everything stays stopped, DONE frames included; other requests do nothing.
        for (t, flags) in [(6, 0), (7, frame::DONE), (8, 0)] {
            let f = frame(1, t, flags);
            j.on_frame(&f, 0);
            j.on_intervention(&operator(&f, intervention::MARK_SUCCESS), 0);
            let c = j.on_action(&action(&f, Source::Intervention), 0).unwrap();
            assert_eq!(verdict(&c), Verdict::EStop);
        }
        assert!(j.latched());
        // Reset with E_STOP still held: stays latched.
        let both = intervention::E_STOP | intervention::RESET;
        assert!(j.on_intervention(&operator(&f, both), 0).is_none());
        assert!(j.latched());

        // The plant waits on frame 8 (answered EStop): the reset ends that episode at once.
        let c = j
            .on_intervention(&operator(&frame(1, 8, 0), intervention::RESET), 0)
            .unwrap();
        assert!(!j.latched());
        assert_eq!(j.counters().e_stop_latched, 0);
        assert_eq!(j.counters().e_stops, 1);
        assert_eq!(verdict(&c), Verdict::Terminate);
        assert_eq!(Reason::from_u32(c.reason), Reason::EStop);
        assert_eq!(
            kinds(&mut j),
            [
                (EventKind::FaultReset, Reason::Operator),
                (EventKind::EpisodeEnd, Reason::EStop)
            ]
        );
        let f = frame(2, 0, frame::FIRST);
        assert_eq!(
            verdict(&step(&mut j, &f, &action(&f, Source::Policy))),
            Verdict::Apply
        );
        assert_eq!(j.stats().e_stops, 1);
        assert_eq!(j.stats().fault_resets, 1);
    }

    /// The operator's message for `f` with `requests`, then the actor's action: the command.
    fn marked(j: &mut Judge, f: &Frame, requests: u32) -> Command {
        j.on_frame(f, 0);
        assert!(j.on_intervention(&operator(f, requests), 0).is_none());
        j.on_action(&action(f, Source::Policy), 0)
            .expect("a pending frame is answered")
    }

    #[test]
    fn operator_marks_and_reset_end_the_episode_with_their_reason() {
        use intervention::{MARK_FAILURE, MARK_SUCCESS, RESET};
        let cases = [
            (MARK_SUCCESS, Reason::OperatorSuccess, EpisodeEnd::Success),
            (
                MARK_FAILURE,
                Reason::OperatorFailure,
                EpisodeEnd::Terminated,
            ),
            (RESET, Reason::OperatorReset, EpisodeEnd::Truncated),
            // Both marks at once: the failure stands.
            (
                MARK_SUCCESS | MARK_FAILURE,
                Reason::OperatorFailure,
                EpisodeEnd::Terminated,
            ),
        ];
        let dir = std::env::temp_dir().join(unique("marks"));
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = EventLog::open(&dir.join("events.csv")).unwrap();
        for (ep, (bits, reason, how)) in cases.into_iter().enumerate() {
            let mut j = judge(Mode::Lockstep);
            let ep = ep as u64;
            let first = frame(ep, 0, frame::FIRST);
            step(&mut j, &first, &action(&first, Source::Policy));
            events(&mut j);
            let c = marked(&mut j, &frame(ep, 3, 0), bits);
            assert_eq!(verdict(&c), Verdict::Terminate, "{reason:?}");
            assert_eq!(Reason::from_u32(c.reason), reason);
            assert_eq!(c.source, Source::None as u32);
            let ev = events(&mut j);
            assert_eq!(ev.len(), 1, "no violation or other event: {ev:?}");
            assert_eq!(ev[0].kind, EventKind::EpisodeEnd as u32);
            assert_eq!(Reason::from_u32(ev[0].reason), reason);
            assert_eq!(EpisodeEnd::from_u32(ev[0].detail), how);
            log.write(&ev[0]).unwrap();
            assert_eq!(j.stats().operator_ends, 1);
            assert_eq!(j.stats().violations, 0);
            // The mark is spent: the next episode runs as usual.
            for f in [frame(ep + 1, 0, frame::FIRST), frame(ep + 1, 1, 0)] {
                assert_eq!(
                    verdict(&step(&mut j, &f, &action(&f, Source::Policy))),
                    Verdict::Apply
                );
            }
        }
        log.flush().unwrap();
        let text = std::fs::read_to_string(dir.join("events.csv")).unwrap();
        let lines: Vec<_> = text.lines().collect();
        assert!(
            lines[1].ends_with(",0,3,episode_end,operator_success,success"),
            "{text}"
        );
        assert!(lines[2].ends_with(",1,3,episode_end,operator_failure,terminated"));
        assert!(lines[3].ends_with(",2,3,episode_end,operator_reset,truncated"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_mark_between_frames_ends_the_episode_at_its_next_frame() {
        let mut j = judge(Mode::Lockstep);
        let f = frame(1, 4, 0);
        step(&mut j, &f, &action(&f, Source::Policy));
        // Teleop sends the answered frame's message again with the request (poll_requests).
        assert!(
            j.on_intervention(&operator(&f, intervention::MARK_SUCCESS), 0)
                .is_none()
        );
        let g = frame(1, 5, 0);
        let c = step(&mut j, &g, &action(&g, Source::Intervention));
        assert_eq!(verdict(&c), Verdict::Terminate);
        assert_eq!(Reason::from_u32(c.reason), Reason::OperatorSuccess);
    }

    #[test]
    fn a_mark_for_an_ended_episode_a_done_frame_or_a_fresh_one_is_dropped() {
        use intervention::{MARK_FAILURE, MARK_SUCCESS, RESET};
        let mut j = judge(Mode::Lockstep);
        // A late message for episode 1 while episode 2 runs.
        let f = frame(2, 3, 0);
        j.on_frame(&f, 0);
        j.on_intervention(&operator(&frame(1, 9, 0), MARK_FAILURE), 0);
        let c = j.on_action(&action(&f, Source::Policy), 0).unwrap();
        assert_eq!(verdict(&c), Verdict::Apply);
        // The episode ends by itself at this frame: its own end stands.
        let c = marked(
            &mut j,
            &frame(2, 4, frame::DONE | frame::SUCCESS),
            MARK_FAILURE,
        );
        assert_eq!(verdict(&c), Verdict::Reset);
        assert_eq!(
            kinds(&mut j),
            [(EventKind::EpisodeEnd, Reason::None)],
            "the task's success"
        );
        // Nothing to label on a FIRST frame: success and failure marks are dropped...
        let c = marked(&mut j, &frame(3, 0, frame::FIRST), MARK_SUCCESS);
        assert_eq!(verdict(&c), Verdict::Apply);
        let g = frame(3, 1, 0);
        assert_eq!(
            verdict(&step(&mut j, &g, &action(&g, Source::Policy))),
            Verdict::Apply
        );
        // ...a reset there draws another initial state.
        let c = marked(&mut j, &frame(4, 0, frame::FIRST), RESET);
        assert_eq!(verdict(&c), Verdict::Terminate);
        assert_eq!(Reason::from_u32(c.reason), Reason::OperatorReset);
        assert_eq!(j.stats().operator_ends, 1);
    }

    #[test]
    fn missed_deadlines_hold_then_latch_an_e_stop() {
        let wd = WatchdogSection {
            estop_after_misses: 3,
            ..Default::default()
        };
        let mut j = Judge::new(SPEC, &wd, Mode::Realtime);
        let mut now = 0;
        for t in 1..=2 {
            let f = frame(1, t, 0);
            j.on_frame(&f, now);
            // Default: half a control period.
            assert_eq!(j.deadline(), Some(now + 50 * MS));
            assert!(j.poll(now + 49 * MS).is_none());
            let c = j.poll(now + 50 * MS).unwrap();
            assert_eq!(verdict(&c), Verdict::Hold);
            assert_eq!(c.source, Source::Hold as u32);
            assert_eq!(Reason::from_u32(c.reason), Reason::MissedDeadline);
            assert_eq!(kinds(&mut j), [(EventKind::Hold, Reason::MissedDeadline)]);
            // The late action for the held frame is dropped.
            assert!(
                j.on_action(&action(&f, Source::Policy), now + 120 * MS)
                    .is_none()
            );
            now += 100 * MS;
        }
        assert_eq!(j.stats().late_actions, 2);
        // An action in time breaks the run of misses.
        let f = frame(1, 3, 0);
        j.on_frame(&f, now);
        let c = j
            .on_action(&action(&f, Source::Policy), now + 10 * MS)
            .unwrap();
        assert_eq!(verdict(&c), Verdict::Apply);
        assert!(j.poll(now + 200 * MS).is_none());
        for t in 4..=6 {
            let f = frame(1, t, 0);
            j.on_frame(&f, now);
            now += 100 * MS;
            let c = j.poll(now).unwrap();
            if t < 6 {
                assert_eq!(verdict(&c), Verdict::Hold);
            } else {
                assert_eq!(verdict(&c), Verdict::EStop);
            }
        }
        assert!(j.latched());
        assert_eq!(j.counters().e_stop_latched, Reason::MissedDeadline as u64);
        assert_eq!(
            kinds(&mut j).last(),
            Some(&(EventKind::EStop, Reason::MissedDeadline))
        );
        assert_eq!(j.stats().missed_deadlines, 5);
        assert_eq!(j.stats().holds, 4);
        // Lockstep has no deadlines.
        let mut l = judge(Mode::Lockstep);
        l.on_frame(&frame(1, 1, 0), 0);
        assert_eq!(l.deadline(), None);
        assert!(l.poll(u64::MAX).is_none());
    }

    #[test]
    fn a_lost_heartbeat_is_reported_once_until_it_beats_again() {
        let mut j = judge(Mode::Lockstep);
        let mut hb = Heartbeat::zeroed();
        hb.role = Role::Actor as u32;
        j.on_heartbeat(&hb, 1);
        j.check_heartbeats(3000 * MS);
        assert!(events(&mut j).is_empty());
        j.check_heartbeats(3001 * MS + 1);
        let ev = events(&mut j);
        assert_eq!(ev.len(), 1);
        assert_eq!(ev[0].kind, EventKind::HeartbeatLost as u32);
        assert_eq!(ev[0].detail, Role::Actor as u32);
        j.check_heartbeats(9000 * MS);
        assert!(events(&mut j).is_empty());
        j.on_heartbeat(&hb, 9000 * MS);
        j.check_heartbeats(13000 * MS);
        assert_eq!(events(&mut j)[0].count, 2);
        assert_eq!(j.stats().heartbeats_lost, 2);
    }

    static TEST_NO: AtomicUsize = AtomicUsize::new(0);

    fn unique(what: &str) -> String {
        let n = TEST_NO.fetch_add(1, Ordering::Relaxed);
        format!("wd-test-{what}-{}-{n}", std::process::id())
    }

    #[test]
    fn the_event_log_appends_one_line_per_event() {
        let dir = std::env::temp_dir().join(unique("log"));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("events.csv");
        let mut j = judge(Mode::Lockstep);
        let mut f = frame(3, 7, 0);
        f.facts.tcp_speed = 3.0;
        step(&mut j, &f, &action(&f, Source::Policy));
        for i in 0..2 {
            let mut log = EventLog::open(&path).unwrap();
            let mut evs = Vec::new();
            j.drain_events(|e| evs.push(*e));
            for e in &evs {
                log.write(e).unwrap();
            }
            log.flush().unwrap();
            let f = frame(3, 8 + i, frame::DONE);
            step(&mut j, &f, &action(&f, Source::None));
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<_> = text.lines().collect();
        assert_eq!(lines[0], EventLog::HEADER);
        assert!(lines[1].ends_with(",3,7,violation,tcp_velocity,"), "{text}");
        assert!(lines[2].ends_with(",3,7,episode_end,tcp_velocity,terminated"));
        assert!(lines[3].ends_with(",3,8,episode_end,none,truncated"));
        assert_eq!(lines.len(), 4, "{text}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_process_loop_answers_a_frame_through_the_bus() {
        let dir = std::env::temp_dir().join(unique("run"));
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg = RunConfig::default();
        cfg.run.prefix = unique("bus");
        cfg.run.task = "pick-cube".into();
        let stop = Arc::new(AtomicBool::new(false));
        let ctx = RoleCtx::new(Role::Watchdog, &dir, cfg.clone(), stop.clone());
        let wd = std::thread::spawn(move || run::<local::Service>(&ctx));

        let bus = Bus::<local::Service>::new(&cfg.run.prefix, "test").unwrap();
        let frames = bus.publisher::<Frame>(Channel::Frame).unwrap();
        let actions = bus.publisher::<ActionMsg>(Channel::Action).unwrap();
        let commands = bus.subscriber::<Command>(Channel::Command).unwrap();
        let events = bus.subscriber::<Event>(Channel::Events).unwrap();
        let beats = bus.subscriber::<Heartbeat>(Channel::Heartbeat).unwrap();
        let wake_wd = bus.notifier(Role::Watchdog).unwrap();
        let simhost = bus.listener(Role::Simhost).unwrap();

        // Its heartbeat says its subscribers exist (actions have no history).
        let t0 = std::time::Instant::now();
        loop {
            if let Some(b) = beats.receive().unwrap()
                && b.role == Role::Watchdog as u32
            {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "no watchdog heartbeat"
            );
            std::thread::sleep(Duration::from_millis(10));
        }

        let f = frame(1, 0, frame::FIRST);
        frames.send_copy(f).unwrap();
        wake_wd.notify().unwrap();
        let a = action(&f, Source::Policy);
        actions.send_copy(a).unwrap();
        wake_wd.notify().unwrap();

        let cmd = loop {
            shm_schema::wait(&simhost, Duration::from_millis(100)).unwrap();
            if let Some(c) = commands.receive().unwrap() {
                break *c;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "no command");
        };
        assert!(cmd.id.same_step(&f.id));
        assert_eq!(verdict(&cmd), Verdict::Apply);
        assert_eq!(cmd.action[..7], a.policy[..7]);
        let ev = loop {
            if let Some(e) = events.receive().unwrap() {
                break *e;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "no event");
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(ev.kind, EventKind::EpisodeStart as u32);

        stop.store(true, Ordering::Relaxed);
        wd.join().unwrap().unwrap();
        let text = std::fs::read_to_string(dir.join("events.csv")).unwrap();
        assert!(text.contains(",1,0,episode_start,none,"), "{text}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
