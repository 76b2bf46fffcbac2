//! What the critics' atoms converge to on a one-step Bernoulli bandit: every transition is
//! terminal with reward 10 (the success reward R) with probability p, else 0, so the true Q
//! of every action is 10 p. Trains GAINS's critics with the paper's reward-scaled Huber
//! (kappa = R = 10) and with kappa = 1, then prints, per p, the actor's Q (min over critics
//! of the atoms' mean, Eq. Q_min), the mean of the truncated target pool (MK - d atoms,
//! Eq. tqc_Q) and one critic's sorted atoms. With kappa = R every TD error lies in the
//! Huber loss's quadratic part, so the atoms are expectiles, not quantiles.
//!
//! `cargo run --release -p agents --example bandit_atoms [-- --updates N] [--json]`

use agents::buffer::Batch;
use agents::nn::Scratch;
use agents::{Agent, AgentConfig};
use rand::{Rng, SeedableRng};

fn main() {
    // SAFETY: first thing in main, before any thread starts.
    unsafe { agents::prepare_process() };
    let args: Vec<String> = std::env::args().collect();
    let json = args.iter().any(|a| a == "--json");
    let updates: usize = args
        .iter()
        .position(|a| a == "--updates")
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("--updates N"))
        .unwrap_or(3000);
    let (obs_dim, act_dim) = (18, 3);
    let obs = vec![0.3f32; obs_dim];
    let mut rows = Vec::new();
    for kappa_r in [true, false] {
        for p in [0.05f32, 0.2, 0.5, 0.8] {
            let mut cfg = AgentConfig {
                obs_dim,
                act_dim,
                ..AgentConfig::default()
            };
            cfg.ablation.reward_scaled_huber = kappa_r;
            let mut agent = Agent::new(&cfg).expect("agent");
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let mut b = Batch::default();
            for _ in 0..updates {
                b.clear();
                for _ in 0..cfg.batch_size {
                    b.obs.extend_from_slice(&obs);
                    b.next_obs.extend_from_slice(&obs);
                    b.act
                        .extend((0..act_dim).map(|_| rng.random_range(-1.0f32..1.0)));
                    b.reward
                        .push(if rng.random::<f32>() < p { 10.0 } else { 0.0 });
                    b.done.push(1.0);
                    b.gripper.push(0);
                    b.flags.push(0);
                }
                agent.update(&b).expect("update");
            }
            // Averaged over 50 random actions (all have the same true Q).
            let (mut q_min, mut pool_mean, n) = (0.0f32, 0.0f32, 50);
            let mut x = obs.clone();
            for i in 0..n {
                let act: Vec<f32> = (0..act_dim)
                    .map(|_| rng.random_range(-1.0f32..1.0))
                    .collect();
                let r = agent.critic_readout(&obs, &act).expect("readout");
                q_min += r.q / n as f32;
                pool_mean += r.target / n as f32;
                if i == 0 {
                    x.extend(act);
                }
            }
            // The first critic's atoms at the first action, sorted.
            let mut shown = vec![0.0f32; cfg.atoms()];
            agent.weights().expect("weights").critics[0].forward(
                &x,
                1,
                &mut Scratch::default(),
                &mut shown,
            );
            shown.sort_by(f32::total_cmp);
            let kappa = if kappa_r { 10 } else { 1 };
            println!(
                "kappa {kappa:>2}  p {p:.2}  true Q {:.2}  actor's Q {q_min:.2}  truncated pool {pool_mean:.2}  atoms {:?}",
                10.0 * p,
                shown
                    .iter()
                    .map(|a| (a * 10.0).round() / 10.0)
                    .collect::<Vec<_>>()
            );
            rows.push(format!(
                "{{\"kappa\":{kappa},\"p\":{p},\"true_q\":{},\"actor_q\":{q_min},\"truncated_pool_mean\":{pool_mean}}}",
                10.0 * p
            ));
        }
    }
    if json {
        println!("{{\"updates\":{updates},\"rows\":[{}]}}", rows.join(","));
    }
}
