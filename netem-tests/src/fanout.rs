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
    /// Packets per second the site sent and was sent (its veth's counters), over the window:
    /// with the bytes, what the transport itself costs (acknowledgements of what comes in).
    pub site_packets_per_s: [f64; 2],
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
    pub state_lag: Option<ObserverTimes>,
    /// With `--annotate`: how much later than the quickest observer each got the same relayed
    /// pointer (None with one observer, or without).
    pub annotation_lag: Option<ObserverTimes>,
    /// With `--annotate`: the pointer console's send → each observer's arrival
    /// ([`annotation_delay`]).
    pub annotation_delay: Option<ObserverTimes>,
}

/// Times of the same messages at each observer, ms: the first and the last observer to join
/// and all of them (the site's fan-out to the 32nd observer against the first, issue #18).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObserverTimes {
    /// Messages timed.
    pub messages: usize,
    /// The first observer to join: p50, p99.
    pub first_ms: [f64; 2],
    /// The last observer to join: p50, p99.
    pub last_ms: [f64; 2],
    /// Across every observer and message: p50, p99, max.
    pub all_ms: [f64; 3],
}

impl ObserverTimes {
    /// From each observer's times in ms, in the order they joined; None without any.
    fn of(per: &[Vec<f64>], messages: usize) -> Option<ObserverTimes> {
        use gateway_link::stats::Distribution;
        let dist = |v: &mut dyn Iterator<Item = f64>| {
            let mut d = Distribution::millis();
            v.for_each(|x| d.record_ms(x));
            d.p50_p99_max()
        };
        let two = |v: &[f64]| {
            let [p50, p99, _] = dist(&mut v.iter().copied());
            [p50, p99]
        };
        if messages == 0 || per.iter().all(Vec::is_empty) {
            return None;
        }
        Some(ObserverTimes {
            messages,
            first_ms: two(per.first()?),
            last_ms: two(per.last()?),
            all_ms: dist(&mut per.iter().flatten().copied()),
        })
    }
}

/// A proctor's pointer from the console that sent it to each observer, from the pointer
/// console's `[relay seq, unix ns]` sends (the site's relay number of each pointer it relayed
/// back to that console) and each observer's `[relay seq, unix ns]` arrivals in the order they
/// joined (all on this machine's one wall clock); None if nothing matched.
pub fn annotation_delay(sent: &[[u64; 2]], arrivals: &[Vec<[u64; 2]>]) -> Option<ObserverTimes> {
    let sent: std::collections::HashMap<u64, u64> = sent.iter().map(|&[n, t]| (n, t)).collect();
    let per: Vec<Vec<f64>> = arrivals
        .iter()
        .map(|list| {
            list.iter()
                .filter_map(|[seq, at]| Some(at.saturating_sub(*sent.get(seq)?) as f64 * 1e-6))
                .collect()
        })
        .collect();
    ObserverTimes::of(&per, sent.len())
}

/// How much later than the quickest of the observers each got the same site state (or relayed
/// annotation), over those every observer got, from each observer's `[seq, unix ns]` arrivals
/// (their reports' `state_arrivals` or `relayed_arrivals`, wall-clock times on this one
/// machine) in the order they joined; None with fewer than two observers or no message that all
/// of them got.
pub fn state_lag(arrivals: &[Vec<[u64; 2]>]) -> Option<ObserverTimes> {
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
    let mut per = vec![Vec::new(); arrivals.len()];
    let mut messages = 0;
    for times in by_seq.values() {
        let Some(times) = times.iter().copied().collect::<Option<Vec<u64>>>() else {
            continue;
        };
        let quickest = times.iter().copied().min().unwrap_or(0);
        for (i, &t) in times.iter().enumerate() {
            per[i].push(t.saturating_sub(quickest) as f64 * 1e-6);
        }
        messages += 1;
    }
    ObserverTimes::of(&per, messages)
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

    /// The bytes and the packets the site has sent (what the host's end of the pair
    /// received), and the packets it was sent.
    fn site_counters(&self) -> anyhow::Result<[u64; 3]> {
        let read = |name: &str| -> anyhow::Result<u64> {
            let p = format!("/sys/class/net/{}/statistics/{name}", self.host_if);
            Ok(std::fs::read_to_string(&p)
                .with_context(|| p.clone())?
                .trim()
                .parse()?)
        };
        Ok([read("rx_bytes")?, read("rx_packets")?, read("tx_packets")?])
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

/// Every how many ms the `--annotate` pointer console points: 20 a second, a hand's motion as
/// the console page sends it (at most the site's 40 a second per sender,
/// `gateway_core::proctor::RATE_PER_S`).
const POINT_EVERY_MS: u64 = 50;

/// Observer console `i` (the pointer console with `i` = None).
fn observer(
    exe: &Path,
    pki: &Path,
    dir: &Path,
    connect: &str,
    i: Option<usize>,
    video: &str,
) -> anyhow::Result<Child> {
    let i = i.map_or("pointer".to_string(), |i| i.to_string());
    let script = dir.join("idle.toml");
    if !script.exists() {
        std::fs::write(&script, "[[segments]]\nt_s = 0.0\n")?;
    }
    let _ = std::fs::remove_file(dir.join(format!("observer-{i}.json")));
    let mut c = Command::new(exe);
    c.args(["remote", "--quiet", "--no-viewer"]);
    if i == "pointer" {
        c.args(["--identity", "pointer"]);
        c.args(["--point-every-ms", &POINT_EVERY_MS.to_string()]);
    } else {
        c.args(["--identity", "observer"]);
    }
    c.args(["--connect", connect, "--site-name", SITE_IP])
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
    // The `--annotate` pointer console: a proctor of its own (the observers share one
    // certificate, which holds at most half the site's sessions, `Gate::MAX_SESSIONS_PER_CERTIFICATE`).
    let pointer = ca.issue(certs::Role::Observer, 2, &[])?;
    certs::pki::write_identity(&pki, "pointer", &pointer)?;
    Ok(pki)
}

/// What a fan-out run measures besides the uplink.
#[derive(Debug, Clone, Copy, Default)]
pub struct FanoutOptions {
    /// Fluoroscopy on (both planes).
    pub video: bool,
    /// One more console (an observer's certificate) points on plane A 20 times a second, and
    /// the observers' arrivals of what the site relays are compared ([`annotation_delay`]).
    pub annotate: bool,
}

/// Measure for each count in `counts`, direct and through a router, over `window_s` each.
pub fn run(
    exe: &Path,
    counts: &[usize],
    window_s: f64,
    opts: FanoutOptions,
) -> anyhow::Result<Vec<FanoutPoint>> {
    let dir = std::env::temp_dir().join(format!("netem-fanout-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let pki = pki(&dir)?;
    let ns = Netns::create(std::process::id())?;
    let mut points = Vec::new();
    for router in [false, true] {
        for &n in counts {
            points.push(point(exe, &ns, &dir, &pki, n, router, window_s, opts)?);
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
    FanoutOptions { video, annotate }: FanoutOptions,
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
    let pointer = if annotate {
        Some(observer(exe, pki, dir, &connect, None, path)?)
    } else {
        None
    };
    let mut observers = Vec::new();
    for i in 0..n {
        observers.push((
            observer(exe, pki, dir, &connect, Some(i), path)?,
            Instant::now(),
        ));
    }
    // Every observer hand-shakes and settles.
    std::thread::sleep(Duration::from_secs_f64(3.0 + 0.1 * n as f64));
    let (b0, c0, t0) = (ns.site_counters()?, cpu_s(site.id())?, Instant::now());
    std::thread::sleep(Duration::from_secs_f64(window_s));
    let (b1, c1, dt) = (
        ns.site_counters()?,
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
    let (mut arrivals, mut relayed) = (Vec::new(), Vec::new());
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
        arrivals.push(pairs(&r["state_arrivals"]));
        relayed.push(pairs(&r["relayed_arrivals"]));
    }
    let sent = match pointer {
        Some(p) => Some(pairs(
            &stop_for_report(p, &dir.join("observer-pointer.json"))?["pointers_sent"],
        )),
        None => None,
    };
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
    let observer_sessions =
        report["sessions"]["observer"].as_u64().unwrap_or(0) as usize - usize::from(annotate);
    let annotation_delay = sent
        .as_ref()
        .and_then(|sent| annotation_delay(sent, &relayed));
    anyhow::ensure!(
        !annotate || annotation_delay.is_some(),
        "no relayed pointer of the {} the pointer console saw relayed reached an observer \
         (the site relayed {}, refused {})",
        sent.as_ref().map_or(0, Vec::len),
        report["proctor"]["relayed"],
        report["proctor"]["refused"]
    );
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
        site_uplink_bytes_per_s: (b1[0] - b0[0]) as f64 / dt,
        site_packets_per_s: [(b1[1] - b0[1]) as f64 / dt, (b1[2] - b0[2]) as f64 / dt],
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
        annotation_lag: if annotate { state_lag(&relayed) } else { None },
        annotation_delay,
    })
}

/// `[u64; 2]` pairs from a report's list (none if it has none).
fn pairs(v: &serde_json::Value) -> Vec<[u64; 2]> {
    serde_json::from_value(v.clone()).unwrap_or_default()
}

/// SIGINT `child`, wait up to 10 s for it to write its report at `path`, and read it.
fn stop_for_report(mut child: Child, path: &Path) -> anyhow::Result<serde_json::Value> {
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let by = Instant::now() + Duration::from_secs(10);
    while child.try_wait()?.is_none() && Instant::now() < by {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    Ok(std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default())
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
        assert_eq!(lag.messages, 2);
        assert!((lag.all_ms[2] - 6.0).abs() < 0.1, "{lag:?}");
        // The first: 0 and 1 ms late; the last: 6 and 0.
        assert!(lag.first_ms[1] <= 1.1 && lag.first_ms[1] >= 0.9, "{lag:?}");
        assert!((lag.last_ms[1] - 6.0).abs() < 0.1, "{lag:?}");
        assert_eq!(state_lag(&a[..1]), None);
        assert_eq!(state_lag(&[vec![[1, 0]], vec![[2, 0]]]), None);
    }

    #[test]
    fn an_annotations_delay_runs_from_its_send_to_each_observers_arrival_of_the_same_number() {
        let ms = 1_000_000;
        // Relayed pointers 1..=3 sent at 100, 150, 200 ms; the first observer got 1 and 2 after
        // 4 and 5 ms, the last 1..=3 after 10, 12 and 30 ms; a relay number the pointer
        // console did not send (another's message) is ignored.
        let sent = [[1, 100 * ms], [2, 150 * ms], [3, 200 * ms]];
        let a = vec![
            vec![[1, 104 * ms], [2, 155 * ms], [9, 999 * ms]],
            vec![[1, 110 * ms], [2, 162 * ms], [3, 230 * ms]],
        ];
        let d = annotation_delay(&sent, &a).unwrap();
        assert_eq!(d.messages, 3);
        assert!((d.first_ms[1] - 5.0).abs() < 0.1, "{d:?}");
        assert!((d.last_ms[0] - 12.0).abs() < 0.1, "{d:?}");
        assert!((d.all_ms[2] - 30.0).abs() < 0.1, "{d:?}");
        assert_eq!(annotation_delay(&sent, &[vec![[7, 0]]]), None);
        assert_eq!(annotation_delay(&[], &a), None);
    }
}
