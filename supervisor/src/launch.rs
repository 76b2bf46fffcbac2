//! The supervisor: launches the five processes of a run from one config, reaps them at once,
//! restarts a crashed one with backoff (at most `max_restarts` per window, then stops the
//! run cleanly), cleans the shared memory of dead runs at start, stops with the ladder
//! SIGINT → SIGTERM → SIGKILL, and prints live progress from the heartbeats. It never sits
//! on the control path.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use shm_schema::config::{CpuPlacement, Mode, RunConfig};
use shm_schema::{
    ActorCounters, Bus, Channel, Heartbeat, LearnerCounters, Role, RoleCounters, WatchdogCounters,
};

/// Start order: consumers first, so the first frame finds everyone listening.
pub const START_ORDER: [Role; 5] = [
    Role::Learner,
    Role::Watchdog,
    Role::Teleop,
    Role::Actor,
    Role::Simhost,
];

/// Where the role binaries live: beside the running `gains` (cargo puts them together).
pub fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the gains binary")?;
    Ok(exe
        .parent()
        .context("gains has no parent folder")?
        .to_path_buf())
}

pub fn role_binary(dir: &Path, role: Role) -> Result<PathBuf> {
    let p = dir.join(format!("gains-{}", role.name()));
    if !p.exists() {
        bail!(
            "{} is missing: build every process with `cargo build --release --workspace --bins` \
             (scripts/gains does)",
            p.display()
        );
    }
    Ok(p)
}

struct Proc {
    role: Role,
    child: Option<Child>,
    restarts: VecDeque<Instant>,
    next_start: Option<Instant>,
    starts: u32,
}

/// The latest heartbeat per role, and counters carried over from earlier lifetimes of a
/// restarted process (its counters start from 0 again).
#[derive(Clone, Copy, Default)]
pub struct Beats {
    pub last: [Option<Heartbeat>; 5],
    carried: [[u64; shm_schema::counters::HEARTBEAT_COUNTERS]; 5],
}

impl Beats {
    /// Takes every heartbeat of run `run` waiting in `sub`.
    fn drain(
        &mut self,
        sub: &iceoryx2::port::subscriber::Subscriber<shm_schema::Ipc, Heartbeat, ()>,
        run: u64,
    ) -> Result<()> {
        while let Some(h) = sub.receive()? {
            if h.run == run {
                self.update(&h);
            }
        }
        Ok(())
    }

    pub fn get(&self, r: Role) -> Option<&Heartbeat> {
        self.last[r as usize].as_ref()
    }

    /// A role's counters summed over its lifetimes in this run (levels: the latest value).
    pub fn totals<C: RoleCounters>(&self) -> C {
        let k = C::ROLE as usize;
        let mut slots = self.carried[k];
        if let Some(h) = &self.last[k] {
            for (s, v) in slots.iter_mut().zip(h.counters) {
                *s += v;
            }
        }
        C::from_slots(&slots)
    }

    pub fn update(&mut self, h: &Heartbeat) {
        let Some(r) = Role::from_u32(h.role) else {
            return;
        };
        let k = r as usize;
        if let Some(old) = self.last[k]
            && old.pid != h.pid
        {
            // Levels (`RoleCounters::LEVELS`) are not summed over restarts.
            let levels = shm_schema::counter_levels(r);
            for ((c, v), level) in self.carried[k].iter_mut().zip(old.counters).zip(levels) {
                if !level {
                    *c += v;
                }
            }
        }
        self.last[k] = Some(*h);
    }
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct RunSummary {
    pub env_steps: u64,
    pub episodes: u64,
    pub successes: u64,
    pub intervention_ratio: f64,
    pub updates: u64,
    pub transitions_sent: u64,
    pub transitions_received: u64,
    /// Transitions in the learner's online buffer (survives learner restarts).
    pub transitions_stored: u64,
    pub violations: u64,
    pub vetoes: u64,
    pub segments_refused: u64,
    pub restarts: Vec<(String, u32)>,
    /// CPUs of the control path and the learner (split placement), `null` when shared.
    pub placement: Option<Placement>,
    pub wall_s: f64,
    pub stopped_because: String,
    /// Environment steps the run had before this session (`gains train --resume`).
    pub resumed_from_steps: u64,
}

/// A supervision-tick callback: the latest heartbeats, and the pid of each role's process.
pub type TickFn = dyn FnMut(&Beats, &mut dyn FnMut(Role) -> Option<u32>);

/// Where the supervisor's live progress lines go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    Off,
    Terminal,
    /// `logs/supervisor.log` only: a keyboard operator's screen owns the terminal.
    Log,
}

/// Options of one supervised run.
pub struct Supervise {
    pub run_dir: PathBuf,
    pub cfg: RunConfig,
    pub bin_dir: PathBuf,
    pub progress: Progress,
    /// Set by Ctrl-C (or a test) to stop the run.
    pub stop: Arc<AtomicBool>,
    /// Called on every supervision tick (tests kill processes from here).
    pub on_tick: Option<Box<TickFn>>,
    /// Environment steps a resumed run's checkpoint already holds: the run ends when these
    /// and this session's reach `[run] steps`.
    pub steps_done: u64,
}

/// CPUs process `pid` may run on (0 = this one), ascending.
fn cpus_of(pid: i32) -> Result<Vec<usize>> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity fills it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { libc::sched_getaffinity(pid, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        bail!(
            "sched_getaffinity({pid}): {}",
            std::io::Error::last_os_error()
        );
    }
    Ok((0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect())
}

/// CPUs the supervisor itself may run on (its affinity mask), ascending.
pub fn allowed_cpus() -> Result<Vec<usize>> {
    cpus_of(0)
}

/// Where the roles run under split placement.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Placement {
    /// simhost, actor, teleop, watchdog.
    pub control: Vec<usize>,
    pub learner: Vec<usize>,
}

impl Placement {
    fn cpus(&self, role: Role) -> &[usize] {
        if role == Role::Learner {
            &self.learner
        } else {
            &self.control
        }
    }
}

/// Resolves `[supervisor] cpu_placement` against the CPUs this process may use: `None` when
/// processes are not pinned. Split needs two CPUs; auto splits only in real-time mode (in
/// lockstep the chain is sequential anyway and the learner is better off with every core).
pub fn placement(cfg: &RunConfig, allowed: &[usize]) -> Result<Option<Placement>> {
    let sc = &cfg.supervisor;
    let split = match sc.cpu_placement {
        CpuPlacement::Shared => return Ok(None),
        CpuPlacement::Split => true,
        CpuPlacement::Auto => cfg.run.mode == Mode::Realtime && allowed.len() >= 2,
    };
    if !split {
        return Ok(None);
    }
    let fmt = |v: &[usize]| format!("{v:?}");
    let check = |what: &str, v: &[usize]| -> Result<()> {
        if let Some(c) = v.iter().find(|c| !allowed.contains(c)) {
            bail!(
                "[supervisor] {what} names CPU {c}, but this process may only use CPUs {}",
                fmt(allowed)
            );
        }
        Ok(())
    };
    check("control_cpus", &sc.control_cpus)?;
    check("learner_cpus", &sc.learner_cpus)?;
    let control = if sc.control_cpus.is_empty() {
        allowed.last().map(|&c| vec![c]).unwrap_or_default()
    } else {
        sc.control_cpus.clone()
    };
    let learner = if sc.learner_cpus.is_empty() {
        allowed
            .iter()
            .copied()
            .filter(|c| !control.contains(c))
            .collect()
    } else {
        sc.learner_cpus.clone()
    };
    if control.is_empty() || learner.is_empty() {
        bail!(
            "cpu_placement = \"split\" needs CPUs for both the control path and the learner \
             (control {}, learner {}; this process may use CPUs {})",
            fmt(&control),
            fmt(&learner),
            fmt(allowed)
        );
    }
    if let Some(c) = control.iter().find(|c| learner.contains(c)) {
        bail!(
            "[supervisor] control_cpus {} and learner_cpus {} share CPU {c}: split placement \
             keeps them apart (use cpu_placement = \"shared\" to let them mix)",
            fmt(&control),
            fmt(&learner)
        );
    }
    Ok(Some(Placement { control, learner }))
}

fn spawn(
    bin_dir: &Path,
    run_dir: &Path,
    role: Role,
    nice: i32,
    cpus: Option<&[usize]>,
    expect_checkpoint: bool,
) -> Result<Child> {
    let bin = role_binary(bin_dir, role)?;
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let out = crate::runfolder::open_nofollow(&logs.join(format!("{}.stderr", role.name())), true)?;
    let mut cmd = Command::new(&bin);
    if role == Role::Learner && expect_checkpoint {
        // The run has made progress: a learner without its checkpoint must not start over.
        cmd.env(learner::EXPECT_CHECKPOINT_ENV, "1");
    }
    cmd.arg("--run")
        .arg(run_dir)
        // Whom a keyboard operator's quit key signals (raw mode turns Ctrl-C into a key).
        .env("GAINS_SUPERVISOR_PID", std::process::id().to_string())
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out);
    // SAFETY: a zeroed cpu_set_t is a valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    if let Some(cpus) = cpus {
        for &c in cpus {
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        // candle's pool would otherwise size itself by the machine, not by the mask.
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            cmd.env("RAYON_NUM_THREADS", cpus.len().to_string());
        }
    }
    if cpus.is_some() && role != Role::Learner {
        cmd.env(shm_schema::process::CONTROL_CORE_ENV, "1");
    }
    let pin = cpus.is_some();
    // A supervisor killed outright takes its children with it (no orphans holding the run).
    // SAFETY: prctl is async-signal-safe and touches only the forked child.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            if nice != 0 {
                // The control path wakes up ahead of a busy learner on a shared core.
                libc::setpriority(libc::PRIO_PROCESS, 0, nice);
            }
            if pin && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {}", bin.display()))
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

/// Stops children in order with SIGINT, then SIGTERM, then SIGKILL, reaping each.
fn stop_ladder(procs: &mut [Proc]) {
    for (sig, wait) in [
        (libc::SIGINT, Duration::from_secs(10)),
        (libc::SIGTERM, Duration::from_secs(3)),
        (libc::SIGKILL, Duration::from_secs(3)),
    ] {
        for p in procs.iter() {
            if let Some(c) = &p.child {
                signal(c, sig);
            }
        }
        let t0 = Instant::now();
        while t0.elapsed() < wait {
            let mut alive = false;
            for p in procs.iter_mut() {
                if let Some(c) = &mut p.child {
                    match c.try_wait() {
                        Ok(Some(_)) | Err(_) => p.child = None,
                        Ok(None) => alive = true,
                    }
                }
            }
            if !alive {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Runs a whole training run to `cfg.run.steps` environment steps (or until stopped).
pub fn supervise(mut s: Supervise) -> Result<RunSummary> {
    let placement = placement(&s.cfg, &allowed_cpus()?)?;
    let cleaned = shm_schema::clean_stale()?;
    std::fs::create_dir_all(s.run_dir.join("logs"))?;
    if let Some(pl) = &placement {
        tracing_line(
            &s.run_dir,
            &format!(
                "split placement: simhost, actor, teleop, watchdog on CPUs {:?}, learner on {:?}",
                pl.control, pl.learner
            ),
        );
    }
    if cleaned > 0 {
        s.say(&format!(
            "cleaned the shared memory of {cleaned} dead node(s) from an earlier run"
        ));
    }
    crate::runfolder::write_nofollow(&s.run_dir.join("config.toml"), s.cfg.to_toml())?;
    // A checkpoint on disk, or one seen written: from then on a learner must resume from it.
    let mut checkpointed = s
        .run_dir
        .join("checkpoints")
        .join("latest.safetensors")
        .exists();
    for r in START_ORDER {
        role_binary(&s.bin_dir, r)?;
    }
    let bus = Bus::<shm_schema::Ipc>::new(&s.cfg.run.prefix, "supervisor")?;
    for r in bus.repaired() {
        tracing_line(&s.run_dir, r);
        if s.progress == Progress::Terminal {
            eprintln!("gains: {r}");
        }
    }
    let beats_sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat)?;
    let sc = s.cfg.supervisor.clone();
    let window = Duration::from_secs(sc.restart_window_s);
    let mut procs: Vec<Proc> = START_ORDER
        .iter()
        .map(|&role| Proc {
            role,
            child: None,
            restarts: VecDeque::new(),
            next_start: Some(Instant::now()),
            starts: 0,
        })
        .collect();
    let t0 = Instant::now();
    let mut beats = Beats::default();
    let mut last_print = Instant::now();
    let stopped_because;
    let mut failed: Option<String> = None;
    // Ends a run that stops progressing (crate::watch).
    let mut watch = crate::watch::Watch::new(crate::watch::Bounds::of(&s.cfg));
    let mut latched = None;
    loop {
        // Start (or restart) what is due.
        for p in procs.iter_mut() {
            if p.child.is_none()
                && let Some(at) = p.next_start
                && Instant::now() >= at
            {
                let nice = if p.role == Role::Learner {
                    s.cfg.supervisor.learner_nice
                } else {
                    0
                };
                let cpus = placement.as_ref().map(|pl| pl.cpus(p.role));
                p.child = Some(spawn(
                    &s.bin_dir,
                    &s.run_dir,
                    p.role,
                    nice,
                    cpus,
                    checkpointed,
                )?);
                p.starts += 1;
                p.next_start = None;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
        beats.drain(&beats_sub, s.cfg.run.run_id)?;
        checkpointed |= beats.totals::<LearnerCounters>().checkpoints > 0;
        // Reap at once: a zombie keeps its node lock and looks alive to iceoryx2.
        for p in procs.iter_mut() {
            let Some(c) = &mut p.child else { continue };
            if let Some(status) = c.try_wait()? {
                p.child = None;
                let now = Instant::now();
                while p.restarts.front().is_some_and(|t| now - *t > window) {
                    p.restarts.pop_front();
                }
                tracing_line(
                    &s.run_dir,
                    &format!(
                        "{} exited ({status}); restarts in window {}",
                        p.role.name(),
                        p.restarts.len()
                    ),
                );
                if s.progress == Progress::Terminal {
                    eprintln!("gains: {} exited ({status})", p.role.name());
                }
                if status.code() == Some(shm_schema::process::EXIT_FATAL) {
                    // Restarting cannot help (the role said so): stop with its reason.
                    failed = Some(format!(
                        "{} cannot continue: {}",
                        p.role.name(),
                        last_error(&s.run_dir, p.role)
                    ));
                } else if p.restarts.len() as u32 >= sc.max_restarts {
                    failed = Some(format!(
                        "{} crashed {} times within {} s",
                        p.role.name(),
                        p.restarts.len() + 1,
                        sc.restart_window_s
                    ));
                } else {
                    let backoff = sc.backoff_ms << p.restarts.len().min(10);
                    p.restarts.push_back(now);
                    p.next_start = Some(now + Duration::from_millis(backoff));
                    // The dead node's resources go now, before its successor opens them.
                    let _ = shm_schema::clean_stale();
                }
            }
        }
        if let Some(f) = &failed {
            stopped_because = format!("failed: {f}");
            break;
        }
        let pids = std::array::from_fn(|k| {
            procs
                .iter()
                .find(|p| p.role as usize == k)
                .and_then(|p| p.child.as_ref().map(|c| c.id()))
        });
        let seen = crate::watch::Observation::of(&beats, pids);
        // A latched e-stop is said at once, not only on the next progress line.
        let now_latched = crate::watch::latched_e_stop(&seen.watchdog);
        if now_latched != latched {
            latched = now_latched;
            let line = match latched {
                Some(why) => format!(
                    "E-STOP latched ({}: {})",
                    why.name(),
                    crate::watch::e_stop_cause(why)
                ),
                None => "e-stop reset".into(),
            };
            tracing_line(&s.run_dir, &line);
            if s.progress == Progress::Terminal {
                eprintln!("gains: {line}");
            }
        }
        if let Some(stuck) = watch.observe(t0.elapsed(), &seen) {
            tracing_line(&s.run_dir, &format!("progress watch: {stuck}"));
            stopped_because = format!("stuck: {stuck}");
            failed = Some(stuck.to_string());
            break;
        }
        if let Some(cb) = s.on_tick.as_mut() {
            let mut pid_of = |r: Role| {
                procs
                    .iter()
                    .find(|p| p.role == r)
                    .and_then(|p| p.child.as_ref().map(|c| c.id()))
            };
            cb(&beats, &mut pid_of);
        }
        let steps = beats.totals::<ActorCounters>().steps;
        if s.progress != Progress::Off && last_print.elapsed() >= Duration::from_secs(2) {
            last_print = Instant::now();
            s.say(&progress_line(&beats, t0.elapsed().as_secs_f64()));
        }
        if s.steps_done + steps >= s.cfg.run.steps {
            stopped_because = "steps reached".into();
            break;
        }
        if s.stop.load(Ordering::Relaxed) {
            stopped_because = "stopped".into();
            break;
        }
    }
    // Plant and actor first, so the learner gets the last transitions before it stops.
    let (mut front, mut back): (Vec<Proc>, Vec<Proc>) =
        procs.into_iter().partition(|p| p.role != Role::Learner);
    stop_ladder(&mut front);
    stop_ladder(&mut back);
    // Final counters from the last heartbeats.
    beats.drain(&beats_sub, s.cfg.run.run_id)?;
    let restarts = front
        .iter()
        .chain(back.iter())
        .map(|p| (p.role.name().to_string(), p.starts.saturating_sub(1)))
        .collect();
    let actor = beats.totals::<ActorCounters>();
    let learner = beats.totals::<LearnerCounters>();
    let watchdog = beats.totals::<WatchdogCounters>();
    let summary = RunSummary {
        env_steps: actor.steps,
        episodes: actor.episodes,
        successes: actor.successes,
        intervention_ratio: actor.intervention_steps as f64 / actor.steps.max(1) as f64,
        updates: learner.updates,
        transitions_sent: actor.transitions_sent,
        transitions_received: learner.transitions_received,
        transitions_stored: learner.online_len,
        violations: watchdog.violations,
        vetoes: watchdog.vetoes,
        segments_refused: watchdog.segments_refused,
        restarts,
        placement,
        wall_s: t0.elapsed().as_secs_f64(),
        stopped_because,
        resumed_from_steps: s.steps_done,
    };
    crate::runfolder::write_nofollow(
        &s.run_dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    if let Some(f) = failed {
        bail!(
            "run stopped: {f} (everything written so far is kept; see {}/logs and \
             summary.json)",
            s.run_dir.display()
        );
    }
    Ok(summary)
}

fn tracing_line(run_dir: &Path, msg: &str) {
    use std::io::Write;
    if let Ok(mut f) =
        crate::runfolder::open_nofollow(&run_dir.join("logs").join("supervisor.log"), true)
    {
        let _ = writeln!(f, "{} {msg}", shm_schema::now_ns());
    }
}

/// The last line a role wrote to `logs/<role>.stderr` (its error, when it failed).
fn last_error(run_dir: &Path, role: Role) -> String {
    let path = run_dir.join("logs").join(format!("{}.stderr", role.name()));
    std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(String::from)
        })
        .unwrap_or_else(|| format!("see {}", path.display()))
}

impl Supervise {
    fn say(&self, line: &str) {
        match self.progress {
            Progress::Off => {}
            Progress::Terminal => println!("{line}"),
            Progress::Log => tracing_line(&self.run_dir, line),
        }
    }
}

pub fn progress_line(b: &Beats, wall_s: f64) -> String {
    let actor = b.totals::<ActorCounters>();
    let learner = b.totals::<LearnerCounters>();
    let (steps, eps) = (actor.steps, actor.episodes);
    let watchdog = b.totals::<WatchdogCounters>();
    let mut line = format!(
        "{:>7.1} s  steps {:>6}  episodes {:>4}  success {:>5.1} %  intervention {:>5.1} %  \
         updates {:>6} ({:>5.1}/s)  weights v{}  violations {}",
        wall_s,
        steps,
        eps,
        100.0 * actor.successes as f64 / eps.max(1) as f64,
        100.0 * actor.intervention_steps as f64 / steps.max(1) as f64,
        learner.updates,
        learner.updates_per_s_x100 as f64 / 100.0,
        actor.weights_version,
        watchdog.violations,
    );
    if let Some(why) = crate::watch::latched_e_stop(&watchdog) {
        line += &format!("  E-STOP latched ({})", why.name());
    }
    line
}

/// `gains status`: the live processes of a run, their counters, rates and weight versions.
/// A process's CPUs for `gains status` ("0,1"), "?" if unknown.
fn cpus_of_pid(pid: u32) -> String {
    match cpus_of(pid as i32) {
        Ok(v) => v
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(","),
        Err(_) => "?".into(),
    }
}

pub fn status(run_dir: &Path, listen: Duration) -> Result<String> {
    let cfg = RunConfig::load(&run_dir.join("config.toml"))?;
    let bus =
        Bus::<shm_schema::Ipc>::new(&cfg.run.prefix, &format!("status-{}", std::process::id()))?;
    let sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat)?;
    let mut first: [Option<Heartbeat>; 5] = [None; 5];
    let mut last: [Option<Heartbeat>; 5] = [None; 5];
    let t0 = Instant::now();
    while t0.elapsed() < listen {
        while let Some(h) = sub.receive()? {
            if let Some(r) = Role::from_u32(h.role) {
                first[r as usize].get_or_insert(*h);
                last[r as usize] = Some(*h);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut out = format!("run {} (prefix {})\n", run_dir.display(), cfg.run.prefix);
    for r in Role::ALL {
        let Some(h) = last[r as usize] else {
            out += &format!("  {:<9} no heartbeat\n", r.name());
            continue;
        };
        let f = first[r as usize].unwrap_or(h);
        let dt = (h.t_ns.saturating_sub(f.t_ns)) as f64 * 1e-9;
        out += &format!(
            "  {:<9} pid {:<7} cpus {:<5} beat #{:<6}",
            r.name(),
            h.pid,
            cpus_of_pid(h.pid),
            h.seq
        );
        // Every named counter of the role (`shm_schema::counters`), with rates for the
        // running ones.
        let named = shm_schema::counter_names(r).into_iter().zip(h.counters);
        for ((name, v), v0) in named.zip(f.counters) {
            if name.is_empty() {
                continue;
            }
            out += &format!(" {name}={v}");
            if dt > 0.2 && matches!(name, "steps" | "updates" | "transitions_received") {
                out += &format!(" ({:.1}/s)", (v - v0) as f64 / dt);
            }
        }
        out += "\n";
    }
    if let Some(h) = last[Role::Watchdog as usize]
        && let Some(why) = crate::watch::latched_e_stop(&h.counters_of::<WatchdogCounters>())
    {
        let reset = if cfg.teleop.can_reset_e_stop() {
            format!("the {} operator's reset clears it", cfg.teleop.operator)
        } else {
            format!(
                "operator `{}` cannot reset it: the supervisor ends the run",
                cfg.teleop.operator
            )
        };
        out += &format!(
            "  E-STOP latched ({}: {}); {reset}\n",
            why.name(),
            crate::watch::e_stop_cause(why)
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(mode: Mode, placement: CpuPlacement) -> RunConfig {
        let mut c = RunConfig::default();
        c.run.mode = mode;
        c.supervisor.cpu_placement = placement;
        c
    }

    #[test]
    fn auto_splits_only_in_real_time_with_two_cpus() {
        let rt = cfg(Mode::Realtime, CpuPlacement::Auto);
        let p = placement(&rt, &[0, 1, 2]).unwrap().unwrap();
        assert_eq!(p.control, vec![2]);
        assert_eq!(p.learner, vec![0, 1]);
        assert_eq!(placement(&rt, &[3]).unwrap(), None);
        let ls = cfg(Mode::Lockstep, CpuPlacement::Auto);
        assert_eq!(placement(&ls, &[0, 1]).unwrap(), None);
        let sh = cfg(Mode::Realtime, CpuPlacement::Shared);
        assert_eq!(placement(&sh, &[0, 1]).unwrap(), None);
    }

    #[test]
    fn explicit_cpus_are_checked() {
        let mut c = cfg(Mode::Lockstep, CpuPlacement::Split);
        let err = placement(&c, &[0]).unwrap_err().to_string();
        assert!(err.contains("needs CPUs for both"), "{err}");
        c.supervisor.control_cpus = vec![5];
        let err = placement(&c, &[0, 1]).unwrap_err().to_string();
        assert!(err.contains("control_cpus names CPU 5"), "{err}");
        c.supervisor.control_cpus = vec![0];
        c.supervisor.learner_cpus = vec![0, 1];
        let err = placement(&c, &[0, 1]).unwrap_err().to_string();
        assert!(err.contains("share CPU 0"), "{err}");
        c.supervisor.learner_cpus = vec![];
        let p = placement(&c, &[0, 1, 2]).unwrap().unwrap();
        assert_eq!((p.control, p.learner), (vec![0], vec![1, 2]));
    }
}
