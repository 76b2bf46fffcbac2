//! `gains train --in-process`: the roles' cores in one thread, no IPC. Deterministic for a
//! seed; for tests, experiments and comparisons with the multi-process runtime.
//!
//! The chain ([`crate::chain`]) runs simhost's plant, teleop's operator (rule, none or a
//! simulated person), the actor's labelling and the watchdog's rules exactly as the processes
//! do; the learner's core (`agents::Learner`: buffers, updates, IBRL's pre-training) takes
//! each finished transition. Per environment step, once `warmup` steps are stored, `utd`
//! updates; the actor takes the learner's weights every `sync_every` updates, as an
//! asynchronous actor would. Every `eval_every` steps the deterministic policy runs
//! `eval_trials` episodes without intervention.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use agents::{Agent, AgentConfig, Learner, Method, Mode, Policy};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use shm_schema::Verdict;
use shm_schema::config::{RunConfig, TeleopSection, WeightSwap};
use simhost::{Env, EnvConfig, RewardMode, Spread, TaskId};

use crate::chain::{Chain, Start};

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub task: TaskId,
    pub method: Method,
    pub seed: u64,
    pub steps: u64,
    pub reward: RewardMode,
    /// How widely resets scatter the objects (training and evaluation alike).
    pub spread: Spread,
    /// Who intervenes (`[teleop]`: rule, none, or a simulated operator), as in the
    /// multi-process runtime.
    pub teleop: TeleopSection,
    pub warmup: u64,
    pub utd: u32,
    pub eval_every: u64,
    pub eval_trials: u32,
    /// The acting policy takes the learner's weights every this many updates, as an
    /// asynchronous actor would (a weight snapshot per step would dominate the run time).
    pub sync_every: u64,
    /// Fit the agent's observation normalisation (mean, std floored at `OBS_STD_FLOOR`) to
    /// the observations seen during warm-up, before the first update.
    pub obs_norm: bool,
    pub out: PathBuf,
    pub agent: AgentConfig,
    /// Continue the run in `out` from its last resume point (`resume.json`), exactly where
    /// an uninterrupted run with the same options would be.
    pub resume: bool,
    /// Demonstrations (`gains demos`) put into the intervention buffer before the first
    /// step; the observation normalisation is fitted to them and IBRL pre-trains its BC
    /// policy on them there.
    pub demos: Option<PathBuf>,
    /// Env steps at which the whole agent is also saved as `checkpoints/step_<N>.safetensors`
    /// (critics included: the value distribution at stages of training). Kept last: it
    /// changes nothing of the run, and [`options_fingerprint`] leaves it out.
    pub snapshots: Vec<u64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalPoint {
    pub env_steps: u64,
    /// Mean return of the training episodes finished since the previous evaluation.
    pub train_return: f64,
    pub updates: u64,
    pub success_rate: f64,
    pub violation_rate: f64,
    pub mean_episode_len: f64,
    pub wall_s: f64,
    /// Training episodes finished since the previous evaluation: how many, and the share
    /// that ended in success / in a safety violation.
    pub train_episodes: u32,
    pub train_success_rate: f64,
    pub train_violation_rate: f64,
    /// Share of the window's environment steps under expert control.
    pub intervention_ratio: f64,
    /// Mean over the window's training episodes of each one's expert share of its steps.
    pub episode_intervention_ratio: f64,
    /// Mean length of the window's training episodes, the maximum length for those
    /// completed with intervention.
    pub train_episode_len: f64,
    /// Success over the most recent 10 training episodes (the paper's real-robot measure).
    pub recent10_success_rate: f64,
    /// Share of the policy's own (exploring) steps that commanded the gripper closed.
    pub grip_close_rate: f64,
    /// Means over the window's updates (0 before the first update).
    pub critic_loss: f32,
    pub gripper_loss: f32,
    pub actor_loss: f32,
    pub log_pi: f32,
    /// Mean Bellman target of the continuous critics.
    pub target_mean: f32,
    /// Temperature after the last update.
    pub alpha: f32,
}

use agents::obsnorm::ObsStats;

/// Sums over one evaluation window.
#[derive(Default, Serialize, Deserialize)]
struct Window {
    episodes: u32,
    returns: f64,
    successes: u32,
    violations: u32,
    steps: u64,
    interv_steps: u64,
    policy_steps: u64,
    grip_close: u64,
    /// Per training episode (the paper's "Metrics"): the sum over episodes of each one's
    /// expert share of its steps, and of its length with the maximum length for an episode
    /// completed with intervention.
    episode_interv: f64,
    episode_len: f64,
    updates: u32,
    critic_loss: f64,
    gripper_loss: f64,
    actor_loss: f64,
    log_pi: f64,
    target_mean: f64,
}

impl Window {
    fn add_update(&mut self, s: &agents::UpdateStats) {
        self.updates += 1;
        self.critic_loss += f64::from(s.critic_loss);
        self.gripper_loss += f64::from(s.gripper_loss);
        self.actor_loss += f64::from(s.actor_loss);
        self.log_pi += f64::from(s.log_pi);
        self.target_mean += f64::from(s.target_mean);
    }

    fn mean(&self, v: f64) -> f32 {
        (v / f64::from(self.updates.max(1))) as f32
    }
}

const METRICS_HEADER: &str = "env_steps,updates,train_episodes,train_return,train_success_rate,\
train_violation_rate,intervention_ratio,grip_close_rate,critic_loss,gripper_loss,actor_loss,\
log_pi,target_mean,alpha,eval_success_rate,eval_violation_rate,eval_episode_len,\
episode_intervention_ratio,train_episode_len,recent10_success_rate,wall_s";

/// Training episodes the real-robot success rate looks back over (the paper's "Metrics").
const RECENT: usize = 10;

#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub task: String,
    pub method: String,
    pub seed: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub intervention_ratio: f64,
    pub violations: u64,
    pub final_success_rate: f64,
    /// First evaluation at or above 90 % success, if any.
    pub steps_to_90: Option<u64>,
    pub wall_s: f64,
    pub curve: Vec<EvalPoint>,
}

/// Sizes the agent for the task: observation, the continuous components `spread` applies
/// (the leading ones; the env gets zeros for the rest), discrete component.
pub fn agent_config_for(
    task: TaskId,
    spread: Spread,
    method: Method,
    seed: u64,
) -> Result<AgentConfig> {
    let spec = task.spec();
    let mut cfg = AgentConfig {
        method,
        seed,
        obs_dim: spec.obs_dim(),
        act_dim: spec.action.driven(spread),
        gripper_actions: if spec.action.discrete.is_some() { 2 } else { 0 },
        // The task's (paper's) tau_th and success reward R, which kappa follows.
        tau_th: spec.tau_th,
        success_reward: spec.success_reward,
        ..AgentConfig::default()
    };
    // Rewards here are O(1) per step (dense) or +10 once (sparse): an entropy bonus starting
    // at alpha = 1 would swamp them for thousands of updates before auto-tuning brings it down.
    cfg.init_temperature = 0.01;
    // Not in the paper's table (SAC's, TQC's and HIL-SERL's 0.005 is the agent's default):
    // the sparse +10 reaches an episode's first steps through the target critics, one
    // Polyak lag (~1 / tau updates) per step back. With 0.01, Pick-Cube under the
    // inconsistent operator: twelve seeds 82 % at 4k, 90 % at 5k (100 trials each) against six
    // seeds 48 % and 83.5 % with 0.005 (docs/experiments/2026-12-14-polyak-rate.md).
    cfg.polyak_tau = 0.01;
    // Not in the paper: evaluation acts with an average of the actor's recent weights
    // (`AgentConfig::policy_average`), since the latest policy swings by 10-20 points
    // between snapshots 100 env steps apart (docs/experiments/2026-12-14-averaged-policy.md).
    cfg.policy_average = 0.001;
    cfg.online_capacity = 200_000;
    cfg.intervention_capacity = 200_000;
    Ok(cfg)
}

/// The agent drives the leading continuous components (see [`agent_config_for`]): the rest
/// get zeros, the discrete component is the env action's last.
fn to_env_action(d: &agents::Decision, out: &mut [f32]) {
    out.fill(0.0);
    for (o, a) in out.iter_mut().zip(&d.action) {
        // The tanh-squashed policy is in (-1, 1); guard the boundary against rounding.
        *o = a.clamp(-1.0, 1.0);
    }
    if let (Some(g), Some(last)) = (d.gripper, out.last_mut()) {
        *last = g as f32;
    }
}

/// An inference copy of `agent`: for `Mode::Eval` with the averaged actor and gripper
/// critic (`Agent::eval_weights`), for `Mode::Explore` with the latest weights, as training.
fn snapshot_policy(agent: &Agent, seed: u64, mode: Mode) -> Result<Policy> {
    // No random gripper flips: an exploring evaluation shows the candidates' selection alone.
    let mut cfg = agent.config().clone();
    cfg.gripper_epsilon = 0.0;
    Ok(Policy::new(&cfg, agent.weights_for(mode)?, seed)?)
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub success_rate: f64,
    pub violation_rate: f64,
    pub mean_episode_len: f64,
    pub trials: u32,
    /// The critics' estimate (the actor's Q) of each episode's first action, averaged over
    /// the trials; `None` for a method without critics.
    pub q_start: Option<f64>,
    /// What those first actions earned: the discounted return of the paper's reward (+R on
    /// success, -1 on a violation, gamma of the agent), averaged over the trials.
    /// `q_start - return_start` is the critics' estimation bias on the policy's own states
    /// (for runs trained on the sparse reward; a dense-reward critic values another return).
    pub return_start: f64,
    /// Every episode (`gains eval --episodes`); not part of the JSON report.
    #[serde(skip)]
    pub episodes: Vec<EpisodeTrace>,
    /// Each episode's (Q at the start, return), in trial order; not part of the JSON report.
    #[serde(skip)]
    pub starts: Vec<(f64, f64)>,
}

/// Which weights the deterministic evaluation policy acts with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalWeights {
    /// The averaged actor and gripper critic (`[agent] policy_average`; the latest weights
    /// for a run without it).
    Averaged,
    /// The latest weights, as exploration acts with them (`gains eval --latest`).
    Latest,
}

/// Evaluates a run directory's newest checkpoint (multi-process or in-process run):
/// deterministic policy (`Mode::Eval`; `Mode::Explore` acts as in training, for diagnosis),
/// no intervention, safety enforced.
pub fn evaluate_run(
    run: &Path,
    trials: u32,
    seed: u64,
    disturb: bool,
    mode: Mode,
    weights: EvalWeights,
    trace: Option<&mut dyn Write>,
) -> Result<EvalReport> {
    let ck = newest_checkpoint(run)?;
    evaluate_checkpoint(run, &ck, trials, seed, disturb, (mode, weights), trace)
}

/// A run's `checkpoints/latest.safetensors`; for an in-process run still training (or
/// stopped) that has none yet, the checkpoint of its last resume point, so a long run can
/// be looked at while it goes on.
fn newest_checkpoint(run: &Path) -> Result<PathBuf> {
    let latest = run.join("checkpoints").join("latest.safetensors");
    if latest.exists() {
        return Ok(latest);
    }
    let Some(p) = load_resume_point(run)? else {
        return Ok(latest);
    };
    eprintln!(
        "gains eval: {} has no latest.safetensors yet; evaluating its last resume point \
         ({}, at env step {})",
        run.display(),
        p.checkpoint,
        p.start.steps
    );
    Ok(run.join("checkpoints").join(p.checkpoint))
}

/// The learning curve of a run: each `checkpoints/step_<N>.safetensors` snapshot evaluated
/// like [`evaluate_run`], in step order.
pub fn evaluate_curve(
    run: &Path,
    trials: u32,
    seed: u64,
    weights: EvalWeights,
) -> Result<Vec<(u64, EvalReport)>> {
    let dir = run.join("checkpoints");
    let mut snaps: Vec<(u64, std::path::PathBuf)> = std::fs::read_dir(&dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| {
            let p = e.ok()?.path();
            let step = agents::checkpoint::snapshot_step(p.file_name()?.to_str()?)?;
            Some((step, p))
        })
        .collect();
    snaps.sort();
    snaps
        .into_iter()
        .map(|(step, p)| {
            Ok((
                step,
                evaluate_checkpoint(run, &p, trials, seed, false, (Mode::Eval, weights), None)?,
            ))
        })
        .collect()
}

pub fn evaluate_checkpoint(
    run: &Path,
    ck: &Path,
    trials: u32,
    seed: u64,
    disturb: bool,
    (mode, weights): (Mode, EvalWeights),
    trace: Option<&mut dyn Write>,
) -> Result<EvalReport> {
    let (agent, task, spread) = load_agent(run, ck, weights)?;
    let setup = EvalSetup {
        task,
        spread,
        seed,
        trials,
        disturb,
        mode,
    };
    evaluate_with(&agent, &setup, trace)
}

/// The first observation of evaluation episodes `0..n` of `seed` (their resets alone): the
/// fixed states the value distribution is read at, the same for every stage and run.
pub fn start_observations(
    task: TaskId,
    spread: Spread,
    seed: u64,
    n: u32,
) -> Result<Vec<Vec<f32>>> {
    let mut cfg = EnvConfig::new(task, seed);
    cfg.spread = spread;
    cfg.reward = RewardMode::Sparse;
    let mut env = Env::new(cfg)?;
    (0..n)
        .map(|i| {
            env.set_next_episode(u64::from(i));
            Ok(env.reset().to_vec())
        })
        .collect()
}

/// Every critic's atoms at a state and the policy's action there, and their readout.
pub type StateValues = (Vec<f32>, agents::CriticReadout);

/// What checkpoint `ck` of `run` makes of each of `states` with its deterministic action
/// there (the evaluation's weights): every critic's atoms (`Agent::critic_atoms_at`) and
/// their readout. Also the agent's configuration (atoms per critic, tau_th).
pub fn value_distribution(
    run: &Path,
    ck: &Path,
    states: &[Vec<f32>],
) -> Result<(AgentConfig, Vec<StateValues>)> {
    let (agent, task, _) = load_agent(run, ck, EvalWeights::Averaged)?;
    let mut policy = snapshot_policy(&agent, 0, Mode::Eval)?;
    let mut action = vec![0.0f32; task.spec().action.dim()];
    let a = agent.config().act_dim;
    let out = states
        .iter()
        .map(|obs| {
            let d = policy.act(obs, Mode::Eval)?;
            to_env_action(&d, &mut action);
            let atoms = agent.critic_atoms_at(obs, &action[..a])?;
            let readout = agent.readout_of_atoms(&atoms);
            Ok((atoms, readout))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((agent.config().clone(), out))
}

/// The agent of checkpoint `ck` of `run` as its `config.toml` and the checkpoint describe it,
/// with the run's task and layout.
fn load_agent(run: &Path, ck: &Path, weights: EvalWeights) -> Result<(Agent, TaskId, Spread)> {
    let cfg_path = run.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("reading {}", cfg_path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", cfg_path.display()))?;
    // Multi-process runs write [run], in-process ones [train].
    let run_key = |k: &str| {
        ["run", "train"]
            .iter()
            .find_map(|s| table.get(*s)?.get(k)?.as_str())
    };
    let task = run_key("task").context("the run's config names no task")?;
    let task: TaskId = task.parse().map_err(anyhow::Error::msg)?;
    // Runs made before `spread` existed used the wide layout.
    let spread = simhost::process::parse_spread(run_key("spread").unwrap_or("wide"))?;
    let agent_table = table
        .get("agent")
        .and_then(|a| a.as_table())
        .context("the run's config has no [agent] section")?;
    // The configuration the checkpoint records; a config.toml that disagrees is refused.
    let mut cfg = crate::runfolder::eval_config(run, ck, agent_table)?;
    crate::validate::agent_for_task(&cfg, task)?;
    if weights == EvalWeights::Latest {
        // No averaged networks: evaluation acts with the latest ones.
        cfg.policy_average = 0.0;
    }
    let mut agent = Agent::new(&cfg)?;
    agent
        .load(ck)
        .with_context(|| format!("loading {}", ck.display()))?;
    Ok((agent, task, spread))
}

fn evaluate(
    agent: &Agent,
    task: TaskId,
    spread: Spread,
    seed: u64,
    trials: u32,
) -> Result<(f64, f64, f64)> {
    let setup = EvalSetup {
        task,
        spread,
        seed,
        trials,
        disturb: false,
        mode: Mode::Eval,
    };
    let e = evaluate_with(agent, &setup, None)?;
    Ok((e.success_rate, e.violation_rate, e.mean_episode_len))
}

/// One evaluation episode, for looking at how a policy fails.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeTrace {
    pub len: u32,
    pub success: bool,
    pub violation: Option<&'static str>,
    pub max_dense: f32,
    pub final_dense: f32,
    pub gripper_changes: u32,
    /// The task's progress level at the start and the end, where its dense reward is a
    /// per-step change (Arrange-Boxes: minus the boxes' summed distance to their pads, m;
    /// Straighten-Rope: minus the rope's deviation from its line).
    pub level: Option<(f32, f32)>,
}

impl EpisodeTrace {
    /// `success`, the violated rule, or `timeout`.
    pub fn outcome(&self) -> &'static str {
        outcome(self.success, self.violation)
    }
}

fn outcome(success: bool, violation: Option<&'static str>) -> &'static str {
    match (success, violation) {
        (true, _) => "success",
        (false, Some(v)) => v,
        (false, None) => "timeout",
    }
}

/// What an evaluation runs: task, layout, seeds and how the policy acts.
struct EvalSetup {
    task: TaskId,
    spread: Spread,
    seed: u64,
    trials: u32,
    disturb: bool,
    mode: Mode,
}

/// The header of `gains eval --trace`: one row per control step, the observation the policy
/// saw (fields as the task names them, `p_tcp.0` ..), the action the env got, the action the
/// task's expert would have taken there (`e.*`), what the critics make of both (`q.*`: the
/// actor's Q; `lo.*`: the pessimistic lower-tail score; empty for a method without critics),
/// the critics' average and what a Bellman target takes of the policy's action (`avg.pi`,
/// `tgt.pi`: their difference is one backup's pessimism),
/// the dense progress after the step and, on an episode's last step, how it ended.
fn trace_header(spec: &simhost::task::TaskSpec) -> String {
    let mut cols = vec!["episode".to_string(), "step".to_string()];
    for f in spec.obs {
        cols.extend((0..f.dim).map(|i| format!("{}.{i}", f.name)));
    }
    for p in ["a", "e"] {
        cols.extend(spec.action.continuous.iter().map(|c| format!("{p}.{c}")));
        cols.extend(spec.action.discrete.map(|d| format!("{p}.{d}")));
    }
    for c in [
        "q.pi",
        "q.expert",
        "lo.pi",
        "lo.expert",
        "avg.pi",
        "tgt.pi",
        "progress",
        "end",
    ] {
        cols.push(c.to_string());
    }
    cols.join(",")
}

/// `q.pi, q.expert, lo.pi, lo.expert, avg.pi, tgt.pi` of a trace row from the policy's
/// readout (`None`: the method has no critics, the fields stay empty).
fn trace_critics(
    w: &mut dyn Write,
    agent: &Agent,
    pi: Option<agents::CriticReadout>,
    obs: &[f32],
    expert: &[f32],
) -> Result<()> {
    let Some(p) = pi else {
        write!(w, ",,,,,,")?;
        return Ok(());
    };
    let e = agent.critic_readout(obs, &expert[..agent.config().act_dim])?;
    write!(
        w,
        ",{},{},{},{},{},{}",
        p.q, e.q, p.lower_tail, e.lower_tail, p.mean, p.target
    )?;
    Ok(())
}

/// Threads an evaluation may use: `RAYON_NUM_THREADS` where set (`gains experiment` gives each
/// job its share of the CPUs), else every CPU.
fn eval_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The trials are independent (each episode's reset comes from its index): the deterministic
/// policy's evaluation splits them over [`eval_threads`] threads, each with its own env, and
/// puts the episodes back in order, so the report is the sequential one's. An exploring
/// evaluation (one random stream) and a trace stay sequential.
fn evaluate_with(
    agent: &Agent,
    setup: &EvalSetup,
    trace: Option<&mut dyn Write>,
) -> Result<EvalReport> {
    if trace.is_some() || setup.mode != Mode::Eval {
        return evaluate_range(agent, setup, 0..setup.trials, trace);
    }
    evaluate_split(agent, setup, eval_threads())
}

/// The deterministic evaluation over `threads` threads (see [`evaluate_with`]).
fn evaluate_split(agent: &Agent, setup: &EvalSetup, threads: usize) -> Result<EvalReport> {
    let threads = threads.min(setup.trials as usize);
    if threads < 2 {
        return evaluate_range(agent, setup, 0..setup.trials, None);
    }
    let per = setup.trials.div_ceil(threads as u32);
    let parts: Vec<Result<EvalReport>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..setup.trials)
            .step_by(per as usize)
            .map(|from| {
                let to = (from + per).min(setup.trials);
                sc.spawn(move || evaluate_range(agent, setup, from..to, None))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation thread panicked")))
            })
            .collect()
    });
    let mut episodes = Vec::with_capacity(setup.trials as usize);
    let mut starts = Vec::with_capacity(setup.trials as usize);
    for p in parts {
        let p = p?;
        episodes.extend(p.episodes);
        starts.extend(p.starts);
    }
    Ok(summarise(setup.trials, episodes, &starts, agent))
}

/// The report of `episodes` (in trial order) and each one's (Q at the start, return).
fn summarise(
    trials: u32,
    episodes: Vec<EpisodeTrace>,
    starts: &[(f64, f64)],
    agent: &Agent,
) -> EvalReport {
    let has_critics = !agent.nets().critics.is_empty();
    let n = f64::from(trials.max(1));
    let share = |f: fn(&EpisodeTrace) -> bool| episodes.iter().filter(|e| f(e)).count() as f64 / n;
    // Summed in trial order, however the trials were split.
    let (q_sum, ret_sum) = starts
        .iter()
        .fold((0.0, 0.0), |(q, r), &(a, b)| (q + a, r + b));
    EvalReport {
        success_rate: share(|e| e.success),
        violation_rate: share(|e| e.violation.is_some()),
        mean_episode_len: episodes.iter().map(|e| f64::from(e.len)).sum::<f64>() / n,
        trials,
        q_start: has_critics.then_some(q_sum / n),
        return_start: ret_sum / n,
        episodes,
        starts: Vec::new(),
    }
}

/// Trials `range` (their episode indices) in one env, in order.
fn evaluate_range(
    agent: &Agent,
    setup: &EvalSetup,
    range: std::ops::Range<u32>,
    mut trace: Option<&mut dyn Write>,
) -> Result<EvalReport> {
    let mut policy = snapshot_policy(agent, setup.seed, setup.mode)?;
    let mut cfg = EnvConfig::new(setup.task, setup.seed);
    cfg.spread = setup.spread;
    cfg.reward = RewardMode::Sparse;
    cfg.disturb = setup.disturb;
    let mut env = Env::new(cfg)?;
    env.set_next_episode(u64::from(range.start));
    let mut action = vec![0.0f32; env.spec().action.dim()];
    let mut expert = action.clone();
    let mut episodes = Vec::with_capacity(range.len());
    let mut starts = Vec::with_capacity(range.len());
    let n_cont = env.spec().action.continuous.len();
    if let Some(w) = trace.as_mut() {
        writeln!(w, "{}", trace_header(env.spec()))?;
    }
    let gamma = f64::from(agent.config().gamma);
    let act_dim = agent.config().act_dim;
    anyhow::ensure!(
        act_dim <= n_cont,
        "the run's agent drives {act_dim} continuous action components, {} has {n_cont}",
        setup.task.name()
    );
    let has_critics = !agent.nets().critics.is_empty();
    for episode in range {
        let mut q0 = 0.0f64;
        let mut obs = env.reset().to_vec();
        let level0 = setup.task.progress_level(&obs);
        policy.new_episode();
        let (mut max_dense, mut changes, mut last_grip) = (f32::MIN, 0u32, None);
        let (mut ret, mut disc, mut first) = (0.0f64, 1.0f64, true);
        loop {
            let d = policy.act(&obs, setup.mode)?;
            to_env_action(&d, &mut action);
            // The critics' view of the policy's action: for q_start, and every step of a trace.
            let pi = if has_critics && (first || trace.is_some()) {
                Some(agent.critic_readout(&obs, &action[..act_dim])?)
            } else {
                None
            };
            if first && let Some(r) = pi {
                q0 = f64::from(r.q);
            }
            first = false;
            if let Some(&g) = action.get(n_cont) {
                changes += u32::from(last_grip.is_some_and(|l| l != g));
                last_grip = Some(g);
            }
            if trace.is_some() {
                // The expert decides from the current state alone (no side effects).
                env.expert_action(&mut expert);
            }
            let o = env.step(&action)?;
            if let Some(w) = trace.as_mut() {
                let end = if o.terminated || o.truncated {
                    outcome(o.success, o.violation.map(|v| v.name()))
                } else {
                    ""
                };
                write!(w, "{episode},{}", o.step.saturating_sub(1))?;
                for v in obs.iter().chain(&action).chain(&expert) {
                    write!(w, ",{v}")?;
                }
                trace_critics(&mut **w, agent, pi, &obs, &expert)?;
                writeln!(w, ",{},{end}", o.dense_reward)?;
            }
            obs.copy_from_slice(env.obs());
            max_dense = max_dense.max(o.dense_reward);
            // The sparse env already pays -1 for a violation.
            ret += disc * f64::from(o.reward);
            disc *= gamma;
            if o.terminated || o.truncated {
                starts.push((q0, ret));
                episodes.push(EpisodeTrace {
                    len: o.step,
                    success: o.success,
                    violation: o.violation.map(|v| v.name()),
                    max_dense,
                    final_dense: o.dense_reward,
                    gripper_changes: changes,
                    level: level0.zip(setup.task.progress_level(&obs)),
                });
                break;
            }
        }
    }
    if let Some(w) = trace.as_mut() {
        w.flush()?;
    }
    let n = episodes.len() as u32;
    let mut r = summarise(n, episodes, &starts, agent);
    r.starts = starts;
    Ok(r)
}

/// The chain's `[run]` configuration for these options (lockstep, the run's own id).
fn run_config(opt: &TrainOptions) -> RunConfig {
    let mut rc = RunConfig::default();
    rc.run.task = opt.task.name().into();
    rc.run.method = opt.method.as_str().into();
    rc.run.seed = opt.seed;
    rc.run.steps = opt.steps;
    rc.run.mode = shm_schema::config::Mode::Lockstep;
    rc.run.reward = match opt.reward {
        RewardMode::Sparse => "sparse",
        RewardMode::SparseTimePenalty => "sparse-time-penalty",
        RewardMode::Dense => "dense",
    }
    .into();
    rc.run.spread = opt.spread.name().into();
    // Fixed, so a seed replays the same frames (the id is in every message).
    rc.run.run_id = opt.seed ^ 0x1_0000_0000;
    rc.teleop = opt.teleop.clone();
    rc.agent = toml::from_str(&opt.agent.to_toml_string().unwrap_or_default()).unwrap_or_default();
    rc.learner.warmup = opt.warmup;
    rc.learner.utd = opt.utd;
    rc
}

/// [`run_config`] under the stall rule the run started with (`None`: before the following
/// rule, which a resumed run from then goes on without).
fn chain_config(opt: &TrainOptions, stall_rule: Option<u32>) -> RunConfig {
    let mut rc = run_config(opt);
    if stall_rule.is_none() && rc.teleop.sim.follow_cos.is_none() {
        rc.teleop.sim.follow_cos = Some(teleop::operator::FOLLOW_OFF);
        if rc.teleop.operator.starts_with("sim-") {
            eprintln!(
                "gains: {} started before the simulated operators' following rule; it \
                 continues without it (follow_cos = {})",
                opt.out.display(),
                teleop::operator::FOLLOW_OFF
            );
        }
    }
    rc
}

/// `<out>/resume.json`: where a stopped in-process run continues.
const RESUME: &str = "resume.json";
const RESUME_SCHEMA: &str = "gains-inprocess-resume-1";
/// Two checkpoint slots: a point's checkpoint never overwrites the one `resume.json` still
/// names, so a run killed while writing keeps its previous point whole.
const SLOTS: [&str; 2] = ["resume-a.safetensors", "resume-b.safetensors"];
/// The files the trainer and its chain append to, cut back to a point's lengths on resume.
const APPENDED: [&str; 4] = ["eval.csv", "metrics.csv", "events.csv", "operator.csv"];

/// A resume point: the first episode start after each evaluation. There the trainer closes
/// the episode, checkpoints the agent, and rebuilds its chain from [`Start`] alone (an
/// uninterrupted run as well), so what follows depends only on what this file and the
/// checkpoint hold: a resumed run continues exactly as the uninterrupted one.
#[derive(Serialize, Deserialize)]
struct ResumePoint {
    schema: String,
    /// The options the run was started with (`out` and `resume` aside): a resume must give
    /// the same ones.
    options: String,
    /// The agent's checkpoint (a file under `checkpoints/`) and its update count.
    checkpoint: String,
    updates: u64,
    start: Start,
    points: u64,
    interv_steps: u64,
    violations: u64,
    alpha: f32,
    window: Window,
    recent: std::collections::VecDeque<bool>,
    curve: Vec<EvalPoint>,
    wall_s: f64,
    buffers: (u64, u64),
    /// The learner's batch sampler.
    sampler: agents::rngstate::RngState,
    /// Lengths of [`APPENDED`] at the point.
    files: Vec<u64>,
    /// The update's threads (`agents::threads()`): its float sums follow them, so a run
    /// continued on another count is not the uninterrupted run to the digit. `None`: a point
    /// from before it was recorded.
    #[serde(default)]
    threads: Option<usize>,
    /// The simulated operators' stall rule the run started with ([`STALL_RULE`]); `None`: a
    /// run from before the following rule (`teleop::operator`, `follow_cos`), which a resume
    /// keeps so the run goes on as it began.
    #[serde(default)]
    stall_rule: Option<u32>,
}

/// The stall rule of this gains: a step that follows the expert is no stall.
const STALL_RULE: u32 = 2;

fn options_fingerprint(opt: &TrainOptions) -> String {
    let mut o = opt.clone();
    o.out = PathBuf::new();
    o.resume = false;
    // Snapshots change nothing of the run.
    o.snapshots = Vec::new();
    format!("{o:?}")
}

/// The leaves of a `{:?}` text of nested structs: `path.to.field` -> its value's text.
fn debug_leaves(text: &str) -> std::collections::BTreeMap<String, String> {
    let mut out = std::collections::BTreeMap::new();
    let mut path: Vec<String> = Vec::new();
    let b = text.as_bytes();
    let mut i = text.find('{').map_or(b.len(), |p| p + 1);
    while i < b.len() {
        // `name: value`, `}` closing a struct, or separators.
        match b[i] {
            b'}' => {
                path.pop();
                i += 1;
            }
            b',' | b' ' => i += 1,
            _ => {
                let Some(colon) = text[i..].find(": ").map(|c| i + c) else {
                    break;
                };
                let name = text[i..colon].trim().to_string();
                let v = colon + 2;
                // A nested struct: `Type { ...`.
                let word_end = text[v..]
                    .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .map_or(b.len(), |e| v + e);
                if text[word_end..].starts_with(" {") && word_end > v {
                    path.push(name);
                    i = word_end + 2;
                    continue;
                }
                // A leaf: up to the `,` or `}` at depth 0 (quotes, brackets, parens nest).
                let (mut depth, mut j, mut quoted) = (0i32, v, false);
                while j < b.len() {
                    match b[j] {
                        b'\\' if quoted => j += 1,
                        b'"' => quoted = !quoted,
                        b'[' | b'(' | b'{' if !quoted => depth += 1,
                        b']' | b')' | b'}' if !quoted && depth > 0 => depth -= 1,
                        b',' | b'}' if !quoted && depth == 0 => break,
                        _ => {}
                    }
                    j += 1;
                }
                let key = path
                    .iter()
                    .chain(std::iter::once(&name))
                    .cloned()
                    .collect::<Vec<_>>();
                out.insert(key.join("."), text[v..j].trim().to_string());
                i = j;
            }
        }
    }
    out
}

/// Whether the options a resume point recorded (`run`) are the ones `given` now: every
/// recorded field equal; a field the run's gains did not have yet is accepted at a neutral
/// value (off, zero, none, empty: what the older gains did without it), so an upgrade does
/// not strand a run. `Err` lists the differences.
fn same_options(run: &str, given: &str) -> std::result::Result<(), Vec<String>> {
    // The budget may change on a resume (a larger one trains the run on).
    let leaves = |t: &str| {
        let mut l = debug_leaves(t);
        l.remove("steps");
        l
    };
    let (r, g) = (leaves(run), leaves(given));
    let neutral = ["0.0", "0", "false", "None", "[]", "\"\""];
    let mut diff: Vec<String> = r
        .iter()
        .filter(|(k, v)| g.get(*k) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k}: {v} in the run, {} now",
                g.get(k).map_or("absent", String::as_str)
            )
        })
        .collect();
    diff.extend(
        g.iter()
            .filter(|(k, v)| !r.contains_key(*k) && !neutral.contains(&v.as_str()))
            .map(|(k, v)| format!("{k}: {v} now, a setting the run's gains did not have")),
    );
    if diff.is_empty() { Ok(()) } else { Err(diff) }
}

/// The steps the run in `out` was last asked for (its config.toml's `[train] steps`): a
/// resume may ask for more, never for other options.
fn asked_steps(out: &Path) -> Result<u64> {
    crate::experiment::read_run_config(out)?
        .train
        .get("steps")
        .and_then(toml::Value::as_integer)
        .and_then(|s| u64::try_from(s).ok())
        .with_context(|| {
            format!(
                "{} records no [train] steps",
                out.join("config.toml").display()
            )
        })
}

/// Whether the in-process run in `dir` started before the simulated operators' following
/// rule (its resume point records no stall rule); false without a readable point.
pub fn started_before_following_rule(dir: &Path) -> bool {
    // Only the two fields: a point of this schema from any gains since.
    #[derive(Deserialize)]
    struct Rule {
        schema: String,
        #[serde(default)]
        stall_rule: Option<u32>,
    }
    std::fs::read_to_string(dir.join(RESUME))
        .ok()
        .and_then(|t| serde_json::from_str::<Rule>(&t).ok())
        .is_some_and(|p| p.schema == RESUME_SCHEMA && p.stall_rule.is_none())
}

/// `<out>/resume.json`, read and of this gains's schema; `None` where there is none.
fn load_resume_point(out: &Path) -> Result<Option<ResumePoint>> {
    let path = out.join(RESUME);
    if !path.exists() {
        return Ok(None);
    }
    let p: ResumePoint = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("{} is damaged", path.display()))?;
    if p.schema != RESUME_SCHEMA {
        bail!(
            "{} is of schema {:?}, this gains writes {RESUME_SCHEMA:?}",
            path.display(),
            p.schema
        );
    }
    Ok(Some(p))
}

/// The resume point of `opt.out`, its options checked against `opt`'s (`steps` aside: a
/// larger `--steps` trains the run on, as the multi-process runtime does; see
/// [`same_options`]).
fn read_resume_point(opt: &TrainOptions) -> Result<Option<ResumePoint>> {
    let Some(p) = load_resume_point(&opt.out)? else {
        return Ok(None);
    };
    let given = options_fingerprint(opt);
    if let Err(diff) = same_options(&p.options, &given) {
        bail!(
            "--resume needs the options the run in {} was started with (see its config.toml); \
             these differ:\n  {}",
            opt.out.display(),
            diff.join("\n  ")
        );
    }
    if let Some(t) = p.threads.filter(|&t| t != agents::threads()) {
        eprintln!(
            "gains: {} was trained with {t} update threads, this process has {} \
             (RAYON_NUM_THREADS): it continues, but not to the digit as it would have",
            opt.out.display(),
            agents::threads()
        );
    }
    Ok(Some(p))
}

/// Cuts each appended file back to `lens` (0: removed), so a resumed run writes on from
/// its point.
fn cut_files(out: &Path, lens: &[u64]) -> Result<()> {
    for (name, &len) in APPENDED.iter().zip(lens) {
        let path = out.join(name);
        if len == 0 {
            match std::fs::remove_file(&path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("removing {}", path.display()));
                }
                _ => {}
            }
            continue;
        }
        let f = crate::runfolder::open_nofollow(&path, true)
            .with_context(|| format!("opening {}", path.display()))?;
        let have = f.metadata()?.len();
        if have < len {
            bail!(
                "{} is {have} bytes, shorter than at its resume point ({len}): it was changed \
                 outside the run",
                path.display()
            );
        }
        f.set_len(len)?;
    }
    Ok(())
}

fn file_lens(out: &Path) -> Vec<u64> {
    APPENDED
        .iter()
        .map(|n| std::fs::metadata(out.join(n)).map_or(0, |m| m.len()))
        .collect()
}

/// A fresh learner's start from demonstrations: the intervention buffer pre-filled, the
/// observation normalisation fitted to them (with `obs_norm`), IBRL's BC policy pre-trained
/// on them; all before the first environment step.
/// Returns the BC losses of the pre-training, in order (empty for a method without).
pub fn start_from_demos(
    learner: &mut Learner,
    demos: &agents::demos::Demos,
    obs_norm: bool,
) -> Result<Vec<f32>> {
    learner
        .prefill(&demos.records)
        .with_context(|| format!("pre-filling from {}", demos.dir.display()))?;
    if obs_norm {
        let (shift, scale) = agents::demos::obs_normalisation(&demos.records);
        learner.agent.set_obs_normalization(shift, scale)?;
    }
    let mut losses = Vec::new();
    learner.pretrain_bc(|_, l| losses.push(l))?;
    Ok(losses)
}

pub fn train(opt: &TrainOptions, mut progress: impl FnMut(&EvalPoint)) -> Result<TrainReport> {
    if opt.steps == 0 {
        bail!("--steps must be positive");
    }
    // Checked before anything is created.
    let demos = match &opt.demos {
        Some(d) => Some(crate::demos::load_for(
            d,
            opt.task,
            opt.spread.name(),
            crate::demos::reward_name(opt.reward),
        )?),
        None => None,
    };
    // The warm-up does not fit the normalisation again over the demonstrations'.
    let norm_from_demos = demos.is_some() && opt.obs_norm;
    std::fs::create_dir_all(&opt.out).with_context(|| format!("creating {}", opt.out.display()))?;
    let spec = *opt.task.spec();
    let n_cont = spec.action.continuous.len();
    // The agent's continuous components: the leading ones of the task's.
    let driven = opt.agent.act_dim;
    anyhow::ensure!(
        driven <= n_cont,
        "[agent] act_dim = {driven}, but {} has {n_cont} continuous action components",
        opt.task.name()
    );
    let last = opt.out.join("checkpoints").join("latest.safetensors");
    // A finished run trains on when a larger --steps is asked for: from its last resume
    // point (before the end), so its figures are those of one run of the larger budget.
    // The finished run's budget.
    let finished = if opt.resume && last.exists() {
        Some(asked_steps(&opt.out)?)
    } else {
        None
    };
    if let Some(done) = finished.filter(|&done| opt.steps <= done) {
        bail!(
            "--resume: the run in {} is finished ({} is its final checkpoint, after {done} \
             steps); nothing was changed. `gains eval --run {}` evaluates it, a --steps \
             above {done} trains it on, --overwrite starts it over",
            opt.out.display(),
            last.display(),
            opt.out.display()
        );
    }
    let point = if opt.resume {
        read_resume_point(opt)?
    } else {
        None
    };
    if let Some(p) = point.as_ref().filter(|p| p.start.steps >= opt.steps) {
        bail!(
            "--resume: {} continues from {} env steps, at or past the --steps {} asked for; \
             nothing was changed",
            opt.out.display(),
            p.start.steps,
            opt.steps
        );
    }
    if finished.is_some() && point.is_none() {
        bail!(
            "--resume: {} is finished but has no resume point ({RESUME}) to train on from; \
             nothing was changed",
            opt.out.display()
        );
    }
    if opt.resume && point.is_none() {
        eprintln!(
            "gains: {} has no resume point yet (none before the first evaluation after \
             warm-up): starting the run over",
            opt.out.display()
        );
    }
    let ck_dir = opt.out.join("checkpoints");
    let stall_rule = point.as_ref().map_or(Some(STALL_RULE), |p| p.stall_rule);
    let rc = chain_config(opt, stall_rule);
    // The learner's core (buffers, updates, IBRL's pre-training) and the chain of the
    // other roles' cores, as the processes run them.
    let mut learner = match &point {
        None => {
            // A fresh run (or one stopped before its first point): nothing earlier mixes in.
            cut_files(&opt.out, &[0; APPENDED.len()])?;
            let _ = std::fs::remove_dir_all(opt.out.join("buffers"));
            let mut l = Learner::open(&opt.out, &opt.agent)?;
            if let Some(d) = &demos {
                start_from_demos(&mut l, d, opt.obs_norm)?;
            }
            l
        }
        Some(p) => {
            let ck = ck_dir.join(&p.checkpoint);
            // The agent as the checkpoint records it (with the normalisation fitted then).
            let cfg = crate::runfolder::checkpoint_info(&ck)?
                .config
                .with_context(|| format!("{} records no configuration", ck.display()))?;
            let mut l = Learner::open(&opt.out, &cfg)?;
            l.agent
                .load(&ck)
                .with_context(|| format!("loading {}", ck.display()))?;
            if l.agent.counters().updates != p.updates {
                bail!(
                    "{} holds {} updates, {RESUME} expects {}",
                    ck.display(),
                    l.agent.counters().updates,
                    p.updates
                );
            }
            l.buffers.rewind(p.buffers)?;
            anyhow::ensure!(
                l.set_sampler_state(&p.sampler),
                "{RESUME}: a malformed sampler state"
            );
            // Checked: from here on the folder is changed.
            cut_files(&opt.out, &p.files)?;
            if let Some(done) = finished {
                // The shorter run's final policy stays beside the longer one's.
                let keep = last.with_file_name(format!("final-{done}.safetensors"));
                std::fs::rename(&last, &keep)
                    .with_context(|| format!("moving {} to {}", last.display(), keep.display()))?;
                eprintln!(
                    "gains: training {} on to {} steps from its resume point at {} steps (the \
                     shorter run's final policy: {})",
                    opt.out.display(),
                    opt.steps,
                    p.start.steps,
                    keep.display()
                );
            }
            // The budget asked for now, so a later resume compares with it.
            write_config(opt, l.agent.config())?;
            l
        }
    };
    // Updates start at `warmup` steps, however few that is (the processes' learner waits
    // for a batch as well).
    learner.min_transitions = 1;
    let mut chain = match &point {
        None => Chain::new(&rc, &opt.out)?,
        Some(p) => Chain::at(&rc, &opt.out, &p.start)?,
    };
    let append = |name: &str| -> Result<std::fs::File> {
        Ok(crate::runfolder::open_nofollow(&opt.out.join(name), true)?)
    };
    let (mut eval_csv, mut metrics) = (append("eval.csv")?, append("metrics.csv")?);
    if point.is_none() {
        if demos.is_some() {
            // The normalisation fitted and the BC policy pre-trained: the actor acts with
            // them from the first step.
            write_config(opt, learner.agent.config())?;
            chain
                .actor
                .offer_weights(&learner::weights_blob(&learner)?, WeightSwap::Step)?;
        } else {
            write_config(opt, &opt.agent)?;
        }
        writeln!(
            eval_csv,
            "env_steps,updates,train_return,success_rate,violation_rate,mean_episode_len,wall_s"
        )?;
        writeln!(metrics, "{METRICS_HEADER}")?;
    }

    let mut start = Instant::now();
    let (mut updates, mut interv_steps, mut violations) = (0u64, 0u64, 0u64);
    let mut curve = Vec::new();
    let mut out = std::collections::VecDeque::new();
    let mut synced = 0u64;
    let mut last = agents::UpdateStats::default();
    let mut ep_return = 0.0f64;
    let (mut ep_steps, mut ep_interv) = (0u64, 0u64);
    let mut recent = std::collections::VecDeque::with_capacity(RECENT + 1);
    let mut win = Window::default();
    let mut obs_stats = ObsStats::default();
    let mut points = 0u64;
    let mut due_point = false;
    if let Some(p) = point {
        updates = p.updates;
        (interv_steps, violations) = (p.interv_steps, p.violations);
        last.alpha = p.alpha;
        win = p.window;
        recent = p.recent;
        curve = p.curve;
        points = p.points;
        start -= std::time::Duration::from_secs_f64(p.wall_s);
        chain
            .actor
            .offer_weights(&learner::weights_blob(&learner)?, WeightSwap::Step)?;
        synced = updates;
    }
    let discrete = spec.action.discrete.is_some();
    while chain.plant.steps < opt.steps {
        // The actor takes the learner's weights every `sync_every` updates.
        if updates >= synced + opt.sync_every {
            chain
                .actor
                .offer_weights(&learner::weights_blob(&learner)?, WeightSwap::Step)?;
            synced = updates;
        }
        let c = chain.cycle(&mut out)?;
        for t in out.drain(..) {
            learner::store(&mut learner, &t)?;
        }
        let verdict = Verdict::from_u32(c.command.verdict);
        if matches!(verdict, Some(Verdict::Terminate | Verdict::Reset)) {
            // The watchdog ended the episode at this frame (its last).
            let reason = shm_schema::Reason::from_u32(c.command.reason);
            let violated = reason.is_violation();
            if violated {
                // The last step's reward is a broken rule's (the frame carries its task part).
                let r = hilrm::step_reward(
                    opt.reward,
                    spec.success_reward,
                    false,
                    // `step_reward` only asks whether a rule was broken.
                    Some(hilrm::Violation::WorkspaceExit),
                    c.frame.dense_reward,
                );
                ep_return += f64::from(r.reward - c.frame.reward);
                violations += 1;
            }
            let success = match verdict {
                Some(Verdict::Reset) => c.frame.has(shm_schema::frame::SUCCESS),
                _ => reason.terminated_as() == shm_schema::EpisodeEnd::Success,
            };
            win.returns += ep_return;
            win.episodes += 1;
            win.successes += u32::from(success);
            win.violations += u32::from(violated);
            win.episode_interv += ep_interv as f64 / ep_steps.max(1) as f64;
            win.episode_len += if success && ep_interv > 0 {
                f64::from(spec.episode_len)
            } else {
                ep_steps as f64
            };
            recent.push_back(success);
            if recent.len() > RECENT {
                recent.pop_front();
            }
            ep_return = 0.0;
            (ep_steps, ep_interv) = (0, 0);
            if due_point {
                due_point = false;
                points += 1;
                let Some(at) = chain.start(points) else {
                    bail!("the plant did not start an episode after the watchdog ended one");
                };
                // The episode's last transition, then the chain again from `at` alone.
                chain.actor.end_episode(&chain.plant.frame, &mut out);
                for t in out.drain(..) {
                    learner::store(&mut learner, &t)?;
                }
                chain.flush()?;
                let slot = SLOTS[(points % 2) as usize];
                std::fs::create_dir_all(&ck_dir)?;
                learner.agent.save(&ck_dir.join(slot))?;
                chain = Chain::at(&rc, &opt.out, &at)?;
                chain
                    .actor
                    .offer_weights(&learner::weights_blob(&learner)?, WeightSwap::Step)?;
                synced = updates;
                let p = ResumePoint {
                    schema: RESUME_SCHEMA.into(),
                    options: options_fingerprint(opt),
                    checkpoint: slot.into(),
                    updates,
                    start: at,
                    points,
                    interv_steps,
                    violations,
                    alpha: last.alpha,
                    window: std::mem::take(&mut win),
                    recent: recent.clone(),
                    curve: curve.clone(),
                    wall_s: start.elapsed().as_secs_f64(),
                    buffers: learner.buffers.pushed(),
                    sampler: learner.sampler_state(),
                    threads: Some(agents::threads()),
                    stall_rule,
                    files: file_lens(&opt.out),
                };
                let tmp = opt.out.join(format!("{RESUME}.tmp"));
                crate::runfolder::write_nofollow(&tmp, serde_json::to_string(&p)?)?;
                std::fs::rename(&tmp, opt.out.join(RESUME))?;
                win = p.window;
            }
        }
        if !c.stepped {
            continue;
        }
        let now = chain.plant.frame;
        let steps = chain.plant.steps;
        let intervening = now.applied_source == shm_schema::Source::Intervention as u32;
        win.steps += 1;
        win.interv_steps += u64::from(intervening);
        interv_steps += u64::from(intervening);
        ep_steps += 1;
        ep_interv += u64::from(intervening);
        if now.applied_source == shm_schema::Source::Policy as u32 {
            win.policy_steps += 1;
            win.grip_close += u64::from(discrete && c.action.policy[n_cont] == 1.0);
        }
        ep_return += f64::from(now.reward);
        if opt.obs_norm && !norm_from_demos && steps <= opt.warmup {
            obs_stats.add(now.obs());
            if steps == opt.warmup.max(1) {
                let (shift, scale) = obs_stats.shift_scale();
                learner.agent.set_obs_normalization(shift, scale)?;
                chain
                    .actor
                    .offer_weights(&learner::weights_blob(&learner)?, WeightSwap::Step)?;
                write_config(opt, learner.agent.config())?;
            }
        }
        if steps >= opt.warmup {
            for _ in 0..opt.utd {
                if let Some(st) = learner.train_step()? {
                    last = st;
                    win.add_update(&last);
                    updates += 1;
                }
            }
        }
        if opt.snapshots.contains(&steps) {
            std::fs::create_dir_all(&ck_dir)?;
            learner
                .agent
                .save(&ck_dir.join(agents::checkpoint::snapshot_file(steps)))?;
        }
        if steps % opt.eval_every == 0 || steps == opt.steps {
            let (sr, vr, len) = evaluate(
                &learner.agent,
                opt.task,
                opt.spread,
                opt.seed.wrapping_add(1_000_003),
                opt.eval_trials,
            )?;
            let eps = f64::from(win.episodes.max(1));
            let p = EvalPoint {
                env_steps: steps,
                train_return: win.returns / eps,
                updates,
                success_rate: sr,
                violation_rate: vr,
                mean_episode_len: len,
                wall_s: start.elapsed().as_secs_f64(),
                train_episodes: win.episodes,
                train_success_rate: f64::from(win.successes) / eps,
                train_violation_rate: f64::from(win.violations) / eps,
                intervention_ratio: win.interv_steps as f64 / win.steps.max(1) as f64,
                episode_intervention_ratio: win.episode_interv / eps,
                train_episode_len: win.episode_len / eps,
                recent10_success_rate: recent.iter().filter(|&&x| x).count() as f64
                    / recent.len().max(1) as f64,
                grip_close_rate: win.grip_close as f64 / win.policy_steps.max(1) as f64,
                critic_loss: win.mean(win.critic_loss),
                gripper_loss: win.mean(win.gripper_loss),
                actor_loss: win.mean(win.actor_loss),
                log_pi: win.mean(win.log_pi),
                target_mean: win.mean(win.target_mean),
                alpha: last.alpha,
            };
            writeln!(
                eval_csv,
                "{},{},{:.3},{:.4},{:.4},{:.2},{:.1}",
                p.env_steps,
                p.updates,
                p.train_return,
                p.success_rate,
                p.violation_rate,
                p.mean_episode_len,
                p.wall_s
            )?;
            writeln!(
                metrics,
                "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.4},{:.3},{:.3},{:.5},{:.4},{:.4},{:.2},{:.3},{:.2},{:.2},{:.1}",
                p.env_steps,
                p.updates,
                p.train_episodes,
                p.train_return,
                p.train_success_rate,
                p.train_violation_rate,
                p.intervention_ratio,
                p.grip_close_rate,
                p.critic_loss,
                p.gripper_loss,
                p.actor_loss,
                p.log_pi,
                p.target_mean,
                p.alpha,
                p.success_rate,
                p.violation_rate,
                p.mean_episode_len,
                p.episode_intervention_ratio,
                p.train_episode_len,
                p.recent10_success_rate,
                p.wall_s
            )?;
            win = Window::default();
            progress(&p);
            curve.push(p);
            // The next episode start is a resume point (after warm-up: the normalisation
            // is fitted by then).
            due_point = steps >= opt.warmup && steps < opt.steps;
        }
    }
    chain.flush()?;
    let steps = chain.plant.steps;
    learner.checkpoint()?;
    Ok(TrainReport {
        task: opt.task.name().into(),
        method: opt.method.as_str().into(),
        seed: opt.seed,
        env_steps: steps,
        updates,
        episodes: chain.plant.episodes,
        intervention_ratio: interv_steps as f64 / steps as f64,
        violations,
        final_success_rate: curve.last().map_or(0.0, |p| p.success_rate),
        steps_to_90: curve
            .iter()
            .find(|p| p.success_rate >= 0.9)
            .map(|p| p.env_steps),
        wall_s: start.elapsed().as_secs_f64(),
        curve,
    })
}

/// The resolved configuration, so a run directory says how it was made.
fn write_config(opt: &TrainOptions, agent: &AgentConfig) -> Result<()> {
    let train = format!(
        "[train]\nmode = \"in-process\"\ntask = \"{}\"\nmethod = \"{}\"\nseed = {}\nsteps = {}\n\
         reward = \"{:?}\"\nspread = \"{}\"\noperator = \"{}\"\nwarmup = {}\nutd = {}\neval_every = {}\n\
         eval_trials = {}\nsync_every = {}\nobs_norm = {}\n{}\n",
        opt.task,
        opt.method.as_str(),
        opt.seed,
        opt.steps,
        opt.reward,
        opt.spread,
        match opt.teleop.operator.as_str() {
            "rule" => format!(
                "rule(patience {}, hold {})",
                opt.teleop.patience, opt.teleop.hold
            ),
            other => other.to_string(),
        },
        opt.warmup,
        opt.utd,
        opt.eval_every,
        opt.eval_trials,
        opt.sync_every,
        opt.obs_norm,
        opt.demos.as_ref().map_or(String::new(), |d| format!(
            "demos = {}\n",
            toml::Value::String(d.display().to_string())
        )),
    );
    // The simulated operator's overrides (`--operator-sim`), where there are any.
    let sim = if opt.teleop.sim == shm_schema::config::SimOperatorOverrides::default() {
        String::new()
    } else {
        format!("[teleop.sim]\n{}\n", toml::to_string(&opt.teleop.sim)?)
    };
    let path = opt.out.join("config.toml");
    std::fs::write(&path, train + &sim + "[agent]\n" + &agent.to_toml_string()?)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_compare_field_by_field_and_fields_added_since_are_accepted_when_neutral() {
        let l = debug_leaves(
            r#"A { x: 1, b: B { y: "a, b}", z: [1, 2] }, w: Some(C { d: 3 }), v: None }"#,
        );
        let want: Vec<(&str, &str)> = vec![
            ("b.y", r#""a, b}""#),
            ("b.z", "[1, 2]"),
            ("v", "None"),
            ("w", "Some(C { d: 3 })"),
            ("x", "1"),
        ];
        assert_eq!(
            l.iter()
                .map(|(k, v)| (k.as_str(), v.as_str()))
                .collect::<Vec<_>>(),
            want
        );
        // The budget is not compared (a resume may raise it).
        assert!(same_options("O { steps: 1000, a: 1 }", "O { steps: 1500, a: 1 }").is_ok());
        let run = "O { a: 1, s: S { k: 0.5 } }";
        assert!(same_options(run, "O { a: 1, s: S { k: 0.5, new: 0.0 }, d: None }").is_ok());
        let e = same_options(run, "O { a: 1, s: S { k: 0.5, new: 1.0 } }").unwrap_err();
        assert!(e.len() == 1 && e[0].contains("s.new: 1.0"), "{e:?}");
        let e = same_options(run, "O { a: 2, s: S { k: 0.5 } }").unwrap_err();
        assert!(
            e.len() == 1 && e[0].contains("a: 1 in the run, 2 now"),
            "{e:?}"
        );
        // The trainer's own options: many leaves, equal to themselves.
        let cfg = agent_config_for(TaskId::PickCube, Spread::Standard, Method::Gains, 0).unwrap();
        let opt = TrainOptions {
            task: TaskId::PickCube,
            method: Method::Gains,
            seed: 0,
            steps: 10,
            reward: RewardMode::Sparse,
            spread: Spread::Standard,
            teleop: TeleopSection::default(),
            warmup: 1,
            utd: 1,
            eval_every: 5,
            eval_trials: 1,
            sync_every: 1,
            obs_norm: true,
            out: PathBuf::new(),
            agent: cfg,
            resume: false,
            demos: None,
            snapshots: vec![],
        };
        let f = options_fingerprint(&opt);
        assert!(debug_leaves(&f).len() > 50, "{f}");
        assert!(same_options(&f, &f).is_ok());

        // A run from before the following rule (no `stall_rule` in its point) goes on
        // without it, unless it set one.
        let mut sim = opt.clone();
        sim.teleop.operator = "sim-inconsistent".into();
        assert_eq!(chain_config(&sim, None).teleop.sim.follow_cos, Some(2.0));
        assert_eq!(
            chain_config(&sim, Some(STALL_RULE)).teleop.sim.follow_cos,
            None
        );
        sim.teleop.sim.follow_cos = Some(0.7);
        assert_eq!(chain_config(&sim, None).teleop.sim.follow_cos, Some(0.7));
    }

    #[test]
    fn the_evaluation_reads_the_critics_start_value_and_none_without_critics() {
        for (method, has_critics) in [(Method::Gains, true), (Method::Sirius, false)] {
            let cfg = agent_config_for(TaskId::PickCube, Spread::Standard, method, 5).unwrap();
            let agent = Agent::new(&cfg).unwrap();
            let setup = EvalSetup {
                task: TaskId::PickCube,
                spread: Spread::Standard,
                seed: 5,
                trials: 2,
                disturb: false,
                mode: Mode::Eval,
            };
            let mut trace = Vec::new();
            let e = evaluate_with(&agent, &setup, Some(&mut trace)).unwrap();
            assert_eq!(e.q_start.is_some(), has_critics, "{method:?}");
            // An untrained policy on the sparse reward: no success, so the return is 0 or a
            // violation's discounted -1.
            assert!((-1.0..=0.0).contains(&e.return_start), "{}", e.return_start);
            // The trace's critic columns are filled exactly when the method has critics.
            let text = String::from_utf8(trace).unwrap();
            let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
            let q_col = header.iter().position(|h| *h == "q.pi").unwrap();
            let first: Vec<&str> = text.lines().nth(1).unwrap().split(',').collect();
            assert_eq!(
                first[q_col].is_empty(),
                !has_critics,
                "{method:?}: {first:?}"
            );
        }
    }

    #[test]
    fn demonstrations_fill_the_buffer_and_ibrl_clones_them_before_the_first_step() {
        let root = std::env::temp_dir().join(format!("gains-demos-start-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        crate::demos::record(&crate::demos::DemoOptions {
            task: TaskId::PickCube,
            episodes: 3,
            seed: 1,
            spread: Spread::Standard,
            reward: RewardMode::Sparse,
            out: root.join("d"),
        })
        .unwrap();
        let d = crate::demos::load_for(&root.join("d"), TaskId::PickCube, "standard", "sparse")
            .unwrap();
        let mut cfg =
            agent_config_for(TaskId::PickCube, Spread::Standard, Method::Ibrl, 1).unwrap();
        (cfg.hidden, cfg.batch_size, cfg.ibrl.bc_pretrain_steps) = (32, 32, 200);
        (cfg.online_capacity, cfg.intervention_capacity) = (1000, 1000);
        let mut l = Learner::open(&root.join("run"), &cfg).unwrap();
        let losses = start_from_demos(&mut l, &d, true).unwrap();
        // Before any env step: the demonstrations in the intervention buffer, nothing online.
        assert_eq!(l.buffers.pushed(), (0, d.records.len() as u64));
        assert_eq!(l.agent.counters().env_steps, 0);
        assert!(
            !l.agent.config().obs_scale.is_empty(),
            "normalisation fitted"
        );
        // The BC policy was cloned on them: all its steps, its loss well down.
        assert_eq!(l.agent.counters().bc_updates, 200);
        assert_eq!(losses.len(), 200);
        let head: f32 = losses[..10].iter().sum::<f32>() / 10.0;
        let tail: f32 = losses[190..].iter().sum::<f32>() / 10.0;
        assert!(tail < 0.5 * head, "BC loss {head} -> {tail}");
        // A method without pre-training only fills.
        let gains = agent_config_for(TaskId::PickCube, Spread::Standard, Method::Gains, 1)
            .map(|c| AgentConfig {
                hidden: 32,
                online_capacity: 1000,
                intervention_capacity: 1000,
                ..c
            })
            .unwrap();
        let mut g = Learner::open(&root.join("run-gains"), &gains).unwrap();
        assert!(start_from_demos(&mut g, &d, false).unwrap().is_empty());
        assert_eq!(g.buffers.intervention.len(), d.records.len());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn an_evaluation_split_over_threads_is_the_sequential_one() {
        // A trained-looking policy is not needed: an untrained one already ends its episodes
        // differently from trial to trial (violations, time-outs, lengths).
        let cfg = agent_config_for(TaskId::PickCube, Spread::Wide, Method::Gains, 3).unwrap();
        let agent = Agent::new(&cfg).unwrap();
        let setup = EvalSetup {
            task: TaskId::PickCube,
            spread: Spread::Wide,
            seed: 11,
            trials: 7,
            disturb: false,
            mode: Mode::Eval,
        };
        let one = evaluate_split(&agent, &setup, 1).unwrap();
        let key = |r: &EvalReport| {
            r.episodes
                .iter()
                .map(|e| (e.len, e.success, e.violation, e.final_dense.to_bits()))
                .collect::<Vec<_>>()
        };
        for threads in [2, 3, 7] {
            let split = evaluate_split(&agent, &setup, threads).unwrap();
            assert_eq!(key(&one), key(&split), "{threads} threads");
            assert_eq!(one.q_start, split.q_start, "{threads} threads");
            assert_eq!(one.return_start, split.return_start, "{threads} threads");
            assert_eq!(one.success_rate, split.success_rate);
        }
        // The episodes differ from each other: the split could have reordered them.
        let k = key(&one);
        assert!(k.iter().any(|e| *e != k[0]), "{k:?}");
    }
}
