//! The heartbeat's counters, named: one `#[repr(C)]` struct of `u64`s per role, laid over the
//! leading slots of [`Heartbeat::counters`] (the rest stay 0). Roles write theirs through
//! [`crate::process::HeartbeatSender::counters`]; `gains status` and the supervisor read them
//! with [`Heartbeat::counters_of`]. Each struct's size and field offsets are part of
//! [`crate::layout_hash`], so reordering, adding or removing a counter changes the schema.

use bytemuck::{Pod, Zeroable};

use crate::{Heartbeat, Role};

/// Slots of [`Heartbeat::counters`].
pub const HEARTBEAT_COUNTERS: usize = 10;

/// A role's named heartbeat counters.
pub trait RoleCounters: Pod + Default {
    /// The role that sends them.
    const ROLE: Role;
    /// Field names in slot order, "" for the unused slots.
    const NAMES: [&'static str; HEARTBEAT_COUNTERS];
    /// Slots that are levels (a version, a buffer length, a count the role restores from a
    /// checkpoint) rather than running totals of one process lifetime: a restarted process
    /// resumes these, so the supervisor does not sum them over restarts.
    const LEVELS: [bool; HEARTBEAT_COUNTERS];

    /// The counters over the leading slots.
    fn from_slots(slots: &[u64; HEARTBEAT_COUNTERS]) -> Self {
        *bytemuck::from_bytes(&bytemuck::bytes_of(slots)[..size_of::<Self>()])
    }

    /// The leading slots as these counters, to write in place.
    fn in_slots(slots: &mut [u64; HEARTBEAT_COUNTERS]) -> &mut Self {
        bytemuck::from_bytes_mut(&mut bytemuck::bytes_of_mut(slots)[..size_of::<Self>()])
    }
}

impl Heartbeat {
    /// This heartbeat's counters as `C` (the caller has checked `role`).
    pub fn counters_of<C: RoleCounters>(&self) -> C {
        debug_assert_eq!(self.role, C::ROLE as u32, "counters of another role");
        C::from_slots(&self.counters)
    }
}

/// Names of [`Heartbeat::counters`]' slots for `role` ("" for an unused slot).
pub fn counter_names(role: Role) -> [&'static str; HEARTBEAT_COUNTERS] {
    match role {
        Role::Simhost => SimhostCounters::NAMES,
        Role::Actor => ActorCounters::NAMES,
        Role::Learner => LearnerCounters::NAMES,
        Role::Teleop => TeleopCounters::NAMES,
        Role::Watchdog => WatchdogCounters::NAMES,
    }
}

/// Which of `role`'s slots are levels ([`RoleCounters::LEVELS`]).
pub fn counter_levels(role: Role) -> [bool; HEARTBEAT_COUNTERS] {
    match role {
        Role::Simhost => SimhostCounters::LEVELS,
        Role::Actor => ActorCounters::LEVELS,
        Role::Learner => LearnerCounters::LEVELS,
        Role::Teleop => TeleopCounters::LEVELS,
        Role::Watchdog => WatchdogCounters::LEVELS,
    }
}

const fn padded<T: Copy>(v: &[T], fill: T) -> [T; HEARTBEAT_COUNTERS] {
    assert!(
        v.len() <= HEARTBEAT_COUNTERS,
        "more counters than heartbeat slots"
    );
    let mut out = [fill; HEARTBEAT_COUNTERS];
    let mut i = 0;
    while i < v.len() {
        out[i] = v[i];
        i += 1;
    }
    out
}

macro_rules! is_level {
    () => {
        false
    };
    (level) => {
        true
    };
}

/// A role's counters: the struct, its names and levels from one list. `name: level` marks a
/// level ([`RoleCounters::LEVELS`]).
macro_rules! role_counters {
    ($(#[$m:meta])* $name:ident for $role:ident {
        $( $(#[$fm:meta])* $field:ident $(: $kind:ident)? ),* $(,)?
    }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
        pub struct $name {
            $( $(#[$fm])* pub $field: u64, )*
        }

        impl RoleCounters for $name {
            const ROLE: Role = Role::$role;
            const NAMES: [&'static str; HEARTBEAT_COUNTERS] =
                padded(&[$(stringify!($field)),*], "");
            const LEVELS: [bool; HEARTBEAT_COUNTERS] =
                padded(&[$(is_level!($($kind)?)),*], false);
        }

        const _: () = assert!(
            size_of::<$name>() <= size_of::<[u64; HEARTBEAT_COUNTERS]>(),
            "more counters than heartbeat slots"
        );
    };
}

role_counters! {
    /// simhost: the plant's steps and episodes.
    SimhostCounters for Simhost {
        steps,
        episodes,
        /// Steps stepped with the hold action (no command in time, or a `Hold` verdict).
        holds,
        successes,
    }
}

role_counters! {
    /// The actor: steps decided, transitions sent, weights in use.
    ActorCounters for Actor {
        steps,
        transitions_sent,
        /// Times a full transition queue made the actor wait.
        backpressure_waits,
        weights_version: level,
        weight_swaps,
        intervention_steps,
        episodes,
        successes,
        /// What the actor is waiting on the learner for right now
        /// ([`ActorCounters::WAITING_FOR_LEARNER`], [`ActorCounters::WAITING_FOR_UPDATES`]),
        /// 0 when it is not waiting. (A send blocked on a full transition queue cannot say
        /// so: the actor's heartbeat stops instead.)
        waiting_on_learner: level,
    }
}

impl ActorCounters {
    /// `waiting_on_learner`: transitions are queued and no learner is connected.
    pub const WAITING_FOR_LEARNER: u64 = 1;
    /// `waiting_on_learner`: lockstep, the learner is more than `actor.max_update_lag`
    /// updates behind, so the actor holds the step.
    pub const WAITING_FOR_UPDATES: u64 = 2;
}

role_counters! {
    /// The learner: transitions in, updates, weights out, buffers.
    LearnerCounters for Learner {
        transitions_received,
        /// Restored from the checkpoint on a restart.
        updates: level,
        /// Updates per second, times 100.
        updates_per_s_x100: level,
        weights_version: level,
        checkpoints: level,
        /// Transitions missing from the actor's sequence.
        seq_gaps,
        online_len: level,
        intervention_len: level,
    }
}

role_counters! {
    /// teleop: the operator's steps in control and segments.
    TeleopCounters for Teleop {
        steps,
        intervention_steps,
        /// Segments of the current episode.
        segments: level,
        /// Segments the watchdog refused.
        refused,
    }
}

role_counters! {
    /// The watchdog: commands and what it refused, held or stopped.
    WatchdogCounters for Watchdog {
        commands,
        vetoes,
        violations,
        segments_refused,
        holds,
        missed_deadlines,
        e_stops,
        heartbeats_lost,
        /// The reason (`shm_schema::Reason` as a number) of the e-stop latched now, 0 when
        /// none is latched.
        e_stop_latched: level,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_counters_lie_over_the_heartbeat_slots_in_order() {
        let mut h = Heartbeat::zeroed();
        h.role = Role::Actor as u32;
        let c = ActorCounters::in_slots(&mut h.counters);
        c.steps = 7;
        c.successes = 3;
        assert_eq!(h.counters, [7, 0, 0, 0, 0, 0, 0, 3, 0, 0]);
        assert_eq!(h.counters_of::<ActorCounters>().successes, 3);
        assert_eq!(counter_names(Role::Actor)[7], "successes");

        let mut h = Heartbeat::zeroed();
        SimhostCounters::in_slots(&mut h.counters).successes = 5;
        assert_eq!(h.counters, [0, 0, 0, 5, 0, 0, 0, 0, 0, 0]);
        assert_eq!(
            counter_names(Role::Simhost),
            [
                "steps",
                "episodes",
                "holds",
                "successes",
                "",
                "",
                "",
                "",
                "",
                ""
            ]
        );
    }

    #[test]
    fn levels_are_marked_where_the_counter_is_declared() {
        assert_eq!(
            counter_levels(Role::Learner),
            [
                false, true, true, true, true, false, true, true, false, false
            ]
        );
        assert_eq!(
            counter_levels(Role::Actor),
            [
                false, false, false, true, false, false, false, false, true, false
            ]
        );
        assert!(counter_levels(Role::Teleop)[2]);
        // Only whether an e-stop is latched now.
        assert_eq!(
            counter_levels(Role::Watchdog)
                .iter()
                .filter(|&&l| l)
                .count(),
            1
        );
        assert!(counter_levels(Role::Watchdog)[8]);
        assert!(!counter_levels(Role::Simhost).contains(&true));
    }
}
