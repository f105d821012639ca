//! `gateway-remote preflight` through a scenario's link (issue #17): the site and the relay as a
//! run starts them, the pre-flight check as its own process (the harness binary as
//! `remote-preflight`), its verdict read from its JSON and its exit code.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::run::Rig;
use crate::scenario::Scenario;

/// What a pre-flight process said.
#[derive(Debug, Clone)]
pub struct PreflightRun {
    /// Its exit code (None: killed by a signal).
    pub code: Option<i32>,
    /// Its `--json` output (`{"verdict": …, "measured": …}`), Null if it printed none.
    pub output: serde_json::Value,
    /// What it wrote on stderr.
    pub stderr: String,
}

impl PreflightRun {
    /// The verdict's word: GO, DEGRADED or NO-GO ("" if none).
    pub fn verdict(&self) -> &str {
        self.output["verdict"]["verdict"].as_str().unwrap_or("")
    }
}

fn preflight(
    exe: &Path,
    pki: &Path,
    connect: &str,
    video: &str,
    seconds: f64,
    timeout_ms: u64,
) -> anyhow::Result<PreflightRun> {
    let mut child = Command::new(exe)
        .args(["remote-preflight", "--json", "--connect", connect])
        .args(["--video-connect", video])
        .args(["--site-name", "localhost"])
        .arg("--pki-dir")
        .arg(pki)
        .args(["--seconds", &seconds.to_string()])
        .args(["--connect-timeout-ms", &timeout_ms.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("spawning the pre-flight check")?;
    // Its session, its first frames (at most 5 s) and its window, with room to spare.
    let deadline = Instant::now()
        + Duration::from_millis(timeout_ms)
        + Duration::from_secs_f64(seconds + 15.0);
    while child.try_wait()?.is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    Ok(PreflightRun {
        code: out.status.code(),
        output: serde_json::from_str(&stdout).unwrap_or(serde_json::Value::Null),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    })
}

/// The pre-flight check through `scenario`'s link to a running site, measuring `seconds`.
pub fn run(
    scenario: &Scenario,
    exe: &Path,
    dir: &Path,
    seconds: f64,
) -> anyhow::Result<PreflightRun> {
    let mut rig = Rig::start(scenario, exe, dir, seconds + 40.0)?;
    let result = preflight(
        exe,
        &rig.pki,
        &rig.console_endpoints[0],
        &rig.relay.video_addr.to_string(),
        seconds,
        10_000,
    );
    let _ = rig.site.kill();
    let _ = rig.site.wait();
    rig.relay.finish();
    result
}

/// The pre-flight check against a site that is not there (a port nothing listens on).
pub fn site_down(exe: &Path, dir: &Path) -> anyhow::Result<PreflightRun> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir)?;
    let pki = dir.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    let port = std::net::UdpSocket::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    preflight(
        exe,
        &pki,
        &format!("quic/127.0.0.1:{port}"),
        &format!("127.0.0.1:{}", port.wrapping_add(1)),
        2.0,
        2000,
    )
}
