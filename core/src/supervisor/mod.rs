//! The site supervisor: the only authority over motion, as a deterministic sans-IO state machine.
//!
//! It takes `(now, event)` — a teleoperation command, a staff action, an e-stop input, a probe
//! reply, a captured frame, a control tick — and returns decisions and setpoints. It never reads
//! a clock; the caller's `now` is the site's monotonic time. The same inputs always give the
//! same outputs, which is what lets `core/tests/supervisor_sim.rs` prove the safety properties in
//! simulated time.
//!
//! The states and every transition are in `docs/supervisor.md`; the limit pipeline is in
//! [`pipeline`], each stage with its formula.

mod acceptance;
mod authority;
pub mod config;
pub mod drives;
pub mod keepout;
pub mod pipeline;
pub mod status;
mod tick;

use std::collections::{HashMap, VecDeque};
use std::time::Duration;

use nalgebra::{Point3, Vector3};

use crate::kinematics::{ArmModel, JointVector, Twist};
use crate::latency::{ClockSync, ClockSyncSettings, LinkSample, Probe, ProbeReply, ReplyError};
use crate::protocol::remote_to_site::{ModeRequest, TeleopCommand};
use crate::protocol::SessionId;
use crate::time::{duration_nanos, Time};

pub use config::{ConfigError, LinkPolicy, Settings, SupervisorConfig};
pub use status::{Authority, Decision, Limit, Reason, RejectCounters, Rejection, State, Status};

use drives::{DriveInput, DriveState};
use pipeline::{arm_step, scale_twist, ArmStepInput};

/// What a registered remote session may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Role {
    /// The off-site expert: may request authority and command motion.
    Operator,
    /// A proctor or observer: never commands motion.
    Observer,
}

/// Actions from the on-site override panel (never from the network).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum StaffAction {
    /// Arm the system after start-up, an e-stop reset or a fault clear.
    Arm,
    /// Emergency stop (latched).
    EStop,
    /// Reset a latched e-stop (refused while the physical e-stop is still pressed).
    ResetEStop,
    /// Controlled stop and hold.
    Hold,
    /// Take local control from the remote. Authority stays with the staff until they grant it
    /// again ([`StaffAction::GrantRemote`]), whatever the authority policy.
    TakeLocal,
    /// Grant authority to the remote (the pending requester, or the only operator session);
    /// from local control this also hands control back.
    GrantRemote,
    /// Revoke the remote's authority. It sticks: until the staff grant again, every request
    /// waits for that grant, even under the `auto` policy (MISSION.md rule 6, "on-site staff
    /// always win"; issue #13 found the remote re-requesting and `auto` handing authority back
    /// 3 ms after a revoke).
    RevokeRemote,
    /// Clear a fault whose cause is gone.
    ClearFault,
    /// Local motion input (local control only).
    Local(LocalCommand),
}

/// Motion input from the on-site panel.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LocalCommand {
    /// The local enabling control is held.
    pub enable: bool,
    /// Normalized twist, as in [`TeleopCommand::twist`].
    #[serde(with = "crate::serde_util::float_array")]
    pub twist: [f64; 6],
    /// Normalized guidewire velocity.
    #[serde(with = "crate::serde_util::float")]
    pub guidewire: f64,
    /// Normalized catheter velocity.
    #[serde(with = "crate::serde_util::float")]
    pub catheter: f64,
    /// Hand-guiding: the arm driver runs its compliance mode and the setpoint follows the arm.
    pub hand_guiding: bool,
}

/// Why a staff action or an authority request was refused.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, thiserror::Error, serde::Serialize, serde::Deserialize,
)]
#[non_exhaustive]
pub enum ActionError {
    /// The action does not apply in the current state.
    #[error("not possible in state {0:?}")]
    WrongState(State),
    /// The physical e-stop is still pressed.
    #[error("the physical e-stop is still pressed")]
    EStopInputActive,
    /// The fault's cause is still present.
    #[error("the fault is still present")]
    FaultPresent,
    /// No operator session to grant authority to (or more than one and none pending).
    #[error("no operator session to grant authority to")]
    NoOperator,
    /// The session is unknown.
    #[error("unknown session")]
    UnknownSession,
    /// Observers never command.
    #[error("observers cannot hold authority")]
    Observer,
    /// Another session holds authority.
    #[error("another session holds authority")]
    HeldByOther,
    /// The request waits for a staff grant (policy, or staff in local control).
    #[error("waiting for a staff grant")]
    Pending,
    /// Non-finite or out-of-range local input.
    #[error("invalid local input")]
    InvalidValue,
    /// Only the session holding authority may release it.
    #[error("this session does not hold authority")]
    NotHolder,
    /// Another console's request is already waiting (first asked, first served).
    #[error("another console's request is waiting")]
    OtherPending,
}

/// What the arm driver is asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ArmMode {
    /// Follow the joint setpoints.
    Position,
    /// Compliance / hand-guiding (local only); the setpoint follows the measured joints.
    HandGuiding,
    /// Stop and apply the brakes (e-stop, fault).
    Brake,
}

/// What the drivers measured this tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Measured {
    /// Measured joint positions, if the arm reports them.
    #[serde(with = "crate::serde_util::joints_opt")]
    pub q: Option<JointVector>,
    /// Guidewire drive motor current, A.
    #[serde(with = "crate::serde_util::float")]
    pub guidewire_current_a: f64,
    /// Catheter drive motor current, A.
    #[serde(with = "crate::serde_util::float")]
    pub catheter_current_a: f64,
    /// A driver reports a fault.
    pub driver_fault: bool,
}

/// The setpoints for the drivers.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Setpoint {
    /// Joint positions, rad.
    pub q: JointVector,
    /// Joint velocities, rad/s.
    pub qdot: JointVector,
    /// Guidewire velocity, m/s.
    pub guidewire_velocity: f64,
    /// Catheter velocity, m/s.
    pub catheter_velocity: f64,
    /// Arm driver mode.
    pub arm_mode: ArmMode,
}

/// One tick's output.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TickOutput {
    /// Setpoints.
    pub setpoint: Setpoint,
    /// Status.
    pub status: Status,
}

/// Something worth recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum EventKind {
    /// The state changed.
    StateChanged {
        /// Before.
        from: State,
        /// After.
        to: State,
        /// Why.
        reason: Reason,
    },
    /// The authority holder changed.
    AuthorityChanged {
        /// Before.
        from: Authority,
        /// After.
        to: Authority,
    },
    /// A safety limit started acting.
    LimitEngaged(Limit),
    /// A staff action was taken (or refused).
    Staff {
        /// The action.
        action: StaffAction,
        /// Its outcome.
        result: Result<(), ActionError>,
    },
    /// The physical e-stop input changed.
    EStopInput(bool),
    /// A clock step was detected and the offset re-seeded.
    ClockStep,
    /// An operator console asked the holder to hand over authority (issue #15); it waits
    /// for the holder's release or a staff grant.
    HandoverRequested {
        /// The asking session.
        session: SessionId,
    },
    /// The holder released authority.
    Released {
        /// The session that released it.
        session: SessionId,
    },
    /// A session was registered or closed.
    Session {
        /// The session.
        session: SessionId,
        /// Registered (true) or closed (false).
        open: bool,
    },
}

/// A timestamped event.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Event {
    /// When.
    pub at: Time,
    /// What.
    pub kind: EventKind,
}

#[derive(Debug, Clone, Copy)]
struct SessionInfo {
    role: Role,
    last_seq: Option<u64>,
}

#[derive(Debug, Clone, Copy)]
struct Accepted {
    command: TeleopCommand,
    received_at: Time,
    view_age: Option<Duration>,
}

#[derive(Debug, Clone, Copy)]
struct LocalInput {
    command: LocalCommand,
    received_at: Time,
}

/// Limits whose onset is recorded as an event (the frequent velocity and acceleration scalings
/// are only in the per-tick status).
const EVENT_LIMITS: [Limit; 8] = [
    Limit::JOINT_POSITION,
    Limit::KEEP_OUT,
    Limit::FIELD,
    Limit::SINGULARITY_HALT,
    Limit::GUARD,
    Limit::DRIVE_TRAVEL,
    Limit::DRIVE_FORCE,
    Limit::DRIVE_ORDER,
];

/// Frames remembered for the stale-view check (4 s of biplane at 30 fps).
const FRAME_LOG: usize = 256;

/// The site supervisor.
#[derive(Debug, Clone)]
pub struct Supervisor {
    settings: Settings,
    arm: ArmModel,
    state: State,
    authority: Authority,
    sessions: HashMap<SessionId, SessionInfo>,
    pending: Option<SessionId>,
    /// The staff revoked or took over: requests wait for a grant until they give it.
    staff_reserved: bool,
    clock: ClockSync,
    latest: Option<Accepted>,
    local: Option<LocalInput>,
    release_seen: bool,
    stop_cause: Reason,
    latency_hold: bool,
    estop_input: bool,
    fault_present: bool,
    q: JointVector,
    v: JointVector,
    guidewire: DriveState,
    catheter: DriveState,
    prev_kernel: Option<JointVector>,
    frames: VecDeque<(u8, u64, Time)>,
    accepted: u64,
    rejected: RejectCounters,
    previous_limits: Limit,
    events: VecDeque<Event>,
}

impl Supervisor {
    /// A supervisor in `Disarmed`, authority with the staff, holding the arm at `q0` (its
    /// measured joints at start-up) and the drives at the given positions (m).
    pub fn new(
        settings: Settings,
        arm: ArmModel,
        q0: JointVector,
        drive_positions: (f64, f64),
    ) -> Self {
        Self::with_clock(
            settings,
            arm,
            q0,
            drive_positions,
            ClockSyncSettings::default(),
        )
    }

    /// As [`Supervisor::new`], with explicit clock-synchronization settings.
    pub fn with_clock(
        settings: Settings,
        arm: ArmModel,
        q0: JointVector,
        drive_positions: (f64, f64),
        clock: ClockSyncSettings,
    ) -> Self {
        Self {
            settings,
            arm,
            state: State::Disarmed,
            authority: Authority::Staff,
            sessions: HashMap::new(),
            pending: None,
            staff_reserved: false,
            clock: ClockSync::new(clock),
            latest: None,
            local: None,
            release_seen: false,
            stop_cause: Reason::AWAITING_ARM,
            latency_hold: false,
            estop_input: false,
            fault_present: false,
            q: q0,
            v: JointVector::zeros(),
            guidewire: DriveState {
                position: drive_positions.0,
                ..Default::default()
            },
            catheter: DriveState {
                position: drive_positions.1,
                ..Default::default()
            },
            prev_kernel: None,
            frames: VecDeque::with_capacity(FRAME_LOG),
            accepted: 0,
            rejected: RejectCounters::default(),
            previous_limits: Limit::empty(),
            events: VecDeque::new(),
        }
    }

    /// The settings in force.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The arm model.
    pub fn arm(&self) -> &ArmModel {
        &self.arm
    }

    /// The current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The current authority holder.
    pub fn authority(&self) -> Authority {
        self.authority
    }

    /// The clock synchronizer (offset and RTT estimates).
    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// Counters of refused commands.
    pub fn rejected(&self) -> &RejectCounters {
        &self.rejected
    }

    /// Commands accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// The session that asked for authority and waits for a staff grant, if any.
    pub fn pending_request(&self) -> Option<SessionId> {
        self.pending
    }

    /// The next event to record, if any.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// When something changes without new input: the command time-to-live or the next probe.
    /// (Ticks are periodic and not included.)
    pub fn next_timeout(&self) -> Option<Time> {
        let probe = self.clock.next_probe_at();
        let ttl = match (self.state, self.latest) {
            (State::Teleop, Some(c)) => Some(c.received_at + self.settings.command_ttl),
            _ => None,
        };
        match (probe, ttl) {
            (Some(p), Some(t)) => Some(p.min(t)),
            (p, t) => p.or(t),
        }
    }

    fn emit(&mut self, at: Time, kind: EventKind) {
        // Bounded: a recorder that stops polling must not grow memory without end.
        if self.events.len() >= 4096 {
            self.events.pop_front();
        }
        self.events.push_back(Event { at, kind });
    }

    fn set_state(&mut self, at: Time, to: State, reason: Reason) {
        if self.state != to {
            let from = self.state;
            self.state = to;
            self.emit(at, EventKind::StateChanged { from, to, reason });
        }
    }

    /// Authority moves; the clock probes follow it (a new holder is measured from nothing: its
    /// commands are judged by its own clock, never by the previous holder's).
    fn set_authority(&mut self, at: Time, to: Authority) {
        if self.authority != to {
            let from = self.authority;
            self.authority = to;
            self.emit(at, EventKind::AuthorityChanged { from, to });
        }
        self.clock.set_peer(match to {
            Authority::Remote(session) => Some(session),
            Authority::Staff => None,
        });
    }

    /// Begin a category-2 controlled stop (or, from a non-moving state, go straight to Hold).
    fn stop(&mut self, at: Time, cause: Reason) {
        self.stop_cause = cause;
        self.release_seen = false;
        match self.state {
            State::Teleop | State::LocalControl => self.set_state(at, State::Stopping, cause),
            State::Ready => self.set_state(at, State::Hold, cause),
            _ => {}
        }
    }
}
