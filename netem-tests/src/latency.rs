//! The control-path latency benchmark (issue #4): the real site loop and the real remote in one
//! process, sharing one monotonic epoch so that one-way delays are exact, over QUIC with mutual
//! TLS on loopback; then a raw zenoh ping-pong with the same TLS configuration as the baseline.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use zenoh::Wait;

use certs::TlsFiles;
use gateway_site::config::SiteConfig;
use gateway_site::drivers::Drivers;
use gateway_site::site::{SiteIo, SiteReport};

use crate::ports::free_port;

/// Percentiles in ms.
#[derive(Debug, Clone, Serialize)]
pub struct Stats {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

fn stats(v: Vec<f64>) -> Stats {
    let mut d = gateway_link::stats::Distribution::millis();
    for ms in &v {
        d.record_ms(*ms);
    }
    let [p50, p99, max] = d.p50_p99_max();
    Stats {
        n: v.len(),
        p50,
        p99,
        max,
    }
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize)]
pub struct LatencyResult {
    /// Operator input sample → end of the site tick that applied it.
    pub control_path_ms: Stats,
    /// Raw zenoh one-way delay (half the ping-pong round trip), 64-byte payload, RealTime, express.
    pub raw_zenoh_one_way_ms: Stats,
    /// control_path p50 / raw one-way p50.
    pub ratio_p50: f64,
    /// control_path p99 / raw one-way p99.
    pub ratio_p99: f64,
    /// The site loop's period, µs.
    pub site_period_us: [f64; 3],
    /// Commands the site accepted.
    pub accepted: u64,
    /// The same session without recording (baseline for the recorder's cost, issue #5).
    pub control_path_unrecorded_ms: Stats,
    /// Site loop period without recording, µs: p50, p99, max.
    pub site_period_unrecorded_us: [f64; 3],
    /// Control-path p99 with recording / without.
    pub recording_ratio_p99: f64,
    /// Site loop period p99 with recording / without.
    pub recording_period_ratio_p99: f64,
    /// Bytes of JSON the site recorded (before compression).
    pub recorded_bytes: u64,
    /// The same session, recorded, without fluoroscopy (issue #7: video must not hurt control).
    pub control_path_video_off_ms: Stats,
    /// Control-path p99 with video / without.
    pub video_ratio_p99: f64,
    /// Command sent → site state acknowledging it, ms, with video: p50, p99, max (crosses the
    /// direction the frames travel).
    pub control_rtt_video_ms: [f64; 3],
    /// The same without video.
    pub control_rtt_no_video_ms: [f64; 3],
    /// Control round trip p99 with video / without.
    pub video_rtt_ratio_p99: f64,
    /// Capture to shown on the remote, ms: p50, p99, max (both planes, 1024², JPEG).
    pub frame_age_ms: [f64; 3],
    /// Frames shown on the remote per plane, and frames the site sent per plane.
    pub frames_shown_sent: [u64; 4],
    /// Mean encoded frame size, bytes.
    pub mean_frame_bytes: f64,
    /// The recorded session with video at a 1 kHz loop (1000 µs period) instead of 500 Hz.
    pub control_path_1khz_ms: Stats,
    /// Control-path p99 at 1 kHz / at 500 Hz.
    pub khz_ratio_p99: f64,
    /// Control-path p99 at 1 kHz − the raw zenoh one-way p99, ms (issue #17's goal: ≤ 1.1).
    pub khz_over_raw_p99_ms: f64,
    /// Site loop period at 1 kHz, µs: p50, p99, max.
    pub site_period_1khz_us: [f64; 3],
    /// Each tick's work at 500 Hz (recorded, with video), µs: p50, p99, max; the budget is
    /// 2000 µs.
    pub tick_work_us: [f64; 3],
    /// The same at 1 kHz; the budget is 1000 µs.
    pub tick_work_1khz_us: [f64; 3],
    /// Commands the site accepted at 1 kHz.
    pub accepted_1khz: u64,
    /// The recorded session at 1 kHz without fluoroscopy.
    pub control_path_1khz_video_off_ms: Stats,
    /// Control-path p99 with video / without, at 1 kHz (issue #17's goal: ≤ 1.1).
    pub video_ratio_1khz_p99: f64,
}

/// One in-process teleoperation session of `seconds`: the control-path samples and the site's
/// report. `record` turns the site's and the remote's recorders on (the default in production).
#[allow(clippy::too_many_arguments)]
fn teleop_session(
    dir: &std::path::Path,
    pki: &std::path::Path,
    seconds: f64,
    record: bool,
    video: bool,
    period_us: u64,
    routers: (usize, crate::router::Priority),
    watchers: Watchers,
) -> anyhow::Result<(Stats, SiteReport, gateway_remote::remote::RemoteReport)> {
    let (routers, priority) = routers;
    let port = free_port()?;
    let video_port = free_port()?;
    let endpoint = format!("quic/127.0.0.1:{port}");
    let text = format!(
        "[network]\nlisten = [\"{endpoint}\"]\npki_dir = \"{}\"\n[panel]\nenabled = false\n[supervisor.timing]\ncontrol_period_us = {period_us}\n[supervisor.view]\nrequire_fresh_view = {video}\n[fluoro]\nenabled = {video}\nvideo_listen = \"127.0.0.1:{video_port}\"\n[record]\nenabled = {record}\ndir = \"{}\"\n",
        pki.display(),
        dir.join("recordings").display()
    );
    let config = SiteConfig::from_toml(&text, dir).map_err(|e| anyhow::anyhow!(e.0))?;
    let epoch = Instant::now();
    let shutdown = Arc::new(AtomicBool::new(false));
    let log = Arc::new(Mutex::new(Vec::new()));
    let (tx, rx) = std::sync::mpsc::sync_channel(4);
    tx.send(gateway_core::supervisor::StaffAction::Arm)?;
    let io = SiteIo {
        drivers: Drivers::from_config(&config)?,
        staff: rx,
        shutdown: shutdown.clone(),
        xray_on: Arc::new(AtomicBool::new(true)),
        tls_refused: Arc::new(AtomicU64::new(0)),
        status_every: None,
        report: None,
        epoch: Some(epoch),
        apply_latency_ms: Some(log.clone()),
    };
    let site = std::thread::spawn(move || gateway_site::site::run(config, io));
    std::thread::sleep(Duration::from_millis(500));
    // Stock zenoh routers in a chain (issue #18): the first dials the site, each next one the
    // one before, and the console dials the last (hub and spoke for two: the console's hub
    // router, the site's spoke router). The video link stays direct.
    let mut chain: Vec<crate::router::Router> = Vec::new();
    let mut remote_endpoint = endpoint.clone();
    for i in 0..routers {
        let router = crate::router::Router::start_with(
            pki,
            dir,
            &format!("router-{i}"),
            free_port()?,
            std::slice::from_ref(&remote_endpoint),
            &crate::router::RouterOptions {
                priority,
                ..Default::default()
            },
        )?;
        remote_endpoint = router.endpoint.clone();
        chain.push(router);
    }
    if routers > 0 {
        // The routers dial with zenoh's retry (first attempt at once, then after 1 s).
        std::thread::sleep(Duration::from_millis(1000));
    }
    let _watching = watchers.start(pki, dir, &endpoint, video_port, seconds)?;
    let script = "repeat_s = 4.0\n[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = 1.0\ndeadman = true\ntwist = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\n[[segments]]\nt_s = 2.5\ndeadman = true\ntwist = [-0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\n";
    let remote_config = gateway_remote::remote::RemoteSettings {
        connect: vec![remote_endpoint],
        pki_dir: pki.to_path_buf(),
        site_name: Some("localhost".into()),
        status_every: None,
        duration: Some(Duration::from_secs_f64(seconds)),
        epoch: Some(epoch),
        record_dir: record.then(|| dir.join("recordings")),
        video_connect: Some(format!("127.0.0.1:{video_port}").parse()?),
        // Not a divisor of the loop's rate: site and remote share one clock here, and at 200 Hz
        // every command would meet the tick at the same phase for the whole session (measured:
        // p50 1.32 ms at 500 Hz against 0.44 ms at 1 kHz, a fixed phase, not the loop). At
        // 199 Hz the phase sweeps the whole period every 0.2–0.4 s, as between two machines.
        rate_hz: 199.0,
        ..Default::default()
    };
    let remote_config = gateway_remote::remote::RemoteConfig::try_from(remote_config)?;
    let input =
        gateway_remote::input::ScriptInput::from_toml(script).map_err(|e| anyhow::anyhow!(e.0))?;
    let remote = gateway_remote::remote::run(remote_config, Box::new(input), shutdown.clone())
        .context("remote")?;
    shutdown.store(true, Ordering::Relaxed);
    let report: SiteReport = site
        .join()
        .map_err(|_| anyhow::anyhow!("site thread panicked"))??;
    drop(chain);
    let control = stats(std::mem::take(
        &mut *log.lock().map_err(|_| anyhow::anyhow!("lock"))?,
    ));
    Ok((control, report, remote))
}

const DIRECT: (usize, crate::router::Priority) = (0, crate::router::Priority::Normal);

/// Observer consoles (real `remote` processes of this binary) watching while the operator's
/// session is measured (issue #18): each on its own video link to the site, or all through one
/// stock router that dials the site, taking the site's signed frames (`--video zenoh`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Watchers {
    /// How many.
    pub count: usize,
    /// Through a router (else each dials the site).
    pub through_router: bool,
}

/// Nobody watching.
const ALONE: Watchers = Watchers {
    count: 0,
    through_router: false,
};

/// What [`Watchers::start`] started: killed when dropped.
struct Watching {
    consoles: Vec<std::process::Child>,
    _router: Option<crate::router::Router>,
}

impl Drop for Watching {
    fn drop(&mut self) {
        for c in &mut self.consoles {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Watchers {
    fn start(
        &self,
        pki: &std::path::Path,
        dir: &std::path::Path,
        site: &str,
        video_port: u16,
        seconds: f64,
    ) -> anyhow::Result<Watching> {
        let mut w = Watching {
            consoles: Vec::new(),
            _router: None,
        };
        if self.count == 0 {
            return Ok(w);
        }
        let mut connect = site.to_string();
        if self.through_router {
            let r = crate::router::Router::start(
                pki,
                dir,
                "watchers-router",
                free_port()?,
                &[site.to_string()],
            )?;
            r.wait_for_sites(
                &TlsFiles::in_dir(pki, "observer"),
                &["localhost"],
                Duration::from_secs(20),
            )?;
            connect = r.endpoint.clone();
            w._router = Some(r);
        }
        let script = dir.join("watch.toml");
        std::fs::write(&script, "[[segments]]\nt_s = 0.0\n")?;
        let video = if self.through_router { "zenoh" } else { "link" };
        for _ in 0..self.count {
            w.consoles.push(
                std::process::Command::new(std::env::current_exe()?)
                    .args(["remote", "--quiet", "--no-viewer", "--identity", "observer"])
                    .args(["--connect", &connect, "--site-name", "localhost"])
                    .args(["--video", video])
                    .args(["--video-connect", &format!("127.0.0.1:{video_port}")])
                    .arg("--pki-dir")
                    .arg(pki)
                    .arg("--script")
                    .arg(&script)
                    .args(["--duration-s", &(seconds + 30.0).to_string()])
                    .arg("--record-dir")
                    .arg(dir.join("watchers"))
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .context("spawning an observer")?,
            );
        }
        // Their handshakes and first frames before the operator starts.
        std::thread::sleep(Duration::from_secs(3));
        Ok(w)
    }
}

/// One session of the watchers benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct WatchedSession {
    /// Who watched.
    pub watchers: Watchers,
    /// Operator input → end of the site tick that applied it (the operator on the direct path).
    pub control_path_ms: Stats,
    /// Control-path p50 and p99 / the session's with nobody watching.
    pub ratio: [f64; 2],
    /// Commands the site accepted.
    pub accepted: u64,
    /// Frames the operator's console showed on plane A (its direct video link).
    pub frames_shown: u64,
    /// The site's observer sessions.
    pub observer_sessions: u64,
}

/// The operator's control path (direct, production configuration) while nobody watches,
/// while `count` observers watch on their own video links, and while they watch through a
/// router (`--video zenoh`), in one run, after a session that warms the process up and is not
/// reported (the first session of a run had a p99 of 8.2 ms against 1.3 in the next ones).
pub fn with_watchers(seconds: f64, count: usize) -> anyhow::Result<Vec<WatchedSession>> {
    let dir = std::env::temp_dir().join(format!("netem-watchers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    teleop_session(
        &dir,
        &pki,
        seconds.min(3.0),
        true,
        true,
        1000,
        DIRECT,
        ALONE,
    )?;
    let mut out: Vec<WatchedSession> = Vec::new();
    for watchers in [
        ALONE,
        Watchers {
            count,
            through_router: false,
        },
        Watchers {
            count,
            through_router: true,
        },
    ] {
        let (control, site, remote) =
            teleop_session(&dir, &pki, seconds, true, true, 1000, DIRECT, watchers)?;
        let alone = out.first().map_or([control.p50, control.p99], |d| {
            [d.control_path_ms.p50, d.control_path_ms.p99]
        });
        out.push(WatchedSession {
            watchers,
            ratio: [control.p50 / alone[0], control.p99 / alone[1]],
            control_path_ms: control,
            accepted: site.accepted,
            frames_shown: remote.fluoro.shown[0],
            observer_sessions: site.sessions.get("observer").copied().unwrap_or(0),
        });
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}

/// One session of the router benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct RoutedSession {
    /// Routers in the path (0: the console dials the site).
    pub routers: usize,
    /// Their scheduling.
    pub priority: crate::router::Priority,
    /// Operator input → end of the site tick that applied it.
    pub control_path_ms: Stats,
    /// Control-path p50 and p99 / the direct session's.
    pub ratio: [f64; 2],
    /// Command sent → the site's state acknowledging it, at the console: p50, p99, max.
    pub control_rtt_ms: [f64; 3],
    /// Commands the site accepted.
    pub accepted: u64,
    /// Fluoroscopy frames shown on the console, plane A (the video link stays direct).
    pub frames_shown: u64,
}

/// `seconds` of the production configuration (recorded, with fluoroscopy, 1 kHz loop) direct,
/// then through one and two stock zenoh routers at zenohd's default scheduling, then the same at
/// the gateways' zenoh priority, on loopback, same run (issue #18).
pub fn through_routers(seconds: f64) -> anyhow::Result<Vec<RoutedSession>> {
    use crate::router::Priority;
    let dir = std::env::temp_dir().join(format!("netem-routers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    let plan = [
        DIRECT,
        (1, Priority::Normal),
        (2, Priority::Normal),
        (1, Priority::Realtime),
        (2, Priority::Realtime),
    ];
    let mut out: Vec<RoutedSession> = Vec::new();
    for (routers, priority) in plan {
        let (control, site, remote) = teleop_session(
            &dir,
            &pki,
            seconds,
            true,
            true,
            1000,
            (routers, priority),
            ALONE,
        )?;
        let direct = out.first().map_or([control.p50, control.p99], |d| {
            [d.control_path_ms.p50, d.control_path_ms.p99]
        });
        out.push(RoutedSession {
            routers,
            priority,
            ratio: [control.p50 / direct[0], control.p99 / direct[1]],
            control_path_ms: control,
            control_rtt_ms: remote.control_rtt_ms,
            accepted: site.accepted,
            frames_shown: remote.fluoro.shown[0],
        });
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}

/// Run the benchmark: `seconds` of teleoperation without recording, with recording, with
/// recording but without fluoroscopy, and with recording at a 1 kHz loop, then `pings` raw
/// round trips.
pub fn run(seconds: f64, pings: usize) -> anyhow::Result<LatencyResult> {
    let dir = std::env::temp_dir().join(format!("netem-latency-{}", std::process::id()));
    // Fresh certificates each run (a PKI folder's files are never replaced).
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    let (unrecorded, unrecorded_report, _) =
        teleop_session(&dir, &pki, seconds, false, true, 2000, DIRECT, ALONE)?;
    let (control, report, remote) =
        teleop_session(&dir, &pki, seconds, true, true, 2000, DIRECT, ALONE)?;
    let (no_video, _, no_video_remote) =
        teleop_session(&dir, &pki, seconds, true, false, 2000, DIRECT, ALONE)?;
    // The production configuration (recorded, with video) with a 1 kHz loop (issue #17).
    let (khz, khz_report, _) =
        teleop_session(&dir, &pki, seconds, true, true, 1000, DIRECT, ALONE)?;
    // And without video at 1 kHz: video must not hurt control at the default loop either.
    let (khz_no_video, _, _) =
        teleop_session(&dir, &pki, seconds, true, false, 1000, DIRECT, ALONE)?;
    let fluoro = report.fluoro.clone().unwrap_or_default();
    let recorded_bytes = report.recording.as_ref().map_or(0, |r| r.bytes);

    // Baseline: 64-byte ping-pong between two fresh sessions with the same TLS settings.
    let port = free_port()?;
    let endpoint = vec![format!("quic/127.0.0.1:{port}")];
    let mut listen = gateway_link::zenoh_config::site(
        &TlsFiles::in_dir(&pki, "site"),
        &endpoint,
        &[],
        1000,
        &gateway_core::protocol::keys::SiteKeys::new("localhost")?,
    );
    listen.as_object_mut().map(|o| o.remove("access_control"));
    let connect = gateway_link::zenoh_config::remote(
        &TlsFiles::in_dir(&pki, "operator"),
        &endpoint,
        5000,
        1000,
    );
    let a = zenoh::open(
        zenoh::Config::from_json5(&listen.to_string()).map_err(|e| anyhow::anyhow!("{e}"))?,
    )
    .wait()
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let b = zenoh::open(
        zenoh::Config::from_json5(&connect.to_string()).map_err(|e| anyhow::anyhow!("{e}"))?,
    )
    .wait()
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let pong = gateway_link::zenoh_config::control_publisher(&a, "bench/pong".into())?;
    let _echo = a
        .declare_subscriber("bench/ping")
        .callback(move |s| {
            let _ = pong.put(s.payload().clone()).wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (ptx, prx) = std::sync::mpsc::sync_channel::<Instant>(16);
    let _back = b
        .declare_subscriber("bench/pong")
        .callback(move |_| {
            let _ = ptx.try_send(Instant::now());
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let ping = gateway_link::zenoh_config::control_publisher(&b, "bench/ping".into())?;
    std::thread::sleep(Duration::from_millis(500));
    let mut raw = Vec::with_capacity(pings);
    for _ in 0..pings {
        let t = Instant::now();
        ping.put(vec![0u8; 64])
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Ok(back) = prx.recv_timeout(Duration::from_secs(1)) {
            raw.push(back.duration_since(t).as_secs_f64() * 1e3 / 2.0);
        }
    }
    let _ = b.close().wait();
    let _ = a.close().wait();
    let _ = std::fs::remove_dir_all(&dir);
    let raw = stats(raw);
    let video_ratio_p99 = control.p99 / no_video.p99;
    let period = |r: &SiteReport| [r.period_us.p50, r.period_us.p99, r.period_us.max];
    Ok(LatencyResult {
        khz_ratio_p99: khz.p99 / control.p99,
        video_ratio_1khz_p99: khz.p99 / khz_no_video.p99,
        control_path_1khz_video_off_ms: khz_no_video,
        khz_over_raw_p99_ms: khz.p99 - raw.p99,
        site_period_1khz_us: period(&khz_report),
        tick_work_us: report.tick_work_us,
        tick_work_1khz_us: khz_report.tick_work_us,
        accepted_1khz: khz_report.accepted,
        control_path_1khz_ms: khz,
        recording_ratio_p99: control.p99 / unrecorded.p99,
        ratio_p50: control.p50 / raw.p50,
        ratio_p99: control.p99 / raw.p99,
        control_path_ms: control,
        raw_zenoh_one_way_ms: raw,
        site_period_us: [
            report.period_us.p50,
            report.period_us.p99,
            report.period_us.max,
        ],
        accepted: report.accepted,
        recording_period_ratio_p99: report.period_us.p99 / unrecorded_report.period_us.p99,
        control_path_unrecorded_ms: unrecorded,
        site_period_unrecorded_us: [
            unrecorded_report.period_us.p50,
            unrecorded_report.period_us.p99,
            unrecorded_report.period_us.max,
        ],
        recorded_bytes,
        video_ratio_p99,
        control_path_video_off_ms: no_video,
        control_rtt_video_ms: remote.control_rtt_ms,
        control_rtt_no_video_ms: no_video_remote.control_rtt_ms,
        video_rtt_ratio_p99: remote.control_rtt_ms[1] / no_video_remote.control_rtt_ms[1],
        frame_age_ms: remote.fluoro.age_ms,
        frames_shown_sent: [
            remote.fluoro.shown[0],
            remote.fluoro.shown[1],
            fluoro.frames_sent[0],
            fluoro.frames_sent[1],
        ],
        mean_frame_bytes: fluoro.mean_frame_bytes,
    })
}
