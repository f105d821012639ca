//! What the journal tests share: the supervisor a journal was made with, and its replay.

#![allow(dead_code)]

use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::record::journal::{Entry, Replay, ReplayReport};
use gateway_core::supervisor::{Settings, Supervisor, SupervisorConfig};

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
    let mut r = Replay::new(supervisor());
    for line in journal {
        r.entry(&serde_json::from_str::<Entry>(line).unwrap());
    }
    for e in events {
        r.event(e);
    }
    r.finish()
}
