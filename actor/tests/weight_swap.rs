//! When new weights take effect (`[actor] weight_swap`): at once, or at the next episode's
//! first frame with the newest version offered meanwhile; a malformed blob changes nothing.

use std::collections::VecDeque;

use actor::Actor;
use agents::AgentConfig;
use shm_schema::config::WeightSwap;
use shm_schema::{Frame, Source, TransitionMsg, frame};

mod common;

use common::OBS;

fn config() -> AgentConfig {
    AgentConfig {
        obs_dim: OBS,
        ..AgentConfig::default()
    }
}

/// The learner's blob of version `version` (weights of an agent seeded from it).
fn blob(version: u64) -> Vec<f32> {
    common::blob(&config(), 100 + version, version)
}

fn step(a: &mut Actor, episode: u64, step: u32) {
    let mut f = Frame::zeroed();
    f.id.episode = episode;
    f.id.step = step;
    f.obs_dim = OBS as u32;
    f.act_dim = 7;
    f.obs[..OBS].fill(0.1 * step as f32);
    f.flags = if step == 0 { frame::FIRST } else { 0 };
    f.applied_source = if step == 0 {
        Source::None
    } else {
        Source::Policy
    } as u32;
    let mut out: VecDeque<TransitionMsg> = VecDeque::new();
    a.precompute(&f).unwrap();
    a.on_frame(&f, None, &mut out).unwrap();
}

#[test]
fn episode_swaps_wait_for_the_next_episode_and_take_the_newest() {
    let mut a = Actor::new(config(), false, 3).unwrap();
    step(&mut a, 0, 0);
    a.offer_weights(&blob(10), WeightSwap::Episode).unwrap();
    step(&mut a, 0, 1);
    assert_eq!(a.weights_version(), 0, "not within the episode");
    step(&mut a, 1, 0);
    assert_eq!(a.weights_version(), 10, "at the next episode's first frame");
    // Three offers during one episode: the newest wins, an older one does not replace it.
    for v in [20, 30, 25] {
        a.offer_weights(&blob(v), WeightSwap::Episode).unwrap();
        step(&mut a, 1, 1 + (v / 10) as u32);
    }
    assert_eq!(a.weights_version(), 10);
    step(&mut a, 2, 0);
    assert_eq!(a.weights_version(), 30);
    // Nothing staged: the next episode keeps its version.
    step(&mut a, 3, 0);
    assert_eq!((a.weights_version(), a.weight_swaps), (30, 2));
}

#[test]
fn step_swaps_take_newer_versions_at_once() {
    let mut a = Actor::new(config(), false, 3).unwrap();
    step(&mut a, 0, 0);
    a.offer_weights(&blob(10), WeightSwap::Step).unwrap();
    assert_eq!(a.weights_version(), 10);
    a.offer_weights(&blob(5), WeightSwap::Step).unwrap();
    assert_eq!(a.weights_version(), 10, "an older version is ignored");
    a.offer_weights(&blob(11), WeightSwap::Step).unwrap();
    step(&mut a, 0, 1);
    assert_eq!((a.weights_version(), a.weight_swaps), (11, 2));
}

#[test]
fn a_malformed_blob_is_refused_and_changes_nothing() {
    for swap in [WeightSwap::Step, WeightSwap::Episode] {
        let mut a = Actor::new(config(), false, 3).unwrap();
        step(&mut a, 0, 0);
        a.offer_weights(&blob(10), swap).unwrap();
        step(&mut a, 1, 0);
        assert_eq!(a.weights_version(), 10);
        // Cut short, and with another normalisation: refused before anything changes.
        let mut bad = blob(20);
        bad[0] = 0.7;
        bad.truncate(bad.len() - 3);
        let err = a.offer_weights(&bad, swap).unwrap_err().to_string();
        assert!(err.contains("policy weights"), "{swap:?}: {err}");
        step(&mut a, 2, 0);
        assert_eq!((a.weights_version(), a.weight_swaps), (10, 1), "{swap:?}");
        // The actor still takes good weights in place (its normalisation is the old one).
        a.offer_weights(&blob(30), swap).unwrap();
        step(&mut a, 3, 0);
        assert_eq!((a.weights_version(), a.weight_swaps), (30, 2), "{swap:?}");
    }
}
