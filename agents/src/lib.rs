//! GAINS and the baselines on candle (issue 3): networks, fused ops, losses, targets,
//! memory-mapped replay buffers, action selection, checkpoints and the learner benchmark.
//!
//! A trainer (in-process or the learner/actor processes) uses it like this:
//!
//! ```no_run
//! use agents::{Agent, AgentConfig, Batch, Mode, ReplayBuffers, Transition};
//! # fn main() -> Result<(), agents::Error> {
//! let cfg = AgentConfig::default();
//! let mut agent = Agent::new(&cfg)?;
//! let mut buffers = ReplayBuffers::open(std::path::Path::new("runs/demo/buffers"), &cfg)?;
//! let obs = vec![0.0f32; cfg.obs_dim];
//! let d = agent.act(&obs, Mode::Explore)?; // pessimistic exploration
//! buffers.push(&Transition {
//!     obs: &obs, action: &d.action, gripper: d.gripper.unwrap_or(0), reward: 0.0,
//!     done: false, next_obs: &obs, flags: 0,
//! })?;
//! let mut batch = Batch::default();
//! let mut rng = rand::rng();
//! buffers.sample(&mut rng, cfg.batch_size, &mut batch)?;
//! let stats = agent.update(&batch)?;
//! agent.save(std::path::Path::new("runs/demo/checkpoints/latest.safetensors"))?;
//! # let _ = stats; Ok(()) }
//! ```

pub mod bench;
pub mod blob;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod demos;
pub mod learner;
pub mod methods;
pub mod nn;
pub mod obsnorm;
pub mod ops;
mod pair;
pub mod policy;
pub mod rngstate;
pub mod sac;
pub mod simd;
pub mod smalli8;
pub(crate) mod smallmm;
#[cfg(test)]
mod tests;

use std::path::PathBuf;

pub use blob::PolicyWeights;
pub use buffer::{Batch, ReplayBuffers, Transition, flags};
pub use config::{AgentConfig, ExploreScore, Method};
pub use learner::Learner;
pub use policy::{Decision, Mode, Policy};
pub use sac::{Agent, Algorithm, Counters, CriticReadout, UpdateStats};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("config: {0}")]
    Config(String),
    #[error("bad input: {0}")]
    Input(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("replay buffer {path}: {msg}")]
    Buffer { path: PathBuf, msg: String },
    #[error("checkpoint {path} refused: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    #[error("no gradient reached parameter `{0}`")]
    MissingGradient(String),
}

/// Threads for gemm and the row-parallel kernels: candle's count (`RAYON_NUM_THREADS`, else
/// the CPU count), read once; the environment lookup costs ~1 us and ran ~80 times per update.
pub fn threads() -> usize {
    static N: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *N.get_or_init(candle_core::utils::get_num_threads)
}

/// Runs candle's element-wise ops on the calling thread (`CANDLE_NUM_THREADS=1`) unless the
/// environment sets it. candle 0.11 hands every element-wise op of 64k values or more, such
/// as the accumulation of each network's parameter gradient (~80k values), to a barrier pool
/// whose threads spin for each other; at 2 threads on the loaded 2-core machine that took the
/// update from 11 to 19 ms of CPU. The update parallelises at a coarser grain itself.
///
/// # Safety
/// Writes the environment: call it before the process has other threads (first in `main`).
pub unsafe fn prepare_process() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: the caller guarantees no other thread reads or writes the environment.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}

/// Keeps freed memory in the process heap instead of returning it to the kernel (glibc
/// `mallopt`). candle allocates a fresh buffer for every tensor; with glibc's defaults each
/// update re-faults ~20% of its time in page faults and zeroing of fresh pages. Process-wide;
/// [`Agent::new`] calls it once, so binaries need not. No-op off glibc.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        // SAFETY: mallopt only changes glibc malloc tunables; any value is valid input.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 256 << 20);
            mallopt(M_TRIM_THRESHOLD, 1 << 30);
        }
    }
}
