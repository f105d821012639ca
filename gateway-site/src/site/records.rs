//! What the control loop writes to the recording besides the journal: supervisor events as
//! `foxglove.Log`, security records under core's budget, the arm's poses as `/tf`.

use gateway_core::gate::budget::Budget;
use gateway_core::gate::Gate;
use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::panel::Alarms;
use gateway_core::record::journal::{self, Entry, Input, Output};
use gateway_core::record::{foxglove_log, foxglove_time, topics};
use gateway_core::supervisor::{Event, EventKind, State, Supervisor};
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;

/// Make one call through the gate and the supervisor and record it with its result (the
/// journal replay reads it back).
pub fn call(
    (gate, sup, alarms): (&mut Gate, &mut Supervisor, &mut Alarms),
    rec: Option<&RecordHandle>,
    input: Input,
) -> Output {
    let output = journal::apply(gate, sup, alarms, &input);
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

/// `/tf`: the arm's chain as `foxglove.FrameTransforms`, each frame relative to its parent as
/// the URDF names them (`robot_base` → `link_1` … `link_7` → `flange` → `magnet`;
/// [`gateway_core::kinematics::ArmModel::chain`]), so Foxglove's 3D panel places the URDF's links
/// (`/robot_description`) from it, and the magnet in the base frame is the chain's product.
pub fn poses(ns: u64, arm: &ArmModel, q: &JointVector) -> serde_json::Value {
    use gateway_core::kinematics::urdf::link_name;
    let chain = arm.chain(q);
    let n = chain.len();
    let name = |i: usize| match i {
        i if i + 2 == n => "flange".to_string(),
        i if i + 1 == n => "magnet".to_string(),
        i => link_name(i + 1),
    };
    let parent = |i: usize| match i {
        0 => "robot_base".to_string(),
        i => name(i - 1),
    };
    let transforms: Vec<serde_json::Value> = chain
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (t, r) = (p.translation.vector, p.rotation);
            serde_json::json!({
                "timestamp": foxglove_time(ns),
                "parent_frame_id": parent(i),
                "child_frame_id": name(i),
                "translation": {"x": t.x, "y": t.y, "z": t.z},
                "rotation": {"x": r.i, "y": r.j, "z": r.k, "w": r.w},
            })
        })
        .collect();
    serde_json::json!({ "transforms": transforms })
}
