//! The simulation host's per-step work allocates nothing once warm: applying a vetted
//! command (real MuJoCo physics, 50 substeps), disturbances, building the frame, resets.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use shm_schema::{Command, EpisodeEnd, MAX_ACT, Reason, Source, Verdict, frame};
use simhost::process::Plant;
use simhost::{EnvConfig, TaskId};

struct Counting;

thread_local! {
    // Const-initialised, no destructor: usable from inside the allocator.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded to the system allocator unchanged; only a thread-local
// counter is bumped on the way.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller's contract is passed on as it is.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        count();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn plant_steps_allocate_nothing_once_warm() {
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
            let before = ALLOCS.with(|c| c.get());
            step(&mut p, i, &expert, &mut command);
            allocs += ALLOCS.with(|c| c.get()) - before;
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
