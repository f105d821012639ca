//! What the journal tests share: the supervisor a journal was made with, and its replay.

#![allow(dead_code)]

use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{Entry, Replay, ReplayReport};
use gateway_core::supervisor::{Settings, Supervisor, SupervisorConfig};
use gateway_core::time::{RemoteTime, Time};

/// The supervisor the test journals run on (fresh view not required: no frames in them).
pub fn supervisor() -> Supervisor {
    let arm = ArmModel::default();
    let mut config = SupervisorConfig::default();
    config.view.require_fresh_view = false;
    let settings = Settings::new(&config, &arm, Default::default()).unwrap();
    let q0 =
        JointVector::from_fn(|i, _| f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i]));
    Supervisor::new(settings, arm, q0, (0.1, 0.05))
}

/// Replay a JSON journal and its events through a fresh gate and supervisor.
pub fn replay(journal: &[String], events: &[serde_json::Value]) -> ReplayReport {
    replay_with(gateway_core::gate::Gate::new(), journal, events)
}

/// As [`replay`], through `gate` (built as the recorded one was).
pub fn replay_with(
    gate: gateway_core::gate::Gate,
    journal: &[String],
    events: &[serde_json::Value],
) -> ReplayReport {
    let mut r = Replay::with_gate(gate, supervisor());
    for line in journal {
        r.entry(&serde_json::from_str::<Entry>(line).unwrap());
    }
    for e in events {
        r.event(e);
    }
    r.finish()
}

/// The remote's clock in the test journals: 5 s ahead of the site's.
pub const REMOTE_OFFSET_NS: i64 = 5_000_000_000;

/// The operator's command `seq` at site time `now`, stamped 20 ms earlier on the remote's clock:
/// a steady diagonal twist, the deadman as given.
pub fn command(session: SessionId, seq: u64, now: Time, deadman: bool) -> TeleopCommand {
    let sent = RemoteTime(now.as_nanos() as i64 + REMOTE_OFFSET_NS - 20_000_000);
    let mut c = TeleopCommand::idle(session, seq, sent, deadman);
    c.twist = [0.3, 0.0, -0.2, 0.0, 0.1, 0.0];
    c
}

/// When the remote receives and answers the probe sent at site time `t1`, on its clock: 10 ms
/// later, turned round in 0.1 ms.
pub fn reply_times(t1: Time) -> (RemoteTime, RemoteTime) {
    let t2 = RemoteTime(t1.as_nanos() as i64 + REMOTE_OFFSET_NS + 10_000_000);
    (t2, RemoteTime(t2.0 + 100_000))
}
