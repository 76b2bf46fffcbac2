//! The learner benchmark behind `gains bench learner --json`: one full GAINS update (critic,
//! gripper critic, actor, temperature, Polyak) at batch 256 and one action decision (N = 16
//! candidates, both critics, lower-tail score, gripper argmax), with exactly the shapes and
//! work of `shared/peers/torch_gains_update.py` (obs 18, act 6, gripper 2, hidden 256, M = 2,
//! K = 25, drop 2 per critic, kappa 10, tau_th 0.5), timed the same way (median over
//! `iters` after `warmup`; decisions: 2200, the first 200 dropped). Threads follow
//! `RAYON_NUM_THREADS` (candle's and gemm's pool).

use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::nn::normal_fill;
use crate::{Agent, AgentConfig, Batch, Error, Mode, ReplayBuffers, Transition};

/// Bytes written between the cold decisions: twice the L3 of the EPYC here (32 MiB), so the
/// weights come from DRAM, as they often do in the actor (`gains bench loop` shows its
/// decisions 1.3-2x slower than back to back).
pub const EVICT_BYTES: usize = 64 << 20;

#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub iters: usize,
    pub warmup: usize,
    pub decisions: usize,
    pub decision_warmup: usize,
    /// Transitions written to each buffer before measuring RSS (0 skips the RSS part).
    pub rss_transitions: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            iters: 200,
            warmup: 20,
            decisions: 2200,
            decision_warmup: 200,
            rss_transitions: 100_000,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    #[serde(rename = "impl")]
    pub implementation: String,
    pub threads: usize,
    pub updates_per_s: f64,
    pub update_ms_p50: f64,
    pub update_ms_p99: f64,
    /// Median process CPU time per update (all threads; spin-waits included). Less sensitive
    /// than wall time to other load on a shared machine.
    pub update_cpu_ms_p50: f64,
    pub decision_us_p50: f64,
    pub decision_us_p99: f64,
    /// Thread CPU time per decision (excludes time the thread was preempted).
    pub decision_cpu_us_p50: f64,
    pub decision_cpu_us_p99: f64,
    /// The same decision after [`EVICT_BYTES`] of other writes (a quarter as many): weights
    /// and scratch no longer in any cache.
    pub decision_cold_us_p50: f64,
    pub decision_cold_us_p99: f64,
    /// Learner RSS after filling both buffers with `transitions_per_buffer` and updating.
    pub rss_mib: Option<f64>,
    pub transitions_per_buffer: usize,
}

/// The peer's configuration: the paper's defaults (which the peer uses) at Pick-Cube shapes.
pub fn peer_config() -> AgentConfig {
    AgentConfig::default()
}

fn percentiles(mut xs: Vec<f64>) -> (f64, f64) {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    (xs[n / 2], xs[(n * 99 / 100).min(n - 1)])
}

/// The peer's fixed random batch: s, s2 ~ N(0, 1), a ~ U(-1, 1), g ~ U{0, 1}, r ~ N(0, 1),
/// done = 0.
pub fn peer_batch(cfg: &AgentConfig, rng: &mut ChaCha8Rng) -> Batch {
    let b = cfg.batch_size;
    let mut batch = Batch {
        obs: vec![0.0; b * cfg.obs_dim],
        next_obs: vec![0.0; b * cfg.obs_dim],
        reward: vec![0.0; b],
        ..Default::default()
    };
    normal_fill(rng, &mut batch.obs);
    normal_fill(rng, &mut batch.next_obs);
    normal_fill(rng, &mut batch.reward);
    batch.act = (0..b * cfg.act_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    batch.gripper = (0..b)
        .map(|_| rng.random_range(0..cfg.gripper_actions as u32))
        .collect();
    batch.done = vec![0.0; b];
    batch.flags = vec![0; b];
    batch
}

/// Process CPU time (CLOCK_PROCESS_CPUTIME_ID), seconds.
fn cpu_seconds() -> f64 {
    clock(2)
}

/// This thread's CPU time (CLOCK_THREAD_CPUTIME_ID), seconds.
pub fn thread_cpu_seconds() -> f64 {
    clock(3)
}

fn clock(id: i32) -> f64 {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
    }
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through the pointer.
    let rc = unsafe { clock_gettime(id, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.sec as f64 + ts.nsec as f64 * 1e-9
}

fn rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Runs the benchmark; `run_dir` holds the buffers of the RSS part (removed afterwards).
pub fn run_learner_bench(opts: &BenchOptions, run_dir: &Path) -> Result<BenchReport, Error> {
    let cfg = AgentConfig {
        online_capacity: opts.rss_transitions.max(1),
        intervention_capacity: opts.rss_transitions.max(1),
        ..peer_config()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut agent = Agent::new(&cfg)?;
    let batch = peer_batch(&cfg, &mut rng);

    let mut times = Vec::with_capacity(opts.iters);
    let mut cpu = Vec::with_capacity(opts.iters);
    for i in 0..opts.iters + opts.warmup {
        let (t, c) = (Instant::now(), cpu_seconds());
        agent.update(&batch)?;
        let (dt, dc) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        if i >= opts.warmup {
            times.push(dt);
            cpu.push(dc);
        }
    }
    let (upd_med, upd_p99) = percentiles(times);
    let (cpu_med, _) = percentiles(cpu);

    let mut policy = agent.policy()?;
    let mut obs = vec![0.0f32; cfg.obs_dim];
    normal_fill(&mut rng, &mut obs);
    // The actor's call: the action written in place.
    let mut action = vec![0.0f32; cfg.act_dim];
    let mut dec = Vec::with_capacity(opts.decisions);
    let mut dec_cpu = Vec::with_capacity(opts.decisions);
    for _ in 0..opts.decisions {
        let (t, c) = (Instant::now(), thread_cpu_seconds());
        let g = policy.act_into(&obs, Mode::Explore, &mut action)?;
        dec.push(t.elapsed().as_secs_f64());
        dec_cpu.push(thread_cpu_seconds() - c);
        std::hint::black_box((g, &action));
    }
    let skip = opts.decision_warmup.min(dec.len() - 1);
    let mut evict = vec![0u8; EVICT_BYTES];
    let mut cold = Vec::with_capacity(opts.decisions / 4 + 1);
    for i in 0..opts.decisions / 4 + 1 {
        // Dirty every line: the decision's data leaves this core's caches.
        for line in evict.chunks_exact_mut(64) {
            line[0] = line[0].wrapping_add(i as u8 | 1);
        }
        std::hint::black_box(&mut evict);
        let t = Instant::now();
        let g = policy.act_into(&obs, Mode::Explore, &mut action)?;
        cold.push(t.elapsed().as_secs_f64());
        std::hint::black_box((g, &action));
    }
    let cold_skip = (skip / 4).min(cold.len().saturating_sub(1));
    let (cold_med, cold_p99) = percentiles(cold[cold_skip..].to_vec());
    let (dec_med, dec_p99) = percentiles(dec[skip..].to_vec());
    let (dec_cpu_med, dec_cpu_p99) = percentiles(dec_cpu[skip..].to_vec());

    let rss = if opts.rss_transitions > 0 {
        let dir = run_dir.join("bench-buffers");
        let _ = std::fs::remove_dir_all(&dir);
        let mut bufs = ReplayBuffers::open(&dir, &cfg)?;
        let mut o = vec![0.0f32; cfg.obs_dim];
        let mut o2 = vec![0.0f32; cfg.obs_dim];
        let a = vec![0.1f32; cfg.act_dim];
        for i in 0..opts.rss_transitions {
            normal_fill(&mut rng, &mut o);
            normal_fill(&mut rng, &mut o2);
            let t = Transition {
                obs: &o,
                action: &a,
                gripper: (i % 2) as u32,
                reward: 0.0,
                done: false,
                next_obs: &o2,
                flags: crate::flags::INTERVENTION,
            };
            bufs.push(&t)?; // goes to both buffers
        }
        let mut b = Batch::default();
        for _ in 0..20 {
            bufs.sample(&mut rng, cfg.batch_size, &mut b)?;
            agent.update(&b)?;
        }
        let r = rss_mib();
        drop(bufs);
        let _ = std::fs::remove_dir_all(&dir);
        r
    } else {
        None
    };

    Ok(BenchReport {
        implementation: "agents (candle 0.11.1, fused ops)".into(),
        threads: crate::threads(),
        updates_per_s: 1.0 / upd_med,
        update_ms_p50: upd_med * 1e3,
        update_ms_p99: upd_p99 * 1e3,
        update_cpu_ms_p50: cpu_med * 1e3,
        decision_us_p50: dec_med * 1e6,
        decision_us_p99: dec_p99 * 1e6,
        decision_cpu_us_p50: dec_cpu_med * 1e6,
        decision_cpu_us_p99: dec_cpu_p99 * 1e6,
        decision_cold_us_p50: cold_med * 1e6,
        decision_cold_us_p99: cold_p99 * 1e6,
        rss_mib: rss,
        transitions_per_buffer: opts.rss_transitions,
    })
}

/// Writes one GAINS update's inputs and results for `agents/peer_check/compare.py`, which
/// replays the same update with the PyTorch peer's code on the same weights, batch and noise:
/// `before.safetensors` (every network's `theta` as [`crate::nn::MlpDims::segments`] lays it
/// out, the peer batch, the two noise draws `eps_next` (for `a' ~ pi(.|s')`) and `eps` (for
/// the actor's `a ~ pi(.|s)`), `log_alpha`), `after_serial.safetensors` and
/// `after_split.safetensors` (networks and `log_alpha` after one serial and one two-thread
/// update from the same start) and `stats.json` (both updates' losses).
pub fn dump_one_update(dir: &Path) -> Result<(), Error> {
    use std::collections::BTreeMap;
    let io = |e: std::io::Error| Error::Io {
        path: dir.to_path_buf(),
        source: e,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let cfg = peer_config();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = peer_batch(&cfg, &mut rng);
    let mut serial = Agent::new(&cfg)?;
    serial.force_serial = true;
    let mut split = Agent::new(&cfg)?;
    // The update draws its noise from the agent's RNG in this order.
    let (b, a) = (cfg.batch_size, cfg.act_dim);
    let mut noise_rng = serial.rng.clone();
    let (mut eps_next, mut eps) = (vec![0.0f32; b * a], vec![0.0f32; b * a]);
    normal_fill(&mut noise_rng, &mut eps_next);
    normal_fill(&mut noise_rng, &mut eps);

    type Tensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;
    let nets = |ag: &Agent, t: &mut Tensors| -> Result<(), Error> {
        let n = &ag.nets;
        let all = std::iter::once(&n.actor)
            .chain(&n.critics)
            .chain(&n.critics_t)
            .chain(n.grip.iter())
            .chain(n.grip_t.iter());
        for m in all {
            let th = m.snapshot()?.theta;
            t.insert(format!("{}.theta", m.name()), (vec![th.len()], th));
        }
        t.insert("log_alpha".into(), (vec![1], vec![ag.log_alpha]));
        Ok(())
    };
    let write = |name: &str, t: &Tensors| -> Result<(), Error> {
        let path = dir.join(name);
        let views = t
            .iter()
            .map(|(n, (shape, v))| {
                safetensors::tensor::TensorView::new(
                    safetensors::tensor::Dtype::F32,
                    shape.clone(),
                    bytemuck::cast_slice(v),
                )
                .map(|view| (n.clone(), view))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| Error::Input(e.to_string()))?;
        safetensors::serialize_to_file(views, None, &path).map_err(|e| Error::Input(e.to_string()))
    };

    let mut before = Tensors::new();
    nets(&serial, &mut before)?;
    let (o, g) = (cfg.obs_dim, &batch.gripper);
    before.insert("obs".into(), (vec![b, o], batch.obs.clone()));
    before.insert("next_obs".into(), (vec![b, o], batch.next_obs.clone()));
    before.insert("act".into(), (vec![b, a], batch.act.clone()));
    before.insert("reward".into(), (vec![b], batch.reward.clone()));
    before.insert("done".into(), (vec![b], batch.done.clone()));
    before.insert(
        "gripper".into(),
        (vec![b], g.iter().map(|&x| x as f32).collect()),
    );
    before.insert("eps_next".into(), (vec![b, a], eps_next));
    before.insert("eps".into(), (vec![b, a], eps));
    write("before.safetensors", &before)?;

    let log_alpha0 = serial.log_alpha;
    let h = cfg.target_entropy();
    let st_serial = serial.update(&batch)?;
    let bt = split.tensors(&batch)?;
    let st_split = split.update_split(&bt)?;
    let mut stats = serde_json::Map::new();
    for (name, ag, st) in [("serial", &serial, st_serial), ("split", &split, st_split)] {
        let mut t = Tensors::new();
        nets(ag, &mut t)?;
        write(&format!("after_{name}.safetensors"), &t)?;
        stats.insert(
            name.into(),
            serde_json::json!({
                "critic_loss": st.critic_loss,
                "gripper_loss": st.gripper_loss,
                "actor_loss": st.actor_loss,
                // The peer's -(log_alpha (log pi + H)).mean() at the pre-step log_alpha.
                "temperature_loss": -log_alpha0 * (st.log_pi + h),
                "log_pi": st.log_pi,
                "alpha": st.alpha,
            }),
        );
    }
    let text = serde_json::to_string_pretty(&stats).map_err(|e| Error::Input(e.to_string()))?;
    std::fs::write(dir.join("stats.json"), text).map_err(io)?;
    Ok(())
}
