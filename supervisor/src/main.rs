//! `gains`: the one command line of the project.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use simhost::{EnvConfig, TaskId};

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

#[derive(Subcommand)]
enum Bench {
    /// Control steps/s (controller + bookkeeping + physics) against physics alone.
    Sim(BenchSimArgs),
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
        Cmd::Bench(Bench::Sim(a)) => bench_sim(a),
    }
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
