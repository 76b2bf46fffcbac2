//! [`Learner`]: an [`Agent`] with its replay buffers and checkpoint in a run directory, the
//! unit the learner process (or an in-process trainer) drives:
//!
//! ```no_run
//! # fn main() -> Result<(), agents::Error> {
//! use agents::{AgentConfig, Learner, Mode, Transition};
//! let cfg = AgentConfig::default();
//! let mut learner = Learner::open(std::path::Path::new("runs/demo"), &cfg)?; // resumes if present
//! let obs = vec![0.0f32; cfg.obs_dim];
//! let d = learner.agent.act(&obs, Mode::Explore)?;
//! learner.observe(&Transition {
//!     obs: &obs, action: &d.action, gripper: d.gripper.unwrap_or(0), reward: 0.0,
//!     done: false, next_obs: &obs, flags: 0,
//! })?;
//! if let Some(stats) = learner.train_step()? { println!("{stats:?}"); }
//! learner.checkpoint()?;
//! # Ok(()) }
//! ```
//!
//! Layout: `<run>/buffers/{online,intervention}.buf` (memory-mapped, survive a crash as they
//! are) and `<run>/checkpoints/latest.safetensors` (written atomically by [`Learner::checkpoint`]).

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{Agent, AgentConfig, Batch, Error, ReplayBuffers, Transition, UpdateStats};

#[derive(Debug)]
pub struct Learner {
    pub agent: Agent,
    pub buffers: ReplayBuffers,
    batch: Batch,
    rng: ChaCha8Rng,
    checkpoint: PathBuf,
    /// Updates wait until the buffers hold this many transitions (default: one batch).
    pub min_transitions: usize,
}

impl Learner {
    /// Maps the run's buffers (creating them when new) and restores the latest checkpoint
    /// when one exists. A checkpoint that does not match `cfg` is an error, not ignored.
    pub fn open(run_dir: &Path, cfg: &AgentConfig) -> Result<Self, Error> {
        let mut agent = Agent::new(cfg)?;
        let buffers = ReplayBuffers::open(&run_dir.join("buffers"), cfg)?;
        let ck_dir = run_dir.join("checkpoints");
        std::fs::create_dir_all(&ck_dir).map_err(|e| Error::Io {
            path: ck_dir.clone(),
            source: e,
        })?;
        let checkpoint = ck_dir.join("latest.safetensors");
        if checkpoint.exists() {
            agent.load(&checkpoint)?;
        }
        // Distinct stream from the agent's, and moved on by the restored update count.
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xb0ff_e125 ^ agent.counters().updates);
        Ok(Self {
            agent,
            buffers,
            batch: Batch::default(),
            rng,
            checkpoint,
            min_transitions: cfg.batch_size,
        })
    }

    /// Stores one transition and counts the environment step.
    pub fn observe(&mut self, t: &Transition) -> Result<(), Error> {
        self.buffers.push(t)?;
        self.agent.count_env_steps(1);
        Ok(())
    }

    /// Puts demonstrations (`gains demos`) into the intervention buffer of a run that has not
    /// stored a transition yet; `false` (nothing changed) for one that has, whose buffers
    /// already hold them. With the online buffer empty the intervention buffer can hold
    /// only demonstrations, so a fill that a crash cut short is started over.
    pub fn prefill(&mut self, records: &Batch) -> Result<bool, Error> {
        let n = records.len() as u64;
        let (online, held) = self.buffers.pushed();
        if online > 0 || held == n {
            return Ok(false);
        }
        self.buffers.intervention.rewind(0)?;
        for i in 0..records.len() {
            self.buffers.intervention.push(&records.row(i))?;
        }
        Ok(true)
    }

    /// IBRL's BC pre-training on the intervention buffer alone (the demonstrations, before
    /// the first environment step): the `ibrl.bc_pretrain_steps` it has not done yet, so
    /// [`Learner::train_step`] goes straight to RL updates. `on_step` gets the BC update
    /// count and loss after each (a process keeps its heartbeat going). Returns the updates
    /// done; 0 for a method that does not pre-train or an empty intervention buffer.
    pub fn pretrain_bc(&mut self, mut on_step: impl FnMut(u64, f32)) -> Result<u64, Error> {
        let cfg = self.agent.config();
        let (steps, size) = (cfg.method.algorithm().pretrain_steps(cfg), cfg.batch_size);
        let mut done = 0;
        while !self.buffers.intervention.is_empty() && self.agent.counters().bc_updates < steps {
            self.buffers
                .sample_intervention(&mut self.rng, size, &mut self.batch)?;
            let loss = self.agent.bc_update(&self.batch)?;
            done += 1;
            on_step(self.agent.counters().bc_updates, loss);
        }
        Ok(done)
    }

    /// One update on a fresh 50/50 batch, or `None` while the buffers are too small. IBRL
    /// first spends `ibrl.bc_pretrain_steps` steps cloning its BC policy (stats are then the
    /// default but for `actor_loss`, which holds the BC loss).
    pub fn train_step(&mut self) -> Result<Option<UpdateStats>, Error> {
        let have = self.buffers.online.len();
        if have < self.min_transitions.max(1) {
            return Ok(None);
        }
        let cfg = self.agent.config();
        let size = cfg.batch_size;
        let pretrain =
            self.agent.counters().bc_updates < cfg.method.algorithm().pretrain_steps(cfg);
        self.buffers.sample(&mut self.rng, size, &mut self.batch)?;
        if pretrain {
            let loss = self.agent.bc_update(&self.batch)?;
            return Ok(Some(UpdateStats {
                actor_loss: loss,
                ..Default::default()
            }));
        }
        Ok(Some(self.agent.update(&self.batch)?))
    }

    /// The batch sampler's random state, so a resumed in-process run continues the same
    /// stream.
    pub fn sampler_state(&self) -> crate::rngstate::RngState {
        crate::rngstate::RngState::of(&self.rng)
    }

    /// Restores [`Learner::sampler_state`]; `false` (nothing changed) for a malformed state.
    pub fn set_sampler_state(&mut self, s: &crate::rngstate::RngState) -> bool {
        s.restore().map(|r| self.rng = r).is_some()
    }

    /// Writes `checkpoints/latest.safetensors` (atomically).
    pub fn checkpoint(&self) -> Result<(), Error> {
        self.agent.save(&self.checkpoint)
    }

    pub fn checkpoint_path(&self) -> &Path {
        &self.checkpoint
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Mode;

    #[test]
    fn a_restarted_learner_resumes_buffers_counters_and_weights() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = AgentConfig {
            hidden: 16,
            batch_size: 8,
            online_capacity: 100,
            intervention_capacity: 100,
            ..Default::default()
        };
        let obs = vec![0.2f32; cfg.obs_dim];
        let eval = {
            let mut l = Learner::open(dir.path(), &cfg).unwrap();
            for i in 0..20 {
                let d = l.agent.act(&obs, Mode::Explore).unwrap();
                let flags = if i % 4 == 0 {
                    crate::flags::INTERVENTION
                } else {
                    0
                };
                let t = Transition {
                    obs: &obs,
                    action: &d.action,
                    gripper: d.gripper.unwrap_or(0),
                    reward: 1.0,
                    done: false,
                    next_obs: &obs,
                    flags,
                };
                l.observe(&t).unwrap();
                l.train_step().unwrap();
            }
            l.checkpoint().unwrap();
            l.agent.act(&obs, Mode::Eval).unwrap()
        }; // dropped as a crash would
        let mut l = Learner::open(dir.path(), &cfg).unwrap();
        assert_eq!(l.buffers.online.len(), 20);
        assert_eq!(l.buffers.intervention.len(), 5);
        assert_eq!(l.agent.counters().env_steps, 20);
        assert_eq!(l.agent.counters().updates, 13); // from the 8th transition on
        assert_eq!(l.agent.act(&obs, Mode::Eval).unwrap(), eval);
        assert!(l.train_step().unwrap().is_some());
        // IBRL pre-trains its BC policy before the first RL update.
        let ibrl = AgentConfig {
            method: crate::Method::Ibrl,
            ibrl: crate::config::IbrlConfig {
                bc_pretrain_steps: 3,
            },
            ..cfg.clone()
        };
        let dir2 = tempfile::tempdir().unwrap();
        let mut li = Learner::open(dir2.path(), &ibrl).unwrap();
        for _ in 0..8 {
            let t = Transition {
                obs: &obs,
                action: &[0.1; 6],
                gripper: 0,
                reward: 0.0,
                done: false,
                next_obs: &obs,
                flags: crate::flags::INTERVENTION,
            };
            li.observe(&t).unwrap();
        }
        for _ in 0..5 {
            li.train_step().unwrap().unwrap();
        }
        assert_eq!(
            (li.agent.counters().bc_updates, li.agent.counters().updates),
            (3, 2)
        );
        // With demonstrations, the pre-training happens on them alone, before any env step.
        let dir3 = tempfile::tempdir().unwrap();
        let mut ld = Learner::open(dir3.path(), &ibrl).unwrap();
        let mut demos = Batch::default();
        for i in 0..10 {
            demos.push(&Transition {
                obs: &obs,
                action: &[0.3; 6],
                gripper: 1,
                reward: if i == 9 { 10.0 } else { 0.0 },
                done: i == 9,
                next_obs: &obs,
                flags: crate::flags::DEMO | crate::flags::INTERVENTION,
            });
        }
        assert!(ld.prefill(&demos).unwrap());
        assert!(!ld.prefill(&demos).unwrap(), "filled twice");
        assert_eq!(ld.buffers.pushed(), (0, 10));
        let mut seen = Vec::new();
        assert_eq!(ld.pretrain_bc(|u, _| seen.push(u)).unwrap(), 3);
        assert_eq!(seen, [1, 2, 3]);
        assert_eq!(ld.agent.counters().env_steps, 0);
        assert_eq!(ld.pretrain_bc(|_, _| {}).unwrap(), 0, "pre-trained twice");
        // The first update after the pre-training is an RL one.
        for _ in 0..8 {
            ld.observe(&Transition {
                obs: &obs,
                action: &[0.1; 6],
                gripper: 0,
                reward: 0.0,
                done: false,
                next_obs: &obs,
                flags: 0,
            })
            .unwrap();
        }
        ld.train_step().unwrap().unwrap();
        assert_eq!(
            (ld.agent.counters().bc_updates, ld.agent.counters().updates),
            (3, 1)
        );
        // A run that has stored transitions keeps its buffers as they are.
        assert!(!ld.prefill(&demos).unwrap());
        assert_eq!(ld.buffers.pushed(), (8, 10));
        // Another config's checkpoint is refused rather than silently replaced.
        let other = AgentConfig { hidden: 32, ..cfg };
        assert!(Learner::open(dir.path(), &other).is_err());
    }
}
