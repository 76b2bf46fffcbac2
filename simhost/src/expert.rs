//! Running the built-in experts over many episodes (`gains expert`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::env::{Env, EnvConfig};
use crate::sim::SimError;

/// Who acts in [`run_episodes`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Driver {
    /// The task's built-in expert.
    Expert,
    /// Uniform random actions over the whole action space (continuous components in
    /// [-scale, scale], the gripper a fair coin), seeded from the run's seed: how often
    /// unguided exploration breaks the safety rules, i.e. the margin the action scales leave.
    Random { scale: f32 },
}

impl Driver {
    pub fn name(&self) -> &'static str {
        match self {
            Driver::Expert => "expert",
            Driver::Random { .. } => "random",
        }
    }
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ExpertReport {
    pub task: String,
    /// `expert` or `random`.
    pub driver: &'static str,
    pub episodes: u32,
    pub seed: u64,
    pub disturb: bool,
    pub success_rate: f64,
    pub mean_episode_len: f64,
    /// Episodes that ended in a safety violation.
    pub violations: u32,
    /// The same, by the rule that ended them.
    pub violations_by_rule: std::collections::BTreeMap<&'static str, u32>,
    /// How widely resets scattered the objects.
    pub spread: &'static str,
    /// Episodes in which the disturbance fired.
    pub disturbed_episodes: u32,
}

/// Runs the task's expert for `episodes` episodes from `cfg` and tallies the outcomes.
pub fn run_expert(cfg: EnvConfig, episodes: u32) -> Result<ExpertReport, SimError> {
    run_episodes(cfg, episodes, Driver::Expert)
}

/// Runs `driver` for `episodes` episodes from `cfg` and tallies the outcomes.
pub fn run_episodes(
    cfg: EnvConfig,
    episodes: u32,
    driver: Driver,
) -> Result<ExpertReport, SimError> {
    let mut env = Env::new(cfg)?;
    let mut action = vec![0.0f32; env.spec().action.dim()];
    let n_cont = env.spec().action.continuous.len();
    // Its own stream (not the env's), so the resets match the expert's for the same seed.
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x005E_ED0F_AC71_0145);
    let (mut successes, mut violations, mut disturbed_eps, mut steps) = (0u32, 0u32, 0u32, 0u64);
    let mut by_rule = std::collections::BTreeMap::new();
    for _ in 0..episodes {
        env.reset();
        let mut disturbed = false;
        loop {
            match driver {
                Driver::Expert => env.expert_action(&mut action),
                Driver::Random { scale } => {
                    for (i, a) in action.iter_mut().enumerate() {
                        *a = if i < n_cont {
                            rng.random_range(-scale..=scale)
                        } else {
                            f32::from(u8::from(rng.random_bool(0.5)))
                        };
                    }
                }
            }
            let out = env
                .step(&action)
                .expect("the driver's action is always inside the action space");
            disturbed |= out.disturbed;
            if out.terminated || out.truncated {
                steps += out.step as u64;
                successes += u32::from(out.success);
                violations += u32::from(out.violation.is_some());
                if let Some(v) = out.violation {
                    *by_rule.entry(v.name()).or_insert(0) += 1;
                }
                break;
            }
        }
        disturbed_eps += u32::from(disturbed);
    }
    let n = episodes.max(1) as f64;
    Ok(ExpertReport {
        task: cfg.task.name().into(),
        driver: driver.name(),
        episodes,
        seed: cfg.seed,
        disturb: cfg.disturb,
        success_rate: successes as f64 / n,
        mean_episode_len: steps as f64 / n,
        violations,
        violations_by_rule: by_rule,
        spread: cfg.spread.name(),
        disturbed_episodes: disturbed_eps,
    })
}
