//! Replaying a journal: feed a recording's inputs to a fresh gate and supervisor and compare
//! every output with the recorded one ([`Replay`]).

use serde::Serialize;

use super::journal::{apply, Entry, Input, Output};
use crate::gate::Gate;
use crate::panel::Alarms;
use crate::supervisor::{Event, Supervisor};

/// A difference between a replayed and a recorded output.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Divergence {
    /// Index of the entry (or event) in recording order.
    pub index: u64,
    /// The input's time, ns.
    pub at_ns: u64,
    /// What differs.
    pub what: String,
    /// Recorded value (JSON).
    pub recorded: serde_json::Value,
    /// Replayed value (JSON).
    pub replayed: serde_json::Value,
}

/// Feeds recorded entries and events through a fresh supervisor and compares.
///
/// Outputs are compared as JSON values produced by the same serializer on both sides, so the
/// comparison is exact for every finite float and treats a non-finite status value (written as
/// `null`) consistently.
pub struct Replay {
    gate: Gate,
    sup: Supervisor,
    alarms: Alarms,
    /// The authority and reasons of the last tick replayed (what alarm facts must say).
    last_tick: Option<(crate::supervisor::Authority, crate::supervisor::Reason)>,
    entries: u64,
    events: u64,
    pending_events: std::collections::VecDeque<serde_json::Value>,
    divergences: Vec<Divergence>,
    /// Keep at most this many divergences (the count is still exact).
    keep: usize,
    diverged: u64,
}

impl Replay {
    /// Start from a supervisor built exactly as the recorded one was, and an empty gate.
    pub fn new(sup: Supervisor) -> Self {
        Self::with_gate(Gate::new(), sup)
    }

    /// Start from a gate and a supervisor built exactly as the recorded ones were (the gate's
    /// revoked list comes from the recorded configuration).
    pub fn with_gate(gate: Gate, sup: Supervisor) -> Self {
        Self {
            gate,
            sup,
            alarms: Alarms::new(),
            last_tick: None,
            entries: 0,
            events: 0,
            pending_events: Default::default(),
            divergences: Vec::new(),
            keep: 50,
            diverged: 0,
        }
    }

    fn diverge(&mut self, d: Divergence) {
        self.diverged += 1;
        if self.divergences.len() < self.keep {
            self.divergences.push(d);
        }
    }

    /// Replay one recorded entry.
    pub fn entry(&mut self, entry: &Entry) {
        let index = self.entries;
        self.entries += 1;
        // The alarms are judged with the tick's authority and reasons: the recorded facts must
        // say what the replayed tick said.
        if let (Input::Alarms { facts, .. }, Some(last)) = (&entry.input, self.last_tick) {
            if (facts.authority, facts.reasons) != last {
                self.diverge(Divergence {
                    index,
                    at_ns: entry.input.at().as_nanos(),
                    what: "alarm facts against the replayed tick".into(),
                    recorded: to_value(&(facts.authority, facts.reasons)),
                    replayed: to_value(&last),
                });
            }
        }
        let replayed = apply(
            &mut self.gate,
            &mut self.sup,
            &mut self.alarms,
            &entry.input,
        );
        if let Output::Tick { output, .. } = &replayed {
            self.last_tick = Some((output.status.authority, output.status.reasons));
        }
        while let Some(ev) = self.sup.poll_event() {
            self.pending_events.push_back(to_value(&ev));
        }
        let (a, b) = (to_value(&entry.output), to_value(&replayed));
        if a != b {
            self.diverge(Divergence {
                index,
                at_ns: entry.input.at().as_nanos(),
                what: format!("output of {}", entry.topic()),
                recorded: a,
                replayed: b,
            });
        }
    }

    /// Compare one recorded event with the next event the replay produced.
    pub fn event(&mut self, event: &serde_json::Value) {
        let index = self.events;
        self.events += 1;
        match self.pending_events.pop_front() {
            Some(mine) if &mine == event => {}
            mine => {
                let at_ns = event.get("at").and_then(|v| v.as_u64()).unwrap_or(0);
                self.diverge(Divergence {
                    index,
                    at_ns,
                    what: "event".into(),
                    recorded: event.clone(),
                    replayed: mine.unwrap_or(serde_json::Value::Null),
                });
            }
        }
    }

    /// Finish: events the replay produced that the recording does not have are divergences too.
    pub fn finish(mut self) -> ReplayReport {
        while let Some(extra) = self.pending_events.pop_front() {
            let index = self.events;
            self.events += 1;
            self.diverge(Divergence {
                index,
                at_ns: extra.get("at").and_then(|v| v.as_u64()).unwrap_or(0),
                what: "event not in the recording".into(),
                recorded: serde_json::Value::Null,
                replayed: extra,
            });
        }
        ReplayReport {
            entries: self.entries,
            events: self.events,
            diverged: self.diverged,
            divergences: self.divergences,
        }
    }
}

/// The result of a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    /// Entries replayed.
    pub entries: u64,
    /// Events compared.
    pub events: u64,
    /// Outputs or events that differ.
    pub diverged: u64,
    /// The first differences.
    pub divergences: Vec<Divergence>,
}

fn to_value<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}

/// An event as recorded (the supervisor's [`Event`] in its serde form).
pub fn event_value(ev: &Event) -> serde_json::Value {
    to_value(ev)
}
