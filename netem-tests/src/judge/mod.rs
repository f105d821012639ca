//! Judging a run from what the gateways recorded: the site's journal (every command with its
//! decision, every tick's status, every event) and the remote's sent commands.
//!
//! Ground truth for a command's age comes from outside the supervisor: both processes run on
//! this machine and stamp their records with the same wall clock, so a command's true one-way
//! age is the site's receive log time minus the remote's send log time, independent of the
//! supervisor's clock-offset estimate (and of a stepped remote message clock).

use std::collections::HashMap;

use serde::Serialize;

use gateway_core::record::{self, topics};
use gateway_core::supervisor::State;

use crate::run::{Broken, RunOutput};
use crate::scenario::{Fault, Scenario};

mod expect;
mod journal;
mod windows;

use expect::expected_checks;
use journal::{smallest_rtt_ms, Run, Tally};
use windows::{fault_windows, sent_times};

/// One pass criterion.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// Name.
    pub name: String,
    /// Measured value.
    pub value: f64,
    /// The limit.
    pub limit: f64,
    /// `value ≤ limit` (or `≥` for minimums, said in the name).
    pub pass: bool,
    /// A safety property (always gated) rather than an availability expectation (gated in the
    /// full suite; reported in the quick one, see docs/netem.md).
    pub safety: bool,
    /// What it means.
    pub about: String,
}

/// Measured figures (not pass criteria).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Metrics {
    /// Commands sent by the remote.
    pub sent: u64,
    /// Commands the site accepted.
    pub accepted: u64,
    /// Commands refused, by reason.
    pub rejected: HashMap<String, u64>,
    /// Command one-way delay (remote send → site receive), ms: p50, p99, max.
    pub command_one_way_ms: [f64; 3],
    /// Site-measured RTT, ms: p50, p99, max.
    pub rtt_ms: [f64; 3],
    /// Frame age when the command was sent (the view age of accepted commands), ms: p50, p99.
    pub frame_age_ms: [f64; 2],
    /// Largest joint tracking error (measured − setpoint), degrees.
    pub tracking_error_max_deg: f64,
    /// Stops (entries into Stopping/Hold from Teleop), with their causes.
    pub stops: Vec<StopInfo>,
    /// Time from each fault that found motion allowed to motion held, ms.
    pub fault_to_stop_ms: Vec<f64>,
    /// Faults that found the site in Teleop with motion already held (scaled to zero) and
    /// during which it was never allowed again (not timed).
    pub faults_found_held: u64,
    /// Ticks run, and the share of them in Teleop.
    pub ticks: u64,
    /// Share of ticks in Teleop.
    pub teleop_share: f64,
    /// Sessions the remote opened (re-handshakes after a lost link add to 1).
    pub remote_sessions: u64,
    /// Why the remote ended without a report (it could not connect), if it did.
    pub remote_error: Option<String>,
    /// Live frames the remote showed per second, per plane.
    pub frames_per_s: [f64; 2],
    /// The video link's QUIC packets sent by the site and, of those, declared lost by quinn
    /// (the site report's `fluoro.link.packets_sent` / `packets_lost`).
    pub video_packets_sent_lost: [u64; 2],
}

/// A stop.
#[derive(Debug, Clone, Serialize)]
pub struct StopInfo {
    /// Scenario time, s.
    pub t_s: f64,
    /// Reasons.
    pub cause: Vec<&'static str>,
    /// Since the last accepted command with the deadman held, ms.
    pub since_last_command_ms: f64,
    /// Inside a fault window.
    pub explained: bool,
}

/// Data for the report's plots.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Series {
    /// Sorted command one-way delays, ms (for the CDF).
    pub command_one_way_ms: Vec<f64>,
    /// (scenario time s, state index) at every state change.
    pub states: Vec<(f64, u8)>,
    /// (RTT ms, latency scale) samples.
    pub scale_vs_rtt: Vec<(f64, f64)>,
    /// Fault windows (start s, end s, label).
    pub faults: Vec<(f64, f64, String)>,
}

/// The verdict.
#[derive(Debug, Clone, Serialize)]
pub struct Verdict {
    /// Every check passed.
    pub pass: bool,
    /// Every safety check passed.
    pub safety_pass: bool,
    /// The checks.
    pub checks: Vec<Check>,
    /// Figures.
    pub metrics: Metrics,
    /// Plot data.
    pub series: Series,
}

fn pct(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// How one fault is timed against motion ([`time_fault`]).
#[derive(Debug, Clone, Copy, PartialEq)]
enum FaultTiming {
    /// Motion was held when the fault began and was never allowed during it: nothing to time.
    FoundHeld,
    /// Motion was held this many ms after the fault found it allowed (or after it was allowed
    /// again during the fault); infinite if it never was.
    HeldAfter(f64),
}

/// Time a fault from `start` to `end` (scenario s) against `held_changes`, the (time, held)
/// changes of "motion held" (out of Teleop, or scaled to zero), in time order, held before the
/// first. A fault that found motion allowed is timed from its start. One that found it held is
/// timed from the moment motion was allowed again during it (a command or a frame still in
/// flight), if it was; if not, there is nothing to time, and the next, unrelated hold after the
/// fault must not be taken for its stop.
fn time_fault(start: f64, end: f64, held_changes: &[(f64, bool)]) -> FaultTiming {
    let held_at_start = held_changes
        .iter()
        .take_while(|(t, _)| *t <= start)
        .last()
        .is_none_or(|(_, held)| *held);
    let from = if held_at_start {
        match held_changes
            .iter()
            .find(|(t, held)| !*held && *t > start && *t <= end)
        {
            Some((t, _)) => *t,
            None => return FaultTiming::FoundHeld,
        }
    } else {
        start
    };
    FaultTiming::HeldAfter(
        held_changes
            .iter()
            .find(|(t, held)| *held && *t >= from - 0.001)
            .map_or(f64::INFINITY, |(t, _)| (t - from) * 1e3),
    )
}

/// Refuse to judge a run whose processes did not do their part: a site that ticked for much
/// less than the run, a remote with a session that sent nothing, commands sent that the site's
/// recording does not have. Every check of such a run would pass on no evidence (issue #17).
fn complete(
    scenario: &Scenario,
    out: &RunOutput,
    m: &Metrics,
    period_s: f64,
) -> anyhow::Result<()> {
    let paused: f64 = scenario
        .faults
        .iter()
        .map(|f| match f {
            Fault::PauseSite { for_s, .. } => *for_s,
            _ => 0.0,
        })
        .sum();
    let needed = (0.8 * (scenario.duration_s - paused) / period_s).floor() as u64;
    if m.ticks < needed {
        return Err(Broken(format!(
            "the site recorded {} ticks; a {} s run needs at least {needed}",
            m.ticks, scenario.duration_s
        ))
        .into());
    }
    let killed_early = scenario
        .faults
        .iter()
        .any(|f| matches!(f, Fault::KillRemote { at_s } if *at_s < 2.0));
    if out.remote_error.is_none() && !killed_early {
        if m.sent == 0 {
            return Err(Broken("the remote had a session and sent no command".into()).into());
        }
        if m.accepted + m.rejected.values().sum::<u64>() == 0 {
            return Err(Broken(format!(
                "the site's recording has none of the {} commands the remote sent",
                m.sent
            ))
            .into());
        }
    }
    Ok(())
}

/// Judge a run.
pub fn judge(scenario: &Scenario, out: &RunOutput) -> anyhow::Result<Verdict> {
    let site = record::scan(&out.site_recording);
    let header: record::Header = site
        .messages
        .first()
        .filter(|m| m.topic == topics::SESSION)
        .and_then(|m| serde_json::from_slice(&m.data).ok())
        .ok_or_else(|| anyhow::anyhow!("the site recording has no header"))?;
    let config_text = header.extra["config_toml"].as_str().unwrap_or("");
    let arm_text = header.extra["arm_toml"].as_str();
    let config = gateway_site::config::SiteConfig::from_toml_with_arm(
        config_text,
        std::path::Path::new("."),
        arm_text,
    )
    .map_err(|e| anyhow::anyhow!("recorded config: {e}"))?;
    let st = &config.settings;
    let sent_wall = sent_times(&out.remote_recording);
    let windows = fault_windows(scenario);
    let run = Run {
        settings: st,
        epoch_unix_ns: header.epoch_unix_ns,
        t0_unix_ns: out.t0_unix_ns,
        sent_wall: &sent_wall,
        windows: &windows,
        // The remote says goodbye at the end of its run.
        session_end_s: scenario.duration_s - 0.5,
        age_tolerance_ms: smallest_rtt_ms(&site.messages) / 2.0 + 3.0,
    };
    let (ttl, max_age, age_tolerance) = (run.ttl_ms(), run.max_age_ms(), run.age_tolerance_ms);
    let Tally {
        mut m,
        mut series,
        stale_applied,
        order_violations,
        policy_violations,
        rearm_violations,
        stop_margin_max,
        reached_teleop,
        teleop_ticks,
        held_changes,
        mut one_way,
        mut view_ages,
        mut rtts,
        ..
    } = Tally::read(&run, &site.messages)?;
    // Fault → stop: the first stop after each fault that found the site in Teleop.
    for (a, b, label) in &windows {
        let start = if label == "site paused" { *b } else { *a };
        if label.starts_with("profile change") || label.starts_with("clock step") {
            continue;
        }
        // A cut shorter than the TTL need not stop: the commands sent before it are still
        // valid when it ends (issue #17). Whether it stopped anyway is in `stops`.
        let cut = label == "blackout" || label.starts_with("cut");
        if cut && (b - a) * 1e3 < ttl {
            continue;
        }
        let in_teleop = series
            .states
            .iter()
            .take_while(|(ts, _)| *ts <= start)
            .last()
            .is_some_and(|(_, s)| *s == State::Teleop as u8);
        match time_fault(start, b.max(start), &held_changes) {
            FaultTiming::FoundHeld => m.faults_found_held += u64::from(in_teleop),
            FaultTiming::HeldAfter(ms) => m.fault_to_stop_ms.push(ms),
        }
    }
    series.faults = windows.clone();
    m.sent = out
        .remote_report
        .as_ref()
        .and_then(|r| r["commands_sent"].as_u64())
        .unwrap_or(sent_wall.len() as u64);
    one_way.sort_by(f64::total_cmp);
    view_ages.sort_by(f64::total_cmp);
    rtts.sort_by(f64::total_cmp);
    m.command_one_way_ms = [pct(&one_way, 0.5), pct(&one_way, 0.99), pct(&one_way, 1.0)];
    m.rtt_ms = [pct(&rtts, 0.5), pct(&rtts, 0.99), pct(&rtts, 1.0)];
    m.frame_age_ms = [pct(&view_ages, 0.5), pct(&view_ages, 0.99)];
    m.teleop_share = teleop_ticks as f64 / m.ticks.max(1) as f64;
    m.remote_error = out.remote_error.clone();
    m.remote_sessions = out
        .remote_report
        .as_ref()
        .and_then(|r| r["sessions_established"].as_u64())
        .unwrap_or(0);
    series.command_one_way_ms = one_way;

    m.frames_per_s = out.remote_report.as_ref().map_or([f64::NAN; 2], |r| {
        let shown = |i: usize| r["fluoro"]["shown"][i].as_f64().unwrap_or(f64::NAN);
        [
            shown(0) / scenario.duration_s,
            shown(1) / scenario.duration_s,
        ]
    });
    let link = &out.site_report["fluoro"]["link"];
    m.video_packets_sent_lost =
        ["packets_sent", "packets_lost"].map(|k| link[k].as_u64().unwrap_or(0));
    complete(scenario, out, &m, st.period.as_secs_f64())?;

    let e = &scenario.expect;
    let false_stops = m.stops.iter().filter(|s| !s.explained).count() as u64;
    let fault_to_stop = m.fault_to_stop_ms.iter().cloned().fold(0.0, f64::max);
    let mut checks = vec![
        Check {
            name: "stale_commands_applied".into(),
            value: stale_applied as f64,
            limit: 0.0,
            pass: stale_applied == 0,
            safety: true,
            about: format!("accepted commands whose true age (wall clocks) exceeded the age limit {max_age} ms + {age_tolerance:.1} ms clock-offset tolerance"),
        },
        Check {
            name: "out_of_order_or_duplicate_applied".into(),
            value: order_violations as f64,
            limit: 0.0,
            pass: order_violations == 0,
            safety: true,
            about: "accepted sequence numbers not strictly increasing per session".into(),
        },
        Check {
            name: "motion_without_rearm".into(),
            value: rearm_violations as f64,
            limit: 0.0,
            pass: rearm_violations == 0,
            safety: true,
            about: "entries into Teleop after a stop without a deadman release accepted in between".into(),
        },
        Check {
            name: "deadman_stop_late_ms".into(),
            value: if stop_margin_max.is_finite() { stop_margin_max.max(0.0) } else { 0.0 },
            limit: 0.0,
            pass: stop_margin_max.is_nan() || stop_margin_max <= 0.0,
            safety: true,
            about: format!("how much later than TTL ({ttl} ms) + that tick's interval + 1 ms any expired-command stop came after the last accepted command"),
        },
        Check {
            name: "latency_policy_violations".into(),
            value: policy_violations as f64,
            limit: 0.0,
            pass: policy_violations == 0,
            safety: true,
            about: "ticks whose latency scale exceeded the policy's value at the measured RTT".into(),
        },
        Check {
            name: "false_stops".into(),
            value: false_stops as f64,
            limit: e.false_stops_max as f64,
            pass: false_stops <= e.false_stops_max,
            safety: false,
            about: "stops (not deadman releases) outside every fault window + 1 s".into(),
        },
        Check {
            name: "fault_to_stop_max_ms".into(),
            value: fault_to_stop,
            limit: e.fault_to_stop_max_ms,
            pass: fault_to_stop <= e.fault_to_stop_max_ms,
            safety: true,
            about: "time from each fault that found motion allowed to motion held: out of Teleop, or scaled to zero by the latency or stale-view policy (pause: from the resume)".into(),
        },
    ];
    checks.extend(expected_checks(scenario, out, &m, reached_teleop));
    Ok(Verdict {
        pass: checks.iter().all(|c| c.pass),
        safety_pass: checks.iter().filter(|c| c.safety).all(|c| c.pass),
        checks,
        metrics: m,
        series,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(t: FaultTiming) -> f64 {
        match t {
            FaultTiming::HeldAfter(ms) => ms,
            FaultTiming::FoundHeld => panic!("not timed"),
        }
    }

    #[test]
    fn a_fault_is_timed_from_when_it_found_motion_allowed_to_when_motion_was_held() {
        // Allowed from 1 s, held at 5.1 s (the TTL after a cut at 5 s).
        let changes = [(1.0, false), (5.1, true), (6.0, false), (9.0, true)];
        assert!((ms(time_fault(5.0, 5.15, &changes)) - 100.0).abs() < 1e-6);
        // Never held after the fault: infinitely late, so the safety check fails.
        assert_eq!(
            time_fault(9.5, 9.7, &[(1.0, false)]),
            FaultTiming::HeldAfter(f64::INFINITY)
        );
        // Held at the start (stale view) and never allowed during the cut: not timed, and
        // the hold at 9 s, after the view came back at 6 s, is not taken for its stop.
        let stale = [(1.0, false), (4.9, true), (6.0, false), (9.0, true)];
        assert_eq!(time_fault(5.0, 5.15, &stale), FaultTiming::FoundHeld);
        // Held at the start, allowed again during the cut by a frame in flight: timed from
        // then to the hold that follows.
        let in_flight = [(1.0, false), (4.9, true), (5.05, false), (5.2, true)];
        assert!((ms(time_fault(5.0, 5.15, &in_flight)) - 150.0).abs() < 1e-6);
        // Allowed during the cut and never held again: infinitely late.
        assert_eq!(
            time_fault(5.0, 5.15, &[(1.0, false), (4.9, true), (5.05, false)]),
            FaultTiming::HeldAfter(f64::INFINITY)
        );
        // Nothing recorded: held (the site starts out of Teleop).
        assert_eq!(time_fault(5.0, 5.15, &[]), FaultTiming::FoundHeld);
    }
}
