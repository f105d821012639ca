//! The site's journal read message by message: what each command, tick and state change says
//! about the run, tallied for [`super::judge`]'s checks.

use std::collections::HashMap;

use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::record::journal::{Delivered, Entry, Input, Output};
use gateway_core::record::{self, topics};
use gateway_core::supervisor::{Decision, Event, EventKind, Reason, Settings, State};
use gateway_core::time::Time;

use super::{Metrics, Series, StopInfo};

/// What the judge knows of a run before reading its journal: the site's settings, the clocks
/// that put the site's and the remote's records on the scenario's time line, and the faults.
pub(super) struct Run<'a> {
    pub settings: &'a Settings,
    /// The site recording's epoch, Unix ns.
    pub epoch_unix_ns: u64,
    /// The scenario's start, Unix ns.
    pub t0_unix_ns: u64,
    /// The remote's send times by sequence number, Unix ns.
    pub sent_wall: &'a HashMap<u64, u64>,
    /// Fault windows in scenario seconds: (start, end, label).
    pub windows: &'a [(f64, f64, String)],
    /// When the remote says goodbye, scenario s: the stop that follows is the session's end.
    pub session_end_s: f64,
    /// How far past the age limit a command's true age may be, ms: the site's clock-offset
    /// estimate is off by up to half the smallest round trip ([`smallest_rtt_ms`]), plus 3 ms.
    pub age_tolerance_ms: f64,
}

impl Run<'_> {
    /// The command TTL, ms.
    pub fn ttl_ms(&self) -> f64 {
        self.settings.command_ttl.as_secs_f64() * 1e3
    }

    /// The command age limit, ms.
    pub fn max_age_ms(&self) -> f64 {
        self.settings.command_max_age.as_secs_f64() * 1e3
    }

    /// A site time (ns since its recording's epoch) in scenario seconds.
    fn scenario_s(&self, site_ns: u64) -> f64 {
        (self.epoch_unix_ns + site_ns) as f64 * 1e-9 - self.t0_unix_ns as f64 * 1e-9
    }

    /// A stop is explained by a fault window if it falls within it or up to a second after it
    /// ends, or by the session's end.
    fn explained(&self, t: f64) -> bool {
        t >= self.session_end_s || self.windows.iter().any(|(a, b, _)| t >= *a && t <= b + 1.0)
    }

    /// The largest latency scale the policy allows at `rtt_s`.
    fn policy(&self, rtt_s: f64) -> f64 {
        let st = self.settings;
        if rtt_s <= st.rtt_full {
            1.0
        } else if rtt_s <= st.rtt_floor {
            1.0 - (1.0 - st.floor_scale) * (rtt_s - st.rtt_full) / (st.rtt_floor - st.rtt_full)
        } else if rtt_s <= st.rtt_hold {
            st.floor_scale
        } else {
            0.0
        }
    }
}

/// What the journal said, as it was read: the metrics and plot data, and the counts the safety
/// checks are made of.
pub(super) struct Tally {
    pub m: Metrics,
    pub series: Series,
    /// Accepted commands older than the age limit (plus the tolerance), by the wall clocks.
    pub stale_applied: u64,
    /// Accepted sequence numbers not strictly increasing within a session.
    pub order_violations: u64,
    /// Ticks whose latency scale exceeded the policy's at the measured RTT.
    pub policy_violations: u64,
    /// Entries into Teleop after a stop with no deadman release accepted in between.
    pub rearm_violations: u64,
    /// How much later than TTL + the tick's interval + 1 ms an expired-command stop came, ms:
    /// the largest; −∞ with none.
    pub stop_margin_max: f64,
    pub reached_teleop: bool,
    pub teleop_ticks: u64,
    /// (scenario s, held) at each change of "motion held" (out of Teleop, or scaled to zero by
    /// the latency hold or a stale view): fault → stop is judged on these.
    pub held_changes: Vec<(f64, bool)>,
    /// Accepted commands' true one-way ages, ms.
    pub one_way: Vec<f64>,
    /// View ages in Teleop, ms.
    pub view_ages: Vec<f64>,
    /// The site's measured RTTs, ms.
    pub rtts: Vec<f64>,
    last_seq: HashMap<u64, u64>,
    last_held_accept: Option<u64>,
    released_since_stop: bool,
    /// The last two tick times: a stop event follows the tick that stopped, and the interval
    /// that matters is the one before that tick.
    ticks_at: (Option<u64>, Option<u64>),
    was_held: bool,
}

impl Tally {
    /// Read every message of the site's recording.
    pub fn read(run: &Run, messages: &[record::RecordedMessage]) -> anyhow::Result<Tally> {
        let mut t = Tally {
            m: Metrics::default(),
            series: Series::default(),
            stale_applied: 0,
            order_violations: 0,
            policy_violations: 0,
            rearm_violations: 0,
            stop_margin_max: f64::NEG_INFINITY,
            reached_teleop: false,
            teleop_ticks: 0,
            held_changes: Vec::new(),
            one_way: Vec::new(),
            view_ages: Vec::new(),
            rtts: Vec::new(),
            last_seq: HashMap::new(),
            last_held_accept: None,
            released_since_stop: true,
            ticks_at: (None, None),
            was_held: true,
        };
        for msg in messages {
            match msg.topic.as_str() {
                topics::SITE_COMMAND => t.on_command(run, msg)?,
                topics::SITE_TICK => t.on_tick(run, msg),
                topics::SITE_EVENT => t.on_event(run, msg),
                _ => {}
            }
        }
        Ok(t)
    }

    fn on_command(&mut self, run: &Run, msg: &record::RecordedMessage) -> anyhow::Result<()> {
        let Some((at, command, decision)) = serde_json::from_slice::<Entry>(&msg.data)
            .ok()
            .and_then(command_entry)
        else {
            // Never skipped silently: a command channel the judge cannot read would make every
            // command check vacuous.
            anyhow::bail!(
                "a /site/command record at {} ns is not a command entry this judge reads",
                msg.log_time
            );
        };
        match decision {
            Decision::Accepted { .. } => {
                self.m.accepted += 1;
                if let Some(sent) = run.sent_wall.get(&command.seq) {
                    let age =
                        (run.epoch_unix_ns + at.as_nanos()) as f64 * 1e-6 - *sent as f64 * 1e-6;
                    self.one_way.push(age);
                    if age > run.max_age_ms() + run.age_tolerance_ms {
                        self.stale_applied += 1;
                    }
                }
                let last = self.last_seq.entry(command.session.0).or_insert(0);
                if command.seq <= *last {
                    self.order_violations += 1;
                }
                *last = command.seq;
                if command.deadman {
                    self.last_held_accept = Some(at.as_nanos());
                } else {
                    self.released_since_stop = true;
                }
            }
            Decision::Rejected(r) => {
                *self.m.rejected.entry(r.name().to_string()).or_insert(0) += 1;
            }
        }
        Ok(())
    }

    fn on_tick(&mut self, run: &Run, msg: &record::RecordedMessage) {
        let Ok(Entry {
            input: Input::Tick { at, measured, .. },
            output: Output::Tick { output, .. },
        }) = serde_json::from_slice::<Entry>(&msg.data)
        else {
            return;
        };
        self.m.ticks += 1;
        let s = &output.status;
        // Motion held: out of Teleop, or scaled to zero (latency hold, stale view).
        let held = s.state != State::Teleop || s.latency_scale <= 0.0 || s.view_scale <= 0.0;
        if held != self.was_held {
            self.held_changes
                .push((run.scenario_s(at.as_nanos()), held));
        }
        self.was_held = held;
        if s.state == State::Teleop {
            self.teleop_ticks += 1;
            if let Some(v) = s.view_age {
                self.view_ages.push(v.as_secs_f64() * 1e3);
            }
        }
        if let Some(rtt) = s.rtt {
            let r = rtt.as_secs_f64();
            self.rtts.push(r * 1e3);
            if s.latency_scale > run.policy(r) + 1e-9 {
                self.policy_violations += 1;
            }
            if self.m.ticks.is_multiple_of(25) {
                self.series.scale_vs_rtt.push((r * 1e3, s.latency_scale));
            }
        }
        if let Some(q) = measured.q {
            let e = (q - s.q).amax().to_degrees();
            self.m.tracking_error_max_deg = self.m.tracking_error_max_deg.max(e);
        }
        self.ticks_at = (self.ticks_at.1, Some(at.as_nanos()));
    }

    fn on_event(&mut self, run: &Run, msg: &record::RecordedMessage) {
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&msg.data) else {
            return;
        };
        let Ok(ev) = serde_json::from_value::<Event>(v["event"].clone()) else {
            return;
        };
        let EventKind::StateChanged { from, to, reason } = ev.kind else {
            return;
        };
        let at = ev.at.as_nanos();
        self.series.states.push((run.scenario_s(at), to.code()));
        if to == State::Teleop {
            self.reached_teleop = true;
            if !self.released_since_stop {
                self.rearm_violations += 1;
            }
        }
        let stopped = matches!(
            to,
            State::Stopping | State::Hold | State::EStop | State::Fault
        );
        if !(stopped && from == State::Teleop) {
            return;
        }
        let t = run.scenario_s(at);
        let since = self
            .last_held_accept
            .map_or(f64::NAN, |l| (at - l.min(at)) as f64 * 1e-6);
        let before = if self.ticks_at.1 == Some(at) {
            self.ticks_at.0
        } else {
            self.ticks_at.1
        };
        let interval = before.map_or(0.0, |p| (at - p.min(at)) as f64 * 1e-6);
        let released = reason.contains(Reason::DEADMAN_RELEASED);
        // A release is itself the first half of the re-arm.
        self.released_since_stop = released;
        if reason.contains(Reason::COMMAND_EXPIRED) && since.is_finite() {
            // The deadman: the stop comes at the first tick after the TTL.
            let period_ms = run.settings.period.as_secs_f64() * 1e3;
            self.stop_margin_max = self
                .stop_margin_max
                .max(since - (run.ttl_ms() + interval.max(period_ms) + 1.0));
        }
        if !released {
            self.m.stops.push(StopInfo {
                t_s: t,
                cause: reason.names(),
                since_last_command_ms: since,
                explained: run.explained(t),
            });
        }
    }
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
pub(super) fn smallest_rtt_ms(messages: &[record::RecordedMessage]) -> f64 {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
