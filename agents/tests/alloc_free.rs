//! The control path allocates nothing: a decision (every method's selection, every
//! precision) and a weight swap, counted by a global allocator. An allocation on the
//! actor's path costs a few hundred ns now and then, and a page fault when the heap grows.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use agents::nn::Precision;
use agents::{Agent, AgentConfig, Method, Mode};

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

/// Allocations this thread made while running `f`.
fn allocations(f: impl FnOnce()) -> u64 {
    let before = ALLOCS.with(|c| c.get());
    f();
    ALLOCS.with(|c| c.get()) - before
}

fn config(method: Method, precision: Precision) -> AgentConfig {
    AgentConfig {
        method,
        obs_dim: 29,
        explore_precision: precision,
        // Random gripper flips and their hold take the RNG's other branches too.
        gripper_epsilon: 0.3,
        gripper_explore_hold: 3,
        obs_shift: vec![0.1; 29],
        obs_scale: vec![2.0; 29],
        ..AgentConfig::default()
    }
}

fn observation(i: usize) -> Vec<f32> {
    (0..29)
        .map(|k| ((i * 31 + k * 7) % 17) as f32 * 0.1 - 0.8)
        .collect()
}

#[test]
fn decisions_allocate_nothing_for_every_method_and_precision() {
    let cases = [
        (Method::Gains, Precision::Int8),
        (Method::Gains, Precision::Bf16),
        (Method::Gains, Precision::F32),
        (Method::HilSerl, Precision::Int8),
        (Method::Ibrl, Precision::Int8),
        (Method::Awac, Precision::F32),
    ];
    for (method, precision) in cases {
        let agent = Agent::new(&config(method, precision)).unwrap();
        let mut policy = agent.policy().unwrap();
        let obs: Vec<Vec<f32>> = (0..64).map(observation).collect();
        let mut action = vec![0.0f32; 6];
        let mut grips = [0u32; 2];
        // Warm-up: the scratch buffers grow to their size on the first decisions.
        for o in &obs[..4] {
            policy.act_into(o, Mode::Explore, &mut action).unwrap();
            policy.act_into(o, Mode::Eval, &mut action).unwrap();
        }
        let n = allocations(|| {
            for (i, o) in obs.iter().enumerate() {
                if i % 16 == 0 {
                    policy.new_episode();
                }
                for mode in [Mode::Explore, Mode::Eval] {
                    let g = policy.act_into(o, mode, &mut action).unwrap();
                    grips[g.unwrap() as usize] += 1;
                    assert!(action.iter().all(|a| a.is_finite() && a.abs() <= 1.0));
                }
            }
        });
        assert_eq!(
            n, 0,
            "{method:?} / {precision:?}: {n} allocations in 128 decisions"
        );
        // The decisions did run (both gripper actions came up with epsilon 0.3).
        assert!(
            grips.iter().all(|&g| g > 0),
            "{method:?}: gripper picks {grips:?}"
        );
    }
}

#[test]
fn a_weight_swap_allocates_nothing() {
    for precision in [Precision::Int8, Precision::Bf16, Precision::F32] {
        let mut agent = Agent::new(&config(Method::Gains, precision)).unwrap();
        let mut policy = agent.policy().unwrap();
        let first = agent.weights().unwrap().to_flat();
        // Other weights of the same shapes: a fresh agent with another seed.
        agent = Agent::new(&AgentConfig {
            seed: 99,
            ..config(Method::Gains, precision)
        })
        .unwrap();
        let second = agent.weights().unwrap().to_flat();
        assert_ne!(first, second);
        let obs = observation(3);
        let mut action = vec![0.0f32; 6];
        policy.load_flat(&second).unwrap();
        policy.act_into(&obs, Mode::Explore, &mut action).unwrap();
        let mut outs = Vec::with_capacity(8);
        let n = allocations(|| {
            for blob in [&first, &second, &first, &second] {
                policy.load_flat(blob).unwrap();
                policy.act_into(&obs, Mode::Eval, &mut action).unwrap();
                let mut copy = [0.0f32; 6];
                copy.copy_from_slice(&action);
                outs.push(copy);
            }
        });
        assert_eq!(n, 0, "{precision:?}: {n} allocations in 4 swaps");
        // The swaps took effect: the two versions act differently, each the same each time.
        assert_ne!(outs[0], outs[1]);
        assert_eq!(outs[0], outs[2]);
        assert_eq!(outs[1], outs[3]);
    }
}

#[test]
fn the_counter_sees_an_allocation() {
    // The instrument itself: a Vec of one element is one allocation.
    let n = allocations(|| {
        std::hint::black_box(vec![1u8]);
    });
    assert_eq!(n, 1);
}
