//! What the supervisor reports every tick: state, reasons, scales, active limits, counters.

use std::time::Duration;

use crate::kinematics::JointVector;
use crate::protocol::SessionId;

/// A small set type over `u32` bits, for limit and reason flags.
macro_rules! flag_set {
    ($(#[$meta:meta])* $name:ident { $($(#[$fmeta:meta])* $flag:ident = $bit:expr,)* }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
        pub struct $name(u32);

        impl $name {
            $($(#[$fmeta])* pub const $flag: $name = $name(1 << $bit);)*

            /// No flag.
            pub const fn empty() -> Self { $name(0) }
            /// Whether every flag of `other` is set.
            pub const fn contains(self, other: Self) -> bool { self.0 & other.0 == other.0 }
            /// Whether no flag is set.
            pub const fn is_empty(self) -> bool { self.0 == 0 }
            /// The raw bits.
            pub const fn bits(self) -> u32 { self.0 }
            /// From raw bits (unknown bits dropped).
            pub const fn from_bits_truncate(bits: u32) -> Self {
                $name(bits & (0 $(| (1 << $bit))*))
            }
            /// The names of the set flags.
            pub fn names(self) -> Vec<&'static str> {
                let mut out = Vec::new();
                $(if self.contains($name::$flag) { out.push(stringify!($flag)); })*
                out
            }
        }

        /// Recorded as the list of flag names, so a recording reads without the bit table.
        impl serde::Serialize for $name {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.collect_seq(self.names())
            }
        }

        impl<'de> serde::Deserialize<'de> for $name {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let names = <Vec<String> as serde::Deserialize>::deserialize(d)?;
                let mut out = $name::empty();
                for n in names {
                    out |= match n.as_str() {
                        $(stringify!($flag) => $name::$flag,)*
                        other => return Err(serde::de::Error::custom(format!(
                            concat!("unknown ", stringify!($name), " flag {}"), other))),
                    };
                }
                Ok(out)
            }
        }

        impl std::ops::BitOr for $name {
            type Output = $name;
            fn bitor(self, o: $name) -> $name { $name(self.0 | o.0) }
        }

        impl std::ops::BitOrAssign for $name {
            fn bitor_assign(&mut self, o: $name) { self.0 |= o.0; }
        }
    };
}

flag_set! {
    /// Limits that acted on this tick's setpoint.
    Limit {
        /// Joint speed scaled down.
        JOINT_VELOCITY = 0,
        /// Joint acceleration limited the change.
        JOINT_ACCELERATION = 1,
        /// A joint's position margin blocked or braked the motion.
        JOINT_POSITION = 2,
        /// Approach toward a keep-out volume removed.
        KEEP_OUT = 3,
        /// Approach toward a keep-out volume slowed (slow-down zone).
        KEEP_OUT_SLOW = 4,
        /// Approach raising the target field removed (at the bound).
        FIELD = 5,
        /// Approach raising the target field slowed.
        FIELD_SLOW = 6,
        /// Motion toward a singularity slowed.
        SINGULARITY_SLOW = 7,
        /// Motion toward a singularity halted.
        SINGULARITY_HALT = 8,
        /// The final guard refused the candidate setpoint.
        GUARD = 9,
        /// A drive reached a travel end.
        DRIVE_TRAVEL = 10,
        /// A drive's force (current) limit stopped it.
        DRIVE_FORCE = 11,
        /// The catheter-over-guidewire ordering blocked a drive.
        DRIVE_ORDER = 12,
        /// A drive's acceleration limit acted.
        DRIVE_ACCELERATION = 13,
        /// The joint filter slowed a transient whose braking end would cross a Cartesian bound.
        CARTESIAN_BRAKE = 14,
    }
}

flag_set! {
    /// Why the system is where it is (shown to the operator and the staff).
    Reason {
        /// The operator released the deadman.
        DEADMAN_RELEASED = 0,
        /// No accepted command within the time-to-live.
        COMMAND_EXPIRED = 1,
        /// The remote lost (or was refused) authority.
        AUTHORITY_LOST = 2,
        /// Speed scaled down by the measured round-trip time.
        LATENCY_SCALED = 3,
        /// RTT beyond the hold limit (or not measured): motion holds.
        LATENCY_HOLD = 4,
        /// The console's view is ageing: speed scaled down.
        VIEW_AGEING = 5,
        /// The console's view is stale (or unknown): motion scaled to zero.
        STALE_VIEW = 6,
        /// Motion toward a singularity halted.
        HALT_SINGULARITY = 7,
        /// A joint bound blocked the motion.
        JOINT_BOUND = 8,
        /// A keep-out volume blocked the motion.
        KEEP_OUT = 9,
        /// The field bound blocked the motion.
        FIELD_LIMIT = 10,
        /// On-site staff asked for a hold.
        STAFF_HOLD = 11,
        /// Emergency stop latched.
        ESTOP = 12,
        /// A fault (driver, tracking, non-finite state).
        FAULT = 13,
        /// Waiting for the deadman to be released and pressed again.
        AWAITING_REARM = 14,
        /// No clock-offset estimate yet: commands cannot be aged.
        NO_CLOCK_SYNC = 15,
        /// A drive stopped on high resistance (motor current).
        DRIVE_FORCE = 16,
        /// Waiting for staff to arm the system.
        AWAITING_ARM = 17,
        /// Staff took local control.
        LOCAL_CONTROL = 18,
        /// The go-to-pose target is reached.
        GOAL_REACHED = 19,
        /// The operator released authority (a handover, issue #15): motion stopped; the next
        /// holder re-arms.
        AUTHORITY_RELEASED = 20,
    }
}

/// The supervisor's state (see docs/supervisor.md for every transition).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum State {
    /// Start-up, or after an e-stop reset or fault clear: nothing moves until staff arm.
    Disarmed,
    /// Armed, not moving; the remote may start by releasing and pressing the deadman.
    Ready,
    /// The remote operator drives.
    Teleop,
    /// On-site staff drive (local panel or hand-guiding).
    LocalControl,
    /// Category-2 controlled stop under way: decelerating within limits.
    Stopping,
    /// Stopped and holding position, power kept; needs a re-arm.
    Hold,
    /// Emergency stop latched; cleared only by a local reset.
    EStop,
    /// A fault; cleared by staff once the cause is gone.
    Fault,
}

impl State {
    /// Every state, in the order of its wire code (`SiteState::state`, `State as u8`).
    pub const ALL: [State; 8] = [
        State::Disarmed,
        State::Ready,
        State::Teleop,
        State::LocalControl,
        State::Stopping,
        State::Hold,
        State::EStop,
        State::Fault,
    ];

    /// The state's wire code.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The state for a wire code (None: a code this build does not know).
    pub fn from_code(code: u8) -> Option<State> {
        State::ALL.get(usize::from(code)).copied()
    }

    /// A short name for displays and records.
    pub fn name(self) -> &'static str {
        match self {
            State::Disarmed => "Disarmed",
            State::Ready => "Ready",
            State::Teleop => "Teleop",
            State::LocalControl => "LocalControl",
            State::Stopping => "Stopping",
            State::Hold => "Hold",
            State::EStop => "EStop",
            State::Fault => "Fault",
        }
    }
}

/// Who may command motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Authority {
    /// On-site staff (the default holder).
    Staff,
    /// The remote operator of this session.
    Remote(SessionId),
}

/// Why a command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Rejection {
    /// The session is not a registered remote session (stale, foreign or replayed from another).
    WrongSession,
    /// Sequence number equal to the last accepted (duplicate or replay).
    Duplicate,
    /// Sequence number below the last accepted (reordered or replayed).
    OutOfOrder,
    /// Older than the age limit.
    TooOld,
    /// Stamped in the future beyond the tolerance (a stepped or wrong remote clock).
    FromFuture,
    /// No clock-offset estimate yet.
    NoClockSync,
    /// The session does not hold authority.
    NoAuthority,
    /// NaN, infinite or out-of-range values.
    InvalidValue,
}

impl Rejection {
    /// All reasons, in counter order.
    pub const ALL: [Rejection; 8] = [
        Rejection::WrongSession,
        Rejection::Duplicate,
        Rejection::OutOfOrder,
        Rejection::TooOld,
        Rejection::FromFuture,
        Rejection::NoClockSync,
        Rejection::NoAuthority,
        Rejection::InvalidValue,
    ];

    /// Index into [`RejectCounters`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// A short name.
    pub fn name(self) -> &'static str {
        match self {
            Rejection::WrongSession => "WrongSession",
            Rejection::Duplicate => "Duplicate",
            Rejection::OutOfOrder => "OutOfOrder",
            Rejection::TooOld => "TooOld",
            Rejection::FromFuture => "FromFuture",
            Rejection::NoClockSync => "NoClockSync",
            Rejection::NoAuthority => "NoAuthority",
            Rejection::InvalidValue => "InvalidValue",
        }
    }
}

/// Counters of refused commands by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RejectCounters(pub [u64; 8]);

impl RejectCounters {
    /// The count for one reason.
    pub fn get(&self, r: Rejection) -> u64 {
        self.0[r.index()]
    }

    /// All refusals.
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}

/// What the supervisor decided about one command.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Decision {
    /// Accepted; `age` is its age on arrival.
    Accepted {
        /// Age on arrival (site clock).
        age: Duration,
    },
    /// Refused and counted.
    Rejected(Rejection),
}

/// The status published every tick.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Status {
    /// State.
    pub state: State,
    /// Authority holder.
    pub authority: Authority,
    /// Reasons in force.
    pub reasons: Reason,
    /// Limits that acted on this tick.
    pub limits: Limit,
    /// Overall speed scale applied (latency × view), 0–1.
    pub speed_scale: f64,
    /// The latency policy's scale.
    pub latency_scale: f64,
    /// The view policy's scale.
    pub view_scale: f64,
    /// RTT used by the policy.
    pub rtt: Option<Duration>,
    /// Age of the operator's view at its newest command.
    pub view_age: Option<Duration>,
    /// Condition number of the magnet Jacobian at the setpoint.
    pub condition_number: f64,
    /// Clearance of the magnet to the nearest obstacle, m.
    pub clearance_m: f64,
    /// |B| at the field target, T.
    pub target_field_t: f64,
    /// Joint setpoint.
    pub q: JointVector,
    /// Joint setpoint velocity.
    pub qdot: JointVector,
    /// Guidewire drive position and velocity setpoints (m, m/s).
    pub guidewire: (f64, f64),
    /// Catheter drive position and velocity setpoints (m, m/s).
    pub catheter: (f64, f64),
    /// Commands accepted.
    pub accepted: u64,
    /// Commands refused, by reason.
    pub rejected: RejectCounters,
}

#[cfg(test)]
mod state_code_tests {
    use super::State;

    #[test]
    fn every_state_round_trips_through_its_code() {
        for (i, s) in State::ALL.into_iter().enumerate() {
            assert_eq!(s.code() as usize, i);
            assert_eq!(State::from_code(s.code()), Some(s));
        }
        assert_eq!(State::from_code(8), None);
    }
}
