//! Every value of a run checked before any process starts or any folder is written, with the
//! key and its allowed range named: a value no run can use is an error here, not NaN losses
//! after 50 updates, a restart loop, or an abort on allocation.

use std::path::Path;

use agents::AgentConfig;
use anyhow::{Result, bail};
use simhost::{Env, EnvConfig, TaskId};

fn finite_positive(key: &str, v: f32, what: &str) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("[agent] {key} = {v}: {what} must be finite and > 0");
    }
    Ok(())
}

fn finite(key: &str, v: f32) -> Result<()> {
    if !v.is_finite() {
        bail!("[agent] {key} = {v}: must be a finite number");
    }
    Ok(())
}

fn unit(key: &str, v: f32) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        bail!("[agent] {key} = {v}: must lie in [0, 1]");
    }
    Ok(())
}

/// The agent's numbers: ranges the learner needs, each named with its value, then
/// `AgentConfig::validate`'s structural checks.
pub fn agent_values(c: &AgentConfig) -> Result<()> {
    if !(c.gamma > 0.0 && c.gamma <= 1.0) {
        bail!(
            "[agent] gamma = {}: the discount factor must lie in (0, 1]",
            c.gamma
        );
    }
    finite_positive("learning_rate", c.learning_rate, "the learning rate")?;
    finite_positive(
        "init_temperature",
        c.init_temperature,
        "the initial temperature",
    )?;
    finite_positive("success_reward", c.success_reward, "the success reward R")?;
    for (k, v) in [
        ("tau_th", c.tau_th),
        ("intervention_fraction", c.intervention_fraction),
        ("gripper_epsilon", c.gripper_epsilon),
        ("polyak_tau", c.polyak_tau),
        ("policy_average", c.policy_average),
    ] {
        unit(k, v)?;
    }
    finite("gripper_change_penalty", c.gripper_change_penalty)?;
    if let Some(t) = c.target_entropy {
        finite("target_entropy", t)?;
    }
    finite_positive("awac.beta", c.awac.beta, "AWAC's temperature")?;
    finite_positive("awac.max_weight", c.awac.max_weight, "AWAC's weight clip")?;
    for (k, v) in [
        ("sirius.weight_demo", c.sirius.weight_demo),
        ("sirius.weight_rollout", c.sirius.weight_rollout),
        ("sirius.weight_intervention", c.sirius.weight_intervention),
        (
            "sirius.weight_pre_intervention",
            c.sirius.weight_pre_intervention,
        ),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("[agent] {k} = {v}: a sample weight must be finite and >= 0");
        }
    }
    // Last: its messages name the rule, not each value.
    c.validate()?;
    Ok(())
}

/// The agent's sizes against the task's: the observation it reads, the continuous action
/// components it drives, the discrete one.
pub fn agent_for_task(c: &AgentConfig, task: TaskId) -> Result<()> {
    let env = Env::new(EnvConfig::new(task, 0))?;
    let spec = env.spec();
    let obs = spec.obs_dim();
    if c.obs_dim != obs {
        bail!(
            "[agent] obs_dim = {}, but {task}'s observation has {obs} values: obs_dim must \
             equal it (leave it out and gains sets it)",
            c.obs_dim
        );
    }
    let n_cont = spec.action.continuous.len();
    if !(1..=n_cont).contains(&c.act_dim) {
        bail!(
            "[agent] act_dim = {}, but {task} has {n_cont} continuous action components: \
             act_dim must lie in 1..={n_cont}",
            c.act_dim
        );
    }
    match (spec.action.discrete, c.gripper_actions) {
        (_, 0) | (Some(_), 2) => {}
        (Some(d), n) => bail!(
            "[agent] gripper_actions = {n}, but {task}'s {d} has 2 values: gripper_actions \
             must be 2 (or 0: no discrete critic)"
        ),
        (None, n) => bail!(
            "[agent] gripper_actions = {n}, but {task} has no discrete action: \
             gripper_actions must be 0"
        ),
    }
    Ok(())
}

/// Parameters of one of the agents' MLPs (two hidden layers with layer norm).
fn mlp_params(inp: f64, hidden: f64, out: f64) -> f64 {
    hidden * (inp + hidden + out + 6.0) + out
}

/// About how many bytes the agent's networks take while learning: every network (actor,
/// critics and their targets, gripper critic and its target, BC policy, averages) with its
/// gradients and Adam moments, and the activations of one batch. An upper estimate for
/// refusing absurd sizes clearly, not an accounting.
pub fn network_bytes(c: &AgentConfig) -> f64 {
    let (o, a, h) = (c.obs_dim as f64, c.act_dim as f64, c.hidden as f64);
    let m = c.critics as f64;
    let atoms = c.atoms() as f64;
    let g = c.gripper_actions as f64;
    let params = 2.0 * mlp_params(o, h, 2.0 * a)
        + 2.0 * m * mlp_params(o + a, h, atoms)
        + 3.0 * mlp_params(o, h, g.max(1.0))
        + mlp_params(o, h, a);
    let batch = c.batch_size.max(c.candidates) as f64;
    let activations = batch * (h * 2.0 + atoms + o + a) * (2.0 * m + 4.0) * 8.0;
    4.0 * (4.0 * params + activations)
}

/// Bytes of the two replay buffers' files (`agents::buffer`: a few header words, the
/// observation twice and the action per transition).
pub fn buffer_bytes(c: &AgentConfig) -> f64 {
    let words = 4.0 + 2.0 * c.obs_dim as f64 + c.act_dim as f64;
    (c.online_capacity as f64 + c.intervention_capacity as f64) * words * 4.0
}

fn gib(b: f64) -> String {
    if b >= 1024.0_f64.powi(4) {
        format!("{:.1} TiB", b / 1024.0_f64.powi(4))
    } else if b >= 1024.0_f64.powi(3) {
        format!("{:.1} GiB", b / 1024.0_f64.powi(3))
    } else {
        format!("{:.0} MiB", b / 1024.0_f64.powi(2))
    }
}

fn physical_memory() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let (pages, size) = unsafe {
        (
            libc::sysconf(libc::_SC_PHYS_PAGES),
            libc::sysconf(libc::_SC_PAGESIZE),
        )
    };
    if pages <= 0 || size <= 0 {
        f64::INFINITY
    } else {
        pages as f64 * size as f64
    }
}

/// Free bytes on the file system that holds `path` (or its nearest existing parent).
fn free_disk(path: &Path) -> f64 {
    use std::os::unix::ffi::OsStrExt;
    let mut p = path;
    let existing = loop {
        if p.exists() {
            break p.to_path_buf();
        }
        match p.parent() {
            Some(q) if !q.as_os_str().is_empty() => p = q,
            _ => break std::path::PathBuf::from("."),
        }
    };
    let Ok(c) = std::ffi::CString::new(existing.as_os_str().as_bytes()) else {
        return f64::INFINITY;
    };
    // SAFETY: a zeroed statvfs is valid; statvfs fills it or fails.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut s) } != 0 {
        return f64::INFINITY;
    }
    s.f_bavail as f64 * s.f_frsize as f64
}

/// Sizes against this machine before anything is allocated: the networks against its
/// memory, new replay buffers against the free disk under `out`, and (multi-process runs)
/// the policy's weights against the runtime's weights channel.
pub fn sizes(c: &AgentConfig, out: &Path, multi_process: bool) -> Result<()> {
    let nets = network_bytes(c);
    let ram = physical_memory();
    if nets > ram {
        bail!(
            "[agent] hidden = {}, critics = {}, batch_size = {}: the networks would need about \
             {} while learning (an estimate with gradients and Adam moments), more than this \
             machine's {} of memory",
            c.hidden,
            c.critics,
            c.batch_size,
            gib(nets),
            gib(ram)
        );
    }
    let fresh = !out.join("buffers").join("online.buf").exists();
    let bufs = buffer_bytes(c);
    let disk = free_disk(out);
    if fresh && bufs > disk {
        bail!(
            "[agent] online_capacity = {}, intervention_capacity = {}: the replay buffers take \
             {} on disk once full, more than the {} free under {}",
            c.online_capacity,
            c.intervention_capacity,
            gib(bufs),
            gib(disk),
            out.display()
        );
    }
    if multi_process {
        // The policy's networks (actor, critics, gripper critic): exact from a built agent,
        // which is only built where the estimate is near the channel's size.
        let (o, a, h) = (c.obs_dim as f64, c.act_dim as f64, c.hidden as f64);
        let estimate = mlp_params(o, h, 2.0 * a)
            + c.critics as f64 * mlp_params(o + a, h, c.atoms() as f64)
            + mlp_params(o, h, c.gripper_actions as f64);
        let blob = if estimate > 2.0 * shm_schema::MAX_WEIGHTS as f64 {
            estimate as usize
        } else {
            2 * c.obs_dim + agents::Agent::new(c)?.flat_len()
        };
        if blob > shm_schema::MAX_WEIGHTS {
            bail!(
                "[agent] hidden = {}: the policy's weights are about {blob} floats, more than the \
                 {} the runtime's weights channel carries; use a smaller hidden, or \
                 --in-process",
                c.hidden,
                shm_schema::MAX_WEIGHTS
            );
        }
    }
    Ok(())
}

/// Everything about an agent for `task` (see [`agent_values`], [`agent_for_task`],
/// [`sizes`]).
pub fn agent(c: &AgentConfig, task: TaskId, out: &Path, multi_process: bool) -> Result<()> {
    agent_values(c)?;
    agent_for_task(c, task)?;
    sizes(c, out, multi_process)
}

/// The run's own numbers (multi-process runs).
pub fn run(cfg: &shm_schema::config::RunConfig) -> Result<()> {
    if cfg.run.steps == 0 {
        bail!("[run] steps = 0: a run needs at least 1 environment step (--steps)");
    }
    let nice = cfg.supervisor.learner_nice;
    if !(0..=19).contains(&nice) {
        bail!("[supervisor] learner_nice = {nice}: must lie in 0..=19");
    }
    if cfg.supervisor.backoff_ms > 60_000 {
        bail!(
            "[supervisor] backoff_ms = {}: must lie in 0..=60000",
            cfg.supervisor.backoff_ms
        );
    }
    Ok(())
}

/// A count given on the command line that must be at least 1.
pub fn at_least_one(flag: &str, n: u64) -> Result<()> {
    if n == 0 {
        bail!("{flag} 0: must be at least 1");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(c: &AgentConfig) -> String {
        format!("{:#}", agent_values(c).unwrap_err())
    }

    #[test]
    fn each_bad_number_is_named_with_its_range() {
        let ok = AgentConfig::default();
        agent_values(&ok).unwrap();
        for (c, needles) in [
            (
                AgentConfig {
                    gamma: 1.5,
                    ..ok.clone()
                },
                &["gamma = 1.5", "(0, 1]"][..],
            ),
            (
                AgentConfig {
                    gamma: 0.0,
                    ..ok.clone()
                },
                &["gamma = 0", "(0, 1]"][..],
            ),
            (
                AgentConfig {
                    learning_rate: f32::NAN,
                    ..ok.clone()
                },
                &["learning_rate = NaN", "finite and > 0"][..],
            ),
            (
                AgentConfig {
                    learning_rate: -1e-3,
                    ..ok.clone()
                },
                &["learning_rate = -0.001", "> 0"][..],
            ),
            (
                AgentConfig {
                    init_temperature: 0.0,
                    ..ok.clone()
                },
                &["init_temperature = 0"][..],
            ),
            (
                AgentConfig {
                    polyak_tau: 2.0,
                    ..ok.clone()
                },
                &["polyak_tau = 2", "[0, 1]"][..],
            ),
        ] {
            let e = err(&c);
            assert!(needles.iter().all(|n| e.contains(n)), "{e}");
        }
        assert!(agent_values(&AgentConfig { gamma: 1.0, ..ok }).is_ok());
    }

    #[test]
    fn absurd_networks_are_refused_before_allocation() {
        let c = AgentConfig {
            hidden: 10_000_000,
            ..AgentConfig::default()
        };
        assert!(network_bytes(&c) > 1e15);
        let e = format!("{:#}", sizes(&c, &std::env::temp_dir(), false).unwrap_err());
        assert!(
            e.contains("hidden = 10000000") && e.contains("memory"),
            "{e}"
        );
        // The defaults are tens of megabytes.
        assert!(network_bytes(&AgentConfig::default()) < 200e6);
    }
}
