//! The session gate's decisions are journaled and replay exactly (issue #12): a session whose
//! envelopes include good commands, altered ones (bad tag), forged ones for an unknown session,
//! replayed ones, garbage, an admission refused by role, a goodbye and a console that never
//! sent anything (closed after `Gate::NEVER_HEARD_CLOSE`), run through
//! `journal::apply` as the site runs it, then replayed from the JSON journal with zero
//! divergences — and an altered refusal in the journal is reported.

mod replay_common;
use replay_common::{command, replay_with, reply_times, supervisor};

use gateway_core::gate::{Bytes, CertRole, Digest, Gate, HelloStamp, Refusal, SessionKey};
use gateway_core::protocol::wire::{self, Authenticated, RemoteBody, RemoteToSite};
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{apply, Delivered, Entry, Input, Output};
use gateway_core::record::topics;
use gateway_core::supervisor::{Decision, Measured, StaffAction, Supervisor};
use gateway_core::time::Time;

fn envelope(session: SessionId, body: RemoteBody, key: &SessionKey) -> Vec<u8> {
    wire::encode_remote_to_site(
        &RemoteToSite::Authenticated(Authenticated { session, body }),
        Some(&key.hmac()),
    )
    .unwrap()
}

struct Run {
    gate: Gate,
    sup: Supervisor,
    journal: Vec<String>,
    events: Vec<serde_json::Value>,
}

impl Run {
    fn call(&mut self, input: Input) -> Output {
        let output = apply(
            &mut self.gate,
            &mut self.sup,
            &mut gateway_core::panel::Alarms::new(),
            &input,
        );
        let entry = Entry {
            input,
            output: output.clone(),
        };
        self.journal.push(serde_json::to_string(&entry).unwrap());
        while let Some(e) = self.sup.poll_event() {
            self.events
                .push(gateway_core::record::journal::event_value(&e));
        }
        output
    }

    fn envelope(&mut self, at: Time, bytes: Vec<u8>) -> Output {
        self.call(Input::Envelope {
            at,
            bytes: Bytes(bytes),
        })
    }
}

/// A control tick at `at` with the arm at `q` and the drives healthy.
fn tick_input(at: Time, q: Option<gateway_core::kinematics::JointVector>) -> Input {
    Input::Tick {
        at,
        estop_pressed: false,
        measured: Measured {
            q,
            guidewire_current_a: 0.1,
            catheter_current_a: 0.1,
            driver_fault: false,
        },
    }
}

/// The certificate on the site's revoked list in this session.
const REVOKED: Digest = Digest([0xBB; 32]);

/// A console that hand-shakes and then sends nothing.
const SILENT: SessionId = SessionId(0x5111);

/// The scripted session; returns the run and how many envelopes of each kind it refused.
fn session() -> (Run, [u64; 4]) {
    let mut run = Run {
        gate: Gate::with_revoked([REVOKED]),
        sup: supervisor(),
        journal: Vec::new(),
        events: Vec::new(),
    };
    let ms = Time::from_millis;
    let (operator, key) = (SessionId(0xABCD), SessionKey([7; 32]));
    let wall = 1_800_000_000_000i64;
    let stamp = |d: u8, sent: i64| HelloStamp {
        digest: Digest([d; 32]),
        sent_unix_ms: sent,
        received_unix_ms: wall,
        certificate: Digest([0xC0 + d; 32]),
    };
    // Each admission at 1 ms: (session, role, key byte, Hello), and what the gate answers.
    let mut revoked = stamp(4, wall - 30);
    revoked.certificate = REVOKED;
    let admissions = [
        (operator, CertRole::Operator, 7, stamp(1, wall - 30), None),
        (
            SessionId(0x5157),
            CertRole::Staff,
            9,
            stamp(2, wall - 30),
            Some(Refusal::RoleMayNotOpen(CertRole::Staff)),
        ),
        // The operator's Hello captured and replayed (the site answers it with a new session
        // id and key), one sent a minute ago, and one from a revoked certificate.
        (
            SessionId(0x0EE1),
            CertRole::Operator,
            11,
            stamp(1, wall - 30),
            Some(Refusal::ReplayedHello),
        ),
        (
            SessionId(0x0EE2),
            CertRole::Operator,
            12,
            stamp(3, wall - 60_000),
            Some(Refusal::StaleHello),
        ),
        (
            SessionId(0x0EE3),
            CertRole::Operator,
            13,
            revoked,
            Some(Refusal::Revoked),
        ),
        // Admitted, and then never a word from it.
        (SILENT, CertRole::Observer, 14, stamp(5, wall - 30), None),
    ];
    for (session, role, k, hello, refusal) in admissions {
        let out = run.call(Input::Admit {
            at: ms(1),
            session,
            role,
            key: SessionKey([k; 32]),
            down_key: SessionKey([!k; 32]),
            hello,
        });
        match refusal {
            None => assert!(matches!(out, Output::Admission(Ok(_))), "{out:?}"),
            Some(r) => assert_eq!(out, Output::Admission(Err(r))),
        }
    }
    run.envelope(
        ms(1),
        envelope(operator, RemoteBody::RequestAuthority, &key),
    );
    run.call(Input::Staff {
        at: ms(1),
        action: StaffAction::Arm,
    });
    let (mut seq, mut q) = (0, None);
    let mut refused = [0u64; 4]; // bad tag, unknown session, malformed, replay refused
    for tick in 1..=1000u64 {
        let now = ms(2 * tick);
        if tick % 2 == 0 && tick < 900 {
            seq += 1;
            let c = command(operator, seq, now, tick > 50);
            let bytes = envelope(operator, RemoteBody::Command(c), &key);
            run.envelope(now, bytes.clone());
            if tick % 20 == 0 {
                // Altered in flight: one bit of the twist flipped.
                let mut altered = bytes.clone();
                altered[30] ^= 0x04;
                if run.envelope(now, altered) == Output::Envelope(Err(Refusal::BadTag)) {
                    refused[0] += 1;
                }
                // A party with its own key forging for a session it does not have.
                let stranger = SessionId(0x0BAD);
                let forged = envelope(stranger, RemoteBody::Command(c), &SessionKey([1; 32]));
                if run.envelope(now, forged) == Output::Envelope(Err(Refusal::UnknownSession)) {
                    refused[1] += 1;
                }
                if run.envelope(now, b"TS\x02garbage".to_vec())
                    == Output::Envelope(Err(Refusal::Malformed))
                {
                    refused[2] += 1;
                }
                // The captured command replayed: the gate passes it (its tag is genuine), the
                // supervisor refuses it as a duplicate.
                if let Output::Envelope(Ok(Delivered::Command { decision, .. })) =
                    run.envelope(now, bytes)
                {
                    if matches!(decision, Decision::Rejected(_)) {
                        refused[3] += 1;
                    }
                }
            }
        }
        let out = run.call(tick_input(now, q));
        let Output::Tick {
            output,
            probe,
            probe_to,
        } = out
        else {
            panic!("a tick answers with Output::Tick")
        };
        q = Some(output.setpoint.q);
        if let Some(p) = probe {
            assert_eq!(probe_to, Some(operator), "probes go to the operator");
            let (t2, t3) = reply_times(p.t1);
            let body = RemoteBody::ProbeReply { id: p.id, t2, t3 };
            let reply = envelope(operator, body, &key);
            run.envelope(now + std::time::Duration::from_millis(20), reply);
        }
    }
    run.envelope(ms(2100), envelope(operator, RemoteBody::Goodbye, &key));
    // The console that never sent anything: open until 10 s after its admission at 1 ms,
    // closed by the first tick after (gate and supervisor both).
    run.call(tick_input(ms(10_000), q));
    assert_eq!(run.gate.role(SILENT), Some(CertRole::Observer));
    run.call(tick_input(ms(10_002), q));
    assert_eq!(run.gate.role(SILENT), None);
    assert_eq!(run.gate.counts().never_heard_closed, 1);
    (run, refused)
}

#[test]
fn every_accept_and_every_refusal_of_the_gate_replays_without_divergence() {
    let (run, refused) = session();
    // The session exercised every path.
    assert_eq!(
        refused,
        [44, 44, 44, 44],
        "bad tag, unknown, malformed, replayed"
    );
    let accepted = run
        .journal
        .iter()
        .filter(|l| l.contains("\"Accepted\""))
        .count();
    assert!(accepted > 300, "accepted {accepted}");
    assert!(run.journal.iter().any(|l| l.contains("\"goodbye\"")));
    assert_eq!(run.gate.counts().bad_tags, 44);
    assert!(
        run.gate.is_empty(),
        "goodbye closed the session, and the silent one was closed"
    );
    // The supervisor was told: the silent session's close is an event, replayed below.
    assert!(
        run.events.iter().any(|e| {
            let closed = &e["kind"]["Session"];
            closed["session"] == SILENT.0 && closed["open"] == false
        }),
        "{:?}",
        run.events.last()
    );
    // Commands go to /site/command, refusals to /site/gate, admissions to /site/session.
    let entries: Vec<Entry> = run
        .journal
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let on = |topic: &str| entries.iter().filter(|e| e.topic() == topic).count();
    assert_eq!(on(topics::SITE_GATE), 3 * 44);
    assert!(on(topics::SITE_COMMAND) > 400);
    assert!(on(topics::SITE_LATENCY) > 10);

    let report = replay_with(Gate::with_revoked([REVOKED]), &run.journal, &run.events);
    assert_eq!(report.diverged, 0, "{:#?}", report.divergences);
    assert_eq!(report.entries as usize, run.journal.len());
}

#[test]
fn an_altered_refusal_or_a_forged_accept_in_the_journal_is_a_divergence() {
    let (run, _) = session();
    let mut journal = run.journal.clone();
    // A refused envelope recorded as if it had been delivered.
    let i = journal
        .iter()
        .position(|l| l.contains("\"bad_tag\""))
        .unwrap();
    let mut entry: Entry = serde_json::from_str(&journal[i]).unwrap();
    entry.output = Output::Envelope(Err(Refusal::UnknownSession));
    journal[i] = serde_json::to_string(&entry).unwrap();
    // And an admission refused by role recorded as admitted.
    let j = journal
        .iter()
        .position(|l| l.contains("role_may_not_open"))
        .unwrap();
    let mut entry: Entry = serde_json::from_str(&journal[j]).unwrap();
    entry.output = Output::Admission(Ok(gateway_core::supervisor::Role::Observer));
    journal[j] = serde_json::to_string(&entry).unwrap();
    let report = replay_with(Gate::with_revoked([REVOKED]), &journal, &run.events);
    assert!(report.diverged >= 2, "{report:#?}");
    let at: Vec<u64> = report.divergences.iter().map(|d| d.index).collect();
    assert!(
        at.contains(&(i as u64)) && at.contains(&(j as u64)),
        "{at:?}"
    );
}

/// Issue #13, defect 3: presence is not authenticated (any participant may hold tokens under
/// the presence prefix; through a router the site cannot tell whose went), so a presence loss
/// ends only a session that has already gone quiet. Here every console's token is made to
/// vanish at 1.2 s while each keeps sending: the authority holder its commands, a backup operator
/// console its commands every 50 ms, an observer its beats every 200 ms. None is closed, the
/// holder keeps driving; each is closed once it falls silent (observer 1 s, operators 500 ms:
/// `gate::heard::Pace`). An observer silent since its first beat is closed at once, as before.
/// Before the gate kept heard sessions, all four were closed at 1.2 s. And the other way: an
/// observer that dies at 1 s while somebody holds a token under its key (so no presence loss
/// ever comes) is closed 10 s after its last beat (`Gate::SILENT_CLOSE`); before, never.
#[test]
fn a_presence_loss_ends_no_session_that_is_still_heard_and_one_that_falls_silent_closes() {
    use gateway_core::supervisor::Authority;
    let mut run = Run {
        gate: Gate::new(),
        sup: supervisor(),
        journal: Vec::new(),
        events: Vec::new(),
    };
    let ms = Time::from_millis;
    let wall = 1_800_000_000_000i64;
    let (holder, backup, watcher, quiet, ghost) = (
        SessionId(0x1001),
        SessionId(0x1002),
        SessionId(0x1003),
        SessionId(0x1004),
        SessionId(0x1005),
    );
    let key = |s: SessionId| SessionKey([s.0 as u8; 32]);
    for (session, role) in [
        (holder, CertRole::Operator),
        (backup, CertRole::Operator),
        (watcher, CertRole::Observer),
        (quiet, CertRole::Observer),
        (ghost, CertRole::Observer),
    ] {
        let d = session.0 as u8;
        let out = run.call(Input::Admit {
            at: ms(1),
            session,
            role,
            key: key(session),
            down_key: SessionKey([!d; 32]),
            hello: HelloStamp {
                digest: Digest([d; 32]),
                sent_unix_ms: wall - 30,
                received_unix_ms: wall,
                certificate: Digest([d; 32]),
            },
        });
        assert!(matches!(out, Output::Admission(Ok(_))), "{out:?}");
    }
    run.envelope(
        ms(1),
        envelope(holder, RemoteBody::RequestAuthority, &key(holder)),
    );
    run.call(Input::Staff {
        at: ms(1),
        action: StaffAction::Arm,
    });
    let beat = |run: &mut Run, session: SessionId, at: Time, seq: u64| {
        let bytes = envelope(session, RemoteBody::Beat { seq }, &key(session));
        run.call(Input::Proctor {
            at,
            bytes: Bytes(bytes),
        })
    };
    beat(&mut run, watcher, ms(5), 1);
    let bytes = envelope(quiet, RemoteBody::Beat { seq: 1 }, &key(quiet));
    run.call(Input::Proctor {
        at: ms(5),
        bytes: Bytes(bytes),
    });
    let (mut seq, mut backup_seq, mut q) = (0, 0, None);
    let (mut accepted_after_spoof, mut closed_at) = (0, std::collections::BTreeMap::new());
    for tick in 1..=6000u64 {
        let now = ms(2 * tick);
        let t = 2 * tick;
        if tick % 2 == 0 && t < 6000 {
            seq += 1;
            let c = command(holder, seq, now, true);
            let out = run.envelope(now, envelope(holder, RemoteBody::Command(c), &key(holder)));
            if t > 1200 {
                if let Output::Envelope(Ok(Delivered::Command { decision, .. })) = out {
                    accepted_after_spoof +=
                        u64::from(matches!(decision, Decision::Accepted { .. }));
                }
            }
        }
        if t % 50 == 0 && t <= 4000 {
            backup_seq += 1;
            let c = command(backup, backup_seq, now, false);
            run.envelope(now, envelope(backup, RemoteBody::Command(c), &key(backup)));
        }
        if t % 200 == 0 && t <= 4000 {
            beat(&mut run, watcher, now, t / 200 + 1);
        }
        if t % 200 == 0 && t <= 1000 {
            beat(&mut run, ghost, now, t / 200);
        }
        if t == 1200 {
            for s in [holder, backup, watcher] {
                let out = run.call(Input::Close {
                    at: now,
                    session: s,
                });
                assert_eq!(out, Output::PresenceDeferred, "{s:?} is heard");
            }
            // Silent since its beat at 5 ms: closed at once.
            assert_eq!(
                run.call(Input::Close {
                    at: now,
                    session: quiet
                }),
                Output::Done
            );
            assert_eq!(run.gate.role(quiet), None);
        }
        let out = run.call(tick_input(now, q));
        let Output::Tick { output, probe, .. } = out else {
            panic!("a tick answers with Output::Tick")
        };
        q = Some(output.setpoint.q);
        if let Some(p) = probe.filter(|_| t < 6000) {
            let (t2, t3) = reply_times(p.t1);
            let body = RemoteBody::ProbeReply { id: p.id, t2, t3 };
            run.envelope(
                now + std::time::Duration::from_millis(20),
                envelope(holder, body, &key(holder)),
            );
        }
        for s in [holder, backup, watcher, ghost] {
            if run.gate.role(s).is_none() {
                closed_at.entry(s).or_insert(t);
            }
        }
        if t == 3990 {
            // 2.8 s after every token went: everyone still open, the holder driving.
            assert_eq!(run.gate.len(), 4);
            assert_eq!(run.sup.authority(), Authority::Remote(holder));
        }
    }
    assert!(accepted_after_spoof > 1000, "{accepted_after_spoof}");
    // Each closed once silent for its pace: the backup's last command at 4000 ms, the
    // watcher's last beat at 4000 ms, the holder's last command at 5996 ms.
    assert_eq!(closed_at[&backup], 4500);
    assert_eq!(closed_at[&watcher], 5000);
    assert_eq!(closed_at[&holder], 6496);
    assert_eq!(closed_at[&ghost], 11_000);
    assert_eq!(run.gate.counts().silent_closed, 1);
    assert_eq!(run.sup.authority(), Authority::Staff);
    // Closed in the gate and the supervisor alike: the holder's next command opens nothing.
    let late = command(holder, seq + 1, ms(12_001), true);
    assert_eq!(
        run.envelope(
            ms(12_001),
            envelope(holder, RemoteBody::Command(late), &key(holder))
        ),
        Output::Envelope(Err(Refusal::UnknownSession))
    );
    assert_eq!(run.gate.counts().presence_kept, 3);
    assert_eq!(run.gate.counts().absent_closed, 3);
    let report = replay_with(Gate::new(), &run.journal, &run.events);
    assert_eq!(report.diverged, 0, "{:#?}", report.divergences);
}
