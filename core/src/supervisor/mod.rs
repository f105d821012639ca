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

pub mod config;
pub mod drives;
pub mod keepout;
pub mod pipeline;
pub mod status;

use std::collections::{HashMap, VecDeque};
use std::time::Duration;

use nalgebra::{Point3, Vector3};

use crate::kinematics::{ArmModel, JointVector, Twist};
use crate::latency::{ClockSync, ClockSyncSettings, LinkSample, Probe, ProbeReply, ReplyError};
use crate::protocol::remote_to_site::{ModeRequest, TeleopCommand};
use crate::protocol::SessionId;
use crate::time::{duration_nanos, Time};

pub use config::{ConfigError, Settings, SupervisorConfig};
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
    /// Take local control from the remote.
    TakeLocal,
    /// Grant authority to the remote (the pending requester, or the only operator session);
    /// from local control this also hands control back.
    GrantRemote,
    /// Revoke the remote's authority.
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

    /// The next event to record, if any.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// When something changes without new input: the command time-to-live or the next probe.
    /// (Ticks are periodic and not included.)
    pub fn next_timeout(&self) -> Time {
        let probe = self.clock.next_probe_at();
        match (self.state, self.latest) {
            (State::Teleop, Some(c)) => probe.min(c.received_at + self.settings.command_ttl),
            _ => probe,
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

    fn set_authority(&mut self, at: Time, to: Authority) {
        if self.authority != to {
            let from = self.authority;
            self.authority = to;
            self.emit(at, EventKind::AuthorityChanged { from, to });
        }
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

    // ----- sessions and authority -------------------------------------------------------------

    /// Register an authenticated remote session with its role (from its certificate).
    pub fn register_session(&mut self, at: Time, session: SessionId, role: Role) {
        self.sessions.insert(
            session,
            SessionInfo {
                role,
                last_seq: None,
            },
        );
        self.emit(
            at,
            EventKind::Session {
                session,
                open: true,
            },
        );
    }

    /// A remote session ended (transport closed or liveliness lost).
    pub fn close_session(&mut self, at: Time, session: SessionId) {
        if self.sessions.remove(&session).is_none() {
            return;
        }
        self.emit(
            at,
            EventKind::Session {
                session,
                open: false,
            },
        );
        if self.pending == Some(session) {
            self.pending = None;
        }
        if self.authority == Authority::Remote(session) {
            self.set_authority(at, Authority::Staff);
            self.stop(at, Reason::AUTHORITY_LOST);
        }
    }

    /// The remote asks for authority; the answer follows the site's policy.
    pub fn request_authority(&mut self, at: Time, session: SessionId) -> Result<(), ActionError> {
        let info = self
            .sessions
            .get(&session)
            .ok_or(ActionError::UnknownSession)?;
        if info.role != Role::Operator {
            return Err(ActionError::Observer);
        }
        match self.authority {
            Authority::Remote(s) if s == session => return Ok(()),
            Authority::Remote(_) => return Err(ActionError::HeldByOther),
            Authority::Staff => {}
        }
        let staff_busy = matches!(
            self.state,
            State::LocalControl | State::EStop | State::Fault
        );
        if staff_busy || self.settings.authority_policy == config::AuthorityPolicy::StaffGrant {
            self.pending = Some(session);
            return Err(ActionError::Pending);
        }
        self.set_authority(at, Authority::Remote(session));
        Ok(())
    }

    // ----- staff ------------------------------------------------------------------------------

    /// The physical e-stop input (pressed or released).
    pub fn on_estop_input(&mut self, at: Time, pressed: bool) {
        if pressed != self.estop_input {
            self.estop_input = pressed;
            self.emit(at, EventKind::EStopInput(pressed));
        }
        if pressed {
            self.enter_estop(at);
        }
    }

    fn enter_estop(&mut self, at: Time) {
        self.release_seen = false;
        self.stop_cause = Reason::ESTOP;
        self.v = JointVector::zeros();
        self.guidewire.velocity = 0.0;
        self.catheter.velocity = 0.0;
        self.set_state(at, State::EStop, Reason::ESTOP);
    }

    /// A staff action from the on-site panel.
    pub fn on_staff(&mut self, at: Time, action: StaffAction) -> Result<(), ActionError> {
        let result = self.apply_staff(at, action);
        if !matches!(action, StaffAction::Local(_)) {
            self.emit(at, EventKind::Staff { action, result });
        }
        result
    }

    fn apply_staff(&mut self, at: Time, action: StaffAction) -> Result<(), ActionError> {
        use State::*;
        match action {
            StaffAction::EStop => {
                self.enter_estop(at);
                Ok(())
            }
            StaffAction::ResetEStop => match self.state {
                EStop if self.estop_input => Err(ActionError::EStopInputActive),
                EStop => {
                    self.stop_cause = Reason::AWAITING_ARM;
                    self.set_state(at, Disarmed, Reason::AWAITING_ARM);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Arm => match self.state {
                Disarmed if self.estop_input => Err(ActionError::EStopInputActive),
                Disarmed => {
                    self.release_seen = false;
                    self.stop_cause = Reason::empty();
                    self.set_state(at, Ready, Reason::empty());
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Hold => match self.state {
                Teleop | LocalControl | Ready => {
                    self.stop(at, Reason::STAFF_HOLD);
                    Ok(())
                }
                Stopping | Hold => {
                    self.stop_cause |= Reason::STAFF_HOLD;
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::TakeLocal => match self.state {
                Ready | Teleop | Stopping | Hold => {
                    self.set_authority(at, Authority::Staff);
                    self.local = None;
                    self.release_seen = false;
                    self.set_state(at, LocalControl, Reason::LOCAL_CONTROL);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::GrantRemote => {
                let operators: Vec<SessionId> = self
                    .sessions
                    .iter()
                    .filter(|(_, i)| i.role == Role::Operator)
                    .map(|(s, _)| *s)
                    .collect();
                let target = match self.pending {
                    Some(p) if self.sessions.contains_key(&p) => p,
                    _ if operators.len() == 1 => operators[0],
                    _ => return Err(ActionError::NoOperator),
                };
                if matches!(self.state, EStop | Fault) {
                    return Err(ActionError::WrongState(self.state));
                }
                self.pending = None;
                self.set_authority(at, Authority::Remote(target));
                if self.state == LocalControl {
                    // Hand back: stop local motion; the remote re-arms from Hold.
                    self.stop(at, Reason::AWAITING_REARM);
                }
                Ok(())
            }
            StaffAction::RevokeRemote => {
                if let Authority::Remote(_) = self.authority {
                    self.set_authority(at, Authority::Staff);
                    self.stop(at, Reason::AUTHORITY_LOST);
                }
                self.pending = None;
                Ok(())
            }
            StaffAction::ClearFault => match self.state {
                Fault if self.fault_present => Err(ActionError::FaultPresent),
                Fault => {
                    self.stop_cause = Reason::AWAITING_ARM;
                    self.set_state(at, Disarmed, Reason::AWAITING_ARM);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Local(command) => {
                let finite = command
                    .twist
                    .iter()
                    .all(|v| v.is_finite() && v.abs() <= 1.0)
                    && command.guidewire.is_finite()
                    && command.guidewire.abs() <= 1.0
                    && command.catheter.is_finite()
                    && command.catheter.abs() <= 1.0;
                if !finite {
                    return Err(ActionError::InvalidValue);
                }
                if self.state != LocalControl {
                    return Err(ActionError::WrongState(self.state));
                }
                self.local = Some(LocalInput {
                    command,
                    received_at: at,
                });
                Ok(())
            }
        }
    }

    // ----- clock and frames -------------------------------------------------------------------

    /// A probe to send to the remote, when one is due.
    pub fn poll_probe(&mut self, now: Time) -> Option<Probe> {
        self.clock.poll_probe(now)
    }

    /// The remote's reply to a probe.
    pub fn on_probe_reply(
        &mut self,
        now: Time,
        reply: &ProbeReply,
    ) -> Result<LinkSample, ReplyError> {
        let steps = self.clock.steps_detected;
        let result = self.clock.on_reply(now, reply);
        if self.clock.steps_detected != steps {
            self.emit(now, EventKind::ClockStep);
        }
        result
    }

    /// The site captured (and will relay) a fluoroscopy frame.
    pub fn on_frame_captured(&mut self, plane: u8, id: u64, captured_at: Time) {
        if self.frames.len() >= FRAME_LOG {
            self.frames.pop_front();
        }
        self.frames.push_back((plane, id, captured_at));
    }

    // ----- commands ---------------------------------------------------------------------------

    fn reject(&mut self, r: Rejection) -> Decision {
        self.rejected.0[r.index()] += 1;
        Decision::Rejected(r)
    }

    fn valid_values(&self, c: &TeleopCommand) -> bool {
        let unit = |v: f64| v.is_finite() && v.abs() <= 1.0;
        let mode_ok = match c.mode {
            ModeRequest::GoToPose(i) => usize::from(i) < self.settings.planned_poses.len(),
            _ => true,
        };
        c.twist.iter().all(|v| unit(*v)) && unit(c.guidewire) && unit(c.catheter) && mode_ok
    }

    /// A teleoperation command arrived at `now`. Returns the decision, which the caller records.
    pub fn on_command(&mut self, now: Time, c: &TeleopCommand) -> Decision {
        let Some(info) = self.sessions.get(&c.session).copied() else {
            return self.reject(Rejection::WrongSession);
        };
        if !self.valid_values(c) {
            return self.reject(Rejection::InvalidValue);
        }
        match info.last_seq {
            Some(last) if c.seq == last => return self.reject(Rejection::Duplicate),
            Some(last) if c.seq < last => return self.reject(Rejection::OutOfOrder),
            _ => {}
        }
        let Some((_, error_bound)) = self.clock.offset() else {
            return self.reject(Rejection::NoClockSync);
        };
        let Some(sent_site) = self.clock.to_site(c.sent_at) else {
            return self.reject(Rejection::NoClockSync);
        };
        let age_ns = now.as_nanos() as i128 - sent_site;
        if age_ns > duration_nanos(self.settings.command_max_age) as i128 {
            return self.reject(Rejection::TooOld);
        }
        let tolerance = duration_nanos(self.settings.future_tolerance + error_bound) as i128;
        if age_ns < -tolerance {
            return self.reject(Rejection::FromFuture);
        }
        // From here the sequence number is consumed, so the command cannot be replayed later,
        // even if it is refused for authority.
        if let Some(s) = self.sessions.get_mut(&c.session) {
            s.last_seq = Some(c.seq);
        }
        if self.authority != Authority::Remote(c.session) {
            return self.reject(Rejection::NoAuthority);
        }
        let age = Duration::from_nanos(age_ns.max(0) as u64);
        let view_age = c.shown_frame.and_then(|f| {
            self.frames
                .iter()
                .rev()
                .find(|(plane, id, _)| *plane == f.plane && *id == f.id)
                .map(|(_, _, captured)| {
                    let sent = sent_site.clamp(0, u64::MAX as i128) as u64;
                    Time::from_nanos(sent).saturating_since(*captured)
                })
        });
        self.accepted += 1;
        self.latest = Some(Accepted {
            command: *c,
            received_at: now,
            view_age,
        });
        self.on_accepted(now, c);
        Decision::Accepted { age }
    }

    fn link_ok(&self, now: Time) -> bool {
        !self.latency_hold && self.clock.policy_rtt(now).is_some()
    }

    fn on_accepted(&mut self, now: Time, c: &TeleopCommand) {
        if !c.deadman {
            self.release_seen = true;
        }
        match self.state {
            State::Hold if !c.deadman && self.link_ok(now) => {
                self.stop_cause = Reason::empty();
                self.set_state(now, State::Ready, Reason::empty());
            }
            State::Ready if c.deadman && self.release_seen && self.link_ok(now) => {
                self.set_state(now, State::Teleop, Reason::empty());
            }
            State::Teleop if !c.deadman => self.stop(now, Reason::DEADMAN_RELEASED),
            _ => {}
        }
    }

    // ----- the control tick -------------------------------------------------------------------

    fn latency_policy(&mut self, now: Time) -> (f64, Option<Duration>) {
        let rtt = self.clock.policy_rtt(now);
        let s = &self.settings;
        let Some(r) = rtt else {
            self.latency_hold = true;
            return (0.0, None);
        };
        let x = r.as_secs_f64();
        if x > s.rtt_hold {
            self.latency_hold = true;
        } else if x < s.rtt_resume {
            self.latency_hold = false;
        }
        let scale = if self.latency_hold {
            0.0
        } else if x <= s.rtt_full {
            1.0
        } else if x >= s.rtt_floor {
            s.floor_scale
        } else {
            1.0 - (1.0 - s.floor_scale) * (x - s.rtt_full) / (s.rtt_floor - s.rtt_full)
        };
        (scale, rtt)
    }

    fn view_policy(&self) -> (f64, Option<Duration>) {
        let s = &self.settings;
        let age = self.latest.and_then(|c| c.view_age);
        if !s.require_fresh_view {
            return (1.0, age);
        }
        let Some(a) = age else { return (0.0, None) };
        let x = a.as_secs_f64();
        let scale = if x <= s.view_full {
            1.0
        } else if x >= s.view_stale {
            0.0
        } else {
            (s.view_stale - x) / (s.view_stale - s.view_full)
        };
        (scale, age)
    }

    fn check_faults(&mut self, now: Time, m: &Measured) {
        let hand_guiding =
            self.state == State::LocalControl && self.local.is_some_and(|l| l.command.hand_guiding);
        let non_finite = m.q.is_some_and(|q| q.iter().any(|v| !v.is_finite()))
            || !m.guidewire_current_a.is_finite()
            || !m.catheter_current_a.is_finite();
        let tracking = !hand_guiding
            && m.q
                .is_some_and(|q| (q - self.q).amax() > self.settings.tracking_fault);
        self.fault_present = m.driver_fault || non_finite || tracking;
        if self.fault_present && self.state != State::EStop && self.state != State::Fault {
            self.release_seen = false;
            self.stop_cause = Reason::FAULT;
            self.v = JointVector::zeros();
            self.guidewire.velocity = 0.0;
            self.catheter.velocity = 0.0;
            self.set_state(now, State::Fault, Reason::FAULT);
        }
    }

    /// The desired twist for the go-to-pose mode: `ẋ = k e` toward the planned pose (position
    /// error, and the rotation that aligns the moment axis; rotation about the moment is free),
    /// limited to the go-to speeds × s. Returns the twist and whether the goal is reached.
    fn goto_twist(&self, index: u8, s: f64) -> (Twist, bool) {
        let Some(target) = self.settings.planned_poses.get(usize::from(index)) else {
            return (Twist::zeros(), false);
        };
        let fk = self.arm.forward(&self.q);
        let p = Point3::from(fk.magnet.translation.vector);
        let axis = fk.magnet.rotation * Vector3::z();
        let e = target.position - p;
        let cross = axis.cross(&target.moment_axis);
        let angle = cross.norm().atan2(axis.dot(&target.moment_axis));
        let w = if cross.norm() > 1e-12 {
            cross / cross.norm() * angle
        } else if angle > 1.0 {
            // Antiparallel: turn about the last joint's axis (the half-turn flip, thesis 4.3.4).
            fk.joint_axes[6].into_inner() * angle
        } else {
            Vector3::zeros()
        };
        let reached = e.norm() < 0.5e-3 && angle < 0.5_f64.to_radians();
        if reached {
            return (Twist::zeros(), true);
        }
        let gain = 2.0; // 1/s: the last millimetres slow down smoothly
        let v = e * gain;
        let v = v
            * (self.settings.goto_linear * s
                / v.norm().max(self.settings.goto_linear * s).max(1e-300));
        let w = w * gain;
        let w = w
            * (self.settings.goto_angular * s
                / w.norm().max(self.settings.goto_angular * s).max(1e-300));
        (Twist::new(v.x, v.y, v.z, w.x, w.y, w.z), false)
    }

    /// One control tick at `now` with this tick's measurements.
    pub fn tick(&mut self, now: Time, measured: &Measured) -> TickOutput {
        self.check_faults(now, measured);
        let (latency_scale, rtt) = self.latency_policy(now);
        let (view_scale, view_age) = self.view_policy();
        let ttl_expired = self
            .latest
            .is_none_or(|c| now >= c.received_at + self.settings.command_ttl);
        // Time-driven transitions.
        match self.state {
            State::Teleop => {
                let holder_ok = self
                    .latest
                    .is_some_and(|c| self.authority == Authority::Remote(c.command.session));
                if !holder_ok {
                    self.stop(now, Reason::AUTHORITY_LOST);
                } else if ttl_expired {
                    self.stop(now, Reason::COMMAND_EXPIRED);
                } else if self.latency_hold {
                    self.stop(now, Reason::LATENCY_HOLD);
                }
            }
            State::Ready if ttl_expired => self.release_seen = false,
            _ => {}
        }

        let dt = self.settings.period.as_secs_f64();
        let scale = latency_scale * view_scale;
        let mut reasons = self.stop_cause;
        let mut twist = Twist::zeros();
        let mut reconfigure = None;
        let mut avoid = false;
        let mut drive_u = (0.0, 0.0);
        let mut arm_mode = ArmMode::Position;
        let mut motion_scale = 0.0;
        let mut drive_scale = 0.0;
        match self.state {
            State::Teleop => {
                reasons = Reason::empty();
                if let Some(c) = self.latest {
                    let cmd = c.command;
                    motion_scale = scale;
                    match cmd.mode {
                        ModeRequest::Position => {
                            twist = scale_twist(
                                &cmd.twist,
                                scale,
                                self.settings.max_linear,
                                self.settings.max_angular,
                            );
                            avoid = cmd.twist.iter().any(|v| *v != 0.0);
                        }
                        ModeRequest::NullSpace => {
                            reconfigure =
                                Some(cmd.twist[0] * self.settings.null_space_speed * scale);
                        }
                        ModeRequest::GoToPose(i) => {
                            let (t, reached) = self.goto_twist(i, scale);
                            twist = t;
                            if reached {
                                reasons |= Reason::GOAL_REACHED;
                            }
                        }
                    }
                    drive_u = (cmd.guidewire, cmd.catheter);
                    drive_scale = scale;
                }
            }
            State::LocalControl => {
                reasons = Reason::LOCAL_CONTROL;
                if let Some(l) = self.local {
                    let fresh = now < l.received_at + self.settings.command_ttl;
                    if l.command.hand_guiding {
                        arm_mode = ArmMode::HandGuiding;
                    } else if fresh && l.command.enable {
                        twist = scale_twist(
                            &l.command.twist,
                            1.0,
                            self.settings.max_linear,
                            self.settings.max_angular,
                        );
                        avoid = l.command.twist.iter().any(|v| *v != 0.0);
                        motion_scale = 1.0;
                    }
                    if fresh && l.command.enable {
                        drive_u = (l.command.guidewire, l.command.catheter);
                        drive_scale = 1.0;
                    }
                }
            }
            State::EStop | State::Fault => arm_mode = ArmMode::Brake,
            _ => {}
        }

        let mut limits = Limit::empty();
        let (condition, check) = if arm_mode == ArmMode::Position {
            let step = arm_step(
                &self.arm,
                &ArmStepInput {
                    q: self.q,
                    v_prev: self.v,
                    twist,
                    reconfigure,
                    avoid_limits: avoid,
                    scale: motion_scale,
                },
                &self.settings,
                &mut self.prev_kernel,
            );
            self.q = step.q;
            self.v = step.v;
            limits |= step.limits;
            (step.condition, step.check)
        } else {
            if arm_mode == ArmMode::HandGuiding {
                if let Some(q) = measured.q {
                    self.q = q;
                }
            }
            self.v = JointVector::zeros();
            let dec = crate::kinematics::JacobianDecomposition::new(
                self.arm.forward(&self.q).magnet_jacobian(),
            );
            (
                dec.condition_number(),
                pipeline::check_pose(&self.arm, &self.q, &self.settings),
            )
        };
        if arm_mode == ArmMode::Brake {
            self.guidewire.velocity = 0.0;
            self.catheter.velocity = 0.0;
        } else {
            drives::drives_step(
                &mut self.guidewire,
                &mut self.catheter,
                &self.settings.guidewire,
                &self.settings.catheter,
                self.settings.catheter_min_lag,
                (
                    DriveInput {
                        u: drive_u.0,
                        current_a: measured.guidewire_current_a,
                    },
                    DriveInput {
                        u: drive_u.1,
                        current_a: measured.catheter_current_a,
                    },
                ),
                drive_scale,
                dt,
                &mut limits,
            );
        }

        if self.state == State::Stopping
            && self.v.iter().all(|v| *v == 0.0)
            && self.guidewire.velocity == 0.0
            && self.catheter.velocity == 0.0
        {
            let cause = self.stop_cause;
            self.set_state(now, State::Hold, cause);
        }

        for l in EVENT_LIMITS {
            if limits.contains(l) && !self.previous_limits.contains(l) {
                self.emit(now, EventKind::LimitEngaged(l));
            }
        }
        self.previous_limits = limits;

        if self.state == State::Teleop {
            if latency_scale < 1.0 {
                reasons |= Reason::LATENCY_SCALED;
            }
            if view_scale == 0.0 {
                reasons |= Reason::STALE_VIEW;
            } else if view_scale < 1.0 {
                reasons |= Reason::VIEW_AGEING;
            }
        }
        if self.latency_hold {
            reasons |= Reason::LATENCY_HOLD;
        }
        if self.clock.offset().is_none() {
            reasons |= Reason::NO_CLOCK_SYNC;
        }
        if matches!(self.state, State::Ready | State::Hold) && !self.release_seen {
            reasons |= Reason::AWAITING_REARM;
        }
        if limits.contains(Limit::SINGULARITY_HALT) {
            reasons |= Reason::HALT_SINGULARITY;
        }
        if limits.contains(Limit::JOINT_POSITION) {
            reasons |= Reason::JOINT_BOUND;
        }
        if limits.contains(Limit::KEEP_OUT) || limits.contains(Limit::GUARD) {
            reasons |= Reason::KEEP_OUT;
        }
        if limits.contains(Limit::FIELD) {
            reasons |= Reason::FIELD_LIMIT;
        }
        if limits.contains(Limit::DRIVE_FORCE) {
            reasons |= Reason::DRIVE_FORCE;
        }
        let status = Status {
            state: self.state,
            authority: self.authority,
            reasons,
            limits,
            speed_scale: if self.state == State::Teleop {
                scale
            } else {
                0.0
            },
            latency_scale,
            view_scale,
            rtt,
            view_age,
            condition_number: condition,
            clearance_m: check.clearance,
            target_field_t: check.field,
            q: self.q,
            qdot: self.v,
            guidewire: (self.guidewire.position, self.guidewire.velocity),
            catheter: (self.catheter.position, self.catheter.velocity),
            accepted: self.accepted,
            rejected: self.rejected,
        };
        TickOutput {
            setpoint: Setpoint {
                q: self.q,
                qdot: self.v,
                guidewire_velocity: self.guidewire.velocity,
                catheter_velocity: self.catheter.velocity,
                arm_mode,
            },
            status,
        }
    }
}
