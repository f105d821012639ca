//! What the control loop writes to the recording besides the journal: supervisor events as
//! `foxglove.Log`, security records under core's budget, the arm's poses as `/tf`.

use gateway_core::gate::budget::Budget;
use gateway_core::gate::Gate;
use gateway_core::kinematics::ForwardKinematics;
use gateway_core::record::journal::{self, Entry, Input, Output};
use gateway_core::record::{foxglove_log, foxglove_time, topics};
use gateway_core::supervisor::{Event, EventKind, State, Supervisor};
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;

/// Make one call through the gate and the supervisor and record it with its result (the
/// journal replay reads it back).
pub fn call(
    gate: &mut Gate,
    sup: &mut Supervisor,
    rec: Option<&RecordHandle>,
    input: Input,
) -> Output {
    let output = journal::apply(gate, sup, &input);
    if let Some(rec) = rec {
        let at = input.at();
        let entry = Entry {
            input,
            output: output.clone(),
        };
        rec.record(entry.topic(), at, entry);
    }
    output
}

/// Record a supervisor event as `foxglove.Log` with the structured event attached.
pub fn event(rec: &RecordHandle, ev: &Event) {
    let (level, text) = match &ev.kind {
        EventKind::StateChanged { from, to, reason } => (
            match to {
                State::EStop | State::Fault => 4,
                State::Stopping | State::Hold => 3,
                _ => 2,
            },
            format!(
                "{} → {} ({})",
                from.name(),
                to.name(),
                reason.names().join(",")
            ),
        ),
        EventKind::Staff { action, result } => (
            if result.is_ok() { 2 } else { 3 },
            format!("staff {action:?}: {result:?}"),
        ),
        EventKind::LimitEngaged(l) => (3, format!("limit engaged: {}", l.names().join(","))),
        EventKind::EStopInput(p) => (if *p { 4 } else { 2 }, format!("e-stop input pressed={p}")),
        other => (2, format!("{other:?}")),
    };
    let at = ev.at;
    let value = foxglove_log(
        rec.log_time(at),
        level,
        "supervisor",
        &text,
        Some(journal::event_value(ev)),
    );
    rec.record(topics::SITE_EVENT, at, value);
}

/// Security records under core's [`Budget`], so that a flood of forged packets cannot fill the
/// recorder's critical queue (every refusal is journaled and counted regardless).
#[derive(Default)]
pub struct SecurityLog {
    budget: Budget,
}

impl SecurityLog {
    /// Record a security event of `kind` if the budget allows; returns the line recorded (the
    /// staff panel's log shows the same lines, under the same budget).
    pub fn record(
        &mut self,
        rec: Option<&RecordHandle>,
        at: Time,
        kind: &str,
        detail: String,
    ) -> Option<String> {
        let suppressed = self.budget.admit(at)?;
        let text = if suppressed > 0 {
            format!("{kind}: {detail} (+{suppressed} similar not recorded individually)")
        } else {
            format!("{kind}: {detail}")
        };
        if let Some(rec) = rec {
            let value = foxglove_log(
                rec.log_time(at),
                3,
                "security",
                &text,
                Some(serde_json::json!({ "kind": kind, "suppressed_before": suppressed })),
            );
            rec.record(topics::SITE_SECURITY, at, value);
        }
        Some(text)
    }
}

/// `/tf`: the flange and magnet poses in the robot base frame, as `foxglove.FrameTransforms`.
pub fn poses(ns: u64, fk: &ForwardKinematics) -> serde_json::Value {
    let tf = |child: &str, p: &nalgebra::Isometry3<f64>| {
        let (t, r) = (p.translation.vector, p.rotation);
        serde_json::json!({
            "timestamp": foxglove_time(ns),
            "parent_frame_id": "robot_base",
            "child_frame_id": child,
            "translation": {"x": t.x, "y": t.y, "z": t.z},
            "rotation": {"x": r.i, "y": r.j, "z": r.k, "w": r.w},
        })
    };
    serde_json::json!({ "transforms": [tf("flange", &fk.flange), tf("magnet", &fk.magnet)] })
}
