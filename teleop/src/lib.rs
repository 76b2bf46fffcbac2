//! The teleop role: publishes the intervention state for every frame. In HIL-RM an operator
//! decides *when* to intervene and the task's built-in expert provides *what* to do (or, as
//! on a real robot, the device's own end-effector deltas).
//!
//! Operators: the simple rule "the expert takes over when there is no progress", simulated
//! people ([`operator`]: a trigger, a reaction delay drawn per event and a release rule),
//! the keyboard and the gamepad. The segment limit N_interv is the watchdog's to enforce: a
//! refused segment shows up as a frame whose applied source is not the intervention (in
//! real time together with the watchdog's `SegmentRefused` event), and the operator lets go.

pub mod gamepad;
pub mod keyboard;
pub mod operator;
pub mod stats;

use std::io::Write;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use hilrm::TaskId;
use iceoryx2::prelude::*;
use shm_schema::process::{HeartbeatSender, RoleCtx};
use shm_schema::{
    Channel, Event, EventKind, Frame, Intervention, MAX_ACT, Role, Source, TeleopCounters, frame,
};
use simhost::task::Task;

/// What an operator's screen shows (devices draw it; simulated operators ignore it).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Status {
    pub episode: u64,
    pub step: u32,
    pub episode_len: u32,
    /// Source applied at the newest frame (a `Source` code).
    pub in_control: u32,
    /// The watchdog refused the operator's newest segment (until the next press or
    /// episode).
    pub refused: bool,
    pub segments: u32,
    pub n_interv: u32,
    /// The newest safety-relevant event from the watchdog: (kind, reason, episode, step).
    pub last_event: Option<(u32, u32, u64, u32)>,
    pub e_stopped: bool,
}

/// When an operator takes over and hands back.
pub trait Operator: Send {
    /// Called once per new frame with the expert's action at this state (empty unless
    /// [`Operator::wants_expert`]); true while the operator is in control.
    fn decide(&mut self, frame: &Frame, expert: &[f32]) -> bool;
    /// True when deciding needs the expert's action (otherwise it is computed only while
    /// the operator is in control).
    fn wants_expert(&self) -> bool {
        false
    }
    /// Requests (bits of `shm_schema::intervention`) raised since the last call.
    fn requests(&mut self) -> u32 {
        0
    }
    /// The device's own action for `frame` (end-effector deltas, gripper) written into
    /// `out`; false when the device has none (the expert's is used).
    fn device_action(&mut self, _frame: &Frame, _out: &mut [f32]) -> bool {
        false
    }
    /// The watchdog refused the segment this operator just started (before the next
    /// `decide`); an operator that does not judge the frames itself lets go here.
    fn on_refused(&mut self) {}
    /// The state to show the person (called after every frame and every event).
    fn show(&mut self, _status: &Status) {}
    /// True when the loop must come back soon without a frame (a device whose keys must be
    /// read while the plant waits).
    fn interactive(&self) -> bool {
        false
    }
    /// Why the operator took over last (for `operator.csv`).
    fn cause(&self) -> &'static str {
        ""
    }
}

/// "Expert takes over when no progress" (the in-process trainer's rule).
#[derive(Clone, Debug)]
pub struct NoProgressRule {
    pub patience: u32,
    pub hold: u32,
    best: f32,
    since_best: u32,
    hold_left: u32,
    was_active: bool,
}

impl NoProgressRule {
    pub fn new(patience: u32, hold: u32) -> Self {
        Self {
            patience,
            hold,
            best: f32::MIN,
            since_best: 0,
            hold_left: 0,
            was_active: false,
        }
    }
}

impl Operator for NoProgressRule {
    fn cause(&self) -> &'static str {
        "stall"
    }

    fn decide(&mut self, f: &Frame, _expert: &[f32]) -> bool {
        if f.has(frame::FIRST) {
            self.best = f32::MIN;
            self.since_best = 0;
            self.hold_left = 0;
            self.was_active = false;
        } else {
            if self.was_active && f.applied_source != Source::Intervention as u32 {
                // The watchdog refused the segment (limit reached): let go, and only try
                // again after another `patience` steps without progress.
                self.hold_left = 0;
                self.since_best = 0;
            } else if f.dense_reward > self.best + 1e-3 {
                self.best = f.dense_reward;
                self.since_best = 0;
            } else {
                self.since_best += 1;
            }
        }
        if f.has(frame::DONE) {
            self.was_active = false;
            return false;
        }
        if self.hold_left == 0 && self.since_best >= self.patience && self.patience > 0 {
            self.hold_left = self.hold;
            self.since_best = 0;
        }
        let active = self.hold_left > 0;
        if active {
            self.hold_left -= 1;
        }
        self.was_active = active;
        active
    }
}

/// Never intervenes.
pub struct NoOperator;

impl Operator for NoOperator {
    fn decide(&mut self, _f: &Frame, _expert: &[f32]) -> bool {
        false
    }
}

/// Builds the configured operator. Device operators (keyboard, gamepad) come from their
/// modules; simulated ones from their presets, seeded by the run's seed.
/// Checks `[teleop]` without opening any device, so the supervisor refuses a bad file
/// before it starts a process (a teleop failing at start would only be restarted).
pub fn check_config(cfg: &shm_schema::config::RunConfig) -> Result<()> {
    let t = &cfg.teleop;
    gamepad::PadSettings::from_config(t)?;
    device_source(t)?;
    match t.operator.as_str() {
        "rule" | "none" | "keyboard" | "gamepad" => {}
        name if name.starts_with("sim-") => {
            let preset: operator::Preset = name.parse()?;
            preset.params().with_overrides(&t.sim)?;
        }
        other => bail!(unknown_operator(other)),
    }
    Ok(())
}

fn unknown_operator(name: &str) -> String {
    format!(
        "unknown operator {name:?} (rule | none | sim-ideal | sim-consistent | \
         sim-inconsistent | keyboard | gamepad)"
    )
}

/// `teleop.action_source`: true when the device's own deltas are applied.
fn device_source(t: &shm_schema::config::TeleopSection) -> Result<bool> {
    match t.action_source.as_str() {
        "expert" => Ok(false),
        "device" => Ok(true),
        other => bail!("unknown teleop.action_source {other:?} (expert | device)"),
    }
}

pub fn operator_from_config(ctx: &RoleCtx) -> Result<Box<dyn Operator>> {
    let t = &ctx.cfg.teleop;
    // Checked whatever the operator, so a typo in the file never waits for the device.
    let pad = gamepad::PadSettings::from_config(t)?;
    Ok(match t.operator.as_str() {
        "rule" => Box::new(NoProgressRule::new(t.patience, t.hold)),
        "none" => Box::new(NoOperator),
        "gamepad" => gamepad_operator(ctx, pad)?,
        name if name.starts_with("sim-") => {
            let task: TaskId = ctx.cfg.run.task.parse().map_err(anyhow::Error::msg)?;
            let preset: operator::Preset = name.parse()?;
            let params = preset.params().with_overrides(&t.sim)?;
            Box::new(operator::SimOperator::new(
                params,
                *task.spec(),
                ctx.cfg.run.seed,
            ))
        }
        "keyboard" => {
            let task: TaskId = ctx.cfg.run.task.parse().map_err(anyhow::Error::msg)?;
            Box::new(keyboard::KeyboardOperator::new(
                task.spec(),
                t.device_gain,
                device_source(t)?,
            )?)
        }
        other => bail!(unknown_operator(other)),
    })
}

/// The gamepad needs gilrs, which is behind the `gamepad` feature (libudev on Linux).
#[cfg(feature = "gamepad")]
fn gamepad_operator(ctx: &RoleCtx, pad: gamepad::PadSettings) -> Result<Box<dyn Operator>> {
    let task: TaskId = ctx.cfg.run.task.parse().map_err(anyhow::Error::msg)?;
    let spec = *task.spec();
    let mapper = gamepad::GamepadMapper::new(pad, &spec.action)?;
    Ok(Box::new(gamepad::GamepadOperator::open(mapper)?))
}

#[cfg(not(feature = "gamepad"))]
fn gamepad_operator(_ctx: &RoleCtx, _pad: gamepad::PadSettings) -> Result<Box<dyn Operator>> {
    bail!(
        "operator \"gamepad\" is not in this build: rebuild with the `gamepad` feature, \
         `cargo build --release --workspace --bins --features teleop/gamepad` (or \
         `GAINS_FEATURES=teleop/gamepad scripts/gains ...`); on Linux gilrs needs libudev \
         (`apt-get install libudev-dev pkg-config`)"
    )
}

/// `<run>/operator.csv`: what the operator did and what became of it, one row per event
/// (`press`, `applied`, `refused`, `release`, `request`).
pub struct OperatorLog {
    out: std::io::BufWriter<std::fs::File>,
}

impl OperatorLog {
    pub fn create(path: &std::path::Path) -> Result<Self> {
        let new = !path.exists();
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut out = std::io::BufWriter::new(f);
        if new {
            writeln!(out, "episode,step,event,detail,cause")?;
        }
        Ok(Self { out })
    }

    fn row(&mut self, f: &Frame, event: &str, detail: u32, cause: &str) {
        // Rare rows, flushed at once so a reader (or a test) sees them while the run goes on.
        let _ = writeln!(
            self.out,
            "{},{},{event},{detail},{cause}",
            f.id.episode, f.id.step
        );
        let _ = self.out.flush();
    }
}

/// Decides one frame: the intervention message (the expert's or the device's action when
/// active).
pub struct Teleop {
    task: Box<dyn Task>,
    operator: Box<dyn Operator>,
    device_source: bool,
    msg: Intervention,
    expert: [f32; MAX_ACT],
    segments: u32,
    /// A press that no frame has confirmed or refused yet.
    pending: bool,
    /// Real time: the actor waits only so long for this message, so a frame applied
    /// without it is a refusal only when the watchdog said so (`SegmentRefused`).
    realtime: bool,
    refusal_seen: bool,
    status: Status,
    log: Option<OperatorLog>,
    pub intervention_steps: u64,
    pub refused: u64,
    pub steps: u64,
}

impl Teleop {
    pub fn new(task: TaskId, operator: Box<dyn Operator>) -> Result<Self> {
        let (_sim, task) = simhost::task::build(task)?;
        Ok(Self {
            task,
            operator,
            device_source: false,
            msg: Intervention::zeroed(),
            expert: [0.0; MAX_ACT],
            segments: 0,
            pending: false,
            realtime: false,
            refusal_seen: false,
            status: Status::default(),
            log: None,
            intervention_steps: 0,
            refused: 0,
            steps: 0,
        })
    }

    /// Use the device's own action while intervening (falls back to the expert's when the
    /// device gives none).
    pub fn with_device_source(mut self, on: bool) -> Self {
        self.device_source = on;
        self
    }

    /// Real-time mode (see `realtime`).
    pub fn with_realtime(mut self, on: bool) -> Self {
        self.realtime = on;
        self
    }

    pub fn with_log(mut self, log: OperatorLog) -> Self {
        self.log = Some(log);
        self
    }

    pub fn segments(&self) -> u32 {
        self.segments
    }

    /// Whether a person drives the operator (keyboard, gamepad).
    pub fn interactive(&self) -> bool {
        self.operator.interactive()
    }

    pub fn status(&self) -> &Status {
        &self.status
    }

    fn log(&mut self, f: &Frame, event: &str, detail: u32) {
        if let Some(l) = &mut self.log {
            let cause = if event == "press" {
                self.operator.cause()
            } else {
                ""
            };
            l.row(f, event, detail, cause);
        }
    }

    /// The message for `f`. A repeated frame (same id) gets the same answer again.
    pub fn on_frame(&mut self, f: &Frame) -> &Intervention {
        if f.id.same_step(&self.msg.id) && self.steps > 0 {
            return &self.msg;
        }
        self.steps += 1;
        let first = f.has(frame::FIRST);
        if first {
            self.segments = 0;
            self.status.refused = false;
            self.pending = false;
        }
        // The applied source of this frame answers the message of an unconfirmed press.
        if self.pending {
            if f.applied_source == Source::Intervention as u32 {
                self.pending = false;
                self.log(f, "applied", self.segments);
            } else if self.refusal_seen || !self.realtime {
                self.pending = false;
                self.refused += 1;
                self.status.refused = true;
                self.log(f, "refused", self.segments);
                self.operator.on_refused();
            }
            // Else (real time, no word from the watchdog): the message came too late for
            // this step, or the step was held; a later frame answers.
        }
        let was = self.msg.active != 0 && !first;
        let dim = f.act_dim as usize;
        let wants = self.operator.wants_expert();
        if wants {
            self.task.expert(f.obs(), &mut self.expert[..dim]);
        }
        let active = self
            .operator
            .decide(f, if wants { &self.expert[..dim] } else { &[] });
        if active && !was {
            self.segments += 1;
            self.status.refused = false;
            self.pending = true;
            self.refusal_seen = false;
            self.log(f, "press", self.segments);
        } else if !active && was {
            self.pending = false;
            self.log(f, "release", self.segments);
        }
        self.msg.id = f.id;
        self.msg.active = u32::from(active);
        self.msg.segments = self.segments;
        self.msg.requests = self.operator.requests();
        if self.msg.requests != 0 {
            self.log(f, "request", self.msg.requests);
        }
        self.msg.action = [0.0; MAX_ACT];
        if active {
            self.intervention_steps += 1;
            let own =
                self.device_source && self.operator.device_action(f, &mut self.msg.action[..dim]);
            if !own && wants {
                self.msg.action[..dim].copy_from_slice(&self.expert[..dim]);
            } else if !own {
                self.task.expert(f.obs(), &mut self.msg.action[..dim]);
            }
        }
        self.status.episode = f.id.episode;
        self.status.step = f.id.step;
        self.status.episode_len = f.episode_len;
        self.status.in_control = f.applied_source;
        self.status.segments = self.segments;
        self.status.n_interv = f.n_interv;
        self.operator.show(&self.status);
        &self.msg
    }

    /// Requests raised between frames (e-stop, reset): the current frame's message again,
    /// with them, or None when there are none.
    pub fn poll_requests(&mut self) -> Option<&Intervention> {
        let r = self.operator.requests();
        if r == 0 || self.steps == 0 {
            return None;
        }
        self.msg.requests = r;
        let id = self.msg.id;
        if let Some(l) = &mut self.log {
            let mut f = Frame::zeroed();
            f.id = id;
            l.row(&f, "request", r, "");
        }
        Some(&self.msg)
    }

    /// A watchdog event, for the operator's screen.
    pub fn on_event(&mut self, e: &Event) {
        let kind = e.kind;
        let safety = [
            EventKind::Violation,
            EventKind::Veto,
            EventKind::SegmentRefused,
            EventKind::Hold,
            EventKind::EStop,
            EventKind::FaultReset,
            EventKind::HeartbeatLost,
        ];
        if safety.iter().any(|k| *k as u32 == kind) {
            self.status.last_event = Some((kind, e.reason, e.id.episode, e.id.step));
        }
        if kind == EventKind::SegmentRefused as u32 {
            self.refusal_seen = true;
        }
        if kind == EventKind::EStop as u32 {
            self.status.e_stopped = true;
        } else if kind == EventKind::FaultReset as u32 {
            self.status.e_stopped = false;
        }
        self.operator.show(&self.status);
    }
}

/// The teleop role's loop (process or thread).
/// The teleop core a run's configuration describes, logging to `<run>/operator.csv` (the
/// role's loop and the in-process chain).
pub fn teleop_for(ctx: &RoleCtx) -> Result<Teleop> {
    let task: TaskId = ctx.cfg.run.task.parse().map_err(anyhow::Error::msg)?;
    let operator = operator_from_config(ctx)?;
    let log = OperatorLog::create(&ctx.run_dir.join("operator.csv"))?;
    Ok(Teleop::new(task, operator)?
        .with_device_source(device_source(&ctx.cfg.teleop)?)
        .with_realtime(ctx.cfg.run.mode == shm_schema::config::Mode::Realtime)
        .with_log(log))
}

pub fn run<S: Service>(ctx: &RoleCtx) -> Result<()> {
    let mut teleop = teleop_for(ctx)?;
    let interactive = teleop.interactive();
    let bus = ctx.bus::<S>()?;
    let frames = bus.subscriber::<Frame>(Channel::Frame)?;
    let events = bus.subscriber::<Event>(Channel::Events)?;
    let out = bus.publisher::<Intervention>(Channel::Intervention)?;
    let wake = bus.listener(Role::Teleop)?;
    let actor = bus.notifier(Role::Actor)?;
    let watchdog = bus.notifier(Role::Watchdog)?;
    // Where the frame does not wake the watchdog (lockstep), the actor's answer to it does,
    // and the watchdog reads this message first; only operator requests (e-stop, marks,
    // reset) must reach it at once.
    let watchdog_per_frame = ctx.cfg.frame_readers().contains(&Role::Watchdog);
    let mut hb = HeartbeatSender::new(&bus, Role::Teleop, ctx.cfg.run.run_id)?;
    // A device is read between frames too (an e-stop must not wait for the next frame).
    let idle = Duration::from_millis(if interactive { 20 } else { 50 });
    let publish = |msg: Intervention| -> Result<()> {
        out.send_copy(msg)
            .map_err(|e| anyhow::anyhow!("publishing intervention: {e:?}"))?;
        let _ = actor.notify();
        if watchdog_per_frame || msg.requests != 0 {
            let _ = watchdog.notify();
        }
        shm_schema::hand_off();
        Ok(())
    };
    while !ctx.stopping() {
        let mut newest = None;
        while let Some(f) = frames.receive()? {
            newest = Some(*f);
        }
        while let Some(e) = events.receive()? {
            teleop.on_event(&e);
        }
        if let Some(f) = newest {
            publish(*teleop.on_frame(&f))?;
        } else if let Some(msg) = teleop.poll_requests() {
            publish(*msg)?;
        } else {
            shm_schema::wait(&wake, idle)?;
        }
        *hb.counters() = TeleopCounters {
            steps: teleop.steps,
            intervention_steps: teleop.intervention_steps,
            segments: u64::from(teleop.segments),
            refused: teleop.refused,
        };
        hb.tick()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    trait DecideF {
        fn decide_f(&mut self, f: &Frame) -> bool;
    }
    impl<O: Operator> DecideF for O {
        fn decide_f(&mut self, f: &Frame) -> bool {
            self.decide(f, &[])
        }
    }

    fn frame(step: u32, dense: f32, flags: u32, src: Source) -> Frame {
        let mut f = Frame::zeroed();
        f.id.step = step;
        f.dense_reward = dense;
        f.flags = flags;
        f.applied_source = src as u32;
        f
    }

    #[test]
    fn rule_takes_over_after_patience_and_lets_go_after_hold() {
        let mut r = NoProgressRule::new(3, 2);
        assert!(!r.decide_f(&frame(0, 0.0, frame::FIRST, Source::None)));
        // The first step sets the best; then no progress for 3 steps.
        for s in 1..4 {
            assert!(!r.decide_f(&frame(s, 0.0, 0, Source::Policy)));
        }
        assert!(r.decide_f(&frame(4, 0.0, 0, Source::Policy)));
        assert!(r.decide_f(&frame(5, 0.0, 0, Source::Intervention)));
        assert!(!r.decide_f(&frame(6, 0.0, 0, Source::Intervention)));
    }

    #[test]
    fn rule_lets_go_when_the_watchdog_refuses_the_segment() {
        let mut r = NoProgressRule::new(1, 10);
        r.decide_f(&frame(0, 0.0, frame::FIRST, Source::None));
        assert!(!r.decide_f(&frame(1, 0.0, 0, Source::Policy)));
        assert!(r.decide_f(&frame(2, 0.0, 0, Source::Policy)));
        // The next frame shows the policy was applied instead: refused, so it lets go
        // (and only tries again after another `patience` steps without progress).
        assert!(!r.decide_f(&frame(3, 0.0, 0, Source::Policy)));
        assert!(r.decide_f(&frame(4, 0.0, 0, Source::Policy)));
    }

    #[test]
    fn progress_keeps_the_rule_away() {
        let mut r = NoProgressRule::new(2, 5);
        r.decide_f(&frame(0, 0.0, frame::FIRST, Source::None));
        for s in 1..50 {
            assert!(!r.decide_f(&frame(s, s as f32, 0, Source::Policy)));
        }
    }

    #[test]
    fn teleop_gives_the_expert_action_and_repeats_itself_on_a_repeated_frame() {
        let mut t = Teleop::new(TaskId::PickCube, Box::new(NoProgressRule::new(1, 3))).unwrap();
        let mut env = simhost::Env::new(simhost::EnvConfig::new(TaskId::PickCube, 3)).unwrap();
        env.reset();
        let mut f = Frame::zeroed();
        f.obs_dim = env.spec().obs_dim() as u32;
        f.act_dim = env.spec().action.dim() as u32;
        f.obs[..f.obs_dim as usize].copy_from_slice(env.obs());
        f.flags = frame::FIRST;
        assert_eq!(t.on_frame(&f).active, 0);
        f.flags = 0;
        f.applied_source = Source::Policy as u32;
        f.id.step = 1;
        assert_eq!(t.on_frame(&f).active, 0);
        f.id.step = 2;
        let m = *t.on_frame(&f);
        assert_eq!(m.active, 1);
        let mut expert = vec![0.0; f.act_dim as usize];
        env.expert_action(&mut expert);
        assert_eq!(&m.action[..expert.len()], &expert[..]);
        assert_eq!(m.segments, 1);
        // Same frame again (a late joiner asked): same answer, no new decision.
        let again = *t.on_frame(&f);
        assert_eq!(again.action, m.action);
        assert_eq!(t.steps, 3);
    }

    /// Stays in control until the watchdog refuses it.
    struct Presser {
        on: bool,
    }
    impl Operator for Presser {
        fn decide(&mut self, _f: &Frame, _expert: &[f32]) -> bool {
            self.on
        }
        fn on_refused(&mut self) {
            self.on = false;
        }
    }

    /// A Pick-Cube frame at `step` with `src` applied.
    fn pick_frame(env: &simhost::Env, step: u32, src: Source) -> Frame {
        let mut f = Frame::zeroed();
        f.obs_dim = env.spec().obs_dim() as u32;
        f.act_dim = env.spec().action.dim() as u32;
        f.obs[..f.obs_dim as usize].copy_from_slice(env.obs());
        f.flags = if step == 0 { frame::FIRST } else { 0 };
        f.id.step = step;
        f.applied_source = src as u32;
        f.n_interv = 1;
        f
    }

    fn refused_event() -> Event {
        let mut e = Event::zeroed();
        e.kind = EventKind::SegmentRefused as u32;
        e.reason = shm_schema::Reason::SegmentLimit as u32;
        e
    }

    #[test]
    fn real_time_waits_for_the_watchdog_before_calling_a_press_refused() {
        let mut env = simhost::Env::new(simhost::EnvConfig::new(TaskId::PickCube, 3)).unwrap();
        env.reset();
        let op = || Box::new(Presser { on: true });
        // Real time: a frame applied without the intervention is not yet a refusal (the
        // message may have come too late for that step) ...
        let mut t = Teleop::new(TaskId::PickCube, op())
            .unwrap()
            .with_realtime(true);
        assert_eq!(t.on_frame(&pick_frame(&env, 0, Source::None)).active, 1);
        assert_eq!(t.on_frame(&pick_frame(&env, 1, Source::Policy)).active, 1);
        assert_eq!(t.refused, 0);
        // ... until the watchdog says so.
        t.on_event(&refused_event());
        assert_eq!(t.on_frame(&pick_frame(&env, 2, Source::Policy)).active, 0);
        assert_eq!(t.refused, 1);
        assert!(t.status().refused);
        // A late first step, then applied: no refusal.
        let mut t = Teleop::new(TaskId::PickCube, op())
            .unwrap()
            .with_realtime(true);
        t.on_frame(&pick_frame(&env, 0, Source::None));
        t.on_frame(&pick_frame(&env, 1, Source::Policy));
        assert_eq!(
            t.on_frame(&pick_frame(&env, 2, Source::Intervention))
                .active,
            1
        );
        assert_eq!(t.refused, 0);
        // Lockstep: the actor waited for the message, so the frame alone tells.
        let mut t = Teleop::new(TaskId::PickCube, op()).unwrap();
        t.on_frame(&pick_frame(&env, 0, Source::None));
        assert_eq!(t.on_frame(&pick_frame(&env, 1, Source::Policy)).active, 0);
        assert_eq!(t.refused, 1);
    }
}
