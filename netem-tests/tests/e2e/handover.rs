//! The participants list and the authority handover (issue #15) with real processes: the site
//! (simulator), the operator's console, a proctor's console with an operator certificate
//! (`--ask-when-told`: it takes control only when its user asks), an observer's console, each a
//! page in Debian's Chromium, and the staff panel.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use gateway_core::record::journal::{Delivered, Entry, Input, Output};
use gateway_core::supervisor::ActionError;

use crate::browser::Browser;
use crate::common::*;
use crate::console::{console_remote, drive, history, mark, wait_line};

/// The page's participants list as shown: (session, role, authority, health) per row.
fn shown_people(b: &mut Browser) -> Vec<[String; 4]> {
    let rows = b.eval(
        "JSON.stringify([...document.querySelectorAll('#peoplelist tr')].map(tr => [...tr.children].slice(0, 4).map(td => td.textContent)))",
    );
    serde_json::from_str(rows.as_str().unwrap_or("[]")).unwrap_or_default()
}

#[test]
fn a_proctor_asks_for_control_the_operator_hands_over_and_every_console_shows_who_holds_it() {
    let (_serial, dir, pki, port) = setup("handover");
    let panel_port = free_tcp_port();
    let extra = format!("[fluoro]\npixels = 256\n[panel]\nlisten = \"127.0.0.1:{panel_port}\"\n");
    let site = Site::in_dir(&dir, port, &extra, 150.0);
    issue_as(&pki, certs::Role::Operator, "proctor-op");
    issue_as(&pki, certs::Role::Observer, "watcher");
    let consoles: [(&str, &[&str]); 3] = [
        ("operator", &[]),
        ("proctor-op", &["--ask-when-told"]),
        ("watcher", &[]),
    ];
    let mut remotes = Vec::new();
    let mut urls = Vec::new();
    for (name, args) in consoles {
        let viewer = free_tcp_port();
        let report = dir.0.join(format!("{name}.json"));
        let r = console_remote(port, &pki, name, viewer, 140.0, &report, args);
        remotes.push((Reap(r.id()), r));
        urls.push(format!("http://127.0.0.1:{viewer}/"));
    }
    let mut b = Browser::open(&dir.0.join("chromium"), &urls[0]);
    let pages = [b.current_page(), b.add_page(&urls[1]), b.add_page(&urls[2])];
    let [op, proctor, watcher] = &pages;

    // Every console lists all three, with their roles, the holder, and a good link (the
    // observer heard by its beats, the others by their commands).
    for (i, p) in pages.iter().enumerate() {
        b.use_page(p);
        assert!(
            b.wait_for(
                "consoleState.status && consoleState.status.participants && consoleState.status.participants.length === 3 && consoleState.status.participants.every(p => p.health.word === 'good') && consoleState.status.participants.some(p => p.holds_authority)",
                Duration::from_secs(40)
            ),
            "{}'s page: {}",
            consoles[i].0,
            b.eval("JSON.stringify(consoleState.status && consoleState.status.participants)")
        );
        let rows = shown_people(&mut b);
        assert_eq!(rows.len(), 3, "{rows:?}");
        let roles: Vec<&str> = rows.iter().map(|r| r[1].as_str()).collect();
        assert_eq!(
            (
                roles.iter().filter(|r| **r == "operator").count(),
                roles.iter().filter(|r| **r == "observer").count()
            ),
            (2, 1),
            "{rows:?}"
        );
        assert_eq!(
            rows.iter().filter(|r| r[2] == "holds control").count(),
            1,
            "{rows:?}"
        );
        assert!(rows.iter().all(|r| r[3] == "good"), "{rows:?}");
        assert_eq!(
            rows.iter().filter(|r| r[0].ends_with("(you)")).count(),
            1,
            "{rows:?}"
        );
    }
    b.use_page(op);
    let op_session = b.eval("consoleState.status.session");
    assert_eq!(
        b.eval("consoleState.status.site.authority"),
        json!("this console")
    );
    b.use_page(proctor);
    let proctor_session = b.eval("consoleState.status.session");
    assert_eq!(
        b.eval("consoleState.status.site.authority"),
        json!("another console"),
        "the proctor's console took control without being asked"
    );
    // The observer's page has no handover controls, and its ask is refused by its own remote.
    b.use_page(watcher);
    assert_eq!(
        b.eval("getComputedStyle(document.getElementById('handover')).display"),
        json!("none")
    );
    b.eval("authoritySend('request'), true");
    assert!(
        b.wait_for(
            "consoleState.refused > 0 && consoleState.lastRefusal.includes('observer')",
            Duration::from_secs(3)
        ),
        "{}",
        b.eval("JSON.stringify([consoleState.refused, consoleState.lastRefusal])")
    );

    // The proctor asks. Everyone sees the request; nothing else changes.
    let before_ask = mark(&site);
    b.use_page(proctor);
    b.eval("document.getElementById('askctl').click(), true");
    b.use_page(op);
    assert!(
        b.wait_for(
            &format!(
                "document.getElementById('handnote').textContent === 'console ' + {proctor_session} + ' asks for control'"
            ),
            Duration::from_secs(3)
        ),
        "the operator's page did not show the request: {}",
        b.eval("JSON.stringify(consoleState.status.participants)")
    );
    b.use_page(watcher);
    assert!(
        b.wait_for(
            "[...document.querySelectorAll('#peoplelist tr')].some(tr => tr.children[2].textContent === 'asks for control')",
            Duration::from_secs(3)
        ),
        "the observer's list did not show the request"
    );
    let (_, body) = http_get(panel_port, "/state");
    let panel: Value = serde_json::from_slice(&body).unwrap();
    assert!(
        panel["participants"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| json!(p["session"]) == proctor_session && p["requests_authority"] == true),
        "{panel}"
    );
    // Three pages playing both planes on this 2-core machine starve each other's animation
    // frames (and a page that misses them for 50 ms releases its deadman, as it must): from
    // here the observer's page is closed and the page not driving is paused.
    b.navigate("about:blank");
    b.use_page(proctor);
    b.freeze(true);

    // The operator drives with the request waiting (it blocks nothing), then hands over: motion
    // stops at once, the proctor holds control.
    b.use_page(op);
    drive(&mut b, &site, "the operator, a request waiting");
    assert!(
        !site.lines.lock().unwrap()[before_ask..]
            .iter()
            .any(|(_, l)| l.contains("AUTHORITY")),
        "the request changed authority: {:?}",
        history(&site)
    );
    let m = mark(&site);
    let t0 = Instant::now();
    b.eval("document.getElementById('releasectl').click(), true");
    // A stall can end the teleop just before the release lands (commands expired, or the page
    // missed its frames): then there is no motion for the release to stop, and no timing.
    let release_ms = match wait_line(&site, m, "AUTHORITY_RELEASED", Duration::from_secs(3)) {
        Some(at) => Some(at.duration_since(t0).as_secs_f64() * 1e3),
        None => {
            let since: Vec<String> = site.lines.lock().unwrap()[m..]
                .iter()
                .map(|(_, l)| l.clone())
                .collect();
            assert!(
                since.iter().any(|l| l.contains("Teleop → ")),
                "still in Teleop after the release: {since:?}"
            );
            None
        }
    };
    // The participants list goes out at once on a handover, not at its next 4 Hz tick
    // (`RosterCadence`): the operator's page shows the proctor holding control.
    assert!(
        b.wait_for(
            &format!(
                "consoleState.status.participants.some(p => p.session === {proctor_session} && p.holds_authority) && !consoleState.status.participants.some(p => p.session === {op_session} && p.holds_authority)"
            ),
            Duration::from_secs(3)
        ),
        "the operator's participants list: {}",
        b.eval("JSON.stringify(consoleState.status.participants)")
    );
    let listed_ms = t0.elapsed().as_secs_f64() * 1e3;
    b.use_page(proctor);
    b.freeze(false);
    assert!(
        b.wait_for(
            "consoleState.status.site.authority === 'this console' && document.getElementById('releasectl').style.display === ''",
            Duration::from_secs(3)
        ),
        "the proctor's page: {}",
        b.eval("JSON.stringify(consoleState.status.site)")
    );
    b.use_page(op);
    assert!(
        b.wait_for(
            "consoleState.status.site.authority === 'another console' && document.getElementById('askctl').style.display === ''",
            Duration::from_secs(3)
        ),
        "the operator's page: {}",
        b.eval("JSON.stringify(consoleState.status.site)")
    );
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        b.screenshot(&Path::new(&out).join("handover.jpg"));
    }
    // The old holder's held deadman moves nothing; the new holder re-arms and drives.
    b.freeze(true);
    b.use_page(proctor);
    drive(&mut b, &site, "the proctor after the handover");
    eprintln!(
        "handover: release tap → stop at the site {release_ms:?} ms, → the new holder in the operator's participants list {listed_ms:.1} ms; operator {op_session}, proctor {proctor_session}"
    );

    // The staff panel's log tells the story in words.
    let (_, body) = http_get(panel_port, "/state");
    let panel: Value = serde_json::from_slice(&body).unwrap();
    let log: Vec<&str> = panel["log"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|l| l["text"].as_str())
        .collect();
    for words in ["asks for control", "handed authority over"] {
        assert!(log.iter().any(|l| l.contains(words)), "{words}: {log:?}");
    }

    b.use_page(op);
    b.freeze(false);
    drop(b);
    stop_all(remotes);
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let op_report = read(&dir.0.join("operator.json"));
    let proctor_report = read(&dir.0.join("proctor-op.json"));
    assert_eq!(num(&op_report, &["authority_released"]), 1.0, "{op_report}");
    assert_eq!(
        num(&proctor_report, &["authority_asked"]),
        1.0,
        "{proctor_report}"
    );
    assert_eq!(proctor_report["had_authority"], true);
    // The site heard the observer's beats (five a second, `heard::OBSERVER_BEAT_EVERY`, for
    // the 3–5 s it ran; all but the last few in flight when it stopped).
    let watcher_report = read(&dir.0.join("watcher.json"));
    let (sent, heard) = (
        num(&watcher_report, &["beats_sent"]),
        num(&s, &["proctor", "beats"]),
    );
    assert!(
        sent > 8.0 && heard >= sent - 5.0 && heard <= sent,
        "the observer sent {sent} beats, the site counted {heard}"
    );

    // The recording has the request (waiting) and the release (done), and a replay re-derives
    // both.
    let file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&file).unwrap();
    let scan = gateway_core::record::scan(&buf);
    let (mut asked, mut released) = (Vec::new(), Vec::new());
    for m in &scan.messages {
        let Ok(entry) = serde_json::from_slice::<Entry>(&m.data) else {
            continue;
        };
        match (&entry.input, &entry.output) {
            (
                Input::Envelope { .. },
                Output::Envelope(Ok(Delivered::RequestHandover { result, .. })),
            ) => asked.push(*result),
            (
                Input::Envelope { .. },
                Output::Envelope(Ok(Delivered::ReleaseAuthority { result, .. })),
            ) => released.push(*result),
            _ => {}
        }
    }
    assert_eq!(asked, vec![Err(ActionError::Pending)]);
    assert_eq!(released, vec![Ok(())]);
    let (code, v) = record_tool(&["replay"], &file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0, "{v}");
}
