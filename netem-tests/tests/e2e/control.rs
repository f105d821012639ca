//! Control over real processes: commands, roles, certificates, the deadman on a killed remote,
//! replay and tampering, bad configuration, the serial e-stop line.

use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::*;

#[test]
fn commands_flow_move_the_arm_and_state_returns() {
    let (_serial, dir, pki, port) = setup("flow");
    let site = Site::in_dir(&dir, port, "", 7.0);
    let r = remote_in(&dir, &pki, port, "operator", 1.0, 5.0, "remote.json");
    wait_ok(r);
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    assert!(num(&s, &["accepted"]) > 400.0, "{s}");
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.01, "{s}");
    assert!(
        s["states"]
            .as_array()
            .unwrap()
            .iter()
            .any(|v| v == "Teleop"),
        "{s}"
    );
    assert_eq!(num(&s, &["bad_tags"]), 0.0);
    assert_eq!(rm["had_authority"], true, "{rm}");
    assert!(num(&rm, &["states_received"]) > 200.0, "{rm}");
    assert!(num(&rm, &["probes_answered"]) > 20.0, "{rm}");
    assert!(num(&rm, &["frames_seen"]) > 30.0, "{rm}");
    let rtt = &rm["control_rtt_ms"];
    println!(
        "control-path RTT on loopback (command → acknowledging state), ms: p50 {} p99 {} max {}",
        rtt[0], rtt[1], rtt[2]
    );
    println!("site loop period µs: {}", s["period_us"]);
}

#[test]
fn an_observer_cannot_command() {
    use zenoh::Wait;
    let (_serial, dir, pki, port) = setup("observer");
    let site = Site::in_dir(&dir, port, "", 6.0);
    let r = remote_in(&dir, &pki, port, "observer", 0.5, 3.0, "remote.json");
    // An observer's certificate in a zenoh session of its own puts on the command key (its
    // console sends no commands, only beats): zenoh's access control must stop them before
    // they reach the site, which would count them as malformed envelopes.
    let z = zenoh_client(
        &certs::pki::TlsFiles::in_dir(&pki, "observer"),
        &format!("quic/127.0.0.1:{port}"),
    );
    std::thread::sleep(Duration::from_millis(500));
    let up = gateway_core::protocol::keys::SiteKeys::new("localhost")
        .unwrap()
        .up();
    const PUTS: usize = 200;
    for _ in 0..PUTS {
        z.put(&up, b"not an envelope".to_vec()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    wait_ok(r);
    drop(z);
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    assert_eq!(num(&s, &["accepted"]), 0.0, "{s}");
    assert_eq!(num(&s, &["max_magnet_travel_m"]), 0.0, "{s}");
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    // The console beat (five a second, `heard::OBSERVER_BEAT_EVERY`, for the 3 s it ran) and
    // sent no command.
    assert_eq!(num(&rm, &["commands_sent"]), 0.0, "{rm}");
    assert!(num(&rm, &["beats_sent"]) > 10.0, "{rm}");
    // None of the observer's puts on the command key reached the site.
    assert_eq!(
        num(&s, &["malformed"]),
        0.0,
        "{PUTS} observer puts on the command key got through the ACL: {s}"
    );
    assert_eq!(
        num(&s, &["rejected", "NoAuthority"]),
        0.0,
        "observer commands got through the ACL: {s}"
    );
    assert_eq!(
        num(&s, &["bad_tags"]) + num(&s, &["unknown_sessions"]),
        0.0,
        "{s}"
    );
    assert!(
        !s["states"]
            .as_array()
            .unwrap()
            .iter()
            .any(|v| v == "Teleop"),
        "{s}"
    );
    // The observer watches: state reaches it.
    assert!(num(&rm, &["states_received"]) > 100.0, "{rm}");
    assert_eq!(rm["had_authority"], false);
}

#[test]
fn foreign_expired_and_missing_certificates_are_refused() {
    let _serial = serial();
    let dir = TempDir::new("foreign");
    let pki_dir = pki(&dir.0);
    let port = free_port();
    let site = Site::in_dir(&dir, port, "", 9.0);
    // A certificate from another CA (the remote also trusts only that CA).
    let foreign = dir.0.join("foreign");
    certs::Pki::create_dir(&foreign, 5).unwrap();
    // An expired operator certificate from the right CA.
    let expired = dir.0.join("expired");
    std::fs::create_dir_all(&expired).unwrap();
    std::fs::copy(pki_dir.join("ca.pem"), expired.join("ca.pem")).unwrap();
    let ca = certs::Pki::load(&pki_dir).unwrap();
    let old = ca
        .issue_with_validity(certs::Role::Operator, -10, 2, &[])
        .unwrap();
    certs::pki::write_identity(&expired, "operator", &old).unwrap();
    let sc = script(&dir.0, 0.5);
    for (name, pki) in [("foreign", &foreign), ("expired", &expired)] {
        let start = Instant::now();
        let out = remote(
            port,
            pki,
            "operator",
            &sc,
            2.0,
            &dir.0.join(format!("{name}.json")),
            &[],
        )
        .wait_with_output()
        .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        // Exit 3: no session with the site (the harness tells that from a remote that broke).
        assert_eq!(out.status.code(), Some(3), "{name}: {err}");
        assert!(err.contains("could not connect"), "{name}: {err}");
        assert!(
            start.elapsed() < Duration::from_secs(8),
            "{name}: did not give up in time"
        );
    }
    // No certificate at all.
    let empty = dir.0.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = remote(
        port,
        &empty,
        "operator",
        &sc,
        2.0,
        &dir.0.join("none.json"),
        &[],
    )
    .wait_with_output()
    .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing certificate file"));
    let s = site.finish(&dir.0.join("site.json"));
    assert!(s["sessions"].as_object().unwrap().is_empty(), "{s}");
    assert_eq!(num(&s, &["accepted"]), 0.0);
    println!("TLS refusals the site observed: {}", s["tls_refused"]);
    assert!(
        num(&s, &["tls_refused"]) >= 2.0,
        "the site logged the refused handshakes: {s}"
    );
}

#[test]
fn killing_the_remote_brings_hold_within_ttl_plus_a_tick() {
    let (_serial, dir, pki, port) = setup("kill");
    let wanted = 20;
    let site = Site::in_dir(&dir, port, "", 300.0);
    // A long release: authority passes to the new session only once the killed one's lease has
    // expired, and a deadman already held when authority arrives does not count (re-arm).
    // Repeating, so that a re-arm missed because of a stall (the site then rightly waits for a
    // release) comes round again.
    let sc = dir.0.join("cycle.toml");
    std::fs::write(
        &sc,
        "repeat_s = 6.0\n[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = 2.5\ndeadman = true\ntwist = [0.8, 0.0, 0.0, 0.0, 0.0, 0.0]\n",
    )
    .unwrap();
    let mut stops = Vec::new();
    let mut false_stops = 0;
    let mut no_teleop = 0;
    for attempt in 0..2 * wanted {
        if stops.len() == wanted {
            break;
        }
        let mut r = remote(
            port,
            &pki,
            "operator",
            &sc,
            60.0,
            &dir.0.join("r.json"),
            &[],
        );
        let start = Instant::now();
        while !site.last_state().ends_with("→ Teleop ()")
            && start.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        if !site.last_state().ends_with("→ Teleop ()") {
            // Not the property under test (the stop after a kill), but never expected: seen
            // once in CI (2026-12-17) after a kill, with no state change for 10 s. Kept
            // visible: the site's last lines and this remote's stderr are printed, at most two
            // such attempts are tolerated, and the attempt is not a measurement.
            let _ = r.kill();
            let out = r.wait_with_output().unwrap();
            let l = site.lines.lock().unwrap();
            let tail: Vec<String> = l[l.len().saturating_sub(20)..]
                .iter()
                .map(|(_, s)| s.clone())
                .collect();
            println!(
                "attempt {attempt}: never reached Teleop in 10 s: site {tail:#?}; remote stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            no_teleop += 1;
            assert!(no_teleop <= 2, "{no_teleop} attempts never reached Teleop");
            drop(l);
            std::thread::sleep(Duration::from_millis(900));
            continue;
        }
        std::thread::sleep(Duration::from_millis(300 + 37 * (attempt as u64 % 10)));
        let mark = site.lines.lock().unwrap().len();
        let still_teleop = site.last_state().ends_with("→ Teleop ()");
        r.kill().unwrap(); // SIGKILL
        let _ = r.wait();
        if !still_teleop {
            false_stops += 1; // stopped while the remote was alive: not a kill measurement
        } else {
            let (x, y) = site
                .stop_after(mark)
                .unwrap_or_else(|| panic!("attempt {attempt}: no stop after the kill"));
            stops.push((x, y));
        }
        // The next remote gets authority once this session is gone (its 2 s lease).
        std::thread::sleep(Duration::from_millis(2400));
    }
    let mut site = site;
    let _ = site.child.kill();
    let _ = site.child.wait();
    assert_eq!(stops.len(), wanted, "false stops {false_stops}");
    let worst = stops.iter().map(|s| s.0).fold(0.0_f64, f64::max);
    let late_ticks = stops.iter().filter(|s| s.1 > 2.5).count();
    println!(
        "killed the remote {} times ({no_teleop} remotes never reached Teleop): stop after the last accepted command, ms (tick interval): {stops:?}; worst {worst:.2} ms; \
         {late_ticks} stop ticks came late (the VM stalled the loop); false stops while alive: {false_stops}",
        stops.len()
    );
    // The stop is the first tick after the TTL: never later than TTL + that tick's interval
    // (2 ms nominal; longer only when the machine stalls the real-time loop itself).
    for (x, y) in &stops {
        assert!(
            *x <= 100.0 + y + 0.05,
            "stop {x} ms with a {y} ms tick: not the first tick after the TTL"
        );
    }
    assert!(
        stops.iter().filter(|s| s.0 <= 102.05).count() >= wanted * 3 / 4,
        "most stops within TTL + one nominal tick: {stops:?}"
    );
}

#[test]
fn replayed_and_altered_commands_are_refused_and_counted() {
    let (_serial, dir, pki, port) = setup("replay");
    let site = Site::in_dir(&dir, port, "", 8.0);
    let sc = script(&dir.0, 0.5);
    for inject in ["replay", "tamper"] {
        let out = remote(
            port,
            &pki,
            "operator",
            &sc,
            2.5,
            &dir.0.join(format!("{inject}.json")),
            &["--inject", inject],
        )
        .wait_with_output()
        .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(800));
    }
    let s = site.finish(&dir.0.join("site.json"));
    let replays = num(&s, &["rejected", "OutOfOrder"])
        + num(&s, &["rejected", "Duplicate"])
        + num(&s, &["rejected", "TooOld"]);
    println!(
        "replayed commands refused: {replays}; altered commands refused (bad tag): {}",
        s["bad_tags"]
    );
    assert!(replays > 300.0, "{s}");
    assert!(num(&s, &["bad_tags"]) > 30.0, "{s}");
    assert!(
        num(&s, &["accepted"]) > 300.0,
        "genuine commands still flow: {s}"
    );
    // Every refusal is in the recording as a journal entry (not only the budgeted security
    // log), and the replay re-derives each one from the recorded bytes (issue #12).
    let file = recording_in(&dir.0.join("recordings"));
    let counts = topic_counts(&std::fs::read(&file).unwrap());
    let refused = num(&s, &["bad_tags"]) + num(&s, &["unknown_sessions"]) + num(&s, &["malformed"]);
    assert_eq!(
        counts.get("/site/gate").copied().unwrap_or(0) as f64,
        refused,
        "{counts:?} {s}"
    );
    let (code, v) = record_tool(&["replay"], &file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0, "{v}");
    println!(
        "replayed {} journal entries, {refused} of them gate refusals",
        v["entries"]
    );
}

#[test]
fn bad_configuration_fails_at_start_with_a_clear_message() {
    let _serial = serial();
    let dir = TempDir::new("badconfig");
    let port = free_port();
    for (extra, needle) in [
        ("[supervisor.timing]\ncommand_ttl = 100\n", "unknown field"),
        ("[supervisor.latency]\nfloor_scale = 3.0\n", "floor_scale"),
        ("", "missing certificate file"),
    ] {
        let cfg = site_config(&dir.0, port, extra);
        let out = Command::new(exe())
            .args(["site", "--quiet", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{extra}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{extra}: {err}");
    }
    // A configured driver that is not there stops start-up, naming it.
    pki(&dir.0);
    let cfg = site_config(
        &dir.0,
        port,
        "[drivers]\nestop_serial = \"/dev/tsg-no-such-estop\"\n",
    );
    let out = Command::new(exe())
        .args(["site", "--quiet", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("drivers.estop_serial = /dev/tsg-no-such-estop"),
        "{err}"
    );
    // A remote without a chosen input does not start (it used to drive the demo script with
    // the deadman held); nor does one whose endpoint would pass settings to zenoh's TLS.
    for (args, needle) in [
        (vec![], "choose the operator's input"),
        (vec!["--input", "script"], "needs --script FILE"),
        (
            vec![
                "--input",
                "keyboard",
                "--connect",
                "quic/127.0.0.1:7447#enable_mtls=false",
            ],
            "enable_mtls=false",
        ),
    ] {
        let out = Command::new(exe())
            .arg("remote")
            .args(&args)
            .arg("--pki-dir")
            .arg(dir.0.join("pki"))
            .args(["--duration-s", "1"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_ne!(out.status.code(), Some(0), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

/// A pseudo-terminal standing in for the e-stop box: (its end, the device path).
#[test]
fn the_physical_serial_estop_stops_teleop_and_stays_latched() {
    use std::io::Write;
    let (_serial, dir, pki, port) = setup("estop");
    let (mut estop_box, device) = pty();
    // The box: released heartbeats every 20 ms, pressed from t = 2.5 s.
    let box_thread = std::thread::spawn(move || {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(6) {
            let line = if start.elapsed() < Duration::from_millis(2500) {
                "OK"
            } else {
                "ESTOP"
            };
            if writeln!(estop_box, "{line}").is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    });
    let extra = format!("[drivers]\nestop_serial = \"{}\"\n", device.display());
    let site = Site::in_dir(&dir, port, &extra, 5.0);
    let rr = dir.0.join("remote.json");
    let mut r = remote(port, &pki, "operator", &script(&dir.0, 0.5), 3.5, &rr, &[]);
    assert!(r.wait().unwrap().success());
    let s = site.finish(&dir.0.join("site.json"));
    box_thread.join().unwrap();
    let states: Vec<&str> = s["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // Driving before the press, e-stop after it, and nothing the remote sends clears it.
    let teleop = states.iter().position(|s| *s == "Teleop");
    let estop = states.iter().position(|s| *s == "EStop");
    assert!(
        teleop.is_some() && estop.is_some() && teleop < estop,
        "{states:?}"
    );
    assert_eq!(states.last(), Some(&"EStop"), "{states:?}");
}

// ----- recording (issue #5) -------------------------------------------------------------------

#[test]
fn a_console_is_what_its_certificate_says_not_what_its_file_is_called() {
    let (_serial, dir, pki, port) = setup("role-from-cert");
    // An observer's certificate and key saved under the operator's file names.
    for ext in ["pem", "key"] {
        std::fs::copy(
            pki.join(format!("observer.{ext}")),
            pki.join(format!("console.{ext}")),
        )
        .unwrap();
    }
    let site = Site::in_dir(&dir, port, "", 5.0);
    let r = remote_in(&dir, &pki, port, "console", 0.5, 3.0, "remote.json");
    wait_ok(r);
    // A staff certificate is no remote console at all: refused before connecting.
    let staff = remote_in(&dir, &pki, port, "staff", 0.5, 2.0, "staff.json")
        .wait_with_output()
        .unwrap();
    assert_eq!(staff.status.code(), Some(1));
    let err = String::from_utf8_lossy(&staff.stderr);
    assert!(
        err.contains("needs an operator or observer certificate"),
        "{err}"
    );
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    assert!(s["sessions"].get("operator").is_none(), "{s}");
    assert_eq!(num(&s, &["accepted"]), 0.0, "{s}");
    assert_eq!(num(&s, &["max_magnet_travel_m"]), 0.0, "{s}");
    assert_eq!(rm["had_authority"], false, "{rm}");
    // It watched.
    assert!(num(&rm, &["states_received"]) > 100.0, "{rm}");
}

/// The command stream in QUIC datagrams (issue #17, `zenoh_config::with_datagrams`): a site
/// that offers them (`[network] datagrams`) and a console that does (`--datagrams`) open a
/// link with a best-effort companion (zenoh's `mixed_rel`), and the commands flow; a console
/// that does not offer them gets the plain link from the same site; a console that offers them
/// to a site that does not gets the plain link too. Read from the site's zenoh log of the links
/// it accepted.
#[test]
fn commands_go_in_datagrams_where_both_ends_offer_them_and_on_the_stream_otherwise() {
    let (_serial, dir, pki, port) = setup("datagrams");
    let accepted_links = [(
        "RUST_LOG",
        "warn,zenoh_transport::unicast::establishment::accept=debug",
    )];
    let links = |site: &Site| -> Vec<bool> {
        site.lines
            .lock()
            .unwrap()
            .iter()
            .filter(|(_, l)| l.contains("New transport link accepted"))
            .map(|(_, l)| l.contains("with associated link") && l.contains("is_reliable: false"))
            .collect()
    };
    let script = script(&dir.0, 0.5);
    let drive = |port: u16, name: &str, extra: &[&str]| {
        let report = dir.0.join(format!("{name}.json"));
        wait_ok(remote(port, &pki, "operator", &script, 3.0, &report, extra));
        read(&report)
    };
    let site = Site::start_env(
        &site_config(&dir.0, port, "datagrams = true\n"),
        &dir.0.join("site.json"),
        12.0,
        &accepted_links,
    );
    let with = drive(port, "with", &["--datagrams"]);
    let after_first = links(&site);
    let without = drive(port, "without", &[]);
    let after_both = links(&site);
    let s = site.finish(&dir.0.join("site.json"));

    // A site that does not offer them (the first has finished: its configuration is replaced).
    let plain_port = free_port();
    let plain = Site::start_env(
        &site_config(&dir.0, plain_port, ""),
        &dir.0.join("plain-site.json"),
        7.0,
        &accepted_links,
    );
    let offered = drive(plain_port, "offered", &["--datagrams"]);
    let plain_links = links(&plain);
    let p = plain.finish(&dir.0.join("plain-site.json"));
    println!(
        "datagrams: links with a datagram companion at the offering site {after_both:?}, at the \
         plain site {plain_links:?}; commands sent {} (both offer) / {} (console plain) / \
         {} (site plain); site accepted {} and {}",
        with["commands_sent"],
        without["commands_sent"],
        offered["commands_sent"],
        s["accepted"],
        p["accepted"]
    );
    assert_eq!(after_first, [true], "both offer: a datagram companion");
    assert_eq!(
        after_both,
        [true, false],
        "the console does not offer: plain"
    );
    assert_eq!(plain_links, [false], "the site does not offer: plain");
    // Each drove: released for 0.5 s, then 2.5 s at 200 commands/s.
    for r in [&with, &without, &offered] {
        assert_eq!(r["had_authority"], true, "{r}");
    }
    assert!(num(&s, &["accepted"]) > 2.0 * 400.0, "{s}");
    assert!(num(&p, &["accepted"]) > 400.0, "{p}");
    assert_eq!(num(&s, &["bad_tags"]) + num(&p, &["bad_tags"]), 0.0);
}
