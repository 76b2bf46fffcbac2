//! The lifecycle every gains process shares: arguments, the run's config, logging to
//! `<run>/logs/<role>.log`, a stop flag set by SIGINT / SIGTERM, and heartbeats.
//!
//! Each role is a library function `run::<S>(&RoleCtx)`, so the same loop runs as a process
//! (`shm_schema::Ipc`, through [`main`]) or as a thread beside the others (`local::Service`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;

use crate::config::RunConfig;
use crate::{Bus, Channel, Heartbeat, Role, RoleCounters, SchemaError, now_ns};

/// What a role needs to run: its run directory, the resolved config and the stop flag.
#[derive(Clone)]
pub struct RoleCtx {
    pub role: Role,
    pub run_dir: PathBuf,
    pub cfg: RunConfig,
    pub stop: Arc<AtomicBool>,
}

impl RoleCtx {
    pub fn new(role: Role, run_dir: &Path, cfg: RunConfig, stop: Arc<AtomicBool>) -> Self {
        Self {
            role,
            run_dir: run_dir.to_path_buf(),
            cfg,
            stop,
        }
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Opens this role's view of the run's channels.
    pub fn bus<S: Service>(&self) -> Result<Bus<S>, SchemaError> {
        Bus::new(&self.cfg.run.prefix, self.role.name())
    }
}

/// Publishes the role's heartbeat at most every `period`, with its counters.
pub struct HeartbeatSender<S: Service> {
    publisher: Publisher<S, Heartbeat, ()>,
    watchdog: Notifier<S>,
    beat: Heartbeat,
    period_ns: u64,
    last_ns: u64,
}

impl<S: Service> HeartbeatSender<S> {
    pub const PERIOD: Duration = Duration::from_millis(100);

    pub fn new(bus: &Bus<S>, role: Role, run: u64) -> Result<Self, SchemaError> {
        let mut beat = Heartbeat::zeroed();
        beat.role = role as u32;
        beat.pid = std::process::id();
        beat.run = run;
        Ok(Self {
            publisher: bus.publisher(Channel::Heartbeat)?,
            watchdog: bus.notifier(Role::Watchdog)?,
            beat,
            period_ns: Self::PERIOD.as_nanos() as u64,
            last_ns: 0,
        })
    }

    /// This role's counters in the next beat, to write in place.
    pub fn counters<C: RoleCounters>(&mut self) -> &mut C {
        debug_assert_eq!(self.beat.role, C::ROLE as u32, "counters of another role");
        C::in_slots(&mut self.beat.counters)
    }

    /// Sends when a period has passed since the last beat (cheap to call every loop).
    pub fn tick(&mut self) -> Result<(), SchemaError> {
        let now = now_ns();
        if now.saturating_sub(self.last_ns) < self.period_ns {
            return Ok(());
        }
        self.send_now(now)
    }

    pub fn send_now(&mut self, now: u64) -> Result<(), SchemaError> {
        self.last_ns = now;
        self.beat.seq += 1;
        self.beat.t_ns = now;
        self.publisher
            .send_copy(self.beat)
            .map_err(|e| SchemaError::Ipc(format!("heartbeat: {e:?}")))?;
        // The watchdog waits on its own wake-up; a missing watchdog is not our error.
        let _ = self.watchdog.notify();
        Ok(())
    }
}

/// Exit status of a role that failed in a way no restart can mend (a [`Fatal`] error): the
/// supervisor stops the run at once with the role's last error line instead of restarting it.
pub const EXIT_FATAL: i32 = 3;

/// An error that restarting the role would only repeat (e.g. a learner whose run has made
/// progress but whose checkpoint is gone): [`main`] exits with [`EXIT_FATAL`].
#[derive(Debug)]
pub struct Fatal(pub String);

impl std::fmt::Display for Fatal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Fatal {}

/// `main` of a role's process: `<binary> --run DIR`. Loads `DIR/config.toml`, logs to
/// `DIR/logs/<role>.log`, turns SIGINT / SIGTERM into the stop flag, runs the role, and
/// exits non-zero (with the error in the log and on stderr) if it fails: [`EXIT_FATAL`] for
/// a [`Fatal`] error, 1 for any other.
pub fn main(role: Role, run: fn(&RoleCtx) -> anyhow::Result<()>) -> ! {
    let code = match main_inner(role, run) {
        Ok(()) => 0,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("gains-{}: {e:#}", role.name());
            if e.downcast_ref::<Fatal>().is_some() {
                EXIT_FATAL
            } else {
                1
            }
        }
    };
    std::process::exit(code)
}

fn main_inner(role: Role, run: fn(&RoleCtx) -> anyhow::Result<()>) -> anyhow::Result<()> {
    use anyhow::Context;
    let mut args = std::env::args().skip(1);
    let mut run_dir = None;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--run" => run_dir = args.next().map(PathBuf::from),
            other => anyhow::bail!("unknown argument {other:?}; usage: --run DIR"),
        }
    }
    let run_dir = run_dir.context("missing --run DIR")?;
    let cfg = RunConfig::load(&run_dir.join("config.toml"))?;
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let log_path = logs.join(format!("{}.log", role.name()));
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    tracing_subscriber::fmt()
        .with_writer(std::sync::Mutex::new(file))
        .with_ansi(false)
        .init();
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    tracing::info!(pid = std::process::id(), "started");
    let ctx = RoleCtx::new(role, &run_dir, cfg, stop);
    let r = run(&ctx);
    tracing::info!(ok = r.is_ok(), "stopped");
    r
}

/// Set (to "1") by the supervisor in the environment of the roles it pins to the control
/// core of split placement: there, yielding the core hands it to another control role.
pub const CONTROL_CORE_ENV: &str = "GAINS_CONTROL_CORE";

/// Whether this process runs on split placement's control core ([`CONTROL_CORE_ENV`]).
pub fn on_control_core() -> bool {
    std::env::var_os(CONTROL_CORE_ENV).is_some_and(|v| v == "1")
}

/// Latency samples of a benchmark run (`[run] record_latency`): preallocated once, so the
/// control loop never allocates; samples past the capacity are counted, not stored. Written
/// at stop as little-endian u64 nanoseconds.
pub struct LatencyLog {
    samples: Vec<u64>,
    dropped: u64,
}

impl LatencyLog {
    /// `None` unless the run records latency.
    pub fn new(cfg: &RunConfig, capacity: usize) -> Option<Self> {
        cfg.run.record_latency.then(|| Self {
            samples: Vec::with_capacity(capacity),
            dropped: 0,
        })
    }

    #[inline]
    pub fn record(&mut self, ns: u64) {
        if self.samples.len() < self.samples.capacity() {
            self.samples.push(ns);
        } else {
            self.dropped += 1;
        }
    }

    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let bytes: Vec<u8> = self.samples.iter().flat_map(|s| s.to_le_bytes()).collect();
        std::fs::write(path, bytes)?;
        if self.dropped > 0 {
            tracing::warn!(dropped = self.dropped, "latency samples past the capacity");
        }
        Ok(())
    }

    /// Reads a file written by [`LatencyLog::write`].
    pub fn read(path: &Path) -> std::io::Result<Vec<u64>> {
        let b = std::fs::read(path)?;
        Ok(b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }
}
