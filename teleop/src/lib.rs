//! The teleop role: publishes the intervention state for every frame. In HIL-RM an operator
//! decides *when* to intervene and the task's built-in expert provides *what* to do.
//!
//! The operator here is the simple rule "the expert takes over when there is no progress":
//! no new best dense reward for `patience` steps starts a segment of `hold` expert steps.
//! The segment limit N_interv is the watchdog's to enforce: a refused segment shows up as a
//! frame whose applied source is not the intervention, and the operator lets go.

use std::time::Duration;

use anyhow::{Result, bail};
use iceoryx2::prelude::*;
use shm_schema::process::{HeartbeatSender, RoleCtx};
use shm_schema::{Channel, Frame, Intervention, MAX_ACT, Role, Source, frame};
use simhost::TaskId;
use simhost::task::Task;

/// When an operator takes over and hands back.
pub trait Operator: Send {
    /// Called once per new frame; true while the operator is in control.
    fn decide(&mut self, frame: &Frame) -> bool;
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
    fn decide(&mut self, f: &Frame) -> bool {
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
    fn decide(&mut self, _f: &Frame) -> bool {
        false
    }
}

pub fn operator_from_config(ctx: &RoleCtx) -> Result<Box<dyn Operator>> {
    let t = &ctx.cfg.teleop;
    Ok(match t.operator.as_str() {
        "rule" => Box::new(NoProgressRule::new(t.patience, t.hold)),
        "none" => Box::new(NoOperator),
        other => bail!("unknown operator {other:?} (rule | none)"),
    })
}

/// Decides one frame: the intervention message (expert action when active).
pub struct Teleop {
    task: Box<dyn Task>,
    operator: Box<dyn Operator>,
    msg: Intervention,
    segments: u32,
    pub intervention_steps: u64,
    pub steps: u64,
}

impl Teleop {
    pub fn new(task: TaskId, operator: Box<dyn Operator>) -> Result<Self> {
        let (_sim, task) = simhost::task::build(task)?;
        Ok(Self {
            task,
            operator,
            msg: Intervention::zeroed(),
            segments: 0,
            intervention_steps: 0,
            steps: 0,
        })
    }

    pub fn segments(&self) -> u32 {
        self.segments
    }

    /// The message for `f`. A repeated frame (same id) gets the same answer again.
    pub fn on_frame(&mut self, f: &Frame) -> &Intervention {
        if f.id.same_step(&self.msg.id) && self.steps > 0 {
            return &self.msg;
        }
        self.steps += 1;
        if f.has(frame::FIRST) {
            self.segments = 0;
        }
        let was = self.msg.active != 0 && !f.has(frame::FIRST);
        let active = self.operator.decide(f);
        if active && !was {
            self.segments += 1;
        }
        self.msg.id = f.id;
        self.msg.active = u32::from(active);
        self.msg.segments = self.segments;
        self.msg.requests = 0;
        self.msg.action = [0.0; MAX_ACT];
        if active {
            self.intervention_steps += 1;
            let dim = f.act_dim as usize;
            self.task.expert(f.obs(), &mut self.msg.action[..dim]);
        }
        &self.msg
    }
}

/// The teleop role's loop (process or thread).
pub fn run<S: Service>(ctx: &RoleCtx) -> Result<()> {
    let task: TaskId = ctx.cfg.run.task.parse().map_err(anyhow::Error::msg)?;
    let mut teleop = Teleop::new(task, operator_from_config(ctx)?)?;
    let bus = ctx.bus::<S>()?;
    let frames = bus.subscriber::<Frame>(Channel::Frame)?;
    let out = bus.publisher::<Intervention>(Channel::Intervention)?;
    let wake = bus.listener(Role::Teleop)?;
    let readers = [bus.notifier(Role::Actor)?, bus.notifier(Role::Watchdog)?];
    let mut hb = HeartbeatSender::new(&bus, Role::Teleop, ctx.cfg.run.run_id)?;
    while !ctx.stopping() {
        let mut newest = None;
        while let Some(f) = frames.receive()? {
            newest = Some(*f);
        }
        if let Some(f) = newest {
            let msg = *teleop.on_frame(&f);
            out.send_copy(msg)
                .map_err(|e| anyhow::anyhow!("publishing intervention: {e:?}"))?;
            for n in &readers {
                let _ = n.notify();
            }
        } else {
            shm_schema::wait(&wake, Duration::from_millis(50))?;
        }
        let c = hb.counters();
        c[0] = teleop.steps;
        c[1] = teleop.intervention_steps;
        c[2] = u64::from(teleop.segments);
        hb.tick()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!(!r.decide(&frame(0, 0.0, frame::FIRST, Source::None)));
        // The first step sets the best; then no progress for 3 steps.
        for s in 1..4 {
            assert!(!r.decide(&frame(s, 0.0, 0, Source::Policy)));
        }
        assert!(r.decide(&frame(4, 0.0, 0, Source::Policy)));
        assert!(r.decide(&frame(5, 0.0, 0, Source::Intervention)));
        assert!(!r.decide(&frame(6, 0.0, 0, Source::Intervention)));
    }

    #[test]
    fn rule_lets_go_when_the_watchdog_refuses_the_segment() {
        let mut r = NoProgressRule::new(1, 10);
        r.decide(&frame(0, 0.0, frame::FIRST, Source::None));
        assert!(!r.decide(&frame(1, 0.0, 0, Source::Policy)));
        assert!(r.decide(&frame(2, 0.0, 0, Source::Policy)));
        // The next frame shows the policy was applied instead: refused, so it lets go
        // (and only tries again after another `patience` steps without progress).
        assert!(!r.decide(&frame(3, 0.0, 0, Source::Policy)));
        assert!(r.decide(&frame(4, 0.0, 0, Source::Policy)));
    }

    #[test]
    fn progress_keeps_the_rule_away() {
        let mut r = NoProgressRule::new(2, 5);
        r.decide(&frame(0, 0.0, frame::FIRST, Source::None));
        for s in 1..50 {
            assert!(!r.decide(&frame(s, s as f32, 0, Source::Policy)));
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
}
