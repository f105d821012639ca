//! Helpers of the end-to-end tests: processes, certificates, configuration, recordings.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The tests run real gateways with a 500 Hz real-time loop: one at a time, so that they do not
/// compete for the 2 cores and measure each other.
pub static SERIAL: Mutex<()> = Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_netem-tests")
}

pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("e2e-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        // Kept when `E2E_KEEP` is set, to look at a failed run's reports and recordings.
        if std::env::var_os("E2E_KEEP").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A free port on loopback whose next port is free too: zenoh listens on the first, the video
/// link on the second (below the kernel's ephemeral range: `netem_tests::ports`).
pub fn free_port() -> u16 {
    netem_tests::ports::free_ports(2).unwrap()
}

/// A site configuration in `dir`. The staff panel page is served on a port of its own
/// (`127.0.0.1:0`: tests run sites side by side) unless `extra` configures it; its table comes
/// after `extra`, whose first lines may be `[network]` keys.
pub fn site_config(dir: &Path, port: u16, extra: &str) -> PathBuf {
    let path = dir.join("site.toml");
    let panel = if extra.contains("[panel]") {
        ""
    } else {
        "[panel]\nlisten = \"127.0.0.1:0\"\n"
    };
    std::fs::write(
        &path,
        format!(
            "[network]\nlisten = [\"quic/127.0.0.1:{port}\"]\npki_dir = \"pki\"\n{extra}\n{panel}"
        ),
    )
    .unwrap();
    path
}

pub fn pki(dir: &Path) -> PathBuf {
    let p = dir.join("pki");
    certs::Pki::create_dir(&p, 5).unwrap();
    p
}

/// Writes `contents` to `path` so that a reader sees the old file or the new one whole, never
/// an empty one: tests start consoles one after another on the same script, and a console
/// started earlier may be reading it while the next call writes it (`fs::write` truncates
/// first; a console once read an empty script that way, in the CI run of stop 27).
fn write_whole(path: &Path, contents: &str) {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let tmp = path.with_extension(format!("{}-{n}.tmp", std::process::id()));
    std::fs::write(&tmp, contents).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// A script: released for `release_s`, then the deadman held and +x motion.
pub fn script(dir: &Path, release_s: f64) -> PathBuf {
    let path = dir.join("script.toml");
    write_whole(
        &path,
        &format!(
            "[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = {release_s}\ndeadman = true\ntwist = [0.8, 0.0, 0.0, 0.0, 0.0, 0.0]\nguidewire = 0.5\n"
        ),
    );
    path
}

/// A script that drives +x with the deadman held and releases it for 0.3 s every 3 s, so that
/// a Hold (a command that came too late once) ends at the next re-arm. For tests about
/// something else than the stop itself: the site's loop on this 2-core VM now and then stalls
/// for ~100 ms just after a console connects (seen in 3 of ~10 runs of the flood and full-disk
/// tests; the commands then expire and the site holds, as it must).
pub fn rearming_script(dir: &Path) -> PathBuf {
    let path = dir.join("rearming.toml");
    write_whole(
        &path,
        "repeat_s = 3.0\n[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = 0.3\ndeadman = true\ntwist = [0.8, 0.0, 0.0, 0.0, 0.0, 0.0]\nguidewire = 0.5\n",
    );
    path
}

/// An operator console on [`rearming_script`] for `duration_s`, reporting to `report`.
pub fn rearming_operator(
    dir: &Path,
    pki: &Path,
    port: u16,
    duration_s: f64,
    report: &Path,
) -> Child {
    let script = rearming_script(dir);
    remote(port, pki, "operator", &script, duration_s, report, &[])
}

/// A running site whose stderr lines are collected with their arrival times.
pub struct Site {
    pub child: Child,
    pub lines: Arc<Mutex<Vec<(Instant, String)>>>,
}

/// A failed test must not leave its site running (it would load the machine for the next
/// tests): killed when dropped, unless it was waited for.
impl Drop for Site {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Kills process `0` when dropped (a remote a failed test would otherwise leave running),
/// unless [`Reap::done`] was called once the process had been waited for (its pid may then be
/// reused).
pub struct Reap(pub u32);

impl Reap {
    /// The process was waited for: nothing to kill.
    pub fn done(self) {
        std::mem::forget(self);
    }
}

/// The `p` quantile (0..=1) of `v` (sorted in place), nearest rank.
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Wait up to `within` for a line of the site's that contains `needle`.
pub fn wait_for_line(site: &Site, needle: &str, within: Duration) {
    let t = Instant::now();
    while !site.said(needle) {
        assert!(
            t.elapsed() < within,
            "no site line with {needle:?}: {:#?}",
            site.lines.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Ends each remote as Ctrl-C would and waits for it (so that its report is written).
pub fn stop_all(remotes: Vec<(Reap, Child)>) {
    for (reap, r) in remotes {
        interrupt(&r);
        let _ = wait_any(r);
        reap.done();
    }
}

impl Drop for Reap {
    fn drop(&mut self) {
        if self.0 > 0 {
            // SAFETY: signalling a child of ours, not yet waited for, by pid.
            unsafe {
                libc::kill(self.0 as libc::pid_t, libc::SIGKILL);
            }
        }
    }
}

impl Site {
    /// Whether the site printed a line containing `needle`.
    pub fn said(&self, needle: &str) -> bool {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .any(|(_, l)| l.contains(needle))
    }

    /// The state the site last printed (`"site: A → B (REASONS)"`), or "".
    pub fn last_state(&self) -> String {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(|(_, l)| l.contains(" → "))
            .map(|(_, l)| l.clone())
            .unwrap_or_default()
    }

    /// The stop the site printed after its line `mark`, waiting up to 3 s: how long after the
    /// last accepted command it came and how long after the previous tick that tick came, ms
    /// (`"stop after last command X ms (this tick came Y ms after the previous)"`).
    pub fn stop_after(&self, mark: usize) -> Option<(f64, f64)> {
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(3) {
            let found = self.lines.lock().unwrap()[mark..]
                .iter()
                .find_map(|(_, l)| {
                    l.split("stop after last command ")
                        .nth(1)
                        .map(|v| v.to_string())
                });
            if let Some(v) = found {
                let after: f64 = v.split(" ms").next()?.parse().ok()?;
                let tick: f64 = v.split("came ").nth(1)?.split(" ms").next()?.parse().ok()?;
                return Some((after, tick));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    pub fn start(config: &Path, report: &Path, duration_s: f64) -> Site {
        Self::start_env(config, report, duration_s, &[])
    }

    /// As [`Site::start`], with more environment (e.g. a zenoh log filter in `RUST_LOG`).
    pub fn start_env(config: &Path, report: &Path, duration_s: f64, env: &[(&str, &str)]) -> Site {
        let mut child = Command::new(exe())
            .envs(env.iter().copied())
            .args(["site", "--arm", "--quiet", "--config"])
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
        // Ready when it names its staff panel: it prints that after its zenoh session listens
        // and its handshake queryable is declared (a fixed 700 ms was not always enough on a
        // fresh two-core CI run). Every site here serves a panel.
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(20) {
            let ready = lines
                .lock()
                .unwrap()
                .iter()
                .any(|(_, l)| l.contains("staff panel at"));
            if ready || child.try_wait().ok().flatten().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Site { child, lines }
    }

    pub fn finish(mut self, report: &Path) -> Value {
        let status = self.child.wait().unwrap();
        assert!(
            status.success(),
            "site exited with {status}: {:#?}",
            self.lines.lock().unwrap()
        );
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap()
    }
}

/// A quiet remote as `identity` dialling the site on `port` with the certificates in `pki`.
pub fn remote_command(port: u16, pki: &Path, identity: &str) -> Command {
    let mut c = Command::new(exe());
    c.args([
        "remote",
        "--quiet",
        "--connect",
        &format!("quic/127.0.0.1:{port}"),
        "--identity",
        identity,
        "--connect-timeout-ms",
        "3000",
    ])
    .arg("--pki-dir")
    .arg(pki);
    c
}

pub fn remote(
    port: u16,
    pki: &Path,
    identity: &str,
    script: &Path,
    duration_s: f64,
    report: &Path,
    extra: &[&str],
) -> Child {
    remote_command(port, pki, identity)
        .arg("--script")
        .arg(script)
        .args(["--duration-s", &duration_s.to_string()])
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

pub fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

pub fn num(v: &Value, path: &[&str]) -> f64 {
    let mut v = v;
    for p in path {
        v = &v[*p];
    }
    v.as_f64().unwrap_or_else(|| panic!("{path:?} in {v}"))
}

/// The strings of the array `v[key]` (a report's states, a stop's causes, a verdict's reasons).
pub fn strings<'a>(v: &'a Value, key: &str) -> Vec<&'a str> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key:?} is not an array in {v}"))
        .iter()
        .filter_map(|s| s.as_str())
        .collect()
}

pub fn pty() -> (std::fs::File, PathBuf) {
    gateway_site::drivers::pseudo_terminal().expect("openpty")
}

pub fn recording_in(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

pub fn topic_counts(buf: &[u8]) -> std::collections::BTreeMap<String, u64> {
    let mut counts = std::collections::BTreeMap::new();
    for m in gateway_core::record::scan(buf).messages {
        *counts.entry(m.topic).or_insert(0) += 1;
    }
    counts
}

/// `python3` with the PyPI `mcap` reader importable: the installed one, or one installed once
/// into this build's target folder (no system-wide install; `.ci/run` does the same).
pub fn python_mcap() -> Command {
    python_with(
        "import mcap.reader, zstandard, mcap_protobuf.decoder, foxglove_schemas_protobuf",
        &[
            "mcap==1.6.0",
            "zstandard",
            "lz4",
            "mcap-protobuf-support==0.6.0",
            "foxglove-schemas-protobuf==0.4.0",
            "protobuf==7.37.1",
        ],
    )
}

/// `python3` with PyPI's `pyigtl` (and the `crcmod` and `numpy` it brings) importable, as
/// [`python_mcap`]: the OpenIGTLink client the tests check the site's server with.
pub fn python_igtl() -> Command {
    python_with("import pyigtl, crcmod, numpy", &["pyigtl==0.3.4"])
}

/// `python3` where `probe` (an import statement) runs: with this build's target folder on its
/// path, `packages` installed there first if needed.
fn python_with(probe: &str, packages: &[&str]) -> Command {
    let deps = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pydeps");
    let runs = |with_path: bool| {
        let mut c = Command::new("python3");
        if with_path {
            c.env("PYTHONPATH", &deps);
        }
        c.args(["-c", probe])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !runs(true) {
        let status = Command::new("python3")
            .args(["-m", "pip", "install", "--quiet", "--target"])
            .arg(&deps)
            .args(packages)
            .status()
            .expect("python3 is needed for the independent Python peers of these tests");
        assert!(status.success(), "pip install {packages:?} failed");
        assert!(
            runs(true),
            "{probe}: not importable after installing {packages:?}"
        );
    }
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", &deps);
    c
}

pub fn python_read(path: &Path) -> Value {
    let out = python_mcap()
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/e2e/read_mcap.py"
        ))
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

/// Read a recording with Foxglove's own MCAP library and protobufjs (`foxglove_reader/`, Node.js):
/// the packages pinned by its `package-lock.json` are installed with `npm ci` into this build's
/// target folder the first time.
pub fn foxglove_read(path: &Path) -> Value {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/e2e/foxglove_reader");
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("foxglove-reader");
    std::fs::create_dir_all(&dir).unwrap();
    let mut fresh = false;
    for f in ["package.json", "package-lock.json", "read_mcap.mjs"] {
        let want = std::fs::read(src.join(f)).unwrap();
        if std::fs::read(dir.join(f)).ok().as_ref() != Some(&want) {
            std::fs::write(dir.join(f), want).unwrap();
            fresh = true;
        }
    }
    let node = |args: &[&str]| {
        Command::new(args[0])
            .args(&args[1..])
            .current_dir(&dir)
            .output()
    };
    let missing = "Node.js and npm are needed for the Foxglove reader of the recording tests: apt-get install nodejs npm";
    if fresh || !dir.join("node_modules/@mcap/core").exists() {
        let out = node(&["npm", "ci", "--no-audit", "--no-fund", "--silent"]).expect(missing);
        assert!(
            out.status.success(),
            "npm ci failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let out = node(&["node", "read_mcap.mjs", path.to_str().unwrap()]).expect(missing);
    assert!(
        out.status.success(),
        "Foxglove's reader could not read {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

pub fn record_tool(args: &[&str], file: &Path) -> (i32, Value) {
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

pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn http_get(port: u16, path: &str) -> (String, Vec<u8>) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost:{port}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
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

pub fn abs_sum(v: &Value) -> f64 {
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

pub fn find_key<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    match v {
        Value::Object(m) => m
            .get(key)
            .or_else(|| m.values().find_map(|x| find_key(x, key))),
        Value::Array(a) => a.iter().find_map(|x| find_key(x, key)),
        _ => None,
    }
}

/// One test's world: the serial lock, a fresh folder with its PKI, a free port pair.
/// Issue one more certificate of `role` from the test's CA and write it as `name` in `pki`
/// (one certificate per person or console).
pub fn issue_as(pki: &Path, role: certs::Role, name: &str) -> certs::pki::Identity {
    let id = certs::Pki::load(pki).unwrap().issue(role, 5, &[]).unwrap();
    certs::pki::write_identity(pki, name, &id).unwrap();
    id
}

pub fn setup(name: &str) -> (std::sync::MutexGuard<'static, ()>, TempDir, PathBuf, u16) {
    let serial = serial();
    let dir = TempDir::new(name);
    let pki = pki(&dir.0);
    (serial, dir, pki, free_port())
}

/// Ask a gateway process to stop as Ctrl-C does (it writes its report and closes its
/// recording).
pub fn interrupt(child: &Child) {
    // SAFETY: sending a signal to our own child's pid.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
}

/// Wait for a gateway process, whatever its exit.
pub fn wait_any(child: Child) -> std::process::Output {
    child.wait_with_output().unwrap()
}

/// Wait for a gateway process and require that it exited 0 (its stderr in the failure).
pub fn wait_ok(child: Child) -> std::process::Output {
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

impl Site {
    /// A site on `port` with `extra` configuration in `dir`, reporting to `dir/site.json`.
    pub fn in_dir(dir: &TempDir, port: u16, extra: &str, duration_s: f64) -> Site {
        Site::start(
            &site_config(&dir.0, port, extra),
            &dir.0.join("site.json"),
            duration_s,
        )
    }
}

/// A remote as `identity` with the script that releases for `release_s` then drives, reporting
/// to `dir/report`.
pub fn remote_in(
    dir: &TempDir,
    pki: &Path,
    port: u16,
    identity: &str,
    release_s: f64,
    duration_s: f64,
    report: &str,
) -> Child {
    let script = script(&dir.0, release_s);
    remote(
        port,
        pki,
        identity,
        &script,
        duration_s,
        &dir.0.join(report),
        &[],
    )
}

/// A zenoh client of `endpoint` with the certificate `files` (a console's configuration).
pub fn zenoh_client(files: &certs::pki::TlsFiles, endpoint: &str) -> zenoh::Session {
    use zenoh::Wait;
    let zc = gateway_link::zenoh_config::remote(files, &[endpoint.to_string()], 3000, 500);
    zenoh::open(zenoh::Config::from_json5(&zc.to_string()).unwrap())
        .wait()
        .unwrap()
}

/// A zenoh peer with the certificate `files` listening on loopback `port` and dialling
/// nobody: a party a router dials (a rogue site or router in the tests).
pub fn zenoh_listening_peer(files: &certs::pki::TlsFiles, port: u16) -> zenoh::Session {
    use zenoh::Wait;
    let mut zc = gateway_link::zenoh_config::remote(files, &[], 3000, 500);
    zc["mode"] = serde_json::json!("peer");
    zc["listen"] = serde_json::json!({ "endpoints": [format!("quic/127.0.0.1:{port}")] });
    zc["connect"] = serde_json::json!({ "endpoints": [] });
    zenoh::open(zenoh::Config::from_json5(&zc.to_string()).unwrap())
        .wait()
        .unwrap()
}

/// A stock zenohd on a free port that dials the development site on `site_port`, once the site
/// answers through it (an observer's query, within 20 s).
pub fn router_to_dev_site(
    pki: &Path,
    dir: &TempDir,
    site_port: u16,
) -> netem_tests::router::Router {
    let router = netem_tests::router::Router::start(
        pki,
        &dir.0,
        "router",
        free_port(),
        &[format!("quic/127.0.0.1:{site_port}")],
    )
    .unwrap_or_else(|e| panic!("{e:#}"));
    router
        .wait_for_sites(
            &certs::pki::TlsFiles::in_dir(pki, "observer"),
            &["localhost"],
            Duration::from_secs(20),
        )
        .unwrap_or_else(|e| panic!("{e:#}"));
    router
}

/// A compromised router in the path (issue #18): a peer holding a router certificate of the
/// CA, listening, which a stock zenohd dials as it would another router and relays everything
/// under `tsg/**` to; the zenohd also dials the site started here with `extra` configuration
/// for `duration_s`. Returns the rogue's session, the site and the zenohd.
pub fn site_behind_a_router_with_a_rogue(
    dir: &TempDir,
    pki: &Path,
    port: u16,
    extra: &str,
    duration_s: f64,
) -> (zenoh::Session, Site, netem_tests::router::Router) {
    issue_as(pki, certs::Role::Router, "rogue-router");
    let rogue_port = free_port();
    // It listens (a router's certificate is a server's too), as a peer.
    let rogue = zenoh_listening_peer(
        &certs::pki::TlsFiles::in_dir(pki, "rogue-router"),
        rogue_port,
    );
    let site = Site::in_dir(dir, port, extra, duration_s);
    let router = netem_tests::router::Router::start(
        pki,
        &dir.0,
        "router",
        free_port(),
        &[
            format!("quic/127.0.0.1:{port}"),
            format!("quic/127.0.0.1:{rogue_port}"),
        ],
    )
    .unwrap_or_else(|e| panic!("{e:#}"));
    (rogue, site, router)
}
