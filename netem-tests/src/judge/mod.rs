//! Judging a run from what the gateways recorded: the site's journal (every command with its
//! decision, every tick's status, every event) and the remote's sent commands.
//!
//! Ground truth for a command's age comes from outside the supervisor: both processes run on
//! this machine and stamp their records with the same wall clock, so a command's true one-way
//! age is the site's receive log time minus the remote's send log time, independent of the
//! supervisor's clock-offset estimate (and of a stepped remote message clock).

use std::collections::HashMap;

use serde::Serialize;

use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::record::journal::{Delivered, Entry, Input, Output};
use gateway_core::record::{self, topics};
use gateway_core::supervisor::{Decision, Event, EventKind, Reason, State};
use gateway_core::time::Time;

use crate::run::{Broken, RunOutput};
use crate::scenario::{Fault, Scenario};

mod expect;
mod windows;

use expect::expected_checks;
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

fn state_index(s: State) -> u8 {
    s.code()
}

/// A recorded command and the decision on it: the envelope form the site records (issue #12:
/// the raw bytes through the session gate) or the decoded form of earlier recordings.
fn command_entry(e: Entry) -> Option<(Time, TeleopCommand, Decision)> {
    match (e.input, e.output) {
        (
            Input::Envelope { at, .. },
            Output::Envelope(Ok(Delivered::Command { command, decision })),
        ) => Some((at, command, decision)),
        (Input::Command { at, command }, Output::Decision(decision)) => {
            Some((at, command, decision))
        }
        _ => None,
    }
}

/// The link sample a journal entry gave, if it is a probe reply the site used: one checked by
/// the gate as an envelope (`/site/latency` since the gate moved into core), or an older
/// recording's reply handed to the supervisor directly.
fn link_sample(e: Entry) -> Option<gateway_core::latency::LinkSample> {
    match e.output {
        Output::Envelope(Ok(Delivered::ProbeReply {
            sample: Ok(sample), ..
        }))
        | Output::Sample(Ok(sample)) => Some(sample),
        _ => None,
    }
}

/// The smallest round trip the site measured, ms (0 if it measured none: then it took no
/// command either, having no clock sync). Half of it bounds the error of the site's
/// clock-offset estimate, the tolerance `stale_commands_applied` grants (docs/netem.md). Until
/// this read the gate's envelope entries it found none in any recording and granted 0.
fn smallest_rtt_ms(messages: &[record::RecordedMessage]) -> f64 {
    let min = messages
        .iter()
        .filter(|m| m.topic == topics::SITE_LATENCY)
        .filter_map(|m| serde_json::from_slice::<Entry>(&m.data).ok())
        .filter_map(link_sample)
        .map(|s| s.rtt.as_secs_f64() * 1e3)
        .fold(f64::INFINITY, f64::min);
    if min.is_finite() {
        min
    } else {
        0.0
    }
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
    let ttl = st.command_ttl.as_secs_f64() * 1e3;
    let max_age = st.command_max_age.as_secs_f64() * 1e3;
    let policy = |rtt_s: f64| {
        if rtt_s <= st.rtt_full {
            1.0
        } else if rtt_s <= st.rtt_floor {
            1.0 - (1.0 - st.floor_scale) * (rtt_s - st.rtt_full) / (st.rtt_floor - st.rtt_full)
        } else if rtt_s <= st.rtt_hold {
            st.floor_scale
        } else {
            0.0
        }
    };
    let epoch = header.epoch_unix_ns;
    let t0 = out.t0_unix_ns;
    let scen_s = |site_ns: u64| (epoch + site_ns) as f64 * 1e-9 - t0 as f64 * 1e-9;

    // The remote's send times by sequence number.
    let sent_wall = sent_times(&out.remote_recording);

    // Fault windows in scenario seconds: (start, end, label).
    let windows = fault_windows(scenario);
    // The remote says goodbye at the end of its run: the stop that follows is the session's end.
    let end_window = (
        scenario.duration_s - 0.5,
        f64::INFINITY,
        "session end".to_string(),
    );
    // A stop is explained by a window if it falls within it or up to a second after it ends.
    let explained =
        |t: f64| t >= end_window.0 || windows.iter().any(|(a, b, _)| t >= *a && t <= b + 1.0);

    let mut m = Metrics::default();
    let mut series = Series::default();
    let mut stale_applied = 0u64;
    let mut order_violations = 0u64;
    let mut last_seq: HashMap<u64, u64> = HashMap::new();
    let mut one_way = Vec::new();
    let mut view_ages = Vec::new();
    let mut rtts = Vec::new();
    let mut policy_violations = 0u64;
    let mut teleop_ticks = 0u64;
    let mut last_held_accept: Option<u64> = None;
    let mut released_since_stop = true;
    let mut rearm_violations = 0u64;
    // The last two tick times: a stop event follows the tick that stopped, and the interval that
    // matters is the one before that tick.
    let mut ticks_at: (Option<u64>, Option<u64>) = (None, None);
    let mut stop_margin_max = f64::NEG_INFINITY;
    let mut reached_teleop = false;
    // Scenario times at which motion went from allowed to held (fault → stop is judged on
    // these: a stale view that scales motion to zero stops it as surely as a state change).
    let mut held_changes: Vec<(f64, bool)> = Vec::new();
    let mut was_held = true;
    let min_rtt_ms = smallest_rtt_ms(&site.messages);
    let age_tolerance = min_rtt_ms / 2.0 + 3.0;

    for msg in &site.messages {
        match msg.topic.as_str() {
            topics::SITE_COMMAND => {
                let Some((at, command, decision)) = serde_json::from_slice::<Entry>(&msg.data)
                    .ok()
                    .and_then(command_entry)
                else {
                    // Never skipped silently: a command channel the judge cannot read would
                    // make every command check below vacuous.
                    anyhow::bail!(
                        "a /site/command record at {} ns is not a command entry this judge reads",
                        msg.log_time
                    );
                };
                match decision {
                    Decision::Accepted { .. } => {
                        m.accepted += 1;
                        if let Some(sent) = sent_wall.get(&command.seq) {
                            let age = (epoch + at.as_nanos()) as f64 * 1e-6 - *sent as f64 * 1e-6;
                            one_way.push(age);
                            if age > max_age + age_tolerance {
                                stale_applied += 1;
                            }
                        }
                        let last = last_seq.entry(command.session.0).or_insert(0);
                        if command.seq <= *last {
                            order_violations += 1;
                        }
                        *last = command.seq;
                        if command.deadman {
                            last_held_accept = Some(at.as_nanos());
                        } else {
                            released_since_stop = true;
                        }
                    }
                    Decision::Rejected(r) => {
                        *m.rejected.entry(r.name().to_string()).or_insert(0) += 1;
                    }
                }
            }
            topics::SITE_TICK => {
                let Ok(Entry {
                    input: Input::Tick { at, measured, .. },
                    output: Output::Tick { output, .. },
                }) = serde_json::from_slice::<Entry>(&msg.data)
                else {
                    continue;
                };
                m.ticks += 1;
                let s = &output.status;
                // Motion held: out of Teleop, or scaled to zero (latency hold, stale view).
                let held =
                    s.state != State::Teleop || s.latency_scale <= 0.0 || s.view_scale <= 0.0;
                if held != was_held {
                    held_changes.push((scen_s(at.as_nanos()), held));
                }
                was_held = held;
                if s.state == State::Teleop {
                    teleop_ticks += 1;
                    if let Some(v) = s.view_age {
                        view_ages.push(v.as_secs_f64() * 1e3);
                    }
                }
                if let Some(rtt) = s.rtt {
                    let r = rtt.as_secs_f64();
                    rtts.push(r * 1e3);
                    if s.latency_scale > policy(r) + 1e-9 {
                        policy_violations += 1;
                    }
                    if m.ticks.is_multiple_of(25) {
                        series.scale_vs_rtt.push((r * 1e3, s.latency_scale));
                    }
                }
                if let Some(q) = measured.q {
                    let e = (q - s.q).amax().to_degrees();
                    m.tracking_error_max_deg = m.tracking_error_max_deg.max(e);
                }
                ticks_at = (ticks_at.1, Some(at.as_nanos()));
            }
            topics::SITE_EVENT => {
                let Ok(v) = serde_json::from_slice::<serde_json::Value>(&msg.data) else {
                    continue;
                };
                let Ok(ev) = serde_json::from_value::<Event>(v["event"].clone()) else {
                    continue;
                };
                let EventKind::StateChanged { from, to, reason } = ev.kind else {
                    continue;
                };
                let at = ev.at.as_nanos();
                series.states.push((scen_s(at), state_index(to)));
                if to == State::Teleop {
                    reached_teleop = true;
                    if !released_since_stop {
                        rearm_violations += 1;
                    }
                }
                if matches!(
                    to,
                    State::Stopping | State::Hold | State::EStop | State::Fault
                ) && from == State::Teleop
                {
                    let t = scen_s(at);
                    let since =
                        last_held_accept.map_or(f64::NAN, |l| (at - l.min(at)) as f64 * 1e-6);
                    let before = if ticks_at.1 == Some(at) {
                        ticks_at.0
                    } else {
                        ticks_at.1
                    };
                    let interval = before.map_or(0.0, |p| (at - p.min(at)) as f64 * 1e-6);
                    let released = reason.contains(Reason::DEADMAN_RELEASED);
                    // A release is itself the first half of the re-arm.
                    released_since_stop = released;
                    if reason.contains(Reason::COMMAND_EXPIRED) && since.is_finite() {
                        // The deadman: the stop comes at the first tick after the TTL.
                        stop_margin_max = stop_margin_max
                            .max(since - (ttl + interval.max(st.period.as_secs_f64() * 1e3) + 1.0));
                    }
                    if !released {
                        m.stops.push(StopInfo {
                            t_s: t,
                            cause: reason.names(),
                            since_last_command_ms: since,
                            explained: explained(t),
                        });
                    }
                }
            }
            _ => {}
        }
    }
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
    fn the_smallest_round_trip_is_read_from_the_gates_probe_reply_entries() {
        use gateway_core::gate::Bytes;
        use gateway_core::latency::{LinkSample, ProbeReply};
        use gateway_core::time::RemoteTime;
        let entry = |rtt_ms: u64, used: bool| {
            let sample = LinkSample {
                at: Time::from_millis(5_000),
                rtt: std::time::Duration::from_millis(rtt_ms),
                offset_ns: 4_000_000_000,
            };
            let e = Entry {
                input: Input::Envelope {
                    at: Time::from_millis(5_000),
                    bytes: Bytes(vec![1, 2, 3]),
                },
                output: Output::Envelope(Ok(Delivered::ProbeReply {
                    reply: ProbeReply {
                        id: 1,
                        t2: RemoteTime(1),
                        t3: RemoteTime(2),
                    },
                    sample: if used {
                        Ok(sample)
                    } else {
                        Err(gateway_core::latency::ReplyError::UnknownProbe)
                    },
                })),
            };
            record::RecordedMessage {
                topic: topics::SITE_LATENCY.to_string(),
                log_time: 0,
                data: serde_json::to_vec(&e).unwrap(),
            }
        };
        let messages = [entry(1344, true), entry(1125, true), entry(3, false)];
        assert_eq!(smallest_rtt_ms(&messages), 1125.0);
        assert_eq!(smallest_rtt_ms(&[]), 0.0);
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
