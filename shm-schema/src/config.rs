//! The run's configuration: one TOML file (`<run>/config.toml`) that the supervisor resolves
//! (defaults from the paper, then `--config FILE`, then flags) and every process reads.
//! Unknown keys are an error, so a typo never silently falls back to a default.

use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// The simulator waits for each command: reproducible, as fast as the machine allows.
    #[default]
    Lockstep,
    /// Fixed control rate with deadlines (humans, robots).
    Realtime,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum WeightSwap {
    /// Swap in new weights at the next step boundary after they arrive.
    #[default]
    Step,
    /// Only at episode ends (LeRobot's behaviour).
    Episode,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Service prefix of this run (unique per run; letters, digits, '-', '_').
    pub prefix: String,
    /// Numeric run id carried in every message.
    pub run_id: u64,
    pub task: String,
    pub method: String,
    pub seed: u64,
    /// Environment steps to train for.
    pub steps: u64,
    pub mode: Mode,
    /// sparse | sparse-time-penalty | dense
    pub reward: String,
    /// How widely resets scatter the objects: standard (the paper's benchmark) | wide.
    pub spread: String,
    /// Disturbances in training episodes.
    pub disturb: bool,
    /// Benchmarks: simhost records each control step's round trip (frame published →
    /// vetted command received) into `<run>/latency_loop.bin`, the actor each weight
    /// version's publish → swap latency into `<run>/latency_weights.bin` and its part of
    /// each round trip into `<run>/latency_actor.bin` (`actor::STAGES` values per decided
    /// frame) (little-endian u64 nanoseconds, preallocated, written at stop).
    pub record_latency: bool,
    /// Episode length override (steps; 0 = the task's). Long episodes are for people
    /// practising with a device and for tests of the devices.
    pub episode_len: u32,
    /// N_interv override (segments per episode; 0 = the task's).
    pub n_interv: u32,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            prefix: "run".into(),
            run_id: 1,
            task: "pick-cube".into(),
            method: "gains".into(),
            seed: 1,
            steps: 5000,
            mode: Mode::Lockstep,
            reward: "sparse".into(),
            spread: "standard".into(),
            disturb: false,
            record_latency: false,
            episode_len: 0,
            n_interv: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorSection {
    pub weight_swap: WeightSwap,
    /// Lockstep only: wait before acting while the learner is more than this many updates
    /// behind `utd × stored transitions` (0 = never wait). Keeps the update-to-data ratio of
    /// a lockstep run independent of machine speed, so runs are comparable.
    pub max_update_lag: u64,
}

impl Default for ActorSection {
    fn default() -> Self {
        Self {
            weight_swap: WeightSwap::Step,
            max_update_lag: 50,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// Updates per stored transition.
    pub utd: u32,
    /// Transitions stored before the first update.
    pub warmup: u64,
    /// Publish weights every this many updates.
    pub publish_every: u64,
    /// Write a checkpoint every this many updates (and at shutdown).
    pub checkpoint_every: u64,
    /// Keep a copy of the policy every this many environment steps
    /// (`checkpoints/step_<N>.safetensors`, for the learning curve; 0 = none).
    pub snapshot_every_steps: u64,
    /// Fit the observation normalisation to the warm-up transitions (then written into
    /// `[agent]` of the run's config.toml and sent with the weights).
    pub obs_norm: bool,
    /// Demonstrations (`gains demos`) the learner puts into the intervention buffer before
    /// the first step; IBRL pre-trains its BC policy on them, and the observation
    /// normalisation is fitted to them instead of the warm-up.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demos: Option<std::path::PathBuf>,
}

impl Default for LearnerSection {
    fn default() -> Self {
        Self {
            // Measured on Pick-Cube in-process: 2 learns faster per env step than 1.
            utd: 2,
            warmup: 500,
            publish_every: 10,
            checkpoint_every: 500,
            snapshot_every_steps: 1000,
            obs_norm: true,
            demos: None,
        }
    }
}

impl TeleopSection {
    /// No operator: nobody can intervene or request anything, so in lockstep the control
    /// path skips teleop (simhost wakes the actor, which answers without its message).
    pub fn has_operator(&self) -> bool {
        self.operator != "none"
    }

    /// Whether this operator can reset a latched e-stop: only a person at a keyboard or
    /// gamepad. The rule, the simulated people and `none` never send `RESET`, so an e-stop
    /// latched under them holds the plant for good.
    pub fn can_reset_e_stop(&self) -> bool {
        matches!(self.operator.as_str(), "keyboard" | "gamepad")
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeleopSection {
    /// Who decides when to intervene: rule | none | sim-ideal | sim-consistent |
    /// sim-inconsistent | keyboard | gamepad.
    pub operator: String,
    /// Rule: steps without a new best progress before the expert takes over.
    pub patience: u32,
    /// Rule: steps the expert keeps control.
    pub hold: u32,
    /// What the intervention does: `expert` (the task's expert, the HIL-RM protocol) or
    /// `device` (the device's own end-effector deltas, as on a real robot).
    pub action_source: String,
    /// Gamepad: `hold` (intervene while the button is held) or `toggle`.
    pub gamepad_mode: String,
    /// Gamepad / keyboard deltas: fraction of the full action per step at full deflection.
    pub device_gain: f32,
    /// Gamepad stick dead zone (fraction of full deflection).
    pub deadzone: f32,
    /// Simulated operators: parameters that replace the preset's (unset = the preset's).
    pub sim: SimOperatorOverrides,
}

/// Optional overrides of a simulated operator preset (see `teleop::operator`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimOperatorOverrides {
    pub stall_steps: Option<u32>,
    pub delay_median_s: Option<f64>,
    pub delay_sigma: Option<f64>,
    pub delay_judge_s: Option<f64>,
    pub lapse_p: Option<f64>,
    pub lapse_min_s: Option<f64>,
    pub lapse_max_s: Option<f64>,
    pub min_hold: Option<u32>,
    pub max_hold: Option<u32>,
    /// Progress above the policy's best at which the expert counts as having recovered.
    pub recover_gain: Option<f32>,
    /// A step heading where the expert heads (cosine at least this) is no stall; above 1: off.
    pub follow_cos: Option<f32>,
}

impl Default for TeleopSection {
    fn default() -> Self {
        Self {
            operator: "rule".into(),
            patience: 5,
            hold: 10,
            action_source: "expert".into(),
            gamepad_mode: "hold".into(),
            device_gain: 1.0,
            deadzone: 0.15,
            sim: SimOperatorOverrides::default(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WatchdogSection {
    /// Real-time: how long after a frame the command may come (ms; 0 = half a control
    /// period, so the watchdog's hold reaches the plant before its next tick).
    pub deadline_ms: u64,
    /// Real-time: consecutive missed deadlines that latch an e-stop.
    pub estop_after_misses: u32,
    /// A process whose heartbeat is older than this is reported lost.
    pub heartbeat_timeout_ms: u64,
}

impl Default for WatchdogSection {
    fn default() -> Self {
        Self {
            deadline_ms: 0,
            estop_after_misses: 5,
            heartbeat_timeout_ms: 3000,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// Restarts allowed per process within `restart_window_s`; one more stops the run.
    pub max_restarts: u32,
    pub restart_window_s: u64,
    /// First restart delay; doubles per restart in the window.
    pub backoff_ms: u64,
    /// Evaluation trials after training (0 = none).
    pub eval_trials: u32,
    /// Evaluation trials per learning-curve snapshot after training (0 = no curve).
    pub curve_trials: u32,
    /// Niceness of the learner process (0..=19): the control path then preempts it on a
    /// shared core instead of waiting for its time slice.
    pub learner_nice: i32,
    /// Where the processes run: `auto` (split in real-time mode, shared in lockstep),
    /// `shared` (the kernel places every process anywhere) or `split` (control path and
    /// learner pinned to disjoint CPUs).
    pub cpu_placement: CpuPlacement,
    /// Split placement: CPUs of simhost, actor, teleop and watchdog (empty = the last CPU
    /// the supervisor may use). One core for the whole chain turns each of its wake-ups into
    /// a local context switch instead of an inter-processor wake-up of an idle vCPU.
    pub control_cpus: Vec<usize>,
    /// Split placement: CPUs of the learner (empty = every allowed CPU not in
    /// `control_cpus`).
    pub learner_cpus: Vec<usize>,
    /// Progress watch: a run whose environment steps do not advance, or one of whose
    /// processes sends no heartbeat, for this long while every process is alive is stopped
    /// as stuck, naming the role (s; 0 = never). A restart starts the clock again.
    pub stall_s: u64,
    /// Progress watch: the learner taking no transitions while the actor has some for it,
    /// or the actor holding a lockstep step for the learner's updates
    /// (`actor.max_update_lag`), for this long stops the run (s; 0 = never). Generous: a
    /// healthy learner may be slow (IBRL's BC pre-training makes no RL updates).
    pub learner_stall_s: u64,
}

/// Process placement on CPUs (`[supervisor] cpu_placement`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CpuPlacement {
    #[default]
    Auto,
    Shared,
    Split,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self {
            max_restarts: 3,
            restart_window_s: 60,
            backoff_ms: 200,
            eval_trials: 100,
            curve_trials: 20,
            learner_nice: 10,
            cpu_placement: CpuPlacement::Auto,
            control_cpus: Vec::new(),
            learner_cpus: Vec::new(),
            stall_s: 300,
            learner_stall_s: 600,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub actor: ActorSection,
    pub learner: LearnerSection,
    pub teleop: TeleopSection,
    pub watchdog: WatchdogSection,
    pub supervisor: SupervisorSection,
    /// `agents::AgentConfig`, resolved for the task by the supervisor.
    pub agent: toml::Table,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Parse { path: String, msg: String },
}

impl RunConfig {
    /// Whom simhost wakes with a new frame, the one definition of the step's wake-up chain
    /// (docs/runtime.md, "One lockstep step: who wakes whom"). Real time: every reader (the watchdog times the deadline from the
    /// frame's arrival). Lockstep: only the next role of the chain, teleop, which wakes the
    /// actor; without an operator the actor, which answers without teleop's message and
    /// wakes teleop after its answer is out.
    pub fn frame_readers(&self) -> &'static [crate::Role] {
        use crate::Role;
        match (self.run.mode, self.teleop.has_operator()) {
            (Mode::Realtime, _) => &[Role::Teleop, Role::Actor, Role::Watchdog],
            (Mode::Lockstep, true) => &[Role::Teleop],
            (Mode::Lockstep, false) => &[Role::Actor],
        }
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text).map_err(|msg| ConfigError::Parse {
            path: path.display().to_string(),
            msg,
        })
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_unknown_keys() {
        let c = RunConfig::default();
        assert_eq!(RunConfig::parse(&c.to_toml()).unwrap(), c);
        let err = RunConfig::parse("[learner]\nutdd = 3\n").unwrap_err();
        assert!(err.contains("utdd"), "{err}");
        let err = RunConfig::parse("[run]\nmode = \"fast\"\n").unwrap_err();
        assert!(err.contains("fast") || err.contains("variant"), "{err}");
        // Files written before a key existed keep working.
        let c = RunConfig::parse("[run]\nsteps = 7\n").unwrap();
        assert!(!c.run.record_latency);
        assert!(
            RunConfig::parse("[run]\nrecord_latency = true\n")
                .unwrap()
                .run
                .record_latency
        );
    }
}
