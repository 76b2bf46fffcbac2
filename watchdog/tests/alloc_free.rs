//! The watchdog's judge allocates nothing per step: frames, the operator's messages,
//! actions to vet (valid, NaN, a refused segment), violations and episode ends.

use shm_schema::config::{Mode, WatchdogSection};
use shm_schema::{ActionMsg, Frame, Intervention, Source, StepId, Verdict, frame};
use watchdog::Judge;

#[path = "../../shm-schema/tests/common/counting.rs"]
mod counting;

const SPEC: &hilrm::TaskSpec = &hilrm::tasks::pick_cube::SPEC;

fn frame_at(episode: u64, step: u32, flags: u32, tcp: [f64; 3]) -> Frame {
    let mut f = Frame::zeroed();
    f.id = StepId {
        run: 1,
        episode,
        step,
        _pad: 0,
    };
    f.flags = flags;
    f.act_dim = 7;
    f.n_interv = SPEC.n_interv;
    f.facts.tcp_min = tcp;
    f.facts.tcp_max = tcp;
    f.applied_source = Source::Policy as u32;
    f
}

/// One episode: the operator takes over for one step at each of steps 2, 4, ... (more
/// segments than N_interv), a NaN action at step 3, and the TCP leaves the workspace at
/// `len - 1`. Returns the verdicts' counts (apply, hold, terminate).
fn episode(j: &mut Judge, ep: u64, len: u32, now: &mut u64, counts: &mut [u32; 3]) {
    for step in 0..len {
        *now += 100_000_000;
        let first = if step == 0 { frame::FIRST } else { 0 };
        let tcp = if step + 1 == len {
            [0.5, 0.0, 0.9]
        } else {
            [0.5, 0.0, 0.2]
        };
        let f = frame_at(ep, step, first, tcp);
        j.on_frame(&f, *now);
        let mut iv = Intervention::zeroed();
        iv.id = f.id;
        iv.active = u32::from(step > 0 && step % 2 == 0);
        let _ = j.on_intervention(&iv, *now);
        let mut a = ActionMsg::zeroed();
        a.id = f.id;
        a.dim = 7;
        a.source = if iv.active == 1 {
            Source::Intervention
        } else {
            Source::Policy
        } as u32;
        a.policy[..7].copy_from_slice(&[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]);
        if step == 3 {
            a.policy[1] = f32::NAN;
        }
        a.intervention[..7].copy_from_slice(&[-0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let c = j
            .on_action(&a, *now)
            .expect("the pending frame is answered");
        let k = match Verdict::from_u32(c.verdict) {
            Some(Verdict::Apply) => 0,
            Some(Verdict::Hold) => 1,
            _ => 2,
        };
        counts[k] += 1;
        let _ = j.poll(*now);
        j.drain_events(|e| {
            std::hint::black_box(e);
        });
    }
}

#[test]
fn judging_allocates_nothing_once_warm() {
    counting::check();
    let mut j = Judge::new(SPEC, &WatchdogSection::default(), Mode::Lockstep);
    let (mut now, mut counts) = (1u64, [0u32; 3]);
    episode(&mut j, 0, 20, &mut now, &mut counts);
    let before = counting::so_far();
    let mut warm = [0u32; 3];
    for ep in 1..6 {
        episode(&mut j, ep, 20, &mut now, &mut warm);
    }
    let n = counting::so_far() - before;
    assert_eq!(n, 0, "{n} allocations in 100 judged steps");
    // It judged: a hold for each NaN, a termination at each workspace exit, the rest applied.
    assert_eq!(warm, [90, 5, 5], "apply / hold / terminate");
    assert!(j.stats().vetoes >= 5 && j.stats().segments_refused >= 5);
}

#[test]
fn real_time_holds_allocate_nothing() {
    counting::check();
    let mut j = Judge::new(SPEC, &WatchdogSection::default(), Mode::Realtime);
    let (mut now, mut holds, mut applied) = (1u64, 0u32, 0u32);
    let run = |j: &mut Judge, ep: u64, now: &mut u64, holds: &mut u32, applied: &mut u32| {
        for step in 0..20u32 {
            *now += 100_000_000;
            let first = if step == 0 { frame::FIRST } else { 0 };
            let f = frame_at(ep, step, first, [0.5, 0.0, 0.2]);
            j.on_frame(&f, *now);
            if step % 4 == 3 {
                // The actor misses this step: the deadline passes and the plant holds.
                assert!(j.poll(*now + 1_000).is_none(), "not before the deadline");
                let c = j.poll(*now + 90_000_000).expect("a hold at the deadline");
                assert_eq!(Verdict::from_u32(c.verdict), Some(Verdict::Hold));
                *holds += 1;
            } else {
                let mut a = ActionMsg::zeroed();
                a.id = f.id;
                a.dim = 7;
                a.source = Source::Policy as u32;
                a.policy[..7].copy_from_slice(&[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]);
                let c = j.on_action(&a, *now + 1_000_000).unwrap();
                *applied += u32::from(Verdict::from_u32(c.verdict) == Some(Verdict::Apply));
            }
            j.drain_events(|e| {
                std::hint::black_box(e);
            });
        }
    };
    let (mut h0, mut a0) = (0, 0);
    run(&mut j, 0, &mut now, &mut h0, &mut a0);
    let before = counting::so_far();
    for ep in 1..6 {
        run(&mut j, ep, &mut now, &mut holds, &mut applied);
    }
    let n = counting::so_far() - before;
    assert_eq!(n, 0, "{n} allocations in 100 real-time steps");
    assert_eq!((holds, applied), (25, 75));
    assert!(!j.latched(), "single misses do not latch an e-stop");
}
