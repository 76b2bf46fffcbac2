//! Environment behaviour shared by all tasks, exercised on Pick-Cube with real physics:
//! seeding, action validation, and each safety fact on a constructed state.

use simhost::env::ActionError;
use simhost::safety::Violation;
use simhost::{Env, EnvConfig, TaskId};

fn env() -> Env {
    Env::new(EnvConfig::new(TaskId::PickCube, 3)).expect("assets present (run scripts/setup)")
}

/// Puts the arm at `q` (rest of the state as reset left it) with joint velocities `qd`.
fn set_arm(env: &mut Env, q: [f64; 7], qd: [f64; 7]) {
    env.sim_mut().set_arm(q, qd);
}

const ZERO: [f32; 7] = [0.0; 7];

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let run = |seed| {
        let mut e = Env::new(EnvConfig::new(TaskId::PickCube, seed)).unwrap();
        let mut trace = Vec::new();
        let mut a = [0.0f32; 7];
        for _ in 0..2 {
            trace.extend_from_slice(e.reset());
            for _ in 0..20 {
                e.expert_action(&mut a);
                let o = e.step(&a).unwrap();
                trace.extend_from_slice(e.obs());
                trace.push(o.reward);
                if o.terminated || o.truncated {
                    break;
                }
            }
        }
        trace.iter().map(|x| x.to_bits()).collect::<Vec<u32>>()
    };
    assert_eq!(run(11), run(11));
    assert_ne!(run(11), run(12));
}

/// simhost offers its core between substeps on split placement (`Sim::yield_every`): the
/// physics must not notice.
#[test]
fn yielding_between_substeps_leaves_the_physics_bit_for_bit() {
    let run = |yield_every| {
        let mut e = Env::new(EnvConfig::new(TaskId::PickCube, 4)).unwrap();
        e.sim_mut().yield_every = yield_every;
        let mut trace = e.reset().to_vec();
        let mut a = [0.0f32; 7];
        for _ in 0..15 {
            e.expert_action(&mut a);
            e.step(&a).unwrap();
            trace.extend_from_slice(e.obs());
        }
        trace.iter().map(|x| x.to_bits()).collect::<Vec<u32>>()
    };
    assert_eq!(run(0), run(2));
}

#[test]
fn episodes_differ_but_replay_from_their_seed() {
    let mut e = env();
    let first = e.reset().to_vec();
    let second = e.reset().to_vec();
    assert_ne!(first, second, "consecutive episodes must be randomised");
    let s1 = simhost::env::episode_seed(3, 0);
    assert_eq!(e.reset_with_seed(s1), &first[..]);
}

#[test]
fn bad_actions_are_refused_and_change_nothing() {
    let mut e = env();
    e.reset();
    let before = e.obs().to_vec();
    let mut nan = ZERO;
    nan[1] = f32::NAN;
    assert!(matches!(
        e.step(&nan),
        Err(ActionError::NotFinite { index: 1, .. })
    ));
    let mut big = ZERO;
    big[0] = 1.5;
    assert!(matches!(
        e.step(&big),
        Err(ActionError::OutOfRange { index: 0, .. })
    ));
    let mut grip = ZERO;
    grip[6] = 0.5;
    assert!(matches!(
        e.step(&grip),
        Err(ActionError::NotDiscrete { index: 6, .. })
    ));
    assert!(matches!(
        e.step(&ZERO[..3]),
        Err(ActionError::WrongLength { got: 3, .. })
    ));
    assert_eq!(e.obs(), &before[..]);
    assert_eq!(e.step_index(), 0);
    assert!(e.step(&ZERO).is_ok());
}

#[test]
fn nominal_hold_is_safe() {
    let mut e = env();
    e.reset();
    let mut close = ZERO;
    close[6] = 1.0; // an empty close: the pads touch each other, which is no self-collision
    for _ in 0..5 {
        let o = e.step(&close).unwrap();
        assert_eq!(o.violation, None, "{:?}", o.facts);
        assert_eq!(o.reward, 0.0);
    }
    assert!(e.sim().gripper_closure() > 0.9);
}

#[test]
fn workspace_exit_terminates_with_minus_one() {
    let mut e = env();
    e.reset();
    // Base yaw swings the TCP to y ~ 0.4, outside the Pick-Cube box (|y| <= 0.35).
    set_arm(&mut e, [0.9, 0.195, 0.0, -2.43, 0.0, 2.62, 0.785], [0.0; 7]);
    assert!(e.sim().tcp_pos().y > 0.35);
    let o = e.step(&ZERO).unwrap();
    assert_eq!(o.violation, Some(Violation::WorkspaceExit));
    assert!(o.terminated && !o.success);
    assert_eq!(o.reward, -1.0);
    assert!(matches!(e.step(&ZERO), Err(ActionError::EpisodeOver)));
}

#[test]
fn joint_velocity_over_limit_is_detected() {
    let mut e = env();
    e.reset();
    let q = [0.0, 0.195, 0.0, -2.43, 0.0, 2.62, 0.785];
    set_arm(&mut e, q, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.2]);
    let o = e.step(&ZERO).unwrap();
    assert!(o.facts.joint_vel_ratio > 1.0);
    assert_eq!(o.facts.joint_vel_worst, 6);
    assert_eq!(o.violation, Some(Violation::JointVelocity));
}

#[test]
fn tcp_velocity_over_limit_is_detected() {
    let mut e = env();
    e.reset();
    // Every joint within its limit, but shoulder and elbow together sweep the TCP fast.
    let q = [0.0, 0.195, 0.0, -2.43, 0.0, 2.62, 0.785];
    set_arm(&mut e, q, [0.0, 2.0, 0.0, -2.0, 0.0, 0.0, 0.0]);
    let o = e.step(&ZERO).unwrap();
    assert!(o.facts.joint_vel_ratio <= 1.0, "{:?}", o.facts);
    assert!(o.facts.tcp_speed > 1.0, "{:?}", o.facts);
    assert_eq!(o.violation, Some(Violation::TcpVelocity));
}

#[test]
fn self_collision_is_detected() {
    let mut e = env();
    e.reset();
    // Found by sampling joint space: the gripper inside link 6's collision mesh, TCP still
    // inside the workspace.
    let q = [-1.9464, -1.5668, 1.7329, -2.1002, 2.0420, 0.0251, 0.1045];
    set_arm(&mut e, q, [0.0; 7]);
    assert!(
        e.spec()
            .safety
            .workspace
            .contains(e.sim().tcp_pos().to_array())
    );
    let o = e.step(&ZERO).unwrap();
    assert!(o.facts.self_collision, "{:?}", o.facts);
    assert!(o.violation.is_some());
}
