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

/// The cube's (x, y, yaw) after each of `n` resets.
fn cube_poses(spread: simhost::Spread, n: usize) -> Vec<(f32, f32, f32)> {
    let mut cfg = EnvConfig::new(TaskId::PickCube, 7);
    cfg.spread = spread;
    let mut e = Env::new(cfg).unwrap();
    let (p, q) = (offset(e.spec(), "p_cube"), offset(e.spec(), "q_cube"));
    (0..n)
        .map(|_| {
            let o = e.reset();
            // q_cube is (w, x, y, z); a rotation about z only has x = y = 0.
            let (w, z) = (o[q], o[q + 3]);
            (o[p], o[p + 1], 2.0 * z.atan2(w))
        })
        .collect()
}

#[test]
fn standard_spread_is_gym_hils_block_area_without_yaw_and_wide_is_wider() {
    let std = cube_poses(simhost::Spread::Standard, 200);
    for &(x, y, yaw) in &std {
        assert!(
            (0.3..=0.5).contains(&x) && (-0.15..=0.15).contains(&y),
            "{x} {y}"
        );
        assert!(yaw.abs() < 1e-3, "yaw {yaw}");
    }
    // The draws cover the area, not one corner of it.
    assert!(std.iter().any(|p| p.0 < 0.33) && std.iter().any(|p| p.0 > 0.47));
    assert!(std.iter().any(|p| p.1 < -0.12) && std.iter().any(|p| p.1 > 0.12));
    let wide = cube_poses(simhost::Spread::Wide, 200);
    for &(x, y, yaw) in &wide {
        assert!(
            (0.35..=0.55).contains(&x) && (-0.12..=0.12).contains(&y),
            "{x} {y}"
        );
        assert!(yaw.abs() <= 0.7 + 1e-3, "yaw {yaw}");
    }
    assert!(wide.iter().any(|p| p.2 < -0.5) && wide.iter().any(|p| p.2 > 0.5));
}

#[test]
fn expert_solves_the_wide_spread_too() {
    let mut cfg = EnvConfig::new(TaskId::PickCube, 4321);
    cfg.spread = simhost::Spread::Wide;
    let r = run_expert(cfg, 10).unwrap();
    assert!(r.success_rate >= 0.9, "{r:?}");
    assert_eq!(r.violations, 0);
}

/// Angle (rad) between the TCP's orientation and pointing straight down after `steps` full
/// rotation commands (no translation, gripper open), and whether a violation ended it.
fn turn_by_commands(spread: simhost::Spread, steps: usize) -> (f32, bool) {
    let mut cfg = EnvConfig::new(TaskId::PickCube, 11);
    cfg.spread = spread;
    let mut e = Env::new(cfg).unwrap();
    let q = offset(e.spec(), "q_tcp");
    e.reset();
    let a = [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0];
    let mut violated = false;
    for _ in 0..steps {
        let o = e.step(&a).unwrap();
        violated |= o.violation.is_some();
        if o.terminated {
            break;
        }
    }
    // Down is (w, x, y, z) = (0, 1, 0, 0): the angle is 2 acos |x|.
    let x = e.obs()[q + 1].abs().min(1.0);
    (2.0 * x.acos(), violated)
}

#[test]
fn standard_spread_holds_the_tcp_down_and_wide_applies_rotation_commands() {
    // gym-hil's PandaPickCube ignores rx, ry, rz: the standard layout does too.
    let (held, violated) = turn_by_commands(simhost::Spread::Standard, 8);
    assert!(held < 0.05, "tilted {held} rad while rotation is held");
    assert!(!violated);
    let (turned, _) = turn_by_commands(simhost::Spread::Wide, 4);
    assert!(turned > 0.3, "turned only {turned} rad");
}
