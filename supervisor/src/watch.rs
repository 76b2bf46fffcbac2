//! The progress watch: how far a run should have got by now, and who is stuck when it has
//! not. A pure core like `watchdog::Judge`: [`Watch::observe`] takes the time and an
//! [`Observation`] (the latest heartbeats' counters and which processes are alive) and
//! returns a [`Stuck`] verdict once the run stopped progressing; the supervisor's loop
//! (`launch::supervise`) only feeds it and ends the run with the verdict.
//!
//! Rules, checked in this order while every process is alive (a process that exited is the
//! restart logic's business, and every clock starts again once all are back):
//!
//! 1. **E-stop nobody can reset**: the watchdog reports a latched e-stop and the operator is
//!    automated (`rule`, `sim-*`, `none` never send a reset): stuck at once.
//! 2. **A silent role**: a process alive but without a new heartbeat for `stall_s`. When the
//!    silent one is the actor and the learner took no transition meanwhile, the actor is
//!    blocked on the full transition queue and the learner is named.
//! 3. **The learner** (`learner_stall_s`): the actor holds the lockstep step for updates that
//!    do not come (`waiting_on_learner`); transitions wait in the actor with no learner
//!    connected; the learner takes no transition while the actor sends; or, past warm-up, it
//!    makes no update while transitions keep arriving.
//! 4. **No environment step** for `stall_s` with every role alive and beating (a latched
//!    e-stop that a person can reset is not a stall: the progress line shows it).
//!
//! The defaults (300 s, 600 s) are far beyond any pause of a healthy run on a slow 2-core
//! machine (start-up, a checkpoint, IBRL's BC pre-training, warm-up without updates).

use std::fmt;
use std::time::Duration;

use shm_schema::config::RunConfig;
use shm_schema::{
    ActorCounters, LearnerCounters, Reason, Role, SimhostCounters, TeleopCounters, WatchdogCounters,
};

use crate::launch::Beats;

/// What the watch is told each supervision tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct Observation {
    /// Per role (`Role as usize`): pid and sequence number of its latest heartbeat.
    pub beat: [Option<(u32, u64)>; 5],
    /// Per role: its process is running.
    pub alive: [bool; 5],
    /// Counters summed over restarts (`Beats::totals`).
    pub simhost: SimhostCounters,
    pub teleop: TeleopCounters,
    pub actor: ActorCounters,
    pub learner: LearnerCounters,
    pub watchdog: WatchdogCounters,
}

impl Observation {
    /// `pids`: each role's running process (`None` while it is down).
    pub fn of(beats: &Beats, pids: [Option<u32>; 5]) -> Self {
        let mut beat = [None; 5];
        for r in Role::ALL {
            beat[r as usize] = beats.get(r).map(|h| (h.pid, h.seq));
        }
        let mut watchdog: WatchdogCounters = beats.totals();
        // A latch is the running watchdog's, not one of a watchdog that died with it.
        if beat[Role::Watchdog as usize].map(|b| b.0) != pids[Role::Watchdog as usize] {
            watchdog.e_stop_latched = 0;
        }
        Self {
            beat,
            alive: pids.map(|p| p.is_some()),
            simhost: beats.totals(),
            teleop: beats.totals(),
            actor: beats.totals(),
            learner: beats.totals(),
            watchdog,
        }
    }
}

/// The watch's limits, from `[supervisor]`, `[teleop]` and `[learner]`.
#[derive(Clone, Debug)]
pub struct Bounds {
    /// No env step, or a role without heartbeat, for this long: stuck (`None`: never).
    pub stall: Option<Duration>,
    /// The learner not consuming / not updating for this long: stuck (`None`: never).
    pub learner_stall: Option<Duration>,
    /// The operator's name, for the message.
    pub operator: String,
    /// Whether that operator can reset a latched e-stop.
    pub can_reset: bool,
    /// Transitions the learner stores before its first update.
    pub warmup: u64,
    /// `actor.max_update_lag`, for the message.
    pub max_update_lag: u64,
}

impl Bounds {
    pub fn of(cfg: &RunConfig) -> Self {
        let secs = |s: u64| (s > 0).then(|| Duration::from_secs(s));
        Self {
            stall: secs(cfg.supervisor.stall_s),
            learner_stall: secs(cfg.supervisor.learner_stall_s),
            operator: cfg.teleop.operator.clone(),
            can_reset: cfg.teleop.can_reset_e_stop(),
            // The learner's rule (learner::effective_warmup): one batch at least.
            warmup: cfg
                .learner
                .warmup
                .max(
                    cfg.agent
                        .get("batch_size")
                        .and_then(|v| v.as_integer())
                        .unwrap_or(0) as u64,
                )
                .max(1),
            max_update_lag: cfg.actor.max_update_lag,
        }
    }
}

/// The verdict: who is stuck and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Stuck {
    /// The stuck role; `None` for the control path as a whole.
    pub role: Option<Role>,
    pub why: String,
}

impl fmt::Display for Stuck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.role {
            Some(r) => write!(f, "{} is stuck: {}", r.name(), self.why),
            None => write!(
                f,
                "the control path (simhost, teleop, actor, watchdog) is stuck: {}",
                self.why
            ),
        }
    }
}

/// A value and when it last changed.
#[derive(Clone, Copy, Debug, Default)]
struct Mark<T> {
    value: T,
    since: Duration,
}

impl<T: PartialEq + Copy> Mark<T> {
    fn see(&mut self, v: T, now: Duration) {
        if self.value != v {
            *self = Mark {
                value: v,
                since: now,
            };
        }
    }
}

/// The e-stop latched now, from the watchdog's counters (`None` when there is none).
pub fn latched_e_stop(w: &WatchdogCounters) -> Option<Reason> {
    (w.e_stop_latched != 0).then(|| Reason::from_u32(w.e_stop_latched as u32))
}

/// What a latched e-stop's reason means, for messages.
pub fn e_stop_cause(why: Reason) -> &'static str {
    match why {
        Reason::MissedDeadline => {
            "missed deadlines in a row: a role of the control path stalled (the actor, or a \
             busy CPU)"
        }
        Reason::Operator => "the operator's e-stop request",
        _ => "see events.csv",
    }
}

/// The progress watch (see the module docs).
#[derive(Clone, Debug)]
pub struct Watch {
    bounds: Bounds,
    /// Since when every process has been alive.
    all_alive_since: Option<Duration>,
    beats: [Mark<Option<(u32, u64)>>; 5],
    steps: Mark<u64>,
    simhost_steps: Mark<u64>,
    received: Mark<u64>,
    /// The actor's transitions sent when the learner last took one.
    sent_at_received: u64,
    updates: Mark<u64>,
    /// Transitions received and stored when the learner last updated.
    at_update: (u64, u64),
    waiting: Mark<u64>,
}

impl Watch {
    pub fn new(bounds: Bounds) -> Self {
        Self {
            bounds,
            all_alive_since: None,
            beats: [Mark::default(); 5],
            steps: Mark::default(),
            simhost_steps: Mark::default(),
            received: Mark::default(),
            sent_at_received: 0,
            updates: Mark::default(),
            at_update: (0, 0),
            waiting: Mark::default(),
        }
    }

    /// Feeds one supervision tick; `now` counts from any fixed start (the run's).
    pub fn observe(&mut self, now: Duration, o: &Observation) -> Option<Stuck> {
        for r in Role::ALL {
            self.beats[r as usize].see(o.beat[r as usize], now);
        }
        self.steps.see(o.actor.steps, now);
        self.simhost_steps.see(o.simhost.steps, now);
        if o.learner.transitions_received != self.received.value {
            self.sent_at_received = o.actor.transitions_sent;
        }
        self.received.see(o.learner.transitions_received, now);
        if o.learner.updates != self.updates.value {
            self.at_update = (o.learner.transitions_received, o.learner.online_len);
        }
        self.updates.see(o.learner.updates, now);
        self.waiting.see(o.actor.waiting_on_learner, now);

        if !o.alive.iter().all(|&a| a) {
            self.all_alive_since = None;
            return None;
        }
        let alive_since = *self.all_alive_since.get_or_insert(now);
        // How long a value has stood still while every process was alive.
        let still = |since: Duration| now.saturating_sub(since.max(alive_since));
        let secs = |d: Duration| d.as_secs();

        // 1. An e-stop that nobody can reset.
        let latched = latched_e_stop(&o.watchdog);
        if let Some(why) = latched
            && !self.bounds.can_reset
        {
            return Some(Stuck {
                role: Some(Role::Watchdog),
                why: format!(
                    "an e-stop is latched ({}: {}) and operator `{}` cannot reset it (only the \
                     keyboard and gamepad operators send a reset), so the plant stays stopped",
                    why.name(),
                    e_stop_cause(why),
                    self.bounds.operator
                ),
            });
        }

        // 2. A process alive but silent.
        if let Some(bound) = self.bounds.stall {
            let silent = Role::ALL
                .into_iter()
                .map(|r| (r, still(self.beats[r as usize].since)))
                .filter(|&(_, d)| d >= bound)
                .max_by_key(|&(_, d)| d);
            if let Some((r, d)) = silent {
                let never = o.beat[r as usize].is_none();
                let beat = if never {
                    format!("has sent no heartbeat in {} s since it started", secs(d))
                } else {
                    format!("is alive but has sent no heartbeat for {} s", secs(d))
                };
                if r == Role::Actor && still(self.received.since) >= d {
                    return Some(Stuck {
                        role: Some(Role::Learner),
                        why: format!(
                            "not consuming transitions: it took none for {} s while the actor, \
                             blocked on the full transition queue, {beat} (actor sent {}, \
                             learner took {})",
                            secs(still(self.received.since)),
                            o.actor.transitions_sent,
                            o.learner.transitions_received
                        ),
                    });
                }
                return Some(Stuck {
                    role: Some(r),
                    why: format!("the process {beat}"),
                });
            }
        }

        // 3. The learner.
        if let Some(bound) = self.bounds.learner_stall {
            let waited = still(self.waiting.since);
            let no_update = still(self.updates.since);
            let no_take = still(self.received.since);
            let holding = self.waiting.value == ActorCounters::WAITING_FOR_UPDATES;
            let held = format!(
                "the actor has waited {} s for its updates (lockstep, more than \
                 actor.max_update_lag = {} behind)",
                secs(waited.min(no_update)),
                self.bounds.max_update_lag
            );
            if no_take >= bound && o.actor.transitions_sent > self.sent_at_received {
                let mut why = format!(
                    "not consuming transitions: it took none for {} s while the actor sent {}",
                    secs(no_take),
                    o.actor.transitions_sent - self.sent_at_received
                );
                if holding {
                    why += &format!("; {held}");
                }
                return Some(Stuck {
                    role: Some(Role::Learner),
                    why,
                });
            }
            if holding && waited >= bound && no_update >= bound {
                return Some(Stuck {
                    role: Some(Role::Learner),
                    why: format!(
                        "{held} and it made none in that time (at {} updates)",
                        o.learner.updates
                    ),
                });
            }
            if self.waiting.value == ActorCounters::WAITING_FOR_LEARNER
                && waited >= bound
                && no_take >= bound
            {
                return Some(Stuck {
                    role: Some(Role::Learner),
                    why: format!(
                        "not consuming transitions: they have waited in the actor for {} s \
                         with no learner connected to take them",
                        secs(waited.min(no_take))
                    ),
                });
            }
            let (taken, stored) = self.at_update;
            if no_update >= bound
                && stored.max(o.learner.online_len) >= self.bounds.warmup
                && o.learner.transitions_received > taken
                && no_take < bound
            {
                return Some(Stuck {
                    role: Some(Role::Learner),
                    why: format!(
                        "no update for {} s past warm-up ({} transitions stored) while it took \
                         {} new transitions",
                        secs(no_update),
                        o.learner.online_len,
                        o.learner.transitions_received - taken
                    ),
                });
            }
        }

        // 4. No environment step.
        if let Some(bound) = self.bounds.stall {
            let d = still(self.steps.since);
            // While the actor waits on the learner, the learner's bound applies (rule 3).
            if d >= bound && latched.is_none() && self.waiting.value == 0 {
                if still(self.simhost_steps.since) < bound {
                    return Some(Stuck {
                        role: Some(Role::Actor),
                        why: format!(
                            "it decided no step for {} s while simhost kept stepping (holds)",
                            secs(d)
                        ),
                    });
                }
                return Some(Stuck {
                    role: None,
                    why: format!(
                        "no environment step for {} s although every process is alive and \
                         beating (simhost steps {}, teleop steps {}, actor steps {}, watchdog \
                         commands {})",
                        secs(d),
                        o.simhost.steps,
                        o.teleop.steps,
                        o.actor.steps,
                        o.watchdog.commands
                    ),
                });
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds(operator: &str) -> Bounds {
        let mut c = RunConfig::default();
        c.teleop.operator = operator.into();
        c.supervisor.stall_s = 10;
        c.supervisor.learner_stall_s = 20;
        c.learner.warmup = 100;
        Bounds::of(&c)
    }

    /// A healthy run at tick `t`: every role beats, steps and updates advance.
    fn healthy(t: u64) -> Observation {
        let mut o = Observation {
            alive: [true; 5],
            ..Default::default()
        };
        for r in Role::ALL {
            o.beat[r as usize] = Some((100 + r as u32, t));
        }
        o.simhost.steps = 10 * t;
        o.teleop.steps = 10 * t;
        o.actor.steps = 10 * t;
        o.actor.transitions_sent = 10 * t;
        o.watchdog.commands = 10 * t;
        o.learner.transitions_received = 10 * t;
        o.learner.online_len = 10 * t;
        o.learner.updates = (10 * t).saturating_sub(100) * 2;
        o
    }

    /// Runs `f(t)` for t = 0..secs; the first verdict and when.
    fn run(w: &mut Watch, secs: u64, f: impl Fn(u64) -> Observation) -> Option<(u64, Stuck)> {
        (0..secs).find_map(|t| w.observe(Duration::from_secs(t), &f(t)).map(|s| (t, s)))
    }

    #[test]
    fn a_healthy_run_is_never_stuck() {
        let mut w = Watch::new(bounds("rule"));
        assert_eq!(run(&mut w, 1000, healthy), None);
        // Slow start: nothing at all (no heartbeat either) for most of the bound, then a
        // step every 3 s; warm-up (100 transitions, reached at 36 s) without updates.
        let mut w = Watch::new(bounds("rule"));
        let slow = |t: u64| {
            let mut o = healthy((t.saturating_sub(9)) / 3 + 1);
            if t < 9 {
                o = Observation {
                    alive: [true; 5],
                    ..Default::default()
                };
            }
            o.learner.updates = 0;
            o
        };
        assert_eq!(run(&mut w, 36, slow), None);
    }

    #[test]
    fn an_e_stop_no_operator_can_reset_stops_the_run_at_once() {
        for op in ["rule", "sim-ideal", "none"] {
            let mut w = Watch::new(bounds(op));
            let (t, s) = run(&mut w, 100, |t| {
                let mut o = healthy(t.min(30));
                if t >= 30 {
                    o.beat = healthy(t).beat;
                    o.watchdog.e_stop_latched = Reason::MissedDeadline as u64;
                }
                o
            })
            .unwrap();
            assert_eq!(t, 30, "{op}");
            assert_eq!(s.role, Some(Role::Watchdog));
            assert!(s.why.contains("missed_deadline"), "{}", s.why);
            assert!(s.why.contains(&format!("`{op}`")), "{}", s.why);
        }
        // A person can reset it: not a stall, however long it holds.
        let mut w = Watch::new(bounds("keyboard"));
        let latched = |t: u64| {
            let mut o = healthy(t.min(30));
            o.beat = healthy(t).beat;
            if t >= 30 {
                o.watchdog.e_stop_latched = Reason::Operator as u64;
            }
            o
        };
        assert_eq!(run(&mut w, 200, latched), None);
    }

    #[test]
    fn a_silent_role_is_named() {
        let mut w = Watch::new(bounds("rule"));
        let (t, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t);
            o.beat[Role::Teleop as usize] = Some((103, t.min(40)));
            o
        })
        .unwrap();
        assert_eq!((t, s.role), (50, Some(Role::Teleop)));
        assert!(s.why.contains("no heartbeat for 10 s"), "{}", s.why);
        // The actor blocked on a full queue: the learner that stopped taking is named.
        let mut w = Watch::new(bounds("rule"));
        let (_, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t.min(40));
            o.beat = healthy(t).beat;
            o.beat[Role::Actor as usize] = Some((102, t.min(40)));
            o
        })
        .unwrap();
        assert_eq!(s.role, Some(Role::Learner));
        assert!(s.why.contains("not consuming"), "{}", s.why);
    }

    #[test]
    fn the_actor_waiting_on_the_learner_beyond_the_bound_names_the_learner() {
        // Steps stop at 30 too, but while the actor waits on the learner the learner's
        // (longer) bound applies: a slow learner is not a stalled plant.
        let mut w = Watch::new(bounds("rule"));
        let (t, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t.min(30));
            o.beat = healthy(t).beat;
            if t >= 30 {
                o.actor.waiting_on_learner = ActorCounters::WAITING_FOR_UPDATES;
            }
            o
        })
        .unwrap();
        assert_eq!((t, s.role), (50, Some(Role::Learner)));
        assert!(s.why.contains("waited 20 s for its updates"), "{}", s.why);
        // Transitions queued in the actor with no learner connected.
        let mut w = Watch::new(bounds("rule"));
        let (t, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t);
            if t >= 30 {
                o.actor.waiting_on_learner = ActorCounters::WAITING_FOR_LEARNER;
                o.actor.transitions_sent = 300;
                o.learner.transitions_received = 300;
            }
            o
        })
        .unwrap();
        assert_eq!((t, s.role), (50, Some(Role::Learner)));
        assert!(s.why.contains("no learner connected"), "{}", s.why);
    }

    #[test]
    fn a_learner_that_takes_nothing_or_stops_updating_is_named() {
        let mut b = bounds("rule");
        b.stall = None;
        // Beats but takes nothing while the actor keeps sending.
        let mut w = Watch::new(b.clone());
        let (t, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t);
            o.learner.transitions_received = 10 * t.min(30);
            o
        })
        .unwrap();
        assert_eq!((t, s.role), (50, Some(Role::Learner)));
        assert!(s.why.contains("took none for 20 s"), "{}", s.why);
        // Takes transitions, past warm-up, but makes no update.
        let mut w = Watch::new(b.clone());
        let (t, s) = run(&mut w, 100, |t| {
            let mut o = healthy(t);
            o.learner.updates = healthy(t.min(30)).learner.updates;
            o
        })
        .unwrap();
        assert_eq!((t, s.role), (50, Some(Role::Learner)));
        assert!(
            s.why.contains("no update for 20 s past warm-up"),
            "{}",
            s.why
        );
        // Warm-up has no updates: not a stall.
        let mut w = Watch::new(b);
        let warm = |t: u64| {
            let mut o = healthy(t);
            o.learner.online_len = t.min(99);
            o.learner.updates = 0;
            o
        };
        assert_eq!(run(&mut w, 200, warm), None);
    }

    #[test]
    fn steps_that_stop_while_everyone_beats_are_a_stall_and_restarts_restart_the_clock() {
        let mut w = Watch::new(bounds("rule"));
        let frozen = |t: u64| {
            let mut o = healthy(t.min(30));
            o.beat = healthy(t).beat;
            o
        };
        let (t, s) = run(&mut w, 100, frozen).unwrap();
        assert_eq!((t, s.role), (40, None));
        assert!(s.why.contains("no environment step for 10 s"), "{}", s.why);
        // The plant holds on its own while the actor decides nothing: the actor.
        let mut w = Watch::new(bounds("rule"));
        let (_, s) = run(&mut w, 100, |t| {
            let mut o = frozen(t);
            o.simhost.steps = 10 * t;
            o
        })
        .unwrap();
        assert_eq!(s.role, Some(Role::Actor));
        // A process restarting (not alive for a tick) starts every clock again.
        let mut w = Watch::new(bounds("rule"));
        let restarting = |t: u64| {
            let mut o = frozen(t);
            if t == 35 {
                o.alive[Role::Actor as usize] = false;
            }
            o
        };
        let (t, _) = run(&mut w, 100, restarting).unwrap();
        assert_eq!(t, 46);
    }
}
