//! The on-site staff panel's model (issue #15): what a tap asks for, the alarms staff must see
//! and acknowledge, the event log, and the state in words.
//!
//! The site serves the panel as a page for a touch screen at the bedside; the page only shows
//! [`PanelState`] and sends [`PanelRequest`]s. Everything here is decided without I/O:
//!
//! - **What a tap may do** ([`PanelRequest::command`]): the staff actions of the terminal panel,
//!   x-ray pause and resume, and acknowledging an alarm. A reset of the e-stop and a grant of
//!   authority are refused unless the request says it was confirmed (the page asks twice for
//!   these alone: a wrong tap on either lets the arm move); every other action, the e-stop first,
//!   is taken on the first tap.
//! - **Alarms** ([`Alarms`]): raised when their condition holds (for [`AlarmKind::hold_off`]),
//!   shown until staff acknowledge them *and* the condition is gone; a condition that comes back
//!   after that raises a new alarm. An unacknowledged alarm whose condition went away stays, so
//!   staff see that it happened.
//! - **Words** ([`reason_words`], [`state_words`], [`event_words`]): every reason the supervisor
//!   reports, in the words the panel shows.
//!
//! Nothing here reaches the supervisor except through [`PanelCommand::Staff`], which is the same
//! [`StaffAction`] the terminal panel sends and goes through the journal like it.

use std::collections::VecDeque;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::protocol::SessionId;
use crate::supervisor::{Authority, EventKind, Reason, StaffAction, State};
use crate::time::Time;

mod alarms;
pub use alarms::{Alarm, AlarmChange, AlarmFacts, AlarmKind, Alarms, Conditions};

/// The largest request the panel reads: 512 bytes (an action is about 60 bytes of JSON).
pub const MAX_PANEL_REQUEST: usize = 512;

/// Lines kept in the panel's event log: 200, about the last ten minutes of a procedure's state
/// changes and staff actions (the recording keeps everything).
pub const EVENT_LOG_LINES: usize = 200;

/// A certificate this close to its end raises an alarm: 7 days, a week's notice to re-issue it
/// (the development certificates are issued for 30 days, `certs::pki::ensure_dev_pki`;
/// docs/security.md: short validity instead of revocation lists).
pub const CERTIFICATE_WARNING: Duration = Duration::from_secs(7 * 24 * 3600);

/// Whether a browser whose verified client certificate carries `role` may have the panel over
/// HTTPS: the staff only (issue #15). `Err` says why, for the page it is shown instead.
pub fn may_open(role: Result<crate::gate::CertRole, String>) -> Result<(), String> {
    match role {
        Ok(crate::gate::CertRole::Staff) => Ok(()),
        Ok(r) => Err(format!(
            "the staff panel is for staff certificates; this browser presented the certificate of the {} role",
            r.common_name()
        )),
        Err(e) => Err(format!("the staff panel is for staff certificates: {e}")),
    }
}

/// What the page sends for one tap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PanelRequest {
    /// The action.
    pub action: PanelAction,
    /// The staff confirmed it (the page's second tap); needed for [`PanelAction::ResetEStop`]
    /// and [`PanelAction::Grant`].
    #[serde(default)]
    pub confirmed: bool,
    /// The alarm acknowledged ([`PanelAction::Acknowledge`] only).
    #[serde(default)]
    pub alarm: Option<AlarmKind>,
    /// When the page saw the tap, Unix ms (its event's time stamp). Only measured against, never
    /// used to decide anything.
    #[serde(default)]
    pub tapped_unix_ms: Option<f64>,
}

/// The panel's buttons.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PanelAction {
    /// Emergency stop (latched).
    EStop,
    /// Controlled stop and hold.
    Hold,
    /// Take local control.
    TakeLocal,
    /// Grant authority to the remote, or hand local control back (confirmed).
    Grant,
    /// Revoke the remote's authority.
    Revoke,
    /// Arm.
    Arm,
    /// Reset a latched e-stop (confirmed; local only: the panel is served to the site's own
    /// staff alone).
    ResetEStop,
    /// Clear a fault whose cause is gone.
    ClearFault,
    /// Pause the x-ray.
    XRayPause,
    /// Resume the x-ray.
    XRayResume,
    /// Acknowledge an alarm.
    Acknowledge,
}

/// What a request asks the site to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PanelCommand {
    /// A staff action, as the terminal panel's.
    Staff(StaffAction),
    /// X-ray on (true) or paused.
    XRay(bool),
    /// An alarm acknowledged.
    Acknowledge(AlarmKind),
}

/// Why a request was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PanelRefusal {
    /// Not a request (too long, not JSON, an unknown action or field).
    #[error("not a panel request: {0}")]
    Malformed(String),
    /// A dangerous action without its confirmation.
    #[error("{0:?} needs a confirmation")]
    NotConfirmed(PanelAction),
    /// An acknowledgement without its alarm.
    #[error("acknowledge which alarm?")]
    NoAlarm,
}

impl PanelRequest {
    /// Parse a request's body (at most [`MAX_PANEL_REQUEST`] bytes of JSON).
    pub fn parse(bytes: &[u8]) -> Result<PanelRequest, PanelRefusal> {
        if bytes.len() > MAX_PANEL_REQUEST {
            return Err(PanelRefusal::Malformed(format!(
                "{} bytes, at most {MAX_PANEL_REQUEST}",
                bytes.len()
            )));
        }
        serde_json::from_slice(bytes).map_err(|e| PanelRefusal::Malformed(e.to_string()))
    }

    /// What the request asks for, or why it is refused.
    pub fn command(&self) -> Result<PanelCommand, PanelRefusal> {
        use PanelAction as A;
        let staff = |a| Ok(PanelCommand::Staff(a));
        match self.action {
            A::ResetEStop | A::Grant if !self.confirmed => {
                Err(PanelRefusal::NotConfirmed(self.action))
            }
            A::EStop => staff(StaffAction::EStop),
            A::Hold => staff(StaffAction::Hold),
            A::TakeLocal => staff(StaffAction::TakeLocal),
            A::Grant => staff(StaffAction::GrantRemote),
            A::Revoke => staff(StaffAction::RevokeRemote),
            A::Arm => staff(StaffAction::Arm),
            A::ResetEStop => staff(StaffAction::ResetEStop),
            A::ClearFault => staff(StaffAction::ClearFault),
            A::XRayPause => Ok(PanelCommand::XRay(false)),
            A::XRayResume => Ok(PanelCommand::XRay(true)),
            A::Acknowledge => self
                .alarm
                .map(PanelCommand::Acknowledge)
                .ok_or(PanelRefusal::NoAlarm),
        }
    }
}
/// One line of the panel's event log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LogLine {
    /// Site time, s.
    pub at_s: f64,
    /// What happened, in words.
    pub text: String,
}

/// The last [`EVENT_LOG_LINES`] events in words.
#[derive(Debug, Clone, Default)]
pub struct EventLog {
    lines: VecDeque<LogLine>,
    /// Lines ever pushed (the page asks for what it has not seen).
    pushed: u64,
}

impl EventLog {
    /// An empty log.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a line (the oldest goes when full).
    pub fn push(&mut self, at: Time, text: impl Into<String>) {
        if self.lines.len() == EVENT_LOG_LINES {
            self.lines.pop_front();
        }
        self.lines.push_back(LogLine {
            at_s: at.as_secs_f64(),
            text: text.into(),
        });
        self.pushed += 1;
    }

    /// The lines kept, oldest first.
    pub fn lines(&self) -> impl Iterator<Item = &LogLine> {
        self.lines.iter()
    }

    /// Lines ever pushed.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }
}

/// A state in words.
pub fn state_words(state: State) -> &'static str {
    match state {
        State::Disarmed => "disarmed: nothing moves until staff arm",
        State::Ready => "ready: armed, not moving",
        State::Teleop => "remote operator driving",
        State::LocalControl => "local control: staff drive",
        State::Stopping => "stopping (controlled stop under way)",
        State::Hold => "holding position: needs a re-arm",
        State::EStop => "EMERGENCY STOP latched: reset at the site",
        State::Fault => "FAULT: clear once the cause is gone",
    }
}

/// Every reason in force, in words.
pub fn reason_words(reasons: Reason) -> Vec<&'static str> {
    reasons
        .names()
        .into_iter()
        .map(|name| match name {
            "DEADMAN_RELEASED" => "the operator released the deadman",
            "COMMAND_EXPIRED" => "no command from the remote in time (link delay or loss)",
            "AUTHORITY_LOST" => "the remote lost authority",
            "LATENCY_SCALED" => "speed reduced for the link's round-trip time",
            "LATENCY_HOLD" => "round-trip time too long (or not measured): motion holds",
            "VIEW_AGEING" => "the operator's view is ageing: speed reduced",
            "STALE_VIEW" => "the operator's view is stale: motion stopped",
            "HALT_SINGULARITY" => "the arm is near a singularity: motion halted",
            "JOINT_BOUND" => "a joint limit blocked the motion",
            "KEEP_OUT" => "a keep-out volume blocked the motion",
            "FIELD_LIMIT" => "the magnetic field limit blocked the motion",
            "STAFF_HOLD" => "staff asked for a hold",
            "ESTOP" => "emergency stop",
            "FAULT" => "a fault (driver, tracking or non-finite state)",
            "AWAITING_REARM" => "waiting for the operator to release and press the deadman",
            "NO_CLOCK_SYNC" => "no clock sync with the remote yet",
            "DRIVE_FORCE" => "a drive stopped on high resistance",
            "AWAITING_ARM" => "waiting for staff to arm",
            "LOCAL_CONTROL" => "staff took local control",
            "GOAL_REACHED" => "the planned pose is reached",
            "AUTHORITY_RELEASED" => "the operator handed authority over",
            _ => "another reason (see the recording)",
        })
        .collect()
}

/// Who holds authority, in words.
pub fn authority_words(a: Authority) -> String {
    match a {
        Authority::Staff => "on-site staff".into(),
        Authority::Remote(s) => format!("remote operator (session {})", short(s)),
    }
}

/// A session's short name for displays: the first 8 hex digits of its id.
pub fn short(s: SessionId) -> String {
    format!("{:08x}", s.0 >> 32)
}

/// A supervisor event in words, if the log shows it (a limit engaging is shown by the state's
/// reasons instead: it can change every tick).
pub fn event_words(kind: &EventKind) -> Option<String> {
    Some(match kind {
        EventKind::StateChanged { from, to, reason } => {
            let why = reason_words(*reason).join("; ");
            let sep = if why.is_empty() { "" } else { ": " };
            format!("{} → {}{sep}{why}", from.name(), to.name())
        }
        EventKind::AuthorityChanged { from, to } => format!(
            "authority: {} → {}",
            authority_words(*from),
            authority_words(*to)
        ),
        EventKind::Staff { action, result } => match result {
            Ok(()) => format!("staff: {}", staff_words(*action)),
            Err(e) => format!("staff: {} refused: {e}", staff_words(*action)),
        },
        EventKind::EStopInput(true) => "physical e-stop PRESSED".into(),
        EventKind::EStopInput(false) => "physical e-stop released".into(),
        EventKind::ClockStep => "a clock step at the remote: offset re-measured".into(),
        EventKind::Session { session, open } => format!(
            "session {} {}",
            short(*session),
            if *open { "opened" } else { "closed" }
        ),
        EventKind::HandoverRequested { session } => format!(
            "console {} asks for control (the holder releases, or staff grant)",
            short(*session)
        ),
        EventKind::Released { session } => {
            format!("console {} handed authority over", short(*session))
        }
        EventKind::LimitEngaged(_) => return None,
    })
}

/// A staff action in words.
pub fn staff_words(a: StaffAction) -> &'static str {
    match a {
        StaffAction::Arm => "arm",
        StaffAction::EStop => "EMERGENCY STOP",
        StaffAction::ResetEStop => "reset the e-stop",
        StaffAction::Hold => "hold",
        StaffAction::TakeLocal => "take local control",
        StaffAction::GrantRemote => "grant authority to the remote / hand back",
        StaffAction::RevokeRemote => "revoke the remote's authority",
        StaffAction::ClearFault => "clear the fault",
        StaffAction::Local(_) => "local motion",
    }
}

pub use crate::gate::Participant;

/// Everything the panel page shows.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PanelState {
    /// Site time, s.
    pub at_s: f64,
    /// The state's short name.
    pub state: &'static str,
    /// The state in words.
    pub state_words: &'static str,
    /// Every reason in force, in words.
    pub reasons: Vec<&'static str>,
    /// Who holds authority, in words.
    pub authority: String,
    /// Staff hold authority.
    pub staff_hold_authority: bool,
    /// The x-ray is on.
    pub xray_on: bool,
    /// The physical e-stop input reads pressed.
    pub estop_input: bool,
    /// Who is connected.
    pub participants: Vec<Participant>,
    /// The alarms shown.
    pub alarms: Vec<Alarm>,
    /// The last event log lines, oldest first.
    pub log: Vec<LogLine>,
}

/// What [`PanelState::build`] is made from.
pub struct PanelInputs<'a> {
    /// Site time.
    pub at: Time,
    /// The state.
    pub state: State,
    /// The reasons in force.
    pub reasons: Reason,
    /// The holder.
    pub authority: Authority,
    /// The open sessions as the participants list shows them ([`crate::gate::Gate::roster`]).
    pub participants: &'a [Participant],
    /// The x-ray is on.
    pub xray_on: bool,
    /// The physical e-stop input.
    pub estop_input: bool,
    /// The alarms.
    pub alarms: &'a Alarms,
    /// The log.
    pub log: &'a EventLog,
    /// Log lines to include, newest last (at most [`EVENT_LOG_LINES`]).
    pub log_lines: usize,
}

impl PanelState {
    /// The page's view of the site.
    pub fn build(i: PanelInputs<'_>) -> PanelState {
        let skip = i.log.lines.len().saturating_sub(i.log_lines);
        PanelState {
            at_s: i.at.as_secs_f64(),
            state: i.state.name(),
            state_words: state_words(i.state),
            reasons: reason_words(i.reasons),
            authority: authority_words(i.authority),
            staff_hold_authority: i.authority == Authority::Staff,
            xray_on: i.xray_on,
            estop_input: i.estop_input,
            participants: i.participants.to_vec(),
            alarms: i.alarms.shown().to_vec(),
            log: i.log.lines().skip(skip).cloned().collect(),
        }
    }
}

#[cfg(test)]
mod tests;
