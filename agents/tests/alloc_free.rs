//! The control path allocates nothing: a decision (every method's selection, every
//! precision) and a weight swap, counted by a global allocator. An allocation on the
//! actor's path costs a few hundred ns now and then, and a page fault when the heap grows.

use agents::nn::Precision;
use agents::{Agent, AgentConfig, Method, Mode, Policy, PolicyWeights};

#[path = "../../shm-schema/tests/common/counting.rs"]
mod counting;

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
        // Untrained weights (version 0): GAINS would sample pi alone; score the candidates.
        pessimistic_untrained: true,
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
    counting::check();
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
        let n = counting::during(|| {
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
fn a_weight_swap_allocates_nothing_and_explores_as_a_fresh_policy() {
    counting::check();
    let cases = [
        (Method::Gains, Precision::Int8),
        (Method::Gains, Precision::Bf16),
        (Method::Gains, Precision::F32),
        // IBRL's blob carries a fourth network (the BC policy).
        (Method::Ibrl, Precision::Int8),
    ];
    for (method, precision) in cases {
        let cfg = config(method, precision);
        let agent = Agent::new(&cfg).unwrap();
        let mut policy = Policy::new(&cfg, agent.weights().unwrap(), 7).unwrap();
        let first = agent.weights().unwrap().to_flat();
        // Other weights of the same shapes: a fresh agent with another seed.
        let other = Agent::new(&AgentConfig {
            seed: 99,
            ..cfg.clone()
        })
        .unwrap();
        let second = other.weights().unwrap().to_flat();
        assert_ne!(first, second);
        let obs = observation(3);
        let mut action = vec![0.0f32; 6];
        // Eval decisions draw nothing from the RNG: the exploring one below is the first.
        policy.load_flat(&second).unwrap();
        policy.act_into(&obs, Mode::Eval, &mut action).unwrap();
        let mut outs = Vec::with_capacity(8);
        let n = counting::during(|| {
            for blob in [&first, &second, &first, &second] {
                policy.load_flat(blob).unwrap();
                policy.act_into(&obs, Mode::Eval, &mut action).unwrap();
                let mut copy = [0.0f32; 6];
                copy.copy_from_slice(&action);
                outs.push(copy);
            }
        });
        assert_eq!(
            n, 0,
            "{method:?} / {precision:?}: {n} allocations in 4 swaps"
        );
        // The swaps took effect: the two versions act differently, each the same each time.
        assert_ne!(outs[0], outs[1]);
        assert_eq!(outs[0], outs[2]);
        assert_eq!(outs[1], outs[3]);
        // Exploring after the swaps (reduced-precision copies repacked in place) decides as
        // a policy built from those weights.
        let mut fresh =
            Policy::new(&cfg, PolicyWeights::from_flat(&cfg, &second).unwrap(), 7).unwrap();
        for i in 0..8 {
            let o = observation(10 + i);
            let mut want = vec![0.0f32; 6];
            let g_want = fresh.act_into(&o, Mode::Explore, &mut want).unwrap();
            let g = policy.act_into(&o, Mode::Explore, &mut action).unwrap();
            assert_eq!((g, &action), (g_want, &want), "{method:?} / {precision:?}");
        }
    }
}

#[test]
fn the_learner_writes_its_blob_in_place_without_allocating() {
    counting::check();
    // Every shape of blob: GAINS (gripper critic), IBRL (a BC network too), AWAC.
    for method in [Method::Gains, Method::Ibrl, Method::Awac] {
        let cfg = config(method, Precision::Int8);
        let agent = Agent::new(&cfg).unwrap();
        let want = agent.weights().unwrap().to_flat();
        assert_eq!(agent.flat_len(), want.len());
        // Poisoned, so a word left unwritten shows (NaN never equals).
        let mut out = vec![std::mem::MaybeUninit::new(f32::NAN); want.len()];
        let n = counting::during(|| agent.write_flat(&mut out).unwrap());
        assert_eq!(n, 0, "{method:?}: {n} allocations writing the blob");
        // SAFETY: every element was initialised above (and overwritten by write_flat).
        let got: Vec<u32> = out
            .iter()
            .map(|w| unsafe { w.assume_init() }.to_bits())
            .collect();
        let want: Vec<u32> = want.iter().map(|w| w.to_bits()).collect();
        assert!(
            got == want,
            "{method:?}: the in-place blob differs from to_flat"
        );
        // A slice of the wrong size is refused, not half written.
        let mut short = vec![std::mem::MaybeUninit::new(0.0f32); want.len() - 1];
        assert!(agent.write_flat(&mut short).is_err());
    }
}
