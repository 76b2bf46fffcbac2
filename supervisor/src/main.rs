//! `gains`: the one command line of the project.

mod bench_runtime;
mod chain;
mod demos;
mod experiment;
mod inprocess;
mod launch;
mod plot;
mod report;
mod runfolder;
mod validate;
mod watch;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use simhost::{EnvConfig, RewardMode, TaskId};

#[derive(Parser)]
#[command(
    name = "gains",
    version,
    about = "Human-in-the-loop RL on robot arms (GAINS, HIL-RM)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a task's built-in expert and report success, episode length and violations.
    Expert(ExpertArgs),
    /// Record a task's built-in expert as demonstrations (successful episodes) for
    /// `train --demos`.
    Demos(DemosArgs),
    /// Train a method on a task (`--in-process`: env, agent and intervention rule in one process).
    Train(TrainArgs),
    /// Evaluate the newest checkpoint of a run: deterministic policy, no intervention.
    Eval(EvalArgs),
    /// A live run's processes, rates, drop counters and weight versions.
    Status(StatusArgs),
    /// Fig. 1 on a simulated operator: replay failure episodes five times each and print
    /// how far repeated interventions differ (frames at 30 fps).
    OperatorStats(OperatorStatsArgs),
    /// Benchmarks that print figures (`--json`: one JSON value as the last line).
    #[command(subcommand)]
    Bench(Bench),
    /// Run an experiment file's grid (tasks x methods x variants x seeds) of in-process
    /// runs, what is missing only, then `gains report` on it.
    Experiment(experiment::ExperimentArgs),
    /// An experiment's results.md, curve CSVs and plots, from its run folders.
    Report(report::ReportArgs),
}

#[derive(Args)]
struct EvalArgs {
    #[arg(long)]
    run: PathBuf,
    #[arg(long, default_value_t = 100)]
    trials: u32,
    #[arg(long, default_value_t = 1_000_003)]
    seed: u64,
    #[arg(long)]
    disturb: bool,
    /// Evaluate every snapshot (`checkpoints/step_<N>`) instead: the learning curve.
    #[arg(long)]
    curve: bool,
    /// Also print one line per episode (length, outcome, best and final progress, gripper
    /// changes): how the policy fails.
    #[arg(long)]
    episodes: bool,
    /// Act as in training (GAINS: the best of N sampled candidates by the critics' lower
    /// tail) instead of the deterministic policy: shows whether the actor lags its critics.
    #[arg(long)]
    explore: bool,
    /// Act with the latest weights instead of the averaged policy (`[agent]
    /// policy_average`): what the average adds.
    #[arg(long)]
    latest: bool,
    /// Write every control step to this CSV (episode, step, the observation by field, the
    /// action, the expert's action there, the critics' Q and lower-tail score of both,
    /// progress, how the episode ended): where and how a policy fails, step by step.
    #[arg(long)]
    trace: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct OperatorStatsArgs {
    /// sim-ideal | sim-consistent | sim-inconsistent
    #[arg(long, default_value = "sim-inconsistent")]
    preset: String,
    #[arg(long, default_value = "pick-cube")]
    task: TaskId,
    /// Failure episodes ("videos") to record.
    #[arg(long, default_value_t = 100)]
    episodes: u32,
    /// Viewings of each.
    #[arg(long, default_value_t = 5)]
    repeats: u32,
    /// Steps per failure episode (the failure goes on, as in a video).
    #[arg(long, default_value_t = 200)]
    horizon: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct StatusArgs {
    /// Run directory (default: the newest under runs/).
    #[arg(long)]
    run: Option<PathBuf>,
    /// Seconds to listen to heartbeats.
    #[arg(long, default_value_t = 1.0)]
    listen: f64,
}

#[derive(Args)]
struct ExpertArgs {
    #[arg(long, default_value = "pick-cube")]
    task: TaskId,
    #[arg(long, default_value_t = 100)]
    episodes: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Apply the task's rule-based disturbance in every episode.
    #[arg(long)]
    disturb: bool,
    #[arg(long, value_parser = parse_spread, default_value = "standard")]
    spread: simhost::Spread,
    /// Uniform random actions instead of the expert (the gripper a fair coin): how often
    /// unguided exploration breaks the safety rules.
    #[arg(long)]
    random: bool,
    /// With `--random`: the continuous components are drawn from [-scale, scale].
    #[arg(long, default_value_t = 1.0, requires = "random")]
    scale: f32,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemosArgs {
    #[arg(long, default_value = "pick-cube")]
    task: TaskId,
    /// Expert episodes to run; the successful ones are kept.
    #[arg(long, default_value_t = 20)]
    episodes: u32,
    /// A new or empty folder for the demonstrations.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The layout of the runs they are for (decides the action components stored).
    #[arg(long, value_parser = parse_spread, default_value = "standard")]
    spread: simhost::Spread,
    /// The reward the runs they are for train on (the transitions store it).
    #[arg(long, value_enum, default_value = "sparse")]
    reward: RewardArg,
    #[arg(long)]
    json: bool,
}

fn parse_spread(s: &str) -> Result<simhost::Spread, String> {
    s.parse()
}

fn parse_method(s: &str) -> Result<agents::Method, String> {
    s.parse()
}

#[derive(Clone, Copy, ValueEnum)]
enum RewardArg {
    Sparse,
    SparseTimePenalty,
    Dense,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum OperatorArg {
    /// No intervention.
    None,
    /// The expert takes over after `--patience` steps without progress, for `--hold` steps.
    Rule,
    /// A simulated person who reacts at once (teleop::operator).
    SimIdeal,
    /// A simulated person with Fig. 1's first operator's timing spread.
    SimConsistent,
    /// A simulated person with Fig. 1's second operator's timing spread.
    SimInconsistent,
    /// A person at the keyboard of this terminal (real-time mode).
    Keyboard,
    /// A person with a gamepad (real-time mode).
    Gamepad,
}

impl OperatorArg {
    fn name(self) -> String {
        self.to_possible_value()
            .expect("no skipped variants")
            .get_name()
            .to_string()
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum ModeArg {
    Lockstep,
    Realtime,
}

/// `[supervisor] cpu_placement`.
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum PlacementArg {
    Auto,
    Shared,
    Split,
}

impl PlacementArg {
    fn get(self) -> shm_schema::config::CpuPlacement {
        use shm_schema::config::CpuPlacement as P;
        match self {
            Self::Auto => P::Auto,
            Self::Shared => P::Shared,
            Self::Split => P::Split,
        }
    }
}

/// Flags override `--config FILE`, which overrides the defaults (the paper's numbers).
#[derive(Args)]
struct TrainArgs {
    /// Run env, agent and intervention rule in this process (no IPC).
    #[arg(long)]
    in_process: bool,
    /// A TOML file in the run config's format (see a run's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    task: Option<TaskId>,
    #[arg(long, value_parser = parse_method)]
    method: Option<agents::Method>,
    #[arg(long)]
    seed: Option<u64>,
    /// Environment steps (default 5000; 20000 in-process).
    #[arg(long)]
    steps: Option<u64>,
    #[arg(long, value_enum)]
    reward: Option<RewardArg>,
    /// How widely resets scatter the objects: standard (the paper's benchmark; Pick-Cube as
    /// gym-hil) or wide (Pick-Cube: a wider area and a random yaw).
    #[arg(long, value_parser = parse_spread)]
    spread: Option<simhost::Spread>,
    #[arg(long, value_enum)]
    operator: Option<OperatorArg>,
    /// lockstep (the default) or realtime (the default, and the only mode, for --operator
    /// keyboard).
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Process placement on CPUs (`[supervisor] cpu_placement`): auto splits in real time.
    #[arg(long, value_enum)]
    placement: Option<PlacementArg>,
    #[arg(long)]
    patience: Option<u32>,
    #[arg(long)]
    hold: Option<u32>,
    /// Stored steps before the first update.
    #[arg(long)]
    warmup: Option<u64>,
    /// Updates per environment step.
    #[arg(long)]
    utd: Option<u32>,
    /// In-process: evaluate every this many steps.
    #[arg(long, default_value_t = 1000)]
    eval_every: u64,
    /// Evaluation trials (in-process: per evaluation; multi-process: after training).
    #[arg(long)]
    eval_trials: Option<u32>,
    /// In-process: updates between weight snapshots taken by the acting policy.
    #[arg(long, default_value_t = 50)]
    sync_every: u64,
    /// Probability of a random gripper action while exploring (the agent's `gripper_epsilon`;
    /// default 0.1, but 0 in multi-process runs with an operator).
    #[arg(long)]
    grip_epsilon: Option<f32>,
    /// Normalise observations by their warm-up mean and standard deviation.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    obs_norm: bool,
    /// Steps a random exploratory gripper action is held (the agent's `gripper_explore_hold`).
    #[arg(long)]
    grip_hold: Option<u32>,
    /// Demonstrations (`gains demos`) pre-filling the intervention buffer before the first
    /// step (IBRL pre-trains its BC policy on them); they must be of this run's task,
    /// layout and reward.
    #[arg(long, value_name = "DIR")]
    demos: Option<PathBuf>,
    /// `[teleop.sim]` overrides of a simulated operator in TOML (repeatable), e.g.
    /// `--operator-sim 'stall_steps = 20'` (docs/operators.md lists the keys).
    #[arg(long = "operator-sim", value_name = "TOML")]
    operator_sim: Vec<String>,
    /// In-process: env steps at which the whole agent (critics included) is also kept as
    /// checkpoints/step_<N>.safetensors, e.g. `--snapshots 2000,10000,20000`.
    #[arg(long, value_delimiter = ',', value_name = "STEPS")]
    snapshots: Vec<u64>,
    /// Agent settings in TOML, applied after `--config` (repeatable), e.g. `--agent 'critics = 5'`.
    #[arg(long = "agent", value_name = "TOML")]
    agent_overrides: Vec<String>,
    /// Run directory (default runs/<task>-<method>-s<seed>): a new or empty folder, or (with
    /// --resume / --overwrite) one of gains' run folders.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in --out: buffers, checkpoint and logs are kept and --steps is the
    /// total (a larger one trains a finished run on). Multi-process runs take the run's
    /// config.toml as the base; --in-process needs the run's own options again.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Start over in --out: the earlier run is moved into <out>/.trash-<time> (nothing is
    /// deleted; files gains did not write stay where they are).
    #[arg(long)]
    overwrite: bool,
    /// No live progress lines.
    #[arg(long)]
    quiet: bool,
    #[arg(long)]
    json: bool,
}

impl TrainArgs {
    fn claim(&self) -> runfolder::Claim {
        match (self.resume, self.overwrite) {
            (true, _) => runfolder::Claim::Resume,
            (_, true) => runfolder::Claim::Overwrite,
            _ => runfolder::Claim::New,
        }
    }
}

#[derive(Subcommand)]
enum Bench {
    /// Control steps/s (controller + bookkeeping + physics) against physics alone.
    Sim(BenchSimArgs),
    /// One full GAINS update at batch 256 and one action decision, the PyTorch peer's shapes.
    Learner(BenchLearnerArgs),
    /// Control-step round trip (frame published -> vetted command applied) of the five
    /// processes, with the learner idle and with it training at full speed.
    Loop(BenchRuntimeArgs),
    /// Weight version published by the learner -> swapped in by the actor.
    Weights(BenchRuntimeArgs),
    /// Lockstep steps/s: five processes against the same five roles as threads (local).
    Pipeline(BenchRuntimeArgs),
}

#[derive(Args)]
struct BenchRuntimeArgs {
    #[arg(long, default_value = "pick-cube")]
    task: TaskId,
    /// Environment steps per measured run.
    #[arg(long, default_value_t = 3000)]
    steps: u64,
    /// Round trips / steps at the start of each run left out (start-up).
    #[arg(long, default_value_t = 200)]
    skip: u64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Who decides when to intervene (`[teleop] operator`): `none` keeps teleop off the
    /// lockstep control path, any other puts it on (simhost -> teleop -> actor).
    #[arg(long, default_value = "none")]
    operator: String,
    /// Process placement: `split` pins simhost, actor, teleop and watchdog to one CPU and
    /// the learner to the others (the real-time layout), `shared` lets the kernel place
    /// them; default split for loop and weights, auto (shared: lockstep) for pipeline.
    #[arg(long, value_enum)]
    placement: Option<PlacementArg>,
    /// Folder for the bench runs (default: a temporary one, removed afterwards).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

fn bench_runtime(
    a: BenchRuntimeArgs,
    f: fn(&bench_runtime::BenchOptions) -> Result<serde_json::Value>,
) -> Result<()> {
    let opts = bench_runtime::BenchOptions {
        task: a.task,
        seed: a.seed,
        steps: a.steps,
        skip: a.skip,
        operator: a.operator,
        placement: a.placement.map(PlacementArg::get),
        keep: a.out.is_some(),
        out: a.out.unwrap_or_else(|| {
            std::env::temp_dir().join(format!("gains-bench-runtime-{}", std::process::id()))
        }),
    };
    let report = f(&opts)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

#[derive(Args)]
struct BenchLearnerArgs {
    /// Timed updates.
    #[arg(long, default_value_t = 200)]
    iters: usize,
    /// Skip the RSS measurement with 100k transitions in each buffer.
    #[arg(long)]
    no_rss: bool,
    #[arg(long)]
    json: bool,
    /// Instead of timing: write one update's inputs and results to DIR for
    /// agents/peer_check/compare.py (the numerical comparison with the PyTorch peer).
    #[arg(long)]
    dump_dir: Option<std::path::PathBuf>,
}

#[derive(Args)]
struct BenchSimArgs {
    /// One task; all four when omitted.
    #[arg(long)]
    task: Option<TaskId>,
    /// Control steps per task.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

fn operator_stats(a: OperatorStatsArgs) -> Result<()> {
    use teleop::{operator::Preset, stats};
    let preset: Preset = a.preset.parse()?;
    anyhow::ensure!(
        a.episodes > 0 && a.repeats >= 2,
        "need at least one episode and two repeats"
    );
    let videos = stats::record_failures(a.task, a.episodes, a.horizon.max(10), a.seed)?;
    let s = stats::measure(
        preset.name(),
        preset.params(),
        a.task,
        &videos,
        a.repeats,
        a.seed ^ 0x5eed,
    )?;
    println!(
        "operator-stats: {} on {}, {} failure episodes x {} viewings, {} pairs of marks",
        s.preset, s.task, s.episodes, s.repeats, s.pairs
    );
    println!(
        "  repeated interventions differing by > 10 frames: {:.1} %  (paper: > 50 % for both operators)",
        100.0 * s.gt10
    );
    println!(
        "  by 20-50 frames: {:.1} %  (paper, second operator: 39 %)",
        100.0 * s.b20_50
    );
    println!(
        "  by > 100 frames: {:.1} %  (paper, second operator: 13 %)",
        100.0 * s.gt100
    );
    println!(
        "  viewings without an intervention: {:.1} %; mean spread per episode {:.1} frames; \
         first cues stall/imminent/deviation {:?}",
        100.0 * s.missed,
        s.mean_spread_frames,
        s.cues
    );
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    }
    Ok(())
}

fn main() -> Result<()> {
    // SAFETY: first statement of main, no other threads yet.
    unsafe { agents::prepare_process() };
    match Cli::parse().cmd {
        Cmd::Expert(a) => expert(a),
        Cmd::Demos(a) => record_demos(a),
        Cmd::Train(a) if a.in_process => train_in_process(a),
        Cmd::Train(a) => train(a),
        Cmd::Eval(a) => eval(a),
        Cmd::Status(a) => status(a),
        Cmd::OperatorStats(a) => operator_stats(a),
        Cmd::Bench(Bench::Sim(a)) => bench_sim(a),
        Cmd::Bench(Bench::Learner(a)) => bench_learner(a),
        Cmd::Bench(Bench::Loop(a)) => bench_runtime(a, bench_runtime::bench_loop),
        Cmd::Bench(Bench::Weights(a)) => bench_runtime(a, bench_runtime::bench_weights),
        Cmd::Bench(Bench::Pipeline(a)) => bench_runtime(a, bench_runtime::bench_pipeline),
        Cmd::Experiment(a) => experiment::run(a),
        Cmd::Report(a) => report::run(a),
    }
}

fn reward_mode(r: RewardArg) -> RewardMode {
    match r {
        RewardArg::Sparse => RewardMode::Sparse,
        RewardArg::SparseTimePenalty => RewardMode::SparseTimePenalty,
        RewardArg::Dense => RewardMode::Dense,
    }
}

fn reward_name(r: RewardArg) -> &'static str {
    match r {
        RewardArg::Sparse => "sparse",
        RewardArg::SparseTimePenalty => "sparse-time-penalty",
        RewardArg::Dense => "dense",
    }
}

/// `cfg` with each `--agent TOML` applied in order; an error names the flag.
fn with_agent_flags(mut cfg: agents::AgentConfig, flags: &[String]) -> Result<agents::AgentConfig> {
    for o in flags {
        cfg = cfg
            .with_overrides(o)
            .with_context(|| format!("--agent {o:?}"))?;
    }
    Ok(cfg)
}

/// Defaults, then `--config FILE`, then flags.
fn resolve_config(a: &TrainArgs) -> Result<(shm_schema::config::RunConfig, PathBuf)> {
    use shm_schema::config::{Mode, RunConfig};
    let mut cfg = match (&a.config, a.resume) {
        (Some(_), true) => anyhow::bail!(
            "--resume continues with the run's own config.toml: drop --config (flags such as \
             --steps still apply)"
        ),
        (Some(p), false) => RunConfig::load(p)?,
        (None, true) => runfolder::resume_base(&a.out.clone().unwrap_or_else(|| {
            let d = RunConfig::default();
            let method = a.method.map_or(d.run.method, |m| m.as_str().into());
            let task = a.task.map_or(d.run.task, |t| t.name().into());
            PathBuf::from(format!(
                "runs/{task}-{method}-s{}",
                a.seed.unwrap_or(d.run.seed)
            ))
        }))?,
        (None, false) => RunConfig::default(),
    };
    let r = &mut cfg.run;
    if let Some(t) = a.task {
        r.task = t.name().into();
    }
    if let Some(m) = a.method {
        r.method = m.as_str().into();
    }
    if let Some(s) = a.seed {
        r.seed = s;
    }
    if let Some(s) = a.steps {
        r.steps = s;
    }
    if let Some(x) = a.reward {
        r.reward = reward_name(x).into();
    }
    if let Some(x) = a.spread {
        r.spread = x.name().into();
    }
    if let Some(m) = a.mode {
        r.mode = match m {
            ModeArg::Lockstep => Mode::Lockstep,
            ModeArg::Realtime => Mode::Realtime,
        };
    }
    if let Some(p) = a.placement {
        cfg.supervisor.cpu_placement = p.get();
    }
    if let Some(o) = a.operator {
        cfg.teleop.operator = o.name();
    }
    if cfg.teleop.operator == "keyboard" {
        // A person cannot keep pace with lockstep (the plant would wait for every key).
        match a.mode {
            None => cfg.run.mode = Mode::Realtime,
            Some(ModeArg::Lockstep) => anyhow::bail!(
                "--operator keyboard runs in real time: use --mode realtime (the default for \
                 the keyboard), not --mode lockstep"
            ),
            Some(ModeArg::Realtime) => {}
        }
    }
    if let Some(p) = a.patience {
        cfg.teleop.patience = p;
    }
    if let Some(h) = a.hold {
        cfg.teleop.hold = h;
    }
    with_sim_flags(&mut cfg.teleop.sim, &a.operator_sim)?;
    if let Some(w) = a.warmup {
        cfg.learner.warmup = w;
    }
    if let Some(u) = a.utd {
        cfg.learner.utd = u;
    }
    if let Some(t) = a.eval_trials {
        cfg.supervisor.eval_trials = t;
    }
    if let Some(d) = &a.demos {
        // Absolute: the learner process reads them from its own working directory.
        cfg.learner.demos =
            Some(std::path::absolute(d).with_context(|| format!("--demos {}", d.display()))?);
    }
    let task: TaskId = cfg.run.task.parse().map_err(anyhow::Error::msg)?;
    let method = parse_method(&cfg.run.method).map_err(anyhow::Error::msg)?;
    simhost::process::parse_reward(&cfg.run.reward)?;
    let spread = simhost::process::parse_spread(&cfg.run.spread)?;
    teleop::check_config(&cfg)?;
    launch::placement(&cfg, &launch::allowed_cpus()?)?;
    // The agent for this task, then whatever the config file set in [agent].
    let mut agent = inprocess::agent_config_for(task, spread, method, cfg.run.seed)?;
    if cfg.teleop.operator != "none" {
        // With an operator the expert shows the gripper (HIL-SERL explores it only through
        // interventions). Random flips break the policy's own grasps: Pick-Cube with the
        // inconsistent operator, 5k steps, median of 3 seeds 48 % with 0.1, 61 % with 0.
        agent.gripper_epsilon = 0.0;
    }
    // Key by key, nested tables too: `[agent.ablation] distributional = false` keeps the
    // table's other keys, so the run's config.toml lists every value the learner uses.
    let agent = agent
        .with_overrides(&toml::to_string(&std::mem::take(&mut cfg.agent))?)
        .context("[agent]")?;
    // Flags win over the file (`--agent` used to reach only in-process runs).
    let mut agent = with_agent_flags(agent, &a.agent_overrides)?;
    if let Some(e) = a.grip_epsilon {
        agent.gripper_epsilon = e;
    }
    cfg.agent = toml::from_str(&agent.to_toml_string()?)?;
    validate::run(&cfg)?;
    if let Some(d) = &cfg.learner.demos {
        demos::load_for(d, task, &cfg.run.spread, &cfg.run.reward)?;
    }
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_nanos() as u64;
    cfg.run.run_id = nanos ^ u64::from(std::process::id());
    cfg.run.prefix = format!("r{:x}", cfg.run.run_id & 0xffff_ffff_ffff);
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/{}-{}-s{}",
            cfg.run.task, cfg.run.method, cfg.run.seed
        ))
    });
    validate::agent(&agent, task, &out, true)?;
    Ok((cfg, out))
}

/// `gains train`: the five processes under the supervisor, then an evaluation.
fn train(a: TrainArgs) -> Result<()> {
    if !a.snapshots.is_empty() {
        anyhow::bail!(
            "--snapshots is for --in-process runs; a multi-process learner keeps one every \
             [learner] snapshot_every_steps"
        );
    }
    let (cfg, out) = resolve_config(&a)?;
    // The keyboard operator draws on this terminal; it is put back as it was when the run
    // ends, even if the teleop was killed outright in raw mode.
    let keyboard = cfg.teleop.operator == "keyboard";
    let terminal = keyboard.then(TerminalGuard::take).transpose()?;
    // Held to the end of the run, evaluation included; nothing of an earlier run is removed.
    let folder = runfolder::claim(&out, a.claim(), cfg.run.run_id)?;
    let steps_done = if folder.resumed {
        let stored = runfolder::resume_base(&out)?;
        let agent = agents::AgentConfig::from_toml_str(&toml::to_string(&cfg.agent)?)?;
        runfolder::resume_check(&out, &stored, &cfg, &agent)?
    } else {
        0
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    if !a.quiet {
        println!(
            "gains train: {} {} seed {}, {} steps, {:?}, operator {}, run dir {}",
            cfg.run.task,
            cfg.run.method,
            cfg.run.seed,
            cfg.run.steps,
            cfg.run.mode,
            cfg.teleop.operator,
            out.display()
        );
    }
    let trials = cfg.supervisor.eval_trials;
    let curve_trials = cfg.supervisor.curve_trials;
    let seed = cfg.run.seed;
    let summary = launch::supervise(launch::Supervise {
        run_dir: out.clone(),
        cfg,
        bin_dir: launch::bin_dir()?,
        progress: if a.quiet {
            launch::Progress::Off
        } else if keyboard {
            launch::Progress::Log
        } else {
            launch::Progress::Terminal
        },
        stop,
        on_tick: None,
        steps_done,
    });
    // Before anything more is printed (restoring also puts the cursor back where it was).
    drop(terminal);
    let summary = summary?;
    println!(
        "trained: {} env steps, {} episodes ({} successes), intervention ratio {:.3}, {} updates, \
         transitions sent {} / received {}, violations {}, vetoes {}, refused segments {}, {:.0} s",
        summary.env_steps,
        summary.episodes,
        summary.successes,
        summary.intervention_ratio,
        summary.updates,
        summary.transitions_sent,
        summary.transitions_received,
        summary.violations,
        summary.vetoes,
        summary.segments_refused,
        summary.wall_s
    );
    let mut report = serde_json::to_value(&summary)?;
    if curve_trials > 0 {
        let curve = print_curve(
            &out,
            curve_trials,
            seed.wrapping_add(1_000_003),
            inprocess::EvalWeights::Averaged,
        )?;
        report["curve"] = serde_json::to_value(&curve)?;
    }
    if trials > 0 {
        let e = inprocess::evaluate_run(
            &out,
            trials,
            seed.wrapping_add(1_000_003),
            false,
            agents::Mode::Eval,
            inprocess::EvalWeights::Averaged,
            None,
        )?;
        println!(
            "evaluation ({} trials, deterministic, no intervention): success {:.1} %, violations {:.1} %, mean episode length {:.1}{}",
            e.trials,
            100.0 * e.success_rate,
            100.0 * e.violation_rate,
            e.mean_episode_len,
            start_value(&e)
        );
        report["eval"] = serde_json::to_value(&e)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

/// Evaluates the run's snapshots, prints the curve and writes `<run>/curve.csv`.
fn print_curve(
    run: &std::path::Path,
    trials: u32,
    seed: u64,
    weights: inprocess::EvalWeights,
) -> Result<Vec<(u64, inprocess::EvalReport)>> {
    let curve = inprocess::evaluate_curve(run, trials, seed, weights)?;
    let mut csv = String::from(
        "env_steps,success_rate,violation_rate,mean_episode_len,trials,q_start,return_start\n",
    );
    for (step, e) in &curve {
        println!(
            "curve: {step:>6} env steps: success {:5.1} % ({} trials), violations {:4.1} %, length {:.1}{}",
            100.0 * e.success_rate,
            e.trials,
            100.0 * e.violation_rate,
            e.mean_episode_len,
            start_value(e)
        );
        csv += &format!(
            "{step},{:.4},{:.4},{:.2},{},{},{:.3}\n",
            e.success_rate,
            e.violation_rate,
            e.mean_episode_len,
            e.trials,
            e.q_start.map_or(String::new(), |q| format!("{q:.3}")),
            e.return_start
        );
    }
    runfolder::write_nofollow(&run.join("curve.csv"), csv)?;
    Ok(curve)
}

/// `, Q at the start X vs return Y`: the critics' estimate of the first action against what
/// it earned (empty without critics).
fn start_value(e: &inprocess::EvalReport) -> String {
    e.q_start.map_or(String::new(), |q| {
        format!(", Q at the start {q:.2} vs return {:.2}", e.return_start)
    })
}

/// The terminal's settings before a run with the keyboard operator, restored on drop.
struct TerminalGuard {
    tty: std::fs::File,
    saved: libc::termios,
}

impl TerminalGuard {
    fn take() -> Result<Self> {
        use std::os::fd::AsRawFd;
        let tty = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open("/dev/tty")
            .map_err(|e| {
                anyhow::anyhow!(
                    "--operator keyboard needs a terminal, and /dev/tty cannot be opened ({e}): \
                     run gains in a terminal, over `ssh -t`, or inside tmux"
                )
            })?;
        // SAFETY: termios is plain data; tcgetattr fills it or fails.
        let mut saved: libc::termios = unsafe { std::mem::zeroed() };
        if unsafe { libc::tcgetattr(tty.as_raw_fd(), &mut saved) } != 0 {
            anyhow::bail!(
                "--operator keyboard needs a terminal: /dev/tty: {}",
                std::io::Error::last_os_error()
            );
        }
        Ok(Self { tty, saved })
    }
}

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        use std::io::Write;
        use std::os::fd::AsRawFd;
        // SAFETY: the settings read from this very terminal at start.
        unsafe { libc::tcsetattr(self.tty.as_raw_fd(), libc::TCSANOW, &self.saved) };
        // Cursor shown, main screen back (no-ops when the teleop already did it).
        let _ = self.tty.write_all(b"\x1b[?25h\x1b[?1049l");
        let _ = self.tty.flush();
    }
}

fn eval(a: EvalArgs) -> Result<()> {
    validate::at_least_one("--trials", a.trials.into())?;
    let weights = if a.latest {
        inprocess::EvalWeights::Latest
    } else {
        inprocess::EvalWeights::Averaged
    };
    if a.curve {
        print_curve(&a.run, a.trials, a.seed, weights)?;
        return Ok(());
    }
    let mut trace = match &a.trace {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let e = inprocess::evaluate_run(
        &a.run,
        a.trials,
        a.seed,
        a.disturb,
        if a.explore {
            agents::Mode::Explore
        } else {
            agents::Mode::Eval
        },
        weights,
        trace.as_mut().map(|w| w as &mut dyn std::io::Write),
    )?;
    for (i, t) in e.episodes.iter().enumerate().filter(|_| a.episodes) {
        println!(
            "episode {i:3}: {:>3} steps, {:<16} best progress {:.3}, final {:.3}, gripper changes {}{}",
            t.len,
            t.outcome(),
            t.max_dense,
            t.final_dense,
            t.gripper_changes,
            t.level
                .map(|(a, b)| format!(", level {a:.3} -> {b:.3}"))
                .unwrap_or_default()
        );
    }
    println!(
        "{}: {} trials (seed {}, disturb {}): success {:.1} %, violations {:.1} %, mean episode length {:.1}{}",
        a.run.display(),
        e.trials,
        a.seed,
        a.disturb,
        100.0 * e.success_rate,
        100.0 * e.violation_rate,
        e.mean_episode_len,
        start_value(&e)
    );
    if a.json {
        println!("{}", serde_json::to_string(&e)?);
    }
    Ok(())
}

fn status(a: StatusArgs) -> Result<()> {
    let run = match a.run {
        Some(r) => r,
        None => newest_run(std::path::Path::new("runs"))?,
    };
    print!(
        "{}",
        launch::status(&run, std::time::Duration::from_secs_f64(a.listen))?
    );
    Ok(())
}

/// `--operator-sim TOML`s applied in order onto `[teleop.sim]` (unknown keys refused): each
/// flag's keys replace the same keys of what is there, as TOML tables merge.
fn with_sim_flags(
    sim: &mut shm_schema::config::SimOperatorOverrides,
    flags: &[String],
) -> Result<()> {
    for f in flags {
        let over: toml::Table =
            toml::from_str(f).with_context(|| format!("--operator-sim {f:?}"))?;
        let mut merged = toml::Table::try_from(&*sim)?;
        merged.extend(over);
        *sim = merged
            .try_into()
            .with_context(|| format!("--operator-sim {f:?}"))?;
    }
    Ok(())
}

fn newest_run(root: &std::path::Path) -> Result<PathBuf> {
    let mut best: Option<(std::time::SystemTime, PathBuf)> = None;
    for e in std::fs::read_dir(root).with_context(|| format!("reading {}", root.display()))? {
        let p = e?.path();
        let cfg = p.join("config.toml");
        if let Ok(m) = cfg.metadata().and_then(|m| m.modified())
            && best.as_ref().is_none_or(|(t, _)| m > *t)
        {
            best = Some((m, p));
        }
    }
    best.map(|(_, p)| p)
        .with_context(|| format!("no run under {}", root.display()))
}

fn train_in_process(a: TrainArgs) -> Result<()> {
    let task = a.task.unwrap_or(TaskId::PickCube);
    let method = a.method.unwrap_or(agents::Method::Gains);
    let seed = a.seed.unwrap_or(0);
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}-s{}", task, method.as_str(), seed)));
    if let Some(o) = a
        .operator
        .filter(|o| matches!(o, OperatorArg::Keyboard | OperatorArg::Gamepad))
    {
        anyhow::bail!(
            "--in-process runs lockstep, and {} is a person who needs real time: drop \
             --in-process",
            o.name()
        );
    }
    let spread = a.spread.unwrap_or_default();
    let opt = inprocess::TrainOptions {
        task,
        method,
        seed,
        steps: a.steps.unwrap_or(20_000),
        reward: reward_mode(a.reward.unwrap_or(RewardArg::Sparse)),
        spread,
        teleop: {
            let mut t = shm_schema::config::TeleopSection {
                operator: a.operator.unwrap_or(OperatorArg::Rule).name(),
                patience: a.patience.unwrap_or(5),
                hold: a.hold.unwrap_or(10),
                ..Default::default()
            };
            with_sim_flags(&mut t.sim, &a.operator_sim)?;
            t
        },
        warmup: a.warmup.unwrap_or(500),
        utd: a.utd.unwrap_or(2),
        eval_every: a.eval_every.max(1),
        eval_trials: a.eval_trials.unwrap_or(20),
        sync_every: a.sync_every.max(1),
        obs_norm: a.obs_norm,
        agent: {
            let base = inprocess::agent_config_for(task, spread, method, seed)?;
            let cfg = agents::AgentConfig {
                gripper_epsilon: a.grip_epsilon.unwrap_or(0.1),
                gripper_explore_hold: a.grip_hold.unwrap_or(base.gripper_explore_hold),
                ..base
            };
            with_agent_flags(cfg, &a.agent_overrides)?
        },
        out: out.clone(),
        resume: a.resume,
        demos: a
            .demos
            .as_deref()
            .map(std::path::absolute)
            .transpose()
            .context("--demos")?,
        snapshots: a.snapshots.clone(),
    };
    validate::at_least_one("--steps", opt.steps)?;
    if let Some(s) = opt.snapshots.iter().find(|&&s| s == 0 || s > opt.steps) {
        anyhow::bail!(
            "--snapshots {s}: each must be an env step in 1..={}",
            opt.steps
        );
    }
    validate::agent(&opt.agent, task, &out, false)?;
    // The operator's parts, before the run folder is claimed.
    teleop::check_config(&shm_schema::config::RunConfig {
        teleop: opt.teleop.clone(),
        ..Default::default()
    })?;
    if let Some(d) = &opt.demos {
        demos::load_for(d, task, opt.spread.name(), demos::reward_name(opt.reward))?;
    }
    let _folder = runfolder::claim(&out, a.claim(), opt.agent.seed ^ shm_schema::now_ns())?;
    let report = inprocess::train(&opt, |p| {
        println!(
            "steps {:>6}  updates {:>6}  train return {:>7.2} succ {:>3.0} %  eval success {:>5.1} %  violations {:>5.1} %  len {:>5.1}  {:>6.0} s  (critic {:.3} actor {:.3} alpha {:.4} log_pi {:.2} Q {:.2} close {:.2} interv {:.2})",
            p.env_steps,
            p.updates,
            p.train_return,
            100.0 * p.train_success_rate,
            100.0 * p.success_rate,
            100.0 * p.violation_rate,
            p.mean_episode_len,
            p.wall_s,
            p.critic_loss,
            p.actor_loss,
            p.alpha,
            p.log_pi,
            p.target_mean,
            p.grip_close_rate,
            p.intervention_ratio
        );
    })?;
    println!(
        "{} {} seed {}: {} env steps, {} updates, {} episodes, intervention ratio {:.3}, \
         violations {}, final success {:.1} % ({} trials), 90 % reached at {}, {:.0} s; run dir {}",
        report.task,
        report.method,
        report.seed,
        report.env_steps,
        report.updates,
        report.episodes,
        report.intervention_ratio,
        report.violations,
        100.0 * report.final_success_rate,
        opt.eval_trials,
        report
            .steps_to_90
            .map_or("never".to_string(), |s| format!("{s} steps")),
        report.wall_s,
        out.display()
    );
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

fn bench_learner(a: BenchLearnerArgs) -> Result<()> {
    if let Some(dir) = &a.dump_dir {
        agents::bench::dump_one_update(dir)
            .with_context(|| format!("dumping one update to {}", dir.display()))?;
        println!("wrote one update's inputs and results to {}", dir.display());
        return Ok(());
    }
    let mut opts = agents::bench::BenchOptions {
        iters: a.iters,
        ..Default::default()
    };
    if a.no_rss {
        opts.rss_transitions = 0;
    }
    let dir = std::env::temp_dir().join(format!("gains-bench-learner-{}", std::process::id()));
    let report = agents::bench::run_learner_bench(&opts, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    let report = report?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

fn record_demos(a: DemosArgs) -> Result<()> {
    let o = demos::DemoOptions {
        task: a.task,
        episodes: a.episodes,
        seed: a.seed,
        spread: a.spread,
        reward: reward_mode(a.reward),
        out: a.out,
    };
    let m = demos::record(&o)?;
    println!(
        "{} demonstrations: {} of {} expert episodes succeeded and were kept ({:.1} %), {} \
         transitions (obs {}, act {}, spread {}, reward {}, seed {}) in {}",
        m.task,
        m.kept_episodes,
        m.episodes,
        100.0 * m.expert_success_rate,
        m.transitions,
        m.obs_dim,
        m.act_dim,
        m.spread,
        m.reward,
        m.seed,
        o.out.display()
    );
    if a.json {
        println!("{}", serde_json::to_string(&m)?);
    }
    Ok(())
}

fn expert(a: ExpertArgs) -> Result<()> {
    validate::at_least_one("--episodes", a.episodes.into())?;
    let mut cfg = EnvConfig::new(a.task, a.seed);
    cfg.disturb = a.disturb;
    cfg.spread = a.spread;
    if !(a.scale > 0.0 && a.scale <= 1.0) {
        anyhow::bail!("--scale must be in (0, 1], got {}", a.scale);
    }
    let driver = if a.random {
        simhost::expert::Driver::Random { scale: a.scale }
    } else {
        simhost::expert::Driver::Expert
    };
    let r = simhost::expert::run_episodes(cfg, a.episodes, driver)
        .with_context(|| format!("running the {} {} driver", a.task, driver.name()))?;
    println!(
        "{} ({}): {} episodes (seed {}, disturb {}): success {:.1} %, mean episode length {:.1}, \
         violations {} {:?}, disturbed episodes {}",
        r.task,
        r.driver,
        r.episodes,
        r.seed,
        r.disturb,
        100.0 * r.success_rate,
        r.mean_episode_len,
        r.violations,
        r.violations_by_rule,
        r.disturbed_episodes
    );
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(())
}

fn bench_sim(a: BenchSimArgs) -> Result<()> {
    let tasks: Vec<TaskId> = a.task.map_or(TaskId::ALL.to_vec(), |t| vec![t]);
    let mut results = Vec::new();
    for t in tasks {
        let r = simhost::bench::bench_task(t, a.steps, a.seed)
            .with_context(|| format!("benchmarking {t}"))?;
        println!(
            "{:<16} control {:>8.1} steps/s ({:>7.1} us)  physics-only {:>8.1} steps/s ({:>7.1} us)  ratio {:.3}",
            r.task,
            r.control_steps_per_s,
            r.control_step_us,
            r.physics_only_steps_per_s,
            r.physics_only_step_us,
            r.ratio
        );
        results.push(r);
    }
    if a.json {
        if results.len() == 1 {
            println!("{}", serde_json::to_string(&results[0])?);
        } else {
            println!("{}", serde_json::to_string(&results)?);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `gains train --config F ARGS..` resolved, F holding `toml` (in a folder of its own,
    /// removed again before returning).
    fn resolve_with_file(
        name: &str,
        toml: &str,
        args: &[&str],
    ) -> Result<shm_schema::config::RunConfig> {
        let dir = std::env::temp_dir().join(format!("gains-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        std::fs::write(&file, toml).unwrap();
        let mut argv = vec!["gains", "train", "--config", file.to_str().unwrap()];
        argv.extend_from_slice(args);
        let Cli { cmd: Cmd::Train(a) } = Cli::try_parse_from(argv).unwrap() else {
            panic!("not a train command");
        };
        let r = resolve_config(&a).map(|(cfg, _)| cfg);
        let _ = std::fs::remove_dir_all(&dir);
        r
    }

    #[test]
    fn a_nested_agent_table_in_the_config_file_keeps_its_other_keys() {
        let cfg = resolve_with_file(
            "nested-agent",
            "[agent]\nbatch_size = 128\n[agent.ablation]\npessimistic_exploration = false\n\
             [agent.awac]\nbeta = 0.5\n",
            &[],
        )
        .unwrap();
        let t = &cfg.agent;
        assert_eq!(t["batch_size"].as_integer(), Some(128));
        assert_eq!(
            t["ablation"]["pessimistic_exploration"].as_bool(),
            Some(false)
        );
        // The keys the file did not name are still written out, with their defaults.
        assert_eq!(t["ablation"]["distributional"].as_bool(), Some(true));
        assert_eq!(t["ablation"]["intervention_penalty"].as_bool(), Some(true));
        assert_eq!(t["awac"]["beta"].as_float(), Some(0.5));
        assert_eq!(t["awac"]["max_weight"].as_float(), Some(100.0));
        // The task's own settings survive too (Pick-Cube's observation).
        assert_eq!(t["obs_dim"].as_integer(), Some(29));
    }

    #[test]
    fn agent_flags_override_the_config_file_in_multi_process_runs() {
        let file = "[agent]\ncritics = 3\nbatch_size = 128\n";
        let parse = |extra: &[&str]| resolve_with_file("agent-flag", file, extra);
        let cfg = parse(&["--agent", "critics = 5", "--agent", "tau_th = 0.7"]).unwrap();
        let t = &cfg.agent;
        assert_eq!(t["critics"].as_integer(), Some(5));
        assert_eq!(t["tau_th"].as_float(), Some(0.7));
        assert_eq!(t["batch_size"].as_integer(), Some(128));
        // An unknown key is refused with the flag named, as in the file.
        let err = parse(&["--agent", "critic = 5"]).unwrap_err();
        assert!(format!("{err:#}").contains("--agent"), "{err:#}");
    }

    #[test]
    fn the_agent_drives_only_the_action_components_the_task_applies() {
        let act_dim = |args: &[&str]| {
            let cfg = resolve_with_file("act-dim", "", args).unwrap();
            cfg.agent["act_dim"].as_integer()
        };
        // Pick-Cube's standard layout holds the rotation: translation alone.
        assert_eq!(act_dim(&[]), Some(3));
        assert_eq!(act_dim(&["--spread", "wide"]), Some(6));
        assert_eq!(act_dim(&["--task", "open-cabinet"]), Some(6));
    }
}
