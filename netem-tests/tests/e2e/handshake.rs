//! The session handshake against a real site (issue #13, defects 4 and 5): a captured Hello
//! replayed 10 000 times while an operator drives opens nothing, leaves the site's memory flat
//! and teleop running, and a console that starts afterwards still gets its session.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use zenoh::Wait;

use certs::pki::TlsFiles;
use certs::session::{ClientHandshake, Signer};
use gateway_core::protocol::keys;
use gateway_core::protocol::wire::{self, RemoteToSite, SiteToRemote};

use crate::common::*;

/// Resident memory of a process, KiB (`/proc/PID/status`).
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or_else(|| panic!("no VmRSS in {status}"))
}

/// What the site answered, by kind: "accept", the reject's text, or "no answer".
fn answer_kind(answer: Option<SiteToRemote>) -> String {
    match answer {
        Some(SiteToRemote::Accept(_)) => "accept".into(),
        Some(SiteToRemote::Reject(why)) => why,
        Some(_) => "other".into(),
        None => "no answer".into(),
    }
}

/// Replays while the site warms up (allocator arenas, queues), then replays measured.
const WARM_UP: usize = 5_000;
const MEASURED: usize = 15_000;
const REPLAYS: usize = WARM_UP + MEASURED;

#[test]
fn twenty_thousand_replayed_hellos_open_nothing_leave_memory_flat_and_teleop_running() {
    let (_serial, dir, pki, port) = setup("hello-replay");
    // Both run until interrupted (the flood takes ~45 s here; the durations are only a bound).
    let site = Site::in_dir(&dir, port, "", 180.0);
    let pid = site.child.id();
    // The operator drives throughout (+x, re-arming every 3 s).
    let operator = rearming_operator(&dir.0, &pki, port, 170.0, &dir.0.join("operator.json"));

    // Somebody on the network with a certificate of the CA (an observer's here: it may use the
    // handshake key) has captured one of the operator's Hellos.
    let signer = Signer::new(&certs::pki::load_identity(&pki, "operator").unwrap()).unwrap();
    // Stamped 25 s ahead, so that every replay falls inside the site's ±30 s window and is
    // refused as a replay (by its digest), not as stale (by its time).
    let (_never_finished, hello) = ClientHandshake::start(
        &signer,
        certs::identity::unix_now_ms() + 25_000,
        "127.0.0.1",
    )
    .unwrap();
    let captured = wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None).unwrap();
    let z = zenoh_client(
        &TlsFiles::in_dir(&pki, "observer"),
        &format!("quic/127.0.0.1:{port}"),
    );
    // Queries in flight at once, up to `batch`; answers in the order asked.
    let ask = |times: usize, batch: usize| -> Vec<String> {
        let mut kinds = Vec::with_capacity(times);
        for start in (0..times).step_by(batch) {
            let pending: Vec<_> = (start..times.min(start + batch))
                .map(|_| {
                    z.get(keys::handshake("localhost").unwrap())
                        .payload(captured.clone())
                        .timeout(Duration::from_secs(5))
                        .wait()
                        .unwrap()
                })
                .collect();
            for replies in pending {
                let answer = replies
                    .recv_timeout(Duration::from_secs(6))
                    .ok()
                    .flatten()
                    .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()))
                    .and_then(|b| wire::decode_site_to_remote(&b).ok());
                kinds.push(answer_kind(answer));
            }
        }
        kinds
    };
    // The Hello as first sent opens a session (the operator's console would finish it).
    assert_eq!(ask(1, 1), ["accept"]);
    std::thread::sleep(Duration::from_secs(2));
    // Memory after the warm-up and after the measured replays. The site's resident size moves
    // by up to 3.5 MiB on its own here (measured idle, with the operator driving), so the
    // measured part is long enough that keeping anything of a Hello (its certificate alone is
    // ~500 bytes) would stand out: 15 000 × 420 bytes is 6 MiB.
    let rss_start = rss_kib(pid);
    let t = Instant::now();
    let mut answers = ask(WARM_UP, 50);
    let rss_half = rss_kib(pid);
    answers.extend(ask(MEASURED, 50));
    let took = t.elapsed();
    let rss_end = rss_kib(pid);
    let mut by_kind = BTreeMap::<String, usize>::new();
    for a in answers {
        *by_kind.entry(a).or_default() += 1;
    }
    println!(
        "{REPLAYS} replayed Hellos in {:.1} s; site RSS {rss_start} → {rss_half} → {rss_end} KiB; answers {by_kind:?}",
        took.as_secs_f64()
    );
    // Every replay was answered, and refused as a replay.
    assert_eq!(by_kind.get("replayed hello"), Some(&REPLAYS), "{by_kind:?}");
    // Memory stays flat: under 6 MiB over the measured 15 000 (420 bytes a Hello), against the
    // higher of the two earlier readings: the allocator gives memory back now and then, and one
    // CI run (2026-12-25) read 70472 → 64232 → 74392 KiB, a dip of 6 MiB at the half, not a
    // growth (3.9 MiB over the start).
    let before = rss_start.max(rss_half);
    assert!(
        rss_end < before + 6 * 1024,
        "site RSS grew {rss_start} → {rss_half} → {rss_end} KiB"
    );
    // A console that starts after the flood still gets its session (the table is not full).
    let observer = remote_in(&dir, &pki, port, "observer", 0.5, 2.0, "observer.json");
    wait_ok(observer);
    interrupt(&operator);
    wait_ok(operator);
    drop(z);
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let op = read(&dir.0.join("operator.json"));
    let obs = read(&dir.0.join("observer.json"));
    assert!(num(&obs, &["states_received"]) > 20.0, "{obs}");
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    assert_eq!(num(&s, &["replayed_hellos"]), REPLAYS as f64, "{s}");
    // 50 at a time fit the site's queue of 64: none was dropped unanswered.
    assert_eq!(num(&s, &["handshakes_dropped"]), 0.0, "{s}");
    // Teleop ran on through it: the operator's commands were taken, the magnet moved, and the
    // loop kept its period.
    let sent = num(&op, &["commands_sent"]);
    let accepted = num(&s, &["accepted"]);
    assert!(accepted > 0.95 * sent, "accepted {accepted} of {sent}: {s}");
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.01, "{s}");
    assert!(num(&s, &["period_us", "p99"]) < 10_000.0, "{s}");
    assert_eq!(op["had_authority"], true, "{op}");
}

#[test]
fn hellos_beyond_the_sites_queue_are_told_it_is_busy_and_counted_never_lost_silently() {
    let (_serial, dir, pki, port) = setup("hello-burst");
    let site = Site::in_dir(&dir, port, "", 30.0);
    let signer = Signer::new(&certs::pki::load_identity(&pki, "operator").unwrap()).unwrap();
    let z = zenoh_client(
        &TlsFiles::in_dir(&pki, "observer"),
        &format!("quic/127.0.0.1:{port}"),
    );
    // 400 fresh, well-signed Hellos at once (each costs the site two ECDSA checks): more than
    // its queue of 64 can hold while the thread verifies.
    const BURST: usize = 400;
    let hellos: Vec<Vec<u8>> = (0..BURST)
        .map(|_| {
            let (_, hello) =
                ClientHandshake::start(&signer, certs::identity::unix_now_ms(), "127.0.0.1")
                    .unwrap();
            wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None).unwrap()
        })
        .collect();
    let asked = Instant::now();
    let pending: Vec<_> = hellos
        .into_iter()
        .map(|h| {
            z.get(keys::handshake("localhost").unwrap())
                .payload(h)
                .timeout(Duration::from_secs(4))
                .wait()
                .unwrap()
        })
        .collect();
    // Every Hello gets an answer: verified and admitted, or, beyond the queue, told at once that
    // the site is busy (unverified; the console pauses and asks again, `gateway_core::pacing`).
    let answers: Vec<Option<SiteToRemote>> = pending
        .into_iter()
        .map(|r| match r.recv_timeout(Duration::from_secs(5)) {
            Ok(Some(reply)) => reply
                .result()
                .ok()
                .and_then(|s| wire::decode_site_to_remote(&s.payload().to_bytes()).ok()),
            _ => None,
        })
        .collect();
    // Nothing ever follows these handshakes: the site closes each session 10 s after it
    // admitted it (`Gate::NEVER_HEARD_CLOSE`), so the burst holds no place in the table.
    std::thread::sleep(
        gateway_core::gate::Gate::NEVER_HEARD_CLOSE.saturating_sub(asked.elapsed())
            + Duration::from_secs(2),
    );
    drop(z);
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let dropped = num(&s, &["handshakes_dropped"]) as usize;
    let accepted = answers
        .iter()
        .filter(|a| matches!(a, Some(SiteToRemote::Accept(_))))
        .count();
    let busy = answers
        .iter()
        .filter(|a| matches!(a, Some(SiteToRemote::Reject(r)) if r.contains("busy")))
        .count();
    println!(
        "{BURST} Hellos at once: {accepted} accepted, {busy} told busy, {dropped} counted: {s}"
    );
    assert!(dropped > 0, "the burst never filled the queue: {s}");
    // All of one certificate: it may hold half the session table, no more, and the Hellos
    // beyond that are refused as such (`Gate::MAX_SESSIONS_PER_CERTIFICATE`).
    let cap = gateway_core::gate::Gate::MAX_SESSIONS_PER_CERTIFICATE;
    let too_many = answers
        .iter()
        .filter(|a| matches!(a, Some(SiteToRemote::Reject(r)) if r.contains("too many sessions open with this certificate")))
        .count();
    assert!(
        accepted <= cap,
        "{accepted} sessions of one certificate: {s}"
    );
    assert_eq!(num(&s, &["sessions", "operator"]) as usize, accepted, "{s}");
    assert_eq!(num(&s, &["never_heard_closed"]) as usize, accepted, "{s}");
    assert_eq!(num(&s, &["sessions_open_at_end"]), 0.0, "{s}");
    assert!(accepted < cap || too_many > 0, "{answers:?}");
    // Every Hello is answered: verified (accepted, or refused by the gate), or told busy and
    // counted.
    assert_eq!(busy, dropped, "{s}");
    assert!(accepted > 0, "{answers:?}");
    assert!(answers.iter().all(Option::is_some), "{answers:?}");
}

#[test]
fn a_revoked_operator_certificate_opens_nothing_and_another_operators_still_drives() {
    let (_serial, dir, pki, port) = setup("revoked");
    // One certificate per person: two operators, Bob's revoked in the site's configuration.
    let issue = |name: &str| operator_fingerprint(&pki, name);
    let _alice = issue("alice");
    let bob = issue("bob");
    let site = Site::in_dir(
        &dir,
        port,
        &format!("revoked_certificates = [\"{bob}\"]\n"),
        // Bob's console asks until its 3 s connect timeout, then Alice drives for 4 s.
        10.0,
    );
    let bob_run = wait_any(remote_in(&dir, &pki, port, "bob", 0.5, 2.0, "bob.json"));
    let alice = remote_in(&dir, &pki, port, "alice", 0.5, 4.0, "alice.json");
    wait_ok(alice);
    let s = site.finish(&dir.0.join("site.json"));
    let bob_err = String::from_utf8_lossy(&bob_run.stderr);
    assert!(!bob_run.status.success(), "bob's console ran: {bob_err}");
    assert!(bob_err.contains("revoked certificate"), "{bob_err}");
    assert!(num(&s, &["handshakes_refused"]) >= 1.0, "{s}");
    assert_eq!(num(&s, &["sessions", "operator"]), 1.0, "only Alice's: {s}");
    assert!(num(&s, &["accepted"]) > 400.0, "Alice drives: {s}");
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.005, "{s}");
}

#[test]
fn an_operator_credentialed_at_another_hospital_is_refused_here_and_this_sites_own_drives() {
    let (_serial, dir, pki, port) = setup("credentialed");
    // One CA for the stroke network; this site credentials Alice only. Bob's certificate is
    // as valid as hers (another hospital credentialed him there), and an observer's needs no
    // listing.
    let issue = |name: &str| operator_fingerprint(&pki, name);
    let alice = issue("alice");
    let _bob = issue("bob");
    let site = Site::in_dir(
        &dir,
        port,
        &format!("credentialed_operators = [\"{alice}\"]\n"),
        12.0,
    );
    let bob_run = wait_any(remote_in(&dir, &pki, port, "bob", 0.5, 2.0, "bob.json"));
    let observer = remote_in(&dir, &pki, port, "observer", 0.5, 4.0, "observer.json");
    let alice_run = remote_in(&dir, &pki, port, "alice", 0.5, 4.0, "alice.json");
    wait_ok(alice_run);
    wait_ok(observer);
    let s = site.finish(&dir.0.join("site.json"));
    let bob_err = String::from_utf8_lossy(&bob_run.stderr);
    assert!(!bob_run.status.success(), "bob's console ran: {bob_err}");
    assert!(
        bob_err.contains("not credentialed at this site"),
        "{bob_err}"
    );
    assert!(num(&s, &["handshakes_refused"]) >= 1.0, "{s}");
    assert_eq!(num(&s, &["sessions", "operator"]), 1.0, "only Alice's: {s}");
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    assert!(num(&s, &["accepted"]) > 400.0, "Alice drives: {s}");
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.005, "{s}");
    // (Bob's console never reaches the video link: it dials it only after a handshake; the
    // link's own refusal is `video::tests::an_operator_the_site_has_not_credentialed_gets_no_frames`.)
    println!("credentialing: bob refused ({bob_err:?}); site {s}");
}

#[test]
fn a_hello_for_another_site_is_refused_and_the_right_name_opens() {
    let (_serial, dir, pki, port) = setup("other-site");
    // The wrong console asks until its 3 s connect timeout, the right one then drives for 2 s.
    let site = Site::in_dir(&dir, port, "", 9.0);
    let script = script(&dir.0, 0.5);
    // The console believes it is talking to another hospital's site: it asks under that name
    // (`tsg/st-elsewhere.example/handshake`), which this site, whose certificate carries only
    // the loopback names, does not answer.
    let wrong = wait_any(remote(
        port,
        &pki,
        "operator",
        &script,
        2.0,
        &dir.0.join("wrong.json"),
        &["--site-name", "st-elsewhere.example"],
    ));
    // A Hello signed for that other site but sent under this site's name (as a console that
    // ignored the key layout would) is refused by the site's own check of the signed name.
    let signer = Signer::new(&certs::pki::load_identity(&pki, "operator").unwrap()).unwrap();
    let (_, hello) = ClientHandshake::start(
        &signer,
        certs::identity::unix_now_ms(),
        "st-elsewhere.example",
    )
    .unwrap();
    let z = zenoh_client(
        &TlsFiles::in_dir(&pki, "operator"),
        &format!("quic/127.0.0.1:{port}"),
    );
    let answer = z
        .get(keys::handshake("localhost").unwrap())
        .payload(wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None).unwrap())
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap()
        .recv_timeout(Duration::from_secs(4))
        .ok()
        .flatten()
        .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()))
        .and_then(|b| wire::decode_site_to_remote(&b).ok());
    drop(z);
    let right = wait_any(remote(
        port,
        &pki,
        "operator",
        &script,
        2.0,
        &dir.0.join("right.json"),
        &["--site-name", "localhost"],
    ));
    let s = site.finish(&dir.0.join("site.json"));
    let why = String::from_utf8_lossy(&wrong.stderr);
    assert!(!wrong.status.success(), "{why}");
    assert!(
        why.contains("the site did not answer the session handshake"),
        "{why}"
    );
    let answer = answer_kind(answer);
    assert!(
        answer.contains("the Hello is for site \"st-elsewhere.example\""),
        "{answer}"
    );
    assert!(
        right.status.success(),
        "{}",
        String::from_utf8_lossy(&right.stderr)
    );
    // The one refused Hello is the one sent under this site's name: the wrong console's never
    // reached it.
    assert_eq!(num(&s, &["handshakes_refused"]), 1.0, "{s}");
    assert_eq!(num(&s, &["sessions", "operator"]), 1.0, "{s}");
}

/// Issue an operator certificate for `name` in `pki`; its fingerprint, as a site's configuration
/// names it.
fn operator_fingerprint(pki: &std::path::Path, name: &str) -> gateway_core::gate::Digest {
    let id = issue_as(pki, certs::Role::Operator, name);
    certs::identity::fingerprint(&id.cert_der().unwrap())
}
