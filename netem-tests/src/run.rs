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

pub(crate) use crate::ports::free_port;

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

/// A run that broke: a gateway failed to start, exited early or overran. Not a result: the
/// harness says "run broke" with the reason and fails (issue #17), and nothing is judged.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Broken(pub String);

/// How the remote ended by itself (not killed by the harness), after `ran` of a `duration_s`
/// run: `Ok(None)` it finished, `Ok(Some(()))` it never had a session with the site (exit 3:
/// the link was too bad to hand-shake over, a result the judge sees as no motion), `Err` the
/// run broke (bad arguments, a crash, a failure after the session was up, an early end).
pub fn judge_remote_exit(
    status: std::process::ExitStatus,
    ran: Duration,
    duration_s: f64,
) -> Result<Option<()>, String> {
    let ran_s = ran.as_secs_f64();
    match status.code() {
        Some(0) if ran_s + 0.5 >= duration_s => Ok(None),
        Some(0) => Err(format!(
            "the remote finished after {ran_s:.1} s of its {duration_s} s"
        )),
        Some(c) if c == i32::from(gateway_remote::cli::EXIT_NO_SESSION) => Ok(Some(())),
        Some(2) => Err("the remote refused its arguments (exit 2)".into()),
        _ => Err(format!(
            "the remote exited with {status} after {ran_s:.1} s of its {duration_s} s"
        )),
    }
}

/// The last line a process wrote to its log.
fn last_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("(nothing in its log)")
        .to_string()
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: sending a signal to our own child's pid.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// A scenario's site (the harness binary as `site`, armed, recording into `dir/site-rec`) and
/// the impairment relay in front of it, started; the PKI in `dir/pki`.
pub struct Rig {
    /// The site process.
    pub site: Child,
    /// The impairment between the remote and the site.
    pub relay: Relay,
    /// The certificates.
    pub pki: PathBuf,
    /// When the site was spawned.
    pub site_started: Instant,
    /// Which backend impairs.
    pub backend: Backend,
    /// The topology's stock zenoh routers, 0 the site's (killed when dropped).
    pub routers: Vec<crate::router::Router>,
    /// Where the console dials zenoh, in order: the relay or the hub router, then (in the
    /// redundant shape) the backup router.
    pub console_endpoints: Vec<String>,
}

impl Rig {
    /// Start the site for `site_duration_s` and the relay with the scenario's link.
    pub fn start(
        scenario: &Scenario,
        exe: &Path,
        dir: &Path,
        site_duration_s: f64,
    ) -> anyhow::Result<Rig> {
        let plan = scenario.plan().map_err(|e| anyhow::anyhow!(e))?;
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir)?;
        let pki = dir.join("pki");
        certs::Pki::create_dir(&pki, 2)?;
        let site_port = free_port()?;
        let video_port = free_port()?;
        // The routers next to the site (issue #18): the first, and in the redundant shape the
        // backup. They dial the site, or with `site_dials` the site dials them.
        let topology = scenario.topology;
        let site_router_ports = match (topology.routers, topology.redundant) {
            (0, _) => vec![],
            (_, true) => vec![free_port()?, free_port()?],
            _ => vec![free_port()?],
        };
        let dialled_by_site: &[u16] = if topology.site_dials {
            &site_router_ports
        } else {
            &[]
        };
        let config = dir.join("site.toml");
        std::fs::write(
            &config,
            scenario.site_config_dialling(site_port, dialled_by_site, video_port),
        )?;
        // Routers offer QUIC datagrams only where the scenario's gateways do.
        let router_options = crate::router::RouterOptions {
            datagrams: scenario.datagrams,
            ..Default::default()
        };
        let start_router = |pki: &Path, dir: &Path, name: &str, port: u16, connect: &[String]| {
            crate::router::Router::start_with(pki, dir, name, port, connect, &router_options)
        };
        let dial_site = if topology.site_dials {
            vec![]
        } else {
            vec![format!("quic/127.0.0.1:{site_port}")]
        };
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
        let site_started = Instant::now();
        let site = site_command(&mut Command::new(exe), &config, dir, site_duration_s)?
            .spawn()
            .context("spawning the site")?;
        std::thread::sleep(Duration::from_millis(700));
        // The topology (issue #18): the site's router dials the site (or the site it), the
        // relay carries the link in front of it, and a hub router, if any, dials the relay.
        let mut routers = Vec::new();
        let mut zenoh_target = site_port;
        if let Some(&port) = site_router_ports.first() {
            routers.push(start_router(&pki, dir, "router-site", port, &dial_site)?);
            zenoh_target = port;
        }
        let relay = Relay::start(
            format!("127.0.0.1:{zenoh_target}").parse()?,
            format!("127.0.0.1:{video_port}").parse()?,
            plan.up,
            plan.down,
            scenario.seed,
            plan.changes,
        )?;
        let mut console_endpoints = vec![format!("quic/{}", relay.addr)];
        if topology.redundant {
            // A second router beside the first, dialling the site too (or dialled by it); the
            // console knows it after the impaired one.
            let backup =
                start_router(&pki, dir, "router-backup", site_router_ports[1], &dial_site)?;
            console_endpoints.push(backup.endpoint.clone());
            routers.push(backup);
        } else if topology.routers >= 2 {
            let hub = start_router(&pki, dir, "router-hub", free_port()?, &console_endpoints)?;
            console_endpoints = vec![hub.endpoint.clone()];
            routers.push(hub);
        }
        if !routers.is_empty() {
            // The routers dial with zenoh's retry (at once, then after 1 s).
            std::thread::sleep(Duration::from_millis(1000));
        }
        Ok(Rig {
            site,
            relay,
            pki,
            site_started,
            backend,
            routers,
            console_endpoints,
        })
    }
}

/// Run `scenario`, spawning `exe site …` and `exe remote …` (the harness binary itself), with
/// work files in `dir`.
pub fn run(scenario: &Scenario, exe: &Path, dir: &Path) -> anyhow::Result<RunOutput> {
    let tail = 3.0;
    let Rig {
        mut site,
        relay,
        pki,
        site_started,
        backend,
        mut routers,
        console_endpoints,
    } = Rig::start(scenario, exe, dir, scenario.duration_s + tail)?;
    let script = dir.join("script.toml");
    std::fs::write(&script, &scenario.operator.script)?;
    let t0 = Instant::now();
    let t0_unix_ns = wall_ns();
    let mut remote_cmd = Command::new(exe);
    remote_cmd.args(["remote", "--quiet", "--no-viewer"]);
    if scenario.datagrams {
        remote_cmd.arg("--datagrams");
    }
    for e in &console_endpoints {
        remote_cmd.args(["--connect", e]);
    }
    remote_cmd
        .arg("--video-connect")
        .arg(relay.video_addr.to_string())
        // The site by its certificate's name, whichever hop the console dials.
        .args(["--site-name", "localhost"])
        .arg("--pki-dir")
        .arg(&pki)
        .arg("--script")
        .arg(&script)
        .args(["--rate-hz", &scenario.operator.rate_hz.to_string()])
        .args(
            scenario
                .operator
                .lease_ms
                .map(|l| ["--lease-ms".to_string(), l.to_string()])
                .into_iter()
                .flatten(),
        )
        .args(["--duration-s", &scenario.duration_s.to_string()])
        // 10 s lets a handshake finish at 600 ms RTT under loss (`satellite`); with a backup
        // router, each endpoint's attempt is bounded by it too (`open_timeout`), so the console
        // gives up on the dead router after 3 s instead of 10.
        .args([
            "--connect-timeout-ms",
            if scenario.topology.redundant {
                "3000"
            } else {
                "10000"
            },
        ])
        .arg("--report")
        .arg(dir.join("remote.json"))
        .arg("--record-dir")
        .arg(dir.join("remote-rec"));
    for f in &scenario.faults {
        match f {
            Fault::ClockStep { at_s, step_s } => {
                remote_cmd
                    .args(["--clock-step-at-s", &at_s.to_string()])
                    .args(["--clock-step-s", &step_s.to_string()]);
            }
            Fault::ClockDrift { ppm } => {
                remote_cmd.args(["--clock-drift-ppm", &ppm.to_string()]);
            }
            Fault::KillRemote { .. } | Fault::PauseSite { .. } | Fault::KillRouter { .. } => {}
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
    let mut remote_status = None;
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
                Fault::ClockDrift { ppm } => {
                    faults.push((wall_ns(), format!("remote clock drifting by {ppm} ppm")));
                }
                Fault::KillRouter { router, .. } => {
                    if let Some(r) = routers.get_mut(router) {
                        r.kill();
                    }
                    faults.push((wall_ns(), format!("router {router} killed (SIGKILL)")));
                }
            }
        }
        // A site that ends before its time broke the run; nothing it recorded is judged.
        let site_early = site_started.elapsed().as_secs_f64() < scenario.duration_s + tail - 0.5;
        if let Some(status) = site
            .try_wait()
            .ok()
            .flatten()
            .filter(|s| site_early || !s.success())
        {
            let _ = remote.kill();
            let _ = remote.wait();
            relay.finish();
            return Err(Broken(format!(
                "the site exited with {status} after {:.1} s of its {:.1} s: {}",
                site_started.elapsed().as_secs_f64(),
                scenario.duration_s + tail,
                last_line(&dir.join("site.log"))
            ))
            .into());
        }
        // A remote that ends by itself ends the loop at once, faults still pending or not.
        if !remote_killed {
            if let Ok(Some(status)) = remote.try_wait() {
                remote_status = Some((status, t0.elapsed()));
                break;
            }
        }
        if resume_at.is_some_and(|r| Instant::now() >= r) {
            signal(&site, libc::SIGCONT);
            faults.push((wall_ns(), "site resumed (SIGCONT)".to_string()));
            resume_at = None;
        }
        if remote_killed && resume_at.is_none() && pending.is_empty() {
            break;
        }
        if Instant::now() > deadline {
            let _ = remote.kill();
            let _ = site.kill();
            let _ = site.wait();
            relay.finish();
            return Err(Broken(format!(
                "the remote was still running 15 s after its {} s: {}",
                scenario.duration_s,
                last_line(&dir.join("remote.log"))
            ))
            .into());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if resume_at.is_some() {
        signal(&site, libc::SIGCONT);
    }
    let _ = remote.wait();
    let remote_error = match remote_status {
        None => None,
        Some((status, ran)) => match judge_remote_exit(status, ran, scenario.duration_s) {
            Ok(no_session) => no_session.map(|()| last_line(&dir.join("remote.log"))),
            Err(why) => {
                let _ = site.kill();
                let _ = site.wait();
                relay.finish();
                return Err(
                    Broken(format!("{why}: {}", last_line(&dir.join("remote.log")))).into(),
                );
            }
        },
    };
    let status = site.wait()?;
    let relay_stats = relay.finish();
    let site_ran = site_started.elapsed().as_secs_f64();
    if !status.success() || site_ran < scenario.duration_s + tail - 0.5 {
        return Err(Broken(format!(
            "the site exited with {status} after {site_ran:.1} s of its {:.1} s: {}",
            scenario.duration_s + tail,
            last_line(&dir.join("site.log"))
        ))
        .into());
    }
    let site_report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("site.json"))?)?;
    let remote_report: Option<serde_json::Value> = std::fs::read_to_string(dir.join("remote.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if remote_report.is_none() && remote_error.is_none() && !remote_killed {
        return Err(Broken(format!(
            "the remote finished without writing its report: {}",
            last_line(&dir.join("remote.log"))
        ))
        .into());
    }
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

/// `site --arm --quiet` with `config`, its report (`site.json`) and log (`site.log`) in `dir`,
/// for `seconds`, its terminal on a pipe (the harness's staff) and its stdout discarded:
/// appended to `c` (the gateway binary, or `ip netns exec NS` and it).
pub fn site_command<'c>(
    c: &'c mut Command,
    config: &Path,
    dir: &Path,
    seconds: f64,
) -> anyhow::Result<&'c mut Command> {
    Ok(c.args(["site", "--arm", "--quiet", "--config"])
        .arg(config)
        .arg("--report")
        .arg(dir.join("site.json"))
        .args(["--duration-s", &seconds.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("site.log"))?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;

    fn exited(code: i32) -> std::process::ExitStatus {
        std::process::ExitStatus::from_raw(code << 8)
    }

    #[test]
    fn a_remote_that_ends_by_itself_is_a_result_only_when_it_finished_or_had_no_session() {
        let full = Duration::from_secs_f64(10.2);
        assert_eq!(judge_remote_exit(exited(0), full, 10.0), Ok(None));
        assert_eq!(
            judge_remote_exit(exited(3), Duration::from_secs(10), 10.0),
            Ok(Some(()))
        );
        // Early, refused its arguments, failed, crashed, killed by a signal: broken runs.
        let early = judge_remote_exit(exited(0), Duration::from_secs(2), 10.0).unwrap_err();
        assert!(early.contains("after 2.0 s of its 10 s"), "{early}");
        let args = judge_remote_exit(exited(2), Duration::from_millis(30), 10.0).unwrap_err();
        assert!(args.contains("refused its arguments"), "{args}");
        for status in [
            exited(1),
            exited(101),
            std::process::ExitStatus::from_raw(9),
        ] {
            assert!(judge_remote_exit(status, full, 10.0).is_err(), "{status}");
        }
    }
}
