//! End to end over real sockets on loopback: real site and remote processes, QUIC with mutual
//! TLS, certificates made per test.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The tests run real gateways with a 500 Hz real-time loop: one at a time, so that they do not
/// compete for the 2 cores and measure each other.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_gateway-site")
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("e2e-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A free UDP port on loopback whose next port is free too: zenoh listens on the first, the
/// video link on the second (bound and released; QUIC listens on UDP).
fn free_port() -> u16 {
    loop {
        let a = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = a.local_addr().unwrap().port();
        if port < u16::MAX && std::net::UdpSocket::bind(("127.0.0.1", port + 1)).is_ok() {
            return port;
        }
    }
}

fn site_config(dir: &Path, port: u16, extra: &str) -> PathBuf {
    let path = dir.join("site.toml");
    std::fs::write(
        &path,
        format!("[network]\nlisten = [\"quic/127.0.0.1:{port}\"]\npki_dir = \"pki\"\n{extra}"),
    )
    .unwrap();
    path
}

fn pki(dir: &Path) -> PathBuf {
    let p = dir.join("pki");
    certs::Pki::create_dir(&p, 5).unwrap();
    p
}

/// A script: released for `release_s`, then the deadman held and +x motion.
fn script(dir: &Path, release_s: f64) -> PathBuf {
    let path = dir.join("script.toml");
    std::fs::write(
        &path,
        format!(
            "[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = {release_s}\ndeadman = true\ntwist = [0.8, 0.0, 0.0, 0.0, 0.0, 0.0]\nguidewire = 0.5\n"
        ),
    )
    .unwrap();
    path
}

/// A running site whose stderr lines are collected with their arrival times.
struct Site {
    child: Child,
    lines: Arc<Mutex<Vec<(Instant, String)>>>,
}

impl Site {
    fn start(config: &Path, report: &Path, duration_s: f64) -> Site {
        let mut child = Command::new(exe())
            .args(["run", "--arm", "--quiet", "--config"])
            .arg(config)
            .arg("--report")
            .arg(report)
            .args(["--duration-s", &duration_s.to_string()])
            .stdin(Stdio::piped())
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                sink.lock().unwrap().push((Instant::now(), line));
            }
        });
        std::thread::sleep(Duration::from_millis(700));
        Site { child, lines }
    }

    fn finish(mut self, report: &Path) -> Value {
        let status = self.child.wait().unwrap();
        assert!(
            status.success(),
            "site exited with {status}: {:#?}",
            self.lines.lock().unwrap()
        );
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap()
    }
}

fn remote(
    port: u16,
    pki: &Path,
    identity: &str,
    script: &Path,
    duration_s: f64,
    report: &Path,
    extra: &[&str],
) -> Child {
    Command::new(exe())
        .args([
            "remote",
            "--quiet",
            "--connect",
            &format!("quic/127.0.0.1:{port}"),
            "--identity",
            identity,
        ])
        .arg("--pki-dir")
        .arg(pki)
        .arg("--script")
        .arg(script)
        .args([
            "--duration-s",
            &duration_s.to_string(),
            "--connect-timeout-ms",
            "3000",
        ])
        .arg("--report")
        .arg(report)
        .arg("--record-dir")
        .arg(pki.parent().unwrap_or(pki).join("remote-recordings"))
        .args(if extra.contains(&"--viewer") {
            &[][..]
        } else {
            &["--no-viewer"][..]
        })
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut v = v;
    for p in path {
        v = &v[*p];
    }
    v.as_f64().unwrap_or_else(|| panic!("{path:?} in {v}"))
}

#[test]
fn commands_flow_move_the_arm_and_state_returns() {
    let _serial = serial();
    let dir = TempDir::new("flow");
    let pki = pki(&dir.0);
    let port = free_port();
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        7.0,
    );
    let r = remote(
        port,
        &pki,
        "operator",
        &script(&dir.0, 1.0),
        5.0,
        &dir.0.join("remote.json"),
        &[],
    );
    let out = r.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    let _serial = serial();
    let dir = TempDir::new("observer");
    let pki = pki(&dir.0);
    let port = free_port();
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        5.0,
    );
    let r = remote(
        port,
        &pki,
        "observer",
        &script(&dir.0, 0.5),
        3.0,
        &dir.0.join("remote.json"),
        &[],
    );
    let out = r.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    assert_eq!(num(&s, &["accepted"]), 0.0, "{s}");
    assert_eq!(num(&s, &["max_magnet_travel_m"]), 0.0, "{s}");
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    // The observer's remote sends commands all the time; zenoh's access control must stop them
    // before they reach the site (the supervisor would refuse them too, as NoAuthority).
    assert!(num(&rm, &["commands_sent"]) > 300.0, "{rm}");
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
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        9.0,
    );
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
        assert!(!out.status.success(), "{name}: connected");
        let err = String::from_utf8_lossy(&out.stderr);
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
    let _serial = serial();
    let dir = TempDir::new("kill");
    let pki = pki(&dir.0);
    let port = free_port();
    let wanted = 20;
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        300.0,
    );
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
    let last_state_line = |site: &Site| {
        site.lines
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(|(_, l)| l.contains(" → "))
            .map(|(_, l)| l.clone())
            .unwrap_or_default()
    };
    let mut stops = Vec::new();
    let mut false_stops = 0;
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
        while !last_state_line(&site).ends_with("→ Teleop ()")
            && start.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(
            last_state_line(&site).ends_with("→ Teleop ()"),
            "attempt {attempt}: never reached Teleop: {:#?}",
            {
                let l = site.lines.lock().unwrap();
                l[l.len().saturating_sub(20)..]
                    .iter()
                    .map(|(_, s)| s.clone())
                    .collect::<Vec<_>>()
            }
        );
        std::thread::sleep(Duration::from_millis(300 + 37 * (attempt as u64 % 10)));
        let mark = site.lines.lock().unwrap().len();
        let still_teleop = last_state_line(&site).ends_with("→ Teleop ()");
        r.kill().unwrap(); // SIGKILL
        let _ = r.wait();
        if !still_teleop {
            false_stops += 1; // stopped while the remote was alive: not a kill measurement
        } else {
            let t = Instant::now();
            let mut value = None;
            while value.is_none() && t.elapsed() < Duration::from_secs(3) {
                value = site.lines.lock().unwrap()[mark..]
                    .iter()
                    .find_map(|(_, l)| {
                        l.split("stop after last command ")
                            .nth(1)
                            .map(|v| v.to_string())
                    });
                std::thread::sleep(Duration::from_millis(5));
            }
            let v = value.unwrap_or_else(|| panic!("attempt {attempt}: no stop after the kill"));
            // "X ms (this tick came Y ms after the previous)"
            let x: f64 = v.split(" ms").next().unwrap().parse().unwrap();
            let y: f64 = v
                .split("came ")
                .nth(1)
                .unwrap()
                .split(" ms")
                .next()
                .unwrap()
                .parse()
                .unwrap();
            stops.push((x, y));
        }
        // The next remote gets authority once this session is gone (its 500 ms lease).
        std::thread::sleep(Duration::from_millis(900));
    }
    let mut site = site;
    let _ = site.child.kill();
    let _ = site.child.wait();
    assert_eq!(stops.len(), wanted, "false stops {false_stops}");
    let worst = stops.iter().map(|s| s.0).fold(0.0_f64, f64::max);
    let late_ticks = stops.iter().filter(|s| s.1 > 2.5).count();
    println!(
        "killed the remote {} times: stop after the last accepted command, ms (tick interval): {stops:?}; worst {worst:.2} ms; \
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
    let _serial = serial();
    let dir = TempDir::new("replay");
    let pki = pki(&dir.0);
    let port = free_port();
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        8.0,
    );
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
            .args(["run", "--quiet", "--config"])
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
        .args(["run", "--quiet", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("drivers.estop_serial = /dev/tsg-no-such-estop"),
        "{err}"
    );
}

/// A pseudo-terminal standing in for the e-stop box: (its end, the device path).
fn pty() -> (std::fs::File, PathBuf) {
    use std::os::fd::FromRawFd;
    let (mut master, mut slave) = (0, 0);
    // SAFETY: openpty fills two fds; the name, termios and winsize arguments may be null.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0);
    let path = std::fs::read_link(format!("/proc/self/fd/{slave}")).unwrap();
    // SAFETY: fresh fds owned here; the slave stays open (leaked) so the pty lives.
    let master = unsafe { std::fs::File::from_raw_fd(master) };
    std::mem::forget(unsafe { std::fs::File::from_raw_fd(slave) });
    (master, path)
}

#[test]
fn the_physical_serial_estop_stops_teleop_and_stays_latched() {
    use std::io::Write;
    let _serial = serial();
    let dir = TempDir::new("estop");
    let pki = pki(&dir.0);
    let port = free_port();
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
    let site = Site::start(
        &site_config(&dir.0, port, &extra),
        &dir.0.join("site.json"),
        5.0,
    );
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

/// The only `.mcap` file in `dir`.
fn recording_in(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

fn topic_counts(buf: &[u8]) -> std::collections::BTreeMap<String, u64> {
    let mut counts = std::collections::BTreeMap::new();
    for m in gateway_core::record::scan(buf).messages {
        *counts.entry(m.topic).or_insert(0) += 1;
    }
    counts
}

/// `python3` with the PyPI `mcap` reader importable: the installed one, or one installed once
/// into this build's target folder (no system-wide install; `.ci/run` does the same).
fn python_mcap() -> Command {
    let deps = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pydeps");
    let probe = |with_path: bool| {
        let mut c = Command::new("python3");
        if with_path {
            c.env("PYTHONPATH", &deps);
        }
        c.args(["-c", "import mcap.reader, zstandard"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !probe(true) {
        let status = Command::new("python3")
            .args(["-m", "pip", "install", "--quiet", "--target"])
            .arg(&deps)
            .args(["mcap==1.6.0", "zstandard", "lz4"])
            .status()
            .expect("python3 is needed to check recordings with the independent mcap reader");
        assert!(status.success(), "pip install mcap failed");
        assert!(probe(true), "mcap not importable after installing it");
    }
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", &deps);
    c
}

fn python_read(path: &Path) -> Value {
    let out = python_mcap()
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_mcap.py"))
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python mcap could not read {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn record_tool(args: &[&str], file: &Path) -> (i32, Value) {
    let out = Command::new(exe())
        .arg("record")
        .arg(args[0])
        .arg(file)
        .args(&args[1..])
        .output()
        .unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out.status.code().unwrap_or(-1), v)
}

#[test]
fn a_session_is_recorded_verified_read_by_python_and_replays_without_divergence() {
    let _serial = serial();
    let dir = TempDir::new("record");
    let pki = pki(&dir.0);
    let port = free_port();
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        5.0,
    );
    let rr = dir.0.join("remote.json");
    let mut r = remote(port, &pki, "operator", &script(&dir.0, 0.5), 3.5, &rr, &[]);
    assert!(r.wait().unwrap().success());
    let site_report = site.finish(&dir.0.join("site.json"));
    let remote_report = read(&rr);
    let ca = pki.join("ca.pem");

    // The site's file: every channel with the expected counts.
    let site_file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&site_file).unwrap();
    let counts = topic_counts(&buf);
    let rejected: f64 = site_report["rejected"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_f64().unwrap())
        .sum();
    let accepted = num(&site_report, &["accepted"]);
    assert!(accepted > 300.0, "{site_report}");
    assert_eq!(counts["/site/tick"] as f64, num(&site_report, &["ticks"]));
    assert_eq!(counts["/site/command"] as f64, accepted + rejected);
    assert!(counts["/site/event"] >= 2, "{counts:?}");
    assert!(counts["/site/session"] >= 2, "{counts:?}"); // session + authority request
    assert!(counts["/site/latency"] >= 10, "{counts:?}");
    assert!(counts["/site/frame"] >= 40, "{counts:?}");
    // Both planes' images as foxglove.CompressedImage, and the roadmaps. (The capture-log entry
    // of the last pulse may miss the loop's last tick at shutdown.)
    let images = counts["/site/fluoro/A"] + counts["/site/fluoro/B"];
    assert!(
        (0..=2).contains(&(images - counts["/site/frame"])),
        "{counts:?}"
    );
    assert!(
        counts["/site/fluoro/A"] >= 40 && counts["/site/fluoro/B"] >= 40,
        "{counts:?}"
    );
    assert!(counts["/site/fluoro/roadmap"] >= 2, "{counts:?}");
    assert!(counts["/tf"] >= 100, "{counts:?}");
    assert!(counts["/record/chain"] >= 8, "{counts:?}"); // ≥ one per 500 ms over 5 s
    assert_eq!(counts["/record/session"], 1);
    let stats = &site_report["recording"];
    assert_eq!(stats["closed"], true, "{stats}");
    assert_eq!(num(stats, &["lost_critical"]), 0.0);

    // The remote's file.
    let remote_file = recording_in(&dir.0.join("remote-recordings"));
    let rbuf = std::fs::read(&remote_file).unwrap();
    let rcounts = topic_counts(&rbuf);
    assert_eq!(
        rcounts["/remote/command"] as f64,
        num(&remote_report, &["commands_sent"])
    );
    assert!(rcounts["/remote/site_state"] > 100, "{rcounts:?}");
    assert!(rcounts["/remote/latency"] > 10, "{rcounts:?}");
    assert!(rcounts["/remote/frame"] > 40, "{rcounts:?}");

    // The independent reader agrees on every channel's count, and on the summary.
    for (file, counts) in [(&site_file, &counts), (&remote_file, &rcounts)] {
        let py = python_read(file);
        for (topic, n) in counts {
            assert_eq!(py["topics"][topic].as_u64(), Some(*n), "{topic} in {py}");
        }
        assert_eq!(
            py["summary_messages"].as_u64(),
            Some(counts.values().sum::<u64>())
        );
        assert_eq!(py["json_errors"], 0);
    }

    // Both verify, signed by certificates of the right roles from this CA.
    let ca_arg = ca.to_str().unwrap();
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &site_file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["integrity"], "intact");
    assert!(v["signer"].as_str().unwrap().contains("role site"), "{v}");
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &remote_file);
    assert_eq!(code, 0, "{v}");
    assert!(
        v["signer"].as_str().unwrap().contains("role operator"),
        "{v}"
    );
    // Against another CA the signer is not trusted.
    let other = certs::Pki::create_dir(&dir.0.join("other-pki"), 5).unwrap();
    drop(other);
    let other_ca = dir.0.join("other-pki").join("ca.pem");
    let (code, v) = record_tool(&["verify", "--ca", other_ca.to_str().unwrap()], &site_file);
    assert_eq!(code, 1, "{v}");
    assert_eq!(v["signer_trusted"], false);

    // Replay: every recorded decision, tick output and event reproduced.
    let (code, v) = record_tool(&["replay"], &site_file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0);
    assert_eq!(
        v["entries"].as_u64().unwrap(),
        counts["/site/command"]
            + counts["/site/tick"]
            + counts["/site/session"]
            + counts["/site/staff"]
            + counts["/site/latency"]
            + counts["/site/frame"]
    );

    // One flipped byte in the middle: verify fails.
    let mut flipped = buf.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x01;
    let bad = dir.0.join("flipped.mcap");
    std::fs::write(&bad, &flipped).unwrap();
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &bad);
    assert_eq!(code, 1, "{v}");
    assert_eq!(v["integrity"], "altered");
}

#[test]
fn kill_9_leaves_a_recording_whose_completed_chunks_read_back_and_recover() {
    let _serial = serial();
    let dir = TempDir::new("record-kill");
    let pki = pki(&dir.0);
    let port = free_port();
    let mut site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        30.0,
    );
    let rr = dir.0.join("remote.json");
    let mut r = remote(port, &pki, "operator", &script(&dir.0, 0.5), 10.0, &rr, &[]);
    std::thread::sleep(Duration::from_millis(3000));
    site.child.kill().unwrap(); // SIGKILL
    let killed_at = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let _ = site.child.wait();
    let _ = r.kill();
    let _ = r.wait();

    let file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&file).unwrap();
    let scan = gateway_core::record::scan(&buf);
    assert!(!scan.closed);
    let ticks = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/site/tick")
        .count();
    // About 3.7 s of 500 Hz ticks ran; with 500 ms chunks at most ~0.5 s (+ a stall) is lost.
    assert!(ticks > 1000, "only {ticks} ticks readable after kill -9");
    let (code, v) = record_tool(
        &["verify", "--ca", pki.join("ca.pem").to_str().unwrap()],
        &file,
    );
    assert_eq!(code, 3, "{v}");
    assert_eq!(v["integrity"], "truncated");
    let verified_until = v["verified_until_ns"].as_u64().unwrap();
    let lost_s = killed_at.saturating_sub(verified_until) as f64 * 1e-9;
    assert!(
        lost_s < 1.5,
        "the last signed checkpoint is {lost_s:.2} s before the kill"
    );

    let out = dir.0.join("recovered.mcap");
    let o = Command::new(exe())
        .args(["record", "recover"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recovered = std::fs::read(&out).unwrap();
    let rscan = gateway_core::record::scan(&recovered);
    assert!(rscan.closed && rscan.error.is_none());
    assert_eq!(rscan.messages.len(), scan.messages.len());
    // The independent reader reads the recovered file in full.
    let py = python_read(&out);
    assert_eq!(
        py["topics"]["/site/tick"].as_u64(),
        Some(ticks as u64),
        "{py}"
    );
    // Still authentic up to the same checkpoint, and honest about the rest.
    let (code, v2) = record_tool(
        &["verify", "--ca", pki.join("ca.pem").to_str().unwrap()],
        &out,
    );
    assert_eq!(code, 3, "{v2}");
    assert_eq!(v2["verified_messages"], v["verified_messages"]);
    // And the recovered journal still replays without divergence.
    let (code, v3) = record_tool(&["replay"], &out);
    assert_eq!(code, 0, "{v3}");
}

#[test]
fn a_full_disk_stops_the_recording_not_control() {
    use std::os::unix::process::CommandExt;
    let _serial = serial();
    let dir = TempDir::new("record-full");
    let pki = pki(&dir.0);
    let port = free_port();
    let config = site_config(&dir.0, port, "");
    let report = dir.0.join("site.json");
    // A file-size limit of 12 MiB for the site: with biplane images recorded the recording hits
    // it after about two seconds, after some complete chunks.
    let mut cmd = Command::new(exe());
    cmd.args(["run", "--arm", "--quiet", "--config"])
        .arg(&config)
        .arg("--report")
        .arg(&report)
        .args(["--duration-s", "5"])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .stdout(Stdio::null());
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: 12 << 20,
                rlim_max: 12 << 20,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let lines = std::thread::spawn(move || {
        BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<_>>()
    });
    std::thread::sleep(Duration::from_millis(700));
    let rr = dir.0.join("remote.json");
    let mut r = remote(port, &pki, "operator", &script(&dir.0, 0.5), 3.5, &rr, &[]);
    assert!(r.wait().unwrap().success());
    let status = child.wait().unwrap();
    let lines = lines.join().unwrap();
    assert!(status.success(), "site exited with {status}: {lines:#?}");
    let site = read(&report);
    let remote = read(&rr);

    // The recording stopped with the error, and staff were told.
    let rec = &site["recording"];
    assert!(
        rec["error"].as_str().is_some_and(|e| !e.is_empty()),
        "{rec}"
    );
    assert_eq!(rec["closed"], false);
    assert!(
        lines.iter().any(|l| l.contains("RECORDING STOPPED")),
        "{lines:#?}"
    );
    // Control went on: the loop kept its rate, commands were applied, the magnet moved.
    let ticks = num(&site, &["ticks"]);
    assert!(ticks > 0.9 * 5.0 * 500.0 - 400.0, "ticks {ticks}");
    let sent = num(&remote, &["commands_sent"]);
    let accepted = num(&site, &["accepted"]);
    assert!(
        accepted > 0.9 * sent - 50.0,
        "accepted {accepted} of {sent}"
    );
    assert!(num(&site, &["max_magnet_travel_m"]) > 0.005, "{site}");
    assert!(num(&site, &["period_us", "p99"]) < 10_000.0, "{site}");
    // What was written before the limit is readable and authentic up to its last checkpoint.
    let file = recording_in(&dir.0.join("recordings"));
    assert!(std::fs::metadata(&file).unwrap().len() <= 12 << 20);
    let v = gateway_core::record::verify(&std::fs::read(&file).unwrap());
    assert_eq!(
        v.integrity,
        gateway_core::record::Integrity::Truncated,
        "{}",
        v.detail
    );
    assert!(v.verified_messages > 100, "{}", v.detail);
}

/// A free TCP port on loopback (the viewer serves HTTP).
fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn http_get(port: u16, path: &str) -> (String, Vec<u8>) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let split = out
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("an HTTP response");
    (
        String::from_utf8_lossy(&out[..split]).to_string(),
        out[split + 4..].to_vec(),
    )
}

#[test]
fn biplane_fluoroscopy_reaches_the_viewer_with_its_age() {
    let _serial = serial();
    let dir = TempDir::new("fluoro");
    let pki = pki(&dir.0);
    let port = free_port();
    let site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        7.0,
    );
    let viewer = free_tcp_port();
    let viewer_arg = format!("127.0.0.1:{viewer}");
    let r = remote(
        port,
        &pki,
        "operator",
        &script(&dir.0, 1.0),
        5.0,
        &dir.0.join("remote.json"),
        &["--viewer", &viewer_arg],
    );
    std::thread::sleep(Duration::from_millis(3000));
    // The page, both planes at 1024², and the roadmap.
    let (head, page) = http_get(viewer, "/");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(String::from_utf8_lossy(&page).contains("plane B"));
    for plane in ["A", "B"] {
        let (head, body) = http_get(viewer, &format!("/frame/{plane}"));
        assert!(head.starts_with("HTTP/1.1 200"), "{plane}: {head}");
        assert_eq!(body.len(), 16 + 1024 * 1024, "{plane}");
        let age = f32::from_le_bytes(body[12..16].try_into().unwrap());
        assert!(
            age.is_finite() && age > 0.0 && age < 500.0,
            "{plane}: age {age} ms"
        );
        // Not a blank image: the frame has the dark wire and the bright background.
        let px = &body[16..];
        assert!(
            px.iter().any(|v| *v < 120) && px.iter().any(|v| *v > 180),
            "{plane}"
        );
        let (head, _) = http_get(viewer, &format!("/roadmap/{plane}"));
        assert!(head.starts_with("HTTP/1.1 200"), "{plane} roadmap: {head}");
    }
    let out = r.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    let f = &rm["fluoro"];
    println!("site relay: {}", s["fluoro"]);
    println!("remote viewer: {f}");
    // 15 pulses/s per plane for ~5 s: at least 3 s worth shown on each plane, none dropped as bad.
    assert!(f["shown"][0].as_f64().unwrap() >= 45.0, "{f}");
    assert!(f["shown"][1].as_f64().unwrap() >= 45.0, "{f}");
    for reason in [
        "too_short",
        "bad_magic",
        "length",
        "decode",
        "wrong_size",
        "codec",
    ] {
        assert!(f["dropped"].get(reason).is_none(), "{reason}: {f}");
    }
    // Age when shown on loopback: capture → render → encode → send → decode.
    let age_p50 = f["age_ms"][0].as_f64().unwrap();
    assert!(age_p50 > 1.0 && age_p50 < 150.0, "{f}");
    // Every command carried a shown frame, so the supervisor judged the view fresh and moved.
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.01, "{s}");
    let sent = &s["fluoro"]["frames_sent"];
    assert!(
        sent[0].as_f64().unwrap() >= 60.0 && sent[1].as_f64().unwrap() >= 60.0,
        "{s}"
    );
}

/// Sum of |x| over every number in a JSON value (NaN if there is none).
fn abs_sum(v: &Value) -> f64 {
    fn walk(v: &Value, acc: &mut (f64, usize)) {
        match v {
            Value::Number(n) => {
                acc.0 += n.as_f64().unwrap_or(f64::NAN).abs();
                acc.1 += 1;
            }
            Value::Array(a) => a.iter().for_each(|x| walk(x, acc)),
            _ => {}
        }
    }
    let mut acc = (0.0, 0);
    walk(v, &mut acc);
    if acc.1 == 0 {
        f64::NAN
    } else {
        acc.0
    }
}

fn find_key<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    match v {
        Value::Object(m) => m
            .get(key)
            .or_else(|| m.values().find_map(|x| find_key(x, key))),
        Value::Array(a) => a.iter().find_map(|x| find_key(x, key)),
        _ => None,
    }
}

#[test]
fn pausing_x_ray_makes_the_view_stale_and_stops_motion_until_it_resumes() {
    let _serial = serial();
    let dir = TempDir::new("xray");
    let pki = pki(&dir.0);
    let port = free_port();
    let mut site = Site::start(
        &site_config(&dir.0, port, ""),
        &dir.0.join("site.json"),
        7.5,
    );
    let r = remote(
        port,
        &pki,
        "operator",
        &script(&dir.0, 1.0),
        6.0,
        &dir.0.join("remote.json"),
        &[],
    );
    // Teleop from ~1 s; x-ray paused at ~2.5 s for 1.5 s.
    std::thread::sleep(Duration::from_millis(2500));
    let stdin = site.child.stdin.as_mut().unwrap();
    use std::io::Write;
    writeln!(stdin, "x").unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    writeln!(stdin, "x").unwrap();
    let out = r.wait_with_output().unwrap();
    assert!(out.status.success());
    let s = site.finish(&dir.0.join("site.json"));
    assert!(num(&s, &["fluoro", "paused_pulses"]) >= 15.0, "{s}");
    // The ticks: view scale 1 in teleop before the pause, 0 (stale) during it with no joint
    // motion, 1 again after it.
    let buf = std::fs::read(recording_in(&dir.0.join("recordings"))).unwrap();
    let mut phases: Vec<(bool, f64, f64)> = Vec::new(); // (stale, view_scale, |qdot|)
    for m in gateway_core::record::scan(&buf).messages {
        if m.topic != "/site/tick" {
            continue;
        }
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        let status = find_key(&v, "status").unwrap();
        if status["state"] != "Teleop" {
            continue;
        }
        let view = status["view_scale"].as_f64().unwrap();
        let qdot = abs_sum(&status["qdot"]);
        assert!(qdot.is_finite(), "{}", status["qdot"]);
        phases.push((view == 0.0, view, qdot));
    }
    let first_stale = phases
        .iter()
        .position(|p| p.0)
        .expect("the view went stale");
    let last_stale = phases.iter().rposition(|p| p.0).unwrap();
    assert!(
        phases[..first_stale].iter().any(|p| p.1 == 1.0),
        "fresh before the pause"
    );
    assert!(
        phases[last_stale + 1..].iter().any(|p| p.1 == 1.0),
        "fresh again after the resume"
    );
    // Stale for about the pause less the 300 ms stale age (500 Hz ticks): 1.0–1.5 s.
    let stale_ticks = phases.iter().filter(|p| p.0).count();
    assert!(
        (400..=800).contains(&stale_ticks),
        "{stale_ticks} stale ticks"
    );
    // No joint motion commanded while stale (after the stop ramp of a few ticks).
    let still = phases.iter().filter(|p| p.0).skip(100).all(|p| p.2 < 1e-9);
    assert!(still, "moved while the view was stale");
}
