//! HIL-RM's task facts, with no physics: what every gains process may know about a task
//! without linking MuJoCo. One source per fact: simhost (the plant), the watchdog, teleop,
//! agents and the supervisor all read them from here.
//!
//! - [`task`]: [`TaskId`], [`TaskSpec`] (episode length, N_interv, N_noise, observation
//!   layout, action layout, safety limits, the paper's τ_th and success reward R),
//!   [`Spread`], and [`spec`], the one map from a task to its spec.
//! - [`tasks`]: each task's spec, one file per task.
//! - [`safety`]: the safety facts a step measures, the limits and the rules that judge them.
//! - [`reward`]: the reward modes and [`reward::step_reward`], the one map from a step's
//!   success and violation to its reward, for every runtime.
//!
//! Physics (scenes, controller, experts, disturbances) is simhost's.

pub mod reward;
pub mod safety;
pub mod task;
pub mod tasks;

pub use reward::{RewardMode, StepReward, step_reward};
pub use safety::{SafetyFacts, SafetyLimits, Violation, Workspace};
pub use task::{ActionSpec, MAX_ACTION_DIM, ObsField, Spread, TaskId, TaskSpec, spec};

/// Control period of every HIL-RM task (10 Hz), seconds.
pub const CONTROL_DT: f64 = 0.1;
