//! Behaviour tests across the crate: gradients reach every parameter, targets, selection,
//! Double DQN, Polyak, checkpoints, and a small learning problem.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{Ablation, AgentConfig, Method, RlifVariant};
use crate::nn::normal_fill;
use crate::sac::{double_dqn_targets, truncated_targets};
use crate::{Agent, Batch, Error, Mode, flags};

fn small(method: Method) -> AgentConfig {
    AgentConfig {
        method,
        hidden: 32,
        batch_size: 16,
        online_capacity: 64,
        intervention_capacity: 64,
        ..Default::default()
    }
}

fn batch(cfg: &AgentConfig, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = cfg.batch_size;
    let mut bt = Batch {
        obs: vec![0.0; b * cfg.obs_dim],
        next_obs: vec![0.0; b * cfg.obs_dim],
        reward: vec![0.0; b],
        ..Default::default()
    };
    normal_fill(&mut rng, &mut bt.obs);
    normal_fill(&mut rng, &mut bt.next_obs);
    normal_fill(&mut rng, &mut bt.reward);
    bt.act = (0..b * cfg.act_dim)
        .map(|_| rng.random_range(-0.9..0.9))
        .collect();
    bt.gripper = (0..b).map(|i| (i % 2) as u32).collect();
    bt.done = (0..b).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect();
    let fl = [
        0,
        flags::INTERVENTION,
        flags::PRE_INTERVENTION,
        flags::DEMO,
        flags::PRE_INTERVENTION_WINDOW,
        flags::GRIPPER_CHANGED,
    ];
    bt.flags = (0..b).map(|i| fl[i % fl.len()]).collect();
    bt
}

/// Adds `delta` to the output-layer bias of `m` (every output shifts by `delta`).
fn shift_out_bias(m: &crate::nn::Mlp, delta: f32) {
    let mut th = m.theta().as_tensor().to_vec1::<f32>().unwrap();
    let (_, r, _) = m.dims().segments()[5].clone();
    th[r].iter_mut().for_each(|v| *v += delta);
    m.theta()
        .set(&Tensor::from_vec(th, m.dims().len(), &Device::Cpu).unwrap())
        .unwrap();
}

#[test]
fn every_parameter_of_every_network_of_every_method_gets_a_nonzero_gradient() {
    let mut cfgs: Vec<AgentConfig> = [
        Method::Gains,
        Method::HilSerl,
        Method::Rlif,
        Method::Awac,
        Method::Sirius,
        Method::Ibrl,
    ]
    .into_iter()
    .map(small)
    .collect();
    for abl in [
        Ablation {
            pessimistic_exploration: false,
            ..Default::default()
        },
        Ablation {
            distributional: false,
            ..Default::default()
        },
        Ablation {
            reward_scaled_huber: false,
            ..Default::default()
        },
    ] {
        cfgs.push(AgentConfig {
            ablation: abl,
            ..small(Method::Gains)
        });
    }
    for cfg in cfgs {
        let mut agent = Agent::new(&cfg).unwrap();
        let norms = agent.grad_norms(&batch(&cfg, 1)).unwrap();
        // Every trainable parameter is listed once (target networks are not trained).
        // 10 blocks per MLP: w0, w1, w2, b2 and the two LayerNorms' (bias, gamma, beta).
        let nets = 1
            + agent.nets.critics.len()
            + agent.nets.grip.is_some() as usize
            + agent.nets.bc.is_some() as usize;
        let trainable = nets * 10;
        let uses_alpha = !matches!(cfg.method, Method::Awac | Method::Sirius);
        assert_eq!(
            norms.len(),
            trainable + uses_alpha as usize,
            "{:?}",
            cfg.method
        );
        for (name, n) in &norms {
            assert!(
                *n > 0.0 && n.is_finite(),
                "{:?}: `{name}` got gradient norm {n}",
                cfg.method
            );
        }
        // And an update runs (no parameter is missing a gradient there either).
        agent.update(&batch(&cfg, 2)).unwrap();
    }
}

#[test]
fn truncation_keeps_exactly_the_lowest_atoms() {
    // One row of M*K = 6 atoms, keep 4 (d = 2): the two largest (9 and 7) are dropped.
    let z = [7.0, 1.0, 9.0, 0.0, 3.0, 2.0];
    let y = truncated_targets(&z, 6, 4, &[1.0], &[0.0], &[0.0], 0.0, 0.5);
    assert_eq!(y, vec![1.0, 1.5, 2.0, 2.5]);
    // Terminal: only the reward. Entropy: y_j = r + gamma (z_j - alpha log pi).
    assert_eq!(
        truncated_targets(&z, 6, 4, &[1.0], &[1.0], &[0.0], 0.0, 0.5),
        vec![1.0; 4]
    );
    let y = truncated_targets(&z, 6, 4, &[0.0], &[0.0], &[2.0], 0.5, 1.0);
    assert_eq!(y, vec![-1.0, 0.0, 1.0, 2.0]);
}

#[test]
fn critic_target_uses_the_target_networks() {
    let cfg = small(Method::Gains);
    let mut agent = Agent::new(&cfg).unwrap();
    let b = batch(&cfg, 3);
    let bt = agent.tensors(&b).unwrap();
    let rng0 = agent.rng.clone();
    let y0 = agent
        .critic_target(&bt)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // Shifting every target atom by +100 shifts y by gamma (1 - done) 100 ...
    for t in &agent.nets.critics_t {
        shift_out_bias(t, 100.0);
    }
    agent.rng = rng0.clone();
    let y1 = agent
        .critic_target(&bt)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let keep = cfg.kept_atoms();
    for (i, (a, b1)) in y0.iter().zip(&y1).enumerate() {
        let want = cfg.gamma * (1.0 - bt.done[i / keep]) * 100.0;
        assert!(
            (b1 - a - want).abs() < 1e-3,
            "row {}: {a} -> {b1}",
            i / keep
        );
    }
    // ... while changing the online critics changes nothing.
    for c in &agent.nets.critics {
        shift_out_bias(c, -55.0);
    }
    agent.rng = rng0;
    let y2 = agent
        .critic_target(&bt)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(y1, y2);
}

#[test]
fn intervention_ends_episode_stops_the_bootstrap_at_the_takeover_only() {
    // y's change when every target atom shifts by +100: gamma 100 where the target
    // bootstraps, 0 where it does not.
    let shift = |cfg: &AgentConfig| {
        let mut agent = Agent::new(cfg).unwrap();
        let bt = agent.tensors(&batch(cfg, 4)).unwrap();
        let rng0 = agent.rng.clone();
        let y = |agent: &mut Agent| {
            agent.rng = rng0.clone();
            let y = agent.critic_target(&bt).unwrap();
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let y0 = y(&mut agent);
        for t in &agent.nets.critics_t {
            shift_out_bias(t, 100.0);
        }
        let y1 = y(&mut agent);
        let keep = cfg.kept_atoms();
        let flags = bt.flags.clone();
        let done = batch(cfg, 4).done;
        (0..flags.len())
            .map(|r| (flags[r], done[r], y1[r * keep] - y0[r * keep]))
            .collect::<Vec<_>>()
    };
    let off = small(Method::Gains);
    let on = AgentConfig {
        intervention_ends_episode: true,
        ..off.clone()
    };
    let g = off.gamma * 100.0;
    let (mut cut, mut kept) = (0, 0);
    for ((f, d, a), (_, _, b)) in shift(&off).into_iter().zip(shift(&on)) {
        let bootstraps = d == 0.0;
        assert!(
            (a - if bootstraps { g } else { 0.0 }).abs() < 1e-3,
            "off: {a}"
        );
        let pre = f & flags::PRE_INTERVENTION != 0;
        let want = if bootstraps && !pre { g } else { 0.0 };
        assert!((b - want).abs() < 1e-3, "on, flags {f}: {b} (want {want})");
        cut += (bootstraps && pre) as usize;
        kept += (bootstraps && !pre) as usize;
    }
    assert!(cut > 0 && kept > 0, "the batch must hold both kinds of row");
}

#[test]
fn q_filter_bc_pulls_only_operator_rows_the_critics_prefer() {
    let base = small(Method::Gains);
    let loss = |w: f32, fl: u32| {
        let cfg = AgentConfig {
            q_filter_bc: w,
            ..base.clone()
        };
        let mut agent = Agent::new(&cfg).unwrap();
        let mut b = batch(&cfg, 5);
        b.flags.iter_mut().for_each(|f| *f = fl);
        let bt = agent.tensors(&b).unwrap();
        let (a_pi, lp) = agent.sample_actions(&bt.s).unwrap();
        let l = agent.actor_objective(&bt, &a_pi, &lp).unwrap();
        // The term by hand: rows whose stored action the critics rate above pi's sample.
        let q_pi = agent
            .q_actor(&bt.s, &a_pi)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let q_a = agent
            .q_actor(&bt.s, &bt.a)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let (ap, a) = (
            a_pi.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            bt.a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        let k = cfg.act_dim;
        let (mut term, mut rows) = (0.0f32, 0);
        for i in 0..bt.b {
            if q_a[i] > q_pi[i] {
                rows += 1;
                term += (0..k)
                    .map(|j| (ap[i * k + j] - a[i * k + j]).powi(2))
                    .sum::<f32>();
            }
        }
        (l.to_scalar::<f32>().unwrap(), term / bt.b as f32, rows)
    };
    let (plain, _, _) = loss(0.0, flags::INTERVENTION);
    let (rollout, _, _) = loss(2.0, 0);
    assert_eq!(plain, rollout, "no pull on the policy's own rows");
    let (pulled, term, rows) = loss(2.0, flags::INTERVENTION);
    assert!(rows > 0 && rows < base.batch_size, "{rows} rows preferred");
    assert!(
        (pulled - plain - 2.0 * term).abs() < 1e-4,
        "{pulled} - {plain} vs 2 x {term}"
    );
    let (demo, _, _) = loss(2.0, flags::DEMO);
    assert_eq!(demo, pulled, "demonstrations count as the operator's");
}

#[test]
fn double_dqn_uses_the_online_argmax_and_the_target_value() {
    // Online prefers action 1; target values action 1 at -3 (and action 0 at 10).
    let y = double_dqn_targets(
        &[1.0, 5.0, 2.0, 0.0],
        &[10.0, -3.0, 4.0, 8.0],
        2,
        &[1.0, 0.5],
        &[0.0, 1.0],
        0.9,
    );
    assert!((y[0] - (1.0 + 0.9 * -3.0)).abs() < 1e-6);
    assert_eq!(y[1], 0.5); // terminal
}

#[test]
fn gripper_change_penalty_reaches_only_the_discrete_critic() {
    let cfg = small(Method::Gains);
    let agent = Agent::new(&cfg).unwrap();
    let mut b = batch(&cfg, 4);
    b.flags = vec![flags::GRIPPER_CHANGED; cfg.batch_size];
    let bt = agent.tensors(&b).unwrap();
    for i in 0..cfg.batch_size {
        assert!((bt.r[i] - b.reward[i]).abs() < 1e-6);
        assert!((bt.r_grip[i] - (b.reward[i] - 0.05)).abs() < 1e-6);
    }
}

#[test]
fn polyak_moves_targets_by_tau_after_an_update() {
    let cfg = small(Method::Gains);
    let mut agent = Agent::new(&cfg).unwrap();
    let before: Vec<f32> = agent.nets.critics_t[0].vars()[0]
        .1
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    agent.update(&batch(&cfg, 5)).unwrap();
    let online: Vec<f32> = agent.nets.critics[0].vars()[0]
        .1
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let after: Vec<f32> = agent.nets.critics_t[0].vars()[0]
        .1
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let mut moved = false;
    for ((b, o), a) in before.iter().zip(&online).zip(&after) {
        let want = b + cfg.polyak_tau * (o - b);
        assert!((a - want).abs() < 1e-6);
        moved |= (a - b).abs() > 0.0;
    }
    assert!(moved);
}

/// Lower-tail score on hand-built atoms: the candidate with the best mean but a bad lower
/// tail loses to a safer one.
#[test]
fn pessimistic_score_prefers_the_better_lower_tail() {
    // K = 4, tau = (0.125, 0.375, 0.625, 0.875); tau_th 0.5 keeps the lowest 2.
    let cfg = AgentConfig {
        quantiles: 4,
        drop_per_critic: 1,
        ..small(Method::Gains)
    };
    assert_eq!(cfg.lower_tail_atoms(), 2);
    let risky = [-10.0f32, 20.0, 30.0, 40.0]; // mean 20, lower mean 5
    let safe = [6.0f32, 7.0, 8.0, 9.0]; // mean 7.5, lower mean 6.5
    let lower = |z: &[f32]| {
        let mut v = z.to_vec();
        v.sort_by(f32::total_cmp);
        v[..2].iter().sum::<f32>() / 2.0
    };
    assert!(lower(&safe) > lower(&risky));
    // The same rule through the Policy with real networks: its pick must equal the argmax of
    // scores computed independently from the candle critics.
    let mut agent = Agent::new(&cfg).unwrap();
    agent.update(&batch(&cfg, 6)).unwrap();
    let mut policy = agent.policy().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut obs = vec![0.0f32; cfg.obs_dim];
    normal_fill(&mut rng, &mut obs);
    let n = 8;
    let acts: Vec<f32> = (0..n * cfg.act_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let picked = policy.pick_among(&obs, &acts).unwrap();
    let s = Tensor::from_vec(obs.repeat(n), (n, cfg.obs_dim), &Device::Cpu).unwrap();
    let a = Tensor::from_vec(acts.clone(), (n, cfg.act_dim), &Device::Cpu).unwrap();
    let x = Tensor::cat(&[&s, &a], 1).unwrap();
    let mut scores = vec![f32::INFINITY; n];
    for c in &agent.nets.critics {
        let z = c.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (sc, row) in scores.iter_mut().zip(&z) {
            *sc = sc.min(lower(row));
        }
    }
    let want = (0..n)
        .max_by(|&i, &j| scores[i].total_cmp(&scores[j]))
        .unwrap();
    assert_eq!(picked, want, "scores {scores:?}");
}

/// `explore_score = "pooled"`: the policy's scores and the critic readout equal the mean of
/// the lowest atoms of the M*K pooled ones (tau over the pool), computed here from the candle
/// critics; the per-critic rule gives other scores on the same networks.
#[test]
fn pooled_pessimistic_score_sorts_all_critics_atoms_together() {
    let cfg = AgentConfig {
        explore_score: crate::ExploreScore::Pooled,
        explore_precision: crate::nn::Precision::F32,
        tau_th: 0.7,
        ..small(Method::Gains)
    };
    let mk = cfg.critics * cfg.atoms();
    let lower = cfg.pooled_lower_tail_atoms();
    assert_eq!(
        lower,
        (0..mk)
            .filter(|&j| (j as f32 + 0.5) / mk as f32 <= 0.7)
            .count()
    );
    let mut agent = Agent::new(&cfg).unwrap();
    agent.update(&batch(&cfg, 6)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut obs = vec![0.0f32; cfg.obs_dim];
    normal_fill(&mut rng, &mut obs);
    let n = 19; // past one 16-lane block
    let acts: Vec<f32> = (0..n * cfg.act_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let s = Tensor::from_vec(obs.repeat(n), (n, cfg.obs_dim), &Device::Cpu).unwrap();
    let a = Tensor::from_vec(acts.clone(), (n, cfg.act_dim), &Device::Cpu).unwrap();
    let x = Tensor::cat(&[&s, &a], 1).unwrap();
    let mut pools = vec![Vec::new(); n];
    for c in &agent.nets.critics {
        for (p, row) in pools
            .iter_mut()
            .zip(c.forward(&x).unwrap().to_vec2::<f32>().unwrap())
        {
            p.extend(row);
        }
    }
    let want: Vec<f32> = pools
        .iter()
        .map(|p| {
            let mut v = p.clone();
            v.sort_by(f32::total_cmp);
            v[..lower].iter().sum::<f32>() / lower as f32
        })
        .collect();
    let got = agent
        .policy()
        .unwrap()
        .score_among(&obs, &acts)
        .unwrap()
        .to_vec();
    for (g, w) in got.iter().zip(&want) {
        assert!(
            (g - w).abs() < 1e-3 * w.abs().max(1.0),
            "got {got:?} want {want:?}"
        );
    }
    let readout = agent.critic_readout(&obs, &acts[..cfg.act_dim]).unwrap();
    assert!((readout.lower_tail - want[0]).abs() < 1e-3 * want[0].abs().max(1.0));
    // The same networks scored per critic differ.
    let per = AgentConfig {
        explore_score: crate::ExploreScore::PerCritic,
        ..cfg.clone()
    };
    let mut per_policy = crate::Policy::new(&per, agent.weights().unwrap(), 0).unwrap();
    let per_scores = per_policy.score_among(&obs, &acts).unwrap();
    assert!(
        per_scores
            .iter()
            .zip(&want)
            .any(|(p, w)| (p - w).abs() > 1e-4)
    );
}

#[test]
fn the_critic_readout_is_the_actors_q_and_the_policys_score() {
    let cfg = AgentConfig {
        explore_precision: crate::nn::Precision::F32,
        ..small(Method::Gains)
    };
    let mut agent = Agent::new(&cfg).unwrap();
    // Normalisation on: the readout takes raw observations, as the policy does.
    let (o, a) = (cfg.obs_dim, cfg.act_dim);
    let shift: Vec<f32> = (0..o).map(|i| 0.1 * i as f32).collect();
    agent
        .set_obs_normalization(shift.clone(), vec![2.0; o])
        .unwrap();
    agent.update(&batch(&cfg, 3)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut obs = vec![0.0f32; o];
    normal_fill(&mut rng, &mut obs);
    let n = 6;
    let acts: Vec<f32> = (0..n * a).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut policy = agent.policy().unwrap();
    let scores = policy.score_among(&obs, &acts).unwrap().to_vec();
    let nobs: Vec<f32> = obs.iter().zip(&shift).map(|(x, m)| (x - m) * 2.0).collect();
    let s = Tensor::from_vec(nobs.repeat(n), (n, o), &Device::Cpu).unwrap();
    let at = Tensor::from_vec(acts.clone(), (n, a), &Device::Cpu).unwrap();
    let q = agent.q_min(&s, &at).unwrap().to_vec1::<f32>().unwrap();
    for (i, act) in acts.chunks_exact(a).enumerate() {
        let r = agent.critic_readout(&obs, act).unwrap();
        assert!((r.q - q[i]).abs() < 1e-4, "{i}: {} vs {}", r.q, q[i]);
        assert!(
            (r.lower_tail - scores[i]).abs() < 1e-4,
            "{i}: {r:?} vs {}",
            scores[i]
        );
        assert!(r.lower_tail <= r.q);
        // The target's truncated pool is never above the critics' average, which is never
        // below their minimum.
        assert!(r.target <= r.mean + 1e-5 && r.q <= r.mean + 1e-5, "{r:?}");
    }
    // The target pool against the truncation computed by hand from the critics' atoms.
    let x = Tensor::cat(
        &[&s.narrow(0, 0, 1).unwrap(), &at.narrow(0, 0, 1).unwrap()],
        1,
    )
    .unwrap();
    let mut pool: Vec<f32> = agent
        .nets
        .critics
        .iter()
        .flat_map(|c| {
            c.forward(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
        .collect();
    pool.sort_by(f32::total_cmp);
    let keep = cfg.kept_atoms();
    let want = pool[..keep].iter().sum::<f32>() / keep as f32;
    let r = agent.critic_readout(&obs, &acts[..a]).unwrap();
    assert!((r.target - want).abs() < 1e-4, "{} vs {want}", r.target);
    assert!(matches!(
        agent.critic_readout(&obs[1..], &acts[..a]),
        Err(Error::Input(_))
    ));
}

#[test]
fn a_policy_refuses_weights_that_do_not_fit_its_config() {
    use crate::Policy;
    let cfg = small(Method::Gains);
    let good = Agent::new(&cfg).unwrap().weights().unwrap();
    assert!(Policy::new(&cfg, good.clone(), 1).is_ok());
    let refused = |w: crate::PolicyWeights, c: &AgentConfig, what: &str| match Policy::new(c, w, 1)
    {
        Err(Error::Config(m)) => assert!(m.contains(what), "{what}: {m}"),
        other => panic!("{what}: {other:?}"),
    };
    // Critics of scalar atoms for a quantile config, and the other way round.
    let scalar = Agent::new(&small(Method::HilSerl))
        .unwrap()
        .weights()
        .unwrap();
    refused(scalar.clone(), &cfg, "a critic");
    let mut grip = good.clone();
    grip.grip = None;
    refused(grip, &cfg, "no discrete critic");
    let three = AgentConfig {
        gripper_actions: 3,
        ..cfg.clone()
    };
    refused(good.clone(), &three, "the discrete critic");
    let mut none = good.clone();
    none.critics.clear();
    refused(none, &cfg, "no critic");
    // IBRL needs its BC policy to propose the second action.
    let ibrl = small(Method::Ibrl);
    let mut w = Agent::new(&ibrl).unwrap().weights().unwrap();
    assert!(Policy::new(&ibrl, w.clone(), 1).is_ok());
    w.bc = None;
    refused(w, &ibrl, "BC");
    // The baselines' scalar critics fit their own config.
    assert!(Policy::new(&small(Method::HilSerl), scalar, 1).is_ok());
}

#[test]
fn decisions_have_the_right_shape_and_eval_is_deterministic() {
    for method in [Method::Gains, Method::HilSerl, Method::Ibrl, Method::Sirius] {
        let cfg = small(method);
        let mut agent = Agent::new(&cfg).unwrap();
        let obs = vec![0.3f32; cfg.obs_dim];
        let d = agent.act(&obs, Mode::Explore).unwrap();
        assert_eq!(d.action.len(), cfg.act_dim);
        assert!(d.action.iter().all(|a| a.abs() <= 1.0));
        assert!(d.gripper.unwrap() < 2);
        let e1 = agent.act(&obs, Mode::Eval).unwrap();
        let e2 = agent.act(&obs, Mode::Eval).unwrap();
        assert_eq!(e1, e2);
        assert!(matches!(
            agent.act(&[0.0; 3], Mode::Eval),
            Err(Error::Input(_))
        ));
        assert!(matches!(
            agent.act(&vec![f32::NAN; cfg.obs_dim], Mode::Eval),
            Err(Error::Input(_))
        ));
    }
}

#[test]
fn rlif_original_sees_only_the_intervention_signal() {
    let mut cfg = small(Method::Rlif);
    cfg.rlif.variant = RlifVariant::Original;
    let agent = Agent::new(&cfg).unwrap();
    let b = batch(&cfg, 7);
    let bt = agent.tensors(&b).unwrap();
    for (i, &f) in b.flags.iter().enumerate() {
        let want = if f & flags::PRE_INTERVENTION != 0 {
            -1.0
        } else {
            0.0
        };
        assert_eq!(bt.r[i], want);
    }
}

#[test]
fn checkpoint_resumes_exactly_and_refuses_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    let cfg = small(Method::Gains);
    let mut a = Agent::new(&cfg).unwrap();
    for s in 0..3 {
        a.update(&batch(&cfg, 10 + s)).unwrap();
    }
    a.count_env_steps(123);
    a.save(&path).unwrap();
    let mut b = Agent::new(&AgentConfig {
        seed: 99,
        ..cfg.clone()
    })
    .unwrap();
    b.load(&path).unwrap();
    assert_eq!(b.counters(), a.counters());
    assert_eq!(b.alpha(), a.alpha());
    // Same weights, moments, temperature and RNG: the next updates are identical.
    for s in 0..2 {
        let (sa, sb) = (
            a.update(&batch(&cfg, 20 + s)).unwrap(),
            b.update(&batch(&cfg, 20 + s)).unwrap(),
        );
        assert_eq!(sa, sb);
    }

    let bytes = std::fs::read(&path).unwrap();
    let refuse = |data: &[u8], cfg: &AgentConfig, what: &str| {
        let p = dir.path().join("bad.safetensors");
        std::fs::write(&p, data).unwrap();
        let mut c = Agent::new(cfg).unwrap();
        let before = c.nets.actor.snapshot().unwrap();
        let e = c.load(&p).unwrap_err();
        assert!(matches!(e, Error::Checkpoint { .. }), "{e}");
        assert!(
            e.to_string().contains(what),
            "`{e}` should mention `{what}`"
        );
        assert_eq!(
            c.nets.actor.snapshot().unwrap(),
            before,
            "a refused load changed the agent"
        );
    };
    let mut flipped = bytes.clone();
    let n = flipped.len();
    flipped[n - 10] ^= 0x40; // inside the last tensor's data
    refuse(&flipped, &cfg, "checksum");
    refuse(&bytes[..bytes.len() / 2], &cfg, "corrupted");
    refuse(&bytes, &small(Method::Rlif), "method");
    refuse(
        &bytes,
        &AgentConfig {
            hidden: 16,
            ..cfg.clone()
        },
        "shape",
    );
}

fn theta(m: &crate::nn::Mlp) -> Vec<f32> {
    m.theta().as_tensor().to_vec1::<f32>().unwrap()
}

/// The element-wise mean of parameter vectors.
fn mean_of(v: &[&Vec<f32>]) -> Vec<f32> {
    (0..v[0].len())
        .map(|i| v.iter().map(|t| t[i]).sum::<f32>() / v.len() as f32)
        .collect()
}

fn assert_close(a: &[f32], b: &[f32]) {
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "average off by {worst}");
}

/// `policy_average`: below `1 / policy_average` steps the averaged actor and gripper critic
/// are the plain mean of the weights after each step, and the deterministic policy
/// (`Mode::Eval`) acts with them while exploration keeps the latest weights.
#[test]
fn the_averaged_policy_is_the_mean_of_the_steps_and_what_evaluation_acts_with() {
    let cfg = AgentConfig {
        policy_average: 0.001,
        ..small(Method::Gains)
    };
    let mut agent = Agent::new(&cfg).unwrap();
    let (mut actors, mut grips) = (vec![], vec![]);
    for s in 0..3 {
        agent.update(&batch(&cfg, 40 + s)).unwrap();
        actors.push(theta(&agent.nets.actor));
        grips.push(theta(agent.nets.grip.as_ref().unwrap()));
    }
    let mean = |v: &[Vec<f32>]| mean_of(&v.iter().collect::<Vec<_>>());
    assert_close(
        &theta(agent.nets.actor_avg.as_ref().unwrap()),
        &mean(&actors),
    );
    assert_close(&theta(agent.nets.grip_avg.as_ref().unwrap()), &mean(&grips));
    // The three steps moved the actor, so the average is not the latest weights.
    assert_ne!(mean(&actors), actors[2]);
    let obs: Vec<f32> = (0..cfg.obs_dim).map(|i| 0.1 * i as f32 - 0.5).collect();
    let eval = agent.act(&obs, Mode::Eval).unwrap();
    let mut averaged = crate::Policy::new(&cfg, agent.eval_weights().unwrap(), 1).unwrap();
    let mut latest = agent.policy().unwrap();
    assert_eq!(averaged.act(&obs, Mode::Eval).unwrap(), eval);
    assert_ne!(latest.act(&obs, Mode::Eval).unwrap().action, eval.action);
    assert_eq!(
        agent.eval_weights().unwrap().critics,
        agent.weights().unwrap().critics
    );

    // Off (the agent's default): no averaged networks, evaluation acts with the latest.
    let off = small(Method::Gains);
    let mut plain = Agent::new(&off).unwrap();
    plain.update(&batch(&off, 40)).unwrap();
    assert!(plain.nets.actor_avg.is_none() && plain.nets.grip_avg.is_none());
    assert_eq!(plain.eval_weights().unwrap(), plain.weights().unwrap());
    // The copies draw nothing from the init RNG: same initial networks either way.
    assert_eq!(
        theta(&Agent::new(&off).unwrap().nets.critics[1]),
        theta(&Agent::new(&cfg).unwrap().nets.critics[1])
    );
}

/// The average steps with the actor only (`actor_every`: not on critic-only updates), the
/// gripper critic's on every update, and past `1 / policy_average` steps it is exponential.
#[test]
fn the_average_follows_the_actor_steps_and_turns_exponential() {
    // actor_every = 2: the actor steps on updates 2, 4, 6.
    let cfg = AgentConfig {
        policy_average: 0.001,
        actor_every: 2,
        ..small(Method::Gains)
    };
    let mut agent = Agent::new(&cfg).unwrap();
    let (mut actors, mut grips, mut avgs) = (vec![], vec![], vec![]);
    for s in 0..6 {
        agent.update(&batch(&cfg, 70 + s)).unwrap();
        actors.push(theta(&agent.nets.actor));
        grips.push(theta(agent.nets.grip.as_ref().unwrap()));
        avgs.push(theta(agent.nets.actor_avg.as_ref().unwrap()));
    }
    assert_eq!(actors[0], theta(&Agent::new(&cfg).unwrap().nets.actor));
    assert_eq!(avgs[2], avgs[1], "a critic-only update moved the average");
    assert_close(&avgs[5], &mean_of(&[&actors[1], &actors[3], &actors[5]]));
    assert_close(
        &theta(agent.nets.grip_avg.as_ref().unwrap()),
        &mean_of(&grips.iter().collect::<Vec<_>>()),
    );
    // policy_average = 0.6: rates 1, 0.6, 0.6 (1/2 and 1/3 are below it).
    let cfg = AgentConfig {
        policy_average: 0.6,
        ..small(Method::Gains)
    };
    let mut agent = Agent::new(&cfg).unwrap();
    let mut actors = vec![];
    for s in 0..3 {
        agent.update(&batch(&cfg, 80 + s)).unwrap();
        actors.push(theta(&agent.nets.actor));
    }
    let want: Vec<f32> = (0..actors[0].len())
        .map(|i| {
            let a1 = actors[0][i];
            let a2 = a1 + 0.6 * (actors[1][i] - a1);
            a2 + 0.6 * (actors[2][i] - a2)
        })
        .collect();
    assert_close(&theta(agent.nets.actor_avg.as_ref().unwrap()), &want);
}

/// The average survives a checkpoint; a checkpoint without one (written with the average
/// off) loads with it at the latest weights; evaluating with the average off ignores it.
#[test]
fn the_averaged_policy_survives_a_checkpoint_and_starts_at_the_latest_without_one() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = AgentConfig {
        policy_average: 0.001,
        ..small(Method::Gains)
    };
    let mut a = Agent::new(&cfg).unwrap();
    for s in 0..3 {
        a.update(&batch(&cfg, 50 + s)).unwrap();
    }
    let with = dir.path().join("with.safetensors");
    a.save(&with).unwrap();
    let mut b = Agent::new(&AgentConfig {
        seed: 7,
        ..cfg.clone()
    })
    .unwrap();
    b.load(&with).unwrap();
    assert_eq!(b.eval_weights().unwrap(), a.eval_weights().unwrap());
    assert_ne!(b.eval_weights().unwrap().actor, b.weights().unwrap().actor);

    let off = AgentConfig {
        policy_average: 0.0,
        ..cfg.clone()
    };
    let mut latest = Agent::new(&off).unwrap();
    latest.load(&with).unwrap();
    assert_eq!(latest.eval_weights().unwrap(), a.weights().unwrap());

    let mut old = Agent::new(&off).unwrap();
    for s in 0..3 {
        old.update(&batch(&off, 60 + s)).unwrap();
    }
    let without = dir.path().join("without.safetensors");
    old.save(&without).unwrap();
    let mut c = Agent::new(&cfg).unwrap();
    c.load(&without).unwrap();
    assert_eq!(c.eval_weights().unwrap(), old.weights().unwrap());
}

/// A one-step problem (done = 1): reward 1 - |a - a*|^2 summed, a* fixed. GAINS's critic and
/// actor must move the deterministic action towards a*.
#[test]
fn gains_learns_a_one_step_problem() {
    let cfg = AgentConfig {
        obs_dim: 2,
        act_dim: 2,
        gripper_actions: 0,
        hidden: 32,
        batch_size: 64,
        learning_rate: 3e-3,
        init_temperature: 0.01,
        ..small(Method::Gains)
    };
    let target = [0.5f32, -0.4];
    let mut agent = Agent::new(&cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let obs = [0.1f32, -0.2];
    let dist = |a: &[f32]| ((a[0] - target[0]).powi(2) + (a[1] - target[1]).powi(2)).sqrt();
    let start = dist(&agent.act(&obs, Mode::Eval).unwrap().action);
    for _ in 0..300 {
        let mut b = Batch::default();
        for _ in 0..cfg.batch_size {
            let a = [
                rng.random_range(-1.0..1.0f32),
                rng.random_range(-1.0..1.0f32),
            ];
            let r = 1.0 - (a[0] - target[0]).powi(2) - (a[1] - target[1]).powi(2);
            b.push(&crate::Transition {
                obs: &obs,
                action: &a,
                gripper: 0,
                reward: r,
                done: true,
                next_obs: &obs,
                flags: 0,
            });
        }
        agent.update(&b).unwrap();
    }
    let end = dist(&agent.act(&obs, Mode::Eval).unwrap().action);
    assert!(end < 0.15 && end < start, "distance to a* {start} -> {end}");
}

#[test]
fn policy_weights_round_trip_through_a_flat_slice() {
    let cfg = small(Method::Ibrl);
    let mut agent = Agent::new(&cfg).unwrap();
    agent.update(&batch(&cfg, 30)).unwrap();
    let w = agent.weights().unwrap();
    let flat = w.to_flat();
    let back = crate::PolicyWeights::from_flat(&cfg, &flat).unwrap();
    assert_eq!(back, w);
    assert_eq!(back.version, 1);
    assert!(crate::PolicyWeights::from_flat(&cfg, &flat[..flat.len() - 1]).is_err());
    // Shorter than its own header: refused by both readers, not read out of bounds.
    let e = crate::PolicyWeights::from_flat(&cfg, &flat[..3]).unwrap_err();
    assert!(e.to_string().contains("too short"), "{e}");
    assert!(crate::PolicyWeights::from_flat(&small(Method::Gains), &flat).is_err());
    // A policy rebuilt from the slice acts exactly like the agent's own.
    let obs = vec![0.1f32; cfg.obs_dim];
    let mut p = crate::Policy::new(&cfg, back, 1).unwrap();
    assert_eq!(
        p.act(&obs, Mode::Eval).unwrap(),
        agent.act(&obs, Mode::Eval).unwrap()
    );
}

#[test]
fn ibrl_evaluates_with_the_better_of_its_rl_and_bc_actions() {
    let cfg = AgentConfig {
        explore_precision: crate::nn::Precision::F32,
        policy_average: 0.0,
        ..small(Method::Ibrl)
    };
    let mut agent = Agent::new(&cfg).unwrap();
    agent.update(&batch(&cfg, 31)).unwrap();
    let mut p = crate::Policy::new(&cfg, agent.weights().unwrap(), 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (o, a) = (cfg.obs_dim, cfg.act_dim);
    let mut picks = [0, 0];
    for _ in 0..32 {
        let mut obs = vec![0.0f32; o];
        normal_fill(&mut rng, &mut obs);
        let s = Tensor::from_slice(&obs, (1, o), &Device::Cpu).unwrap();
        let tanh_of = |t: Tensor| t.narrow(1, 0, a).unwrap().tanh().unwrap();
        let rl = tanh_of(agent.nets.actor.forward(&s).unwrap());
        let bc = tanh_of(agent.nets.bc.as_ref().unwrap().forward(&s).unwrap());
        let q = |x: &Tensor| agent.q_min(&s, x).unwrap().to_vec1::<f32>().unwrap()[0];
        let (q_rl, q_bc) = (q(&rl), q(&bc));
        let got = p.act(&obs, Mode::Eval).unwrap().action;
        let want = if q_bc > q_rl { &bc } else { &rl };
        let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        if (q_bc - q_rl).abs() > 1e-3 {
            let worst = got
                .iter()
                .zip(&want)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(
                worst < 1e-4,
                "Q rl {q_rl} bc {q_bc}: got {got:?}, want {want:?}"
            );
            picks[(q_bc > q_rl) as usize] += 1;
        }
    }
    assert!(
        picks[0] > 0 && picks[1] > 0,
        "both actions must be picked somewhere: {picks:?}"
    );
}

/// Pessimistic exploration on a hand-built critic: one atom set per sign of the action,
/// `risky` (higher mean, bad lower tail) for a > 0 and `safe` for a < 0. With tau_th = 0.5
/// the policy must pick the safe candidate; with tau_th = 1 (plain mean) the risky one.
#[test]
fn pessimistic_selection_on_a_hand_built_critic() {
    use crate::nn::{MlpDims, MlpWeights};
    let risky = [-10.0f64, 20.0, 30.0, 40.0]; // mean 20, lower-half mean 5
    let safe = [6.0f64, 7.0, 8.0, 9.0]; // mean 7.5, lower-half mean 6.5
    // Hidden layer of 2 with h0 = [a, -a]: LayerNorm gives +-a/sqrt(a^2 + eps), SiLU of that,
    // and the second layer (identity weights) repeats it. So a1 = u for a > 0, v for a < 0.
    let a = 0.9f64;
    let xh = a / (a * a + crate::ops::LN_EPS as f64).sqrt();
    let silu = |y: f64| y / (1.0 + (-y).exp());
    let xh2 = {
        let (p, q) = (silu(xh), silu(-xh));
        let m = (p + q) / 2.0;
        let sd = (((p - m).powi(2) + (q - m).powi(2)) / 2.0 + crate::ops::LN_EPS as f64).sqrt();
        ((p - m) / sd, (q - m) / sd)
    };
    let (u0, u1) = (silu(xh2.0), silu(xh2.1)); // a1 for a > 0; swapped for a < 0
    // Solve [u0 u1; u1 u0] [r0; r1] = [risky; safe] for the output rows r0, r1.
    let det = u0 * u0 - u1 * u1;
    let r0: Vec<f64> = (0..4)
        .map(|k| (u0 * risky[k] - u1 * safe[k]) / det)
        .collect();
    let r1: Vec<f64> = (0..4)
        .map(|k| (u0 * safe[k] - u1 * risky[k]) / det)
        .collect();
    let dims = MlpDims {
        inp: 2,
        hidden: 2,
        out: 4,
    };
    let ln = [0.0f32, 0.0, 1.0, 1.0, 0.0, 0.0];
    let mut theta = vec![0.0f32, 0.0, 1.0, -1.0]; // w0: obs ignored, action -> [a, -a]
    theta.extend(ln);
    theta.extend([1.0f32, 0.0, 0.0, 1.0]); // w1 = identity
    theta.extend(ln);
    theta.extend(r0.iter().map(|&v| v as f32));
    theta.extend(r1.iter().map(|&v| v as f32));
    theta.extend([0.0f32; 4]); // b2
    let critic = MlpWeights::from_theta(dims, theta).unwrap();
    let actor = MlpWeights::from_theta(
        MlpDims {
            inp: 1,
            hidden: 2,
            out: 2,
        },
        vec![
            0.0;
            MlpDims {
                inp: 1,
                hidden: 2,
                out: 2
            }
            .len()
        ],
    )
    .unwrap();
    let cfg = AgentConfig {
        obs_dim: 1,
        act_dim: 1,
        gripper_actions: 0,
        hidden: 2,
        critics: 1,
        quantiles: 4,
        drop_per_critic: 1,
        ..small(Method::Gains)
    };
    let w = crate::PolicyWeights {
        version: 0,
        actor,
        critics: vec![critic.clone()],
        grip: None,
        bc: None,
    };
    // Check the construction: the critic really outputs the intended atoms.
    let mut z = vec![0.0f32; 4];
    critic.forward(
        &[0.0, a as f32],
        1,
        &mut crate::nn::Scratch::default(),
        &mut z,
    );
    for (got, want) in z.iter().zip(&risky) {
        assert!((*got as f64 - want).abs() < 1e-3, "{z:?}");
    }
    let cands = [a as f32, -a as f32];
    let mut p = crate::Policy::new(&cfg, w.clone(), 0).unwrap();
    assert_eq!(
        p.pick_among(&[0.0], &cands).unwrap(),
        1,
        "tau_th 0.5 must pick the safe action"
    );
    let mean_cfg = AgentConfig { tau_th: 1.0, ..cfg };
    let mut p = crate::Policy::new(&mean_cfg, w, 0).unwrap();
    assert_eq!(
        p.pick_among(&[0.0], &cands).unwrap(),
        0,
        "the plain mean prefers the risky one"
    );
}

/// Before its first update GAINS explores by one sample of pi (its critics are untrained);
/// after it, by the best of N candidates. Compared decision by decision with the
/// `pessimistic_exploration = false` policy on the same weights and seed: the first decision
/// of a fresh policy draws the same first sample in both.
#[test]
fn untrained_gains_samples_pi_until_its_first_update() {
    let cfg = small(Method::Gains);
    let single = AgentConfig {
        ablation: Ablation {
            pessimistic_exploration: false,
            ..cfg.ablation
        },
        ..cfg.clone()
    };
    let mut agent = Agent::new(&cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut obs = vec![0.0f32; cfg.obs_dim];
    normal_fill(&mut rng, &mut obs);
    let first = |c: &AgentConfig, w: &crate::PolicyWeights, seed: u64| {
        let mut p = crate::Policy::new(c, w.clone(), seed).unwrap();
        p.act(&obs, Mode::Explore).unwrap().action
    };
    let w0 = agent.weights().unwrap();
    assert_eq!(w0.version, 0);
    for seed in 0..8 {
        assert_eq!(
            first(&cfg, &w0, seed),
            first(&single, &w0, seed),
            "seed {seed}"
        );
    }
    // The benchmarks' switch: the best of N from the first decision.
    let from_start = AgentConfig {
        pessimistic_untrained: true,
        ..cfg.clone()
    };
    let differ = (0..8)
        .filter(|&seed| first(&from_start, &w0, seed) != first(&single, &w0, seed))
        .count();
    assert!(differ >= 4, "candidate 0 in {} of 8", 8 - differ);
    agent.update(&batch(&cfg, 6)).unwrap();
    let w1 = agent.weights().unwrap();
    assert_eq!(w1.version, 1);
    // With 16 candidates the first one wins by chance 1 in 16 times per seed.
    let differ = (0..8)
        .filter(|&seed| first(&cfg, &w1, seed) != first(&single, &w1, seed))
        .count();
    assert!(
        differ >= 4,
        "the trained critics chose candidate 0 in {} of 8",
        8 - differ
    );
}

#[test]
fn agent_and_policy_can_move_to_another_thread() {
    fn is_send<T: Send>() {}
    is_send::<Agent>();
    is_send::<crate::Policy>();
    is_send::<crate::Learner>();
}

/// End to end through `Learner` (buffers, 50/50 sampling, updates, pessimistic exploration):
/// a 1-D reach task with only a sparse success reward (+10 when x > 0.8, at most 12 steps,
/// x += 0.25 a). Random actions rarely succeed; GAINS must learn to push right.
#[test]
fn gains_learns_a_sparse_reward_reach_through_the_learner() {
    let cfg = AgentConfig {
        obs_dim: 1,
        act_dim: 1,
        gripper_actions: 0,
        hidden: 32,
        batch_size: 64,
        learning_rate: 1e-3,
        online_capacity: 10_000,
        intervention_capacity: 10,
        ..small(Method::Gains)
    };
    let dir = tempfile::tempdir().unwrap();
    let mut l = crate::Learner::open(dir.path(), &cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let run = |l: &mut crate::Learner, rng: &mut ChaCha8Rng, mode: Mode, learn: bool| -> bool {
        let mut x = rng.random_range(-0.1..0.1f32);
        for t in 0..12 {
            let a = l.agent.act(&[x], mode).unwrap().action[0];
            let x2 = (x + 0.25 * a).clamp(-1.0, 1.0);
            let success = x2 > 0.8;
            if learn {
                let tr = crate::Transition {
                    obs: &[x],
                    action: &[a],
                    gripper: 0,
                    reward: if success { 10.0 } else { 0.0 },
                    done: success || t == 11,
                    next_obs: &[x2],
                    flags: if success { flags::SUCCESS } else { 0 },
                };
                l.observe(&tr).unwrap();
                l.train_step().unwrap();
            }
            x = x2;
            if success {
                return true;
            }
        }
        false
    };
    let before = (0..20)
        .filter(|_| run(&mut l, &mut rng, Mode::Eval, false))
        .count();
    for _ in 0..150 {
        run(&mut l, &mut rng, Mode::Explore, true);
    }
    let after = (0..20)
        .filter(|_| run(&mut l, &mut rng, Mode::Eval, false))
        .count();
    assert!(
        after >= 18 && after > before,
        "eval successes {before}/20 -> {after}/20"
    );
}

#[test]
fn discrete_action_explores_epsilon_greedily_and_evaluates_greedily() {
    let grips = |eps: f32, mode: Mode| {
        let cfg = AgentConfig {
            gripper_epsilon: eps,
            ..small(Method::Gains)
        };
        let agent = Agent::new(&cfg).unwrap();
        let mut p = crate::Policy::new(&cfg, agent.weights().unwrap(), 3).unwrap();
        let obs = vec![0.1f32; cfg.obs_dim];
        (0..200)
            .map(|_| p.act(&obs, mode).unwrap().gripper.unwrap())
            .collect::<Vec<u32>>()
    };
    let distinct = |v: &[u32]| v.iter().collect::<std::collections::BTreeSet<_>>().len();
    // The same observation: a greedy head always answers the same.
    assert_eq!(distinct(&grips(0.0, Mode::Explore)), 1);
    assert_eq!(distinct(&grips(1.0, Mode::Eval)), 1);
    assert_eq!(distinct(&grips(1.0, Mode::Explore)), 2);
}

/// The two-thread update (batch halves, summed gradients) is the serial update up to float
/// summation order: losses, every network (targets included), Adam state and temperature.
#[test]
fn split_update_matches_the_serial_update() {
    let odd = |method| AgentConfig {
        batch_size: 37, // odd: unequal halves
        ..small(method)
    };
    let both_options = AgentConfig {
        q_filter_bc: 1.0,
        intervention_ends_episode: true,
        ..odd(Method::Gains)
    };
    let cfgs = [
        odd(Method::Gains),
        odd(Method::HilSerl),
        odd(Method::Rlif),
        both_options,
    ];
    for cfg in cfgs {
        let method = cfg.method;
        let mut serial = Agent::new(&cfg).unwrap();
        serial.force_serial = true;
        let mut split = Agent::new(&cfg).unwrap();
        for step in 0..3 {
            let b = batch(&cfg, 40 + step);
            let s0 = serial.update(&b).unwrap();
            let bt = split.tensors(&b).unwrap();
            let s1 = split.update_split(&bt).unwrap();
            let close = |x: f32, y: f32| (x - y).abs() <= 1e-5 * (1.0 + x.abs().max(y.abs()));
            for (what, x, y) in [
                ("critic loss", s0.critic_loss, s1.critic_loss),
                ("gripper loss", s0.gripper_loss, s1.gripper_loss),
                ("actor loss", s0.actor_loss, s1.actor_loss),
                ("alpha", s0.alpha, s1.alpha),
                ("log pi", s0.log_pi, s1.log_pi),
                ("target mean", s0.target_mean, s1.target_mean),
            ] {
                assert!(close(x, y), "{method:?} step {step} {what}: {x} vs {y}");
            }
            let nets = |a: &Agent| {
                let n = &a.nets;
                let mut v: Vec<&crate::nn::Mlp> = vec![&n.actor];
                v.extend(n.critics.iter().chain(&n.critics_t));
                v.extend(n.grip.iter().chain(n.grip_t.iter()));
                v.into_iter()
                    .map(|m| (m.name().to_string(), m.snapshot().unwrap().theta))
                    .collect::<Vec<_>>()
            };
            for ((name, p), (_, q)) in nets(&serial).iter().zip(&nets(&split)) {
                let worst = p
                    .iter()
                    .zip(q)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max);
                // Adam's first steps move each weight by ~lr whatever the gradient's size,
                // so a rounding-level gradient difference may show up at ~lr scale.
                assert!(worst < 1e-5, "{method:?} step {step} {name}: {worst}");
            }
            let m0 = &serial.opt_critic.moments[0].m;
            let m1 = &split.opt_critic.moments[0].m;
            assert!(m0.iter().zip(m1).all(|(x, y)| close(*x, *y)));
            assert_eq!(serial.opt_actor.t, split.opt_actor.t);
        }
    }
}

/// `gains bench learner --dump-dir` writes what agents/peer_check/compare.py reads.
#[test]
fn one_update_dump_for_the_peer_check_is_complete() {
    let dir = tempfile::tempdir().unwrap();
    crate::bench::dump_one_update(dir.path()).unwrap();
    let before = std::fs::read(dir.path().join("before.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&before).unwrap();
    for name in [
        "actor.theta",
        "critic0.theta",
        "critic1_target.theta",
        "grip_target.theta",
        "obs",
        "eps_next",
        "eps",
        "log_alpha",
    ] {
        assert!(st.tensor(name).is_ok(), "before.safetensors lacks {name}");
    }
    for f in ["after_serial.safetensors", "after_split.safetensors"] {
        assert!(dir.path().join(f).exists(), "{f}");
    }
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("stats.json")).unwrap())
            .unwrap();
    let (a, b) = (
        &stats["serial"]["critic_loss"],
        &stats["split"]["critic_loss"],
    );
    assert!(
        (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-5,
        "{a} vs {b}"
    );
}

#[test]
fn random_discrete_action_is_held_for_gripper_explore_hold_steps() {
    let cfg = AgentConfig {
        gripper_epsilon: 1.0,
        gripper_explore_hold: 4,
        ..small(Method::Gains)
    };
    let agent = Agent::new(&cfg).unwrap();
    let mut p = crate::Policy::new(&cfg, agent.weights().unwrap(), 5).unwrap();
    let obs = vec![0.1f32; cfg.obs_dim];
    let g: Vec<u32> = (0..400)
        .map(|_| p.act(&obs, Mode::Explore).unwrap().gripper.unwrap())
        .collect();
    // Every draw covers four steps: each block of four is constant, and blocks differ.
    assert!(g.chunks(4).all(|c| c.iter().all(|&x| x == c[0])), "{g:?}");
    let blocks: std::collections::BTreeSet<u32> = g.chunks(4).map(|c| c[0]).collect();
    assert_eq!(blocks.len(), 2);
    // New weights keep the hold going.
    let mut p = crate::Policy::new(&cfg, agent.weights().unwrap(), 5).unwrap();
    let first = p.act(&obs, Mode::Explore).unwrap().gripper;
    p.set_weights(agent.weights().unwrap()).unwrap();
    assert_eq!(p.act(&obs, Mode::Explore).unwrap().gripper, first);
}

#[test]
fn load_flat_swaps_weights_in_place_like_a_new_policy() {
    let cfg = small(Method::Gains);
    let a = Agent::new(&cfg).unwrap();
    let b = Agent::new(&AgentConfig {
        seed: cfg.seed + 1,
        ..cfg.clone()
    })
    .unwrap();
    let obs = vec![0.3f32; cfg.obs_dim];
    let mut p = crate::Policy::new(&cfg, a.weights().unwrap(), 1).unwrap();
    let before = p.act(&obs, Mode::Eval).unwrap();
    let wb = b.weights().unwrap();
    p.load_flat(&wb.to_flat()).unwrap();
    let fresh = crate::Policy::new(&cfg, wb, 1)
        .unwrap()
        .act(&obs, Mode::Eval);
    let after = p.act(&obs, Mode::Eval).unwrap();
    assert_eq!(after, fresh.unwrap());
    assert_ne!(after, before);
    // A blob of other shapes is refused and changes nothing.
    let err = p.load_flat(&a.weights().unwrap().to_flat()[..100]);
    assert!(err.is_err());
    assert!(p.load_flat(&[0.0; 4]).is_err());
    assert_eq!(p.act(&obs, Mode::Eval).unwrap(), after);
}

#[test]
fn gripper_margin_keeps_the_previous_discrete_action_until_another_is_clearly_better() {
    let base = small(Method::Gains);
    let agent = Agent::new(&base).unwrap();
    // Two observations on which the (random) gripper critic prefers different actions.
    let mut p = crate::Policy::new(&base, agent.weights().unwrap(), 5).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut pick = |want: u32, p: &mut crate::Policy| loop {
        let o: Vec<f32> = (0..base.obs_dim)
            .map(|_| rng.random_range(-3.0..3.0))
            .collect();
        if p.act(&o, Mode::Eval).unwrap().gripper == Some(want) {
            return o;
        }
    };
    let (o0, o1) = (pick(0, &mut p), pick(1, &mut p));
    let run = |margin: f32| {
        let cfg = AgentConfig {
            gripper_margin: margin,
            ..base.clone()
        };
        let mut p = crate::Policy::new(&cfg, agent.weights().unwrap(), 5).unwrap();
        let mut g: Vec<u32> = (0..6)
            .map(|i| {
                let o = if i % 2 == 0 { &o0 } else { &o1 };
                p.act(o, Mode::Eval).unwrap().gripper.unwrap()
            })
            .collect();
        // A new episode forgets the previous decision.
        p.new_episode();
        g.push(p.act(&o1, Mode::Eval).unwrap().gripper.unwrap());
        g
    };
    assert_eq!(run(0.0), vec![0, 1, 0, 1, 0, 1, 1]);
    assert_eq!(run(1e9), vec![0, 0, 0, 0, 0, 0, 1]);
}

/// int8 exploration (the decision's default where the CPU has AVX-512 VNNI) and bf16 stay
/// within their rounding of the f32 scores, and are really used there (the scores differ in
/// some bits), and the legacy `bf16_explore` key still selects bf16 or f32.
#[test]
fn reduced_precision_scores_track_the_f32_scores() {
    use crate::nn::Precision;
    let mut cfg = AgentConfig::default();
    assert_eq!(cfg.explore_precision(), Precision::Int8);
    let agent = Agent::new(&cfg).unwrap();
    let w = agent.weights().unwrap();
    cfg.explore_precision = Precision::F32;
    let mut f32p = crate::Policy::new(&cfg, w.clone(), 1).unwrap();
    for (p, on_this_cpu) in [
        (Precision::Bf16, crate::smallmm::has_bf16()),
        (
            Precision::Int8,
            crate::smalli8::has_vnni() || crate::smallmm::has_bf16(),
        ),
    ] {
        cfg.explore_precision = p;
        let mut low = crate::Policy::new(&cfg, w.clone(), 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (o, a) = (cfg.obs_dim, cfg.act_dim);
        let mut differs = false;
        for _ in 0..20 {
            let obs: Vec<f32> = (0..o).map(|_| rng.random_range(-2.0..2.0)).collect();
            let acts: Vec<f32> = (0..16 * a).map(|_| rng.random_range(-1.0..1.0)).collect();
            let want = f32p.score_among(&obs, &acts).unwrap().to_vec();
            let got = low.score_among(&obs, &acts).unwrap();
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 0.02 * scale + 1e-4,
                    "{p:?}: {g} vs {w} (scale {scale})"
                );
                differs |= g != w;
            }
        }
        assert_eq!(differs, on_this_cpu, "{p:?} used iff the CPU has it");
    }
    for (legacy, want) in [(true, Precision::Bf16), (false, Precision::F32)] {
        let c = AgentConfig::from_toml_str(&format!("bf16_explore = {legacy}")).unwrap();
        assert_eq!(c.explore_precision(), want);
    }
}

/// The candidates' shared observation enters the first layer once: the same result as the
/// full product (bit for bit with the AVX-512 kernel, which keeps the summation order).
#[test]
fn a_shared_input_prefix_gives_the_full_forward() {
    let cfg = AgentConfig::default();
    let w = Agent::new(&cfg).unwrap().weights().unwrap();
    let critic = &w.critics[0];
    let (o, a) = (cfg.obs_dim, cfg.act_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let obs: Vec<f32> = (0..o).map(|_| rng.random_range(-2.0..2.0)).collect();
    let rows = 7;
    let mut x = Vec::new();
    for _ in 0..rows {
        x.extend_from_slice(&obs);
        x.extend((0..a).map(|_| rng.random_range(-1.0f32..1.0)));
    }
    let k = critic.dims.out;
    let (mut full, mut shared) = (vec![0.0; rows * k], vec![0.0; rows * k]);
    let mut s = crate::nn::Scratch::default();
    critic.forward(&x, rows, &mut s, &mut full);
    critic.forward_with(
        &x,
        rows,
        &mut s,
        &mut shared,
        &crate::nn::HiddenCopy::F32,
        o,
    );
    for (p, q) in full.iter().zip(&shared) {
        assert!((p - q).abs() <= 1e-5 * (1.0 + p.abs()), "{p} vs {q}");
    }
    if std::arch::is_x86_feature_detected!("avx512f") {
        assert_eq!(full, shared);
    }
}

/// `actor_every = 3`: updates 1 and 2 train the critics alone (actor, its Adam step count
/// and the temperature untouched), update 3 trains all; serial and split paths alike.
#[test]
fn actor_every_trains_the_actor_on_every_kth_update_only() {
    for serial in [true, false] {
        let cfg = AgentConfig {
            actor_every: 3,
            ..small(Method::Gains)
        };
        let mut a = Agent::new(&cfg).unwrap();
        a.force_serial = serial;
        let theta = |m: &crate::nn::Mlp| m.snapshot().unwrap().theta;
        for step in 0..6u64 {
            let (actor0, critic0, alpha0) =
                (theta(&a.nets.actor), theta(&a.nets.critics[0]), a.alpha());
            let t0 = a.opt_actor.t;
            a.update(&batch(&cfg, 90 + step)).unwrap();
            let trains_actor = (step + 1) % 3 == 0;
            assert_ne!(
                theta(&a.nets.critics[0]),
                critic0,
                "serial {serial} step {step}: critic"
            );
            assert_eq!(
                theta(&a.nets.actor) != actor0,
                trains_actor,
                "serial {serial} step {step}: actor"
            );
            assert_eq!(
                a.opt_actor.t != t0,
                trains_actor,
                "serial {serial} step {step}: Adam t"
            );
            assert_eq!(
                a.alpha() != alpha0,
                trains_actor,
                "serial {serial} step {step}: alpha"
            );
        }
        assert_eq!(a.counters().updates, 6);
    }
    let bad = AgentConfig {
        actor_every: 0,
        ..small(Method::Gains)
    };
    assert!(
        bad.validate()
            .unwrap_err()
            .to_string()
            .contains("actor_every")
    );
}

#[test]
fn the_intervention_penalty_ablation_drops_the_penalty_and_nothing_else() {
    let on = Agent::new(&small(Method::Gains)).unwrap();
    let off = Agent::new(&AgentConfig {
        ablation: Ablation {
            intervention_penalty: false,
            ..Default::default()
        },
        ..small(Method::Gains)
    })
    .unwrap();
    assert_eq!(on.reward(0.0, flags::PRE_INTERVENTION), -1.0);
    assert_eq!(off.reward(0.0, flags::PRE_INTERVENTION), 0.0);
    for a in [&on, &off] {
        assert_eq!(a.reward(0.0, flags::SAFETY_VIOLATION), -1.0);
        assert_eq!(a.reward(10.0, flags::SUCCESS), 10.0);
        assert_eq!(
            a.reward(0.0, flags::SAFETY_VIOLATION | flags::PRE_INTERVENTION),
            if std::ptr::eq(a, &on) { -2.0 } else { -1.0 }
        );
    }
}

#[test]
fn the_actor_min_switch_gives_the_actor_the_critics_mean_instead_of_their_minimum() {
    let cfg = small(Method::Gains);
    let off_cfg = AgentConfig {
        ablation: Ablation {
            actor_min: false,
            ..Default::default()
        },
        ..cfg.clone()
    };
    // Same seed: the same critics; a few updates so the two critics differ in value.
    let (mut on, mut off) = (Agent::new(&cfg).unwrap(), Agent::new(&off_cfg).unwrap());
    let b = batch(&cfg, 3);
    on.update(&b).unwrap();
    off.update(&b).unwrap();
    let n = cfg.batch_size;
    let s = Tensor::from_vec(b.obs.clone(), (n, cfg.obs_dim), &Device::Cpu).unwrap();
    let a = Tensor::from_vec(b.act.clone(), (n, cfg.act_dim), &Device::Cpu).unwrap();
    let (q_on, q_off) = (
        on.q_actor(&s, &a).unwrap().to_vec1::<f32>().unwrap(),
        off.q_actor(&s, &a).unwrap().to_vec1::<f32>().unwrap(),
    );
    // The critics differ, so the minimum lies below the mean.
    assert!(q_on.iter().zip(&q_off).all(|(x, y)| x <= y));
    assert!(q_on.iter().zip(&q_off).any(|(x, y)| y - x > 1e-3));
    for agent in [&on, &off] {
        let q = agent.q_actor(&s, &a).unwrap().to_vec1::<f32>().unwrap();
        let z = crate::sac::critic_atoms(&agent.nets.critics, &s, &a)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let k = cfg.quantiles;
        for (row, &qa) in z.iter().zip(&q) {
            let means: Vec<f32> = row
                .chunks(k)
                .map(|c| c.iter().sum::<f32>() / k as f32)
                .collect();
            let want = if agent.config().ablation.actor_min {
                means.iter().cloned().fold(f32::INFINITY, f32::min)
            } else {
                means.iter().sum::<f32>() / means.len() as f32
            };
            assert!((qa - want).abs() < 1e-4, "{qa} vs {want}");
        }
    }
}
