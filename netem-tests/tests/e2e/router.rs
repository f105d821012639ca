//! Through a stock zenoh router (issue #18): `zenohd` 1.10.2 from crates.io between the
//! consoles and the site, mutual TLS at every hop, the routers' access-control list. The site
//! trusts nothing from it: commands are authenticated end to end by the session they claim.

use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use gateway_core::protocol::keys;
use gateway_link::zenoh_config::{self, TlsFiles};
use netem_tests::router::Router;
use zenoh::Wait;

use crate::common::*;

/// A console of `identity` that dials the router on `router_port` and the site's video link
/// directly (the operator keeps the direct path where it has one), naming the site by its
/// certificate's name rather than by the address it dials.
fn console_via(
    dir: &TempDir,
    router_port: u16,
    site_port: u16,
    identity: &str,
    duration_s: f64,
) -> Child {
    let script = script(&dir.0, 1.0);
    remote_command(router_port, &dir.0.join("pki"), identity)
        .args(["--video-connect", &format!("127.0.0.1:{}", site_port + 1)])
        .args(["--site-name", "localhost", "--no-viewer"])
        .arg("--script")
        .arg(&script)
        .args(["--duration-s", &duration_s.to_string()])
        .arg("--report")
        .arg(dir.0.join(format!("{identity}.json")))
        .arg("--record-dir")
        .arg(dir.0.join(format!("{identity}-recordings")))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn through_a_stock_router_the_operator_drives_an_observer_cannot_and_its_death_stops_the_site() {
    let (_serial, dir, pki, port) = setup("router");
    let site = Site::in_dir(&dir, port, "", 16.0);
    let router_port = free_port();
    let mut router = Router::start(
        &pki,
        &dir.0,
        "router",
        router_port,
        &[format!("quic/127.0.0.1:{port}")],
    )
    .unwrap_or_else(|e| panic!("{e:#}"));
    let operator = console_via(&dir, router_port, port, "operator", 14.0);
    let _reap_operator = Reap(operator.id());
    let observer = console_via(&dir, router_port, port, "observer", 14.0);
    let _reap_observer = Reap(observer.id());

    let start = Instant::now();
    while !site.last_state().ends_with("→ Teleop ()") && start.elapsed() < Duration::from_secs(8)
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    if !site.last_state().ends_with("→ Teleop ()") {
        let mut operator = operator;
        let _ = operator.kill();
        panic!(
            "no teleop through the router in 8 s: {:#?}\nrouter log: {}\noperator: {}",
            site.lines.lock().unwrap(),
            std::fs::read_to_string(&router.log).unwrap_or_default(),
            String::from_utf8_lossy(&operator.wait_with_output().unwrap().stderr)
        );
    }
    let to_teleop = start.elapsed();

    // An observer's own zenoh session through the router puts on the command key and on the
    // proctoring key. The router lets the proctoring puts through (the site refuses them as
    // malformed proctor envelopes) and drops the ones on the command key before they reach the
    // site (which would count them as malformed commands).
    let z = zenoh::open(
        zenoh::Config::from_json5(
            &zenoh_config::remote(
                &TlsFiles::in_dir(&pki, "observer"),
                std::slice::from_ref(&router.endpoint),
                3000,
                1000,
            )
            .to_string(),
        )
        .unwrap(),
    )
    .wait()
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    const PUTS: u64 = 20;
    for _ in 0..PUTS {
        z.put(keys::UP, b"not an envelope".to_vec()).wait().unwrap();
        z.put(keys::PROCTOR_UP, b"not an envelope".to_vec())
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1000));
    drop(z);

    // The router dies during teleop: nothing reaches the site any more, which stops on the
    // first tick after the command TTL (100 ms) as it does when the console dies.
    assert!(
        site.last_state().ends_with("→ Teleop ()"),
        "teleop ended before the router was killed: {}",
        site.last_state()
    );
    let mark = site.lines.lock().unwrap().len();
    router.kill();
    let (after_ms, tick_ms) = site.stop_after(mark).unwrap_or_else(|| {
        panic!(
            "no stop after the router was killed: {:#?}",
            &site.lines.lock().unwrap()[mark..]
        )
    });

    let report = site.finish(&dir.0.join("site.json"));
    let _ = wait_any(operator);
    let _ = wait_any(observer);
    let accepted = num(&report, &["accepted"]);
    println!(
        "through zenohd {}: teleop {:.1} s after start, {accepted} commands accepted, \
         sessions {}, malformed {}, proctor refused {}, unknown sessions {}, bad tags {}; router \
         killed → stop {after_ms} ms after the last command (that tick came {tick_ms} ms after \
         the previous)",
        netem_tests::router::ZENOHD_VERSION,
        to_teleop.as_secs_f64(),
        report["sessions"],
        report["malformed"],
        report["proctor"]["refused"],
        report["unknown_sessions"],
        report["bad_tags"],
    );
    // 200 commands/s for the ~3 s of teleop before the kill.
    assert!(
        accepted > 300.0,
        "the operator drove through the router: {report}"
    );
    assert!(
        num(&report, &["sessions", "operator"]) >= 1.0
            && num(&report, &["sessions", "observer"]) >= 1.0,
        "both consoles hand-shook with the site through the router: {report}"
    );
    assert_eq!(
        num(&report, &["proctor", "refused", "malformed"]),
        PUTS as f64,
        "the observer's proctoring puts arrived through the router: {report}"
    );
    assert_eq!(
        num(&report, &["malformed"]),
        0.0,
        "the observer's puts on the command key did not: {report}"
    );
    assert_eq!(num(&report, &["unknown_sessions"]), 0.0, "{report}");
    assert_eq!(num(&report, &["bad_tags"]), 0.0, "{report}");
    assert!(
        after_ms <= 100.0 + tick_ms + 0.05,
        "stop {after_ms} ms after the last command with a {tick_ms} ms tick: not the first tick after the TTL"
    );
}

#[test]
fn with_two_routers_the_session_comes_back_through_the_second_and_teleop_needs_a_re_arm() {
    let (_serial, dir, pki, port) = setup("routers");
    let site = Site::in_dir(&dir, port, "", 30.0);
    let site_endpoint = [format!("quic/127.0.0.1:{port}")];
    let mut first = Router::start(&pki, &dir.0, "router-1", free_port(), &site_endpoint)
        .unwrap_or_else(|e| panic!("{e:#}"));
    let second = Router::start(&pki, &dir.0, "router-2", free_port(), &site_endpoint)
        .unwrap_or_else(|e| panic!("{e:#}"));
    // The console knows both routers and dials the first; a release every 3 s re-arms.
    let script = rearming_script(&dir.0);
    let operator = std::process::Command::new(exe())
        .args(["remote", "--quiet", "--identity", "operator"])
        .args(["--connect-timeout-ms", "3000", "--pki-dir"])
        .arg(&pki)
        .args(["--connect", &first.endpoint, "--connect", &second.endpoint])
        .args(["--video-connect", &format!("127.0.0.1:{}", port + 1)])
        .args(["--site-name", "localhost", "--no-viewer"])
        .arg("--script")
        .arg(&script)
        .args(["--duration-s", "26"])
        .arg("--report")
        .arg(dir.0.join("operator.json"))
        .arg("--record-dir")
        .arg(dir.0.join("operator-recordings"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let reap = Reap(operator.id());
    let teleop = |site: &Site, from: usize, within: Duration| {
        let t = Instant::now();
        while t.elapsed() < within {
            if site.lines.lock().unwrap()[from..]
                .iter()
                .any(|(_, l)| l.ends_with("→ Teleop ()"))
            {
                return true;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    };
    assert!(
        teleop(&site, 0, Duration::from_secs(10)),
        "no teleop through the first router: {:#?}",
        site.lines.lock().unwrap()
    );
    // Kill the first router during a stretch of motion (the script drives from 0.3 s to 3 s of
    // every 3 s).
    let t0 = Instant::now();
    while !site.last_state().ends_with("→ Teleop ()") && t0.elapsed() < Duration::from_secs(6) {
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        site.last_state().ends_with("→ Teleop ()"),
        "{}",
        site.last_state()
    );
    let mark = site.lines.lock().unwrap().len();
    first.kill();
    let killed = Instant::now();
    let (after_ms, tick_ms) = site.stop_after(mark).unwrap_or_else(|| {
        panic!(
            "no stop after the first router was killed: {:#?}",
            &site.lines.lock().unwrap()[mark..]
        )
    });
    let back = teleop(&site, mark, Duration::from_secs(15));
    let back_after = killed.elapsed();
    let lines: Vec<String> = site.lines.lock().unwrap()[mark..]
        .iter()
        .map(|(_, l)| l.clone())
        .collect();
    interrupt(&operator);
    let out = wait_any(operator);
    reap.done();
    let report = site.finish(&dir.0.join("site.json"));
    drop(second);
    let op = read(&dir.0.join("operator.json"));
    println!(
        "two routers, the first killed in teleop: stop {after_ms} ms after the last command \
         ({tick_ms} ms tick); teleop again {:.1} s after the kill; sessions at the console {}, at \
         the site {}; states after the kill {lines:?}",
        back_after.as_secs_f64(),
        op["sessions_established"],
        report["sessions"],
    );
    assert!(
        after_ms <= 100.0 + tick_ms + 0.05,
        "stop {after_ms} ms with a {tick_ms} ms tick: not the first tick after the TTL"
    );
    assert!(
        back,
        "teleop did not come back through the second router within 15 s: {lines:#?}\nconsole: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // It came back in a new session, after the stop and a hold: the re-arm.
    assert_eq!(num(&op, &["sessions_established"]), 2.0, "{op}");
    let hold = lines
        .iter()
        .position(|l| l.contains("→ Hold"))
        .expect("a hold");
    let again = lines
        .iter()
        .position(|l| l.ends_with("→ Teleop ()"))
        .unwrap();
    assert!(hold < again, "{lines:#?}");
}
