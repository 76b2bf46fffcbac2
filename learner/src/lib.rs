//! The learner role: receives transitions into the memory-mapped online / intervention
//! buffers (`agents::Learner`), updates with the configured update-to-data ratio, publishes
//! weights (latest value, so a restarted actor gets the newest at once), writes checkpoints
//! and `metrics.csv`. Restarted, it maps its buffers back and resumes from the newest
//! checkpoint.

use std::io::Write;
use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use agents::{Learner, Transition};
use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use shm_schema::process::{HeartbeatSender, RoleCtx};
use shm_schema::{Channel, LearnerCounters, Role, TransitionMsg, now_ns};

/// Updates done between two drains of the transition queue.
const UPDATES_PER_DRAIN: u64 = 4;

/// Set (to "1") by the supervisor when the run has made progress a learner must resume
/// from (a checkpoint was on disk, or a learner of this run wrote one).
pub const EXPECT_CHECKPOINT_ENV: &str = "GAINS_EXPECT_CHECKPOINT";

/// The largest `updates` value `metrics.csv` already records (its first column).
fn recorded_updates(path: &std::path::Path) -> Option<u64> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.trim().parse::<u64>().ok())
        .max()
}

/// A learner never starts over from random weights in a run that has made progress: with
/// the checkpoint gone, while `metrics.csv` records updates or the supervisor says a
/// checkpoint was written, it stops with a [`shm_schema::process::Fatal`] error.
fn refuse_to_start_over(ctx: &RoleCtx) -> Result<()> {
    let ck = ctx.run_dir.join("checkpoints").join("latest.safetensors");
    if ck.exists() {
        return Ok(());
    }
    let recorded = recorded_updates(&ctx.run_dir.join("metrics.csv")).filter(|&u| u > 0);
    let expected = std::env::var_os(EXPECT_CHECKPOINT_ENV).is_some_and(|v| v == "1");
    let why = match (recorded, expected) {
        (Some(u), _) => format!("metrics.csv records {u} updates"),
        (None, true) => "a learner of this run wrote checkpoints".to_string(),
        (None, false) => return Ok(()),
    };
    Err(shm_schema::process::Fatal(format!(
        "{} is missing, but the run has made progress ({why}): the learner does not start \
         over from random weights. Restore the checkpoint, or start a new run (gains train \
         --overwrite moves this one aside)",
        ck.display()
    ))
    .into())
}

/// Words of [`write_weights_blob`]'s blob.
pub fn weights_blob_len(learner: &Learner) -> usize {
    2 * learner.agent.config().obs_dim + learner.agent.flat_len()
}

/// The weights blob, written into `out` (the loaned shared-memory sample) with no copy in
/// between: the observation normalisation (`obs_dim` shifts, then `obs_dim` scales;
/// identity before it is fitted), then `PolicyWeights::to_flat`.
pub fn write_weights_blob(learner: &Learner, out: &mut [MaybeUninit<f32>]) -> Result<()> {
    let cfg = learner.agent.config();
    let n = cfg.obs_dim;
    anyhow::ensure!(
        out.len() == weights_blob_len(learner),
        "weights blob: room for {} words, {} needed",
        out.len(),
        weights_blob_len(learner)
    );
    let (norm, flat) = out.split_at_mut(2 * n);
    let (shift, scale) = norm.split_at_mut(n);
    let fitted = !cfg.obs_scale.is_empty();
    for (i, (m, s)) in shift.iter_mut().zip(scale.iter_mut()).enumerate() {
        m.write(if fitted { cfg.obs_shift[i] } else { 0.0 });
        s.write(if fitted { cfg.obs_scale[i] } else { 1.0 });
    }
    learner.agent.write_flat(flat)?;
    Ok(())
}

/// [`write_weights_blob`] into a new vector: the in-process chain's weights channel.
pub fn weights_blob(learner: &Learner) -> Result<Vec<f32>> {
    let mut v = vec![MaybeUninit::<f32>::uninit(); weights_blob_len(learner)];
    write_weights_blob(learner, &mut v)?;
    // SAFETY: write_weights_blob returned Ok, so it wrote every element (the normalisation,
    // then `Agent::write_flat`, which fills its whole slice or fails).
    Ok(v.into_iter().map(|x| unsafe { x.assume_init() }).collect())
}

/// Writes the fitted normalisation into `[agent]` of the run's config.toml (atomically), so
/// restarted processes and `gains eval` use it too.
fn persist_normalisation(ctx: &RoleCtx, learner: &Learner) -> Result<()> {
    let path = ctx.run_dir.join("config.toml");
    let mut cfg = shm_schema::config::RunConfig::load(&path)?;
    let a = learner.agent.config();
    let list = |v: &[f32]| {
        toml::Value::Array(
            v.iter()
                .map(|&x| toml::Value::Float(f64::from(x)))
                .collect(),
        )
    };
    cfg.agent.insert("obs_shift".into(), list(&a.obs_shift));
    cfg.agent.insert("obs_scale".into(), list(&a.obs_scale));
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, cfg.to_toml())?;
    std::fs::rename(&tmp, &path)?;
    Ok(())
}

/// Stores one received transition in the buffers (the role's loop and the in-process
/// chain).
pub fn store(learner: &mut Learner, t: &TransitionMsg) -> Result<()> {
    let od = t.obs_dim as usize;
    learner.observe(&Transition {
        obs: &t.obs[..od],
        action: &t.action[..t.act_dim as usize],
        gripper: t.gripper,
        reward: t.reward,
        done: t.done != 0,
        next_obs: &t.next_obs[..od],
        flags: t.flags,
    })?;
    Ok(())
}

/// Updates need one batch stored, whatever `learner.warmup` says (the actor paces on the same
/// number, so a smaller warm-up must not make it wait for updates that cannot come).
pub fn effective_warmup(warmup: u64, batch_size: usize) -> u64 {
    warmup.max(batch_size as u64).max(1)
}

pub fn run<S: Service>(ctx: &RoleCtx) -> Result<()> {
    let cfg = actor::agent_config(ctx)?;
    let lc = &ctx.cfg.learner;
    let warmup = effective_warmup(lc.warmup, cfg.batch_size);
    refuse_to_start_over(ctx)?;
    let mut learner = match Learner::open(&ctx.run_dir, &cfg) {
        Ok(l) => l,
        // A checkpoint that is refused now is refused after any restart too.
        Err(e @ agents::Error::Checkpoint { .. }) => {
            return Err(shm_schema::process::Fatal(format!("opening the learner: {e}")).into());
        }
        Err(e) => return Err(e).context("opening the learner"),
    };
    let resumed = learner.agent.counters();
    tracing::info!(
        updates = resumed.updates,
        env_steps = resumed.env_steps,
        online = learner.buffers.online.len(),
        "learner ready"
    );
    let bus = ctx.bus::<S>()?;
    let inbox = bus.subscriber::<TransitionMsg>(Channel::Transition)?;
    let weights = bus.weights_publisher()?;
    let wake = bus.listener(Role::Learner)?;
    let actor_wake = bus.notifier(Role::Actor)?;
    let mut hb = HeartbeatSender::new(&bus, Role::Learner, ctx.cfg.run.run_id)?;
    let metrics_path = ctx.run_dir.join("metrics.csv");
    let new_file = !metrics_path.exists();
    // Rows past the checkpoint a restarted learner resumes from are not written twice:
    // update numbers in metrics.csv only go up.
    let mut logged = recorded_updates(&metrics_path).unwrap_or(0);
    let mut metrics = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .with_context(|| format!("opening {}", metrics_path.display()))?,
    );
    if new_file {
        writeln!(
            metrics,
            "updates,env_steps,critic_loss,gripper_loss,actor_loss,alpha,updates_per_s,wall_ns"
        )?;
    }

    // Zero-copy publish: the parameters go from the learner's tensors straight into the
    // loaned sample (before, a snapshot, a flat vector and a copy into the loan: three
    // 1.26 MB allocations and copies per publish, the last after the timestamp).
    let publish = |learner: &Learner| -> Result<()> {
        let len = weights_blob_len(learner);
        let mut s = weights
            .loan_slice_uninit(len)
            .map_err(|e| anyhow::anyhow!("loaning the weights blob: {e:?}"))?;
        write_weights_blob(learner, s.payload_mut())?;
        // SAFETY: write_weights_blob wrote every word of the payload (it checks the length).
        let mut s = unsafe { s.assume_init() };
        let c = learner.agent.counters();
        *s.user_header_mut() = shm_schema::WeightsHeader {
            run: ctx.cfg.run.run_id,
            version: c.updates,
            env_steps: c.env_steps,
            publish_ns: now_ns(),
            len: len as u64,
        };
        s.send()
            .map_err(|e| anyhow::anyhow!("publishing weights: {e:?}"))?;
        let _ = actor_wake.notify();
        Ok(())
    };
    // Fitted once per run: a restarted learner finds it in config.toml already.
    let mut fitting = lc.obs_norm && cfg.obs_scale.is_empty();
    if let Some(dir) = &lc.demos {
        let run = &ctx.cfg.run;
        let want = agents::demos::DemoTarget {
            task: &run.task,
            spread: &run.spread,
            reward: &run.reward,
            obs_dim: cfg.obs_dim,
            act_dim: cfg.act_dim,
        };
        // The supervisor checked them before the start: changed since, no restart helps.
        let d = agents::demos::load_for(dir, &want)
            .map_err(|e| shm_schema::process::Fatal(format!("[learner] demos: {e}")))?;
        if learner.prefill(&d.records)? {
            tracing::info!(
                transitions = d.records.len(),
                dir = %dir.display(),
                "intervention buffer pre-filled with demonstrations"
            );
        }
        // The BC policy is pre-trained on the demonstrations, so it must see the inputs the
        // run acts on: the normalisation comes from them, not from the warm-up.
        if fitting {
            let (shift, scale) = agents::demos::obs_normalisation(&d.records);
            learner.agent.set_obs_normalization(shift, scale)?;
            persist_normalisation(ctx, &learner)?;
            fitting = false;
        }
        let mut last_loss = f32::NAN;
        let bc = learner.pretrain_bc(|_, loss| {
            last_loss = loss;
            let _ = hb.tick();
        })?;
        if bc > 0 {
            tracing::info!(
                bc_updates = bc,
                bc_loss = last_loss,
                "BC policy pre-trained on the demonstrations"
            );
            learner.checkpoint()?;
        }
    }
    publish(&learner)?;

    let mut stats = agents::obsnorm::ObsStats::default();
    let mut received = 0u64;
    let mut gaps = 0u64;
    let mut next_seq: Option<u64> = None;
    let mut checkpoints = 0u64;
    let mut last_publish = learner.agent.counters().updates;
    let mut last_ckpt = last_publish;
    let next_multiple = |steps: u64| {
        steps
            .checked_div(lc.snapshot_every_steps)
            .map_or(u64::MAX, |k| (k + 1) * lc.snapshot_every_steps)
    };
    let mut next_snapshot = next_multiple(learner.agent.counters().env_steps);
    // The policy at every `snapshot_every_steps` environment steps, for the learning curve.
    let snapshot = |learner: &Learner, next: &mut u64| -> Result<()> {
        let env_steps = learner.agent.counters().env_steps;
        if env_steps >= *next {
            let p = ctx
                .run_dir
                .join("checkpoints")
                .join(agents::checkpoint::snapshot_file(env_steps));
            learner.agent.save(&p)?;
            *next = next_multiple(env_steps);
        }
        Ok(())
    };
    let (mut rate_t, mut rate_u, mut rate) = (Instant::now(), last_publish, 0.0f64);
    while !ctx.stopping() {
        while let Some(t) = inbox.receive()? {
            // A restarted actor counts from 0 again; anything else out of order is a gap.
            if let Some(n) = next_seq
                && t.seq > n
            {
                gaps += t.seq - n;
            }
            next_seq = Some(t.seq + 1);
            store(&mut learner, &t)?;
            received += 1;
            if fitting {
                stats.add(&t.obs[..t.obs_dim as usize]);
            }
        }
        if fitting && stats.count() >= warmup {
            let (shift, scale) = stats.shift_scale();
            learner.agent.set_obs_normalization(shift, scale)?;
            persist_normalisation(ctx, &learner)?;
            fitting = false;
            tracing::info!(
                transitions = stats.count(),
                "observation normalisation fitted"
            );
            publish(&learner)?;
        }
        let c = learner.agent.counters();
        let stored = c.env_steps.max(learner.buffers.online.len() as u64);
        let target = if stored >= warmup {
            u64::from(lc.utd) * (stored - warmup) + 1
        } else {
            0
        };
        let mut did = 0;
        while learner.agent.counters().updates < target && did < UPDATES_PER_DRAIN {
            let Some(st) = learner.train_step()? else {
                break;
            };
            did += 1;
            let u = learner.agent.counters().updates;
            if u % 50 == 0 && u > logged {
                logged = u;
                writeln!(
                    metrics,
                    "{u},{},{:.5},{:.5},{:.5},{:.5},{rate:.1},{}",
                    learner.agent.counters().env_steps,
                    st.critic_loss,
                    st.gripper_loss,
                    st.actor_loss,
                    st.alpha,
                    now_ns()
                )?;
            }
        }
        let u = learner.agent.counters().updates;
        if u >= last_publish + lc.publish_every.max(1) {
            publish(&learner)?;
            last_publish = u;
        }
        snapshot(&learner, &mut next_snapshot)?;
        if u >= last_ckpt + lc.checkpoint_every.max(1) {
            learner.checkpoint()?;
            metrics.flush()?;
            checkpoints += 1;
            last_ckpt = u;
        }
        if rate_t.elapsed() >= Duration::from_secs(1) {
            rate = (u - rate_u) as f64 / rate_t.elapsed().as_secs_f64();
            (rate_t, rate_u) = (Instant::now(), u);
        }
        *hb.counters() = LearnerCounters {
            transitions_received: received,
            updates: u,
            updates_per_s_x100: (rate * 100.0) as u64,
            weights_version: last_publish,
            checkpoints,
            seq_gaps: gaps,
            online_len: learner.buffers.online.len() as u64,
            intervention_len: learner.buffers.intervention.len() as u64,
        };
        hb.tick()?;
        if did == 0 {
            shm_schema::wait(&wake, Duration::from_millis(50))?;
        }
    }
    // Stopping: take what is still queued, then make the newest state durable.
    while let Some(t) = inbox.receive()? {
        store(&mut learner, &t)?;
        received += 1;
    }
    snapshot(&learner, &mut next_snapshot)?;
    learner.checkpoint()?;
    publish(&learner)?;
    metrics.flush()?;
    let cs = hb.counters::<LearnerCounters>();
    cs.transitions_received = received;
    cs.updates = learner.agent.counters().updates;
    cs.online_len = learner.buffers.online.len() as u64;
    cs.intervention_len = learner.buffers.intervention.len() as u64;
    hb.send_now(now_ns())?;
    tracing::info!(
        updates = learner.agent.counters().updates,
        received,
        gaps,
        "learner stopped"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blob_is_the_normalisation_then_the_agents_flat_weights() {
        let dir = std::env::temp_dir().join(format!("gains-learner-blob-{}", std::process::id()));
        let fitted = agents::AgentConfig {
            obs_shift: (0..18).map(|i| i as f32 * 0.1).collect(),
            obs_scale: (0..18).map(|i| 1.0 + i as f32).collect(),
            online_capacity: 1024,
            intervention_capacity: 1024,
            ..Default::default()
        };
        let raw = agents::AgentConfig {
            obs_shift: Vec::new(),
            obs_scale: Vec::new(),
            ..fitted.clone()
        };
        for (cfg, shift, scale) in [
            (&fitted, fitted.obs_shift.clone(), fitted.obs_scale.clone()),
            (&raw, vec![0.0; 18], vec![1.0; 18]),
        ] {
            let _ = std::fs::remove_dir_all(&dir);
            let learner = Learner::open(&dir, cfg).unwrap();
            // Poisoned, so a word left unwritten shows (NaN never equals).
            let mut out = vec![MaybeUninit::new(f32::NAN); weights_blob_len(&learner)];
            write_weights_blob(&learner, &mut out).unwrap();
            // SAFETY: every element was initialised above.
            let blob: Vec<f32> = out.iter().map(|w| unsafe { w.assume_init() }).collect();
            let mut want = shift;
            want.extend(scale);
            want.extend(learner.agent.weights().unwrap().to_flat());
            assert_eq!(blob.len(), weights_blob_len(&learner));
            assert!(
                blob.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            assert_eq!(blob.len(), want.len());
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
