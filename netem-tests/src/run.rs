//! One scenario run: real `site` and `remote` processes, the impairment between them, the
//! process faults on schedule; then the recordings and reports for the judge.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;

use crate::relay::{self, Relay, RelayStats};
use crate::scenario::{Fault, Scenario};

/// Which impairment backend ran.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Backend {
    /// `userspace-udp-relay` (or `kernel-netem` where implemented and available).
    pub name: String,
    /// Why this one.
    pub note: String,
}

/// Everything a run produced.
pub struct RunOutput {
    /// The backend.
    pub backend: Backend,
    /// The site's `--report`.
    pub site_report: serde_json::Value,
    /// The remote's `--report` (None if it was killed).
    pub remote_report: Option<serde_json::Value>,
    /// The site's recording.
    pub site_recording: Vec<u8>,
    /// The remote's recording.
    pub remote_recording: Vec<u8>,
    /// Relay counters and change log.
    pub relay: RelayStats,
    /// Wall-clock ns at the relay's start (scenario time zero).
    pub t0_unix_ns: u64,
    /// Faults as applied: (wall ns, label).
    pub faults: Vec<(u64, String)>,
    /// Why the remote ended without a report, if it did (not killed by the harness).
    pub remote_error: Option<String>,
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::UdpSocket::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

fn only_mcap(dir: &Path) -> anyhow::Result<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| dir.display().to_string())?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    files
        .pop()
        .with_context(|| format!("no recording in {}", dir.display()))
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: sending a signal to our own child's pid.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// Run `scenario`, spawning `exe site …` and `exe remote …` (the harness binary itself), with
/// work files in `dir`.
pub fn run(scenario: &Scenario, exe: &Path, dir: &Path) -> anyhow::Result<RunOutput> {
    let plan = scenario.plan().map_err(|e| anyhow::anyhow!(e))?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir)?;
    let pki = dir.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    let site_port = free_port()?;
    let video_port = free_port()?;
    let config = dir.join("site.toml");
    std::fs::write(
        &config,
        format!(
            "[network]\nlisten = [\"quic/127.0.0.1:{site_port}\"]\npki_dir = \"pki\"\n[panel]\nlisten = \"127.0.0.1:0\"\n[record]\ndir = \"site-rec\"\nfsync = false\n[fluoro]\nvideo_listen = \"127.0.0.1:{video_port}\"\n{}\n",
            scenario.site_config
        ),
    )?;
    let script = dir.join("script.toml");
    std::fs::write(&script, &scenario.operator.script)?;
    let backend = match relay::kernel_netem_available() {
        Ok(()) => Backend {
            name: "userspace-udp-relay".into(),
            note: "kernel netem is available here, but the kernel backend is not implemented yet; \
                   the userspace relay ran"
                .into(),
        },
        Err(why) => Backend {
            name: "userspace-udp-relay".into(),
            note: format!("kernel netem unavailable ({why}); the userspace relay ran"),
        },
    };

    let tail = 3.0;
    let mut site = Command::new(exe)
        .args(["site", "--arm", "--quiet", "--config"])
        .arg(&config)
        .arg("--report")
        .arg(dir.join("site.json"))
        .args(["--duration-s", &(scenario.duration_s + tail).to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("site.log"))?)
        .spawn()
        .context("spawning the site")?;
    std::thread::sleep(Duration::from_millis(700));
    let relay = Relay::start(
        format!("127.0.0.1:{site_port}").parse()?,
        format!("127.0.0.1:{video_port}").parse()?,
        plan.up,
        plan.down,
        scenario.seed,
        plan.changes,
    )?;
    let t0 = Instant::now();
    let t0_unix_ns = wall_ns();
    let mut remote_cmd = Command::new(exe);
    remote_cmd
        .args(["remote", "--quiet", "--no-viewer", "--connect"])
        .arg(format!("quic/{}", relay.addr))
        .arg("--video-connect")
        .arg(relay.video_addr.to_string())
        .arg("--pki-dir")
        .arg(&pki)
        .arg("--script")
        .arg(&script)
        .args(["--rate-hz", &scenario.operator.rate_hz.to_string()])
        .args(["--duration-s", &scenario.duration_s.to_string()])
        .args(["--connect-timeout-ms", "10000"])
        .arg("--report")
        .arg(dir.join("remote.json"))
        .arg("--record-dir")
        .arg(dir.join("remote-rec"));
    for f in &scenario.faults {
        if let Fault::ClockStep { at_s, step_s } = f {
            remote_cmd
                .args(["--clock-step-at-s", &at_s.to_string()])
                .args(["--clock-step-s", &step_s.to_string()]);
        }
    }
    let mut remote = remote_cmd
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("remote.log"))?)
        .spawn()
        .context("spawning the remote")?;

    // Process faults on schedule (relay time), until the remote is done.
    let mut pending: Vec<(f64, Fault)> = scenario
        .faults
        .iter()
        .map(|f| (f.at_s(), f.clone()))
        .collect();
    pending.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut faults = Vec::new();
    let mut resume_at: Option<Instant> = None;
    let mut remote_killed = false;
    let deadline = t0 + Duration::from_secs_f64(scenario.duration_s + 15.0);
    loop {
        let t = t0.elapsed().as_secs_f64();
        while pending.first().is_some_and(|(at, _)| *at <= t) {
            let (_, f) = pending.remove(0);
            match f {
                Fault::KillRemote { .. } => {
                    let _ = remote.kill();
                    remote_killed = true;
                    faults.push((wall_ns(), "remote killed (SIGKILL)".to_string()));
                }
                Fault::PauseSite { for_s, .. } => {
                    signal(&site, libc::SIGSTOP);
                    faults.push((wall_ns(), "site paused (SIGSTOP)".to_string()));
                    resume_at = Some(Instant::now() + Duration::from_secs_f64(for_s));
                }
                Fault::ClockStep { step_s, .. } => {
                    faults.push((wall_ns(), format!("remote clock stepped by {step_s} s")));
                }
            }
        }
        if resume_at.is_some_and(|r| Instant::now() >= r) {
            signal(&site, libc::SIGCONT);
            faults.push((wall_ns(), "site resumed (SIGCONT)".to_string()));
            resume_at = None;
        }
        if resume_at.is_none() && pending.is_empty() {
            if let Ok(Some(_)) = remote.try_wait() {
                break;
            }
        }
        if Instant::now() > deadline {
            let _ = remote.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = remote.wait();
    let status = site.wait()?;
    let relay_stats = relay.finish();
    if !status.success() {
        anyhow::bail!(
            "the site exited with {status}; see {}",
            dir.join("site.log").display()
        );
    }
    let site_report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("site.json"))?)?;
    let remote_report = std::fs::read_to_string(dir.join("remote.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    // A remote that could not connect (a link too bad for a handshake) is a result, not a
    // harness error: the judge sees no motion and the expectations decide.
    let remote_error = if remote_report.is_none() && !remote_killed {
        Some(
            std::fs::read_to_string(dir.join("remote.log"))
                .unwrap_or_default()
                .lines()
                .last()
                .unwrap_or("no report")
                .to_string(),
        )
    } else {
        None
    };
    let site_recording = std::fs::read(only_mcap(&dir.join("site-rec"))?)?;
    let remote_recording = match only_mcap(&dir.join("remote-rec")) {
        Ok(p) => std::fs::read(p)?,
        Err(_) => Vec::new(),
    };
    Ok(RunOutput {
        backend,
        site_report,
        remote_report,
        site_recording,
        remote_recording,
        relay: relay_stats,
        t0_unix_ns,
        faults,
        remote_error,
    })
}
