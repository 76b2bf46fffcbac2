//! The simhost process: steps a HIL-RM task for the runtime of `DESIGN.md`. It reports
//! facts (observation, reward facts, safety facts) and applies the watchdog's commands; it
//! never decides a safety rule itself (the env's own enforcement is off).
//!
//! Lockstep: publish a frame, wait for the command for exactly that frame, apply it, repeat.
//! Real-time: every control period apply the newest command for the current frame, or hold
//! the last safe command (zero motion, gripper unchanged) when none came in time.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use shm_schema::config::Mode;
use shm_schema::process::{HeartbeatSender, LatencyLog, RoleCtx};
use shm_schema::{
    Channel, Command, EpisodeEnd, Facts, Frame, MAX_ACT, Reason, Role, Source, StepId, Verdict,
    frame, now_ns,
};

use crate::safety::SafetyFacts;
use crate::{Env, EnvConfig, RewardMode, Spread, StepOutcome, TaskId};

pub fn parse_reward(s: &str) -> Result<RewardMode> {
    Ok(match s {
        "sparse" => RewardMode::Sparse,
        "sparse-time-penalty" => RewardMode::SparseTimePenalty,
        "dense" => RewardMode::Dense,
        other => bail!("unknown reward {other:?} (sparse | sparse-time-penalty | dense)"),
    })
}

/// `[run] spread`, read where the run config is checked and where the plant is built.
pub fn parse_spread(s: &str) -> Result<Spread> {
    s.parse().map_err(|e| anyhow::anyhow!("[run] spread: {e}"))
}

pub fn facts_to_schema(f: &SafetyFacts) -> Facts {
    Facts {
        joint_vel_ratio: f.joint_vel_ratio,
        tcp_speed: f.tcp_speed,
        tcp_min: f.tcp_min,
        tcp_max: f.tcp_max,
        joint_vel_worst: f.joint_vel_worst,
        self_collision: u32::from(f.self_collision),
        collision_pair: f.collision_pair,
    }
}

/// The plant side of the runtime, independent of transport (tests drive it directly).
pub struct Plant {
    pub env: Env,
    pub frame: Frame,
    n_cont: usize,
    hold: [f32; MAX_ACT],
    run: u64,
    pub steps: u64,
    pub episodes: u64,
    pub holds: u64,
    pub successes: u64,
}

impl Plant {
    pub fn new(cfg: EnvConfig, run: u64) -> Result<Self> {
        let mut cfg = cfg;
        cfg.enforce_safety = false;
        let env = Env::new(cfg).context("building the task")?;
        let spec = *env.spec();
        if spec.obs_dim() > shm_schema::MAX_OBS || spec.action.dim() > MAX_ACT {
            bail!("task {} exceeds the schema's capacity", spec.id);
        }
        let mut frame = Frame::zeroed();
        frame.obs_dim = spec.obs_dim() as u32;
        frame.act_dim = spec.action.dim() as u32;
        frame.n_interv = spec.n_interv;
        frame.episode_len = spec.episode_len;
        frame.id.run = run;
        Ok(Self {
            env,
            frame,
            n_cont: spec.action.continuous.len(),
            hold: [0.0; MAX_ACT],
            run,
            steps: 0,
            episodes: 0,
            holds: 0,
            successes: 0,
        })
    }

    /// Starts the next episode; the frame reports how the previous one ended.
    pub fn reset(&mut self, prev_end: EpisodeEnd, prev_reason: Reason) -> &Frame {
        let episode = self.env.episode();
        self.env.reset();
        self.episodes += 1;
        let f = &mut self.frame;
        f.id = StepId {
            run: self.run,
            episode,
            step: 0,
            _pad: 0,
        };
        f.obs[..f.obs_dim as usize].copy_from_slice(self.env.obs());
        f.applied = [0.0; MAX_ACT];
        f.facts = Facts::default();
        f.reward = 0.0;
        f.dense_reward = 0.0;
        f.flags = frame::FIRST;
        f.applied_source = Source::None as u32;
        f.prev_end = prev_end as u32;
        f.prev_reason = prev_reason as u32;
        self.hold = [0.0; MAX_ACT];
        &self.frame
    }

    /// Applies one command to the current frame; returns false if it did not match it.
    pub fn apply(&mut self, c: &Command) -> Result<bool> {
        if !c.id.same_step(&self.frame.id) {
            return Ok(false);
        }
        match Verdict::from_u32(c.verdict) {
            Some(Verdict::Apply) => {
                let dim = self.frame.act_dim as usize;
                let src = Source::from_u32(c.source);
                match self.env.validate(&c.action[..dim]) {
                    Ok(()) => self.step(&c.action, src, false)?,
                    Err(e) => {
                        // The watchdog validates first; this is a second line of defence.
                        tracing::warn!("refusing an invalid command ({e}); holding");
                        self.hold_step()?;
                    }
                }
            }
            Some(Verdict::Hold) => self.hold_step()?,
            Some(Verdict::Terminate) => {
                // A violation, an e-stop or the operator; their success mark counts as one.
                let reason = Reason::from_u32(c.reason);
                let end = reason.terminated_as();
                if end == EpisodeEnd::Success {
                    self.successes += 1;
                }
                self.reset(end, reason);
            }
            Some(Verdict::Reset) => {
                let end = if self.frame.has(frame::SUCCESS) {
                    EpisodeEnd::Success
                } else if self.frame.has(frame::TRUNCATED) {
                    EpisodeEnd::Truncated
                } else {
                    EpisodeEnd::Terminated
                };
                self.reset(end, Reason::from_u32(c.reason));
            }
            // Latched fault: the plant stays where it is.
            Some(Verdict::EStop) => return Ok(true),
            None => bail!("unknown verdict {}", c.verdict),
        }
        Ok(true)
    }

    /// Zero motion, gripper as last applied.
    pub fn hold_step(&mut self) -> Result<()> {
        self.holds += 1;
        let a = self.hold;
        self.step(&a, Source::Hold, true)
    }

    fn step(&mut self, action: &[f32; MAX_ACT], src: Source, held: bool) -> Result<()> {
        let dim = self.frame.act_dim as usize;
        if self.frame.has(frame::DONE) {
            // Nothing to step: the episode has ended and waits for its reset.
            return Ok(());
        }
        let o: StepOutcome = self.env.step(&action[..dim])?;
        self.steps += 1;
        let f = &mut self.frame;
        f.id.step = o.step;
        f.obs[..f.obs_dim as usize].copy_from_slice(self.env.obs());
        f.applied[..dim].copy_from_slice(self.env.applied_action());
        // Hold keeps the gripper (discrete part) where it was.
        self.hold = [0.0; MAX_ACT];
        if dim > self.n_cont {
            self.hold[self.n_cont] = f.applied[self.n_cont];
        }
        f.facts = facts_to_schema(&o.facts);
        // Task reward only: the violation penalty is the watchdog's call.
        f.reward = o.task_reward;
        f.dense_reward = o.dense_reward;
        let mut flags = 0;
        if o.success {
            flags |= frame::SUCCESS | frame::DONE;
            self.successes += 1;
        }
        if o.truncated {
            flags |= frame::TRUNCATED | frame::DONE;
        }
        if o.disturbed {
            flags |= frame::DISTURBED;
        }
        if held {
            flags |= frame::HELD;
        }
        f.flags = flags;
        f.applied_source = src as u32;
        f.prev_end = EpisodeEnd::None as u32;
        f.prev_reason = Reason::None as u32;
        Ok(())
    }
}

/// The simhost role's loop (process or thread).
/// The plant a run's `[run]` section describes (the role's loop and the in-process chain).
pub fn plant_for(rc: &shm_schema::config::RunSection) -> Result<Plant> {
    let task: TaskId = rc.task.parse().map_err(anyhow::Error::msg)?;
    let mut env_cfg = EnvConfig::new(task, rc.seed);
    env_cfg.reward = parse_reward(&rc.reward)?;
    env_cfg.spread = parse_spread(&rc.spread)?;
    env_cfg.disturb = rc.disturb;
    env_cfg.episode_len = (rc.episode_len > 0).then_some(rc.episode_len);
    env_cfg.n_interv = (rc.n_interv > 0).then_some(rc.n_interv);
    Plant::new(env_cfg, rc.run_id)
}

pub fn run<S: Service>(ctx: &RoleCtx) -> Result<()> {
    let rc = &ctx.cfg.run;
    let mut plant = plant_for(rc)?;
    // On the shared control core (split placement): ~0.07 ms of physics between offers of
    // the core, so a weight swap does not wait a whole step (docs/runtime.md, "Weights path").
    // Elsewhere a yield could hand the core to the learner.
    if shm_schema::process::on_control_core() {
        plant.env.sim_mut().yield_every = 2;
    }

    let bus = ctx.bus::<S>()?;
    let frames = bus.publisher::<Frame>(Channel::Frame)?;
    let commands = bus.subscriber::<Command>(Channel::Command)?;
    let wake = bus.listener(Role::Simhost)?;
    // Teleop first: on a shared control core the actor then finds the operator's state
    // ready when its decision is done (one wake-up fewer).
    let readers = ctx
        .cfg
        .frame_readers()
        .iter()
        .map(|&r| bus.notifier(r))
        .collect::<Result<Vec<_>, _>>()?;
    let mut hb = HeartbeatSender::new(&bus, Role::Simhost, rc.run_id)?;
    // Round trips (frame published -> its vetted command here): steps plus resets.
    let mut latency = LatencyLog::new(&ctx.cfg, (2 * rc.steps as usize + 4096).min(1 << 24));
    let publish = |f: &mut Frame| -> Result<()> {
        f.publish_ns = now_ns();
        frames
            .send_copy(*f)
            .map_err(|e| anyhow::anyhow!("publishing a frame: {e:?}"))?;
        for n in &readers {
            let _ = n.notify();
        }
        Ok(())
    };
    plant.reset(EpisodeEnd::None, Reason::None);
    publish(&mut plant.frame)?;
    let period = Duration::from_secs_f64(crate::sim::CONTROL_DT);
    let mut next_tick = std::time::Instant::now() + period;
    let mut last_frame_ns = plant.frame.publish_ns;
    while !ctx.stopping() {
        match rc.mode {
            Mode::Lockstep => {
                let mut applied = false;
                while let Some(c) = commands.receive()? {
                    let received_ns = now_ns();
                    if plant.apply(&c)? {
                        if let Some(l) = latency.as_mut() {
                            l.record(received_ns.saturating_sub(c.frame_publish_ns));
                        }
                        applied = true;
                        break;
                    }
                }
                if applied {
                    publish(&mut plant.frame)?;
                    last_frame_ns = plant.frame.publish_ns;
                } else {
                    shm_schema::wait(&wake, Duration::from_millis(50))?;
                    // Late joiners (a restarted actor, teleop or watchdog) get the frame again.
                    if now_ns() - last_frame_ns > 500_000_000 {
                        publish(&mut plant.frame)?;
                        last_frame_ns = plant.frame.publish_ns;
                    }
                }
            }
            Mode::Realtime => {
                let now = std::time::Instant::now();
                if now < next_tick {
                    shm_schema::wait(&wake, next_tick - now)?;
                    continue;
                }
                next_tick += period;
                if next_tick < now {
                    // Far behind (stopped in a debugger): do not burst to catch up.
                    next_tick = now + period;
                }
                let mut newest = None;
                while let Some(c) = commands.receive()? {
                    if c.id.same_step(&plant.frame.id) {
                        newest = Some(*c);
                    }
                }
                match newest {
                    Some(c) => {
                        if let Some(l) = latency.as_mut() {
                            l.record(now_ns().saturating_sub(c.frame_publish_ns));
                        }
                        plant.apply(&c)?;
                    }
                    None if plant.frame.has(frame::DONE) => {}
                    None => plant.hold_step()?,
                }
                publish(&mut plant.frame)?;
            }
        }
        let c = hb.counters::<shm_schema::SimhostCounters>();
        c.steps = plant.steps;
        c.episodes = plant.episodes;
        c.holds = plant.holds;
        c.successes = plant.successes;
        hb.tick()?;
    }
    if let Some(l) = &latency {
        let path = ctx.run_dir.join("latency_loop.bin");
        l.write(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(f: &Frame, verdict: Verdict, reason: Reason) -> Command {
        let mut c = Command::zeroed();
        c.id = f.id;
        c.verdict = verdict as u32;
        c.reason = reason as u32;
        c.dim = f.act_dim;
        c
    }

    #[test]
    fn the_first_frame_after_a_terminate_reports_who_ended_the_episode() {
        let mut p = Plant::new(EnvConfig::new(TaskId::PickCube, 5), 1).unwrap();
        p.reset(EpisodeEnd::None, Reason::None);
        let cases = [
            (Reason::OperatorSuccess, EpisodeEnd::Success, 1),
            (Reason::OperatorFailure, EpisodeEnd::Terminated, 1),
            (Reason::OperatorReset, EpisodeEnd::Truncated, 1),
            (Reason::WorkspaceExit, EpisodeEnd::Terminated, 1),
        ];
        for (reason, end, successes) in cases {
            // One step into the episode, then the watchdog ends it.
            let mut c = command(&p.frame, Verdict::Apply, Reason::None);
            c.source = Source::Intervention as u32;
            assert!(p.apply(&c).unwrap());
            assert_eq!(p.frame.id.step, 1);
            let episode = p.frame.id.episode;
            assert!(
                p.apply(&command(&p.frame, Verdict::Terminate, reason))
                    .unwrap()
            );
            let f = &p.frame;
            assert!(f.has(frame::FIRST));
            assert_eq!(f.id.episode, episode + 1);
            assert_eq!(EpisodeEnd::from_u32(f.prev_end), end, "{reason:?}");
            assert_eq!(Reason::from_u32(f.prev_reason), reason);
            assert_eq!(p.successes, successes, "{reason:?}");
        }
        assert_eq!(p.episodes, 5);
    }
}
