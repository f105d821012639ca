//! The alarms staff must see and acknowledge (issue #15): raised when their condition holds for
//! [`AlarmKind::hold_off`], shown until acknowledged *and* gone.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::CERTIFICATE_WARNING;
use crate::supervisor::{Authority, Reason};
use crate::time::Time;

/// The alarms staff must see and acknowledge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlarmKind {
    /// The recording stopped (disk full, write error): control goes on, nothing is recorded.
    RecordingStopped,
    /// The site's certificate or its CA ends within [`CERTIFICATE_WARNING`].
    CertificateExpiring,
    /// A remote holds authority and the site has no clock offset for it: its commands cannot
    /// be aged, so motion holds.
    NoClockSync,
    /// A remote holds authority and its view is stale: motion is scaled to zero.
    StaleView,
}

impl AlarmKind {
    /// Every alarm.
    pub const ALL: [AlarmKind; 4] = [
        AlarmKind::RecordingStopped,
        AlarmKind::CertificateExpiring,
        AlarmKind::NoClockSync,
        AlarmKind::StaleView,
    ];

    /// How long the condition must hold before the alarm is raised: none for a stopped
    /// recording or a certificate; 1 s for clock sync and a stale view, which are normal for a
    /// moment after a console connects (the first probes take a few hundred ms, the first
    /// frames about as long) and are already shown in the state's reasons at once.
    pub fn hold_off(self) -> Duration {
        match self {
            AlarmKind::RecordingStopped | AlarmKind::CertificateExpiring => Duration::ZERO,
            AlarmKind::NoClockSync | AlarmKind::StaleView => Duration::from_secs(1),
        }
    }

    /// The alarm in words.
    pub fn words(self) -> &'static str {
        match self {
            AlarmKind::RecordingStopped => "the recording stopped: nothing is being recorded",
            AlarmKind::CertificateExpiring => "a certificate is about to expire",
            AlarmKind::NoClockSync => "no clock sync with the remote console: motion holds",
            AlarmKind::StaleView => "the remote console's view is stale: motion stopped",
        }
    }
}

/// The site's own facts behind the alarms, as journaled
/// ([`crate::record::journal::Input::Alarms`]): with the tick's authority and reasons they are
/// the [`Conditions`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlarmFacts {
    /// The recording stopped, and why.
    pub recording_stopped: Option<String>,
    /// Seconds left on the site's certificate or its CA, whichever ends first (None: unknown).
    pub certificate_left_s: Option<u64>,
    /// Who held authority at the tick.
    pub authority: Authority,
    /// The tick's reasons.
    pub reasons: Reason,
}

impl AlarmFacts {
    /// The conditions they stand for.
    pub fn conditions(&self) -> Conditions {
        Conditions {
            recording_stopped: self.recording_stopped.clone(),
            certificate_left: self.certificate_left_s.map(Duration::from_secs),
            authority: Some(self.authority),
            reasons: self.reasons,
        }
    }
}

/// The conditions behind the alarms, as the site sees them this tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Conditions {
    /// The recording stopped, and why.
    pub recording_stopped: Option<String>,
    /// Time left on the site's certificate or its CA, whichever ends first (`None`: unknown).
    pub certificate_left: Option<Duration>,
    /// The supervisor's status.
    pub authority: Option<Authority>,
    /// The reasons in force.
    pub reasons: Reason,
}

impl Conditions {
    fn holds(&self, kind: AlarmKind) -> Option<String> {
        let remote = matches!(self.authority, Some(Authority::Remote(_)));
        match kind {
            AlarmKind::RecordingStopped => self.recording_stopped.clone(),
            AlarmKind::CertificateExpiring => self
                .certificate_left
                .filter(|left| *left < CERTIFICATE_WARNING)
                .map(|left| format!("{:.1} days left", left.as_secs_f64() / 86_400.0)),
            AlarmKind::NoClockSync => (remote && self.reasons.contains(Reason::NO_CLOCK_SYNC))
                .then(|| "the remote's commands cannot be aged".into()),
            AlarmKind::StaleView => (remote && self.reasons.contains(Reason::STALE_VIEW))
                .then(|| "the operator does not see the current fluoroscopy".into()),
        }
    }
}

/// One alarm as the panel shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alarm {
    /// Which.
    pub kind: AlarmKind,
    /// In words.
    pub words: &'static str,
    /// What the condition was when raised (or last seen).
    pub detail: String,
    /// Site time raised, s.
    pub raised_s: f64,
    /// The condition still holds.
    pub active: bool,
    /// Staff acknowledged it.
    pub acknowledged: bool,
}

/// A change the log and the recording are told of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlarmChange {
    /// Raised.
    Raised(AlarmKind),
    /// Acknowledged by staff.
    Acknowledged(AlarmKind),
    /// Gone: acknowledged and its condition cleared.
    Cleared(AlarmKind),
}

/// The alarms: at most one per kind.
#[derive(Debug, Clone, Default)]
pub struct Alarms {
    shown: Vec<Alarm>,
    /// Since when each condition has held (for the hold-off).
    since: Vec<(AlarmKind, Time)>,
}

impl Alarms {
    /// No alarm.
    pub fn new() -> Self {
        Self::default()
    }

    /// The conditions at `now`: alarms raised, updated and cleared.
    pub fn update(&mut self, now: Time, c: &Conditions) -> Vec<AlarmChange> {
        let mut changes = Vec::new();
        for kind in AlarmKind::ALL {
            let holds = c.holds(kind);
            let began = self.since.iter().find(|(k, _)| *k == kind).map(|(_, t)| *t);
            match (&holds, began) {
                (Some(_), None) => self.since.push((kind, now)),
                (None, Some(_)) => self.since.retain(|(k, _)| *k != kind),
                _ => {}
            }
            let due =
                holds.is_some() && now.saturating_since(began.unwrap_or(now)) >= kind.hold_off();
            match self.shown.iter().position(|a| a.kind == kind) {
                Some(i) => {
                    let a = &mut self.shown[i];
                    a.active = holds.is_some();
                    if let Some(d) = holds {
                        a.detail = d;
                    } else if a.acknowledged {
                        self.shown.remove(i);
                        changes.push(AlarmChange::Cleared(kind));
                    }
                }
                None if due => {
                    self.shown.push(Alarm {
                        kind,
                        words: kind.words(),
                        detail: holds.unwrap_or_default(),
                        raised_s: now.as_secs_f64(),
                        active: true,
                        acknowledged: false,
                    });
                    changes.push(AlarmChange::Raised(kind));
                }
                None => {}
            }
        }
        changes
    }

    /// Staff acknowledged `kind`; an alarm no longer active goes at once. `None` if it was not
    /// shown or already acknowledged.
    pub fn acknowledge(&mut self, kind: AlarmKind) -> Option<Vec<AlarmChange>> {
        let i = self
            .shown
            .iter()
            .position(|a| a.kind == kind && !a.acknowledged)?;
        self.shown[i].acknowledged = true;
        let mut changes = vec![AlarmChange::Acknowledged(kind)];
        if !self.shown[i].active {
            self.shown.remove(i);
            changes.push(AlarmChange::Cleared(kind));
        }
        Some(changes)
    }

    /// The alarms shown, oldest first.
    pub fn shown(&self) -> &[Alarm] {
        &self.shown
    }

    /// Alarms not yet acknowledged.
    pub fn unacknowledged(&self) -> usize {
        self.shown.iter().filter(|a| !a.acknowledged).count()
    }
}
