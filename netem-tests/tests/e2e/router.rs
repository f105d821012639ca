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

/// Where a console dials and which site it asks for.
struct Route<'a> {
    /// Zenoh endpoints (routers), in order.
    connect: &'a [&'a str],
    /// The site's video link port (the console keeps the direct path to it).
    video_port: u16,
    /// The site by its certificate's name, not by the address dialled.
    site_name: &'a str,
}

/// Sites A and B's reports, each with its operator's (`operator`, `operator-b`), once the two
/// consoles whose outputs are `outs` have ended, which they must have done without failing.
fn finish_both(
    dir: &TempDir,
    sites: [Site; 2],
    outs: [&std::process::Output; 2],
) -> [(serde_json::Value, serde_json::Value); 2] {
    let [site_a, site_b] = sites;
    let report_a = site_a.finish(&dir.0.join("site-a/site.json"));
    let report_b = site_b.finish(&dir.0.join("site-b/site.json"));
    for (who, out) in [("A", outs[0]), ("B", outs[1])] {
        assert!(
            out.status.success(),
            "operator {who}'s console failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    [
        (report_a, read(&dir.0.join("operator.json"))),
        (report_b, read(&dir.0.join("operator-b.json"))),
    ]
}

/// A console of `identity` on `route`, running `script` for `duration_s`, reporting to
/// `dir/<identity>.json`.
fn console(
    dir: &TempDir,
    route: &Route,
    identity: &str,
    script: &std::path::Path,
    duration_s: f64,
) -> Child {
    let mut c = std::process::Command::new(exe());
    c.args(["remote", "--quiet", "--no-viewer", "--identity", identity])
        .args(["--connect-timeout-ms", "3000", "--pki-dir"])
        .arg(dir.0.join("pki"));
    for e in route.connect {
        c.args(["--connect", e]);
    }
    c.args([
        "--video-connect",
        &format!("127.0.0.1:{}", route.video_port),
    ])
    .args(["--site-name", route.site_name])
    .arg("--script")
    .arg(script)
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

/// A stock router (in `dir`) dialling `sites`, which serve `site-a.example` and
/// `site-b.example`; returned once a probe reaches both through it (within `within`), so that
/// neither console asks before its site is reachable.
fn two_site_router(
    pki: &std::path::Path,
    dir: &TempDir,
    sites: &[String],
    within: Duration,
) -> Router {
    let router = Router::start_with(
        pki,
        &dir.0,
        "router",
        free_port(),
        sites,
        &netem_tests::router::RouterOptions::for_sites(&["site-a.example", "site-b.example"]),
    )
    .unwrap_or_else(|e| panic!("{e:#}"));
    issue_as(pki, certs::Role::Observer, "probe");
    router
        .wait_for_sites(
            &TlsFiles::in_dir(pki, "probe"),
            &["site-a.example", "site-b.example"],
            within,
        )
        .unwrap_or_else(|e| panic!("{e:#}"));
    router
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
    let route = Route {
        connect: &[&router.endpoint],
        video_port: port + 1,
        site_name: "localhost",
    };
    let script = script(&dir.0, 1.0);
    let operator = console(&dir, &route, "operator", &script, 14.0);
    let _reap_operator = Reap(operator.id());
    let observer = console(&dir, &route, "observer", &script, 14.0);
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
    // The development PKI's one site: its key name is `localhost`.
    let space = keys::SiteKeys::new("localhost").unwrap();
    const PUTS: u64 = 20;
    for _ in 0..PUTS {
        z.put(space.up(), b"not an envelope".to_vec())
            .wait()
            .unwrap();
        z.put(space.proctor_up(), b"not an envelope".to_vec())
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
    let route = Route {
        connect: &[&first.endpoint, &second.endpoint],
        video_port: port + 1,
        site_name: "localhost",
    };
    let operator = console(&dir, &route, "operator", &script, 26.0);
    let reap = Reap(operator.id());
    assert!(
        teleop_after(&site, 0, Duration::from_secs(10)),
        "no teleop through the first router: {:#?}",
        site.lines.lock().unwrap()
    );
    let killed = std::cell::Cell::new(Instant::now());
    let (mark, after_ms, tick_ms) = kill_in_motion(&site, || {
        first.kill();
        killed.set(Instant::now());
    });
    let killed = killed.get();
    let back = teleop_after(&site, mark, Duration::from_secs(15));
    let back_after = killed.elapsed();
    let (lines, out, report) = wind_up(site, mark, operator, reap, &dir);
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
        back,
        "teleop did not come back through the second router within 15 s: {lines:#?}\nconsole: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    came_back_after_a_re_arm(&lines, &op);
}

/// In a stretch of motion (the rearming script drives from 0.3 s to 3 s of every 3 s), run
/// `kill` (a router dies): returns the site's line count before it, and when the stop came
/// after the last command and the tick before it, ms.
fn kill_in_motion(site: &Site, kill: impl FnOnce()) -> (usize, f64, f64) {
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
    kill();
    let (after_ms, tick_ms) = site.stop_after(mark).unwrap_or_else(|| {
        panic!(
            "no stop after the router was killed: {:#?}",
            &site.lines.lock().unwrap()[mark..]
        )
    });
    assert!(
        after_ms <= 100.0 + tick_ms + 0.05,
        "stop {after_ms} ms with a {tick_ms} ms tick: not the first tick after the TTL"
    );
    (mark, after_ms, tick_ms)
}

/// End the run: the site's lines since `mark`, the interrupted operator's output, the site's
/// report.
fn wind_up(
    site: Site,
    mark: usize,
    operator: Child,
    reap: Reap,
    dir: &TempDir,
) -> (Vec<String>, std::process::Output, serde_json::Value) {
    let lines: Vec<String> = site.lines.lock().unwrap()[mark..]
        .iter()
        .map(|(_, l)| l.clone())
        .collect();
    interrupt(&operator);
    let out = wait_any(operator);
    reap.done();
    (lines, out, site.finish(&dir.0.join("site.json")))
}

/// Teleop came back in a new session (the console's second), after the stop and a hold: the
/// operator re-armed. `lines` are the site's since the kill.
fn came_back_after_a_re_arm(lines: &[String], op: &serde_json::Value) {
    assert_eq!(num(op, &["sessions_established"]), 2.0, "{op}");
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

/// Whether the site printed a line entering Teleop after its line `from`, waiting `within`.
fn teleop_after(site: &Site, from: usize, within: Duration) -> bool {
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
}

/// A site behind a hospital firewall admits no inbound connection: it listens for nothing on
/// zenoh and dials its router itself (`network.connect`); the router dials nobody. The site
/// starts before the router is up and keeps dialling; teleop runs through the router; the
/// router dies (the site stops within the TTL) and comes back on the same address; the site
/// dials it again by itself, and teleop comes back in a new session after a re-arm.
#[test]
fn a_site_behind_a_firewall_dials_its_router_and_again_when_the_router_comes_back() {
    let (_serial, dir, pki, port) = setup("site-dials");
    let router_port = free_port();
    let router_endpoint = format!("quic/127.0.0.1:{router_port}");
    let config = dir.0.join("site.toml");
    std::fs::write(
        &config,
        format!(
            "[network]\nlisten = []\nconnect = [\"{router_endpoint}\"]\npki_dir = \"pki\"\n\
             [fluoro]\nvideo_listen = \"127.0.0.1:{}\"\n[panel]\nlisten = \"127.0.0.1:0\"\n",
            port + 1
        ),
    )
    .unwrap();
    let site = Site::start(&config, &dir.0.join("site.json"), 40.0);
    assert!(
        site.said(&format!("dialling {router_endpoint}")),
        "{:#?}",
        site.lines.lock().unwrap()
    );
    // Nobody to dial for a while: the site runs, and retries.
    std::thread::sleep(Duration::from_millis(1500));
    let mut router =
        Router::start(&pki, &dir.0, "router", router_port, &[]).unwrap_or_else(|e| panic!("{e:#}"));
    let script = rearming_script(&dir.0);
    let route = Route {
        connect: &[&router_endpoint],
        video_port: port + 1,
        site_name: "localhost",
    };
    let operator = console(&dir, &route, "operator", &script, 34.0);
    let reap = Reap(operator.id());
    assert!(
        teleop_after(&site, 0, Duration::from_secs(12)),
        "no teleop through the router the site dialled: {:#?}\nrouter log: {}",
        site.lines.lock().unwrap(),
        std::fs::read_to_string(&router.log).unwrap_or_default(),
    );
    let (mark, after_ms, tick_ms) = kill_in_motion(&site, || router.kill());
    // Down for 2 s (the site's re-dial backs off to once a second), then back on its address.
    std::thread::sleep(Duration::from_millis(2000));
    assert!(
        !site.lines.lock().unwrap()[mark..]
            .iter()
            .any(|(_, l)| l.ends_with("→ Teleop ()")),
        "teleop with the only router dead"
    );
    let router_again = Router::start(&pki, &dir.0, "router-again", router_port, &[])
        .unwrap_or_else(|e| panic!("{e:#}"));
    let restarted = Instant::now();
    let back = teleop_after(&site, mark, Duration::from_secs(15));
    let back_after = restarted.elapsed();
    let (lines, out, report) = wind_up(site, mark, operator, reap, &dir);
    let op = read(&dir.0.join("operator.json"));
    println!(
        "a site that dials its router: router killed in teleop → stop {after_ms} ms after the \
         last command ({tick_ms} ms tick); router back after 2 s → teleop again {:.1} s later; \
         sessions at the console {}, at the site {}; states after the kill {lines:?}",
        back_after.as_secs_f64(),
        op["sessions_established"],
        report["sessions"],
    );
    assert!(
        back,
        "teleop did not come back through the router the site dialled again within 15 s: \
         {lines:#?}\nconsole: {}\nrouter log: {}",
        String::from_utf8_lossy(&out.stderr),
        std::fs::read_to_string(&router_again.log).unwrap_or_default(),
    );
    came_back_after_a_re_arm(&lines, &op);
    assert_eq!(num(&report, &["bad_tags"]), 0.0, "{report}");
}

/// A site of the test's CA in `dir/<name>`, its certificate naming `<name>.example`.
fn named_site(pki: &std::path::Path, root: &std::path::Path, name: &str, port: u16) -> Site {
    let dir = root.join(name);
    let own = dir.join("pki");
    std::fs::create_dir_all(&own).unwrap();
    for f in ["ca.pem", "ca.key"] {
        std::fs::copy(pki.join(f), own.join(f)).unwrap();
    }
    let ca = certs::Pki::load(pki).unwrap();
    let id = ca
        .issue(certs::Role::Site, 5, &[format!("{name}.example")])
        .unwrap();
    certs::pki::write_identity(&own, "site", &id).unwrap();
    Site::start(&site_config(&dir, port, ""), &dir.join("site.json"), 16.0)
}

#[test]
fn two_sites_on_one_router_each_operator_drives_its_own_and_nothing_crosses() {
    let (_serial, dir, pki, port_a) = setup("two-sites");
    let port_b = free_port();
    issue_as(&pki, certs::Role::Operator, "operator-b");
    let site_a = named_site(&pki, &dir.0, "site-a", port_a);
    let site_b = named_site(&pki, &dir.0, "site-b", port_b);
    // A rogue holding site B's certificate (its CN names B's space, `site:site-b.example`),
    // on the router as another site would be, tries to hear site A's commands and to publish
    // into A's space. The router's list keeps each site certificate to its own space.
    let rogue_port = free_port();
    let rogue = zenoh_listening_peer(
        &TlsFiles::in_dir(&dir.0.join("site-b/pki"), "site"),
        rogue_port,
    );
    let space_a = keys::SiteKeys::new("site-a.example").unwrap();
    let heard = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let _eavesdrop = {
        let heard = heard.clone();
        rogue
            .declare_subscriber(space_a.up())
            .callback(move |_| {
                heard.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            })
            .wait()
            .unwrap()
    };
    let router = two_site_router(
        &pki,
        &dir,
        &[
            format!("quic/127.0.0.1:{port_a}"),
            format!("quic/127.0.0.1:{port_b}"),
            format!("quic/127.0.0.1:{rogue_port}"),
        ],
        Duration::from_secs(10),
    );
    let script = script(&dir.0, 1.0);
    let endpoint = [router.endpoint.as_str()];
    let route_a = Route {
        connect: &endpoint,
        video_port: port_a + 1,
        site_name: "site-a.example",
    };
    let route_b = Route {
        connect: &endpoint,
        video_port: port_b + 1,
        site_name: "site-b.example",
    };
    let a = console(&dir, &route_a, "operator", &script, 10.0);
    let _reap_a = Reap(a.id());
    let b = console(&dir, &route_b, "operator-b", &script, 10.0);
    let _reap_b = Reap(b.id());
    // Forged states into A's space for 4 s, 100 a second (unsealed: console A would count
    // each one it got as unauthenticated).
    std::thread::sleep(Duration::from_secs(2));
    let forged = gateway_core::protocol::wire::encode_site_to_remote(
        &gateway_core::protocol::wire::SiteToRemote::Reject("forged by site B's key".into()),
    );
    for _ in 0..400 {
        rogue.put(space_a.state(), forged.clone()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    let a_out = wait_any(a);
    let b_out = wait_any(b);
    let lines = |site: &Site| -> Vec<String> {
        site.lines
            .lock()
            .unwrap()
            .iter()
            .map(|(_, l)| l.clone())
            .collect()
    };
    let (lines_a, lines_b) = (lines(&site_a), lines(&site_b));
    let [(report_a, op_a), (report_b, op_b)] =
        finish_both(&dir, [site_a, site_b], [&a_out, &b_out]);
    drop(router);
    println!(
        "two sites on one zenohd: A accepted {} of operator A's {} (unknown sessions {}, \
         handshakes refused {}); B accepted {} of operator B's {} (unknown sessions {}, \
         handshakes refused {})",
        report_a["accepted"],
        op_a["commands_sent"],
        report_a["unknown_sessions"],
        report_a["handshakes_refused"],
        report_b["accepted"],
        op_b["commands_sent"],
        report_b["unknown_sessions"],
        report_b["handshakes_refused"],
    );
    for (site, report, op, out, lines, other) in [
        ("A", &report_a, &op_a, &a_out, &lines_a, "site-b.example"),
        ("B", &report_b, &op_b, &b_out, &lines_b, "site-a.example"),
    ] {
        // Each operator drove its own site: one session there, in Teleop, its commands taken…
        assert_eq!(
            num(report, &["sessions", "operator"]),
            1.0,
            "site {site}: {report}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(op["had_authority"], true, "site {site}: {op}");
        let sent = num(op, &["commands_sent"]);
        let accepted = num(report, &["accepted"]);
        assert!(
            accepted > 0.8 * sent && accepted <= sent,
            "site {site} accepted {accepted} of its operator's {sent}: {report}"
        );
        // …and nothing of the other site's reached it: each site has its key space
        // (`tsg/<site>/…`), so the router routes the other operator's Hello and commands to
        // the other site only (with one shared space this site refused ~2200 of them as an
        // unknown session, and the other's Hello as one for another site).
        let for_other = format!("the Hello is for site \"{other}\"");
        assert!(
            !lines.iter().any(|l| l.contains(&for_other)),
            "site {site} heard the other operator's Hello: {lines:#?}"
        );
        for counter in ["bad_tags", "malformed"] {
            assert_eq!(
                num(report, &[counter]),
                0.0,
                "site {site} heard the other operator's commands: {report}"
            );
        }
        // At most a command or two of its own console's, in flight when that console said
        // goodbye (seen once in 4 runs: 1); the other operator's would be ~2000.
        assert!(
            num(report, &["unknown_sessions"]) <= 3.0,
            "site {site} heard the other operator's commands: {report}"
        );
        assert!(num(op, &["states_received"]) > 100.0, "site {site}: {op}");
    }
    // Site B's certificate got nothing of A's: not one of A's ~2000 commands, and not one of
    // its 400 forged states reached console A (where a router's certificate's do:
    // `downlink::forged_site_states_and_probes_are_refused_by_the_console_and_teleop_runs_on`).
    drop(rogue);
    assert_eq!(
        heard.load(std::sync::atomic::Ordering::Relaxed),
        0,
        "site B's certificate heard site A's commands"
    );
    assert_eq!(
        num(&op_a, &["downlink_refused", "unauthenticated"]),
        0.0,
        "site B's certificate published into A's space: {op_a}"
    );
}

#[test]
fn a_router_that_delays_and_drops_one_sites_traffic_leaves_the_other_site_alone() {
    let (_serial, dir, pki, port_a) = setup("one-site-impaired");
    let port_b = free_port();
    issue_as(&pki, certs::Role::Operator, "operator-b");
    let site_a = named_site(&pki, &dir.0, "site-a", port_a);
    let site_b = named_site(&pki, &dir.0, "site-b", port_b);
    // The router's path to site B (and only B's) delays 80 ms each way and drops 2 %: what a
    // router that mistreats one site's traffic looks like from either end.
    let bad = gateway_core::sim::LinkProfile {
        delay: Duration::from_millis(80),
        loss: 0.02,
        ..Default::default()
    };
    let relay = netem_tests::relay::Relay::start(
        format!("127.0.0.1:{port_b}").parse().unwrap(),
        format!("127.0.0.1:{}", port_b + 1).parse().unwrap(),
        bad.clone(),
        bad,
        7,
        Vec::new(),
    )
    .unwrap();
    let router = two_site_router(
        &pki,
        &dir,
        &[
            format!("quic/127.0.0.1:{port_a}"),
            format!("quic/{}", relay.addr),
        ],
        Duration::from_secs(15),
    );
    let script = script(&dir.0, 1.0);
    let endpoint = [router.endpoint.as_str()];
    let route = |port: u16, site_name| Route {
        connect: &endpoint,
        video_port: port + 1,
        site_name,
    };
    let a = console(
        &dir,
        &route(port_a, "site-a.example"),
        "operator",
        &script,
        10.0,
    );
    let _reap_a = Reap(a.id());
    let b = console(
        &dir,
        &route(port_b, "site-b.example"),
        "operator-b",
        &script,
        10.0,
    );
    let _reap_b = Reap(b.id());
    let (a_out, b_out) = (wait_any(a), wait_any(b));
    let [(report_a, op_a), (report_b, op_b)] =
        finish_both(&dir, [site_a, site_b], [&a_out, &b_out]);
    drop(router);
    let relayed = relay.finish();
    let rtt = |op: &serde_json::Value, i: usize| op["control_rtt_ms"][i].as_f64().unwrap();
    let (sent_a, accepted_a) = (
        num(&op_a, &["commands_sent"]),
        num(&report_a, &["accepted"]),
    );
    let (sent_b, accepted_b) = (
        num(&op_b, &["commands_sent"]),
        num(&report_b, &["accepted"]),
    );
    println!(
        "one site's router path impaired: A accepted {accepted_a} of {sent_a}, control RTT p50/p99 \
         {:.1}/{:.1} ms, stops {}; B accepted {accepted_b} of {sent_b}, RTT p50/p99 {:.1}/{:.1} ms, \
         stops {}; relay {relayed:?}",
        rtt(&op_a, 0),
        rtt(&op_a, 1),
        report_a["stops"],
        rtt(&op_b, 0),
        rtt(&op_b, 1),
        report_b["stops"],
    );
    // B's traffic went through the bad path: its round trip carries the 160 ms.
    assert!(rtt(&op_b, 0) > 150.0, "B: {op_b}");
    // A's did not: it drove as on a clean router, its round trip two orders below B's, all
    // but a few of its commands taken, and no stop before its console said goodbye.
    assert!(rtt(&op_a, 0) < 40.0, "A: {op_a}");
    assert!(
        accepted_a > 0.97 * sent_a,
        "A accepted {accepted_a} of {sent_a}: {report_a}"
    );
    assert_eq!(op_a["had_authority"], true, "{op_a}");
    let early_stops: Vec<&serde_json::Value> = report_a["stops"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| {
            !s["cause"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c == "AUTHORITY_LOST")
        })
        .collect();
    assert!(early_stops.is_empty(), "A stopped: {early_stops:?}");
}

/// `remote-preflight` as an observer: `--json` output and exit code, `args` added.
fn preflight_as_observer(pki: &std::path::Path, args: &[&str]) -> (Option<i32>, serde_json::Value) {
    let out = std::process::Command::new(exe())
        .args([
            "remote-preflight",
            "--json",
            "--identity",
            "observer",
            "--seconds",
            "4",
        ])
        .arg("--pki-dir")
        .arg(pki)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let json = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "pre-flight printed no JSON ({e}): {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.code(), json)
}

#[test]
fn a_preflight_through_a_router_times_its_round_trip_by_the_echo_and_counts_the_signed_frames() {
    // An observer behind a router has no video link of its own and no clock probes: its
    // pre-flight times the round trip by its beats' echo in the site's participants list, and
    // takes the site's signed frames through the router (issue #18).
    let (_serial, dir, pki, port) = setup("router-preflight");
    let site = Site::in_dir(&dir, port, "[fluoro]\npixels = 256\n", 60.0);
    let router = router_to_dev_site(&pki, &dir, port);
    let (routed_code, routed) = preflight_as_observer(
        &pki,
        &[
            "--connect",
            &router.endpoint,
            "--site-name",
            "localhost",
            "--video",
            "zenoh",
        ],
    );
    // The same observer, direct, in the same run: the echo too, and QUIC's estimate on its
    // video link beside it.
    let direct_endpoint = format!("quic/127.0.0.1:{port}");
    let (direct_code, direct) = preflight_as_observer(&pki, &["--connect", &direct_endpoint]);
    drop(router);
    interrupt(&site.child);
    let _ = site.finish(&dir.0.join("site.json"));
    let figure = |v: &serde_json::Value, key: &str, i: usize| v["measured"][key][i].as_f64();
    println!(
        "pre-flight through a router vs direct (echo RTT): RTT p50/p99 {:?}/{:?} vs {:?}/{:?} \
         ms (direct, the video link's QUIC estimate: {:?}/{:?} ms); frames/s A {:?} vs {:?}; frame age p50 {:?} vs {:?} ms; \
         verdicts {} ({routed_code:?}) vs {} ({direct_code:?})",
        figure(&routed, "rtt_ms", 0),
        figure(&routed, "rtt_ms", 1),
        figure(&direct, "rtt_ms", 0),
        figure(&direct, "rtt_ms", 1),
        figure(&direct, "video_rtt_ms", 0),
        figure(&direct, "video_rtt_ms", 1),
        figure(&routed, "frames_per_s", 0),
        figure(&direct, "frames_per_s", 0),
        figure(&routed, "frame_age_ms", 0),
        figure(&direct, "frame_age_ms", 0),
        routed["verdict"]["verdict"],
        direct["verdict"]["verdict"],
    );
    let reasons = strings(&routed["verdict"], "reasons");
    assert!(
        !reasons.iter().any(|r| r.contains("no round-trip time")),
        "the echo gave no RTT: {routed}"
    );
    // On loopback through one router: a round trip of a few ms (the site's 2 ms tick in it),
    // never zero, never the hundreds a queue would add.
    let (p50, p99) = (
        figure(&routed, "rtt_ms", 0).unwrap(),
        figure(&routed, "rtt_ms", 1).unwrap(),
    );
    assert!(p50 > 0.0 && p99 < 100.0, "{routed}");
    // Both planes' signed frames came through the router and were timed.
    for plane in 0..2 {
        assert!(
            figure(&routed, "frames_per_s", plane).unwrap() > 3.0,
            "plane {plane}: {routed}"
        );
    }
    assert!(figure(&routed, "frame_age_ms", 0).is_some(), "{routed}");
    assert_ne!(routed["verdict"]["verdict"], "NO-GO", "{routed}");
    assert!(figure(&direct, "rtt_ms", 0).is_some(), "{direct}");
    assert!(figure(&direct, "video_rtt_ms", 0).is_some(), "{direct}");
    assert!(routed["measured"]["video_rtt_ms"].is_null(), "{routed}");
}
