//! The control loop's side of the staff panel page (issue #15): taps in, the panel's state out.
//!
//! The loop drains the taps each tick. Staff actions, x-ray pauses and alarm acknowledgements
//! all go through the journal (`Input::Staff`, `Input::XRay`, `Input::Acknowledge`), and so do
//! the alarms themselves, judged at [`STATE_RATE_HZ`] from the facts this side gathers
//! (`Input::Alarms`: the recording, the certificate, the tick's authority and reasons), so that
//! `record replay` re-derives every alarm and acknowledgement (issue #15). This side keeps the
//! [`EventLog`], hands the page a fresh [`PanelState`], and writes each alarm change in words on
//! the panel's own channel (`/site/panel`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Duration;

use gateway_core::panel::{
    event_words, AlarmChange, AlarmFacts, AlarmKind, Alarms, EventLog, PanelCommand, PanelInputs,
    PanelState,
};
use gateway_core::record::{foxglove_log, topics};
use gateway_core::supervisor::{Event, StaffAction, Status};
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;

use crate::panel::web::{PanelInput, PanelShared, STATE_RATE_HZ};

/// Log lines the page is sent: the last 60.
const PAGE_LOG_LINES: usize = 60;

/// The loop's end of the panel page.
pub struct StaffPanel {
    taps: Receiver<PanelInput>,
    shared: Arc<PanelShared>,
    xray_on: Arc<AtomicBool>,
    xray_seen: bool,
    /// The earliest end of the site's certificate and its CA, Unix s.
    certificate_end_unix: Option<i64>,
    log: EventLog,
    every: u64,
}

/// What a tap asked for, for the journal.
pub enum Tap {
    /// A staff action, with the page's time of the tap (Unix ms).
    Staff(StaffAction, Option<f64>),
    /// X-ray paused (false) or resumed (true): already passed to the relay.
    XRay(bool),
    /// An alarm acknowledged.
    Acknowledge(AlarmKind),
}

impl StaffPanel {
    /// The panel's loop end; `dt` is the loop's period.
    pub fn new(
        taps: Receiver<PanelInput>,
        shared: Arc<PanelShared>,
        xray_on: Arc<AtomicBool>,
        certificate_end_unix: Option<i64>,
        dt: Duration,
    ) -> Self {
        let xray_seen = xray_on.load(Ordering::Relaxed);
        Self {
            taps,
            shared,
            xray_on,
            xray_seen,
            certificate_end_unix,
            log: EventLog::new(),
            every: ((1.0 / STATE_RATE_HZ) / dt.as_secs_f64()).round().max(1.0) as u64,
        }
    }

    /// This tick's taps, for the journal (the x-ray is switched here, at once).
    pub fn drain(&mut self) -> Vec<Tap> {
        let mut out = Vec::new();
        while let Ok(tap) = self.taps.try_recv() {
            out.push(match tap.command {
                PanelCommand::Staff(action) => Tap::Staff(action, tap.tapped_unix_ms),
                PanelCommand::XRay(on) => {
                    self.xray_on.store(on, Ordering::Relaxed);
                    Tap::XRay(on)
                }
                PanelCommand::Acknowledge(kind) => Tap::Acknowledge(kind),
            });
        }
        out
    }

    /// An acknowledgement of an alarm that was not shown, to the log.
    pub fn nothing_to_acknowledge(&mut self, now: Time, kind: AlarmKind) {
        self.log
            .push(now, format!("no alarm to acknowledge: {kind:?}"));
    }

    /// A supervisor event, to the log.
    pub fn event(&mut self, ev: &Event) {
        if let Some(text) = event_words(&ev.kind) {
            self.log.push(ev.at, text);
        }
    }

    /// A line of the site's own (a security record, a refused handshake).
    pub fn note(&mut self, at: Time, text: String) {
        self.log.push(at, text);
    }

    /// Whether this tick is one at the page's rate (the alarms are judged and the page sent).
    pub fn due(&self, tick: u64) -> bool {
        tick.is_multiple_of(self.every)
    }

    /// The facts the alarms are judged by after this tick.
    pub fn facts(&self, status: &Status, recording_stopped: Option<String>) -> AlarmFacts {
        AlarmFacts {
            recording_stopped,
            certificate_left_s: self
                .certificate_end_unix
                .map(|end| (end - certs::identity::unix_now()).max(0) as u64),
            authority: status.authority,
            reasons: status.reasons,
        }
    }

    /// After a tick at the page's rate: the x-ray's change to the log, and the page's state.
    pub fn publish(
        &mut self,
        now: Time,
        status: &Status,
        participants: &[gateway_core::gate::Participant],
        estop_input: bool,
        alarms: &Alarms,
        rec: Option<&RecordHandle>,
    ) {
        let xray = self.xray_on.load(Ordering::Relaxed);
        if xray != self.xray_seen {
            self.xray_seen = xray;
            let text = if xray {
                "x-ray resumed"
            } else {
                "x-ray PAUSED"
            };
            self.log.push(now, text);
            record(rec, now, 2, text);
        }
        let state = PanelState::build(PanelInputs {
            at: now,
            state: status.state,
            reasons: status.reasons,
            authority: status.authority,
            participants,
            xray_on: xray,
            estop_input,
            alarms,
            log: &self.log,
            log_lines: PAGE_LOG_LINES,
        });
        if let Ok(json) = serde_json::to_string(&state) {
            self.shared.set_state(json);
        }
    }

    /// Alarm changes the journal returned, to the log and the panel's channel.
    pub fn alarm_changes(
        &mut self,
        now: Time,
        changes: &[AlarmChange],
        rec: Option<&RecordHandle>,
    ) {
        for c in changes {
            let (level, text) = match c {
                AlarmChange::Raised(k) => (4, format!("ALARM: {}", k.words())),
                AlarmChange::Acknowledged(k) => {
                    (2, format!("staff acknowledged the alarm: {}", k.words()))
                }
                AlarmChange::Cleared(k) => (2, format!("alarm cleared: {}", k.words())),
            };
            record(rec, now, level, &text);
            self.log.push(now, text);
        }
    }
}

/// A panel line in the recording, as `foxglove.Log` on the panel's channel (the supervisor's
/// events channel carries the supervisor's alone: a replay compares them one for one).
fn record(rec: Option<&RecordHandle>, at: Time, level: u8, text: &str) {
    if let Some(rec) = rec {
        let value = foxglove_log(rec.log_time(at), level, "staff-panel", text, None);
        rec.record(topics::SITE_PANEL, at, value);
    }
}
