//! HIL-RM (GAINS paper, appendix "Environment Details in HIL-RM"): four MuJoCo manipulation
//! tasks on a Franka Panda + Robotiq 2F-85, their operational-space controller, built-in
//! Markovian experts and rule-based disturbances. The tasks' facts (specs, safety rules,
//! rewards) are `hilrm`'s, re-exported here under their old paths.

pub mod assets;
pub mod env;
pub mod sim;
pub mod task;
pub mod tasks;

pub use env::{Env, EnvConfig, RewardMode, StepOutcome};
pub use hilrm::safety;
pub use task::{Spread, TaskId, TaskSpec};
pub mod bench;
pub mod expert;
pub mod process;
