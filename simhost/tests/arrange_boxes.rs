//! Arrange-Boxes: success and reward on constructed states, reset layouts, the expert,
//! determinism and the disturbance.

use glam::{DQuat, DVec3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use simhost::sim::Sim;
use simhost::task::{self, Task};
use simhost::tasks::arrange_boxes::{HALF, N_BOXES, SPEC, SUCCESS_TOL, TARGETS};
use simhost::{Env, EnvConfig, TaskId};

const JOINTS: [&str; N_BOXES] = ["box0", "box1", "box2"];

fn build() -> (Sim, Box<dyn Task>) {
    task::build(TaskId::ArrangeBoxes).expect("arrange-boxes builds")
}

fn on_target(i: usize, dx: f64, dy: f64) -> DVec3 {
    DVec3::new(TARGETS[i][0] + dx, TARGETS[i][1] + dy, HALF)
}

fn place(sim: &mut Sim, poses: [DVec3; N_BOXES]) {
    for (j, p) in JOINTS.iter().zip(poses) {
        sim.set_free_joint(j, p, DQuat::from_rotation_z(0.3))
            .expect("box joint");
    }
    sim.forward();
}

fn box_xy(obs: &[f32], i: usize) -> [f32; 2] {
    let off = SPEC.obs_offset("p_box").expect("p_box field");
    [obs[off + 6 * i], obs[off + 6 * i + 1]]
}

#[test]
fn observation_is_the_papers_24_d_state_with_duplicates() {
    let mut env = Env::new(EnvConfig::new(TaskId::ArrangeBoxes, 1)).expect("env");
    let obs = env.reset().to_vec();
    assert_eq!(env.spec().obs_dim(), 24);
    assert_eq!(env.spec().paper_obs_dim(), 24);
    assert_eq!(env.spec().action.dim(), 3);
    assert_eq!(obs[0..3], obs[3..6]);
    for i in 0..N_BOXES {
        let b = 6 + 6 * i;
        assert_eq!(obs[b..b + 3], obs[b + 3..b + 6]);
        assert!((obs[b + 2] as f64 - HALF).abs() < 1e-6);
    }
}

#[test]
fn success_is_detected_on_a_constructed_state() {
    let (mut sim, mut task) = build();
    sim.reset_home();
    let within = 0.7 * SUCCESS_TOL;
    place(
        &mut sim,
        [
            on_target(0, within, 0.0),
            on_target(1, 0.0, -within),
            on_target(2, -within * 0.7, within * 0.7),
        ],
    );
    assert!(task.evaluate(&sim).success);

    // One box just outside the tolerance.
    place(
        &mut sim,
        [
            on_target(0, 0.0, 0.0),
            on_target(1, 1.3 * SUCCESS_TOL, 0.0),
            on_target(2, 0.0, 0.0),
        ],
    );
    assert!(!task.evaluate(&sim).success);

    // A box lifted off the floor (e.g. on another box) does not count.
    let mut lifted = on_target(2, 0.0, 0.0);
    lifted.z += 2.0 * HALF;
    place(
        &mut sim,
        [on_target(0, 0.0, 0.0), on_target(1, 0.0, 0.0), lifted],
    );
    assert!(!task.evaluate(&sim).success);

    // Through Env: a step from the placed state reports success and ends the episode.
    let mut env = Env::new(EnvConfig::new(TaskId::ArrangeBoxes, 3)).expect("env");
    env.reset();
    place(
        env.sim_mut(),
        [
            on_target(0, 0.0, 0.0),
            on_target(1, 0.0, 0.0),
            on_target(2, 0.0, 0.0),
        ],
    );
    let out = env.step(&[0.0, 0.0, 0.0]).expect("step");
    assert!(out.success && out.terminated);
    assert_eq!(out.reward, 10.0);
}

#[test]
fn initial_states_are_not_successes_and_keep_boxes_apart() {
    let (mut sim, mut task) = build();
    for seed in 0..20 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        sim.reset_home();
        task.reset(&mut sim, &mut rng, simhost::Spread::Standard);
        sim.forward();
        let mut obs = vec![0.0; SPEC.obs_dim()];
        task.observe(&sim, &mut obs);
        for i in 0..N_BOXES {
            let [x, y] = box_xy(&obs, i).map(f64::from);
            for (j, t) in TARGETS.iter().enumerate() {
                let d = ((x - t[0]).powi(2) + (y - t[1]).powi(2)).sqrt();
                assert!(d > 0.08, "seed {seed}: box {i} starts {d} m from pad {j}");
            }
        }
        assert!(!task.evaluate(&sim).success, "seed {seed}");
    }
}

#[test]
fn dense_reward_rises_with_progress() {
    let (mut sim, mut task) = build();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    sim.reset_home();
    task.reset(&mut sim, &mut rng, simhost::Spread::Standard);
    sim.forward();
    let mut obs = vec![0.0; SPEC.obs_dim()];
    task.observe(&sim, &mut obs);
    let start: [DVec3; N_BOXES] = std::array::from_fn(|i| {
        let [x, y] = box_xy(&obs, i).map(f64::from);
        DVec3::new(x, y, HALF)
    });

    // Unchanged state: no progress, penalty.
    let r0 = task.evaluate(&sim).dense_reward;
    assert!((r0 + 0.1).abs() < 1e-6, "{r0}");

    // Box 0 moved 2 cm towards its pad: reward = the distance gained.
    let t0 = on_target(0, 0.0, 0.0);
    let moved = start[0] + (t0 - start[0]).normalize() * 0.02;
    place(&mut sim, [moved, start[1], start[2]]);
    let r1 = task.evaluate(&sim).dense_reward;
    assert!((r1 - 0.02).abs() < 1e-4, "{r1}");

    // Moved back: negative progress plus the penalty.
    place(&mut sim, start);
    let r2 = task.evaluate(&sim).dense_reward;
    assert!((r2 + 0.12).abs() < 1e-4, "{r2}");
}

/// Runs one expert episode; returns (success, violations, observations, disturbed steps).
fn expert_episode(env: &mut Env) -> (bool, u32, Vec<Vec<f32>>, Vec<u32>) {
    let mut a = [0.0f32; 3];
    let mut obs = vec![env.reset().to_vec()];
    let mut violations = 0;
    let mut disturbed = Vec::new();
    loop {
        env.expert_action(&mut a);
        let out = env.step(&a).expect("valid expert action");
        violations += u32::from(out.violation.is_some());
        if out.disturbed {
            disturbed.push(out.step);
            assert_ne!(env.applied_action(), &a[..], "noise changes the action");
        }
        obs.push(env.obs().to_vec());
        if out.terminated || out.truncated {
            return (out.success, violations, obs, disturbed);
        }
    }
}

#[test]
fn expert_succeeds_on_a_fixed_set_of_seeds() {
    let mut env = Env::new(EnvConfig::new(TaskId::ArrangeBoxes, 2024)).expect("env");
    let mut successes = 0;
    for _ in 0..10 {
        let (ok, violations, _, _) = expert_episode(&mut env);
        assert_eq!(violations, 0);
        successes += u32::from(ok);
    }
    assert!(successes >= 9, "{successes}/10");
}

#[test]
fn same_seed_gives_the_same_episode() {
    let run = |seed| {
        let mut env = Env::new(EnvConfig::new(TaskId::ArrangeBoxes, seed)).expect("env");
        expert_episode(&mut env).2
    };
    let a = run(11);
    assert_eq!(a, run(11));
    assert_ne!(a[0], run(12)[0]);
}

#[test]
fn disturbance_fires_for_n_noise_steps() {
    let mut cfg = EnvConfig::new(TaskId::ArrangeBoxes, 9);
    cfg.disturb = true;
    let mut env = Env::new(cfg).expect("env");
    let (_, _, _, disturbed) = expert_episode(&mut env);
    assert_eq!(disturbed.len() as u32, SPEC.n_noise, "{disturbed:?}");
    let first = disturbed[0];
    assert!((3..=SPEC.episode_len / 3 + 1).contains(&first), "{first}");
    assert!(disturbed.windows(2).all(|w| w[1] == w[0] + 1));
}

#[test]
fn expert_leaves_an_unreachable_box_alone_without_violations() {
    let mut env = Env::new(EnvConfig::new(TaskId::ArrangeBoxes, 4)).expect("env");
    env.reset();
    // Box 0 pushed past its pad to the workspace edge: getting behind it would take the TCP
    // out of the workspace.
    let mut poses: [DVec3; N_BOXES] = std::array::from_fn(|i| {
        let [x, y] = box_xy(env.obs(), i).map(f64::from);
        DVec3::new(x, y, HALF)
    });
    poses[0] = DVec3::new(0.715, TARGETS[0][1], HALF);
    place(env.sim_mut(), poses);
    let mut a = [0.0f32; 3];
    let mut last = None;
    for _ in 0..SPEC.episode_len {
        env.expert_action(&mut a);
        let out = env.step(&a).expect("valid expert action");
        assert_eq!(out.violation, None, "step {}", out.step);
        last = Some(out);
        if out.terminated || out.truncated {
            break;
        }
    }
    let out = last.expect("stepped");
    assert!(out.truncated && !out.success);
    // The other two boxes were still placed.
    for (i, t) in TARGETS.iter().enumerate().skip(1) {
        let [x, y] = box_xy(env.obs(), i).map(f64::from);
        let d = ((x - t[0]).powi(2) + (y - t[1]).powi(2)).sqrt();
        assert!(d < SUCCESS_TOL, "box {i} is {d} m from its pad");
    }
}
