//! The actor's per-step work allocates nothing once warm: deciding ahead of the operator,
//! merging an intervention, building and labelling transitions, closing episodes, and
//! swapping in each new weights version the learner publishes.

use std::collections::VecDeque;

use actor::Actor;
use agents::AgentConfig;
use shm_schema::config::WeightSwap;
use shm_schema::{EpisodeEnd, Frame, Intervention, Reason, Source, TransitionMsg, frame};

mod common;
#[path = "../../shm-schema/tests/common/counting.rs"]
mod counting;

use common::{OBS, blob};

fn frame_at(episode: u64, step: u32, flags: u32, applied: Source) -> Frame {
    let mut f = Frame::zeroed();
    f.id.episode = episode;
    f.id.step = step;
    f.obs_dim = OBS as u32;
    f.act_dim = 7;
    for (k, o) in f.obs[..OBS].iter_mut().enumerate() {
        *o = ((step as usize * 13 + k * 5) % 11) as f32 * 0.1 - 0.5;
    }
    f.applied[..6].fill(0.25);
    f.flags = flags;
    f.applied_source = applied as u32;
    f.reward = if flags & frame::SUCCESS != 0 {
        10.0
    } else {
        0.0
    };
    f
}

/// One episode of `len` steps, the operator in control over steps 5..9, ended by the
/// watchdog (even episodes: a joint-speed violation) or by success (odd).
fn episode(a: &mut Actor, ep: u64, len: u32, out: &mut VecDeque<TransitionMsg>) -> u32 {
    let mut decided = 0;
    for step in 0..len {
        let first = if step == 0 { frame::FIRST } else { 0 };
        let last = if step + 1 == len && ep % 2 == 1 {
            frame::SUCCESS | frame::DONE
        } else {
            0
        };
        let src = match step {
            0 => Source::None,
            6..=10 => Source::Intervention,
            _ => Source::Policy,
        };
        let mut f = frame_at(ep, step, first | last, src);
        if step == 0 && ep > 0 {
            let (end, reason) = if ep % 2 == 1 {
                (EpisodeEnd::Terminated, Reason::JointVelocity)
            } else {
                (EpisodeEnd::Success, Reason::None)
            };
            f.prev_end = end as u32;
            f.prev_reason = reason as u32;
        }
        let mut iv = Intervention::zeroed();
        iv.id = f.id;
        iv.active = u32::from((5..10).contains(&step));
        iv.action[..6].fill(-0.5);
        a.precompute(&f).unwrap();
        let m = a.on_frame(&f, Some(&iv), out).unwrap();
        assert!(
            m.policy[..6]
                .iter()
                .all(|v| v.is_finite() && v.abs() <= 1.0)
        );
        decided += 1;
    }
    decided
}

#[test]
fn steps_allocate_nothing_once_warm() {
    counting::check();
    for swap in [WeightSwap::Step, WeightSwap::Episode] {
        let cfg = AgentConfig {
            obs_dim: OBS,
            ..AgentConfig::default()
        };
        let blobs: Vec<Vec<f32>> = (1..=7).map(|v| blob(&cfg, 20 + v, v)).collect();
        let mut a = Actor::new(cfg, false, 11).unwrap();
        // The actor's outbox is preallocated by its loop the same way.
        let mut out: VecDeque<TransitionMsg> = VecDeque::with_capacity(8192);
        let mut warm = 0;
        // The first version brings the fitted normalisation (a new policy, once).
        a.offer_weights(&blobs[0], swap).unwrap();
        for ep in 0..2 {
            warm += episode(&mut a, ep, 20, &mut out);
        }
        assert!(warm > 0);
        let before = counting::so_far();
        let mut steps = 0;
        for ep in 2..8 {
            // A newer version between episodes: copied in place at once (`Step`), or into
            // the staging buffer and in place at the next episode's first frame.
            a.offer_weights(&blobs[ep as usize - 1], swap).unwrap();
            steps += episode(&mut a, ep, 20, &mut out);
        }
        let n = counting::so_far() - before;
        assert_eq!(
            n, 0,
            "{swap:?}: {n} allocations in {steps} steps and 6 weight swaps"
        );
        // The steps did what they do: transitions came out, interventions among them, and
        // every version was taken.
        assert!(out.len() >= 6 * 19, "{} transitions", out.len());
        let iv = out
            .iter()
            .filter(|t| t.flags & agents::flags::INTERVENTION != 0)
            .count();
        assert!(iv >= 6 * 4, "{iv} intervention transitions");
        assert_eq!(a.weights_version(), 7, "{swap:?}");
        assert_eq!(a.weight_swaps, 7, "{swap:?}");
    }
}
