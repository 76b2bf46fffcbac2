//! The simulation host's per-step work allocates nothing once warm: applying a vetted
//! command (real MuJoCo physics, 50 substeps), disturbances, building the frame, resets.

use shm_schema::{Command, EpisodeEnd, MAX_ACT, Reason, Source, Verdict, frame};
use simhost::process::Plant;
use simhost::{EnvConfig, TaskId};

#[path = "../../shm-schema/tests/common/counting.rs"]
mod counting;

#[test]
fn plant_steps_allocate_nothing_once_warm() {
    counting::check();
    for task in [
        TaskId::PickCube,
        TaskId::OpenCabinet,
        TaskId::ArrangeBoxes,
        TaskId::StraightenRope,
    ] {
        let mut cfg = EnvConfig::new(task, 3);
        cfg.disturb = true;
        let mut p = Plant::new(cfg, 1).unwrap();
        p.reset(EpisodeEnd::None, Reason::None);
        let mut expert = vec![0.0f32; p.env.spec().action.dim()];
        let mut command = Command::zeroed();
        // The expert's action (computed outside the measured part); every 15th step a
        // termination (the watchdog's word), a reset after each DONE frame.
        let step = |p: &mut Plant, i: u32, expert: &[f32], c: &mut Command| {
            c.id = p.frame.id;
            c.dim = p.frame.act_dim;
            c.source = Source::Policy as u32;
            let (verdict, reason) = if p.frame.has(frame::DONE) {
                (Verdict::Reset, Reason::None)
            } else if i % 15 == 14 {
                (Verdict::Terminate, Reason::WorkspaceExit)
            } else {
                (Verdict::Apply, Reason::None)
            };
            c.verdict = verdict as u32;
            c.reason = reason as u32;
            c.action = [0.0; MAX_ACT];
            c.action[..expert.len()].copy_from_slice(expert);
            assert!(p.apply(c).unwrap());
        };
        for i in 0..30 {
            p.env.expert_action(&mut expert);
            step(&mut p, i, &expert, &mut command);
        }
        let (episodes, steps) = (p.episodes, p.steps);
        let mut allocs = 0;
        for i in 0..90 {
            p.env.expert_action(&mut expert);
            let before = counting::so_far();
            step(&mut p, i, &expert, &mut command);
            allocs += counting::so_far() - before;
        }
        assert_eq!(allocs, 0, "{task}: {allocs} allocations in 90 plant steps");
        // The physics ran and episodes turned over.
        assert!(
            p.steps >= steps + 80,
            "{task}: steps {steps} -> {}",
            p.steps
        );
        assert!(
            p.episodes >= episodes + 6,
            "{task}: episodes {episodes} -> {}",
            p.episodes
        );
    }
}
