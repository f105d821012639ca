//! The remote gateway's shell: operator input → authenticated commands at a fixed rate over
//! zenoh/QUIC with mutual TLS; probe replies; the status line.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde::Serialize;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use certs::session::{ClientHandshake, Signer};
use certs::zenoh_config::TlsFiles;
use gateway_core::protocol::remote_to_site::{ShownFrame, TeleopCommand};
use gateway_core::protocol::wire::{
    self, Authenticated, RemoteBody, RemoteToSite, SiteState, SiteToRemote,
};
use gateway_core::protocol::{keys, SessionId};
use gateway_core::record::{self, schema, topics};
use gateway_core::supervisor::{Reason, State};
use gateway_core::time::{RemoteTime, Time};

use crate::input::InputSource;
use crate::recorder::{self, Recorder, RecorderOptions, RecorderStats};

/// Fault injection for the end-to-end tests: what a man in the middle would do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Inject {
    /// Nothing.
    #[default]
    None,
    /// Re-send each command again 300 ms later (a captured command replayed).
    Replay,
    /// Flip one bit in every tenth command after it is authenticated (altered in flight).
    Tamper,
}

/// The remote's settings.
#[derive(Debug, Clone)]
pub struct RemoteConfig {
    /// Site endpoints, e.g. `quic/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Folder with `ca.pem`, `<identity>.pem`, `<identity>.key`.
    pub pki_dir: PathBuf,
    /// Certificate name in the folder (`operator` or `observer`).
    pub identity: String,
    /// Command rate, Hz. Default 200 (MISSION.md: 100–250 Hz).
    pub rate_hz: f64,
    /// Lease announced to the site, ms (how soon the site's transport notices this remote is
    /// gone; the safety stop is the site's command TTL, independent of it).
    pub lease_ms: u64,
    /// How long to try to connect, ms.
    pub connect_timeout_ms: u64,
    /// Status line period (None: quiet).
    pub status_every: Option<Duration>,
    /// Fault injection.
    pub inject: Inject,
    /// Stop after this long (None: until shutdown).
    pub duration: Option<Duration>,
    /// Where to write the report.
    pub report: Option<PathBuf>,
    /// The instant the remote clock counts from (default: start-up). A benchmark running site
    /// and remote in one process passes the site's epoch so one-way delays can be measured.
    pub epoch: Option<Instant>,
    /// Folder for this gateway's recording (None: do not record). Default `recordings`
    /// (issue #5: both gateways record by default).
    pub record_dir: Option<PathBuf>,
    /// Fault injection: step the clock the remote stamps its messages with by this many ns
    /// once this long has passed (the harness's "remote clock stepped" scenario).
    pub clock_step: Option<(Duration, i64)>,
    /// Serve the fluoroscopy viewer page here (None: no viewer). Loopback only.
    pub viewer: Option<std::net::SocketAddr>,
    /// The site's video link (None: the first `connect` endpoint's host, port + 1, as the site
    /// derives its own; [`crate::video::default_addr`]).
    pub video_connect: Option<std::net::SocketAddr>,
}

impl Default for RemoteConfig {
    fn default() -> Self {
        Self {
            connect: vec!["quic/127.0.0.1:7447".into()],
            pki_dir: PathBuf::from("dev-certs"),
            identity: "operator".into(),
            rate_hz: 200.0,
            lease_ms: 500,
            connect_timeout_ms: 5000,
            status_every: Some(Duration::from_millis(250)),
            inject: Inject::None,
            duration: None,
            report: None,
            epoch: None,
            record_dir: Some(PathBuf::from("recordings")),
            clock_step: None,
            viewer: None,
            video_connect: None,
        }
    }
}

/// What the remote saw, written as JSON at exit.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RemoteReport {
    /// The session id the site assigned.
    pub session: String,
    /// Commands sent.
    pub commands_sent: u64,
    /// State messages received.
    pub states_received: u64,
    /// Probes answered.
    pub probes_answered: u64,
    /// Distinct newest frames the command loop reported (a frame is reported until a newer one
    /// is shown).
    pub frames_seen: u64,
    /// The fluoroscopy viewer's counters: received, shown, dropped by reason, age when shown.
    pub fluoro: crate::viewer::ViewStats,
    /// Where the viewer was served.
    pub viewer: Option<String>,
    /// The video link's counters.
    pub video_link: crate::video::ClientStats,
    /// zenoh runtime threads running at real-time priority at the end ([`ZenohPriority`]).
    pub zenoh_threads_realtime: usize,
    /// Sessions opened (1 + re-handshakes after the site closed the session on a lost link).
    pub sessions_established: u64,
    /// Whether this session ever held authority.
    pub had_authority: bool,
    /// Site states seen, in order.
    pub states: Vec<&'static str>,
    /// Control-path round trip (command sent → site state acknowledging it), ms: p50, p99, max.
    pub control_rtt_ms: [f64; 3],
    /// The recording (None: not recording).
    pub recording: Option<RecorderStats>,
    /// The site's last measured RTT, ms.
    pub site_rtt_ms: Option<f64>,
    /// Commands the site reported accepted (all sessions).
    pub site_accepted: u64,
    /// Commands the site reported refused by reason (all sessions).
    pub site_rejected: [u64; 8],
}

const STATES: [State; 8] = [
    State::Disarmed,
    State::Ready,
    State::Teleop,
    State::LocalControl,
    State::Stopping,
    State::Hold,
    State::EStop,
    State::Fault,
];

fn state_name(code: u8) -> &'static str {
    STATES.get(usize::from(code)).map_or("?", |s| s.name())
}

/// Connect, hand-shake, and send commands until `shutdown` (or the configured duration).
pub fn run(
    config: RemoteConfig,
    mut input: Box<dyn InputSource>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<RemoteReport> {
    let files = TlsFiles::in_dir(&config.pki_dir, &config.identity);
    for f in [&files.ca, &files.cert, &files.key] {
        if !std::path::Path::new(f).is_file() {
            bail!("missing certificate file {f}");
        }
    }
    let identity = certs::pki::load_identity(&config.pki_dir, &config.identity)?;
    let signer = Arc::new(Signer::new(&identity)?);
    let ca_der = certs::pki::pem_to_der(&std::fs::read_to_string(&files.ca)?, "CERTIFICATE")?;
    let zc = certs::zenoh_config::remote(
        &files,
        &config.connect,
        config.connect_timeout_ms,
        config.lease_ms,
    );
    let zc = zenoh::Config::from_json5(&zc.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
    let z = zenoh::open(zc).wait().map_err(|e| {
        anyhow::anyhow!(
            "could not connect to the site at {:?}: {e} (is it running, and do both use certificates from the same CA?)",
            config.connect
        )
    })?;

    let first = handshake(
        &z,
        &signer,
        &ca_der,
        Duration::from_millis(config.connect_timeout_ms),
    )?;
    let mut session = first.session;
    let current = Arc::new(RwLock::new(Current {
        session: first.session,
        key: Arc::new(first.key),
    }));
    let mut token = Some(alive_token(&z, session)?);
    // The site's liveliness: when its token goes away the transport was lost for longer than the
    // lease, and the site has closed this session; a fresh handshake is needed to go on.
    let site_lost = Arc::new(AtomicBool::new(false));
    let _site_alive = {
        let lost = site_lost.clone();
        z.liveliness()
            .declare_subscriber(keys::ALIVE_SITE)
            .callback(move |sample| {
                if sample.kind() == zenoh::sample::SampleKind::Delete {
                    lost.store(true, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?
    };
    let up = Arc::new(
        z.declare_publisher(keys::UP)
            .priority(Priority::RealTime)
            .express(true)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("publisher: {e}"))?,
    );
    let start = Instant::now();
    let epoch = config.epoch.unwrap_or(start);
    let mut report = RemoteReport {
        session: format!("{:016x}", session.0),
        ..Default::default()
    };
    let clock_step = config.clock_step;
    let remote_now = move || {
        let e = epoch.elapsed();
        let step = clock_step.map_or(0, |(at, ns)| if e >= at { ns } else { 0 });
        RemoteTime(e.as_nanos() as i64 + step)
    };
    let local_time = move || Time::from_nanos(epoch.elapsed().as_nanos() as u64);
    let recorder = match &config.record_dir {
        Some(dir) => {
            let path = recorder::new_path(dir, "remote");
            let extra = serde_json::json!({
                "session": format!("{:016x}", session.0),
                "identity": config.identity,
                "connect": config.connect,
                "rate_hz": config.rate_hz,
                "version": env!("CARGO_PKG_VERSION"),
            });
            let r = Recorder::start(
                &path,
                "remote",
                &schema::REMOTE_CHANNELS,
                extra,
                signer.clone(),
                epoch,
                RecorderOptions::default(),
            )?;
            if config.status_every.is_some() {
                eprintln!("remote: recording to {}", r.path().display());
            }
            Some(r)
        }
        None => None,
    };
    let rec = recorder.as_ref().map(Recorder::handle);
    let log_event = {
        let rec = rec.clone();
        move |level: u8, text: String| {
            if let Some(rec) = &rec {
                let at = local_time();
                rec.record(
                    topics::REMOTE_EVENT,
                    at,
                    record::foxglove_log(rec.log_time(at), level, "remote", &text, None),
                );
            }
        }
    };
    log_event(
        2,
        format!("session {:016x} established with the site", session.0),
    );

    // Probes: answered at once from a dedicated thread (the callback only hands them over).
    let (probe_tx, probe_rx) = sync_channel::<(u64, RemoteTime)>(64);
    let probe_current = current.clone();
    let _probes = z
        .declare_subscriber(keys::PROBE)
        .callback(move |sample| {
            let t2 = remote_now();
            if let Ok(SiteToRemote::Probe(p)) =
                wire::decode_site_to_remote(&sample.payload().to_bytes())
            {
                if p.session == probe_current.read().map_or(SessionId(0), |c| c.session) {
                    let _ = probe_tx.try_send((p.id, t2));
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
    let probes_answered = Arc::new(AtomicU64::new(0));
    {
        let up = up.clone();
        let current = current.clone();
        let answered = probes_answered.clone();
        let rec = rec.clone();
        std::thread::spawn(move || {
            while let Ok((id, t2)) = probe_rx.recv() {
                let t3 = remote_now();
                let Ok((session, key)) = current.read().map(|c| (c.session, c.key.clone())) else {
                    break;
                };
                let msg = RemoteToSite::Authenticated(Authenticated {
                    session,
                    body: RemoteBody::ProbeReply { id, t2, t3 },
                });
                if let Ok(bytes) = wire::encode_remote_to_site(&msg, Some(&key)) {
                    let _ = up.put(bytes).wait();
                    answered.fetch_add(1, Ordering::Relaxed);
                }
                if let Some(rec) = &rec {
                    let value = serde_json::json!({ "probe_id": id, "t2_ns": t2.0, "t3_ns": t3.0 });
                    rec.record(topics::REMOTE_LATENCY, local_time(), value);
                }
            }
        });
    }
    let latest_state: Arc<Mutex<Option<(SiteState, Instant)>>> = Arc::new(Mutex::new(None));
    let states_received = Arc::new(AtomicU64::new(0));
    let sink = crate::viewer::FrameSink::new();
    let local_ns = move |i: Instant| i.saturating_duration_since(epoch).as_nanos() as u64;
    let _states = {
        let latest = latest_state.clone();
        let count = states_received.clone();
        let rec = rec.clone();
        let sink = sink.clone();
        z.declare_subscriber(keys::STATE)
            .callback(move |sample| {
                if let Ok(SiteToRemote::State(s)) =
                    wire::decode_site_to_remote(&sample.payload().to_bytes())
                {
                    count.fetch_add(1, Ordering::Relaxed);
                    sink.on_state(s.site_time_ns, local_ns(Instant::now()), s.rtt_ns);
                    if let Some(rec) = &rec {
                        rec.record(topics::REMOTE_SITE_STATE, local_time(), (*s).clone());
                    }
                    if let Ok(mut l) = latest.lock() {
                        *l = Some((*s, Instant::now()));
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
    };
    let video_addr = config
        .video_connect
        .or_else(|| {
            config
                .connect
                .first()
                .and_then(|e| crate::video::default_addr(e))
        })
        .ok_or_else(|| {
            anyhow::anyhow!(
                "no video link address: {:?} is not an IP address and port to derive one from \
                 (give --video-connect)",
                config.connect.first()
            )
        })?;
    let video = crate::video::VideoClient::start(video_addr, &files, sink.clone())
        .with_context(|| format!("the video link to {video_addr}"))?;
    let decoder_stop = Arc::new(AtomicBool::new(false));
    let decoder = {
        let rec = rec.clone();
        sink.spawn_decoder(decoder_stop.clone(), local_ns, move |f| {
            if let Some(rec) = &rec {
                let value = serde_json::json!({
                    "plane": f.header.plane,
                    "id": f.header.id,
                    "kind": f.header.kind,
                    "bytes": f.pixels.len(),
                    "age_ms": f.age_ms,
                });
                rec.record_bulk(topics::REMOTE_FRAME, local_time(), value);
            }
        })?
    };
    if let Some(addr) = config.viewer {
        match crate::viewer::serve(addr, sink.clone(), decoder_stop.clone()) {
            Ok(bound) => {
                report.viewer = Some(format!("http://{bound}/"));
                if config.status_every.is_some() {
                    eprintln!("remote: fluoroscopy viewer at http://{bound}/");
                }
            }
            Err(e) => eprintln!("remote: no viewer on {addr}: {e}"),
        }
    }

    let send = |body: RemoteBody| -> anyhow::Result<Vec<u8>> {
        let (session, key) = current
            .read()
            .map(|c| (c.session, c.key.clone()))
            .map_err(|_| anyhow::anyhow!("session lock poisoned"))?;
        let bytes = wire::encode_remote_to_site(
            &RemoteToSite::Authenticated(Authenticated { session, body }),
            Some(&key),
        )?;
        Ok(bytes)
    };
    let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();

    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let mut next = Instant::now();
    let mut seq = 0u64;
    let mut sent_at: VecDeque<(u64, Instant)> = VecDeque::with_capacity(4096);
    let mut rtts: Vec<f64> = Vec::new();
    let mut last_acked = 0u64;
    let mut replay: VecDeque<(Instant, Vec<u8>)> = VecDeque::new();
    let mut frames_seen = 0u64;
    let mut last_frame: Option<ShownFrame> = None;
    let mut next_status = Instant::now();
    let mut next_authority_request = Instant::now() + Duration::from_secs(1);
    let is_operator = config.identity != "observer";
    let mut next_reconnect = Instant::now();
    let mut reconnect: Option<
        std::sync::mpsc::Receiver<anyhow::Result<certs::session::Established>>,
    > = None;
    let realtime = set_realtime_priority(40);
    let mut zenoh_priority = ZenohPriority::new(ZENOH_PRIORITY, realtime);
    // Back to normal when this function returns, however it returns.
    let _normal_again = RealtimeGuard(realtime);
    if !realtime && config.status_every.is_some() {
        eprintln!("remote: no real-time priority for the command loop; running at normal priority");
    }
    report.sessions_established = 1;
    while !shutdown.load(Ordering::Relaxed) && config.duration.is_none_or(|d| start.elapsed() < d) {
        zenoh_priority.poll(Instant::now());
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        }
        next += period;
        // The site closed this session when the link went down for longer than the lease: open
        // a new one on a helper thread (a handshake can take seconds on a bad link, and the
        // command stream must not wait for it), then switch to it. The operator re-arms anyway.
        if site_lost.load(Ordering::Relaxed)
            && reconnect.is_none()
            && Instant::now() >= next_reconnect
        {
            let (tx, rx) = sync_channel(1);
            let (z2, signer2, ca2) = (z.clone(), signer.clone(), ca_der.clone());
            std::thread::spawn(move || {
                let _ = tx.send(handshake(&z2, &signer2, &ca2, Duration::from_millis(3000)));
            });
            reconnect = Some(rx);
        }
        let finished = reconnect.as_ref().and_then(|rx| rx.try_recv().ok());
        if let Some(result) = finished {
            reconnect = None;
            next_reconnect = Instant::now() + Duration::from_millis(500);
            match result {
                Ok(est) => {
                    site_lost.store(false, Ordering::Relaxed);
                    token = None;
                    match alive_token(&z, est.session) {
                        Ok(t) => token = Some(t),
                        Err(e) => log_event(3, format!("liveliness token: {e}")),
                    }
                    session = est.session;
                    if let Ok(mut c) = current.write() {
                        *c = Current {
                            session,
                            key: Arc::new(est.key),
                        };
                    }
                    last_acked = 0;
                    report.sessions_established += 1;
                    log_event(
                        2,
                        format!(
                            "session {:016x} re-established after the link was lost",
                            session.0
                        ),
                    );
                    if config.status_every.is_some() {
                        eprintln!("remote: link lost and back: new session {:016x}", session.0);
                    }
                    let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();
                }
                Err(e) => log_event(3, format!("re-handshake failed: {e:#}")),
            }
        }
        let sample = input.sample(start.elapsed());
        let shown_frame = sink.newest_shown();
        if shown_frame != last_frame {
            frames_seen += 1;
            last_frame = shown_frame;
        }
        seq += 1;
        let command = TeleopCommand {
            session,
            seq,
            sent_at: remote_now(),
            deadman: sample.deadman,
            twist: sample.twist,
            guidewire: sample.guidewire,
            catheter: sample.catheter,
            mode: sample.mode,
            shown_frame,
        };
        let mut bytes = send(RemoteBody::Command(command))?;
        if config.inject == Inject::Tamper && seq.is_multiple_of(10) {
            let i = bytes.len() / 2;
            bytes[i] ^= 0x04;
        }
        if config.inject == Inject::Replay {
            replay.push_back((Instant::now() + Duration::from_millis(300), bytes.clone()));
        }
        let _ = up.put(bytes).wait();
        while replay.front().is_some_and(|(t, _)| *t <= Instant::now()) {
            if let Some((_, b)) = replay.pop_front() {
                let _ = up.put(b).wait();
            }
        }
        report.commands_sent += 1;
        if let Some(rec) = &rec {
            let value = serde_json::json!({ "command": command });
            rec.record(topics::REMOTE_COMMAND, local_time(), value);
        }
        sent_at.push_back((seq, Instant::now()));
        while sent_at.len() > 4000 {
            sent_at.pop_front();
        }
        let latest = latest_state.lock().ok().and_then(|l| l.clone());
        if let Some((s, received)) = &latest {
            let mine = s.authority == Some(session);
            report.had_authority |= mine;
            let name = state_name(s.state);
            if report.states.last() != Some(&name) {
                report.states.push(name);
            }
            if mine && s.last_accepted_seq > last_acked {
                last_acked = s.last_accepted_seq;
                if let Some((_, t)) = sent_at.iter().find(|(q, _)| *q == s.last_accepted_seq) {
                    let rtt = received.saturating_duration_since(*t).as_secs_f64() * 1e3;
                    rtts.push(rtt);
                    if let Some(rec) = &rec {
                        let value = serde_json::json!({ "control_rtt_ms": rtt, "seq": s.last_accepted_seq });
                        rec.record(topics::REMOTE_LATENCY, local_time(), value);
                    }
                }
            }
            if is_operator
                && !mine
                && s.authority.is_none()
                && Instant::now() >= next_authority_request
            {
                next_authority_request = Instant::now() + Duration::from_secs(1);
                let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();
            }
            report.site_rtt_ms = s.rtt_ns.map(|n| n as f64 * 1e-6);
            report.site_accepted = s.accepted;
            report.site_rejected = s.rejected;
        }
        if let Some(every) = config.status_every {
            if Instant::now() >= next_status {
                next_status += every;
                match &latest {
                    Some((s, received)) => eprintln!(
                        "remote[{}]: site {:<12} scale {:.2} rtt {} one-way ~{} view {} link {} deadman {} [{}]",
                        input.name(),
                        state_name(s.state),
                        s.speed_scale,
                        s.rtt_ns.map_or("-".into(), |n| format!("{:.1}ms", n as f64 * 1e-6)),
                        s.rtt_ns.map_or("-".into(), |n| format!("{:.1}ms", n as f64 * 0.5e-6)),
                        s.view_age_ns.map_or("-".into(), |n| format!("{:.0}ms", n as f64 * 1e-6)),
                        if received.elapsed() < Duration::from_millis(500) { "up" } else { "STALE" },
                        if sample.deadman { "held" } else { "released" },
                        Reason::from_bits_truncate(s.reasons).names().join(",")
                    ),
                    None => eprintln!("remote[{}]: waiting for site state", input.name()),
                }
            }
        }
    }
    let _ = up.put(send(RemoteBody::Goodbye)?).wait();
    drop(token);
    log_event(2, "goodbye sent; session ends".into());
    report.video_link = video.finish();
    report.zenoh_threads_realtime = zenoh_priority.raised;
    decoder_stop.store(true, Ordering::Relaxed);
    let _ = decoder.join();
    report.recording = recorder.map(Recorder::finish);
    report.states_received = states_received.load(Ordering::Relaxed);
    report.probes_answered = probes_answered.load(Ordering::Relaxed);
    report.frames_seen = frames_seen;
    report.fluoro = sink.stats();
    rtts.sort_by(f64::total_cmp);
    if !rtts.is_empty() {
        let pick = |p: f64| rtts[((rtts.len() - 1) as f64 * p).round() as usize];
        report.control_rtt_ms = [pick(0.5), pick(0.99), rtts[rtts.len() - 1]];
    }
    if let Some(path) = &config.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    let _ = z.close().wait();
    Ok(report)
}

/// The session in use (replaced after a re-handshake).
struct Current {
    session: SessionId,
    key: Arc<ring::hmac::Key>,
}

/// The session handshake: a Hello in a query, an Accept in the reply.
fn handshake(
    z: &zenoh::Session,
    signer: &Signer,
    ca_der: &[u8],
    timeout: Duration,
) -> anyhow::Result<certs::session::Established> {
    let (client, hello) = ClientHandshake::start(signer)?;
    let hello_bytes = wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None)?;
    let deadline = Instant::now() + timeout;
    let mut answer = None;
    while answer.is_none() && Instant::now() < deadline {
        let wait = deadline
            .saturating_duration_since(Instant::now())
            .clamp(Duration::from_millis(200), Duration::from_secs(2));
        let replies = z
            .get(keys::HANDSHAKE)
            .payload(hello_bytes.clone())
            .timeout(wait)
            .wait()
            .map_err(|e| anyhow::anyhow!("handshake query: {e}"))?;
        if let Ok(Some(reply)) = replies.recv_timeout(wait) {
            if let Ok(sample) = reply.result() {
                answer = Some(sample.payload().to_bytes().into_owned());
            }
        }
        if answer.is_none() {
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let bytes = answer.context("the site did not answer the session handshake")?;
    match wire::decode_site_to_remote(&bytes)? {
        SiteToRemote::Accept(a) => Ok(client.finish(&a, ca_der, certs::identity::unix_now())?),
        SiteToRemote::Reject(reason) => bail!("the site refused the session: {reason}"),
        _ => bail!("unexpected handshake answer"),
    }
}

fn alive_token(
    z: &zenoh::Session,
    session: SessionId,
) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    z.liveliness()
        .declare_token(format!("{}/{:016x}", keys::ALIVE_REMOTE_PREFIX, session.0))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness: {e}"))
}

/// Lower the calling thread to the normal policy at nice 10: the fluoroscopy threads (render,
/// encode, decode) and the recorders use what CPU is left, and on a loaded 2-core machine
/// normal threads come first (zenoh's runtime threads are above them all: [`ZenohPriority`]). Seen without it: command gaps
/// past the 100 ms TTL with biplane 1024² video running. The policy is set explicitly because a
/// nice value means nothing to a thread that inherited SCHED_FIFO (that happened: a relay
/// thread spawned by a real-time thread rendered at FIFO 40 and took the control path's p99 from
/// 4 to 20 ms). Returns whether it worked.
pub fn set_background_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscalls on the calling thread with a valid parameter struct (on Linux
        // the nice value is per thread).
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0
                && libc::setpriority(libc::PRIO_PROCESS, tid, 10) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Give zenoh's runtime threads (`rx-*`, `tx-*`, `net-*`, `acc-*`, `app-*`: they carry control,
/// state and probes, and nothing else since frames have a link of their own) SCHED_FIFO at
/// `priority`, so that on a loaded machine the fluoroscopy and recording threads never delay a
/// command on its way in or out. Zenoh starts workers lazily: call it again after the session
/// is up. Returns how many threads were raised. Needs CAP_SYS_NICE.
pub fn raise_zenoh_threads(priority: i32) -> usize {
    #[cfg(target_os = "linux")]
    {
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return 0;
        };
        let mut raised = 0;
        for task in tasks.flatten() {
            let Ok(name) = std::fs::read_to_string(task.path().join("comm")) else {
                continue;
            };
            let is_zenoh = name.trim().split_once('-').is_some_and(|(pool, n)| {
                matches!(pool, "rx" | "tx" | "net" | "acc" | "app")
                    && !n.is_empty()
                    && n.bytes().all(|b| b.is_ascii_digit())
            });
            let Some(tid) = task
                .file_name()
                .to_str()
                .and_then(|t| t.parse::<i32>().ok())
            else {
                continue;
            };
            if !is_zenoh {
                continue;
            }
            let param = libc::sched_param {
                sched_priority: priority,
            };
            // SAFETY: plain syscall on a thread of this process, with a valid parameter struct.
            let ok = unsafe {
                libc::sched_setscheduler(tid, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param)
                    == 0
            };
            raised += usize::from(ok);
        }
        raised
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        0
    }
}

/// SCHED_FIFO priority for zenoh's runtime threads: below the site's loop (50), the harness
/// relay (45) and the remote's command loop (40), above every normal thread.
pub const ZENOH_PRIORITY: i32 = 30;

/// Keeps zenoh's runtime threads real-time ([`raise_zenoh_threads`]), looking again every
/// second for workers zenoh started since.
pub struct ZenohPriority {
    priority: i32,
    enabled: bool,
    next: Instant,
    /// zenoh threads at real-time priority at the last look.
    pub raised: usize,
}

impl ZenohPriority {
    /// `enabled`: only when the calling loop got real-time priority itself (the same
    /// capability).
    pub fn new(priority: i32, enabled: bool) -> Self {
        Self {
            priority,
            enabled,
            next: Instant::now(),
            raised: 0,
        }
    }

    /// Look again if a second has passed.
    pub fn poll(&mut self, now: Instant) {
        if self.enabled && now >= self.next {
            self.raised = raise_zenoh_threads(self.priority);
            self.next = now + Duration::from_secs(1);
        }
    }
}

/// Restores the normal policy on drop if real-time was obtained.
struct RealtimeGuard(bool);

impl Drop for RealtimeGuard {
    fn drop(&mut self) {
        if self.0 {
            set_normal_priority();
        }
    }
}

/// Put the calling thread back to the normal policy (after [`set_realtime_priority`]), so a
/// caller that ran a gateway on its own thread is not left real-time.
pub fn set_normal_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscall on the current thread with a valid parameter struct.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Ask for SCHED_FIFO at `priority` for the calling thread, so a loaded machine does not delay
/// it behind normal threads (the site's loop uses 50, the harness relay 45, the remote's command
/// loop 40; a 103 ms gap in the command stream was seen on this 2-core VM, cause not
/// established). With `SCHED_RESET_ON_FORK`: a thread this one creates afterwards (zenoh starts
/// runtime workers lazily, from whichever thread first needs one) starts at the normal policy
/// instead of inheriting real-time. Needs CAP_SYS_NICE; returns whether it worked.
pub fn set_realtime_priority(priority: i32) -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: plain syscall on the current thread with a valid parameter struct.
        unsafe {
            libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        false
    }
}
