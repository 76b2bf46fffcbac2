//! The gamepad operator. [`GamepadMapper`] turns device-independent pad events into the
//! operator's decision, request bits and the device's own action; it is pure and always
//! compiled (and tested). [`GamepadOperator`] feeds it from a channel of events: with the
//! `gamepad` feature a reader thread fills that channel from gilrs.
//!
//! Mapping (gilrs names; Xbox / PlayStation in brackets):
//!
//! | control | does |
//! |---|---|
//! | `RightTrigger` (RB / R1) | intervene: while held (`gamepad_mode = "hold"`) or press on, press off (`"toggle"`) |
//! | left stick x / y | `dx` / `dy` |
//! | right stick y / x | `dz` / `drz` (other rotations stay 0) |
//! | `South` (A / ✕) | toggles the discrete component (gripper, the rope's z) while in control |
//! | `North` (Y / △) | mark success |
//! | `East` (B / ○) | mark failure |
//! | `Start` | reset (a new episode; clears a latched e-stop) |
//! | `Select` (Back / Share), `Mode` (Guide / PS) | e-stop |
//!
//! A task gets only the components its action has, by name. Sticks are cut by the dead
//! zone, rescaled to [0, 1] beyond it, scaled by `device_gain` and clamped, so the action is
//! always finite and within [-1, 1]. A segment the watchdog refuses (the frame after the
//! press shows another applied source than the intervention) turns toggle mode off; in hold
//! mode it stays refused until the button is released.

use std::sync::mpsc::{Receiver, TryRecvError};

use anyhow::{Result, bail};
use hilrm::ActionSpec;
use shm_schema::config::TeleopSection;
use shm_schema::{Frame, MAX_ACT, Source, frame, intervention};

use crate::{Operator, Status};

/// Buttons, as gilrs names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Button {
    South,
    East,
    North,
    West,
    C,
    Z,
    LeftTrigger,
    LeftTrigger2,
    RightTrigger,
    RightTrigger2,
    Select,
    Start,
    Mode,
    LeftThumb,
    RightThumb,
    DPadUp,
    DPadDown,
    DPadLeft,
    DPadRight,
    Unknown,
}

/// Axes, as gilrs names them (values in [-1, 1]; y is up).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    LeftStickX,
    LeftStickY,
    LeftZ,
    RightStickX,
    RightStickY,
    RightZ,
    DPadX,
    DPadY,
    Unknown,
}

/// One thing the pad did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PadEvent {
    Pressed(Button),
    Released(Button),
    Axis(Axis, f32),
    /// The pad is gone: let go of everything.
    Disconnected,
}

/// `teleop.gamepad_mode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadMode {
    /// Intervene while the button is held.
    Hold,
    /// Press to start, press again to end.
    Toggle,
}

impl std::str::FromStr for PadMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "hold" => Ok(Self::Hold),
            "toggle" => Ok(Self::Toggle),
            other => bail!("unknown teleop.gamepad_mode {other:?} (hold | toggle)"),
        }
    }
}

/// The gamepad's settings from `[teleop]`, checked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PadSettings {
    pub mode: PadMode,
    /// Fraction of full deflection that counts as zero, in [0, 1).
    pub deadzone: f32,
    /// Action at full deflection (clamped to 1).
    pub gain: f32,
}

impl PadSettings {
    pub fn from_config(t: &TeleopSection) -> Result<Self> {
        let mode = t.gamepad_mode.parse()?;
        if !(0.0..1.0).contains(&t.deadzone) {
            bail!("teleop.deadzone = {} must be in [0, 1)", t.deadzone);
        }
        if !(t.device_gain.is_finite() && t.device_gain > 0.0) {
            bail!("teleop.device_gain = {} must be > 0", t.device_gain);
        }
        Ok(Self {
            mode,
            deadzone: t.deadzone,
            gain: t.device_gain,
        })
    }
}

/// The four stick axes, in `GamepadMapper::sticks` order.
#[derive(Clone, Copy, Debug)]
enum Stick {
    LeftX = 0,
    LeftY = 1,
    RightX = 2,
    RightY = 3,
}

/// Pad events in; decision, requests and action out (see the module docs).
#[derive(Clone, Debug)]
pub struct GamepadMapper {
    settings: PadSettings,
    n_cont: usize,
    dim: usize,
    /// The stick driving each continuous component (None: stays 0).
    map: [Option<Stick>; MAX_ACT],
    sticks: [f32; 4],
    /// The intervene button is down.
    held: bool,
    /// Toggle mode: the operator switched intervention on.
    toggled: bool,
    /// Hold mode: the watchdog refused this press; until the button is released.
    refused: bool,
    was_active: bool,
    /// A segment started and no frame has shown whether it was applied.
    awaiting: bool,
    gripper: f32,
    requests: u32,
}

impl GamepadMapper {
    pub fn new(settings: PadSettings, action: &ActionSpec) -> Result<Self> {
        let dim = action.dim();
        if dim > MAX_ACT {
            bail!("action of {dim} components exceeds the schema's {MAX_ACT}");
        }
        let mut map = [None; MAX_ACT];
        for (m, name) in map.iter_mut().zip(action.continuous) {
            *m = match *name {
                "dx" => Some(Stick::LeftX),
                "dy" => Some(Stick::LeftY),
                "dz" => Some(Stick::RightY),
                "drz" => Some(Stick::RightX),
                _ => None,
            };
        }
        Ok(Self {
            settings,
            n_cont: action.continuous.len(),
            dim,
            map,
            sticks: [0.0; 4],
            held: false,
            toggled: false,
            refused: false,
            was_active: false,
            awaiting: false,
            gripper: 0.0,
            requests: 0,
        })
    }

    /// Components of the task's action.
    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn on_event(&mut self, e: PadEvent) {
        match e {
            PadEvent::Pressed(b) => match b {
                Button::RightTrigger => {
                    self.held = true;
                    if self.settings.mode == PadMode::Toggle {
                        self.toggled = !self.toggled;
                    }
                }
                Button::South if self.dim > self.n_cont => self.gripper = 1.0 - self.gripper,
                Button::North => self.requests |= intervention::MARK_SUCCESS,
                Button::East => self.requests |= intervention::MARK_FAILURE,
                Button::Start => self.requests |= intervention::RESET,
                Button::Select | Button::Mode => self.requests |= intervention::E_STOP,
                _ => {}
            },
            PadEvent::Released(Button::RightTrigger) => {
                self.held = false;
                self.refused = false;
            }
            PadEvent::Released(_) => {}
            PadEvent::Axis(a, v) => {
                // A driver glitch must never become an action.
                let v = if v.is_finite() {
                    v.clamp(-1.0, 1.0)
                } else {
                    0.0
                };
                let s = match a {
                    Axis::LeftStickX => Stick::LeftX,
                    Axis::LeftStickY => Stick::LeftY,
                    Axis::RightStickX => Stick::RightX,
                    Axis::RightStickY => Stick::RightY,
                    _ => return,
                };
                self.sticks[s as usize] = v;
            }
            PadEvent::Disconnected => {
                self.held = false;
                self.toggled = false;
                self.refused = false;
                self.sticks = [0.0; 4];
            }
        }
    }

    /// True while the operator is in control at frame `f`.
    pub fn decide(&mut self, f: &Frame) -> bool {
        if f.has(frame::FIRST) {
            // A new episode starts with the policy; a held button takes over again.
            self.toggled = false;
            self.refused = false;
            self.awaiting = false;
            self.was_active = false;
        } else if self.awaiting && !f.has(frame::HELD) {
            // The first applied step after the press answers it (a hold says nothing yet).
            self.awaiting = false;
            if f.applied_source != Source::Intervention as u32 {
                match self.settings.mode {
                    PadMode::Toggle => self.toggled = false,
                    PadMode::Hold => self.refused = true,
                }
            }
        }
        let active = !f.has(frame::DONE)
            && match self.settings.mode {
                PadMode::Hold => self.held && !self.refused,
                PadMode::Toggle => self.toggled,
            };
        if active && !self.was_active {
            self.awaiting = true;
        }
        if !active {
            self.awaiting = false;
        }
        if !active || !self.was_active {
            // Out of control (or taking it now): the gripper is where the plant has it, so
            // a toggle flips what is really there.
            if self.dim > self.n_cont {
                self.gripper = if f.applied[self.n_cont] == 1.0 {
                    1.0
                } else {
                    0.0
                };
            }
        }
        self.was_active = active;
        active
    }

    /// Requests raised since the last call.
    pub fn take_requests(&mut self) -> u32 {
        std::mem::take(&mut self.requests)
    }

    /// The device's action, written into the first `dim()` components of `out` (the rest
    /// of `out` is zeroed).
    pub fn action(&self, out: &mut [f32]) {
        out.fill(0.0);
        for (i, o) in out.iter_mut().enumerate().take(self.dim) {
            *o = if i < self.n_cont {
                self.map[i].map_or(0.0, |s| self.shape(self.sticks[s as usize]))
            } else {
                self.gripper
            };
        }
    }

    /// Dead zone, rescale to [0, 1] beyond it, gain, clamp.
    fn shape(&self, v: f32) -> f32 {
        let dz = self.settings.deadzone;
        let a = v.abs();
        if a <= dz {
            return 0.0;
        }
        let m = ((a - dz) / (1.0 - dz)).min(1.0) * self.settings.gain;
        (m * v.signum()).clamp(-1.0, 1.0)
    }
}

/// A gamepad as an [`Operator`]: a [`GamepadMapper`] fed from a channel of pad events.
pub struct GamepadOperator {
    mapper: GamepadMapper,
    events: Receiver<PadEvent>,
    lost: bool,
    shown: Option<(bool, bool)>,
    #[cfg(feature = "gamepad")]
    _reader: Option<device::Reader>,
}

impl GamepadOperator {
    /// An operator fed by whatever sends into `events`.
    pub fn from_events(mapper: GamepadMapper, events: Receiver<PadEvent>) -> Self {
        Self {
            mapper,
            events,
            lost: false,
            shown: None,
            #[cfg(feature = "gamepad")]
            _reader: None,
        }
    }

    /// The first gamepad gilrs finds, read by a thread of its own.
    #[cfg(feature = "gamepad")]
    pub fn open(mapper: GamepadMapper) -> Result<Self> {
        let (reader, events, name) = device::start()?;
        tracing::info!(gamepad = %name, "gamepad operator up");
        let mut op = Self::from_events(mapper, events);
        op._reader = Some(reader);
        Ok(op)
    }

    fn drain(&mut self) {
        loop {
            match self.events.try_recv() {
                Ok(e) => self.mapper.on_event(e),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    if !self.lost {
                        tracing::warn!("the gamepad reader stopped: letting go");
                        self.mapper.on_event(PadEvent::Disconnected);
                        self.lost = true;
                    }
                    break;
                }
            }
        }
    }
}

impl Operator for GamepadOperator {
    fn cause(&self) -> &'static str {
        "button"
    }

    fn decide(&mut self, f: &Frame, _expert: &[f32]) -> bool {
        self.drain();
        self.mapper.decide(f)
    }

    fn requests(&mut self) -> u32 {
        self.drain();
        self.mapper.take_requests()
    }

    fn device_action(&mut self, _f: &Frame, out: &mut [f32]) -> bool {
        self.mapper.action(out);
        true
    }

    fn show(&mut self, s: &Status) {
        // No screen of its own: the log says when the person's control was refused or the
        // plant stopped.
        let now = (s.refused, s.e_stopped);
        if self.shown.is_some_and(|was| was != now) {
            if s.refused {
                tracing::warn!(
                    segments = s.segments,
                    n_interv = s.n_interv,
                    "intervention refused: segment limit reached"
                );
            }
            if s.e_stopped {
                tracing::warn!("e-stop latched: Start resets");
            }
        }
        self.shown = Some(now);
    }

    fn interactive(&self) -> bool {
        true
    }
}

/// The gilrs side: a thread that owns the gilrs context and sends pad events.
#[cfg(feature = "gamepad")]
mod device {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc::{self, Receiver, Sender, SyncSender};
    use std::time::Duration;

    use anyhow::{Context, Result, anyhow};
    use gilrs::{EventType, Gilrs};

    use super::{Axis, Button, PadEvent};

    pub(super) struct Reader {
        stop: Arc<AtomicBool>,
        thread: Option<std::thread::JoinHandle<()>>,
    }

    impl Drop for Reader {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }

    /// Starts the reader; fails when gilrs cannot start or sees no gamepad.
    pub(super) fn start() -> Result<(Reader, Receiver<PadEvent>, String)> {
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::sync_channel(1);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("gamepad".into())
            .spawn(move || read(tx, ready_tx, flag))
            .context("starting the gamepad reader")?;
        let mut reader = Reader {
            stop,
            thread: Some(thread),
        };
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(name)) => Ok((reader, rx, name)),
            Ok(Err(msg)) => Err(anyhow!(msg)),
            Err(_) => {
                // A wedged driver: do not wait for the thread when dropping.
                reader.thread = None;
                Err(anyhow!("the gamepad reader did not start within 10 s"))
            }
        }
    }

    fn read(
        tx: Sender<PadEvent>,
        ready: SyncSender<Result<String, String>>,
        stop: Arc<AtomicBool>,
    ) {
        let mut gilrs = match Gilrs::new() {
            Ok(g) => g,
            Err(gilrs::Error::NotImplemented(_)) => {
                let _ = ready.send(Err("gilrs has no gamepad support on this platform".into()));
                return;
            }
            Err(e) => {
                let _ = ready.send(Err(format!("starting gilrs: {e}")));
                return;
            }
        };
        let pads: Vec<_> = gilrs
            .gamepads()
            .map(|(id, g)| {
                (
                    id,
                    format!("{} ({}, {:?})", g.name(), g.os_name(), g.power_info()),
                )
            })
            .collect();
        let Some((mut id, name)) = pads.first().cloned() else {
            let _ = ready.send(Err(no_gamepad_message()));
            return;
        };
        if pads.len() > 1 {
            let others: Vec<_> = pads[1..].iter().map(|p| p.1.as_str()).collect();
            tracing::info!(using = %name, ?others, "several gamepads: using the first");
        }
        let _ = ready.send(Ok(name));
        let mut connected = true;
        while !stop.load(Ordering::Relaxed) {
            let Some(ev) = gilrs.next_event_blocking(Some(Duration::from_millis(50))) else {
                continue;
            };
            let mine = ev.id == id;
            let out = match ev.event {
                EventType::Connected if !connected => {
                    id = ev.id;
                    connected = true;
                    tracing::info!(gamepad = gilrs.gamepad(id).name(), "gamepad connected");
                    None
                }
                _ if !mine => None,
                EventType::Disconnected => {
                    connected = false;
                    tracing::warn!("gamepad disconnected: letting go");
                    Some(PadEvent::Disconnected)
                }
                EventType::ButtonPressed(b, _) => Some(PadEvent::Pressed(button(b))),
                EventType::ButtonReleased(b, _) => Some(PadEvent::Released(button(b))),
                EventType::AxisChanged(a, v, _) => Some(PadEvent::Axis(axis(a), v)),
                _ => None,
            };
            if let Some(e) = out
                && tx.send(e).is_err()
            {
                break; // the operator is gone
            }
        }
    }

    fn no_gamepad_message() -> String {
        // What the kernel lists, so a permissions problem is told from a missing pad.
        let mut nodes: Vec<String> = std::fs::read_dir("/dev/input/by-id")
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.contains("joystick"))
                    .collect()
            })
            .unwrap_or_default();
        nodes.sort();
        let kernel = if nodes.is_empty() {
            "no joystick device under /dev/input/by-id".to_string()
        } else {
            format!(
                "the kernel lists {} but gilrs could not open them (can this user read \
                 /dev/input/event*? the `input` group usually can)",
                nodes.join(", ")
            )
        };
        format!(
            "operator \"gamepad\": no gamepad connected (gilrs sees none; {kernel}); \
             connect one and start again"
        )
    }

    fn button(b: gilrs::Button) -> Button {
        use gilrs::Button as G;
        match b {
            G::South => Button::South,
            G::East => Button::East,
            G::North => Button::North,
            G::West => Button::West,
            G::C => Button::C,
            G::Z => Button::Z,
            G::LeftTrigger => Button::LeftTrigger,
            G::LeftTrigger2 => Button::LeftTrigger2,
            G::RightTrigger => Button::RightTrigger,
            G::RightTrigger2 => Button::RightTrigger2,
            G::Select => Button::Select,
            G::Start => Button::Start,
            G::Mode => Button::Mode,
            G::LeftThumb => Button::LeftThumb,
            G::RightThumb => Button::RightThumb,
            G::DPadUp => Button::DPadUp,
            G::DPadDown => Button::DPadDown,
            G::DPadLeft => Button::DPadLeft,
            G::DPadRight => Button::DPadRight,
            _ => Button::Unknown,
        }
    }

    fn axis(a: gilrs::Axis) -> Axis {
        use gilrs::Axis as G;
        match a {
            G::LeftStickX => Axis::LeftStickX,
            G::LeftStickY => Axis::LeftStickY,
            G::LeftZ => Axis::LeftZ,
            G::RightStickX => Axis::RightStickX,
            G::RightStickY => Axis::RightStickY,
            G::RightZ => Axis::RightZ,
            G::DPadX => Axis::DPadX,
            G::DPadY => Axis::DPadY,
            _ => Axis::Unknown,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilrm::tasks::{arrange_boxes, open_cabinet, pick_cube, straighten_rope};

    fn settings(mode: PadMode) -> PadSettings {
        PadSettings {
            mode,
            deadzone: 0.2,
            gain: 1.0,
        }
    }

    fn mapper(mode: PadMode) -> GamepadMapper {
        GamepadMapper::new(settings(mode), &pick_cube::SPEC.action).unwrap()
    }

    fn frame(step: u32, flags: u32, applied: Source) -> Frame {
        let mut f = Frame::zeroed();
        f.id.step = step;
        f.flags = flags;
        f.applied_source = applied as u32;
        f.act_dim = 7;
        f
    }

    const R1: Button = Button::RightTrigger;

    /// Decisions for `n` frames in a row, each showing what the previous decision asked.
    fn run(m: &mut GamepadMapper, from: u32, n: u32, was: &mut bool) -> Vec<bool> {
        (from..from + n)
            .map(|s| {
                let src = if *was {
                    Source::Intervention
                } else {
                    Source::Policy
                };
                *was = m.decide(&frame(s, 0, src));
                *was
            })
            .collect()
    }

    #[test]
    fn hold_mode_intervenes_while_the_button_is_held() {
        let mut m = mapper(PadMode::Hold);
        assert!(!m.decide(&frame(0, frame::FIRST, Source::None)));
        let mut was = false;
        assert_eq!(run(&mut m, 1, 2, &mut was), [false, false]);
        m.on_event(PadEvent::Pressed(R1));
        assert_eq!(run(&mut m, 3, 3, &mut was), [true, true, true]);
        m.on_event(PadEvent::Released(R1));
        assert_eq!(run(&mut m, 6, 2, &mut was), [false, false]);
        // A DONE frame is never intervened on; a new episode with the button held is.
        m.on_event(PadEvent::Pressed(R1));
        assert!(!m.decide(&frame(8, frame::DONE, Source::Policy)));
        assert!(m.decide(&frame(0, frame::FIRST, Source::None)));
    }

    #[test]
    fn toggle_mode_starts_and_ends_on_presses() {
        let mut m = mapper(PadMode::Toggle);
        m.decide(&frame(0, frame::FIRST, Source::None));
        let mut was = false;
        m.on_event(PadEvent::Pressed(R1));
        m.on_event(PadEvent::Released(R1));
        assert_eq!(run(&mut m, 1, 3, &mut was), [true, true, true]);
        m.on_event(PadEvent::Pressed(R1));
        assert_eq!(run(&mut m, 4, 1, &mut was), [false]);
        m.on_event(PadEvent::Released(R1));
        assert_eq!(run(&mut m, 5, 2, &mut was), [false, false]);
        m.on_event(PadEvent::Pressed(R1));
        assert_eq!(run(&mut m, 7, 1, &mut was), [true]);
        // A new episode starts with the policy.
        assert!(!m.decide(&frame(0, frame::FIRST, Source::None)));
        assert!(!m.decide(&frame(1, 0, Source::Policy)));
    }

    #[test]
    fn a_refused_segment_turns_toggle_off_and_holds_off_until_release() {
        for mode in [PadMode::Toggle, PadMode::Hold] {
            let mut m = mapper(mode);
            m.decide(&frame(0, frame::FIRST, Source::None));
            m.on_event(PadEvent::Pressed(R1));
            assert!(m.decide(&frame(1, 0, Source::Policy)));
            // A hold (vetoed or late) does not answer the press yet.
            assert!(m.decide(&frame(2, frame::HELD, Source::Hold)));
            // The watchdog applied the policy instead: refused.
            assert!(!m.decide(&frame(3, 0, Source::Policy)), "{mode:?}");
            assert!(!m.decide(&frame(4, 0, Source::Policy)), "{mode:?}");
            // Hold mode: still held, still refused; a new press tries again (both modes).
            m.on_event(PadEvent::Released(R1));
            m.on_event(PadEvent::Pressed(R1));
            assert!(m.decide(&frame(5, 0, Source::Policy)), "{mode:?}");
            // Applied this time: control stays, later frames are not checked again.
            assert!(m.decide(&frame(6, 0, Source::Intervention)));
            assert!(m.decide(&frame(7, frame::HELD, Source::Hold)));
            assert!(m.decide(&frame(8, 0, Source::Intervention)));
        }
    }

    #[test]
    fn sticks_pass_the_dead_zone_rescaled_scaled_and_clamped() {
        let mut m = mapper(PadMode::Hold);
        let mut out = [9.0; 7];
        let lx = |m: &mut GamepadMapper, v: f32| {
            m.on_event(PadEvent::Axis(Axis::LeftStickX, v));
            let mut out = [0.0; 7];
            m.action(&mut out);
            out[0]
        };
        assert_eq!(lx(&mut m, 0.19), 0.0);
        assert_eq!(lx(&mut m, -0.2), 0.0);
        assert!((lx(&mut m, 0.6) - 0.5).abs() < 1e-6);
        assert!((lx(&mut m, -0.6) + 0.5).abs() < 1e-6);
        assert_eq!(lx(&mut m, 1.0), 1.0);
        // Out of range or broken values never leave as such.
        assert_eq!(lx(&mut m, 3.0), 1.0);
        assert_eq!(lx(&mut m, -3.0), -1.0);
        assert_eq!(lx(&mut m, f32::NAN), 0.0);
        assert_eq!(lx(&mut m, f32::INFINITY), 0.0);
        // The gain scales and the result is clamped.
        let mut g = GamepadMapper::new(
            PadSettings {
                gain: 2.0,
                ..settings(PadMode::Hold)
            },
            &pick_cube::SPEC.action,
        )
        .unwrap();
        assert!((lx(&mut g, 0.4) - 0.5).abs() < 1e-6);
        assert_eq!(lx(&mut g, 0.9), 1.0);
        let mut h = GamepadMapper::new(
            PadSettings {
                gain: 0.5,
                ..settings(PadMode::Hold)
            },
            &pick_cube::SPEC.action,
        )
        .unwrap();
        assert_eq!(lx(&mut h, 1.0), 0.5);
        m.action(&mut out);
        assert!(
            out.iter()
                .all(|v| v.is_finite() && (-1.0..=1.0).contains(v))
        );
    }

    #[test]
    fn buttons_raise_requests_once() {
        let mut m = mapper(PadMode::Hold);
        assert_eq!(m.take_requests(), 0);
        for (b, bit) in [
            (Button::North, intervention::MARK_SUCCESS),
            (Button::East, intervention::MARK_FAILURE),
            (Button::Start, intervention::RESET),
            (Button::Select, intervention::E_STOP),
            (Button::Mode, intervention::E_STOP),
        ] {
            m.on_event(PadEvent::Pressed(b));
            m.on_event(PadEvent::Released(b));
            assert_eq!(m.take_requests(), bit, "{b:?}");
            assert_eq!(m.take_requests(), 0);
        }
        m.on_event(PadEvent::Pressed(Button::North));
        m.on_event(PadEvent::Pressed(Button::Select));
        assert_eq!(
            m.take_requests(),
            intervention::MARK_SUCCESS | intervention::E_STOP
        );
        // Other buttons ask for nothing.
        for b in [Button::West, Button::LeftTrigger, Button::DPadUp] {
            m.on_event(PadEvent::Pressed(b));
        }
        assert_eq!(m.take_requests(), 0);
    }

    #[test]
    fn south_toggles_the_gripper_from_where_the_plant_has_it() {
        let mut m = mapper(PadMode::Hold);
        let grip = |m: &GamepadMapper| {
            let mut out = [0.0; 7];
            m.action(&mut out);
            out[6]
        };
        let mut f = frame(1, 0, Source::Policy);
        f.applied[6] = 1.0; // the policy closed it
        m.on_event(PadEvent::Pressed(R1));
        assert!(m.decide(&f));
        assert_eq!(grip(&m), 1.0);
        m.on_event(PadEvent::Pressed(Button::South));
        assert_eq!(grip(&m), 0.0);
        let mut f = frame(2, 0, Source::Intervention);
        f.applied[6] = 0.0;
        assert!(m.decide(&f));
        m.on_event(PadEvent::Released(Button::South));
        m.on_event(PadEvent::Pressed(Button::South));
        assert_eq!(grip(&m), 1.0);
        // Let go: the gripper follows the plant again.
        m.on_event(PadEvent::Released(R1));
        let mut f = frame(3, 0, Source::Intervention);
        f.applied[6] = 0.0;
        assert!(!m.decide(&f));
        assert_eq!(grip(&m), 0.0);
        // A task without a discrete component ignores South.
        let mut a =
            GamepadMapper::new(settings(PadMode::Hold), &arrange_boxes::SPEC.action).unwrap();
        a.on_event(PadEvent::Pressed(Button::South));
        let mut out = [0.0; 3];
        a.action(&mut out);
        assert_eq!(out, [0.0; 3]);
    }

    #[test]
    fn each_task_gets_its_own_components() {
        let sticks = [
            (Axis::LeftStickX, 1.0),
            (Axis::LeftStickY, -1.0),
            (Axis::RightStickY, 1.0),
            (Axis::RightStickX, -1.0),
        ];
        let mut cases: Vec<(&ActionSpec, Vec<f32>)> = vec![
            // dx dy dz drx dry drz gripper
            (
                &pick_cube::SPEC.action,
                vec![1.0, -1.0, 1.0, 0.0, 0.0, -1.0, 0.0],
            ),
            (
                &open_cabinet::SPEC.action,
                vec![1.0, -1.0, 1.0, 0.0, 0.0, -1.0, 0.0],
            ),
            (&arrange_boxes::SPEC.action, vec![1.0, -1.0, 1.0]),
            // dx dy z
            (&straighten_rope::SPEC.action, vec![1.0, -1.0, 0.0]),
        ];
        for (spec, want) in cases.drain(..) {
            let mut m = GamepadMapper::new(settings(PadMode::Toggle), spec).unwrap();
            for (a, v) in sticks {
                m.on_event(PadEvent::Axis(a, v));
            }
            assert_eq!(m.dim(), spec.dim());
            let mut out = [7.0; MAX_ACT];
            m.action(&mut out[..spec.dim()]);
            assert_eq!(&out[..spec.dim()], &want[..], "{spec:?}");
            assert!(out[spec.dim()..].iter().all(|&v| v == 7.0), "untouched");
        }
        // Unplugging lets go of the sticks and the button.
        let mut m = mapper(PadMode::Hold);
        m.on_event(PadEvent::Pressed(R1));
        m.on_event(PadEvent::Axis(Axis::LeftStickX, 1.0));
        m.on_event(PadEvent::Disconnected);
        assert!(!m.decide(&frame(1, 0, Source::Policy)));
        let mut out = [0.0; 7];
        m.action(&mut out);
        assert_eq!(out, [0.0; 7]);
    }

    #[test]
    fn settings_come_from_the_teleop_section_and_bad_ones_are_refused() {
        let mut t = TeleopSection::default();
        let s = PadSettings::from_config(&t).unwrap();
        assert_eq!(s.mode, PadMode::Hold);
        t.gamepad_mode = "toggle".into();
        assert_eq!(PadSettings::from_config(&t).unwrap().mode, PadMode::Toggle);
        t.gamepad_mode = "press".into();
        let e = PadSettings::from_config(&t).unwrap_err().to_string();
        assert!(
            e.contains("gamepad_mode") && e.contains("hold | toggle"),
            "{e}"
        );
        t.gamepad_mode = "hold".into();
        for dz in [1.0, -0.1, f32::NAN] {
            t.deadzone = dz;
            let e = PadSettings::from_config(&t).unwrap_err().to_string();
            assert!(e.contains("deadzone"), "{e}");
        }
        t.deadzone = 0.1;
        for g in [0.0, -1.0, f32::INFINITY] {
            t.device_gain = g;
            let e = PadSettings::from_config(&t).unwrap_err().to_string();
            assert!(e.contains("device_gain"), "{e}");
        }
    }

    #[test]
    fn the_operator_drives_teleop_with_the_devices_action_and_requests() {
        let (tx, rx) = std::sync::mpsc::channel();
        let op = GamepadOperator::from_events(mapper(PadMode::Hold), rx);
        assert!(op.interactive());
        let mut t = crate::Teleop::new(simhost::TaskId::PickCube, Box::new(op))
            .unwrap()
            .with_device_source(true);
        let mut env =
            simhost::Env::new(simhost::EnvConfig::new(simhost::TaskId::PickCube, 3)).unwrap();
        env.reset();
        let mut f = frame(0, frame::FIRST, Source::None);
        f.obs_dim = env.spec().obs_dim() as u32;
        f.obs[..f.obs_dim as usize].copy_from_slice(env.obs());
        assert_eq!(t.on_frame(&f).active, 0);
        tx.send(PadEvent::Pressed(R1)).unwrap();
        tx.send(PadEvent::Axis(Axis::LeftStickY, 1.0)).unwrap();
        tx.send(PadEvent::Pressed(Button::North)).unwrap();
        f.flags = 0;
        f.id.step = 1;
        f.applied_source = Source::Policy as u32;
        let m = *t.on_frame(&f);
        assert_eq!(m.active, 1);
        assert_eq!(&m.action[..7], &[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(m.requests, intervention::MARK_SUCCESS);
        // Between frames: an e-stop goes out at once.
        tx.send(PadEvent::Pressed(Button::Select)).unwrap();
        let m = *t.poll_requests().expect("the e-stop");
        assert_eq!(m.requests, intervention::E_STOP);
        assert!(t.poll_requests().is_none());
        // The reader is gone (pad unplugged, thread ended): the operator lets go.
        drop(tx);
        f.id.step = 2;
        f.applied_source = Source::Intervention as u32;
        assert_eq!(t.on_frame(&f).active, 0);
    }

    #[cfg(not(feature = "gamepad"))]
    #[test]
    fn without_the_feature_the_gamepad_operator_says_how_to_build_it() {
        let mut cfg = shm_schema::config::RunConfig::default();
        cfg.teleop.operator = "gamepad".into();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let ctx = shm_schema::process::RoleCtx::new(
            shm_schema::Role::Teleop,
            &std::env::temp_dir(),
            cfg,
            stop,
        );
        let e = crate::operator_from_config(&ctx).err().unwrap().to_string();
        assert!(e.contains("--features teleop/gamepad"), "{e}");
    }

    /// The real gilrs path on this machine: either a pad is there or the error says so.
    #[cfg(feature = "gamepad")]
    #[test]
    fn with_the_feature_a_missing_gamepad_is_a_clear_error() {
        match GamepadOperator::open(mapper(PadMode::Hold)) {
            Ok(_) => eprintln!("a gamepad is connected here"),
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains("gamepad") || e.contains("gilrs"), "{e}");
                eprintln!("{e}");
            }
        }
    }
}
