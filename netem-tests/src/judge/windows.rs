//! What the judge reads besides the site's journal: the remote's send times, and the windows
//! in which the scenario's faults explain a stop.

use std::collections::HashMap;

use gateway_core::record::{self, topics};

use crate::relay::Direction;
use crate::scenario::{Fault, Scenario};

/// The remote's send times (its recording's log time) by command sequence number.
pub(super) fn sent_times(remote_recording: &[u8]) -> HashMap<u64, u64> {
    let mut sent_wall = HashMap::new();
    for m in record::scan(remote_recording).messages {
        if m.topic == topics::REMOTE_COMMAND {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data) {
                if let Some(seq) = v["command"]["seq"].as_u64() {
                    sent_wall.insert(seq, m.log_time);
                }
            }
        }
    }
    sent_wall
}

/// The scenario's fault windows in scenario seconds, (start, end, label): blackouts, the
/// faults, cuts, and the schedule's profile changes. A stop inside one (or up to a second
/// after) is explained by it.
pub(super) fn fault_windows(scenario: &Scenario) -> Vec<(f64, f64, String)> {
    let mut windows: Vec<(f64, f64, String)> = scenario
        .blackout_windows()
        .into_iter()
        .map(|(a, b)| (a, b, "blackout".to_string()))
        .collect();
    for f in &scenario.faults {
        match f {
            Fault::KillRemote { at_s } => {
                windows.push((*at_s, scenario.duration_s + 10.0, "remote killed".into()))
            }
            Fault::PauseSite { at_s, for_s } => {
                windows.push((*at_s, at_s + for_s, "site paused".into()))
            }
            Fault::ClockStep { at_s, step_s } => {
                windows.push((*at_s, at_s + 2.0, format!("clock step {step_s} s")))
            }
            // Continuous from the start: no window (it must not explain any stop).
            Fault::ClockDrift { .. } => {}
            // The only path dies with it: a stop is expected, to the end of the run.
            Fault::KillRouter { at_s, router } => windows.push((
                *at_s,
                scenario.duration_s + 10.0,
                format!("router {router} killed"),
            )),
        }
    }
    for (a, b, direction) in scenario.cut_windows() {
        let label = match direction {
            Direction::Up => "cut up (remote → site)",
            Direction::Down => "cut down (site → remote)",
            Direction::Both => "cut both ways",
        };
        windows.push((a, b, label.to_string()));
    }
    for s in &scenario.schedule {
        windows.push((
            s.at_s,
            s.at_s + 2.0,
            format!("profile change: delay {} ms", s.set.delay_ms),
        ));
    }
    windows
}
