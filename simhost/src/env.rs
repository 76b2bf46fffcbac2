//! `Env`: one HIL-RM task as an episodic environment: validated actions, disturbances,
//! sparse/dense rewards, success, safety facts and termination.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::safety::{SafetyFacts, Violation};
use crate::sim::{Sim, SimError};
use crate::task::{self, DisturbanceKind, MAX_ACTION_DIM, Spread, Task, TaskId, TaskSpec};

/// The paper's rewards (+10 success, -1 violation, 0 or -0.05 otherwise) are `hilrm`'s.
pub use hilrm::reward::{RewardMode, SUCCESS_REWARD, TIME_PENALTY, VIOLATION_REWARD};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    pub task: TaskId,
    pub seed: u64,
    pub reward: RewardMode,
    /// Apply the task's rule-based disturbance in every episode (robustness evaluation).
    pub disturb: bool,
    /// Terminate on a safety violation here. The watchdog does it in the multi-process
    /// runtime; standalone use (experts, in-process training) needs it on.
    pub enforce_safety: bool,
    /// Gaussian noise standard deviation of action-corruption disturbances.
    pub noise_std: f32,
    /// Replace the task's episode length (steps).
    pub episode_len: Option<u32>,
    /// Replace the task's N_interv (segments per episode).
    pub n_interv: Option<u32>,
    /// How widely resets scatter the objects.
    pub spread: Spread,
}

impl EnvConfig {
    pub fn new(task: TaskId, seed: u64) -> Self {
        Self {
            task,
            seed,
            reward: RewardMode::Sparse,
            disturb: false,
            enforce_safety: true,
            noise_std: 0.6,
            episode_len: None,
            n_interv: None,
            spread: Spread::Standard,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ActionError {
    #[error("action has {got} components, {task} expects {expected}")]
    WrongLength {
        task: TaskId,
        got: usize,
        expected: usize,
    },
    #[error("action component {index} ({name}) is not finite: {value}")]
    NotFinite {
        index: usize,
        name: &'static str,
        value: f32,
    },
    #[error("action component {index} ({name}) = {value} is outside [-1, 1]")]
    OutOfRange {
        index: usize,
        name: &'static str,
        value: f32,
    },
    #[error("discrete action component {index} ({name}) = {value} is neither 0 nor 1")]
    NotDiscrete {
        index: usize,
        name: &'static str,
        value: f32,
    },
    #[error("the episode has ended; call reset")]
    EpisodeOver,
}

/// What one control step produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// What a transition stores for this step: `reward` without a violation's penalty,
    /// which the agent adds from the transition's flag (`hilrm::StepReward::task`).
    pub task_reward: f32,
    pub dense_reward: f32,
    pub success: bool,
    /// Success or (when enforced) a safety violation ended the episode.
    pub terminated: bool,
    /// The episode reached its length limit.
    pub truncated: bool,
    pub violation: Option<Violation>,
    pub facts: SafetyFacts,
    /// A disturbance changed this step's action.
    pub disturbed: bool,
    pub step: u32,
}

#[derive(Clone, Copy, Debug, Default)]
struct Disturbance {
    /// Step at which action noise starts (NoiseAtRandomStep).
    start: u32,
    /// Steps of disturbance left once triggered.
    remaining: u32,
    triggered: bool,
    /// CabinetContact: forced move instead of noise. RopeContact: inverted z.
    alternate: bool,
}

pub struct Env {
    sim: Sim,
    task: Box<dyn Task>,
    spec: TaskSpec,
    cfg: EnvConfig,
    rng: ChaCha8Rng,
    episode: u64,
    step: u32,
    done: bool,
    obs: Vec<f32>,
    disturbance: Disturbance,
    applied: [f32; MAX_ACTION_DIM],
}

/// SplitMix64: decorrelates per-episode seeds drawn from (run seed, episode index).
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    let mut z = seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Env {
    pub fn new(cfg: EnvConfig) -> Result<Self, SimError> {
        let (sim, task) = task::build(cfg.task)?;
        let mut spec = *task.spec();
        if let Some(len) = cfg.episode_len {
            spec.episode_len = len.max(1);
        }
        if let Some(n) = cfg.n_interv {
            spec.n_interv = n;
        }
        Ok(Self {
            sim,
            task,
            obs: vec![0.0; spec.obs_dim()],
            spec,
            cfg,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            episode: 0,
            step: 0,
            done: true,
            disturbance: Disturbance::default(),
            applied: [0.0; MAX_ACTION_DIM],
        })
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// Mutable access for tests and benchmarks that construct states by hand.
    pub fn sim_mut(&mut self) -> &mut Sim {
        &mut self.sim
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    pub fn episode(&self) -> u64 {
        self.episode
    }

    pub fn step_index(&self) -> u32 {
        self.step
    }

    /// The action actually applied at the last step (after any disturbance).
    pub fn applied_action(&self) -> &[f32] {
        &self.applied[..self.spec.action.dim()]
    }

    /// Makes the next [`Env::reset`] start episode `episode` (a resumed run).
    pub fn set_next_episode(&mut self, episode: u64) {
        self.episode = episode;
    }

    /// Starts the next episode; its randomisation depends only on (seed, episode index).
    pub fn reset(&mut self) -> &[f32] {
        let s = episode_seed(self.cfg.seed, self.episode);
        self.episode += 1;
        self.reset_with_seed(s)
    }

    /// Starts an episode from an explicit episode seed (bit-for-bit reproducible).
    pub fn reset_with_seed(&mut self, episode_seed: u64) -> &[f32] {
        self.rng = ChaCha8Rng::seed_from_u64(episode_seed);
        self.sim.reset_home();
        self.task
            .reset(&mut self.sim, &mut self.rng, self.cfg.spread);
        self.sim.forward();
        self.step = 0;
        self.done = false;
        self.disturbance = Disturbance::default();
        if self.cfg.disturb {
            let len = self.spec.episode_len;
            // Early enough that the task is still in progress and recovery is needed.
            self.disturbance.start = self.rng.random_range(2..=(len / 5).max(3));
            self.disturbance.alternate = self.rng.random_bool(0.5);
        }
        self.task.observe(&self.sim, &mut self.obs);
        &self.obs
    }

    /// Checks an action against the task's action space without stepping.
    pub fn validate(&self, action: &[f32]) -> Result<(), ActionError> {
        let a = &self.spec.action;
        if action.len() != a.dim() {
            return Err(ActionError::WrongLength {
                task: self.spec.id,
                got: action.len(),
                expected: a.dim(),
            });
        }
        for (index, &value) in action.iter().enumerate() {
            let name = a
                .continuous
                .get(index)
                .copied()
                .or(a.discrete)
                .unwrap_or("?");
            if !value.is_finite() {
                return Err(ActionError::NotFinite { index, name, value });
            }
            if index < a.continuous.len() {
                if !(-1.0..=1.0).contains(&value) {
                    return Err(ActionError::OutOfRange { index, name, value });
                }
            } else if value != 0.0 && value != 1.0 {
                return Err(ActionError::NotDiscrete { index, name, value });
            }
        }
        Ok(())
    }

    /// The built-in expert's action for the current observation.
    pub fn expert_action(&self, action: &mut [f32]) {
        self.task.expert(&self.obs, action);
    }

    /// One control step (10 Hz, 50 physics substeps). A bad action is refused and changes
    /// nothing.
    pub fn step(&mut self, action: &[f32]) -> Result<StepOutcome, ActionError> {
        if self.done {
            return Err(ActionError::EpisodeOver);
        }
        self.validate(action)?;
        let dim = action.len();
        self.applied[..dim].copy_from_slice(action);
        let disturbed = self.cfg.disturb && self.disturb();
        let target = self.task.command(&self.sim, &self.applied[..dim]);
        let mut facts = SafetyFacts::default();
        self.sim.control_step(&target, &mut facts);
        self.step += 1;

        let eval = self.task.evaluate(&self.sim);
        let violation = self.spec.safety.judge(&facts);
        let enforced = violation.filter(|_| self.cfg.enforce_safety);
        let terminated = eval.success || enforced.is_some();
        let truncated = !terminated && self.step >= self.spec.episode_len;
        self.done = terminated || truncated;

        let r = hilrm::step_reward(
            self.cfg.reward,
            self.spec.success_reward,
            eval.success,
            violation,
            eval.dense_reward as f32,
        );
        self.task.observe(&self.sim, &mut self.obs);
        Ok(StepOutcome {
            reward: r.reward,
            task_reward: r.task,
            dense_reward: eval.dense_reward as f32,
            success: eval.success,
            terminated,
            truncated,
            violation,
            facts,
            disturbed,
            step: self.step,
        })
    }

    /// Applies the task's disturbance to `self.applied`; true if it changed the action.
    fn disturb(&mut self) -> bool {
        let spec = self.spec;
        let n_cont = spec.action.continuous.len();
        let d = &mut self.disturbance;
        if !d.triggered {
            let fire = match self.task.disturbance() {
                DisturbanceKind::NoiseAtRandomStep => self.step >= d.start,
                DisturbanceKind::CabinetContact | DisturbanceKind::RopeContact => {
                    self.task.disturbance_contact(&self.sim)
                }
            };
            if fire {
                d.triggered = true;
                d.remaining = spec.n_noise;
            }
        }
        if d.remaining == 0 {
            return false;
        }
        d.remaining -= 1;
        let alternate = d.alternate;
        match self.task.disturbance() {
            DisturbanceKind::NoiseAtRandomStep => self.add_noise(n_cont),
            DisturbanceKind::CabinetContact if alternate => {
                // Forced move away from the handle, releasing it.
                let away = self.task.away_direction(&self.sim);
                self.applied[..n_cont].fill(0.0);
                self.applied[0] = away.x as f32;
                self.applied[1] = away.y as f32;
                self.applied[2] = away.z as f32;
                if spec.action.discrete.is_some() {
                    self.applied[n_cont] = 0.0;
                }
            }
            DisturbanceKind::CabinetContact => self.add_noise(n_cont),
            DisturbanceKind::RopeContact => {
                for a in &mut self.applied[..n_cont] {
                    *a *= 2.0;
                }
                if alternate && spec.action.discrete.is_some() {
                    self.applied[n_cont] = 1.0 - self.applied[n_cont];
                }
            }
        }
        true
    }

    fn add_noise(&mut self, n_cont: usize) {
        let std = self.cfg.noise_std;
        for a in &mut self.applied[..n_cont] {
            let n: f32 = StandardNormal.sample(&mut self.rng);
            *a = (*a + std * n).clamp(-1.0, 1.0);
        }
    }
}
