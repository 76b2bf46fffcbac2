//! The actor role: the control loop. For every frame it picks the policy's action
//! (pessimistic exploration for GAINS), takes the operator's when teleop intervenes, sends
//! both to the watchdog, and turns what simhost reports it applied into transitions for the
//! learner.
//!
//! Labelling: a transition is held back until the next frame shows which source was
//! actually applied next (the watchdog may refuse an intervention), so the step before an
//! intervention gets `PRE_INTERVENTION` (the -1 of RLIF / GAINS) exactly. An episode the
//! watchdog terminates for a safety violation closes its last transition as terminal with
//! `SAFETY_VIOLATION` (the agent adds the -1). The operator's marks close it too: a success
//! mark as a task success (the success reward, terminal), a failure mark as terminal with
//! no penalty, a reset request as a truncation (bootstrapped).
//!
//! The actor never blocks on the learner in real-time mode. In lockstep it may wait for
//! the learner's weights while the learner is more than `actor.max_update_lag` updates behind
//! `utd × transitions` (0 disables it), so a lockstep run's update-to-data ratio does not
//! depend on machine speed.
//!
//! Real time: teleop answers the same frame in parallel, so the actor waits for the
//! operator's message for this frame up to 40 % of the watchdog's deadline before it
//! acts without it (otherwise it would nearly always act first and no intervention would
//! ever reach the plant). Without an operator (`teleop.operator = "none"`) it never waits.

use std::collections::VecDeque;
use std::time::Duration;

use agents::{AgentConfig, Mode as PolicyMode, Policy, PolicyWeights, flags};
use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use shm_schema::config::{Mode, WeightSwap};
use shm_schema::process::{HeartbeatSender, LatencyLog, RoleCtx};
use shm_schema::{
    ActionMsg, Channel, EpisodeEnd, Frame, Intervention, MAX_ACT, Reason, Role, Source,
    TransitionMsg, frame,
};

/// Parses the run's `[agent]` table.
pub fn agent_config(ctx: &RoleCtx) -> Result<AgentConfig> {
    let text = toml::Table::try_from(ctx.cfg.agent.clone())
        .map(|t| t.to_string())
        .context("agent table")?;
    AgentConfig::from_toml_str(&text).context("the run's [agent] section")
}

/// Transport-free core: frames and interventions in, actions and transitions out.
pub struct Actor {
    cfg: AgentConfig,
    policy: Policy,
    dense: bool,
    n_cont: usize,
    has_discrete: bool,
    /// Transition (s, a, r, s') waiting for the next applied source.
    pending: Option<TransitionMsg>,
    /// The state and frame id the last action was chosen in.
    last: Option<Frame>,
    last_discrete: f32,
    last_action: ActionMsg,
    seq: u64,
    pub steps: u64,
    pub episodes: u64,
    pub successes: u64,
    pub intervention_steps: u64,
    pub weight_swaps: u64,
    /// Weights waiting for an episode end (`WeightSwap::Episode`): the newest offered blob,
    /// kept in one reused buffer, and whether it needs a new policy (first weights, or a new
    /// normalisation) instead of an in-place copy.
    staged: Vec<f32>,
    staged_version: Option<u64>,
    staged_renew: bool,
    /// The policy's action for a frame, computed while teleop decides (keyed by frame id).
    precomputed: Option<(shm_schema::StepId, [f32; MAX_ACT])>,
    /// Time each decision (`[run] record_latency`) into `last_decision`: the frame, wall and
    /// CPU nanoseconds.
    time_decisions: bool,
    last_decision: (shm_schema::StepId, u64, u64),
}

impl Actor {
    pub fn new(cfg: AgentConfig, dense_reward: bool, seed: u64) -> Result<Self> {
        // The learner starts from the same seed, so version 0 is identical on both sides.
        let w = agents::Agent::new(&cfg)?.weights()?;
        let policy = Policy::new(&cfg, w, seed)?;
        Ok(Self {
            n_cont: cfg.act_dim,
            has_discrete: cfg.gripper_actions > 0,
            cfg,
            policy,
            dense: dense_reward,
            pending: None,
            last: None,
            last_discrete: 0.0,
            last_action: ActionMsg::zeroed(),
            seq: 0,
            steps: 0,
            episodes: 0,
            successes: 0,
            intervention_steps: 0,
            weight_swaps: 0,
            staged: Vec::new(),
            staged_version: None,
            staged_renew: false,
            precomputed: None,
            time_decisions: false,
            last_decision: (shm_schema::StepId::default(), 0, 0),
        })
    }

    pub fn weights_version(&self) -> u64 {
        self.policy.version()
    }

    pub fn transitions_made(&self) -> u64 {
        self.seq
    }

    /// New weights: swapped in now, or staged until the episode ends.
    /// `blob` = normalisation (`obs_dim` shifts, `obs_dim` scales), then the flat weights
    /// (see `learner::write_weights_blob`).
    pub fn offer_weights(&mut self, blob: &[f32], swap: WeightSwap) -> Result<()> {
        let n = self.cfg.obs_dim;
        if blob.len() < 2 * n {
            anyhow::bail!("weights blob of {} floats is too short", blob.len());
        }
        let (shift, scale) = blob[..2 * n].split_at(n);
        let identity = shift.iter().all(|&x| x == 0.0) && scale.iter().all(|&x| x == 1.0);
        // Compared in place: every swap passes here, a new normalisation once per run.
        let renormed = if identity {
            !self.cfg.obs_shift.is_empty() || !self.cfg.obs_scale.is_empty()
        } else {
            shift != self.cfg.obs_shift.as_slice() || scale != self.cfg.obs_scale.as_slice()
        };
        let flat = &blob[2 * n..];
        // Same shapes and normalisation as the running policy: copied in place, no allocation.
        let in_place = !renormed && self.weight_swaps > 0;
        // Checked before anything changes: a malformed blob leaves the actor as it was.
        let (v, new) = if in_place {
            (self.policy.check_flat(flat)?, None)
        } else {
            let w = PolicyWeights::from_flat(&self.cfg, flat)?;
            (w.version, Some(w))
        };
        if renormed {
            // The learner fitted its normalisation: policies from now on use it.
            (self.cfg.obs_shift, self.cfg.obs_scale) = if identity {
                (Vec::new(), Vec::new())
            } else {
                (shift.to_vec(), scale.to_vec())
            };
        }
        let newest = self.staged_version.unwrap_or(0).max(self.policy.version());
        if in_place && v <= newest {
            return Ok(());
        }
        // The learner's untrained weights (version 0, same normalisation) are the ones this
        // actor was built with from the same seed: keeping the running policy keeps its
        // random stream, so a lockstep run does not depend on when they arrive.
        if !renormed && v == 0 && self.policy.version() == 0 && self.staged_version.is_none() {
            return Ok(());
        }
        match (swap, new) {
            (WeightSwap::Step, Some(w)) => self.swap(w)?,
            (WeightSwap::Step, None) => {
                self.policy.load_flat(flat)?;
                self.weight_swaps += 1;
            }
            (WeightSwap::Episode, _) => {
                self.staged.clear();
                self.staged.extend_from_slice(flat);
                self.staged_version = Some(v);
                self.staged_renew |= !in_place;
            }
        }
        Ok(())
    }

    /// Swaps the staged weights in (an episode's first frame).
    fn swap_staged(&mut self) -> Result<()> {
        if self.staged_version.take().is_none() {
            return Ok(());
        }
        if std::mem::take(&mut self.staged_renew) {
            let w = PolicyWeights::from_flat(&self.cfg, &self.staged)?;
            self.swap(w)
        } else {
            self.policy.load_flat(&self.staged)?;
            self.weight_swaps += 1;
            Ok(())
        }
    }

    fn swap(&mut self, w: PolicyWeights) -> Result<()> {
        let seed = self.cfg.seed ^ w.version.wrapping_mul(0x9E37_79B9);
        self.policy = Policy::new(&self.cfg, w, seed)?;
        self.weight_swaps += 1;
        Ok(())
    }

    fn emit(&mut self, mut t: TransitionMsg, out: &mut VecDeque<TransitionMsg>) {
        t.seq = self.seq;
        self.seq += 1;
        out.push_back(t);
    }

    /// Labels the last transition of an episode the watchdog ended (`Terminate`).
    fn close(&self, p: &mut TransitionMsg, end: EpisodeEnd, reason: Reason) {
        match (end, reason) {
            // The -1 is the agent's, from the flag.
            (EpisodeEnd::Terminated, r) if r.is_violation() => {
                p.done = 1;
                p.flags |= flags::SAFETY_VIOLATION;
            }
            // As if the task had reported success at that state (same reward, same rule for
            // dense rewards, which bootstrap through success).
            (EpisodeEnd::Success, Reason::OperatorSuccess) => {
                if !self.dense {
                    p.reward = self.cfg.success_reward;
                }
                p.done = u32::from(!self.dense);
                p.flags |= flags::SUCCESS;
            }
            // A failure, but no safety violation: terminal, the step's own task reward only.
            (EpisodeEnd::Terminated, Reason::OperatorFailure) => p.done = 1,
            // A reset request (like a truncation) and an e-stop: not terminal, bootstrapped.
            _ => {}
        }
    }

    fn decide(&mut self, f: &Frame) -> Result<[f32; MAX_ACT]> {
        if f.has(frame::FIRST) {
            self.policy.new_episode();
        }
        // The thread CPU clock is a system call: only when a bench records the stages.
        let t0 = self
            .time_decisions
            .then(|| (shm_schema::now_ns(), shm_schema::thread_cpu_ns()));
        let env_dim = f.act_dim as usize;
        let n = self.n_cont;
        if env_dim > MAX_ACT || n + usize::from(self.has_discrete) > env_dim {
            anyhow::bail!(
                "the agent drives {n} continuous components{}, but the task's action has {env_dim}",
                if self.has_discrete {
                    " and a discrete one"
                } else {
                    ""
                }
            );
        }
        let mut a = [0.0; MAX_ACT];
        let gripper = self
            .policy
            .act_into(f.obs(), PolicyMode::Explore, &mut a[..n])?;
        if let Some((t, c)) = t0 {
            self.last_decision = (
                f.id,
                shm_schema::now_ns() - t,
                shm_schema::thread_cpu_ns() - c,
            );
        }
        clamp_env_action(&mut a, n, gripper.map(|g| (env_dim - 1, g)));
        Ok(a)
    }

    /// Computes the policy's action for `f` ahead of [`Actor::on_frame`], so the decision
    /// overlaps with teleop's. Same random stream and result as deciding in `on_frame`.
    pub fn precompute(&mut self, f: &Frame) -> Result<()> {
        let known = |id: Option<shm_schema::StepId>| id.is_some_and(|i| i.same_step(&f.id));
        if f.has(frame::DONE)
            || known(self.last.map(|l| l.id))
            || known(self.precomputed.map(|p| p.0))
            // Staged weights swap in at this frame, before its decision.
            || (f.has(frame::FIRST) && self.staged_version.is_some())
        {
            return Ok(());
        }
        let a = self.decide(f)?;
        self.precomputed = Some((f.id, a));
        Ok(())
    }

    /// Closes the last transition of the episode that `first` (an episode's first frame)
    /// reports as ended, as [`Actor::on_frame`] does when that frame arrives; the in-process
    /// trainer calls it before it rebuilds the chain at a resume point.
    pub fn end_episode(&mut self, first: &Frame, out: &mut VecDeque<TransitionMsg>) {
        debug_assert!(first.has(frame::FIRST));
        if let Some(mut p) = self.pending.take() {
            let reason = Reason::from_u32(first.prev_reason);
            self.close(&mut p, EpisodeEnd::from_u32(first.prev_end), reason);
            self.emit(p, out);
        }
    }

    /// Handles one new frame with the operator's state for it; returns the action message
    /// and appends finished transitions to `out`. A repeated frame gets the same answer.
    pub fn on_frame(
        &mut self,
        f: &Frame,
        iv: Option<&Intervention>,
        out: &mut VecDeque<TransitionMsg>,
    ) -> Result<ActionMsg> {
        if self.last.is_some_and(|l| l.id.same_step(&f.id)) {
            return Ok(self.last_action);
        }
        let od = f.obs_dim as usize;
        if f.has(frame::FIRST) {
            // The previous episode ended at the watchdog's word: close its last transition.
            let reason = Reason::from_u32(f.prev_reason);
            if reason == Reason::OperatorSuccess {
                self.successes += 1;
            }
            self.end_episode(f, out);
            self.episodes += 1;
            self.last_discrete = 0.0;
            self.swap_staged()?;
        } else if let Some(prev) = self.last {
            let applied = Source::from_u32(f.applied_source);
            // The held-back transition learns what came next.
            if let Some(mut p) = self.pending.take() {
                if applied == Source::Intervention
                    && p.flags & flags::INTERVENTION == 0
                    && p.done == 0
                {
                    p.flags |= flags::PRE_INTERVENTION;
                }
                self.emit(p, out);
            }
            let mut t = TransitionMsg::zeroed();
            t.id = prev.id;
            t.obs_dim = f.obs_dim;
            t.act_dim = self.n_cont as u32;
            t.obs[..od].copy_from_slice(prev.obs());
            t.next_obs[..od].copy_from_slice(f.obs());
            t.action[..self.n_cont].copy_from_slice(&f.applied[..self.n_cont]);
            let discrete = if self.has_discrete {
                f.applied[f.act_dim as usize - 1]
            } else {
                0.0
            };
            t.gripper = discrete as u32;
            t.reward = f.reward;
            let mut fl = 0;
            if applied == Source::Intervention {
                fl |= flags::INTERVENTION;
                self.intervention_steps += 1;
            }
            if f.has(frame::SUCCESS) {
                fl |= flags::SUCCESS;
                self.successes += 1;
            }
            if discrete != self.last_discrete {
                fl |= flags::GRIPPER_CHANGED;
            }
            self.last_discrete = discrete;
            t.flags = fl;
            // Dense rewards bootstrap through success (see the in-process trainer).
            t.done = u32::from(f.has(frame::SUCCESS) && !self.dense);
            self.steps += 1;
            if f.has(frame::DONE) {
                // Nothing follows in this episode.
                self.emit(t, out);
            } else {
                self.pending = Some(t);
            }
        }

        let mut m = ActionMsg::zeroed();
        m.id = f.id;
        m.frame_publish_ns = f.publish_ns;
        m.weights_version = self.policy.version();
        m.dim = f.act_dim;
        if f.has(frame::DONE) {
            m.source = Source::None as u32;
        } else {
            m.policy = match self.precomputed.take() {
                Some((id, a)) if id.same_step(&f.id) => a,
                _ => self.decide(f)?,
            };
            match iv.filter(|i| i.active != 0 && i.id.same_step(&f.id)) {
                Some(i) => {
                    m.intervention = i.action;
                    m.source = Source::Intervention as u32;
                }
                None => m.source = Source::Policy as u32,
            }
        }
        self.last = Some(*f);
        self.last_action = m;
        Ok(m)
    }
}

/// The env's action layout in place: `out[..n_cont]` holds the policy's continuous action,
/// kept in [-1, 1] (the task ignores any further continuous ones, left at zero); the
/// discrete component goes at its index, the env action's last.
fn clamp_env_action(out: &mut [f32; MAX_ACT], n_cont: usize, gripper: Option<(usize, u32)>) {
    for o in &mut out[..n_cont] {
        // tanh output is in (-1, 1); guard the boundary against rounding.
        *o = o.clamp(-1.0, 1.0);
    }
    if let Some((i, g)) = gripper {
        out[i] = g as f32;
    }
}

/// The actor role's loop (process or thread).
/// The actor core a run's configuration describes (the role's loop and the in-process
/// chain).
pub fn actor_for(ctx: &RoleCtx) -> Result<Actor> {
    let rc = &ctx.cfg.run;
    Actor::new(agent_config(ctx)?, rc.reward == "dense", rc.seed ^ 0xac70)
}

pub fn run<S: Service>(ctx: &RoleCtx) -> Result<()> {
    let rc = &ctx.cfg.run;
    let mut actor = actor_for(ctx)?;
    let bus = ctx.bus::<S>()?;
    let frames = bus.subscriber::<Frame>(Channel::Frame)?;
    let ivs = bus.subscriber::<Intervention>(Channel::Intervention)?;
    let weights = bus.weights_subscriber()?;
    let actions = bus.publisher::<ActionMsg>(Channel::Action)?;
    let transitions = bus.publisher::<TransitionMsg>(Channel::Transition)?;
    let wake = bus.listener(Role::Actor)?;
    let watchdog = bus.notifier(Role::Watchdog)?;
    let learner = bus.notifier(Role::Learner)?;
    // Where simhost's frame does not wake teleop (lockstep, no operator), our answer does.
    let teleop = bus.notifier(Role::Teleop)?;
    let wake_teleop = !ctx.cfg.frame_readers().contains(&Role::Teleop);
    let operator = ctx.cfg.teleop.has_operator();
    let mut hb = HeartbeatSender::new(&bus, Role::Actor, rc.run_id)?;
    let lockstep = rc.mode == Mode::Lockstep;
    // The watchdog's deadline (its default: half the 10 Hz control period); see the module
    // comment.
    let deadline_ms = match ctx.cfg.watchdog.deadline_ms {
        0 => 50,
        d => d,
    };
    let iv_grace = Duration::from_millis(deadline_ms) * 2 / 5;
    // When the current frame was first seen (real time: the grace counts from here).
    let mut frame_seen: Option<(shm_schema::StepId, std::time::Instant)> = None;
    let swap = ctx.cfg.actor.weight_swap;
    let (utd, warmup, lag) = (
        u64::from(ctx.cfg.learner.utd),
        // The learner's rule (learner::effective_warmup): one batch at least.
        ctx.cfg
            .learner
            .warmup
            .max(actor.cfg.batch_size as u64)
            .max(1),
        ctx.cfg.actor.max_update_lag,
    );
    // Transitions no learner took yet (none connected, e.g. while it restarts).
    let mut outbox: VecDeque<TransitionMsg> = VecDeque::with_capacity(8192);
    let (mut sent, mut waits) = (0u64, 0u64);
    let mut frame: Option<Frame> = None;
    let mut answered: Option<shm_schema::StepId> = None;
    let mut iv: Option<Intervention> = None;
    let mut learner_updates = 0u64;
    // What the actor waits on the learner for (`ActorCounters::waiting_on_learner`).
    let mut waiting = 0u64;
    // Weight versions: the learner's publish -> the swap here (`record_latency`).
    let mut latency = LatencyLog::new(&ctx.cfg, 1 << 16);
    // The round trip's part in here, per decided frame (see `STAGES`).
    let mut stages = LatencyLog::new(&ctx.cfg, (STAGES * (rc.steps as usize + 4096)).min(1 << 24));
    actor.time_decisions = stages.is_some();
    // The current step's first copy: its id, publish time and when it was seen here (simhost
    // publishes a step again for late joiners while nobody answers; the stages count from
    // the first copy, on which the decision ran).
    let mut first_seen = (shm_schema::StepId::default(), 0u64, 0u64);
    let mut offered_ns = 0u64;
    // A version published before we subscribed came from the history (late join): no sample.
    let subscribed_ns = shm_schema::now_ns();
    let mut record_swap = |actor: &Actor, swaps: u64, offered_ns: u64| {
        if let Some(l) = latency.as_mut()
            && actor.weight_swaps > swaps
            && offered_ns > subscribed_ns
        {
            l.record(shm_schema::now_ns().saturating_sub(offered_ns));
        }
    };
    while !ctx.stopping() {
        while let Some(f) = frames.receive()? {
            frame = Some(*f);
            if !first_seen.0.same_step(&f.id) {
                first_seen = (f.id, f.publish_ns, shm_schema::now_ns());
            }
        }
        while let Some(i) = ivs.receive()? {
            iv = Some(*i);
        }
        while let Some(w) = weights.receive()? {
            learner_updates = w.user_header().version;
            offered_ns = w.user_header().publish_ns;
            let swaps = actor.weight_swaps;
            actor.offer_weights(w.payload(), swap)?;
            record_swap(&actor, swaps, offered_ns);
        }
        // Deliver what is queued; keep it when no learner is connected.
        let sent_before = sent;
        while let Some(t) = outbox.front() {
            let t0 = std::time::Instant::now();
            let n = transitions
                .send_copy(*t)
                .map_err(|e| anyhow::anyhow!("sending a transition: {e:?}"))?;
            if t0.elapsed() > Duration::from_millis(1) {
                waits += 1; // backpressure: the learner's queue was full
            }
            if n == 0 {
                break;
            }
            outbox.pop_front();
            sent += 1;
        }
        // Wake the learner for what it got, or to drain a full queue; a wake-up crosses
        // cores, so not on every pass.
        if sent > sent_before || !outbox.is_empty() {
            let _ = learner.notify();
        }
        let mut acted = false;
        if let Some(f) = frame {
            let repeat = answered.is_some_and(|a| a.same_step(&f.id));
            // Lockstep: the operator's state for this very frame must be in (there is none
            // to wait for without an operator).
            let iv_ready = !operator || iv.is_some_and(|i| i.id.same_step(&f.id));
            let seen = match frame_seen {
                Some((id, t)) if id.same_step(&f.id) => t,
                _ => {
                    let now = std::time::Instant::now();
                    frame_seen = Some((f.id, now));
                    now
                }
            };
            let waited = !lockstep && seen.elapsed() >= iv_grace;
            let behind = lockstep
                && lag > 0
                && actor.transitions_made() > warmup
                && utd * (actor.transitions_made() - warmup) > learner_updates + lag;
            waiting = if behind {
                shm_schema::ActorCounters::WAITING_FOR_UPDATES
            } else {
                0
            };
            if !repeat && !behind {
                actor.precompute(&f)?;
            }
            if (repeat || iv_ready || waited) && !behind {
                let swaps = actor.weight_swaps;
                let m = actor.on_frame(&f, iv.as_ref(), &mut outbox)?;
                // `WeightSwap::Episode` swaps the staged (newest offered) version here.
                record_swap(&actor, swaps, offered_ns);
                actions
                    .send_copy(m)
                    .map_err(|e| anyhow::anyhow!("sending an action: {e:?}"))?;
                // This frame's decision, wherever it ran (ahead of the operator's message, or
                // in on_frame after a staged swap).
                let (id, wall, cpu) = actor.last_decision;
                if let Some(s) = stages.as_mut()
                    && !repeat
                    && id.same_step(&f.id)
                {
                    let (sent, (_, published, seen)) = (shm_schema::now_ns(), first_seen);
                    s.record(seen.saturating_sub(published));
                    s.record(wall);
                    s.record(cpu);
                    s.record(sent.saturating_sub(published));
                }
                let _ = watchdog.notify();
                shm_schema::hand_off();
                if wake_teleop {
                    let _ = teleop.notify();
                }
                answered = Some(f.id);
                frame = None;
                acted = true;
            }
        }
        if !outbox.is_empty() {
            waiting = shm_schema::ActorCounters::WAITING_FOR_LEARNER;
        } else if waiting == shm_schema::ActorCounters::WAITING_FOR_LEARNER {
            waiting = 0;
        }
        fill_counters(hb.counters(), &actor, sent, waits, waiting);
        hb.tick()?;
        if !acted && frame.is_some() && !lockstep {
            // Waiting for the operator's message (teleop wakes us when it sends).
            let left = frame_seen.map_or(iv_grace, |(_, t)| iv_grace.saturating_sub(t.elapsed()));
            shm_schema::wait(&wake, left.max(Duration::from_micros(200)))?;
        } else if !acted && outbox.is_empty() {
            shm_schema::wait(&wake, Duration::from_millis(50))?;
        } else if !acted {
            // Undelivered transitions: retry soon, without spinning.
            shm_schema::wait(&wake, Duration::from_millis(5))?;
        }
    }
    // The supervisor's summary reads the final counters.
    fill_counters(hb.counters(), &actor, sent, waits, 0);
    hb.send_now(shm_schema::now_ns())?;
    for (log, name) in [
        (&latency, "latency_weights.bin"),
        (&stages, "latency_actor.bin"),
    ] {
        if let Some(l) = log {
            let path = ctx.run_dir.join(name);
            l.write(&path)
                .with_context(|| format!("writing {}", path.display()))?;
        }
    }
    Ok(())
}

/// Values per decided frame in `<run>/latency_actor.bin` (`[run] record_latency`): frame
/// published → seen here, the decision (pessimistic exploration), the decision's CPU time
/// (less than the decision when the actor was preempted), frame published → action sent;
/// nanoseconds.
pub const STAGES: usize = 4;

fn fill_counters(
    c: &mut shm_schema::ActorCounters,
    actor: &Actor,
    sent: u64,
    waits: u64,
    waiting_on_learner: u64,
) {
    *c = shm_schema::ActorCounters {
        steps: actor.steps,
        transitions_sent: sent,
        backpressure_waits: waits,
        weights_version: actor.weights_version(),
        weight_swaps: actor.weight_swaps,
        intervention_steps: actor.intervention_steps,
        episodes: actor.episodes,
        successes: actor.successes,
        waiting_on_learner,
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small actor; `dense` as the task's reward mode.
    fn actor_with(dense: bool) -> Actor {
        let cfg = AgentConfig {
            obs_dim: 4,
            act_dim: 2,
            gripper_actions: 2,
            hidden: 16,
            ..AgentConfig::default()
        };
        Actor::new(cfg, dense, 7).unwrap()
    }

    fn actor() -> Actor {
        actor_with(false)
    }

    fn frame(episode: u64, step: u32, flags: u32, applied: Source) -> Frame {
        let mut f = Frame::zeroed();
        f.id.episode = episode;
        f.id.step = step;
        f.obs_dim = 4;
        f.act_dim = 3;
        f.obs[0] = step as f32;
        f.flags = flags;
        f.applied_source = applied as u32;
        f
    }

    #[test]
    fn the_step_before_an_applied_intervention_is_labelled() {
        let mut a = actor();
        let mut out = VecDeque::new();
        a.on_frame(&frame(0, 0, frame::FIRST, Source::None), None, &mut out)
            .unwrap();
        a.on_frame(&frame(0, 1, 0, Source::Policy), None, &mut out)
            .unwrap();
        assert!(out.is_empty(), "held back until the next source is known");
        a.on_frame(&frame(0, 2, 0, Source::Intervention), None, &mut out)
            .unwrap();
        let t = out.pop_front().unwrap();
        assert_eq!((t.obs[0], t.next_obs[0]), (0.0, 1.0));
        assert_ne!(t.flags & flags::PRE_INTERVENTION, 0);
        assert_eq!(t.flags & flags::INTERVENTION, 0);
        // The intervention step itself is an intervention transition, not "pre".
        a.on_frame(&frame(0, 3, 0, Source::Intervention), None, &mut out)
            .unwrap();
        let t = out.pop_front().unwrap();
        assert_ne!(t.flags & flags::INTERVENTION, 0);
        assert_eq!(t.flags & flags::PRE_INTERVENTION, 0);
    }

    #[test]
    fn a_workspace_exit_closes_the_episode_as_a_terminal_violation() {
        let mut a = actor();
        let mut out = VecDeque::new();
        a.on_frame(&frame(0, 0, frame::FIRST, Source::None), None, &mut out)
            .unwrap();
        a.on_frame(&frame(0, 1, 0, Source::Policy), None, &mut out)
            .unwrap();
        let mut next = frame(1, 0, frame::FIRST, Source::None);
        next.prev_end = EpisodeEnd::Terminated as u32;
        next.prev_reason = Reason::WorkspaceExit as u32;
        a.on_frame(&next, None, &mut out).unwrap();
        let t = out.pop_front().unwrap();
        assert_eq!(t.done, 1);
        assert_ne!(t.flags & flags::SAFETY_VIOLATION, 0);
        assert_eq!(t.next_obs[0], 1.0);
        assert!(out.is_empty());
    }

    /// Episode `ep` of two steps (the second the operator's), ended by the watchdog with
    /// `reason`: the transition the next episode's first frame closes.
    fn ended_by(a: &mut Actor, ep: u64, reason: Reason) -> TransitionMsg {
        let mut out = VecDeque::new();
        for f in [
            frame(ep, 0, frame::FIRST, Source::None),
            frame(ep, 1, 0, Source::Policy),
            frame(ep, 2, 0, Source::Intervention),
        ] {
            a.on_frame(&f, None, &mut out).unwrap();
        }
        out.clear();
        let mut next = frame(ep + 1, 0, frame::FIRST, Source::None);
        next.prev_end = reason.terminated_as() as u32;
        next.prev_reason = reason as u32;
        a.on_frame(&next, None, &mut out).unwrap();
        assert_eq!(out.len(), 1, "{reason:?}");
        let t = out.pop_front().unwrap();
        assert_eq!((t.obs[0], t.next_obs[0]), (1.0, 2.0), "the last step");
        t
    }

    #[test]
    fn operator_marks_and_reset_close_the_last_transition() {
        let mut a = actor();
        let t = ended_by(&mut a, 0, Reason::OperatorSuccess);
        assert_eq!(t.reward, a.cfg.success_reward);
        assert_eq!(t.reward, 10.0);
        assert_eq!(t.done, 1);
        assert_ne!(t.flags & flags::SUCCESS, 0);
        assert_eq!(t.flags & flags::SAFETY_VIOLATION, 0);
        assert_eq!(a.successes, 1);

        let t = ended_by(&mut a, 2, Reason::OperatorFailure);
        assert_eq!((t.reward, t.done), (0.0, 1));
        assert_eq!(t.flags & (flags::SUCCESS | flags::SAFETY_VIOLATION), 0);

        let t = ended_by(&mut a, 4, Reason::OperatorReset);
        assert_eq!(
            (t.reward, t.done),
            (0.0, 0),
            "bootstrapped like a truncation"
        );
        assert_eq!(t.flags & (flags::SUCCESS | flags::SAFETY_VIOLATION), 0);
        assert_eq!(a.successes, 1);
        // The last step was the operator's: still labelled as such.
        assert_ne!(t.flags & flags::INTERVENTION, 0);
    }

    #[test]
    fn with_dense_rewards_an_operator_success_bootstraps_like_the_tasks() {
        let mut a = actor_with(true);
        let t = ended_by(&mut a, 0, Reason::OperatorSuccess);
        assert_eq!((t.reward, t.done), (0.0, 0));
        assert_ne!(t.flags & flags::SUCCESS, 0);
        assert_eq!(a.successes, 1);
    }

    #[test]
    fn an_intervention_replaces_the_policy_action_and_a_done_frame_asks_for_reset() {
        let mut a = actor();
        let mut out = VecDeque::new();
        let f = frame(0, 0, frame::FIRST, Source::None);
        let mut iv = Intervention::zeroed();
        iv.id = f.id;
        iv.active = 1;
        iv.action[..3].copy_from_slice(&[0.5, -0.5, 1.0]);
        let m = a.on_frame(&f, Some(&iv), &mut out).unwrap();
        assert_eq!(Source::from_u32(m.source), Source::Intervention);
        assert_eq!(&m.intervention[..3], &[0.5, -0.5, 1.0]);
        assert!(m.policy[..2].iter().all(|x| x.abs() <= 1.0));
        let done = frame(0, 1, frame::DONE | frame::SUCCESS, Source::Intervention);
        let m = a.on_frame(&done, None, &mut out).unwrap();
        assert_eq!(Source::from_u32(m.source), Source::None);
        let t = out.pop_front().unwrap();
        assert_eq!(t.done, 1);
        assert_ne!(t.flags & flags::SUCCESS, 0);
    }

    #[test]
    fn an_agent_driving_fewer_components_leaves_the_rest_at_zero_and_finds_the_gripper_last() {
        // Two driven of four continuous components, then the gripper at index 4.
        let mut a = actor();
        let mut out = VecDeque::new();
        let at = |step, flags, src| {
            let mut f = frame(0, step, flags, src);
            f.act_dim = 5;
            f
        };
        for step in 0..5 {
            let src = if step == 0 {
                Source::None
            } else {
                Source::Intervention
            };
            let mut f = at(step, if step == 0 { frame::FIRST } else { 0 }, src);
            // What the step before applied: the operator's, the gripper alternating.
            f.applied[..5].copy_from_slice(&[0.25, -0.5, 0.9, 0.9, (step % 2) as f32]);
            let m = a.on_frame(&f, None, &mut out).unwrap();
            assert_eq!(m.dim, 5);
            assert!(m.policy[..2].iter().all(|x| x.abs() <= 1.0));
            assert_eq!(&m.policy[2..4], &[0.0, 0.0], "undriven components");
            assert!([0.0, 1.0].contains(&m.policy[4]), "gripper {}", m.policy[4]);
        }
        let t = out.pop_front().unwrap();
        assert_eq!(t.act_dim, 2);
        assert_eq!(
            &t.action[..3],
            &[0.25, -0.5, 0.0],
            "only the driven components"
        );
        assert_eq!(t.gripper, 1, "from the env action's last component");
        assert_eq!(out.pop_front().unwrap().gripper, 0);
        assert_ne!(out.pop_front().unwrap().flags & flags::GRIPPER_CHANGED, 0);

        // A task whose action cannot hold the agent's is refused with both sizes.
        let mut b = actor();
        let mut f = frame(0, 0, frame::FIRST, Source::None);
        f.act_dim = 2;
        let e = b.on_frame(&f, None, &mut out).unwrap_err().to_string();
        assert!(e.contains("2 continuous") && e.contains("has 2"), "{e}");
    }
}
