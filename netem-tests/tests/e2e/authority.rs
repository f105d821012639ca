//! Authority with several participants over real processes (issue #13): a second operator
//! console, and a staff revoke against a remote that keeps asking.

use std::time::Duration;

use gateway_core::record::journal::{Delivered, Entry, Input, Output};
use gateway_core::record::topics;
use gateway_core::supervisor::{Authority, Decision, Event, EventKind};

use crate::common::*;

/// Everything the site's recording says about authority: (seconds since the first entry,
/// the change) for every authority change, the times of delivered requests, and the times of
/// accepted commands.
struct AuthorityLog {
    changes: Vec<(f64, Authority)>,
    requests: Vec<f64>,
    accepted: Vec<f64>,
}

fn authority_log(dir: &std::path::Path) -> AuthorityLog {
    let buf = std::fs::read(recording_in(dir)).unwrap();
    let scan = gateway_core::record::scan(&buf);
    let t0 = scan.messages.first().map_or(0, |m| m.log_time);
    let secs = |t: u64| t.saturating_sub(t0) as f64 * 1e-9;
    let mut log = AuthorityLog {
        changes: Vec::new(),
        requests: Vec::new(),
        accepted: Vec::new(),
    };
    for m in scan.messages {
        if m.topic == topics::SITE_EVENT {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            let ev: Event = serde_json::from_value(v["event"].clone()).unwrap();
            if let EventKind::AuthorityChanged { to, .. } = ev.kind {
                log.changes.push((secs(m.log_time), to));
            }
            continue;
        }
        let Ok(entry) = serde_json::from_slice::<Entry>(&m.data) else {
            continue;
        };
        if let (Input::Envelope { .. }, Output::Envelope(Ok(delivered))) =
            (&entry.input, &entry.output)
        {
            match delivered {
                Delivered::RequestAuthority { .. } => log.requests.push(secs(m.log_time)),
                Delivered::Command {
                    decision: Decision::Accepted { .. },
                    ..
                } => log.accepted.push(secs(m.log_time)),
                _ => {}
            }
        }
    }
    log
}

#[test]
fn a_second_operator_console_leaves_the_first_ones_clock_rtt_and_acceptance_unchanged() {
    let (_serial, dir, pki, port) = setup("second-console");
    // Console B: its own operator certificate from the same CA.
    issue_as(&pki, certs::Role::Operator, "operator-b");
    let site = Site::in_dir(&dir, port, "[fluoro]\npixels = 256\n", 13.0);
    let a = remote_in(&dir, &pki, port, "operator", 1.0, 10.0, "a.json");
    // B starts 3 s into A's teleop and runs 5 s: it asks for authority and, not holding it,
    // sends a command every 50 ms as its heartbeat.
    std::thread::sleep(Duration::from_millis(4000));
    let b = remote_in(&dir, &pki, port, "operator-b", 0.5, 5.0, "b.json");
    wait_ok(b);
    wait_ok(a);
    let s = site.finish(&dir.0.join("site.json"));
    let ra = read(&dir.0.join("a.json"));
    let rb = read(&dir.0.join("b.json"));
    println!("site: {s}");
    println!("A: {ra}");
    println!("B: {rb}");
    assert_eq!(num(&s, &["sessions", "operator"]), 2.0, "B connected: {s}");
    assert_eq!(rb["had_authority"], false, "{rb}");
    // Twenty a second for 5 s, not the holder's 200 (1000).
    let b_sent = num(&rb, &["commands_sent"]);
    assert!(
        (50.0..=150.0).contains(&b_sent),
        "B sent its heartbeat commands: {rb}"
    );
    // B's commands reached the site and were refused for authority, nothing else.
    assert!(num(&s, &["rejected", "NoAuthority"]) >= 0.9 * b_sent, "{s}");
    // A's commands are judged by A's clock throughout: none too old or from the future (the
    // code before issue #13, run as this test on 2026-12-16, accepted 806 of A's 1998 and
    // refused 1177 as FromFuture), nearly all accepted (a few go before the first probe reply
    // as NoClockSync).
    assert_eq!(num(&s, &["rejected", "FromFuture"]), 0.0, "{s}");
    assert!(num(&s, &["rejected", "TooOld"]) <= 5.0, "{s}");
    let sent = num(&ra, &["commands_sent"]);
    let accepted = num(&s, &["accepted"]);
    assert!(sent > 1500.0, "A ran its 10 s at 200 Hz: {ra}");
    assert!(
        accepted >= 0.98 * sent,
        "accepted {accepted} of A's {sent}: {s}"
    );
    // A's RTT is measured to the end, and the only stop is A leaving.
    assert!(ra["site_rtt_ms"].as_f64().is_some(), "A has an RTT: {ra}");
    for stop in s["stops"].as_array().unwrap() {
        let causes: Vec<&str> = strings(stop, "cause");
        assert!(
            causes.contains(&"AUTHORITY_LOST"),
            "a stop while A drove: {stop}"
        );
    }
    let log = authority_log(&dir.0.join("recordings"));
    let to_remote = log
        .changes
        .iter()
        .filter(|(_, to)| matches!(to, Authority::Remote(_)))
        .count();
    assert_eq!(
        to_remote, 1,
        "authority moved once, to A: {:?}",
        log.changes
    );
}

#[test]
fn a_revoke_holds_for_10_s_of_re_requests_until_the_staff_grant_again() {
    let (_serial, dir, pki, port) = setup("revoke");
    let mut site = Site::in_dir(&dir, port, "[fluoro]\npixels = 256\n", 19.0);
    let r = remote_in(&dir, &pki, port, "operator", 1.0, 16.0, "remote.json");
    // Teleop from ~1 s; the staff revoke at ~3 s; the remote keeps asking (once a second).
    std::thread::sleep(Duration::from_millis(3000));
    let stdin = site.child.stdin.as_mut().unwrap();
    use std::io::Write;
    writeln!(stdin, "v").unwrap();
    // 11 s of re-requests, then the staff grant again.
    std::thread::sleep(Duration::from_millis(11_000));
    let stdin = site.child.stdin.as_mut().unwrap();
    writeln!(stdin, "g").unwrap();
    wait_ok(r);
    let s = site.finish(&dir.0.join("site.json"));
    println!("site: {s}");
    let log = authority_log(&dir.0.join("recordings"));
    println!("authority changes (s, to): {:?}", log.changes);
    let revoked_at = log
        .changes
        .iter()
        .find(|(_, to)| *to == Authority::Staff)
        .map(|(t, _)| *t)
        .expect("the revoke took authority back");
    let granted_again = log
        .changes
        .iter()
        .find(|(t, to)| *t > revoked_at && matches!(to, Authority::Remote(_)))
        .map(|(t, _)| *t)
        .expect("the staff grant gave it back");
    assert!(
        granted_again - revoked_at > 10.0,
        "authority back {:.3} s after the revoke: {:?}",
        granted_again - revoked_at,
        log.changes
    );
    let asked = log
        .requests
        .iter()
        .filter(|t| **t > revoked_at && **t < granted_again)
        .count();
    assert!(asked >= 9, "the remote asked {asked} times in between");
    let moved = log
        .accepted
        .iter()
        .filter(|t| **t > revoked_at && **t < granted_again)
        .count();
    assert_eq!(
        moved, 0,
        "commands accepted between the revoke and the grant"
    );
    assert!(
        log.accepted.iter().any(|t| *t > granted_again),
        "after the grant the remote commands again"
    );
}
