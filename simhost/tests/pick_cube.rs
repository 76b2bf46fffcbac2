//! Pick-Cube: success rule, dense reward and the expert, with real physics.

use glam::{DQuat, DVec3};
use simhost::expert::run_expert;
use simhost::task::{TaskId, TaskSpec};
use simhost::{Env, EnvConfig};

fn offset(spec: &TaskSpec, name: &str) -> usize {
    spec.obs_offset(name).unwrap()
}

#[test]
fn layout_matches_the_paper_table() {
    let spec = *Env::new(EnvConfig::new(TaskId::PickCube, 0))
        .unwrap()
        .spec();
    assert_eq!(spec.paper_obs_dim(), 18); // q 7, qd 7, p_tcp 3, g 1
    assert_eq!(spec.obs_dim(), 29);
    assert_eq!(spec.action.dim(), 7);
    assert_eq!((spec.episode_len, spec.n_interv, spec.n_noise), (50, 5, 5));
}

#[test]
fn not_a_success_at_reset_and_lift_counts_only_when_held() {
    let mut e = Env::new(EnvConfig::new(TaskId::PickCube, 1)).unwrap();
    e.reset();
    let zero = [0.0f32; 7];
    let o = e.step(&zero).unwrap();
    assert!(!o.success);

    // A cube 0.15 m up but far from the gripper (thrown, not lifted) is no success.
    let spec = *e.spec();
    let sim = e.sim_mut();
    sim.set_free_joint("cube", DVec3::new(0.6, 0.2, 0.17), DQuat::IDENTITY)
        .unwrap();
    sim.forward();
    let o = e.step(&zero).unwrap();
    assert!(!o.success);
    assert!(e.obs()[offset(&spec, "p_cube") + 2] > 0.1);
}

#[test]
fn held_and_lifted_cube_is_success_with_full_dense_reward() {
    let mut cfg = EnvConfig::new(TaskId::PickCube, 2);
    cfg.reward = simhost::RewardMode::Dense;
    let mut e = Env::new(cfg).unwrap();
    e.reset();
    let mut a = [0.0f32; 7];
    let mut dense = Vec::new();
    let mut success = false;
    for _ in 0..50 {
        e.expert_action(&mut a);
        let o = e.step(&a).unwrap();
        dense.push(o.reward);
        if o.terminated {
            success = o.success;
            break;
        }
    }
    assert!(success);
    // Dense reward grows from reaching (<= 0.3) to lifting (-> 1.0).
    assert!(dense[0] < 0.35, "{dense:?}");
    assert!(*dense.last().unwrap() > 0.9, "{dense:?}");
}

#[test]
fn expert_solves_a_fixed_set() {
    let r = run_expert(EnvConfig::new(TaskId::PickCube, 1234), 10).unwrap();
    assert!(r.success_rate >= 0.9, "{r:?}");
    assert_eq!(r.violations, 0);
}

#[test]
fn disturbance_fires_and_the_expert_recovers() {
    let mut cfg = EnvConfig::new(TaskId::PickCube, 99);
    cfg.disturb = true;
    let r = run_expert(cfg, 10).unwrap();
    assert_eq!(r.disturbed_episodes, 10, "{r:?}");
    assert!(r.success_rate >= 0.7, "{r:?}");
}
