//! Benchmarks of the multi-process runtime, measured on the real system: the five role
//! processes launched by [`launch::supervise`] from a bench config (no operator), talking
//! through iceoryx2 shared memory.
//!
//! - `loop`: control-step round trip, simhost publishes a frame → the watchdog-vetted
//!   command for it reaches simhost (recorded in simhost, `[run] record_latency`), once with
//!   the learner idle and once with it training at full speed on the same cores.
//! - `weights`: the learner publishes a weight version → the actor swaps it in.
//! - `pipeline`: lockstep env steps/s of the five processes against the same five roles as
//!   threads of one process over `iceoryx2::prelude::local::Service`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use serde::Serialize;
use shm_schema::config::{CpuPlacement, RunConfig};
use shm_schema::process::{LatencyLog, RoleCtx};
use shm_schema::{Bus, Channel, Heartbeat, Role};
use simhost::TaskId;

use crate::launch;

/// What every runtime bench shares.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub task: TaskId,
    pub seed: u64,
    /// Environment steps per measured run.
    pub steps: u64,
    /// Round trips (or steps) at the start of a run left out (start-up, first episodes).
    pub skip: u64,
    /// `[teleop] operator` of the bench runs ("none": teleop off the lockstep path).
    pub operator: String,
    /// `[supervisor] cpu_placement` (None: the bench's default).
    pub placement: Option<CpuPlacement>,
    /// Where the bench runs go (removed afterwards unless `keep`).
    pub out: PathBuf,
    pub keep: bool,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct Percentiles {
    pub samples: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
}

impl Percentiles {
    pub fn of(ns: &[u64]) -> Result<Self> {
        if ns.is_empty() {
            bail!("no latency samples were recorded");
        }
        let mut v = ns.to_vec();
        v.sort_unstable();
        let q = |p: f64| v[((p * v.len() as f64) as usize).min(v.len() - 1)] as f64 * 1e-3;
        Ok(Self {
            samples: v.len(),
            p50_us: q(0.50),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: *v.last().expect("non-empty") as f64 * 1e-3,
            mean_us: v.iter().sum::<u64>() as f64 / v.len() as f64 * 1e-3,
        })
    }

    fn line(&self) -> String {
        format!(
            "p50 {:>7.1} us  p99 {:>8.1} us  p99.9 {:>8.1} us  max {:>9.1} us  mean {:>7.1} us  ({} samples)",
            self.p50_us, self.p99_us, self.p999_us, self.max_us, self.mean_us, self.samples
        )
    }
}

/// A lockstep config for a bench run: the given operator (default none), latency recorded,
/// a fresh prefix.
pub fn bench_config(o: &BenchOptions) -> Result<RunConfig> {
    let mut cfg = RunConfig::default();
    cfg.run.task = o.task.name().into();
    cfg.run.method = agents::Method::Gains.as_str().into();
    cfg.run.seed = o.seed;
    cfg.run.steps = o.steps;
    cfg.run.record_latency = true;
    cfg.teleop.operator = o.operator.clone();
    cfg.supervisor.eval_trials = 0;
    if let Some(p) = o.placement {
        cfg.supervisor.cpu_placement = p;
    }
    let spread = simhost::process::parse_spread(&cfg.run.spread)?;
    let mut agent =
        crate::inprocess::agent_config_for(o.task, spread, agents::Method::Gains, o.seed)?;
    // The learner may never update here: time the real decision (best of N) regardless.
    agent.pessimistic_untrained = true;
    cfg.agent = toml::from_str(&agent.to_toml_string()?)?;
    fresh_prefix(&mut cfg)?;
    Ok(cfg)
}

/// Loop and weights default to the real-time layout: the control path on one CPU, the
/// learner on the rest (when there are two CPUs to split).
fn latency_config(o: &BenchOptions) -> Result<RunConfig> {
    let mut cfg = bench_config(o)?;
    if o.placement.is_none() && launch::allowed_cpus()?.len() >= 2 {
        cfg.supervisor.cpu_placement = CpuPlacement::Split;
    }
    Ok(cfg)
}

/// What a bench config's placement resolves to, for the report.
fn placement_json(cfg: &RunConfig) -> Result<serde_json::Value> {
    let pl = launch::placement(cfg, &launch::allowed_cpus()?)?;
    Ok(match pl {
        Some(p) => {
            serde_json::json!({"split": true, "control_cpus": p.control, "learner_cpus": p.learner})
        }
        None => serde_json::json!({"split": false}),
    })
}

fn fresh_prefix(cfg: &mut RunConfig) -> Result<()> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_nanos() as u64;
    cfg.run.run_id = nanos ^ u64::from(std::process::id());
    cfg.run.prefix = format!("b{:x}", cfg.run.run_id & 0xffff_ffff_ffff);
    Ok(())
}

/// The learner never updates: the run measures the plumbing alone.
fn idle_learner(cfg: &mut RunConfig) {
    cfg.learner.warmup = cfg.run.steps * 10 + 1_000_000;
}

/// The shortest useful warm-up: the learner cannot update before one batch is stored (a
/// smaller warm-up with `actor.max_update_lag > 0` would leave the actor waiting forever).
fn short_warmup(cfg: &RunConfig) -> u64 {
    let batch = cfg
        .agent
        .get("batch_size")
        .and_then(|v| v.as_integer())
        .unwrap_or(256);
    batch as u64 + 50
}

/// The learner trains at full speed beside the control loop: a short warm-up, an
/// update-to-data ratio it can never reach, and an actor that never waits for it.
fn busy_learner(cfg: &mut RunConfig) {
    cfg.learner.warmup = short_warmup(cfg);
    cfg.learner.utd = 20;
    cfg.actor.max_update_lag = 0;
}

fn fresh_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
}

/// First and last simhost heartbeat past the start-up, for a steps/s between them.
#[derive(Clone, Copy, Default)]
struct Rate {
    first: Option<(u64, u64)>,
    last: Option<(u64, u64)>,
}

impl Rate {
    fn see(&mut self, h: &Heartbeat, skip: u64) {
        let (steps, t) = (h.counters_of::<shm_schema::SimhostCounters>().steps, h.t_ns);
        if steps < skip {
            return;
        }
        self.first.get_or_insert((steps, t));
        self.last = Some((steps, t));
    }

    fn steps_per_s(&self) -> Result<(f64, u64, f64)> {
        let (Some((s0, t0)), Some((s1, t1))) = (self.first, self.last) else {
            bail!("no simhost heartbeat past the start-up");
        };
        if t1 <= t0 {
            bail!("a single heartbeat past the start-up: use more --steps");
        }
        let dt = (t1 - t0) as f64 * 1e-9;
        Ok(((s1 - s0) as f64 / dt, s1 - s0, dt))
    }
}

/// One supervised five-process run; returns the steps/s between two simhost heartbeats.
fn supervised(cfg: RunConfig, dir: &Path, skip: u64) -> Result<(f64, u64, f64)> {
    fresh_dir(dir)?;
    let rate = Arc::new(Mutex::new(Rate::default()));
    let seen = rate.clone();
    let summary = launch::supervise(launch::Supervise {
        run_dir: dir.to_path_buf(),
        cfg,
        bin_dir: launch::bin_dir()?,
        progress: launch::Progress::Off,
        stop: Arc::new(AtomicBool::new(false)),
        on_tick: Some(Box::new(move |beats, _| {
            if let Some(h) = beats.get(Role::Simhost) {
                seen.lock().expect("not poisoned").see(h, skip);
            }
        })),
        steps_done: 0,
    })?;
    if summary.stopped_because != "steps reached" {
        bail!(
            "bench run stopped early: {} (see {}/logs)",
            summary.stopped_because,
            dir.display()
        );
    }
    let r = *rate.lock().expect("not poisoned");
    r.steps_per_s()
}

fn load_avg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(f64::NAN)
}

/// The actor's part of the round trips (`actor::STAGES` per decided frame), past `skip`.
fn actor_stages(path: &Path, skip: usize) -> Result<serde_json::Value> {
    let ns = LatencyLog::read(path).with_context(|| format!("reading {}", path.display()))?;
    let rows: Vec<&[u64]> = ns.chunks_exact(actor::STAGES).collect();
    let rows = &rows[skip.min(rows.len().saturating_sub(1))..];
    let col = |i: usize| Percentiles::of(&rows.iter().map(|r| r[i]).collect::<Vec<_>>());
    Ok(serde_json::json!({
        "frame_to_actor": col(0)?,
        "decision": col(1)?,
        "decision_cpu": col(2)?,
        "frame_to_action_sent": col(3)?,
    }))
}

fn loop_run(
    o: &BenchOptions,
    name: &str,
    loaded: bool,
) -> Result<(Percentiles, f64, serde_json::Value)> {
    let mut cfg = latency_config(o)?;
    if loaded {
        busy_learner(&mut cfg);
    } else {
        idle_learner(&mut cfg);
    }
    // Under load, only the round trips once the learner trains count.
    let skip = if loaded {
        o.skip + cfg.learner.warmup
    } else {
        o.skip
    };
    let dir = o.out.join(name);
    let (rate, _, _) = supervised(cfg, &dir, skip)?;
    let path = dir.join("latency_loop.bin");
    let ns = LatencyLog::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let skip = (skip as usize).min(ns.len().saturating_sub(1));
    let stages = actor_stages(&dir.join("latency_actor.bin"), skip)?;
    Ok((Percentiles::of(&ns[skip..])?, rate, stages))
}

fn stages_line(s: &serde_json::Value) -> String {
    let p = |k: &str, q: &str| s[k][q].as_f64().unwrap_or(f64::NAN);
    format!(
        "in the actor, p50 (p99): frame seen {:.1} ({:.1}) us, decision {:.1} ({:.1}) us (CPU {:.1} ({:.1}) us), action sent {:.1} ({:.1}) us after the frame",
        p("frame_to_actor", "p50_us"),
        p("frame_to_actor", "p99_us"),
        p("decision", "p50_us"),
        p("decision", "p99_us"),
        p("decision_cpu", "p50_us"),
        p("decision_cpu", "p99_us"),
        p("frame_to_action_sent", "p50_us"),
        p("frame_to_action_sent", "p99_us"),
    )
}

/// `gains bench loop`.
pub fn bench_loop(o: &BenchOptions) -> Result<serde_json::Value> {
    let placement = placement_json(&latency_config(o)?)?;
    println!(
        "control-step round trip (frame published -> vetted command in simhost), {} {} steps per run, first {} left out, operator {}, placement {placement}",
        o.task, o.steps, o.skip, o.operator
    );
    let la0 = load_avg();
    let (idle, idle_rate, idle_stages) = loop_run(o, "loop-idle", false)?;
    println!(
        "  idle    (learner never updates)     {}  {:.0} steps/s",
        idle.line(),
        idle_rate
    );
    println!("          {}", stages_line(&idle_stages));
    let (loaded, loaded_rate, loaded_stages) = loop_run(o, "loop-loaded", true)?;
    println!(
        "  loaded  (learner training, utd 20)  {}  {:.0} steps/s",
        loaded.line(),
        loaded_rate
    );
    println!("          {}", stages_line(&loaded_stages));
    let la1 = load_avg();
    println!(
        "  host load average {la0:.1} -> {la1:.1} on {} cores; goals under load: p50 <= 100 us ({}), p99 <= 500 us ({})",
        cores(),
        verdict(loaded.p50_us <= 100.0),
        verdict(loaded.p99_us <= 500.0)
    );
    cleanup(o);
    Ok(serde_json::json!({
        "idle": idle,
        "loaded": loaded,
        "idle_stages": idle_stages,
        "loaded_stages": loaded_stages,
        "idle_steps_per_s": idle_rate,
        "loaded_steps_per_s": loaded_rate,
        "placement": placement,
        "operator": o.operator,
        "loadavg": [la0, la1],
    }))
}

/// `gains bench weights`.
pub fn bench_weights(o: &BenchOptions) -> Result<serde_json::Value> {
    let mut cfg = latency_config(o)?;
    let placement = placement_json(&cfg)?;
    // Training from a short warm-up, the actor not paced by the learner: the learner
    // publishes as fast as it updates while the control loop runs beside it.
    cfg.learner.warmup = short_warmup(&cfg);
    cfg.actor.max_update_lag = 0;
    // A version per update: as many samples as the learner can give.
    cfg.learner.publish_every = 1;
    let agent = actor::agent_config(&RoleCtx::new(
        Role::Actor,
        &o.out,
        cfg.clone(),
        Arc::new(AtomicBool::new(false)),
    ))?;
    let blob_bytes = agents::Agent::new(&agent)?.weights()?.to_flat().len() * 4;
    println!(
        "weights: learner publishes a version -> the actor swaps it in; {} {} steps, warmup {}, \
         utd {}, actor not paced, publish every {} updates, blob {} bytes, placement {placement}",
        o.task, o.steps, cfg.learner.warmup, cfg.learner.utd, cfg.learner.publish_every, blob_bytes
    );
    let la0 = load_avg();
    let dir = o.out.join("weights");
    supervised(cfg, &dir, o.skip)?;
    let path = dir.join("latency_weights.bin");
    let ns = LatencyLog::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let p = Percentiles::of(&ns)?;
    println!("  {}", p.line());
    println!(
        "  host load average {la0:.1} -> {:.1}; goal p99 <= 1 ms ({})",
        load_avg(),
        verdict(p.p99_us <= 1000.0)
    );
    cleanup(o);
    Ok(serde_json::json!({
        "p50_us": p.p50_us,
        "p99_us": p.p99_us,
        "p999_us": p.p999_us,
        "max_us": p.max_us,
        "samples": p.samples,
        "blob_bytes": blob_bytes,
        "placement": placement,
    }))
}

/// The five roles as threads of this process over `local::Service`, with one stop flag;
/// returns the steps/s between two simhost heartbeats, like [`supervised`].
fn in_process(cfg: RunConfig, dir: &Path, skip: u64) -> Result<(f64, u64, f64)> {
    fresh_dir(dir)?;
    std::fs::write(dir.join("config.toml"), cfg.to_toml())?;
    let stop = Arc::new(AtomicBool::new(false));
    let bus = Bus::<local::Service>::new(&cfg.run.prefix, "bench")?;
    let beats = bus.subscriber::<Heartbeat>(Channel::Heartbeat)?;
    type RoleFn = fn(&RoleCtx) -> Result<()>;
    let role_fn = |r: Role| -> RoleFn {
        match r {
            Role::Simhost => simhost::process::run::<local::Service>,
            Role::Actor => actor::run::<local::Service>,
            Role::Learner => learner::run::<local::Service>,
            Role::Teleop => teleop::run::<local::Service>,
            Role::Watchdog => watchdog::run::<local::Service>,
        }
    };
    let mut threads = Vec::new();
    for r in launch::START_ORDER {
        let ctx = RoleCtx::new(r, dir, cfg.clone(), stop.clone());
        let f = role_fn(r);
        let stop = stop.clone();
        threads.push((
            r,
            std::thread::Builder::new()
                .name(format!("gains-{}", r.name()))
                .spawn(move || {
                    let res = f(&ctx);
                    // One role failing stops the others.
                    stop.store(true, Ordering::Relaxed);
                    res
                })?,
        ));
    }
    let mut rate = Rate::default();
    let t0 = Instant::now();
    let mut actor_steps = 0;
    let timeout = Duration::from_secs(600);
    while actor_steps < cfg.run.steps && !stop.load(Ordering::Relaxed) && t0.elapsed() < timeout {
        std::thread::sleep(Duration::from_millis(20));
        while let Some(h) = beats.receive()? {
            if h.run != cfg.run.run_id {
                continue;
            }
            match Role::from_u32(h.role) {
                Some(Role::Simhost) => rate.see(&h, skip),
                Some(Role::Actor) => {
                    actor_steps = h.counters_of::<shm_schema::ActorCounters>().steps;
                }
                _ => {}
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut failed = Vec::new();
    for (r, t) in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => failed.push(format!("{}: {e:#}", r.name())),
            Err(_) => failed.push(format!("{}: panicked", r.name())),
        }
    }
    if !failed.is_empty() {
        bail!("in-process run failed: {}", failed.join("; "));
    }
    if actor_steps < cfg.run.steps {
        bail!("in-process run stopped at {actor_steps} steps");
    }
    rate.steps_per_s()
}

/// `gains bench pipeline`.
pub fn bench_pipeline(o: &BenchOptions) -> Result<serde_json::Value> {
    println!(
        "pipeline: lockstep env steps/s, five processes (ipc) vs five threads (local), learner \
         idle, {} {} steps per run, first {} steps left out",
        o.task, o.steps, o.skip
    );
    let la0 = load_avg();
    let mut cfg = bench_config(o)?;
    cfg.run.record_latency = false;
    idle_learner(&mut cfg);
    let (multi, ms, mt) = supervised(cfg.clone(), &o.out.join("pipeline-multiprocess"), o.skip)?;
    println!("  multi-process  {multi:>7.1} steps/s  ({ms} steps in {mt:.2} s)");
    fresh_prefix(&mut cfg)?;
    let (inproc, is, it) = in_process(cfg, &o.out.join("pipeline-inprocess"), o.skip)?;
    println!("  in-process     {inproc:>7.1} steps/s  ({is} steps in {it:.2} s)");
    let ratio = multi / inproc;
    println!(
        "  ratio {ratio:.3}; host load average {la0:.1} -> {:.1}; goal ratio >= 0.9 ({})",
        load_avg(),
        verdict(ratio >= 0.9)
    );
    cleanup(o);
    Ok(serde_json::json!({
        "multiprocess_steps_per_s": multi,
        "inprocess_steps_per_s": inproc,
        "ratio": ratio,
    }))
}

fn verdict(ok: bool) -> &'static str {
    if ok { "met" } else { "missed" }
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn cleanup(o: &BenchOptions) {
    if !o.keep {
        let _ = std::fs::remove_dir_all(&o.out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_sample() {
        let ns: Vec<u64> = (1..=1000).map(|i| i * 1000).collect();
        let p = Percentiles::of(&ns).unwrap();
        assert_eq!(p.samples, 1000);
        assert_eq!(p.p50_us, 501.0);
        assert_eq!(p.p99_us, 991.0);
        assert_eq!(p.p999_us, 1000.0);
        assert_eq!(p.max_us, 1000.0);
        assert!(Percentiles::of(&[]).is_err());
    }
}
