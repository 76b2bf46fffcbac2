//! How far plain imitation of a task's built-in expert goes: behaviour cloning (IBRL's BC
//! policy, MSE on `tanh` outputs) on `EPISODES` successful expert episodes, then the BC
//! policy alone in `TRIALS` autonomous trials (the discrete component, where a task has one,
//! taken from the expert). A ceiling check for the intervention data the
//! HIL methods learn from: if cloning the expert itself fails, the methods' failures there
//! are about the data, not about RL.
//!
//! `cargo run --release -p supervisor --example bc_probe -- TASK EPISODES UPDATES TRIALS`

use agents::nn::Scratch;
use agents::{Agent, AgentConfig, Batch, Method, Transition, flags};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use simhost::{Env, EnvConfig, RewardMode, Spread, TaskId};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let task: TaskId = args
        .get(1)
        .map_or("arrange-boxes", |s| s)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let episodes: u64 = args.get(2).map_or(Ok(50), |s| s.parse())?;
    let updates: u64 = args.get(3).map_or(Ok(20_000), |s| s.parse())?;
    let trials: u64 = args.get(4).map_or(Ok(20), |s| s.parse())?;

    // As `gains train` sizes it (supervisor's `agent_config_for`), BC being all that is used.
    let spec = task.spec();
    let cfg = AgentConfig {
        method: Method::Ibrl,
        obs_dim: spec.obs_dim(),
        act_dim: spec.action.driven(Spread::Standard),
        gripper_actions: if spec.action.discrete.is_some() { 2 } else { 0 },
        ..AgentConfig::default()
    };
    let a = cfg.act_dim;
    let mut env = Env::new(EnvConfig {
        reward: RewardMode::Sparse,
        ..EnvConfig::new(task, 7)
    })?;
    let mut demos = Batch::default();
    let mut act = vec![0.0f32; env.spec().action.dim()];
    let mut kept = 0;
    for _ in 0..episodes {
        let mut ep = Batch::default();
        let mut obs = env.reset().to_vec();
        loop {
            env.expert_action(&mut act);
            let out = env.step(&act)?;
            let next = env.obs().to_vec();
            ep.push(&Transition {
                obs: &obs,
                action: &act[..a],
                gripper: 0,
                reward: out.reward,
                done: out.terminated,
                next_obs: &next,
                flags: flags::DEMO,
            });
            obs = next;
            if out.terminated || out.truncated {
                if out.success {
                    kept += 1;
                    for i in 0..ep.len() {
                        demos.push(&ep.row(i));
                    }
                }
                break;
            }
        }
    }
    println!(
        "{kept} of {episodes} expert episodes kept, {} transitions",
        demos.len()
    );

    let mut agent = Agent::new(&cfg)?;
    let (shift, scale) = agents::demos::obs_normalisation(&demos);
    agent.set_obs_normalization(shift, scale)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut batch = Batch::default();
    for u in 0..updates {
        batch.clear();
        for _ in 0..cfg.batch_size {
            batch.push(&demos.row(rng.random_range(0..demos.len())));
        }
        let loss = agent.bc_update(&batch)?;
        if u % 2000 == 0 || u + 1 == updates {
            println!("update {u:6}: BC loss {loss:.4}");
        }
    }

    let w = agent.weights()?;
    let bc = w.bc.as_ref().expect("IBRL has a BC policy");
    let mut scratch = Scratch::default();
    let (mut ok, mut norm, mut out) = (0, Vec::new(), vec![0.0f32; a]);
    let mut eval = Env::new(EnvConfig {
        reward: RewardMode::Sparse,
        ..EnvConfig::new(task, 1_000_003)
    })?;
    for t in 0..trials {
        let mut best = f32::MIN;
        eval.reset();
        loop {
            agent.config().normalize_obs(eval.obs(), &mut norm);
            bc.forward(&norm, 1, &mut scratch, &mut out);
            // The discrete component (gripper, the rope's z) is the expert's: this checks
            // the continuous imitation alone.
            eval.expert_action(&mut act);
            for (d, s) in act.iter_mut().zip(&out) {
                *d = s.tanh();
            }
            let r = eval.step(&act)?;
            best = best.max(r.dense_reward);
            if r.terminated || r.truncated {
                ok += u32::from(r.success);
                let how = match (r.success, r.violation) {
                    (true, _) => "success".to_string(),
                    (_, Some(v)) => v.name().to_string(),
                    _ => "timeout".to_string(),
                };
                let o = eval.obs();
                println!(
                    "trial {t:3}: {:3} steps, {how}, best progress {best:.3}, obs[..3] {:.3?}",
                    r.step,
                    &o[..3]
                );
                break;
            }
        }
    }
    println!(
        "{}: BC on {kept} expert episodes, {updates} updates: {ok} of {trials} trials succeed",
        task.name()
    );
    Ok(())
}
