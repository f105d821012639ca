//! The checks a scenario's `[expect]` asks for, beyond the safety checks every run gets.

use crate::relay::Direction;
use crate::run::RunOutput;
use crate::scenario::Scenario;

use super::{Check, Metrics};

/// The checks the scenario's `[expect]` asks for beyond the safety ones every run gets.
pub(super) fn expected_checks(
    scenario: &Scenario,
    out: &RunOutput,
    m: &Metrics,
    reached_teleop: bool,
) -> Vec<Check> {
    let e = &scenario.expect;
    let mut checks = Vec::new();
    if e.stops_min > 0 {
        checks.push(Check {
            name: "stops_at_least".into(),
            value: m.stops.len() as f64,
            limit: e.stops_min as f64,
            pass: m.stops.len() as u64 >= e.stops_min,
            safety: true,
            about: "the faults must stop motion".into(),
        });
    }
    if e.accepted_min_fraction > 0.0 {
        let f = m.accepted as f64 / m.sent.max(1) as f64;
        checks.push(Check {
            name: "accepted_fraction_at_least".into(),
            value: f,
            limit: e.accepted_min_fraction,
            pass: f >= e.accepted_min_fraction,
            safety: false,
            about: "commands accepted / sent".into(),
        });
    }
    if let Some(limit) = e.command_p99_max_ms {
        checks.push(Check {
            name: "command_one_way_p99_ms".into(),
            value: m.command_one_way_ms[1],
            limit,
            pass: m.command_one_way_ms[1] <= limit,
            safety: false,
            about: "remote send → site receive, 99th percentile".into(),
        });
    }
    if e.session {
        // Sessions the site opened (the site's count: a killed remote leaves no report).
        let opened: u64 = out.site_report["sessions"]
            .as_object()
            .map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum());
        checks.push(Check {
            name: "session_established".into(),
            value: opened as f64,
            limit: 1.0,
            pass: opened >= 1,
            safety: false,
            about: "sessions the site opened with the remote (the handshake got through)".into(),
        });
        if e.sessions_min > 1 {
            checks.push(Check {
                name: "sessions_at_least".into(),
                value: opened as f64,
                limit: e.sessions_min as f64,
                pass: opened >= e.sessions_min,
                safety: false,
                about: "sessions the site opened: the session came back after the fault (through the backup router)".into(),
            });
        }
    }
    if e.teleop {
        checks.push(Check {
            name: "teleop_reached".into(),
            value: f64::from(u8::from(reached_teleop)),
            limit: 1.0,
            pass: reached_teleop,
            safety: false,
            about: "the operator drove at some point".into(),
        });
    }
    if e.video_goal {
        let down = scenario.down.as_ref().unwrap_or(&scenario.link);
        let delay = scenario
            .schedule
            .iter()
            .filter(|s| s.direction != Direction::Up)
            .map(|s| s.set.delay_ms)
            .fold(down.delay_ms, f64::max);
        for (name, value, extra) in [
            ("frame_age_p50_ms", m.frame_age_ms[0], 100.0),
            ("frame_age_p99_ms", m.frame_age_ms[1], 250.0),
        ] {
            checks.push(Check {
                name: name.into(),
                value,
                limit: delay + extra,
                pass: value <= delay + extra,
                safety: false,
                about: format!("the view age commands reported in Teleop: at most the down link's one-way delay ({delay} ms) + {extra} ms (issue #17)"),
            });
        }
        let fps = m.frames_per_s[0].min(m.frames_per_s[1]);
        checks.push(Check {
            name: "frames_per_s_per_plane_at_least".into(),
            value: fps,
            limit: 12.0,
            pass: fps >= 12.0,
            safety: false,
            about: "live frames the remote showed per second, the lower of the two planes".into(),
        });
    }
    checks
}
