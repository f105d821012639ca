//! The control loop's side of the staff panel page (issue #15): taps in, the panel's state out.
//!
//! The loop drains the taps each tick (staff actions go through the journal like the terminal
//! panel's keys; x-ray and alarm acknowledgements are handled here and logged), feeds core's
//! [`Alarms`] and [`EventLog`], and at [`STATE_RATE_HZ`] hands the page a fresh
//! [`PanelState`]. Alarms and acknowledgements are also written to the recording, on the panel's
//! own channel (`/site/panel`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Duration;

use gateway_core::panel::{
    event_words, AlarmChange, Alarms, Conditions, EventLog, PanelCommand, PanelInputs, PanelState,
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
    alarms: Alarms,
    log: EventLog,
    every: u64,
}

/// A staff action a tap asked for, with when it was tapped.
pub struct Tap {
    /// The action.
    pub action: StaffAction,
    /// The page's time of the tap, Unix ms.
    pub tapped_unix_ms: Option<f64>,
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
            alarms: Alarms::new(),
            log: EventLog::new(),
            every: ((1.0 / STATE_RATE_HZ) / dt.as_secs_f64()).round().max(1.0) as u64,
        }
    }

    /// This tick's taps: staff actions for the supervisor; x-ray and acknowledgements done here.
    pub fn drain(&mut self, now: Time, rec: Option<&RecordHandle>) -> Vec<Tap> {
        let mut out = Vec::new();
        while let Ok(tap) = self.taps.try_recv() {
            match tap.command {
                PanelCommand::Staff(action) => out.push(Tap {
                    action,
                    tapped_unix_ms: tap.tapped_unix_ms,
                }),
                PanelCommand::XRay(on) => {
                    self.xray_on.store(on, Ordering::Relaxed);
                }
                PanelCommand::Acknowledge(kind) => match self.alarms.acknowledge(kind) {
                    Some(changes) => self.alarm_changes(now, &changes, rec),
                    None => self
                        .log
                        .push(now, format!("no alarm to acknowledge: {kind:?}")),
                },
            }
        }
        out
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

    /// After the tick: the alarms from this tick's conditions, and at its rate the page's state.
    #[allow(clippy::too_many_arguments)]
    pub fn after_tick(
        &mut self,
        now: Time,
        tick: u64,
        status: &Status,
        participants: &[gateway_core::gate::Participant],
        estop_input: bool,
        recording_stopped: Option<String>,
        rec: Option<&RecordHandle>,
    ) {
        if !tick.is_multiple_of(self.every) {
            return;
        }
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
        let certificate_left = self
            .certificate_end_unix
            .map(|end| Duration::from_secs((end - certs::identity::unix_now()).max(0) as u64));
        let conditions = Conditions {
            recording_stopped,
            certificate_left,
            authority: Some(status.authority),
            reasons: status.reasons,
        };
        let changes = self.alarms.update(now, &conditions);
        self.alarm_changes(now, &changes, rec);
        let state = PanelState::build(PanelInputs {
            at: now,
            state: status.state,
            reasons: status.reasons,
            authority: status.authority,
            participants,
            xray_on: xray,
            estop_input,
            alarms: &self.alarms,
            log: &self.log,
            log_lines: PAGE_LOG_LINES,
        });
        if let Ok(json) = serde_json::to_string(&state) {
            self.shared.set_state(json);
        }
    }

    fn alarm_changes(&mut self, now: Time, changes: &[AlarmChange], rec: Option<&RecordHandle>) {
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
