//! Shared by the actor's integration tests.

use agents::{Agent, AgentConfig};

/// Observation size of the tests' Pick-Cube-like config.
pub const OBS: usize = 29;

/// The learner's blob (`learner::write_weights_blob`): a fitted normalisation, then the weights
/// of an agent seeded `seed` stamped with `version`.
pub fn blob(cfg: &AgentConfig, seed: u64, version: u64) -> Vec<f32> {
    let mut w = Agent::new(&AgentConfig {
        seed,
        ..cfg.clone()
    })
    .unwrap()
    .weights()
    .unwrap();
    w.version = version;
    let mut v = vec![0.05; OBS];
    v.extend(std::iter::repeat_n(1.5, OBS));
    v.extend(w.to_flat());
    v
}
