//! `gains demos`: the task's built-in expert run for N episodes (as `gains expert` runs it),
//! its transitions labelled as the actor labels an intervention's plus `flags::DEMO`, the
//! successful episodes kept as demonstrations (`agents::demos`), for `gains train --demos`
//! (IBRL pre-trains its BC policy on them, as the paper runs it with 20).

use std::path::{Path, PathBuf};

use agents::demos::{DemoMeta, DemoTarget, Demos};
use agents::{Batch, Method, Transition, flags};
use anyhow::{Context, Result, bail};
use simhost::{Env, EnvConfig, RewardMode, Spread, TaskId};

#[derive(Clone, Debug)]
pub struct DemoOptions {
    pub task: TaskId,
    pub episodes: u32,
    pub seed: u64,
    pub spread: Spread,
    pub reward: RewardMode,
    pub out: PathBuf,
}

pub fn reward_name(r: RewardMode) -> &'static str {
    match r {
        RewardMode::Sparse => "sparse",
        RewardMode::SparseTimePenalty => "sparse-time-penalty",
        RewardMode::Dense => "dense",
    }
}

/// What a run of `task` (layout `spread`, reward `reward`) needs its demonstrations to be.
pub fn target<'a>(task: TaskId, spread: &'a str, reward: &'a str) -> Result<DemoTarget<'a>> {
    let s = simhost::process::parse_spread(spread)?;
    // Sized as every run's agent is (the method does not change the dimensions).
    let cfg = crate::inprocess::agent_config_for(task, s, Method::Gains, 0)?;
    Ok(DemoTarget {
        task: task.name(),
        spread,
        reward,
        obs_dim: cfg.obs_dim,
        act_dim: cfg.act_dim,
    })
}

/// Reads and checks `dir`'s demonstrations for a run of `task` with that layout and reward:
/// what `gains train --demos` does before anything starts.
pub fn load_for(dir: &Path, task: TaskId, spread: &str, reward: &str) -> Result<Demos> {
    agents::demos::load_for(dir, &target(task, spread, reward)?)
        .with_context(|| format!("--demos {}", dir.display()))
}

/// A new or empty folder only: demonstrations are never written over anything.
fn claim(out: &Path) -> Result<()> {
    match std::fs::symlink_metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e).with_context(|| format!("--out {}", out.display())),
        Ok(m) if m.file_type().is_symlink() => bail!(
            "--out {} is a symbolic link: gains does not write through links",
            out.display()
        ),
        Ok(m) if !m.is_dir() => bail!("--out {} exists and is not a folder", out.display()),
        Ok(_) => {
            let n = std::fs::read_dir(out)
                .with_context(|| format!("reading {}", out.display()))?
                .count();
            if n > 0 {
                bail!(
                    "--out {} is not empty ({n} entries): gains demos writes only into a new \
                     or empty folder (nothing was changed); choose another --out",
                    out.display()
                );
            }
        }
    }
    Ok(())
}

/// One expert episode's transitions, as the actor would store them had the expert
/// intervened for the whole episode, flagged `DEMO`; and whether it succeeded.
fn episode(env: &mut Env, act_dim: usize, dense: bool) -> Result<(Batch, bool)> {
    let spec = *env.spec();
    let dim = spec.action.dim();
    let discrete = spec.action.discrete.is_some();
    let mut action = vec![0.0f32; dim];
    let mut obs = env.reset().to_vec();
    let mut last_discrete = 0.0f32;
    let mut b = Batch::default();
    loop {
        env.expert_action(&mut action);
        let out = env
            .step(&action)
            .map_err(|e| anyhow::anyhow!("the expert's action was refused: {e}"))?;
        let applied = env.applied_action().to_vec();
        let grip = if discrete { applied[dim - 1] } else { 0.0 };
        let mut fl = flags::DEMO | flags::INTERVENTION;
        if out.success {
            fl |= flags::SUCCESS;
        }
        if out.violation.is_some() {
            fl |= flags::SAFETY_VIOLATION;
        }
        if grip != last_discrete {
            fl |= flags::GRIPPER_CHANGED;
        }
        last_discrete = grip;
        let next = env.obs().to_vec();
        b.push(&Transition {
            obs: &obs,
            action: &applied[..act_dim],
            gripper: grip as u32,
            // The task reward only, as the plant's frame carries it (penalties are flags).
            reward: out.task_reward,
            // Dense rewards bootstrap through success (the actor's rule).
            done: (out.success && !dense) || out.violation.is_some(),
            next_obs: &next,
            flags: fl,
        });
        obs = next;
        if out.terminated || out.truncated {
            return Ok((b, out.success));
        }
    }
}

/// Runs the expert and writes the successful episodes into `o.out`.
pub fn record(o: &DemoOptions) -> Result<DemoMeta> {
    crate::validate::at_least_one("--episodes", o.episodes.into())?;
    let spread = o.spread.name();
    let reward = reward_name(o.reward);
    let t = target(o.task, spread, reward)?;
    // Refused before the expert runs; checked again before writing.
    claim(&o.out)?;
    let mut cfg = EnvConfig::new(o.task, o.seed);
    cfg.spread = o.spread;
    cfg.reward = o.reward;
    let mut env = Env::new(cfg).with_context(|| format!("making the {} env", o.task))?;
    let dense = o.reward == RewardMode::Dense;
    let mut kept = Batch::default();
    let mut successes = 0u32;
    for _ in 0..o.episodes {
        let (b, success) = episode(&mut env, t.act_dim, dense)?;
        if success {
            successes += 1;
            for i in 0..b.len() {
                kept.push(&b.row(i));
            }
        }
    }
    if successes == 0 {
        bail!(
            "the {} expert succeeded in none of {} episodes: no demonstrations written",
            o.task,
            o.episodes
        );
    }
    claim(&o.out)?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let meta = DemoMeta {
        format: String::new(),
        task: o.task.name().into(),
        spread: spread.into(),
        reward: reward.into(),
        obs_dim: t.obs_dim,
        act_dim: t.act_dim,
        seed: o.seed,
        episodes: o.episodes,
        kept_episodes: successes,
        transitions: 0,
        expert_success_rate: f64::from(successes) / f64::from(o.episodes),
        checksum: String::new(),
    };
    agents::demos::write(&o.out, meta, &kept)
        .with_context(|| format!("writing demonstrations into {}", o.out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_demonstrations_are_written_and_read_back_and_refused_for_another_task() {
        let root = std::env::temp_dir().join(format!("gains-demos-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let out = root.join("d");
        let o = DemoOptions {
            task: TaskId::PickCube,
            episodes: 2,
            seed: 3,
            spread: Spread::Standard,
            reward: RewardMode::Sparse,
            out: out.clone(),
        };
        let m = record(&o).unwrap();
        assert!(m.kept_episodes >= 1, "{m:?}");
        let d = load_for(&out, TaskId::PickCube, "standard", "sparse").unwrap();
        assert_eq!(d.records.len() as u64, m.transitions);
        // Each kept episode ends in one successful, terminal transition.
        let ends = d.records.done.iter().filter(|&&x| x != 0.0).count();
        assert_eq!(ends as u32, m.kept_episodes);
        let succ = d.records.flags.iter().filter(|&&f| f & flags::SUCCESS != 0);
        assert_eq!(succ.count() as u32, m.kept_episodes);
        assert!(
            d.records
                .flags
                .iter()
                .all(|&f| f & (flags::DEMO | flags::INTERVENTION)
                    == flags::DEMO | flags::INTERVENTION)
        );
        // The same expert from the same seed: the first observation is the env's first.
        let mut cfg = EnvConfig::new(TaskId::PickCube, 3);
        cfg.spread = Spread::Standard;
        let first = Env::new(cfg).unwrap().reset().to_vec();
        assert_eq!(&d.records.obs[..first.len()], &first[..]);
        // Consecutive transitions chain: s' of one is s of the next, within an episode.
        let od = first.len();
        assert_eq!(&d.records.next_obs[..od], &d.records.obs[od..2 * od]);
        // Another task's run, another layout: refused with what differs.
        let err = format!(
            "{:#}",
            load_for(&out, TaskId::OpenCabinet, "standard", "sparse").unwrap_err()
        );
        assert!(
            err.contains("made for another run") && err.contains("task"),
            "{err}"
        );
        let err = format!(
            "{:#}",
            load_for(&out, TaskId::PickCube, "wide", "sparse").unwrap_err()
        );
        assert!(err.contains("act_dim 3 (the run: 6)"), "{err}");
        // The folder is never written over.
        let err = format!("{:#}", record(&o).unwrap_err());
        assert!(err.contains("not empty"), "{err}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
