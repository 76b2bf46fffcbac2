//! How far plain imitation of a task's built-in expert goes: behaviour cloning (IBRL's BC
//! policy, MSE on `tanh` outputs) on `EPISODES` successful expert episodes, then the BC
//! policy alone in `TRIALS` autonomous trials (the discrete component, where a task has one,
//! taken from the expert). With `ROUNDS` > 0, DAgger after it: each round the BC policy
//! drives 20 episodes, every state it visits is labelled with the expert's action and added
//! to the data, and training goes on for a quarter of `UPDATES`. A ceiling check for the
//! intervention data the HIL methods learn from: if cloning the expert itself fails even
//! with its labels on the learner's own states, the methods' failures there are about the
//! expert, not about RL.
//!
//! `cargo run --release -p supervisor --example bc_probe -- TASK EPISODES UPDATES TRIALS [ROUNDS]`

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
    let arg = |i: usize, d: u64| args.get(i).map_or(Ok(d), |s| s.parse::<u64>());
    let (episodes, updates, trials, rounds) =
        (arg(2, 50)?, arg(3, 20_000)?, arg(4, 20)?, arg(5, 0)?);

    // As `gains train` sizes it (supervisor's `agent_config_for`), BC being all that is used.
    let spec = task.spec();
    let cfg = AgentConfig {
        method: Method::Ibrl,
        obs_dim: spec.obs_dim(),
        act_dim: spec.action.driven(Spread::Standard),
        gripper_actions: if spec.action.discrete.is_some() { 2 } else { 0 },
        ..AgentConfig::default()
    };
    let env = |seed| {
        Env::new(EnvConfig {
            reward: RewardMode::Sparse,
            ..EnvConfig::new(task, seed)
        })
    };
    let (mut train_env, mut eval_env) = (env(7)?, env(1_000_003)?);
    let mut data = Batch::default();
    let mut kept = 0;
    for _ in 0..episodes {
        let mut ep = Batch::default();
        if rollout(&mut train_env, None, &cfg, &mut ep)?.success {
            kept += 1;
            append(&mut data, &ep);
        }
    }
    println!(
        "{kept} of {episodes} expert episodes kept, {} transitions",
        data.len()
    );

    let mut agent = Agent::new(&cfg)?;
    let (shift, scale) = agents::demos::obs_normalisation(&data);
    agent.set_obs_normalization(shift, scale)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    fit(&mut agent, &data, updates, &mut rng)?;
    let ok = evaluate(&mut eval_env, &agent, trials, true)?;
    println!(
        "{}: BC on {kept} expert episodes, {updates} updates: {ok} of {trials} trials succeed",
        task.name()
    );
    for round in 1..=rounds {
        let mut ep = Batch::default();
        for _ in 0..20 {
            rollout(&mut train_env, Some(&agent), &cfg, &mut ep)?;
        }
        append(&mut data, &ep);
        fit(&mut agent, &data, updates / 4, &mut rng)?;
        let ok = evaluate(&mut eval_env, &agent, trials, false)?;
        println!(
            "{}: DAgger round {round}, {} labelled transitions: {ok} of {trials} trials succeed",
            task.name(),
            data.len()
        );
    }
    Ok(())
}

struct Ending {
    success: bool,
    how: String,
    steps: u32,
    best: f32,
}

/// One episode driven by the BC policy of `agent` (the expert's discrete component), or by
/// the expert where `agent` is `None`; every state goes into `out` with the expert's action
/// there as its label.
fn rollout(
    env: &mut Env,
    agent: Option<&Agent>,
    cfg: &AgentConfig,
    out: &mut Batch,
) -> anyhow::Result<Ending> {
    let a = cfg.act_dim;
    let w = agent.map(|g| g.weights()).transpose()?;
    let mut scratch = Scratch::default();
    let (mut norm, mut pi) = (Vec::new(), vec![0.0f32; a]);
    let mut act = vec![0.0f32; env.spec().action.dim()];
    let mut label = act.clone();
    let mut obs = env.reset().to_vec();
    let mut best = f32::MIN;
    loop {
        env.expert_action(&mut label);
        act.copy_from_slice(&label);
        if let (Some(g), Some(w)) = (agent, &w) {
            g.config().normalize_obs(&obs, &mut norm);
            let bc = w.bc.as_ref().expect("IBRL has a BC policy");
            bc.forward(&norm, 1, &mut scratch, &mut pi);
            for (d, s) in act.iter_mut().zip(&pi) {
                *d = s.tanh();
            }
        }
        let r = env.step(&act)?;
        best = best.max(r.dense_reward);
        let next = env.obs().to_vec();
        out.push(&Transition {
            obs: &obs,
            action: &label[..a],
            gripper: 0,
            reward: r.reward,
            done: r.terminated,
            next_obs: &next,
            flags: flags::DEMO,
        });
        obs = next;
        if r.terminated || r.truncated {
            let how = match (r.success, r.violation) {
                (true, _) => "success".to_string(),
                (_, Some(v)) => v.name().to_string(),
                _ => "timeout".to_string(),
            };
            return Ok(Ending {
                success: r.success,
                how,
                steps: r.step,
                best,
            });
        }
    }
}

fn append(data: &mut Batch, more: &Batch) {
    for i in 0..more.len() {
        data.push(&more.row(i));
    }
}

fn fit(agent: &mut Agent, data: &Batch, updates: u64, rng: &mut ChaCha8Rng) -> anyhow::Result<()> {
    let mut batch = Batch::default();
    for u in 0..updates {
        batch.clear();
        for _ in 0..agent.config().batch_size {
            batch.push(&data.row(rng.random_range(0..data.len())));
        }
        let loss = agent.bc_update(&batch)?;
        if u % 5000 == 0 || u + 1 == updates {
            println!("update {u:6}: BC loss {loss:.4}");
        }
    }
    Ok(())
}

/// Successes of the BC policy alone in `trials` episodes (printing each with `verbose`).
fn evaluate(env: &mut Env, agent: &Agent, trials: u64, verbose: bool) -> anyhow::Result<u64> {
    let mut ok = 0;
    let mut sink = Batch::default();
    for t in 0..trials {
        let e = rollout(env, Some(agent), agent.config(), &mut sink)?;
        sink.clear();
        ok += u64::from(e.success);
        if verbose {
            let o = env.obs();
            println!(
                "trial {t:3}: {:3} steps, {}, best progress {:.3}, obs[..3] {:.3?}",
                e.steps,
                e.how,
                e.best,
                &o[..3]
            );
        }
    }
    Ok(ok)
}
