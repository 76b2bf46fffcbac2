//! Open-Cabinet: layout, success rule, dense reward, expert, determinism and the contact
//! disturbance, with real physics.

use mujoco_rs::prelude::MjtObjBase;
use simhost::expert::{Driver, run_episodes, run_expert};
use simhost::task::{ROT_STEP, Reader, TaskId, TaskSpec};
use simhost::tasks::open_cabinet::{D_MAX, OC_ROT_STEP};
use simhost::{Env, EnvConfig, RewardMode};

fn offset(spec: &TaskSpec, name: &str) -> usize {
    spec.obs_offset(name).unwrap()
}

fn env(seed: u64) -> Env {
    let mut cfg = EnvConfig::new(TaskId::OpenCabinet, seed);
    cfg.reward = RewardMode::Dense;
    Env::new(cfg).unwrap()
}

/// Puts the drawer at opening `d` (metres) by hand.
fn set_drawer(e: &mut Env, d: f64) {
    let sim = e.sim_mut();
    let j = sim.id(MjtObjBase::mjOBJ_JOINT, "drawer").unwrap();
    let adr = sim.joint_qpos_adr(j);
    sim.data.qpos_mut()[adr] = d;
    sim.forward();
}

#[test]
fn layout_matches_the_paper_table() {
    let e = env(0);
    let spec = *e.spec();
    assert_eq!(spec.paper_obs_dim(), 11); // p_tcp 3, q_tcp 4, g 1, d_door 3
    assert_eq!(spec.obs_dim(), 17); // + p_handle 3, open_dir 3
    assert_eq!(offset(&spec, "d_door"), 8);
    assert_eq!(spec.action.dim(), 7);
    assert_eq!((spec.episode_len, spec.n_interv, spec.n_noise), (50, 5, 5));
}

#[test]
fn closed_drawer_is_no_success_and_an_opened_one_is() {
    let mut e = env(1);
    e.reset();
    let spec = *e.spec();
    let zero = [0.0f32; 7];
    let o = e.step(&zero).unwrap();
    assert!(!o.success && !o.terminated);
    assert!(o.dense_reward < 0.35, "{o:?}");
    // Out of the way: a drawer set open by hand must not close on the fingers.
    for _ in 0..6 {
        e.step(&[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    }

    // Nearly there is not enough.
    set_drawer(&mut e, D_MAX - 0.01);
    let o = e.step(&zero).unwrap();
    assert!(!o.success, "{o:?}");

    set_drawer(&mut e, D_MAX + 0.01);
    let o = e.step(&zero).unwrap();
    assert!(o.success && o.terminated, "{o:?}");
    let d = offset(&spec, "d_door");
    let obs = e.obs();
    assert!((obs[d] as f64 - (D_MAX + 0.01)).abs() < 2e-3, "{obs:?}");
    assert_eq!((obs[d], obs[d]), (obs[d + 1], obs[d + 2]));
}

#[test]
fn dense_reward_rises_with_opening_and_with_reaching() {
    let mut e = env(2);
    e.reset();
    let zero = [0.0f32; 7];
    let mut last = -1.0;
    for d in [0.0, 0.05, 0.1, 0.15, 0.2] {
        set_drawer(&mut e, d);
        let r = e.step(&zero).unwrap().dense_reward;
        assert!(r > last, "d {d}: {r} after {last}");
        last = r;
    }

    // Under the expert: reaching (<= 0.3) first, then opening (-> 1).
    e.reset();
    let mut a = [0.0f32; 7];
    let mut dense = Vec::new();
    let mut success = false;
    for _ in 0..50 {
        e.expert_action(&mut a);
        let o = e.step(&a).unwrap();
        dense.push(o.reward);
        if o.terminated || o.truncated {
            success = o.success;
            break;
        }
    }
    assert!(success, "{dense:?}");
    assert!(dense[0] < 0.3, "{dense:?}");
    assert!(*dense.last().unwrap() > 0.95, "{dense:?}");
}

#[test]
fn expert_solves_a_fixed_set() {
    let r = run_expert(EnvConfig::new(TaskId::OpenCabinet, 1234), 10).unwrap();
    assert!(r.success_rate >= 0.9, "{r:?}");
    assert_eq!(r.violations, 0);
}

#[test]
fn expert_takes_over_from_an_off_nominal_state() {
    // Markovian: after a stranger's actions (arm moved and turned, gripper closed on nothing)
    // and with the drawer already partly open, the expert still finishes the job.
    let mut e = env(3);
    let mut a = [0.0f32; 7];
    for k in 0..3 {
        e.reset();
        set_drawer(&mut e, 0.04 * k as f64);
        let stranger = [0.6, -0.5 + 0.5 * k as f32, 0.4, 0.5, -0.4, -0.6, 1.0];
        for _ in 0..5 {
            e.step(&stranger).unwrap();
        }
        let success = loop {
            e.expert_action(&mut a);
            let o = e.step(&a).unwrap();
            assert!(o.violation.is_none(), "{o:?}");
            if o.terminated || o.truncated {
                break o.success;
            }
        };
        assert!(success, "start {k}");
    }
}

#[test]
fn same_seed_same_episodes() {
    let run = |seed: u64, disturb: bool| {
        let mut cfg = EnvConfig::new(TaskId::OpenCabinet, seed);
        cfg.disturb = disturb;
        let mut e = Env::new(cfg).unwrap();
        let mut a = [0.0f32; 7];
        let mut trace = Vec::new();
        for _ in 0..2 {
            trace.extend_from_slice(e.reset());
            for _ in 0..50 {
                e.expert_action(&mut a);
                let o = e.step(&a).unwrap();
                trace.extend_from_slice(e.obs());
                if o.terminated || o.truncated {
                    break;
                }
            }
        }
        trace
    };
    for disturb in [false, true] {
        let (a, b) = (run(5, disturb), run(5, disturb));
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
    // Another seed places the cabinet elsewhere.
    let spec = *env(0).spec();
    let h = offset(&spec, "p_handle");
    assert_ne!(run(5, false)[h..h + 3], run(6, false)[h..h + 3]);
}

#[test]
fn contact_disturbance_fires_in_both_forms_and_the_expert_recovers() {
    let mut cfg = EnvConfig::new(TaskId::OpenCabinet, 99);
    cfg.disturb = true;
    let mut e = Env::new(cfg).unwrap();
    let spec = *e.spec();
    let (p, hd) = (offset(&spec, "p_tcp"), offset(&spec, "p_handle"));
    let (mut forced, mut noisy, mut successes) = (0, 0, 0);
    let mut a = [0.0f32; 7];
    let episodes = 10;
    for _ in 0..episodes {
        e.reset();
        let mut first = true;
        loop {
            e.expert_action(&mut a);
            let before = e.obs().to_vec();
            let o = e.step(&a).unwrap();
            if o.disturbed && first {
                first = false;
                // Fires on contact: the gripper is at the cabinet, not at home.
                let tcp = &before[p..p + 3];
                let handle = &before[hd..hd + 3];
                let dist: f32 = (0..3).map(|i| (tcp[i] - handle[i]).powi(2)).sum();
                assert!(dist.sqrt() < 0.1, "fired away from the cabinet: {before:?}");
                let applied = e.applied_action();
                if applied[3..6] == [0.0; 3] && applied[6] == 0.0 {
                    // Forced move: open, unit direction, upwards off the handle.
                    let n: f32 = applied[..3].iter().map(|x| x * x).sum();
                    assert!((n - 1.0).abs() < 1e-4 && applied[2] > 0.0, "{applied:?}");
                    forced += 1;
                } else {
                    assert_ne!(applied, &a[..], "noise changed nothing");
                    noisy += 1;
                }
            }
            if o.terminated || o.truncated {
                successes += u32::from(o.success);
                break;
            }
        }
        assert!(!first, "the disturbance never fired");
    }
    assert!(forced > 0 && noisy > 0, "forced {forced}, noisy {noisy}");
    assert!(successes >= 8, "{successes}/{episodes}");
}

#[test]
fn home_pose_already_straddles_a_square_on_bar() {
    // At reset the TCP points down with its fingers closing across the bar: the only turn
    // a grasp needs is the cabinet's yaw, drawn in [-0.25, 0.25] rad.
    let mut e = env(5);
    let spec = *e.spec();
    for _ in 0..5 {
        let o = Reader::new(e.reset(), &spec);
        let (q_tcp, open) = (o.quat("q_tcp"), o.vec3("open_dir"));
        // Fingers close along the TCP's y axis; it must lie along the opening direction.
        let across = (q_tcp * glam::DVec3::Y).dot(open).abs();
        assert!(
            across > 0.25f64.cos() - 0.02,
            "fingers {across} along open_dir"
        );
        let down = (q_tcp * glam::DVec3::Z).z;
        assert!(down < -0.99, "TCP z axis {down}");
    }
}

#[test]
fn random_exploration_rarely_trips_the_wrist() {
    // At the common rotation step uniformly random actions ended about a quarter of the
    // episodes by a joint-velocity violation (47 of 200, seed 7); at the task's half step
    // about 3 % (6 of 200). A repeated run is the same: the driver is seeded.
    let cfg = EnvConfig::new(TaskId::OpenCabinet, 7);
    let a = run_episodes(cfg, 40, Driver::Random { scale: 1.0 }).unwrap();
    const { assert!(OC_ROT_STEP < ROT_STEP) };
    assert!(
        a.violations <= 4,
        "{} of 40: {:?}",
        a.violations,
        a.violations_by_rule
    );
    assert_eq!((a.driver, a.episodes), ("random", 40));
    // Pulling a drawer 22 cm open is out of reach of random actions.
    assert_eq!(a.success_rate, 0.0);
    let b = run_episodes(cfg, 40, Driver::Random { scale: 1.0 }).unwrap();
    assert_eq!(a, b);
}
