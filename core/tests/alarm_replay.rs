//! The staff panel's alarms and acknowledgements are journaled and replay exactly (issue #15):
//! the alarms judged from the site's facts and the tick's authority and reasons, staff's
//! acknowledgements and x-ray pauses, run through `journal::apply` as the site runs them, then
//! replayed from the JSON journal with zero divergences; an altered acknowledgement, or facts
//! that do not say what the replayed tick said, are reported.

mod replay_common;
use replay_common::{replay, supervisor};

use gateway_core::panel::{AlarmChange, AlarmFacts, AlarmKind, Alarms};
use gateway_core::record::journal::{apply, Entry, Input, Output};
use gateway_core::supervisor::{Measured, Reason, Supervisor};
use gateway_core::time::Time;

struct Run {
    gate: gateway_core::gate::Gate,
    sup: Supervisor,
    alarms: Alarms,
    journal: Vec<String>,
    events: Vec<serde_json::Value>,
    /// The last tick's authority and reasons (what the site puts in the facts).
    last: Option<(gateway_core::supervisor::Authority, Reason)>,
}

impl Run {
    fn call(&mut self, input: Input) -> Output {
        let output = apply(&mut self.gate, &mut self.sup, &mut self.alarms, &input);
        if let Output::Tick { output, .. } = &output {
            self.last = Some((output.status.authority, output.status.reasons));
        }
        self.journal.push(
            serde_json::to_string(&Entry {
                input,
                output: output.clone(),
            })
            .unwrap(),
        );
        while let Some(e) = self.sup.poll_event() {
            self.events
                .push(gateway_core::record::journal::event_value(&e));
        }
        output
    }

    /// A tick at `ms`, then (every 100 ms, as the panel page's 10 Hz) the alarms from it.
    fn tick(&mut self, ms: u64, certificate_left_s: u64, recording_stopped: Option<&str>) {
        let at = Time::from_millis(ms);
        self.call(Input::Tick {
            at,
            estop_pressed: false,
            measured: Measured {
                q: None,
                guidewire_current_a: 0.1,
                catheter_current_a: 0.1,
                driver_fault: false,
            },
        });
        if ms.is_multiple_of(100) {
            let (authority, reasons) = self.last.unwrap();
            self.call(Input::Alarms {
                at,
                facts: AlarmFacts {
                    recording_stopped: recording_stopped.map(str::to_string),
                    certificate_left_s: Some(certificate_left_s),
                    authority,
                    reasons,
                },
            });
        }
    }
}

/// Two seconds at 500 Hz: the certificate near its end (an alarm), acknowledged; the recording
/// stopping half-way (another), an x-ray pause; an acknowledgement of nothing.
fn session() -> Run {
    let mut run = Run {
        gate: gateway_core::gate::Gate::new(),
        sup: supervisor(),
        alarms: Alarms::new(),
        journal: Vec::new(),
        events: Vec::new(),
        last: None,
    };
    let day = 86_400;
    for ms in (0..=2000).step_by(2) {
        let stopped = (ms >= 1000).then_some("disk full");
        run.tick(ms, 2 * day, stopped);
        let at = Time::from_millis(ms);
        match ms {
            300 => {
                let out = run.call(Input::Acknowledge {
                    at,
                    kind: AlarmKind::CertificateExpiring,
                });
                assert_eq!(
                    out,
                    Output::Alarms(Some(vec![AlarmChange::Acknowledged(
                        AlarmKind::CertificateExpiring
                    )]))
                );
            }
            400 => {
                let out = run.call(Input::Acknowledge {
                    at,
                    kind: AlarmKind::StaleView,
                });
                assert_eq!(out, Output::Alarms(None), "nothing to acknowledge");
            }
            1500 => {
                assert_eq!(run.call(Input::XRay { at, on: false }), Output::Done);
            }
            _ => {}
        }
    }
    run
}

#[test]
fn alarms_acknowledgements_and_xray_pauses_replay_without_divergence() {
    let run = session();
    let shown: Vec<(AlarmKind, bool)> = run
        .alarms
        .shown()
        .iter()
        .map(|a| (a.kind, a.acknowledged))
        .collect();
    assert_eq!(
        shown,
        [
            (AlarmKind::CertificateExpiring, true),
            (AlarmKind::RecordingStopped, false)
        ]
    );
    let raised = run
        .journal
        .iter()
        .filter(|l| l.contains("\"raised\""))
        .count();
    assert_eq!(
        raised, 2,
        "the certificate's alarm and the recording's, once each"
    );
    let report = replay(&run.journal, &run.events);
    assert_eq!(report.diverged, 0, "{report:#?}");
    assert!(report.entries > 1000);
}

#[test]
fn an_altered_acknowledgement_or_facts_the_tick_did_not_say_are_divergences() {
    let run = session();
    let mut journal = run.journal.clone();
    // The acknowledgement recorded as if nothing had been shown.
    let i = journal
        .iter()
        .position(|l| l.contains("\"acknowledge\"") && l.contains("certificate_expiring"))
        .unwrap();
    let mut entry: Entry = serde_json::from_str(&journal[i]).unwrap();
    entry.output = Output::Alarms(None);
    journal[i] = serde_json::to_string(&entry).unwrap();
    // Alarm facts that claim a stale view the replayed tick did not have.
    let j = journal
        .iter()
        .rposition(|l| l.contains("\"facts\""))
        .unwrap();
    let mut entry: Entry = serde_json::from_str(&journal[j]).unwrap();
    if let Input::Alarms { facts, .. } = &mut entry.input {
        facts.reasons |= Reason::STALE_VIEW;
    }
    journal[j] = serde_json::to_string(&entry).unwrap();
    let report = replay(&journal, &run.events);
    let at: Vec<(u64, &str)> = report
        .divergences
        .iter()
        .map(|d| (d.index, d.what.as_str()))
        .collect();
    assert!(at.contains(&(i as u64, "output of /site/staff")), "{at:?}");
    assert!(
        at.contains(&(j as u64, "alarm facts against the replayed tick")),
        "{at:?}"
    );
}
