//! What the site's uplink carries as observers join (issue #18): the site in a network
//! namespace of its own behind a veth pair, so that every byte it sends crosses one interface
//! whose counters the kernel keeps; 1, 4, 16 and 32 observer consoles (real `remote`
//! processes) either dialling the site directly or through one stock zenoh router outside the
//! namespace. Without `--video`, the zenoh plane only (state, roster, scene, probes; the site
//! runs without fluoroscopy). With it, the site relays both planes and the observers take them
//! as they would on each shape: direct, each on its own video link (`--video link`, one copy
//! per console); through the router, the frames the site signs and publishes once
//! (`--video zenoh`), which the router copies to each.
//!
//! Needs root (it creates the namespace and the veth pair, and removes them after).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::router::Router;

/// One measurement.
#[derive(Debug, Clone, Serialize)]
pub struct FanoutPoint {
    /// Observer consoles connected.
    pub observers: usize,
    /// Through a router (else each dials the site).
    pub router: bool,
    /// Bytes per second the site sent (its veth's counter), over the window.
    pub site_uplink_bytes_per_s: f64,
    /// The site process's CPU over the window, % of one core.
    pub site_cpu_percent: f64,
    /// Observer sessions the site established: all of them (else the point is an error).
    pub observer_sessions: usize,
    /// Fluoroscopy on (both planes; observers on the video link direct, through the router on
    /// zenoh).
    pub video: bool,
    /// Frames the site's relay sent per second and plane, over its run (0 without video).
    pub site_frames_per_s: f64,
    /// Live frames each observer showed per second and plane, over its run: the mean and the
    /// lowest.
    pub observer_frames_per_s: [f64; 2],
    /// Capture → shown at the observers, ms: the mean of their medians and the worst p99.
    pub observer_age_ms: [f64; 2],
    /// How much later than the quickest observer the first and the last observer to join got
    /// each site state (None with one observer).
    pub state_lag: Option<StateLag>,
}

/// How much later than the quickest of the observers each got the same site state, ms, over
/// the states every observer got (their reports' `state_arrivals`, wall-clock times on this
/// one machine): the site's fan-out to the 32nd observer against the first (issue #18).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StateLag {
    /// States every observer got.
    pub states: usize,
    /// The first observer to join: p50, p99.
    pub first_ms: [f64; 2],
    /// The last observer to join: p50, p99.
    pub last_ms: [f64; 2],
    /// Across every observer and state: p50, p99, max.
    pub all_ms: [f64; 3],
}

/// [`StateLag`] from each observer's `[seq, unix ns]` arrivals, in the order they joined; None
/// with fewer than two observers or no state that all of them got.
pub fn state_lag(arrivals: &[Vec<[u64; 2]>]) -> Option<StateLag> {
    use gateway_link::stats::Distribution;
    use std::collections::BTreeMap;
    if arrivals.len() < 2 {
        return None;
    }
    let mut by_seq: BTreeMap<u64, Vec<Option<u64>>> = BTreeMap::new();
    for (i, list) in arrivals.iter().enumerate() {
        for &[seq, at] in list {
            by_seq
                .entry(seq)
                .or_insert_with(|| vec![None; arrivals.len()])[i] = Some(at);
        }
    }
    let (mut first, mut last, mut all) = (
        Distribution::millis(),
        Distribution::millis(),
        Distribution::millis(),
    );
    let mut states = 0;
    for times in by_seq.values() {
        let Some(times) = times.iter().copied().collect::<Option<Vec<u64>>>() else {
            continue;
        };
        let quickest = times.iter().copied().min().unwrap_or(0);
        let lag = |t: u64| t.saturating_sub(quickest) as f64 * 1e-6;
        first.record_ms(lag(times[0]));
        last.record_ms(lag(times[times.len() - 1]));
        for &t in &times {
            all.record_ms(lag(t));
        }
        states += 1;
    }
    if states == 0 {
        return None;
    }
    let two = |d: &Distribution| {
        let [p50, p99, _] = d.p50_p99_max();
        [p50, p99]
    };
    Some(StateLag {
        states,
        first_ms: two(&first),
        last_ms: two(&last),
        all_ms: all.p50_p99_max(),
    })
}

/// The namespace and the veth pair, removed when dropped.
struct Netns {
    name: String,
    host_if: String,
}

impl Netns {
    fn create(tag: u32) -> anyhow::Result<Netns> {
        let name = format!("tsg-fanout-{tag}");
        let host_if = format!("tsgf{}h", tag % 10_000);
        let site_if = format!("tsgf{}s", tag % 10_000);
        let ns = Netns {
            name: name.clone(),
            host_if: host_if.clone(),
        };
        let run = |args: &[&str]| -> anyhow::Result<()> {
            let out = Command::new("ip")
                .args(args)
                .output()
                .context("running ip")?;
            anyhow::ensure!(
                out.status.success(),
                "ip {}: {} (the fan-out benchmark needs root: it creates a network namespace)",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr).trim()
            );
            Ok(())
        };
        run(&["netns", "add", &name])?;
        run(&[
            "link", "add", &host_if, "type", "veth", "peer", "name", &site_if,
        ])?;
        run(&["link", "set", &site_if, "netns", &name])?;
        run(&["addr", "add", &format!("{HOST_IP}/24"), "dev", &host_if])?;
        run(&["link", "set", &host_if, "up"])?;
        run(&[
            "netns",
            "exec",
            &name,
            "ip",
            "addr",
            "add",
            &format!("{SITE_IP}/24"),
            "dev",
            &site_if,
        ])?;
        run(&["netns", "exec", &name, "ip", "link", "set", &site_if, "up"])?;
        run(&["netns", "exec", &name, "ip", "link", "set", "lo", "up"])?;
        Ok(ns)
    }

    /// Bytes the site has sent: what the host's end of the pair received.
    fn site_sent(&self) -> anyhow::Result<u64> {
        let p = format!("/sys/class/net/{}/statistics/rx_bytes", self.host_if);
        Ok(std::fs::read_to_string(&p)
            .with_context(|| p.clone())?
            .trim()
            .parse()?)
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["link", "del", &self.host_if])
            .status();
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .status();
    }
}

const HOST_IP: &str = "10.77.0.1";
const SITE_IP: &str = "10.77.0.2";
const SITE_PORT: u16 = 7447;

/// CPU seconds a process has used (utime + stime).
fn cpu_s(pid: u32) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // Fields after the command name in parentheses; utime and stime are the 14th and 15th.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 =
        f.get(11).unwrap_or(&"0").parse::<f64>()? + f.get(12).unwrap_or(&"0").parse::<f64>()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Ok(ticks / hz)
}

/// The site's PID inside `ip netns exec`: `ip` execs the command, so it is the child's.
fn site(
    exe: &Path,
    ns: &Netns,
    dir: &Path,
    pki: &Path,
    seconds: f64,
    video: bool,
) -> anyhow::Result<Child> {
    let config = dir.join("site.toml");
    // With video: 512² planes at the default 15 pulses/s (the default 1024² would have the
    // observers' decoders, on the same two cores, starve the site's renderer).
    let fluoro = if video {
        format!("enabled = true\npixels = {VIDEO_PIXELS}")
    } else {
        "enabled = false".into()
    };
    std::fs::write(
        &config,
        format!(
            "[network]\nlisten = [\"quic/{SITE_IP}:{SITE_PORT}\"]\npki_dir = \"{}\"\n[panel]\nenabled = false\n[fluoro]\n{fluoro}\n[record]\nenabled = false\n",
            pki.display()
        ),
    )?;
    let mut c = Command::new("ip");
    c.args(["netns", "exec", &ns.name]).arg(exe);
    crate::run::site_command(&mut c, &config, dir, seconds)?
        .spawn()
        .context("spawning the site in its namespace")
}

/// Side of the simulated planes with video, pixels.
const VIDEO_PIXELS: usize = 512;

fn observer(
    exe: &Path,
    pki: &Path,
    dir: &Path,
    connect: &str,
    i: usize,
    video: &str,
) -> anyhow::Result<Child> {
    let script = dir.join("idle.toml");
    if !script.exists() {
        std::fs::write(&script, "[[segments]]\nt_s = 0.0\n")?;
    }
    let _ = std::fs::remove_file(dir.join(format!("observer-{i}.json")));
    Command::new(exe)
        .args(["remote", "--quiet", "--no-viewer", "--identity", "observer"])
        .args(["--connect", connect, "--site-name", SITE_IP])
        .args(["--video-connect", &format!("{SITE_IP}:{}", SITE_PORT + 1)])
        .args(["--video", video])
        .arg("--report")
        .arg(dir.join(format!("observer-{i}.json")))
        .args(["--connect-timeout-ms", "10000"])
        .arg("--pki-dir")
        .arg(pki)
        .arg("--script")
        .arg(&script)
        .args(["--duration-s", "600"])
        .arg("--record-dir")
        .arg(dir.join(format!("observer-{i}")))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(
            dir.join(format!("observer-{i}.log")),
        )?)
        .spawn()
        .context("spawning an observer")
}

/// The PKI, with the site's certificate naming the namespace's address.
fn pki(dir: &Path) -> anyhow::Result<PathBuf> {
    let pki = dir.join("pki");
    let ca = certs::Pki::create_dir(&pki, 2)?;
    for f in ["site.pem", "site.key"] {
        std::fs::remove_file(pki.join(f))?;
    }
    let site = ca.issue(certs::Role::Site, 2, &[SITE_IP.to_string()])?;
    certs::pki::write_identity(&pki, "site", &site)?;
    Ok(pki)
}

/// Measure for each count in `counts`, direct and through a router, over `window_s` each.
pub fn run(
    exe: &Path,
    counts: &[usize],
    window_s: f64,
    video: bool,
) -> anyhow::Result<Vec<FanoutPoint>> {
    let dir = std::env::temp_dir().join(format!("netem-fanout-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let pki = pki(&dir)?;
    let ns = Netns::create(std::process::id())?;
    let mut points = Vec::new();
    for router in [false, true] {
        for &n in counts {
            points.push(point(exe, &ns, &dir, &pki, n, router, window_s, video)?);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(points)
}

#[allow(clippy::too_many_arguments)]
fn point(
    exe: &Path,
    ns: &Netns,
    dir: &Path,
    pki: &Path,
    n: usize,
    via_router: bool,
    window_s: f64,
    video: bool,
) -> anyhow::Result<FanoutPoint> {
    let site_started = Instant::now();
    let mut site = site(exe, ns, dir, pki, 600.0, video)?;
    let asker = certs::pki::TlsFiles::in_dir(pki, "observer");
    crate::router::wait_for_sites(
        &asker,
        &format!("quic/{SITE_IP}:{SITE_PORT}"),
        &[SITE_IP],
        Duration::from_secs(60),
    )
    .context("the site in its namespace")?;
    let router = if via_router {
        // The site's certificate names it by its address: that is its key name.
        let r = Router::start_with(
            pki,
            dir,
            "router",
            crate::run::free_port()?,
            &[format!("quic/{SITE_IP}:{SITE_PORT}")],
            &crate::router::RouterOptions::for_sites(&[SITE_IP]),
        )?;
        r.wait_for_sites(&asker, &[SITE_IP], Duration::from_secs(30))?;
        Some(r)
    } else {
        None
    };
    let connect = router
        .as_ref()
        .map_or(format!("quic/{SITE_IP}:{SITE_PORT}"), |r| {
            r.endpoint.clone()
        });
    let path = if via_router { "zenoh" } else { "link" };
    let mut observers = Vec::new();
    for i in 0..n {
        observers.push((observer(exe, pki, dir, &connect, i, path)?, Instant::now()));
    }
    // Every observer hand-shakes and settles.
    std::thread::sleep(Duration::from_secs_f64(3.0 + 0.1 * n as f64));
    let (b0, c0, t0) = (ns.site_sent()?, cpu_s(site.id())?, Instant::now());
    std::thread::sleep(Duration::from_secs_f64(window_s));
    let (b1, c1, dt) = (
        ns.site_sent()?,
        cpu_s(site.id())?,
        t0.elapsed().as_secs_f64(),
    );
    // SIGINT: each observer writes its report (frames shown, their ages) and exits.
    for (o, _) in &observers {
        // SAFETY: signalling our own child.
        unsafe {
            libc::kill(o.id() as libc::pid_t, libc::SIGINT);
        }
    }
    let mut seen = Vec::new();
    let mut arrivals = Vec::new();
    for (i, (mut o, started)) in observers.into_iter().enumerate() {
        let by = Instant::now() + Duration::from_secs(10);
        while o.try_wait()?.is_none() && Instant::now() < by {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = o.kill();
        let _ = o.wait();
        let lived = started.elapsed().as_secs_f64();
        let r: serde_json::Value = std::fs::read_to_string(dir.join(format!("observer-{i}.json")))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        let shown = |p: usize| r["fluoro"]["shown"][p].as_f64().unwrap_or(0.0);
        let age = |k: usize| r["fluoro"]["age_ms"][k].as_f64().unwrap_or(f64::NAN);
        seen.push(((shown(0) + shown(1)) / 2.0 / lived, age(0), age(1)));
        arrivals.push(
            serde_json::from_value::<Vec<[u64; 2]>>(r["state_arrivals"].clone())
                .unwrap_or_default(),
        );
    }
    drop(router);
    // SIGINT: the site writes its report (the sessions it established) and exits.
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(site.id() as libc::pid_t, libc::SIGINT);
    }
    let _ = site.wait();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("site.json")).unwrap_or_default())
            .unwrap_or_default();
    let observer_sessions = report["sessions"]["observer"].as_u64().unwrap_or(0) as usize;
    let site_frames = report["fluoro"]["frames_sent"][0].as_f64().unwrap_or(0.0)
        + report["fluoro"]["frames_sent"][1].as_f64().unwrap_or(0.0);
    let fps: Vec<f64> = seen.iter().map(|s| s.0).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    // A point where not every observer hand-shook measured fewer consoles than it says.
    anyhow::ensure!(
        observer_sessions == n,
        "{n} observers ({}): the site established {observer_sessions} observer sessions",
        if via_router {
            "through the router"
        } else {
            "direct"
        }
    );
    Ok(FanoutPoint {
        observers: n,
        router: via_router,
        site_uplink_bytes_per_s: (b1 - b0) as f64 / dt,
        site_cpu_percent: 100.0 * (c1 - c0) / dt,
        observer_sessions,
        video,
        site_frames_per_s: site_frames / 2.0 / site_started.elapsed().as_secs_f64(),
        observer_frames_per_s: [
            mean(&fps),
            fps.iter().copied().fold(f64::INFINITY, f64::min),
        ],
        observer_age_ms: [
            mean(&seen.iter().map(|s| s.1).collect::<Vec<_>>()),
            seen.iter().map(|s| s.2).fold(f64::NAN, f64::max),
        ],
        state_lag: state_lag(&arrivals),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lag_is_against_the_quickest_observer_over_states_all_of_them_got() {
        let ms = 1_000_000;
        // Three observers; state 1 reaches them 0, 2 and 6 ms after the quickest; state 2 the
        // last is quickest; state 3 the first never got (it joined late or lost it).
        let a = vec![
            vec![[1, 100 * ms], [2, 201 * ms]],
            vec![[1, 102 * ms], [2, 203 * ms], [3, 300 * ms]],
            vec![[1, 106 * ms], [2, 200 * ms], [3, 304 * ms]],
        ];
        let lag = state_lag(&a).unwrap();
        assert_eq!(lag.states, 2);
        assert!((lag.all_ms[2] - 6.0).abs() < 0.1, "{lag:?}");
        // The first: 0 and 1 ms late; the last: 6 and 0.
        assert!(lag.first_ms[1] <= 1.1 && lag.first_ms[1] >= 0.9, "{lag:?}");
        assert!((lag.last_ms[1] - 6.0).abs() < 0.1, "{lag:?}");
        assert_eq!(state_lag(&a[..1]), None);
        assert_eq!(state_lag(&[vec![[1, 0]], vec![[2, 0]]]), None);
    }
}
