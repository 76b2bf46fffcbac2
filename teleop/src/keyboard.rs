//! The keyboard operator: a person at a terminal. Raw mode on `/dev/tty`, opened explicitly
//! (the process's stdin is /dev/null and its stdout a log file), so it works over SSH and
//! in tmux.
//!
//! Keys: space toggles the intervention, `y` / `n` mark success / failure, `r` requests a
//! reset (a fault reset while an e-stop is latched), `e` e-stops, `q` or Ctrl-C quits the
//! run. With `teleop.action_source = "device"` the arrows move ±x / ±y, PageUp / PageDown
//! ±z and `g` toggles the gripper: each press is one step of `device_gain` in the next
//! action (terminals report no key releases). When the watchdog refuses a segment the
//! toggle goes back to off and the screen says REFUSED; the next press is a new attempt.
//!
//! [`KeyState`] is the pure mapping from keys to decisions, requests and device actions;
//! [`KeyboardOperator`] adds the terminal: a reader thread, the screen and its restore.

use std::fmt::Write as _;
use std::io::Write as _;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::time::Duration;

use anyhow::{Context, Result};
use crossterm::event::{self, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use crossterm::{cursor, queue, terminal};
use hilrm::TaskSpec;
use shm_schema::{EventKind, Frame, Reason, Source, frame, intervention};

use crate::{Operator, Status};

/// What a key means.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Key {
    Toggle,
    MarkSuccess,
    MarkFailure,
    Reset,
    EStop,
    Quit,
    /// One device step along `axis` (0 x, 1 y, 2 z) in direction `sign`.
    Move {
        axis: usize,
        sign: f32,
    },
    Gripper,
}

impl Key {
    pub fn from_event(e: &KeyEvent) -> Option<Key> {
        if e.kind == KeyEventKind::Release {
            return None;
        }
        let ctrl = e.modifiers.contains(KeyModifiers::CONTROL);
        Some(match e.code {
            KeyCode::Char('c') if ctrl => Key::Quit,
            _ if ctrl => return None,
            KeyCode::Char(' ') => Key::Toggle,
            KeyCode::Char('y' | 'Y') => Key::MarkSuccess,
            KeyCode::Char('n' | 'N') => Key::MarkFailure,
            KeyCode::Char('r' | 'R') => Key::Reset,
            KeyCode::Char('e' | 'E') => Key::EStop,
            KeyCode::Char('q' | 'Q') => Key::Quit,
            KeyCode::Char('g' | 'G') => Key::Gripper,
            KeyCode::Right => Key::Move { axis: 0, sign: 1.0 },
            KeyCode::Left => Key::Move {
                axis: 0,
                sign: -1.0,
            },
            KeyCode::Up => Key::Move { axis: 1, sign: 1.0 },
            KeyCode::Down => Key::Move {
                axis: 1,
                sign: -1.0,
            },
            KeyCode::PageUp => Key::Move { axis: 2, sign: 1.0 },
            KeyCode::PageDown => Key::Move {
                axis: 2,
                sign: -1.0,
            },
            _ => return None,
        })
    }
}

/// The keys' effect, without a terminal.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KeyState {
    /// The intervention toggle.
    pub on: bool,
    /// The watchdog refused the segment this toggle started.
    pub refused: bool,
    /// Request bits (`shm_schema::intervention`) not yet sent.
    pending_requests: u32,
    /// Device steps pressed since the last device action.
    delta: [f32; 3],
    grip_flip: bool,
    /// The toggle changed since the last frame (a press just before an episode's first
    /// frame is meant for that episode).
    fresh: bool,
}

impl KeyState {
    pub fn press(&mut self, k: Key) {
        match k {
            Key::Toggle => {
                self.on = !self.on;
                self.refused = false;
                self.fresh = true;
            }
            Key::MarkSuccess => self.pending_requests |= intervention::MARK_SUCCESS,
            Key::MarkFailure => self.pending_requests |= intervention::MARK_FAILURE,
            Key::Reset => self.pending_requests |= intervention::RESET,
            Key::EStop => self.pending_requests |= intervention::E_STOP,
            Key::Move { axis, sign } => {
                if let Some(d) = self.delta.get_mut(axis) {
                    *d += sign;
                }
            }
            Key::Gripper => self.grip_flip = !self.grip_flip,
            // The terminal side stops the run; nothing to decide here.
            Key::Quit => {}
        }
    }

    /// In control at `f`? An episode's end hands back: a new episode starts with the
    /// policy, however the old one ended (done, violation, e-stop).
    pub fn decide(&mut self, f: &Frame) -> bool {
        if f.has(frame::FIRST) {
            self.refused = false;
            self.on &= self.fresh;
        }
        if f.has(frame::DONE) {
            self.on = false;
        }
        self.fresh = false;
        if !self.on {
            // Moves pressed while not in control must not fire later.
            self.delta = [0.0; 3];
            self.grip_flip = false;
        }
        self.on
    }

    pub fn take_requests(&mut self) -> u32 {
        std::mem::take(&mut self.pending_requests)
    }

    /// The watchdog refused the segment: let go (the next press is a new attempt).
    pub fn on_refused(&mut self) {
        self.on = false;
        self.refused = true;
    }

    /// The device action for `f`: the pressed steps times `gain` on the first (up to three)
    /// translation axes of `n_cont` continuous ones, then the discrete component (gripper)
    /// as applied at `f`, flipped when `g` was pressed.
    pub fn device_action(
        &mut self,
        f: &Frame,
        n_cont: usize,
        discrete: bool,
        gain: f32,
        out: &mut [f32],
    ) -> bool {
        let n_cont = n_cont.min(out.len());
        out[..n_cont].fill(0.0);
        for (o, d) in out[..n_cont].iter_mut().zip(self.delta) {
            *o = (d * gain).clamp(-1.0, 1.0);
        }
        self.delta = [0.0; 3];
        if discrete && n_cont < out.len() {
            let closed = f.applied.get(n_cont).is_some_and(|g| *g >= 0.5);
            out[n_cont] = f32::from(u8::from(closed != self.grip_flip));
        }
        self.grip_flip = false;
        true
    }
}

/// Event kinds by name, as the watchdog's `events.csv` writes them (teleop does not depend
/// on the watchdog crate).
fn kind_name(kind: u32) -> &'static str {
    match EventKind::from_u32(kind) {
        Some(EventKind::EpisodeStart) => "episode_start",
        Some(EventKind::EpisodeEnd) => "episode_end",
        Some(EventKind::Violation) => "violation",
        Some(EventKind::Veto) => "veto",
        Some(EventKind::SegmentRefused) => "segment_refused",
        Some(EventKind::Hold) => "hold",
        Some(EventKind::EStop) => "e_stop",
        Some(EventKind::FaultReset) => "fault_reset",
        Some(EventKind::HeartbeatLost) => "heartbeat_lost",
        None => "unknown",
    }
}

/// What the reader thread hands over: a key, or `None` for "redraw" (the terminal resized).
type Input = Option<Key>;

/// A person at this terminal (see the module comment).
pub struct KeyboardOperator {
    keys: KeyState,
    rx: Receiver<Input>,
    tty: std::fs::File,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
    n_cont: usize,
    discrete: bool,
    gain: f32,
    device: bool,
    /// What is on the screen now (redraw only when this changes).
    shown: Option<(Status, KeyState)>,
    status: Status,
    screen: String,
}

impl KeyboardOperator {
    /// Takes the terminal: raw mode, the alternate screen, a hidden cursor. `device`: the
    /// arrows move the arm (`teleop.action_source = "device"`).
    pub fn new(spec: &TaskSpec, gain: f32, device: bool) -> Result<Self> {
        let tty = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open("/dev/tty")
            .context("the keyboard operator needs a terminal: cannot open /dev/tty")?;
        // crossterm opens /dev/tty itself when stdin is not a terminal.
        terminal::enable_raw_mode().context("switching /dev/tty to raw mode")?;
        let mut op = Self {
            keys: KeyState::default(),
            rx: channel().1,
            tty,
            stop: Arc::new(AtomicBool::new(false)),
            reader: None,
            n_cont: spec.action.continuous.len(),
            discrete: spec.action.discrete.is_some(),
            gain,
            device,
            shown: None,
            status: Status::default(),
            screen: String::with_capacity(1024),
        };
        // From here on Drop restores the terminal, whatever fails next.
        queue!(
            op.tty,
            terminal::EnterAlternateScreen,
            cursor::Hide,
            terminal::Clear(terminal::ClearType::All)
        )?;
        op.tty.flush()?;
        let (tx, rx) = channel();
        op.rx = rx;
        let stop = op.stop.clone();
        let quit = quit_target();
        op.reader = Some(
            std::thread::Builder::new()
                .name("keyboard".into())
                .spawn(move || read_keys(&tx, &stop, quit))
                .context("starting the keyboard reader")?,
        );
        op.draw()?;
        Ok(op)
    }

    fn pump(&mut self) {
        while let Ok(input) = self.rx.try_recv() {
            match input {
                Some(k) => self.keys.press(k),
                None => self.shown = None,
            }
        }
    }

    /// Redraws when the screen would change.
    fn refresh(&mut self) {
        if self
            .shown
            .as_ref()
            .is_some_and(|(s, k)| *s == self.status && *k == self.keys)
        {
            return;
        }
        if let Err(e) = self.draw() {
            tracing::warn!("drawing the keyboard screen: {e}");
        }
    }

    fn in_control(&self) -> &'static str {
        let s = &self.status;
        if s.e_stopped {
            "E-STOP   (r: fault reset)"
        } else if self.keys.refused {
            "REFUSED (limit)   (the policy keeps control)"
        } else if s.in_control == Source::Intervention as u32 {
            if self.keys.on { "YOU" } else { "YOU -> POLICY" }
        } else if self.keys.on {
            "POLICY -> YOU"
        } else if s.in_control == Source::Hold as u32 {
            "HOLD (watchdog)"
        } else {
            "POLICY"
        }
    }

    fn draw(&mut self) -> Result<()> {
        let s = self.status;
        let who = self.in_control();
        self.screen.clear();
        let w = &mut self.screen;
        let used = s.segments.min(s.n_interv);
        let _ = writeln!(w, "GAINS keyboard operator");
        let _ = writeln!(
            w,
            "episode {}   step {} / {}",
            s.episode, s.step, s.episode_len
        );
        let _ = writeln!(w, "in control: {who}");
        let _ = writeln!(
            w,
            "segments: {used} used, {} left of {} (N_interv)",
            s.n_interv - used,
            s.n_interv
        );
        match s.last_event {
            Some((kind, reason, episode, step)) => {
                let _ = writeln!(
                    w,
                    "last safety event: {} ({}) in episode {episode} at step {step}",
                    kind_name(kind),
                    Reason::from_u32(reason).name()
                );
            }
            None => {
                let _ = writeln!(w, "last safety event: none");
            }
        }
        let _ = writeln!(w);
        let _ = writeln!(
            w,
            "space intervene on/off   y success   n failure   r reset   e e-stop   q quit"
        );
        if self.device {
            let _ = writeln!(w, "arrows x/y   PgUp/PgDn z   g gripper");
        }
        for (row, line) in self.screen.lines().enumerate() {
            queue!(
                self.tty,
                cursor::MoveTo(0, row as u16),
                crossterm::style::Print(line),
                terminal::Clear(terminal::ClearType::UntilNewLine)
            )?;
        }
        queue!(
            self.tty,
            terminal::Clear(terminal::ClearType::FromCursorDown)
        )?;
        self.tty.flush()?;
        self.shown = Some((s, self.keys.clone()));
        Ok(())
    }
}

impl Operator for KeyboardOperator {
    fn cause(&self) -> &'static str {
        "key"
    }

    fn decide(&mut self, f: &Frame, _expert: &[f32]) -> bool {
        self.pump();
        self.keys.decide(f)
    }

    fn requests(&mut self) -> u32 {
        self.pump();
        // Between frames too: a toggle shows at once, not at the next frame.
        self.refresh();
        self.keys.take_requests()
    }

    fn device_action(&mut self, f: &Frame, out: &mut [f32]) -> bool {
        self.keys
            .device_action(f, self.n_cont, self.discrete, self.gain, out)
    }

    fn on_refused(&mut self) {
        self.keys.on_refused();
    }

    fn show(&mut self, status: &Status) {
        self.status = *status;
        self.refresh();
    }

    fn interactive(&self) -> bool {
        true
    }
}

impl Drop for KeyboardOperator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = crossterm::execute!(self.tty, cursor::Show, terminal::LeaveAlternateScreen);
        let _ = terminal::disable_raw_mode();
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

/// Whom `q` / Ctrl-C signals: the supervisor that started us (its pid in
/// `GAINS_SUPERVISOR_PID`, and it must be our parent), else this process alone.
fn quit_target() -> i32 {
    // SAFETY: getppid / getpid cannot fail.
    let (parent, me) = unsafe { (libc::getppid(), libc::getpid()) };
    std::env::var("GAINS_SUPERVISOR_PID")
        .ok()
        .and_then(|s| s.trim().parse::<i32>().ok())
        .filter(|&p| p > 1 && p == parent)
        .unwrap_or(me)
}

/// The reader thread: blocks on the terminal (waking a few times a second to see the stop
/// flag), hands keys over, and turns a quit key into SIGINT (raw mode disabled ISIG, so
/// Ctrl-C reaches us as a key, not as the signal it would have been).
fn read_keys(tx: &Sender<Input>, stop: &AtomicBool, quit: i32) {
    while !stop.load(Ordering::Relaxed) {
        match event::poll(Duration::from_millis(250)) {
            Ok(false) => continue,
            Ok(true) => {}
            Err(e) => {
                tracing::warn!("reading the terminal: {e}; keys are no longer read");
                return;
            }
        }
        let input = match event::read() {
            Ok(event::Event::Key(k)) => match Key::from_event(&k) {
                Some(k) => Some(k),
                None => continue,
            },
            Ok(event::Event::Resize(..)) => None,
            Ok(_) => continue,
            Err(e) => {
                tracing::warn!("reading the terminal: {e}; keys are no longer read");
                return;
            }
        };
        if input == Some(Key::Quit) {
            tracing::info!(pid = quit, "quit key: stopping the run");
            // SAFETY: kill(2) with a pid checked in quit_target.
            unsafe { libc::kill(quit, libc::SIGINT) };
        }
        if tx.send(input).is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(code: KeyCode, modifiers: KeyModifiers) -> KeyEvent {
        KeyEvent::new(code, modifiers)
    }

    fn frame(step: u32, flags: u32) -> Frame {
        let mut f = Frame::zeroed();
        f.id.step = step;
        f.flags = flags;
        f
    }

    #[test]
    fn keys_map_to_their_meaning() {
        let none = KeyModifiers::NONE;
        let k = |c| Key::from_event(&key(c, none));
        assert_eq!(k(KeyCode::Char(' ')), Some(Key::Toggle));
        assert_eq!(k(KeyCode::Char('y')), Some(Key::MarkSuccess));
        assert_eq!(k(KeyCode::Char('n')), Some(Key::MarkFailure));
        assert_eq!(k(KeyCode::Char('r')), Some(Key::Reset));
        assert_eq!(k(KeyCode::Char('e')), Some(Key::EStop));
        assert_eq!(k(KeyCode::Char('q')), Some(Key::Quit));
        assert_eq!(k(KeyCode::Char('g')), Some(Key::Gripper));
        assert_eq!(
            k(KeyCode::Left),
            Some(Key::Move {
                axis: 0,
                sign: -1.0
            })
        );
        assert_eq!(k(KeyCode::Up), Some(Key::Move { axis: 1, sign: 1.0 }));
        assert_eq!(
            k(KeyCode::PageDown),
            Some(Key::Move {
                axis: 2,
                sign: -1.0
            })
        );
        assert_eq!(k(KeyCode::Char('x')), None);
        let ctrl = |c| Key::from_event(&key(c, KeyModifiers::CONTROL));
        assert_eq!(ctrl(KeyCode::Char('c')), Some(Key::Quit));
        // Ctrl-E is not an e-stop by accident.
        assert_eq!(ctrl(KeyCode::Char('e')), None);
    }

    #[test]
    fn space_toggles_and_a_refusal_or_an_episode_end_lets_go() {
        let mut s = KeyState::default();
        assert!(!s.decide(&frame(0, frame::FIRST)));
        s.press(Key::Toggle);
        assert!(s.decide(&frame(1, 0)));
        assert!(
            s.decide(&frame(2, 0)),
            "a toggle holds without further keys"
        );
        s.press(Key::Toggle);
        assert!(!s.decide(&frame(3, 0)));
        s.press(Key::Toggle);
        assert!(s.decide(&frame(4, 0)));
        s.on_refused();
        assert!(s.refused);
        assert!(!s.decide(&frame(5, 0)));
        // The next press is a new attempt.
        s.press(Key::Toggle);
        assert!(!s.refused);
        assert!(s.decide(&frame(6, 0)));
        assert!(!s.decide(&frame(7, frame::DONE)));
        assert!(!s.decide(&frame(0, frame::FIRST)));
        // An episode ended by the watchdog (no DONE frame) hands back too ...
        s.press(Key::Toggle);
        assert!(s.decide(&frame(1, 0)));
        assert!(!s.decide(&frame(0, frame::FIRST)));
        // ... but a press just before the first frame is for the new episode.
        s.press(Key::Toggle);
        assert!(s.decide(&frame(0, frame::FIRST)));
    }

    #[test]
    fn request_keys_are_sent_once() {
        let mut s = KeyState::default();
        s.press(Key::EStop);
        s.press(Key::MarkSuccess);
        assert_eq!(
            s.take_requests(),
            intervention::E_STOP | intervention::MARK_SUCCESS
        );
        assert_eq!(s.take_requests(), 0);
        s.press(Key::Reset);
        s.press(Key::MarkFailure);
        assert_eq!(
            s.take_requests(),
            intervention::RESET | intervention::MARK_FAILURE
        );
        // Requests do not take control.
        assert!(!s.decide(&frame(1, 0)));
    }

    #[test]
    fn each_press_is_one_gain_step_in_the_next_device_action() {
        let mut s = KeyState::default();
        s.press(Key::Move { axis: 0, sign: 1.0 });
        // Pressed while the policy is in control: forgotten.
        assert!(!s.decide(&frame(1, 0)));
        s.press(Key::Toggle);
        s.press(Key::Move { axis: 0, sign: 1.0 });
        s.press(Key::Move { axis: 0, sign: 1.0 });
        s.press(Key::Move {
            axis: 1,
            sign: -1.0,
        });
        s.press(Key::Move { axis: 2, sign: 1.0 });
        s.press(Key::Gripper);
        let mut f = frame(2, 0);
        assert!(s.decide(&f));
        // Pick-Cube's layout: six continuous, then the gripper (0 open, 1 closed).
        let mut out = [9.0f32; 7];
        assert!(s.device_action(&f, 6, true, 0.4, &mut out));
        assert_eq!(out, [0.8, -0.4, 0.4, 0.0, 0.0, 0.0, 1.0]);
        // Nothing pressed: no motion, the gripper stays as applied.
        f.applied[6] = 1.0;
        assert!(s.decide(&f));
        assert!(s.device_action(&f, 6, true, 0.4, &mut out));
        assert_eq!(out, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        // Many presses saturate at the action bound.
        for _ in 0..5 {
            s.press(Key::Move { axis: 1, sign: 1.0 });
        }
        s.press(Key::Gripper);
        s.device_action(&f, 6, true, 0.4, &mut out);
        assert_eq!(&out[..2], &[0.0, 1.0]);
        assert_eq!(out[6], 0.0, "g opens a closed gripper");
        // A task with two continuous axes and no gripper ignores z.
        let mut two = [0.0f32; 2];
        s.press(Key::Move { axis: 2, sign: 1.0 });
        s.press(Key::Move {
            axis: 0,
            sign: -1.0,
        });
        s.device_action(&f, 2, false, 1.0, &mut two);
        assert_eq!(two, [-1.0, 0.0]);
    }
}
