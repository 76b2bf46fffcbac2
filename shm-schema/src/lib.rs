//! Every type that crosses a `gains` process boundary, the names and QoS of the channels,
//! and the schema check made when a service is opened. The single source of truth for the
//! five processes of `DESIGN.md` (simhost, actor, learner, teleop, watchdog).
//!
//! All payloads are `#[repr(C)]`, fixed capacity, `ZeroCopySend` and bytemuck `Pod`, and
//! carry a [`StepId`] (run, episode, step). Every service is created with the attribute
//! `schema = <layout hash>`; opening one made by a binary with another layout fails with
//! [`SchemaError::Mismatch`] naming both versions.
//!
//! One lockstep control step (every frame gets exactly one command):
//!
//! ```text
//! simhost --Frame(e,t)--> actor, teleop, watchdog
//! teleop  --Intervention(e,t)--> actor, watchdog
//! actor   --ActionMsg(e,t)--> watchdog          (policy and intervention action, source)
//! watchdog --Command(e,t)--> simhost            (apply / hold / terminate / reset)
//! simhost steps, publishes Frame(e,t+1) echoing what it applied
//! ```
//!
//! A frame with [`frame::DONE`] (success or time limit) is answered with a `Reset` command;
//! the episode end decided by the watchdog (`Terminate`) is reported on the first frame of
//! the next episode ([`Frame::prev_end`]), so the actor can close its held-back transition.
//!
//! ```
//! use shm_schema::{Bus, Channel, Frame};
//! use iceoryx2::prelude::*;
//! let bus = Bus::<local::Service>::new("doc-example", "demo").unwrap();
//! let publisher = bus.publisher::<Frame>(Channel::Frame).unwrap();
//! let subscriber = bus.subscriber::<Frame>(Channel::Frame).unwrap();
//! let mut f = Frame::zeroed();
//! f.id.step = 7;
//! publisher.send_copy(f).unwrap();
//! assert_eq!(subscriber.receive().unwrap().unwrap().id.step, 7);
//! ```

pub mod config;
pub mod counters;
pub mod iox;
pub mod process;
pub mod service;
pub use counters::{
    ActorCounters, LearnerCounters, RoleCounters, SimhostCounters, TeleopCounters,
    WatchdogCounters, counter_levels, counter_names,
};
pub use service::Ipc;

use std::time::Duration;

use bytemuck::{Pod, Zeroable};
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

/// Bumped by hand when a message's meaning changes without its layout changing.
pub const SCHEMA_VERSION: u32 = 2;
/// Largest policy observation of any HIL-RM task (state mode), padded.
pub const MAX_OBS: usize = 64;
/// Largest action (continuous + one discrete component).
pub const MAX_ACT: usize = 8;
/// Largest weight blob (actor + 2 critics + gripper critic at 256 hidden units is ~1.3 MB).
pub const MAX_WEIGHTS: usize = 1 << 20;

/// (run, episode, step): which control step a message belongs to.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
pub struct StepId {
    pub run: u64,
    pub episode: u64,
    pub step: u32,
    pub _pad: u32,
}

impl StepId {
    pub fn same_step(&self, other: &StepId) -> bool {
        self.run == other.run && self.episode == other.episode && self.step == other.step
    }
}

/// Safety facts of one control step, measured over all its physics substeps. simhost reports
/// them; the watchdog judges them.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable, ZeroCopySend)]
pub struct Facts {
    /// max_i |qd_i| / limit_i over the step.
    pub joint_vel_ratio: f64,
    /// Peak TCP linear speed (m/s).
    pub tcp_speed: f64,
    pub tcp_min: [f64; 3],
    pub tcp_max: [f64; 3],
    pub joint_vel_worst: i32,
    pub self_collision: u32,
    pub collision_pair: [i32; 2],
}

/// Bits of [`Frame::flags`].
pub mod frame {
    /// First frame of an episode (after reset).
    pub const FIRST: u32 = 1;
    /// The task reports success at this state.
    pub const SUCCESS: u32 = 1 << 1;
    /// The episode reached its length limit.
    pub const TRUNCATED: u32 = 1 << 2;
    /// Success or truncation: the next command resets.
    pub const DONE: u32 = 1 << 3;
    /// A disturbance changed the applied action of the step that led here.
    pub const DISTURBED: u32 = 1 << 4;
    /// The plant held instead of applying a new command (real-time: none arrived in time).
    pub const HELD: u32 = 1 << 5;
}

/// A `#[repr(u32)]` enum with explicit discriminants and `try_from_u32`, the inverse of
/// `as u32`, generated from the same list (the two cannot drift apart).
macro_rules! u32_enum {
    ($(#[$m:meta])* $vis:vis enum $name:ident {
        $($(#[$vm:meta])* $var:ident = $val:literal),+ $(,)?
    }) => {
        $(#[$m])*
        #[repr(u32)]
        $vis enum $name {
            $($(#[$vm])* $var = $val),+
        }
        impl $name {
            /// The variant whose `as u32` is `v`.
            pub fn try_from_u32(v: u32) -> Option<Self> {
                match v {
                    $($val => Some(Self::$var),)+
                    _ => None,
                }
            }
        }
    };
}

u32_enum! {
/// How an episode ended ([`Frame::prev_end`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeEnd {
    None = 0,
    /// The task's success, or the operator's mark ([`Frame::prev_reason`] is
    /// [`Reason::OperatorSuccess`]).
    Success = 1,
    /// The length limit, or the operator's reset request ([`Reason::OperatorReset`]): not
    /// terminal, the value of the last state is bootstrapped.
    Truncated = 2,
    /// The watchdog terminated it; [`Frame::prev_reason`] holds the [`Reason`].
    Terminated = 3,
}
}

impl EpisodeEnd {
    /// Unknown values read as `None` (a frame of a newer schema still parses).
    pub fn from_u32(v: u32) -> Self {
        Self::try_from_u32(v).unwrap_or(Self::None)
    }
}

u32_enum! {
/// Who produced an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    None = 0,
    Policy = 1,
    Intervention = 2,
    /// The watchdog's hold (zero motion, gripper unchanged).
    Hold = 3,
}
}

impl Source {
    pub fn from_u32(v: u32) -> Self {
        Self::try_from_u32(v).unwrap_or(Self::None)
    }
}

u32_enum! {
/// Why the watchdog vetoed, held, terminated or refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reason {
    None = 0,
    WorkspaceExit = 1,
    JointVelocity = 2,
    TcpVelocity = 3,
    SelfCollision = 4,
    NonFiniteAction = 5,
    OutOfRangeAction = 6,
    WrongActionLength = 7,
    SegmentLimit = 8,
    MissedDeadline = 9,
    HeartbeatLost = 10,
    EStop = 11,
    Operator = 12,
    /// The operator marked the episode a success (`intervention::MARK_SUCCESS`).
    OperatorSuccess = 13,
    /// The operator marked the episode a failure (`intervention::MARK_FAILURE`).
    OperatorFailure = 14,
    /// The operator asked for a new episode (`intervention::RESET`, no fault latched).
    OperatorReset = 15,
}
}

impl Reason {
    pub fn from_u32(v: u32) -> Self {
        Self::try_from_u32(v).unwrap_or(Self::None)
    }

    pub fn name(self) -> &'static str {
        use Reason::*;
        match self {
            None => "none",
            WorkspaceExit => "workspace_exit",
            JointVelocity => "joint_velocity",
            TcpVelocity => "tcp_velocity",
            SelfCollision => "self_collision",
            NonFiniteAction => "non_finite_action",
            OutOfRangeAction => "out_of_range_action",
            WrongActionLength => "wrong_action_length",
            SegmentLimit => "segment_limit",
            MissedDeadline => "missed_deadline",
            HeartbeatLost => "heartbeat_lost",
            EStop => "e_stop",
            Operator => "operator",
            OperatorSuccess => "operator_success",
            OperatorFailure => "operator_failure",
            OperatorReset => "operator_reset",
        }
    }

    /// How an episode ended by `Verdict::Terminate` with this reason is reported on the next
    /// `FIRST` frame: an operator's success mark counts as a success and a reset request as a
    /// truncation (the episode could have gone on); everything else as terminated.
    pub fn terminated_as(self) -> EpisodeEnd {
        match self {
            Reason::OperatorSuccess => EpisodeEnd::Success,
            Reason::OperatorReset => EpisodeEnd::Truncated,
            _ => EpisodeEnd::Terminated,
        }
    }

    /// A safety violation of the plant (ends the episode with the -1 penalty).
    pub fn is_violation(self) -> bool {
        matches!(
            self,
            Reason::WorkspaceExit
                | Reason::JointVelocity
                | Reason::TcpVelocity
                | Reason::SelfCollision
        )
    }
}

/// simhost → actor, teleop, watchdog (latest value). The state reached at `id.step`, the
/// echo of the command that led here, and the step's safety facts.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct Frame {
    pub id: StepId,
    /// CLOCK_MONOTONIC ns at publish (latency measurements).
    pub publish_ns: u64,
    /// Policy observation (the task's full state-mode observation, privileged part included).
    pub obs: [f32; MAX_OBS],
    /// The action applied to reach this state (after any disturbance).
    pub applied: [f32; MAX_ACT],
    pub facts: Facts,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// Task reward of the step that led here (success / dense / time penalty); the violation
    /// penalty is the watchdog's, not included.
    pub reward: f32,
    pub dense_reward: f32,
    pub flags: u32,
    /// [`Source`] of the applied command.
    pub applied_source: u32,
    /// On a `FIRST` frame: how the previous episode ended ([`EpisodeEnd`]) and why.
    pub prev_end: u32,
    pub prev_reason: u32,
    /// Segments the task allows per episode (N_interv).
    pub n_interv: u32,
    pub episode_len: u32,
}

impl Frame {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
    pub fn obs(&self) -> &[f32] {
        &self.obs[..self.obs_dim as usize]
    }
    pub fn has(&self, bit: u32) -> bool {
        self.flags & bit != 0
    }
}

/// teleop → actor, watchdog: the operator's state for `id.step`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct Intervention {
    pub id: StepId,
    pub action: [f32; MAX_ACT],
    pub active: u32,
    pub operator: u32,
    /// Segments this operator has started in the episode.
    pub segments: u32,
    /// Bits of [`intervention`].
    pub requests: u32,
}

/// Bits of [`Intervention::requests`] (keyboard / gamepad). The marks and the reset end the
/// episode named by the message's id (the watchdog's `Terminate` with
/// `Reason::OperatorSuccess` / `OperatorFailure` / `OperatorReset`); a request for an episode
/// that has already ended is dropped.
pub mod intervention {
    pub const MARK_SUCCESS: u32 = 1;
    pub const MARK_FAILURE: u32 = 1 << 1;
    pub const RESET: u32 = 1 << 2;
    pub const E_STOP: u32 = 1 << 3;
}

impl Intervention {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

/// actor → watchdog: the step's actions. The policy's is always present (the watchdog falls
/// back to it when it refuses an intervention segment).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct ActionMsg {
    pub id: StepId,
    pub frame_publish_ns: u64,
    pub weights_version: u64,
    pub policy: [f32; MAX_ACT],
    pub intervention: [f32; MAX_ACT],
    pub dim: u32,
    /// [`Source`] the actor wants applied; `None` on a `DONE` frame (acknowledge, reset).
    pub source: u32,
}

impl ActionMsg {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

u32_enum! {
/// What the watchdog tells simhost to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Apply = 1,
    Hold = 2,
    /// End the episode now (safety violation, operator, e-stop), then reset.
    Terminate = 3,
    /// The frame was `DONE`: start the next episode.
    Reset = 4,
    /// Latched fault: hold and stop stepping until an explicit reset.
    EStop = 5,
}
}

impl Verdict {
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::try_from_u32(v)
    }
}

/// watchdog → simhost: the vetted command for frame `id`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct Command {
    pub id: StepId,
    pub frame_publish_ns: u64,
    pub action: [f32; MAX_ACT],
    pub verdict: u32,
    pub source: u32,
    pub reason: u32,
    pub dim: u32,
}

impl Command {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

/// actor → learner, lossless. One stored transition (continuous action + discrete part).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct TransitionMsg {
    pub id: StepId,
    /// Per-actor sequence number from 0: the learner counts gaps.
    pub seq: u64,
    pub obs: [f32; MAX_OBS],
    pub next_obs: [f32; MAX_OBS],
    pub action: [f32; MAX_ACT],
    pub obs_dim: u32,
    pub act_dim: u32,
    pub gripper: u32,
    pub reward: f32,
    pub done: u32,
    /// `agents::flags` bits (intervention, pre-intervention, violation, success, ...).
    pub flags: u32,
}

impl TransitionMsg {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

/// User header of the weights blob (`[f32]` payload, latest value).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, ZeroCopySend)]
pub struct WeightsHeader {
    pub run: u64,
    /// Strictly increasing per learner lifetime and across restarts (= updates done).
    pub version: u64,
    pub env_steps: u64,
    pub publish_ns: u64,
    pub len: u64,
}

u32_enum! {
/// Kinds of [`Event`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    EpisodeStart = 1,
    EpisodeEnd = 2,
    Violation = 3,
    Veto = 4,
    SegmentRefused = 5,
    Hold = 6,
    EStop = 7,
    FaultReset = 8,
    HeartbeatLost = 9,
}
}

impl EventKind {
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::try_from_u32(v)
    }
}

/// watchdog → all: episode and safety events.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct Event {
    pub id: StepId,
    pub t_ns: u64,
    /// Running count of this kind of event in the run.
    pub count: u64,
    pub kind: u32,
    pub reason: u32,
    /// For `EpisodeEnd`: an [`EpisodeEnd`] code; for `HeartbeatLost`: the [`Role`].
    pub detail: u32,
    pub _pad: u32,
}

impl Event {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

/// The processes of a run.
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    Simhost = 0,
    Actor = 1,
    Learner = 2,
    Teleop = 3,
    Watchdog = 4,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Simhost,
        Role::Actor,
        Role::Learner,
        Role::Teleop,
        Role::Watchdog,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Role::Simhost => "simhost",
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Teleop => "teleop",
            Role::Watchdog => "watchdog",
        }
    }
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.get(v as usize).copied()
    }
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|r| r.name() == s)
    }
}

/// all → watchdog (and `gains status`): liveness plus the role's counters.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, ZeroCopySend)]
pub struct Heartbeat {
    pub run: u64,
    pub seq: u64,
    pub t_ns: u64,
    /// Role-specific counters: read and written as the role's [`RoleCounters`] struct
    /// ([`Heartbeat::counters_of`], [`counters`]).
    pub counters: [u64; counters::HEARTBEAT_COUNTERS],
    pub role: u32,
    pub pid: u32,
}

impl Heartbeat {
    pub fn zeroed() -> Self {
        Zeroable::zeroed()
    }
}

/// The channels of `DESIGN.md` and their QoS.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Frame,
    Action,
    Command,
    Intervention,
    Transition,
    Weights,
    Events,
    Heartbeat,
}

/// Quality of service of a channel: the contract, in one place.
#[derive(Clone, Copy, Debug)]
pub struct Qos {
    /// Samples a late subscriber gets on connect.
    pub history: usize,
    /// Samples queued per subscriber.
    pub buffer: usize,
    /// true: the newest overwrites the oldest (latest value); false: the publisher waits
    /// (lossless with backpressure).
    pub overflow: bool,
    pub max_publishers: usize,
    pub max_subscribers: usize,
}

impl Channel {
    pub const ALL: [Channel; 8] = [
        Channel::Frame,
        Channel::Action,
        Channel::Command,
        Channel::Intervention,
        Channel::Transition,
        Channel::Weights,
        Channel::Events,
        Channel::Heartbeat,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Channel::Frame => "frame",
            Channel::Action => "action",
            Channel::Command => "command",
            Channel::Intervention => "intervention",
            Channel::Transition => "transition",
            Channel::Weights => "weights",
            Channel::Events => "events",
            Channel::Heartbeat => "heartbeat",
        }
    }

    pub fn qos(self) -> Qos {
        let latest = Qos {
            history: 1,
            buffer: 1,
            overflow: true,
            max_publishers: 2,
            max_subscribers: 8,
        };
        match self {
            // Latest value: a late joiner gets the newest at once, stale ones are overwritten.
            Channel::Frame | Channel::Weights => latest,
            // Per step, in order; the reader is waiting for exactly this one.
            Channel::Action | Channel::Command | Channel::Intervention => Qos {
                history: 0,
                buffer: 4,
                ..latest
            },
            // Lossless: a full queue makes the actor wait (counted), never drops.
            Channel::Transition => Qos {
                history: 0,
                buffer: 4096,
                overflow: false,
                ..latest
            },
            // Lossless, with room for bursts; heartbeats from every process.
            Channel::Events => Qos {
                history: 0,
                buffer: 256,
                overflow: false,
                max_publishers: 2,
                max_subscribers: 16,
            },
            Channel::Heartbeat => Qos {
                history: 0,
                buffer: 64,
                overflow: true,
                max_publishers: 8,
                max_subscribers: 4,
            },
        }
    }
}

/// FNV-1a over the schema version and every message's size, alignment and field offsets:
/// two binaries agree on it exactly when they agree on the wire layout.
pub const fn layout_hash() -> u64 {
    use core::mem::{align_of, offset_of, size_of};
    const fn mix(h: u64, v: u64) -> u64 {
        let mut h = h;
        let mut i = 0;
        while i < 8 {
            h ^= (v >> (i * 8)) & 0xff;
            h = h.wrapping_mul(0x100_0000_01b3);
            i += 1;
        }
        h
    }
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    h = mix(h, SCHEMA_VERSION as u64);
    h = mix(h, MAX_OBS as u64);
    h = mix(h, MAX_ACT as u64);
    macro_rules! ty {
        ($t:ty; $($f:ident),*) => {
            h = mix(h, size_of::<$t>() as u64);
            h = mix(h, align_of::<$t>() as u64);
            $( h = mix(h, offset_of!($t, $f) as u64); )*
        };
    }
    ty!(StepId; run, episode, step);
    ty!(Facts; joint_vel_ratio, tcp_speed, tcp_min, tcp_max, joint_vel_worst, self_collision, collision_pair);
    ty!(Frame; id, publish_ns, obs, applied, facts, obs_dim, act_dim, reward, dense_reward, flags,
        applied_source, prev_end, prev_reason, n_interv, episode_len);
    ty!(Intervention; id, action, active, operator, segments, requests);
    ty!(ActionMsg; id, frame_publish_ns, weights_version, policy, intervention, dim, source);
    ty!(Command; id, frame_publish_ns, action, verdict, source, reason, dim);
    ty!(TransitionMsg; id, seq, obs, next_obs, action, obs_dim, act_dim, gripper, reward, done, flags);
    ty!(WeightsHeader; run, version, env_steps, publish_ns, len);
    ty!(Event; id, t_ns, count, kind, reason, detail);
    ty!(Heartbeat; run, seq, t_ns, counters, role, pid);
    // What each counter slot means: reordering or resizing a role's counters changes it.
    ty!(SimhostCounters; steps, episodes, holds, successes);
    ty!(ActorCounters; steps, transitions_sent, backpressure_waits, weights_version,
        weight_swaps, intervention_steps, episodes, successes, waiting_on_learner);
    ty!(LearnerCounters; transitions_received, updates, updates_per_s_x100, weights_version,
        checkpoints, seq_gaps, online_len, intervention_len);
    ty!(TeleopCounters; steps, intervention_steps, segments, refused);
    ty!(WatchdogCounters; commands, vetoes, violations, segments_refused, holds,
        missed_deadlines, e_stops, heartbeats_lost, e_stop_latched);
    h
}

/// The schema string stored as the `schema` attribute of every service.
pub fn schema_tag() -> String {
    format!("v{SCHEMA_VERSION}-{:016x}", layout_hash())
}

#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    #[error(
        "service {service} was created with schema {theirs}, this binary speaks {ours}: \
         rebuild every gains process from one source tree (or stop the other run)"
    )]
    Mismatch {
        service: String,
        theirs: String,
        ours: String,
    },
    #[error("invalid run prefix {0:?}: use letters, digits, '-' and '_'")]
    BadPrefix(String),
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// A shared file that is not this user's alone, or damaged (see [`iox`]).
    #[error("{0}")]
    Unsafe(String),
}

fn ipc<E: core::fmt::Debug>(what: &str) -> impl FnOnce(E) -> SchemaError + '_ {
    move |e| SchemaError::Ipc(format!("{what}: {e:?}"))
}

/// CLOCK_MONOTONIC in ns (shared by all processes on the host, unlike `Instant`).
pub fn now_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// This thread's CPU time in nanoseconds (CLOCK_THREAD_CPUTIME_ID): beside [`now_ns`] it
/// tells time spent computing from time spent preempted.
pub fn thread_cpu_ns() -> u64 {
    clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec; both clocks used here exist on Linux.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One process's (or thread's) view of a run's channels: a node, and ports made with each
/// channel's QoS under the run prefix `gains/<prefix>/`.
pub struct Bus<S: Service> {
    pub node: Node<S>,
    prefix: String,
    /// What was repaired before the node could be made (a damaged iceoryx2 management
    /// file, see [`iox`]), for the caller to report.
    repaired: Vec<String>,
}

impl<S: Service> Bus<S> {
    /// `prefix` names the run (two runs, or parallel tests, never share a service);
    /// `node_name` names this process in `Node::list`.
    pub fn new(prefix: &str, node_name: &str) -> Result<Self, SchemaError> {
        if prefix.is_empty()
            || !prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(SchemaError::BadPrefix(prefix.into()));
        }
        set_log_level_from_env_or(LogLevel::Error);
        let name =
            NodeName::new(&format!("gains-{prefix}-{node_name}")).map_err(ipc("node name"))?;
        iox::ensure_root()?;
        let create = || {
            NodeBuilder::new()
                .name(&name)
                .config(iox::config())
                // Signals belong to the process (signal-hook), not to iceoryx2.
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<S>()
        };
        let mut repaired = iox::check_mgmt()?;
        let node = match create() {
            Ok(n) => n,
            Err(e) => {
                // Damaged meanwhile? Repair it and try once more; else say which file it is.
                let fixed = iox::check_mgmt()?;
                let none = fixed.is_empty();
                repaired.extend(fixed);
                match (none, e) {
                    (false, _) => create().map_err(ipc("creating the node"))?,
                    (true, iceoryx2::node::NodeCreationFailure::UnableToGenerateUniqueNodeId) => {
                        let files = iox::mgmt_files();
                        let names = files
                            .iter()
                            .map(|p| p.display().to_string())
                            .collect::<Vec<_>>()
                            .join(" ");
                        return Err(SchemaError::Ipc(format!(
                            "creating the node: UnableToGenerateUniqueNodeId: iceoryx2's \
                             management file ({}) cannot be used; clear it with `rm {}` (no \
                             gains run of yours may be running) and start again",
                            if names.is_empty() {
                                "none found"
                            } else {
                                names.as_str()
                            },
                            if names.is_empty() {
                                format!("{}/{}*", iox::SHM_DIR, iox::file_prefix())
                            } else {
                                names.clone()
                            }
                        )));
                    }
                    (true, e) => return Err(ipc("creating the node")(e)),
                }
            }
        };
        iox::secure_mgmt()?;
        for r in &repaired {
            tracing::warn!("{r}");
        }
        Ok(Self {
            node,
            prefix: prefix.into(),
            repaired,
        })
    }

    /// What had to be repaired before this node could be made (see [`iox`]).
    pub fn repaired(&self) -> &[String] {
        &self.repaired
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    pub fn service_name(&self, what: &str) -> String {
        format!("gains/{}/{}", self.prefix, what)
    }

    /// Created services get `schema = <tag>`; opened ones must have it.
    fn verifier() -> Result<AttributeVerifier, SchemaError> {
        AttributeVerifier::new()
            .require(&key("schema")?, &value(&schema_tag())?)
            .map_err(ipc("attribute"))
    }

    fn check(&self, name: &str, attrs: &AttributeSet) -> Result<(), SchemaError> {
        let ours = schema_tag();
        let mut theirs = None;
        if let Ok(k) = key("schema") {
            attrs.iter_key_values(&k, |v| {
                theirs = Some(v.to_string());
                CallbackProgression::Stop
            });
        }
        match theirs {
            Some(t) if t == ours => Ok(()),
            t => Err(SchemaError::Mismatch {
                service: name.into(),
                theirs: t.unwrap_or_else(|| "<none>".into()),
                ours,
            }),
        }
    }

    /// Opens (or creates) a publish-subscribe channel with the channel's QoS and checks its
    /// schema.
    pub fn pubsub<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        ch: Channel,
    ) -> Result<PubSubFactory<S, T, ()>, SchemaError> {
        let name = self.service_name(ch.name());
        let q = ch.qos();
        let sn = ServiceName::new(&name).map_err(ipc("service name"))?;
        let builder = || {
            self.node
                .service_builder(&sn)
                .publish_subscribe::<T>()
                .history_size(q.history)
                .subscriber_max_buffer_size(q.buffer)
                .enable_safe_overflow(q.overflow)
                .max_publishers(q.max_publishers)
                .max_subscribers(q.max_subscribers)
        };
        match builder().open_or_create_with_attributes(&Self::verifier()?) {
            Ok(f) => Ok(f),
            Err(e) => {
                // Name both versions when the other side speaks another schema.
                if let Ok(f) = builder().open() {
                    self.check(&name, f.attributes())?;
                }
                Err(self.explain(&name, format!("{e:?}")))
            }
        }
    }

    /// A type or QoS mismatch from iceoryx2 is nearly always an old binary: say so.
    fn explain(&self, name: &str, e: String) -> SchemaError {
        if e.contains("Incompatible") {
            SchemaError::Mismatch {
                service: name.into(),
                theirs: format!("<{e}>"),
                ours: schema_tag(),
            }
        } else {
            SchemaError::Ipc(format!("opening {name}: {e}"))
        }
    }

    pub fn publisher<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        ch: Channel,
    ) -> Result<Publisher<S, T, ()>, SchemaError> {
        let f = self.pubsub::<T>(ch)?;
        let mut b = f.publisher_builder();
        if !ch.qos().overflow {
            b = b.backpressure_strategy(BackpressureStrategy::RetryUntilDelivered);
        }
        b.create().map_err(ipc("publisher"))
    }

    pub fn subscriber<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        ch: Channel,
    ) -> Result<Subscriber<S, T, ()>, SchemaError> {
        self.pubsub::<T>(ch)?
            .subscriber_builder()
            .create()
            .map_err(ipc("subscriber"))
    }

    fn weights_factory(&self) -> Result<PubSubFactory<S, [f32], WeightsHeader>, SchemaError> {
        let name = self.service_name(Channel::Weights.name());
        let q = Channel::Weights.qos();
        let sn = ServiceName::new(&name).map_err(ipc("service name"))?;
        let builder = || {
            self.node
                .service_builder(&sn)
                .publish_subscribe::<[f32]>()
                .user_header::<WeightsHeader>()
                .history_size(q.history)
                .subscriber_max_buffer_size(q.buffer)
                .enable_safe_overflow(q.overflow)
                .max_publishers(q.max_publishers)
                .max_subscribers(q.max_subscribers)
        };
        match builder().open_or_create_with_attributes(&Self::verifier()?) {
            Ok(f) => Ok(f),
            Err(e) => {
                // Name both versions when the other side speaks another schema.
                if let Ok(f) = builder().open() {
                    self.check(&name, f.attributes())?;
                }
                Err(self.explain(&name, format!("{e:?}")))
            }
        }
    }

    /// The weights blob publisher (slices up to [`MAX_WEIGHTS`] floats).
    pub fn weights_publisher(&self) -> Result<Publisher<S, [f32], WeightsHeader>, SchemaError> {
        self.weights_factory()?
            .publisher_builder()
            .initial_max_slice_len(MAX_WEIGHTS)
            .create()
            .map_err(ipc("weights publisher"))
    }

    pub fn weights_subscriber(&self) -> Result<Subscriber<S, [f32], WeightsHeader>, SchemaError> {
        self.weights_factory()?
            .subscriber_builder()
            .create()
            .map_err(ipc("weights subscriber"))
    }

    fn wake_service(
        &self,
        role: Role,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, SchemaError> {
        let name = self.service_name(&format!("wake/{}", role.name()));
        let sn = ServiceName::new(&name).map_err(ipc("service name"))?;
        let builder = || {
            self.node
                .service_builder(&sn)
                .event()
                .max_notifiers(16)
                .max_listeners(2)
        };
        match builder().open_or_create_with_attributes(&Self::verifier()?) {
            Ok(f) => Ok(f),
            Err(e) => {
                if let Ok(f) = builder().open() {
                    self.check(&name, f.attributes())?;
                }
                Err(self.explain(&name, format!("{e:?}")))
            }
        }
    }

    /// The role's wake-up: every publisher of a channel the role reads notifies it after
    /// sending, so the role blocks in one place instead of polling.
    pub fn listener(&self, role: Role) -> Result<Listener<S>, SchemaError> {
        self.wake_service(role)?
            .listener_builder()
            .create()
            .map_err(ipc("listener"))
    }

    pub fn notifier(&self, role: Role) -> Result<Notifier<S>, SchemaError> {
        self.wake_service(role)?
            .notifier_builder()
            .create()
            .map_err(ipc("notifier"))
    }
}

fn key(k: &str) -> Result<AttributeKey, SchemaError> {
    AttributeKey::try_from(k).map_err(ipc("attribute key"))
}

fn value(v: &str) -> Result<AttributeValue, SchemaError> {
    AttributeValue::try_from(v).map_err(ipc("attribute value"))
}

/// Waits on a listener for up to `timeout`, draining every pending notification. Returns
/// false on timeout. A signal (the supervisor's SIGINT) ends the wait like a timeout, so the
/// loop sees its stop flag and stops cleanly instead of failing.
pub fn wait<S: Service>(l: &Listener<S>, timeout: Duration) -> Result<bool, SchemaError> {
    use iceoryx2::port::listener::ListenerWaitError;
    let mut got = false;
    match l.timed_wait(|_| got = true, timeout) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(got),
        Err(e) => Err(ipc("waiting")(e)),
    }
}

/// Called right after a notify on the control path: on a control core shared by the chain
/// (split placement) the role just woken runs now, ahead of the caller's bookkeeping
/// (commit fd5ce21: loop p50 under load 247 -> 148 us with the hand-offs; docs/runtime.md,
/// "One lockstep step: who wakes whom"). Elsewhere it costs a syscall.
pub fn hand_off() {
    std::thread::yield_now();
}

/// Removes the shared-memory resources of every dead gains node (a crashed run). Returns how
/// many dead nodes were cleaned.
pub fn clean_stale() -> Result<usize, SchemaError> {
    set_log_level_from_env_or(LogLevel::Error);
    iox::ensure_root()?;
    let mut dead = Vec::new();
    Node::<Ipc>::list(iox::config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("listing nodes"))?;
    let mut n = 0;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            n += 1;
        }
    }
    Ok(n)
}

/// Names of the live (ipc) services of a run, for tests and `gains status`.
pub fn services_of(prefix: &str) -> Result<Vec<String>, SchemaError> {
    set_log_level_from_env_or(LogLevel::Error);
    iox::ensure_root()?;
    let want = format!("gains/{prefix}/");
    let mut out = Vec::new();
    <Ipc as Service>::list(iox::config(), |s| {
        let name = s.static_details.name().to_string();
        if name.starts_with(&want) {
            out.push(name);
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("listing services"))?;
    Ok(out)
}

/// Nodes of a run (alive or dead), by node name, for tests and `gains status`.
pub fn nodes_of(prefix: &str) -> Result<Vec<(String, bool)>, SchemaError> {
    set_log_level_from_env_or(LogLevel::Error);
    iox::ensure_root()?;
    let want = format!("gains-{prefix}-");
    let mut out = Vec::new();
    Node::<Ipc>::list(iox::config(), |state| {
        match &state {
            NodeState::Alive(v) => {
                if let Some(d) = v.details()
                    && d.name().as_str().starts_with(&want)
                {
                    out.push((d.name().as_str().to_string(), true));
                }
            }
            NodeState::Dead(v) => {
                if let Some(d) = v.details()
                    && d.name().as_str().starts_with(&want)
                {
                    out.push((d.name().as_str().to_string(), false));
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("listing nodes"))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn u32_codes_round_trip_and_unknown_codes_are_refused() {
        for r in [Reason::None, Reason::JointVelocity, Reason::OperatorReset] {
            assert_eq!(Reason::from_u32(r as u32), r);
        }
        assert_eq!(Reason::from_u32(99), Reason::None);
        assert_eq!(Source::from_u32(Source::Hold as u32), Source::Hold);
        assert_eq!(
            EpisodeEnd::from_u32(EpisodeEnd::Terminated as u32),
            EpisodeEnd::Terminated
        );
        assert_eq!(
            Verdict::from_u32(Verdict::EStop as u32),
            Some(Verdict::EStop)
        );
        assert_eq!(Verdict::from_u32(0), None);
        assert_eq!(
            EventKind::from_u32(EventKind::HeartbeatLost as u32),
            Some(EventKind::HeartbeatLost)
        );
        assert_eq!(EventKind::from_u32(10), None);
    }

    #[test]
    fn layout_hash_is_stable_within_a_build_and_names_the_version() {
        assert_eq!(layout_hash(), layout_hash());
        assert!(schema_tag().starts_with(&format!("v{SCHEMA_VERSION}-")));
    }

    #[test]
    fn latest_value_channels_keep_only_the_newest() {
        let bus = Bus::<local::Service>::new("schema-latest", "t").unwrap();
        let p = bus.publisher::<Frame>(Channel::Frame).unwrap();
        let s = bus.subscriber::<Frame>(Channel::Frame).unwrap();
        for step in 0..5 {
            let mut f = Frame::zeroed();
            f.id.step = step;
            p.send_copy(f).unwrap();
        }
        assert_eq!(s.receive().unwrap().unwrap().id.step, 4);
        assert!(s.receive().unwrap().is_none());
    }

    #[test]
    fn lossless_channel_queues_everything_in_order() {
        let bus = Bus::<local::Service>::new("schema-lossless", "t").unwrap();
        let p = bus.publisher::<TransitionMsg>(Channel::Transition).unwrap();
        let s = bus
            .subscriber::<TransitionMsg>(Channel::Transition)
            .unwrap();
        for seq in 0..100 {
            let mut t = TransitionMsg::zeroed();
            t.seq = seq;
            p.send_copy(t).unwrap();
        }
        for seq in 0..100 {
            assert_eq!(s.receive().unwrap().unwrap().seq, seq);
        }
    }

    #[test]
    fn a_service_with_another_schema_is_refused_with_both_versions() {
        let bus = Bus::<local::Service>::new("schema-mismatch", "t").unwrap();
        let name = bus.service_name(Channel::Frame.name());
        // Made by a "different binary": same type, other schema attribute.
        let other = AttributeSpecifier::new()
            .define(&key("schema").unwrap(), &value("v0-deadbeef").unwrap())
            .unwrap();
        let q = Channel::Frame.qos();
        let _svc = bus
            .node
            .service_builder(&ServiceName::new(&name).unwrap())
            .publish_subscribe::<Frame>()
            .history_size(q.history)
            .subscriber_max_buffer_size(q.buffer)
            .enable_safe_overflow(q.overflow)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .create_with_attributes(&other)
            .unwrap();
        let err = bus.subscriber::<Frame>(Channel::Frame).err().unwrap();
        let msg = err.to_string();
        assert!(msg.contains("v0-deadbeef"), "{msg}");
        assert!(msg.contains(&schema_tag()), "{msg}");
    }

    #[test]
    fn bad_prefix_is_refused() {
        assert!(matches!(
            Bus::<local::Service>::new("a/b", "t"),
            Err(SchemaError::BadPrefix(_))
        ));
    }

    #[test]
    fn wake_up_reaches_the_listener() {
        let bus = Bus::<local::Service>::new("schema-wake", "t").unwrap();
        let l = bus.listener(Role::Actor).unwrap();
        let n = bus.notifier(Role::Actor).unwrap();
        assert!(!wait(&l, Duration::from_millis(1)).unwrap());
        n.notify().unwrap();
        assert!(wait(&l, Duration::from_secs(5)).unwrap());
    }
}
