//! The lockstep chain of the roles' cores in one thread: simhost's [`Plant`], teleop's
//! [`Teleop`], the actor's [`Actor`] and the watchdog's [`Judge`], the same cores the role
//! processes run, built by the same constructors and driven in the order the lockstep runtime
//! wakes them (frame -> teleop -> actor -> watchdog -> plant). `train --in-process` runs on
//! it, so its transition labels, the N_interv rule, the safety rules and the violation's
//! reward are the processes' own code, not a second copy.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use shm_schema::config::{Mode, RunConfig};
use shm_schema::process::RoleCtx;
use shm_schema::{ActionMsg, Command, Frame, Role, TransitionMsg, Verdict};

use actor::Actor;
use simhost::process::Plant;
use teleop::Teleop;
use watchdog::{EventLog, Judge};

/// One answered frame.
#[derive(Clone, Copy, Debug)]
pub struct Cycle {
    /// The frame that was answered.
    pub frame: Frame,
    /// The actor's message for it (the policy's action, the operator's if intervening).
    pub action: ActionMsg,
    /// What the watchdog sent the plant.
    pub command: Command,
    /// Whether the plant stepped its environment (an applied or a held live step; not a
    /// reset).
    pub stepped: bool,
}

pub struct Chain {
    pub plant: Plant,
    pub teleop: Teleop,
    pub actor: Actor,
    pub judge: Judge,
    events: EventLog,
    /// The watchdog's clock: lockstep judges no deadlines, so it only orders the events.
    now: u64,
}

/// Where a chain starts: an episode's first frame, and what came before it. A chain built at
/// an episode start is a function of this alone, which makes the in-process trainer's
/// resume points exact (`inprocess::train`).
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Start {
    /// The episode the plant starts (its index in the env's seed sequence).
    pub episode: u64,
    /// How the previous episode ended (`EpisodeEnd`, `Reason` as numbers), as its first
    /// frame reports.
    pub prev_end: u32,
    pub prev_reason: u32,
    /// The plant's counters so far.
    pub steps: u64,
    pub episodes: u64,
    pub holds: u64,
    pub successes: u64,
    /// The watchdog's event clock so far.
    pub now: u64,
    /// Mixed into the simulated operator's seed, so each start draws a stream of its own.
    pub salt: u64,
}

impl Chain {
    /// The cores `cfg` describes (lockstep only), writing `events.csv` and `operator.csv`
    /// into `run_dir` as the watchdog and teleop processes do.
    pub fn new(cfg: &RunConfig, run_dir: &Path) -> Result<Self> {
        Self::starting(cfg, run_dir, None)
    }

    /// [`Chain::new`] at `start` instead of the run's first episode: fresh cores, the plant at
    /// the start of episode `start.episode`.
    pub fn at(cfg: &RunConfig, run_dir: &Path, start: &Start) -> Result<Self> {
        Self::starting(cfg, run_dir, Some(start))
    }

    /// Where the chain stands, if the plant holds an episode's first frame.
    pub fn start(&self, salt: u64) -> Option<Start> {
        let f = &self.plant.frame;
        f.has(shm_schema::frame::FIRST).then_some(Start {
            episode: f.id.episode,
            prev_end: f.prev_end,
            prev_reason: f.prev_reason,
            steps: self.plant.steps,
            episodes: self.plant.episodes,
            holds: self.plant.holds,
            successes: self.plant.successes,
            now: self.now,
            salt,
        })
    }

    fn starting(cfg: &RunConfig, run_dir: &Path, start: Option<&Start>) -> Result<Self> {
        if cfg.run.mode != Mode::Lockstep {
            bail!("the in-process chain runs lockstep only (real time needs the processes)");
        }
        let ctx = |role| RoleCtx::new(role, run_dir, cfg.clone(), Arc::new(AtomicBool::new(false)));
        let mut plant = simhost::process::plant_for(&cfg.run)?;
        // The operator's seed is the run's (teleop reads `[run] seed`), salted per start.
        let mut tcfg = cfg.clone();
        tcfg.run.seed ^= start.map_or(0, |s| s.salt.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let teleop = teleop::teleop_for(&RoleCtx::new(
            Role::Teleop,
            run_dir,
            tcfg,
            Arc::new(AtomicBool::new(false)),
        ))?;
        if teleop.interactive() {
            bail!(
                "operator {:?} is a person: it needs real time and the processes (drop \
                 --in-process)",
                cfg.teleop.operator
            );
        }
        let actor = actor::actor_for(&ctx(Role::Actor))?;
        let task: simhost::TaskId = cfg.run.task.parse().map_err(anyhow::Error::msg)?;
        let judge = Judge::new(task.spec(), &cfg.watchdog, cfg.run.mode);
        let events = EventLog::open(&run_dir.join("events.csv"))?;
        match start {
            None => {
                plant.reset(shm_schema::EpisodeEnd::None, shm_schema::Reason::None);
            }
            Some(s) => {
                plant.env.set_next_episode(s.episode);
                plant.reset(
                    shm_schema::EpisodeEnd::from_u32(s.prev_end),
                    shm_schema::Reason::from_u32(s.prev_reason),
                );
                (plant.steps, plant.episodes) = (s.steps, s.episodes);
                (plant.holds, plant.successes) = (s.holds, s.successes);
            }
        }
        Ok(Self {
            plant,
            teleop,
            actor,
            judge,
            events,
            now: start.map_or(0, |s| s.now),
        })
    }

    /// Answers the plant's current frame: teleop decides, the actor acts (appending the
    /// transitions it finished to `out`), the watchdog judges, the plant applies.
    pub fn cycle(&mut self, out: &mut VecDeque<TransitionMsg>) -> Result<Cycle> {
        let f = self.plant.frame;
        self.now += 1;
        let iv = *self.teleop.on_frame(&f);
        let action = self.actor.on_frame(&f, Some(&iv), out)?;
        self.judge.on_frame(&f, self.now);
        // A fault reset of a stopped plant (no automated operator sends one in lockstep).
        if let Some(c) = self.judge.on_intervention(&iv, self.now) {
            self.plant.apply(&c)?;
        }
        let command = self
            .judge
            .on_action(&action, self.now)
            .context("the watchdog left a lockstep frame unanswered")?;
        let (teleop, events) = (&mut self.teleop, &mut self.events);
        let mut io = Ok(());
        self.judge.drain_events(|e| {
            teleop.on_event(e);
            if io.is_ok() {
                io = events.write(e);
            }
        });
        io.context("writing events.csv")?;
        if command.verdict == Verdict::EStop as u32 {
            bail!(
                "the watchdog latched an e-stop ({:?}) and no operator of an in-process run \
                 can reset it: stopping instead of waiting forever",
                shm_schema::Reason::from_u32(command.reason)
            );
        }
        let steps = self.plant.steps;
        if !self.plant.apply(&command)? {
            bail!("the plant refused the watchdog's command for its own frame");
        }
        Ok(Cycle {
            frame: f,
            action,
            command,
            stepped: self.plant.steps > steps,
        })
    }

    /// Writes what is buffered (`events.csv`).
    pub fn flush(&mut self) -> Result<()> {
        self.events.flush().context("writing events.csv")
    }
}
