//! Straighten-Rope: success and reward on constructed rope shapes, reset, expert,
//! determinism and the rope-contact disturbance.

use std::f64::consts::FRAC_PI_2;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use simhost::env::ActionError;
use simhost::safety::SafetyFacts;
use simhost::sim::Sim;
use simhost::task::Task;
use simhost::tasks::straighten_rope::{
    self, FINGER_HALF, N_NODES, N_SEG, ROPE_LEN, ROPE_RADIUS, RopeJoints, SEG_LEN, SUCCESS_DEV,
    X_LINE, shape_metrics,
};
use simhost::{Env, EnvConfig, TaskId};

/// The task's sim and task with the robot at home.
fn build() -> (Sim, Box<dyn Task>) {
    let (mut sim, task) = straighten_rope::build().expect("scene compiles");
    sim.reset_home();
    (sim, task)
}

/// Lays the rope flat from `start` with the given segment headings (world yaw).
fn set_shape(sim: &mut Sim, start: (f64, f64), headings: &[f64; N_SEG]) {
    RopeJoints::new(sim)
        .expect("rope joints")
        .lay(sim, start, headings);
}

/// Straight along the line, centred at y = 0, shifted by `dx` off the line.
fn straight(sim: &mut Sim, dx: f64) {
    set_shape(sim, (X_LINE + dx, -0.5 * ROPE_LEN), &[FRAC_PI_2; N_SEG]);
}

fn metrics(task: &dyn Task, sim: &Sim) -> (f64, f64) {
    let mut obs = vec![0.0f32; task.spec().obs_dim()];
    task.observe(sim, &mut obs);
    let off = task.spec().obs_offset("rope_xy").expect("rope_xy");
    shape_metrics(|k| (obs[off + 2 * k] as f64, obs[off + 2 * k + 1] as f64))
}

#[test]
fn layout_matches_the_paper_plus_rope_nodes() {
    let spec = &straighten_rope::SPEC;
    assert_eq!(spec.paper_obs_dim(), 7);
    assert_eq!(spec.obs_dim(), 7 + 2 * N_NODES);
    assert_eq!(spec.action.dim(), 3);
    assert_eq!(spec.action.discrete, Some("z"));
    assert_eq!((spec.episode_len, spec.n_interv, spec.n_noise), (70, 10, 2));
}

#[test]
fn straight_rope_on_the_line_succeeds_and_nodes_are_right() {
    let (mut sim, mut task) = build();
    straight(&mut sim, 0.0);
    let (dev, span) = metrics(task.as_ref(), &sim);
    assert!(dev < 1e-6, "dev {dev}");
    assert!((span - ROPE_LEN).abs() < 1e-6, "span {span}");
    assert!(task.evaluate(&sim).success);
}

#[test]
fn off_line_or_bunched_ropes_fail() {
    let (mut sim, mut task) = build();
    straight(&mut sim, 0.025);
    assert!(!task.evaluate(&sim).success, "2.5 cm off the line");

    // Zigzag along the line: close to it on average but bunched (span cos 0.6 = 0.83 L).
    let mut h = [0.0; N_SEG];
    for (k, a) in h.iter_mut().enumerate() {
        *a = FRAC_PI_2 + if k % 2 == 0 { 0.6 } else { -0.6 };
    }
    let dx = 0.5 * SEG_LEN * 0.6f64.sin();
    set_shape(&mut sim, (X_LINE + dx, -0.15), &h);
    let (dev, span) = metrics(task.as_ref(), &sim);
    assert!(dev <= SUCCESS_DEV, "dev {dev}: the span must be what fails");
    assert!(span < 0.9 * ROPE_LEN, "span {span}");
    assert!(!task.evaluate(&sim).success, "bunched rope on the line");
}

#[test]
fn resets_are_unsolved_but_solvable_and_seeded() {
    let (mut sim, mut task) = build();
    for seed in 0..30 {
        sim.reset_home();
        task.reset(
            &mut sim,
            &mut ChaCha8Rng::seed_from_u64(seed),
            simhost::Spread::Standard,
        );
        let (dev, span) = metrics(task.as_ref(), &sim);
        assert!(dev >= 0.03 - 1e-6, "seed {seed}: dev {dev}");
        assert!(span >= 0.93 * ROPE_LEN - 1e-3, "seed {seed}: span {span}");
        assert!(!task.evaluate(&sim).success, "seed {seed}");
    }
}

#[test]
fn dense_reward_rises_with_progress_only() {
    let (mut sim, mut task) = build();
    task.reset(
        &mut sim,
        &mut ChaCha8Rng::seed_from_u64(1),
        simhost::Spread::Standard,
    );
    straight(&mut sim, 0.04);
    task.evaluate(&sim);
    straight(&mut sim, 0.03);
    let r = task.evaluate(&sim).dense_reward;
    assert!(
        (r - 0.5).abs() < 1e-3,
        "1 cm closer: 50 * 0.01 = 0.5, got {r}"
    );
    straight(&mut sim, 0.035);
    assert_eq!(task.evaluate(&sim).dense_reward, 0.0, "moving away");
    straight(&mut sim, 0.0);
    assert_eq!(task.evaluate(&sim).dense_reward, 1.0, "clipped at 1");
}

fn run_expert(seed: u64, episodes: usize, disturb: bool) -> usize {
    let mut cfg = EnvConfig::new(TaskId::StraightenRope, seed);
    cfg.disturb = disturb;
    let mut env = Env::new(cfg).expect("env");
    let mut a = [0.0f32; 3];
    let mut successes = 0;
    for _ in 0..episodes {
        env.reset();
        loop {
            env.expert_action(&mut a);
            let o = env.step(&a).expect("valid expert action");
            if !disturb {
                assert_eq!(o.violation, None, "nominal expert step {}", o.step);
            }
            if o.terminated || o.truncated {
                successes += usize::from(o.success);
                break;
            }
        }
    }
    successes
}

#[test]
fn expert_succeeds_on_fixed_seeds() {
    let n = run_expert(3, 10, false);
    assert!(n >= 9, "nominal {n}/10");
    let n = run_expert(4, 10, true);
    assert!(n >= 8, "disturbed {n}/10");
}

#[test]
fn same_seed_same_episodes() {
    let mut envs = [0, 1].map(|_| Env::new(EnvConfig::new(TaskId::StraightenRope, 42)).unwrap());
    let mut a = [0.0f32; 3];
    for _ in 0..2 {
        let o0 = envs[0].reset().to_vec();
        assert_eq!(o0, envs[1].reset());
        loop {
            envs[0].expert_action(&mut a);
            let s0 = envs[0].step(&a).unwrap();
            let s1 = envs[1].step(&a).unwrap();
            assert_eq!(envs[0].obs(), envs[1].obs());
            assert_eq!(s0, s1);
            if s0.terminated || s0.truncated {
                break;
            }
        }
    }
}

#[test]
fn rope_contact_doubles_motion_and_sometimes_inverts_z() {
    let mut cfg = EnvConfig::new(TaskId::StraightenRope, 9);
    cfg.disturb = true;
    let mut env = Env::new(cfg).unwrap();
    let mut a = [0.0f32; 3];
    let (mut inverted, mut kept) = (0, 0);
    for _ in 0..8 {
        env.reset();
        let mut disturbed = 0;
        loop {
            env.expert_action(&mut a);
            let o = env.step(&a).unwrap();
            if o.disturbed {
                disturbed += 1;
                let applied = env.applied_action();
                assert_eq!(&applied[..2], &[2.0 * a[0], 2.0 * a[1]]);
                if applied[2] == a[2] {
                    kept += 1;
                } else {
                    assert_eq!(applied[2], 1.0 - a[2]);
                    inverted += 1;
                }
            }
            if o.terminated || o.truncated {
                break;
            }
        }
        assert_eq!(disturbed, 2, "fires once per episode for N_noise steps");
    }
    assert!(inverted > 0 && kept > 0, "inverted {inverted}, kept {kept}");
}

/// Lowers the gripper in place (action z = 0) for `steps` control steps.
fn lower_in_place(sim: &mut Sim, task: &dyn Task, steps: usize) {
    let mut facts = SafetyFacts::default();
    for _ in 0..steps {
        let target = task.command(sim, &[0.0, 0.0, 0.0]);
        sim.control_step(&target, &mut facts);
    }
}

#[test]
fn contact_trigger_sees_fingertips_at_the_rope_only() {
    let (mut sim, task) = build();
    let far = sim.tcp_pos().x + 0.15;
    straight_at(&mut sim, far);
    assert!(!task.disturbance_contact(&sim), "gripper raised at home");
    lower_in_place(&mut sim, task.as_ref(), 5);
    assert!(
        !task.disturbance_contact(&sim),
        "lowered 15 cm from the rope"
    );
    // Rope along y, its side 1 mm from the lowered fingertips.
    let x = sim.tcp_pos().x + FINGER_HALF + ROPE_RADIUS + 0.001;
    straight_at(&mut sim, x);
    assert!(task.disturbance_contact(&sim), "lowered beside the rope");
    straight_at(&mut sim, x + 0.01);
    assert!(!task.disturbance_contact(&sim), "1 cm away");
}

fn straight_at(sim: &mut Sim, x: f64) {
    set_shape(sim, (x, -0.5 * ROPE_LEN), &[FRAC_PI_2; N_SEG]);
}

#[test]
fn z_must_be_discrete() {
    let mut env = Env::new(EnvConfig::new(TaskId::StraightenRope, 0)).unwrap();
    env.reset();
    assert!(matches!(
        env.step(&[0.0, 0.0, 0.5]),
        Err(ActionError::NotDiscrete { index: 2, .. })
    ));
    assert!(env.step(&[0.0, 0.0, 1.0]).is_ok());
}
