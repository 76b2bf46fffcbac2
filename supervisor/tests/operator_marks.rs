//! Operator marks end to end through the real role cores, without IPC: the gamepad operator
//! (fed pad events) in teleop → actor → watchdog → simhost's plant → the next FIRST frame →
//! the actor's last transition. One call per step, in the order the lockstep loop runs them.

use std::collections::VecDeque;
use std::sync::mpsc;

use agents::{AgentConfig, flags};
use shm_schema::config::{Mode, TeleopSection, WatchdogSection};
use shm_schema::{EpisodeEnd, EventKind, Reason, TransitionMsg, Verdict, frame};
use simhost::process::Plant;
use simhost::{EnvConfig, TaskId};
use teleop::gamepad::{Button, GamepadMapper, GamepadOperator, PadEvent, PadSettings};

struct Loop {
    plant: Plant,
    teleop: teleop::Teleop,
    actor: actor::Actor,
    judge: watchdog::Judge,
    pad: mpsc::Sender<PadEvent>,
    out: VecDeque<TransitionMsg>,
    ends: Vec<(Reason, EpisodeEnd)>,
}

impl Loop {
    fn new() -> Self {
        let task = TaskId::PickCube;
        let plant = Plant::new(EnvConfig::new(task, 11), 1).unwrap();
        let spec = *plant.env.spec();
        let (pad, events) = mpsc::channel();
        let settings = PadSettings::from_config(&TeleopSection::default()).unwrap();
        let op = GamepadOperator::from_events(
            GamepadMapper::new(settings, &spec.action).unwrap(),
            events,
        );
        let cfg = AgentConfig {
            obs_dim: spec.obs_dim(),
            act_dim: spec.action.continuous.len(),
            gripper_actions: 2,
            hidden: 16,
            ..AgentConfig::default()
        };
        Self {
            plant,
            teleop: teleop::Teleop::new(task, Box::new(op)).unwrap(),
            actor: actor::Actor::new(cfg, false, 3).unwrap(),
            judge: watchdog::Judge::new(task.spec(), &WatchdogSection::default(), Mode::Lockstep),
            pad,
            out: VecDeque::new(),
            ends: Vec::new(),
        }
    }

    /// One lockstep step of the current frame; returns the watchdog's verdict.
    fn step(&mut self) -> Verdict {
        let f = self.plant.frame;
        let iv = *self.teleop.on_frame(&f);
        self.judge.on_frame(&f, 0);
        assert!(self.judge.on_intervention(&iv, 0).is_none());
        let a = self.actor.on_frame(&f, Some(&iv), &mut self.out).unwrap();
        let c = self.judge.on_action(&a, 0).expect("answered");
        assert!(self.plant.apply(&c).unwrap());
        let ends = &mut self.ends;
        self.judge.drain_events(|e| {
            if e.kind == EventKind::EpisodeEnd as u32 {
                ends.push((Reason::from_u32(e.reason), EpisodeEnd::from_u32(e.detail)));
            }
        });
        Verdict::from_u32(c.verdict).unwrap()
    }

    /// Runs 3 steps, presses `button`, steps until the watchdog ends the episode, then steps
    /// the next episode's first frame; returns the last transition of the ended episode.
    fn press_after_three_steps(&mut self, button: Button) -> TransitionMsg {
        self.plant.reset(EpisodeEnd::None, Reason::None);
        for _ in 0..3 {
            assert_eq!(self.step(), Verdict::Apply);
        }
        self.pad.send(PadEvent::Pressed(button)).unwrap();
        self.pad.send(PadEvent::Released(button)).unwrap();
        assert_eq!(self.step(), Verdict::Terminate);
        assert!(self.plant.frame.has(frame::FIRST));
        self.out.clear();
        self.step();
        assert_eq!(self.out.len(), 1, "the held-back transition is closed");
        self.out.pop_front().unwrap()
    }
}

#[test]
fn gamepad_marks_end_the_episode_and_label_its_last_transition() {
    let mut l = Loop::new();

    let t = l.press_after_three_steps(Button::North);
    assert_eq!((t.reward, t.done), (10.0, 1));
    assert_ne!(t.flags & flags::SUCCESS, 0);
    assert_eq!(
        t.id.step, 2,
        "the action into the state the operator judged"
    );
    assert_eq!((l.plant.successes, l.actor.successes), (1, 1));

    let t = l.press_after_three_steps(Button::East);
    assert_eq!((t.reward, t.done), (0.0, 1));
    assert_eq!(t.flags & (flags::SUCCESS | flags::SAFETY_VIOLATION), 0);

    let t = l.press_after_three_steps(Button::Start);
    assert_eq!((t.reward, t.done), (0.0, 0), "a reset bootstraps");
    assert_eq!(t.flags & (flags::SUCCESS | flags::SAFETY_VIOLATION), 0);

    assert_eq!((l.plant.successes, l.actor.successes), (1, 1));
    assert_eq!(
        l.ends,
        [
            (Reason::OperatorSuccess, EpisodeEnd::Success),
            (Reason::OperatorFailure, EpisodeEnd::Terminated),
            (Reason::OperatorReset, EpisodeEnd::Truncated),
        ]
    );
    assert_eq!(l.judge.stats().operator_ends, 3);
    assert_eq!(l.judge.stats().violations, 0);
}
