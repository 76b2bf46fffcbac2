//! The shared-memory data path once the ports exist: a frame published, its wake-up,
//! received; a transition sent (lossless channel); a weights blob loaned, written, sent and
//! read on the other side. Waking, waiting and receiving allocate nothing; iceoryx2 0.10
//! itself allocates one small `Rc` per loaned sample (`SampleMutUninit::new` ->
//! `ChunkMutSharedState::new`, `chunk_mut_shared_state.rs:102`), so a send costs exactly one
//! heap allocation and nothing of ours adds to it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Duration;

use shm_schema::{Bus, Channel, Frame, Ipc, Role, TransitionMsg, WeightsHeader};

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
fn waking_and_receiving_allocate_nothing_a_send_only_iceoryx2s_one() {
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
    let mut round = |i: u32, f: &mut Frame, t: &mut TransitionMsg| {
        f.id.step = i;
        frames.send_copy(*f).unwrap();
        notify.notify().unwrap();
        assert!(shm_schema::wait(&wake, Duration::from_secs(5)).unwrap());
        while let Some(s) = frames_in.receive().unwrap() {
            assert_eq!(s.id.step, i);
            got_frames += 1;
        }
        t.id.step = i;
        assert_eq!(transitions.send_copy(*t).unwrap(), 1);
        while let Some(s) = transitions_in.receive().unwrap() {
            assert_eq!(s.id.step, i);
            got_transitions += 1;
        }
        if i.is_multiple_of(10) {
            let mut s = weights.loan_slice_uninit(blob.len()).unwrap();
            *s.user_header_mut() = WeightsHeader {
                version: u64::from(i),
                len: blob.len() as u64,
                ..WeightsHeader::default()
            };
            s.write_from_slice(&blob).send().unwrap();
            while let Some(w) = weights_in.receive().unwrap() {
                assert_eq!(w.payload().len(), blob.len());
                assert_eq!(w.user_header().version, u64::from(i));
                got_weights += 1;
            }
        }
    };
    for i in 0..50 {
        round(i, &mut f, &mut t);
    }
    let before = ALLOCS.with(|c| c.get());
    for i in 50..550 {
        round(i, &mut f, &mut t);
    }
    let n = ALLOCS.with(|c| c.get()) - before;
    // 500 frames + 500 transitions + 50 blobs loaned: one each (iceoryx2's), none else.
    assert_eq!(n, 500 + 500 + 50, "{n} allocations in 500 rounds");
    assert_eq!((got_frames, got_transitions, got_weights), (550, 550, 55));
}
