//! `gains`: the one command line of the project.

mod inprocess;

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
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
    /// Train a method on a task (`--in-process`: env, agent and intervention rule in one process).
    Train(TrainArgs),
    /// Benchmarks that print figures (`--json`: one JSON value as the last line).
    #[command(subcommand)]
    Bench(Bench),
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
    #[arg(long)]
    json: bool,
}

fn parse_method(s: &str) -> Result<agents::Method, String> {
    use agents::Method::*;
    let all = [Gains, HilSerl, Rlif, Awac, Sirius, Ibrl];
    all.into_iter().find(|m| m.as_str() == s).ok_or_else(|| {
        let names: Vec<_> = all.iter().map(|m| m.as_str()).collect();
        format!(
            "unknown method `{s}` (expected one of: {})",
            names.join(", ")
        )
    })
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
}

#[derive(Args)]
struct TrainArgs {
    /// Run everything in this process (the multi-process runtime is not built yet).
    #[arg(long)]
    in_process: bool,
    #[arg(long, default_value = "pick-cube")]
    task: TaskId,
    #[arg(long, default_value = "gains", value_parser = parse_method)]
    method: agents::Method,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Environment steps.
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    #[arg(long, value_enum, default_value = "sparse")]
    reward: RewardArg,
    #[arg(long, value_enum, default_value = "rule")]
    operator: OperatorArg,
    #[arg(long, default_value_t = 5)]
    patience: u32,
    #[arg(long, default_value_t = 10)]
    hold: u32,
    /// Stored steps before the first update.
    #[arg(long, default_value_t = 500)]
    warmup: u64,
    /// Updates per environment step.
    #[arg(long, default_value_t = 2)]
    utd: u32,
    #[arg(long, default_value_t = 1000)]
    eval_every: u64,
    #[arg(long, default_value_t = 20)]
    eval_trials: u32,
    /// Updates between weight snapshots taken by the acting policy.
    #[arg(long, default_value_t = 50)]
    sync_every: u64,
    /// Probability of a random gripper action while exploring (the agent's `gripper_epsilon`).
    #[arg(long, default_value_t = 0.1)]
    grip_epsilon: f32,
    /// Normalise observations by their warm-up mean and standard deviation.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    obs_norm: bool,
    /// Steps a random exploratory gripper action is held (the agent's `gripper_explore_hold`).
    #[arg(long)]
    grip_hold: Option<u32>,
    /// Agent settings in TOML, applied last (repeatable), e.g. `--agent 'batch_size = 128'`.
    #[arg(long = "agent", value_name = "TOML")]
    agent_overrides: Vec<String>,
    /// Run directory (default runs/<task>-<method>-s<seed>).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum Bench {
    /// Control steps/s (controller + bookkeeping + physics) against physics alone.
    Sim(BenchSimArgs),
    /// One full GAINS update at batch 256 and one action decision, the PyTorch peer's shapes.
    Learner(BenchLearnerArgs),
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

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Expert(a) => expert(a),
        Cmd::Train(a) => train(a),
        Cmd::Bench(Bench::Sim(a)) => bench_sim(a),
        Cmd::Bench(Bench::Learner(a)) => bench_learner(a),
    }
}

fn train(a: TrainArgs) -> Result<()> {
    if !a.in_process {
        bail!(
            "only `gains train --in-process` exists so far; the multi-process runtime is not built yet"
        );
    }
    let method = a.method;
    let out = a.out.unwrap_or_else(|| {
        PathBuf::from(format!("runs/{}-{}-s{}", a.task, method.as_str(), a.seed))
    });
    let opt = inprocess::TrainOptions {
        task: a.task,
        method,
        seed: a.seed,
        steps: a.steps,
        reward: match a.reward {
            RewardArg::Sparse => RewardMode::Sparse,
            RewardArg::SparseTimePenalty => RewardMode::SparseTimePenalty,
            RewardArg::Dense => RewardMode::Dense,
        },
        intervention: (a.operator == OperatorArg::Rule).then_some(inprocess::InterventionRule {
            patience: a.patience,
            hold: a.hold,
        }),
        warmup: a.warmup,
        utd: a.utd,
        eval_every: a.eval_every.max(1),
        eval_trials: a.eval_trials,
        sync_every: a.sync_every.max(1),
        obs_norm: a.obs_norm,
        agent: {
            let base = inprocess::agent_config_for(a.task, method, a.seed)?;
            let mut cfg = agents::AgentConfig {
                gripper_epsilon: a.grip_epsilon,
                gripper_explore_hold: a.grip_hold.unwrap_or(base.gripper_explore_hold),
                ..base
            };
            for o in &a.agent_overrides {
                cfg = cfg
                    .with_overrides(o)
                    .with_context(|| format!("--agent {o:?}"))?;
            }
            cfg
        },
        out: out.clone(),
    };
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
         violations {}, final success {:.1} %, 90 % reached at {}, {:.0} s; run dir {}",
        report.task,
        report.method,
        report.seed,
        report.env_steps,
        report.updates,
        report.episodes,
        report.intervention_ratio,
        report.violations,
        100.0 * report.final_success_rate,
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

fn expert(a: ExpertArgs) -> Result<()> {
    let mut cfg = EnvConfig::new(a.task, a.seed);
    cfg.disturb = a.disturb;
    let r = simhost::expert::run_expert(cfg, a.episodes)
        .with_context(|| format!("running the {} expert", a.task))?;
    println!(
        "{}: {} episodes (seed {}, disturb {}): success {:.1} %, mean episode length {:.1}, \
         violations {}, disturbed episodes {}",
        r.task,
        r.episodes,
        r.seed,
        r.disturb,
        100.0 * r.success_rate,
        r.mean_episode_len,
        r.violations,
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
