//! The shared-memory data path once the ports exist: a frame published, its wake-up,
//! received; a transition sent (lossless channel); a weights blob loaned, written, sent and
//! read on the other side. Waking, waiting and receiving allocate nothing; iceoryx2 0.10
//! itself allocates one small `Rc` per loaned sample (`SampleMutUninit::new` ->
//! `ChunkMutSharedState::new`, `chunk_mut_shared_state.rs:102`), so a send costs exactly one
//! heap allocation and nothing of ours adds to it.

use std::time::Duration;

use shm_schema::{Bus, Channel, Frame, Ipc, Role, TransitionMsg, WeightsHeader};

#[path = "common/counting.rs"]
mod counting;

#[test]
fn waking_and_receiving_allocate_nothing_a_send_only_iceoryx2s_one() {
    counting::check();
    let prefix = format!("allocfree{}", std::process::id());
    let bus = Bus::<Ipc>::new(&prefix, "alloc-test").unwrap();
    let frames = bus.publisher::<Frame>(Channel::Frame).unwrap();
    let frames_in = bus.subscriber::<Frame>(Channel::Frame).unwrap();
    let transitions = bus.publisher::<TransitionMsg>(Channel::Transition).unwrap();
    let transitions_in = bus
        .subscriber::<TransitionMsg>(Channel::Transition)
        .unwrap();
    let weights = bus.weights_publisher().unwrap();
    let weights_in = bus.weights_subscriber().unwrap();
    let wake = bus.listener(Role::Actor).unwrap();
    let notify = bus.notifier(Role::Actor).unwrap();
    let blob = vec![0.5f32; 4096];
    let mut f = Frame::zeroed();
    let mut t = TransitionMsg::zeroed();
    let (mut got_frames, mut got_transitions, mut got_weights) = (0u32, 0u32, 0u32);
    // Allocations counted apart: [sends (loan + send), everything else].
    let mut allocs = [0u64; 2];
    let mut round = |i: u32, f: &mut Frame, t: &mut TransitionMsg, allocs: &mut [u64; 2]| {
        f.id.step = i;
        allocs[0] += counting::during(|| {
            frames.send_copy(*f).unwrap();
        });
        allocs[1] += counting::during(|| {
            notify.notify().unwrap();
            assert!(shm_schema::wait(&wake, Duration::from_secs(5)).unwrap());
            while let Some(s) = frames_in.receive().unwrap() {
                assert_eq!(s.id.step, i);
                got_frames += 1;
            }
        });
        t.id.step = i;
        allocs[0] += counting::during(|| {
            assert_eq!(transitions.send_copy(*t).unwrap(), 1);
        });
        allocs[1] += counting::during(|| {
            while let Some(s) = transitions_in.receive().unwrap() {
                assert_eq!(s.id.step, i);
                got_transitions += 1;
            }
        });
        if i.is_multiple_of(10) {
            allocs[0] += counting::during(|| {
                let mut s = weights.loan_slice_uninit(blob.len()).unwrap();
                *s.user_header_mut() = WeightsHeader {
                    version: u64::from(i),
                    len: blob.len() as u64,
                    ..WeightsHeader::default()
                };
                s.write_from_slice(&blob).send().unwrap();
            });
            allocs[1] += counting::during(|| {
                while let Some(w) = weights_in.receive().unwrap() {
                    assert_eq!(w.payload().len(), blob.len());
                    assert_eq!(w.user_header().version, u64::from(i));
                    got_weights += 1;
                }
            });
        }
    };
    let mut warm = [0u64; 2];
    for i in 0..50 {
        round(i, &mut f, &mut t, &mut warm);
    }
    for i in 50..550 {
        round(i, &mut f, &mut t, &mut allocs);
    }
    // 500 frames + 500 transitions + 50 blobs loaned: one each (iceoryx2's); waking,
    // waiting and receiving none.
    assert_eq!(allocs, [500 + 500 + 50, 0], "sends, the rest");
    assert_eq!((got_frames, got_transitions, got_weights), (550, 550, 55));
}
