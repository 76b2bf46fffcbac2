//! A finished run folder read back, for the integration tests that look inside one.

use std::path::Path;

use agents::{AgentConfig, Batch};

/// The run's agent configuration (`[agent]` of its config.toml).
pub fn agent_config(run: &Path) -> AgentConfig {
    let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    AgentConfig::from_toml_str(&toml::to_string(t["agent"].as_table().unwrap()).unwrap()).unwrap()
}

/// Every stored record of one ring, oldest first.
pub fn records(ring: &agents::buffer::MmapRing) -> Batch {
    let mut b = Batch::default();
    for i in 0..ring.len() {
        ring.copy_into(i, &mut b);
    }
    b
}
