//! The site gateway's shell: zenoh on QUIC with mutual TLS around the sans-IO supervisor.
//!
//! Threads: the **control loop** (this module's [`run`], fixed rate, owns the supervisor and the
//! drivers), the **handshake** thread (verifies Hellos, replies, hands new sessions to the loop)
//! and zenoh's own. Zenoh callbacks only stamp the arrival time and hand bytes to a bounded
//! channel; every decision is made by the supervisor in the control loop.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use certs::session::{self, Signer};
use certs::zenoh_config::TlsFiles;
use certs::Role;
use gateway_core::latency::ProbeReply;
use gateway_core::protocol::keys;
use gateway_core::protocol::wire::{self, RemoteBody, RemoteToSite, SiteState, SiteToRemote};
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{self, Entry, Input, Output};
use gateway_core::record::{foxglove_log, foxglove_time, schema, topics};
use gateway_core::supervisor::{
    self, Decision, Event, EventKind, Measured, Reason, StaffAction, State, Supervisor,
};
use gateway_core::time::Time;
use gateway_remote::recorder::{self, RecordHandle, Recorder, RecorderOptions, RecorderStats};

use crate::config::SiteConfig;
use crate::drivers::Drivers;

/// What the zenoh side hands to the control loop.
enum Inbound {
    /// An authenticated envelope and its arrival time.
    Up(Vec<u8>, Instant),
    /// A session the handshake thread established.
    Session {
        session: SessionId,
        role: Role,
        key: ring::hmac::Key,
    },
    /// A remote's liveliness token appeared (true) or vanished (false).
    Alive(SessionId, bool),
    /// The fluoroscopy relay captured a frame.
    Frame { plane: u8, id: u64, at: Instant },
}

/// What the control loop publishes.
#[derive(Debug, Clone, Copy)]
enum Outbound {
    Probe,
    State,
    /// A log line (printing can block on the stderr lock, so the loop does not print itself).
    Log,
}

/// One stop as the site saw it.
#[derive(Debug, Clone, Serialize)]
pub struct StopRecord {
    /// Site time of the stop, s.
    pub at_s: f64,
    /// The reason flags' names.
    pub cause: Vec<&'static str>,
    /// Time since the last accepted command, ms.
    pub since_last_command_ms: f64,
}

/// What the site did, written as JSON at exit (`--report`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct SiteReport {
    /// Control ticks run.
    pub ticks: u64,
    /// Commands accepted.
    pub accepted: u64,
    /// Commands refused, by reason name.
    pub rejected: HashMap<&'static str, u64>,
    /// Envelopes whose HMAC tag failed (altered or forged).
    pub bad_tags: u64,
    /// Envelopes for sessions the site does not know.
    pub unknown_sessions: u64,
    /// Envelopes that did not decode.
    pub malformed: u64,
    /// Hellos refused (bad certificate, role or signature).
    pub handshakes_refused: u64,
    /// TLS handshakes zenoh refused, observed from its WARN log lines.
    pub tls_refused: u64,
    /// Sessions established, by role.
    pub sessions: HashMap<&'static str, u64>,
    /// Inbound messages dropped because the loop's queue was full.
    pub inbound_dropped: u64,
    /// Outbound messages dropped because the publisher's queue was full.
    pub outbound_dropped: u64,
    /// Whether the control loop ran with real-time priority.
    pub realtime: bool,
    /// zenoh runtime threads at real-time priority at the end (they carry control and state;
    /// `gateway_remote::remote::ZenohPriority`).
    pub zenoh_threads_realtime: usize,
    /// Stops (entries into Stopping or Hold from Teleop).
    pub stops: Vec<StopRecord>,
    /// States visited, in order (consecutive duplicates collapsed).
    pub states: Vec<&'static str>,
    /// Control period statistics, µs.
    pub period_us: PeriodStats,
    /// Largest magnet displacement from the start pose, m.
    pub max_magnet_travel_m: f64,
    /// The recording (None: recording disabled).
    pub recording: Option<RecorderStats>,
    /// The fluoroscopy relay (None: no imaging).
    pub fluoro: Option<crate::relay::RelayStats>,
}

/// Period statistics of the control loop.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PeriodStats {
    /// Nominal period.
    pub nominal: f64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// A tracing layer that counts zenoh's WARN lines about refused TLS handshakes: zenoh does not
/// surface them to the application (zenoh #2712, #2720), only to its log.
pub struct TlsFailureLayer {
    counter: Arc<AtomicU64>,
}

impl TlsFailureLayer {
    /// A layer counting into `counter`.
    pub fn new(counter: Arc<AtomicU64>) -> Self {
        Self { counter }
    }
}

struct MessageVisitor(String);

impl tracing::field::Visit for MessageVisitor {
    fn record_debug(&mut self, _field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        use std::fmt::Write;
        let _ = write!(self.0, "{value:?} ");
    }
}

/// Fragments of zenoh/rustls messages that mean a peer's TLS handshake was refused.
const TLS_FAILURE_MARKERS: [&str; 6] = [
    "UnknownIssuer",
    "peer sent no certificates",
    "Expired",
    "BadCertificate",
    "certificate",
    "handshake",
];

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for TlsFailureLayer {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let meta = event.metadata();
        if *meta.level() > tracing::Level::WARN || !meta.target().starts_with("zenoh") {
            return;
        }
        let mut v = MessageVisitor(String::new());
        event.record(&mut v);
        if TLS_FAILURE_MARKERS.iter().any(|m| v.0.contains(m)) {
            self.counter.fetch_add(1, Ordering::Relaxed);
            eprintln!("site: refused a peer's TLS handshake: {}", v.0.trim());
        }
    }
}

fn reasons_names(r: Reason) -> Vec<&'static str> {
    r.names()
}

/// Make one supervisor call and record it with its result (the journal replay reads back).
fn call(sup: &mut Supervisor, rec: Option<&RecordHandle>, input: Input) -> Output {
    let output = journal::apply(sup, &input);
    if let Some(rec) = rec {
        let topic = input.topic();
        let at = input.at();
        rec.record(
            topic,
            at,
            Entry {
                input,
                output: output.clone(),
            },
        );
    }
    output
}

/// Record a supervisor event as `foxglove.Log` with the structured event attached.
fn record_event(rec: &RecordHandle, ev: &Event) {
    let (level, text) = match &ev.kind {
        EventKind::StateChanged { from, to, reason } => (
            match to {
                State::EStop | State::Fault => 4,
                State::Stopping | State::Hold => 3,
                _ => 2,
            },
            format!(
                "{} → {} ({})",
                from.name(),
                to.name(),
                reason.names().join(",")
            ),
        ),
        EventKind::Staff { action, result } => (
            if result.is_ok() { 2 } else { 3 },
            format!("staff {action:?}: {result:?}"),
        ),
        EventKind::LimitEngaged(l) => (3, format!("limit engaged: {}", l.names().join(","))),
        EventKind::EStopInput(p) => (if *p { 4 } else { 2 }, format!("e-stop input pressed={p}")),
        other => (2, format!("{other:?}")),
    };
    let at = ev.at;
    let value = foxglove_log(
        rec.log_time(at),
        level,
        "supervisor",
        &text,
        Some(journal::event_value(ev)),
    );
    rec.record(topics::SITE_EVENT, at, value);
}

/// Security records with a budget, so that a flood of forged packets cannot fill the
/// recorder's critical queue: at most `PER_SECOND` individual records per second, the rest
/// counted into the next one.
struct SecurityLog {
    window_start: Time,
    in_window: u32,
    suppressed: u64,
}

impl SecurityLog {
    const PER_SECOND: u32 = 20;

    fn new() -> Self {
        Self {
            window_start: Time::ZERO,
            in_window: 0,
            suppressed: 0,
        }
    }

    fn record(&mut self, rec: Option<&RecordHandle>, at: Time, kind: &str, detail: String) {
        let Some(rec) = rec else { return };
        if at.saturating_since(self.window_start) >= Duration::from_secs(1) {
            self.window_start = at;
            self.in_window = 0;
        }
        if self.in_window >= Self::PER_SECOND {
            self.suppressed += 1;
            return;
        }
        self.in_window += 1;
        let suppressed = std::mem::take(&mut self.suppressed);
        let text = if suppressed > 0 {
            format!("{kind}: {detail} (+{suppressed} similar not recorded individually)")
        } else {
            format!("{kind}: {detail}")
        };
        let value = foxglove_log(
            rec.log_time(at),
            3,
            "security",
            &text,
            Some(serde_json::json!({ "kind": kind, "suppressed_before": suppressed })),
        );
        rec.record(topics::SITE_SECURITY, at, value);
    }
}

/// `/tf`: the flange and magnet poses in the robot base frame, as `foxglove.FrameTransforms`.
fn poses(ns: u64, fk: &gateway_core::kinematics::ForwardKinematics) -> serde_json::Value {
    let tf = |child: &str, p: &nalgebra::Isometry3<f64>| {
        let (t, r) = (p.translation.vector, p.rotation);
        serde_json::json!({
            "timestamp": foxglove_time(ns),
            "parent_frame_id": "robot_base",
            "child_frame_id": child,
            "translation": {"x": t.x, "y": t.y, "z": t.z},
            "rotation": {"x": r.i, "y": r.j, "z": r.k, "w": r.w},
        })
    };
    serde_json::json!({ "transforms": [tf("flange", &fk.flange), tf("magnet", &fk.magnet)] })
}

/// Everything `run` needs besides the configuration.
pub struct SiteIo {
    /// The drivers.
    pub drivers: Drivers,
    /// Staff actions from the on-site panel.
    pub staff: Receiver<StaffAction>,
    /// Set to stop the loop.
    pub shutdown: Arc<AtomicBool>,
    /// X-ray on; staff pause and resume fluoroscopy through it (the panel's `x`).
    pub xray_on: Arc<AtomicBool>,
    /// Counter of TLS handshakes zenoh refused (fed by [`TlsFailureLayer`]).
    pub tls_refused: Arc<AtomicU64>,
    /// Print a status line to stderr every this often (None: quiet).
    pub status_every: Option<Duration>,
    /// Where to write the report at exit.
    pub report: Option<PathBuf>,
    /// The instant site time counts from (default: start-up).
    pub epoch: Option<Instant>,
    /// If set, for every accepted command the time from its `sent_at` to the end of the tick
    /// that first applied it, in ms — meaningful only when the remote's clock shares `epoch`
    /// (an in-process benchmark).
    pub apply_latency_ms: Option<Arc<std::sync::Mutex<Vec<f64>>>>,
}

/// Run the site until `shutdown` is set. Returns the report.
pub fn run(config: SiteConfig, io: SiteIo) -> anyhow::Result<SiteReport> {
    config.check_pki().map_err(|e| anyhow::anyhow!(e.0))?;
    let pki = &config.file.network.pki_dir;
    let files = TlsFiles::in_dir(pki, "site");
    let identity =
        certs::pki::load_identity(pki, "site").context("loading the site certificate")?;
    let signer = Arc::new(Signer::new(&identity).context("loading the site key")?);
    let ca_der = certs::pki::pem_to_der(
        &std::fs::read_to_string(&files.ca).with_context(|| files.ca.clone())?,
        "CERTIFICATE",
    )?;
    let zconfig = certs::zenoh_config::site(
        &files,
        &config.file.network.listen,
        config.file.network.lease_ms,
    );
    let zconfig = zenoh::Config::from_json5(&zconfig.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
    let z = zenoh::open(zconfig)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh open: {e}"))?;

    let (tx, rx) = sync_channel::<Inbound>(8192);
    let dropped = Arc::new(AtomicU64::new(0));
    let start = io.epoch.unwrap_or_else(Instant::now);
    let site_time =
        |i: Instant| Time::from_nanos(i.saturating_duration_since(start).as_nanos() as u64);
    let mut drivers = io.drivers;
    let q0 = drivers.arm.joints();
    let drives0 = (drivers.guidewire.position(), drivers.catheter.position());
    let rc = &config.file.record;
    let recorder = if rc.enabled {
        let path = recorder::new_path(&rc.dir, "site");
        let extra = serde_json::json!({
            "config_toml": config.source_toml,
            "arm_toml": config.arm_toml,
            "q0": q0.as_slice(),
            "drives0": [drives0.0, drives0.1],
            "version": env!("CARGO_PKG_VERSION"),
        });
        let options = RecorderOptions {
            chunk_period: Duration::from_millis(rc.chunk_ms),
            fsync: rc.fsync,
            ..Default::default()
        };
        let r = Recorder::start(
            &path,
            "site",
            &schema::SITE_CHANNELS,
            extra,
            signer.clone(),
            start,
            options,
        )
        .with_context(|| format!("starting the recording in {}", rc.dir.display()))?;
        eprintln!("site: recording to {}", r.path().display());
        Some(r)
    } else {
        None
    };
    let rec_handle = recorder.as_ref().map(Recorder::handle);
    let rec = rec_handle.as_ref();
    let mut pending_sent: Vec<i64> = Vec::new();

    let up_tx = tx.clone();
    let up_dropped = dropped.clone();
    let _up = z
        .declare_subscriber(keys::UP)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes().into_owned();
            if up_tx.try_send(Inbound::Up(bytes, Instant::now())).is_err() {
                up_dropped.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;

    let alive_tx = tx.clone();
    let _alive = z
        .liveliness()
        .declare_subscriber(format!("{}/*", keys::ALIVE_REMOTE_PREFIX))
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let Some(hex) = key.rsplit('/').next() else {
                return;
            };
            let Ok(id) = u64::from_str_radix(hex, 16) else {
                return;
            };
            let present = sample.kind() == zenoh::sample::SampleKind::Put;
            let _ = alive_tx.try_send(Inbound::Alive(SessionId(id), present));
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;

    let handshakes_refused = Arc::new(AtomicU64::new(0));
    let queryable = z
        .declare_queryable(keys::HANDSHAKE)
        .wait()
        .map_err(|e| anyhow::anyhow!("queryable: {e}"))?;
    let hs_signer = signer.clone();
    let hs_tx: SyncSender<Inbound> = tx.clone();
    let hs_refused = handshakes_refused.clone();
    let hs_shutdown = io.shutdown.clone();
    let hs_rec = rec_handle.clone();
    let hs_refused_log = move |detail: String| {
        eprintln!("site: refused a session handshake: {detail}");
        if let Some(rec) = &hs_rec {
            let at = Time::from_nanos(start.elapsed().as_nanos() as u64);
            let value = foxglove_log(
                rec.log_time(at),
                3,
                "security",
                &format!("handshake refused: {detail}"),
                Some(serde_json::json!({ "kind": "handshake_refused" })),
            );
            rec.record(topics::SITE_SECURITY, at, value);
        }
    };
    let handshake_thread =
        std::thread::Builder::new()
            .name("handshake".into())
            .spawn(move || {
                while !hs_shutdown.load(Ordering::Relaxed) {
                    let Ok(Some(query)) = queryable.recv_timeout(Duration::from_millis(100)) else {
                        continue;
                    };
                    let payload = query
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    let answer = match wire::decode_remote_to_site(&payload) {
                        Ok(RemoteToSite::Hello(hello)) => {
                            match session::new_session_id().and_then(|id| {
                                session::accept(
                                    &hs_signer,
                                    &hello,
                                    &ca_der,
                                    certs::identity::unix_now(),
                                    id,
                                )
                            }) {
                                Ok((accept, est))
                                    if matches!(est.peer.role, Role::Operator | Role::Observer) =>
                                {
                                    let _ = hs_tx.send(Inbound::Session {
                                        session: est.session,
                                        role: est.peer.role,
                                        key: est.key,
                                    });
                                    SiteToRemote::Accept(accept)
                                }
                                Ok((_, est)) => {
                                    hs_refused.fetch_add(1, Ordering::Relaxed);
                                    let why = format!(
                                        "role {} may not open a remote session",
                                        est.peer.role.common_name()
                                    );
                                    hs_refused_log(why.clone());
                                    SiteToRemote::Reject(why)
                                }
                                Err(e) => {
                                    hs_refused.fetch_add(1, Ordering::Relaxed);
                                    hs_refused_log(e.to_string());
                                    SiteToRemote::Reject(format!("handshake refused: {e}"))
                                }
                            }
                        }
                        _ => {
                            hs_refused.fetch_add(1, Ordering::Relaxed);
                            hs_refused_log("expected a Hello".into());
                            SiteToRemote::Reject("expected a Hello".into())
                        }
                    };
                    let _ = query
                        .reply(keys::HANDSHAKE, wire::encode_site_to_remote(&answer))
                        .wait();
                }
            })?;

    // Publications leave the control thread through a bounded queue: a zenoh put can wait on
    // locks shared with zenoh's own threads, and the real-time loop must never wait on them.
    let (out_tx, out_rx) = sync_channel::<(Outbound, Vec<u8>)>(256);
    let publish_shutdown = io.shutdown.clone();
    let publishers = {
        let probe_pub = z
            .declare_publisher(keys::PROBE)
            .priority(Priority::RealTime)
            .express(true)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("publisher: {e}"))?;
        let state_pub = z
            .declare_publisher(keys::STATE)
            .priority(Priority::InteractiveHigh)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("publisher: {e}"))?;
        std::thread::Builder::new()
            .name("publish".into())
            .spawn(move || {
                while !publish_shutdown.load(Ordering::Relaxed) {
                    let Ok((kind, bytes)) = out_rx.recv_timeout(Duration::from_millis(100)) else {
                        continue;
                    };
                    let publisher = match kind {
                        Outbound::Probe => &probe_pub,
                        Outbound::State => &state_pub,
                        Outbound::Log => {
                            eprintln!("{}", String::from_utf8_lossy(&bytes));
                            continue;
                        }
                    };
                    let _ = publisher.put(bytes).wait();
                }
            })?
    };
    let mut outbound_dropped = 0u64;
    let mut publish = |kind: Outbound, bytes: Vec<u8>| {
        if out_tx.try_send((kind, bytes)).is_err() {
            outbound_dropped += 1;
        }
    };
    let _token = z
        .liveliness()
        .declare_token(keys::ALIVE_SITE)
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;

    let settings = config.settings.clone();
    let period = settings.period;
    let dt = period.as_secs_f64();
    let mut sup = Supervisor::new(settings, config.arm.clone(), q0, drives0);
    let mut security = SecurityLog::new();
    let mut tls_seen = 0u64;
    let pose_every = Duration::from_secs_f64(1.0 / config.file.record.pose_rate_hz);
    let mut next_pose = Instant::now();
    let mut recorder_failed = false;
    let start_magnet = config.arm.forward(&config.start).magnet.translation.vector;
    let mut keys_by_session: HashMap<SessionId, (ring::hmac::Key, Role)> = HashMap::new();
    let mut probe_target: Option<SessionId> = None;
    let mut report = SiteReport {
        period_us: PeriodStats {
            nominal: dt * 1e6,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut last_accept: Option<Time> = None;
    let mut last_accepted_seq = 0u64;
    let mut periods: Vec<f64> = Vec::with_capacity(1 << 16);
    let mut last_tick: Option<Instant> = None;
    let mut last_tick_time = Time::ZERO;
    let state_every = ((1.0 / config.file.state.rate_hz) / dt).round().max(1.0) as u64;
    // The fluoroscopy relay runs on its own thread; the loop only learns of captures (for the
    // supervisor's frame log) and hands it the twin's input and the operator's shown frame.
    let twin = Arc::new(std::sync::Mutex::new(crate::drivers::TwinInput {
        q: q0,
        guidewire_m: drives0.0,
        catheter_m: drives0.1,
    }));
    let shown_pulses = Arc::new(AtomicU64::new(0));
    let mut newest_shown_pulse = 0u64;
    let rtt_ns = Arc::new(AtomicU64::new(0));
    let commands_accepted = Arc::new(AtomicU64::new(0));
    let relay = match drivers.fluoro.take() {
        Some(source) => {
            let frames_tx = tx.clone();
            let frames_dropped = dropped.clone();
            let listen = config.file.fluoro.video_addr(&config.file.network.listen)?;
            let link = gateway_remote::video::VideoServer::start(
                listen,
                &TlsFiles::in_dir(pki, "site"),
                io.tls_refused.clone(),
            )
            .with_context(|| format!("the fluoroscopy link on UDP {listen}"))?;
            Some(crate::relay::spawn(
                link,
                &config.file.fluoro,
                crate::relay::RelayIo {
                    source,
                    twin: twin.clone(),
                    xray_on: io.xray_on.clone(),
                    shown_pulses: shown_pulses.clone(),
                    rtt_ns: rtt_ns.clone(),
                    commands_accepted: commands_accepted.clone(),
                    on_capture: Box::new(move |plane, id, at| {
                        if frames_tx
                            .try_send(Inbound::Frame { plane, id, at })
                            .is_err()
                        {
                            frames_dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }),
                    shutdown: io.shutdown.clone(),
                    recorder: rec_handle.clone(),
                    epoch: start,
                },
            )?)
        }
        None => None,
    };
    let mut state_seq = 0u64;
    let mut next_status = Instant::now();
    let mut prev_state = sup.state();
    let mut next_tick = Instant::now();

    // SCHED_FIFO 50: on a loaded 2-core machine a normal-priority loop was seen to start the
    // TTL stop up to 30 ms late.
    let realtime = gateway_remote::remote::set_realtime_priority(50);
    report.realtime = realtime;
    let mut zenoh_priority = gateway_remote::remote::ZenohPriority::new(
        gateway_remote::remote::ZENOH_PRIORITY,
        realtime,
    );
    if !realtime {
        eprintln!("site: could not get real-time priority (SCHED_FIFO) for the control loop; running at normal priority");
    }
    while !io.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < next_tick {
            std::thread::sleep(next_tick - now);
        }
        next_tick += period;
        let tick_start = Instant::now();
        if let Some(prev) = last_tick {
            let us = (tick_start - prev).as_secs_f64() * 1e6;
            if us > 5_000.0 && std::env::var_os("SITE_DEBUG_PERIODS").is_some() {
                publish(
                    Outbound::Log,
                    format!("site: long period {us:.0} µs at tick {}", report.ticks).into_bytes(),
                );
            }
            periods.push(us);
        }
        last_tick = Some(tick_start);
        if tick_start > next_tick + period * 10 {
            next_tick = tick_start + period; // far behind (e.g. SIGSTOP): do not burst
        }

        loop {
            match rx.try_recv() {
                Ok(Inbound::Up(bytes, at)) => {
                    let at = site_time(at);
                    let Ok(session) = wire::envelope_session(&bytes) else {
                        report.malformed += 1;
                        security.record(rec, at, "malformed", format!("{} bytes", bytes.len()));
                        continue;
                    };
                    let Some((key, _)) = keys_by_session.get(&session) else {
                        report.unknown_sessions += 1;
                        security.record(rec, at, "unknown_session", format!("{:016x}", session.0));
                        continue;
                    };
                    if wire::verify_tag(key, &bytes).is_err() {
                        report.bad_tags += 1;
                        security.record(rec, at, "bad_tag", format!("session {:016x}", session.0));
                        continue;
                    }
                    match wire::decode_remote_to_site(&bytes) {
                        Ok(RemoteToSite::Authenticated(a)) => match a.body {
                            RemoteBody::Command(command) => {
                                let seq = command.seq;
                                let sent = command.sent_at.0;
                                let shown_id = command.shown_frame.map(|f| f.id);
                                let out = call(&mut sup, rec, Input::Command { at, command });
                                if let Output::Decision(Decision::Accepted { .. }) = out {
                                    last_accept = Some(at);
                                    last_accepted_seq = seq;
                                    commands_accepted.fetch_add(1, Ordering::Relaxed);
                                    let pulse = shown_id.map(gateway_core::fluoro::pulse_of);
                                    if let Some(p) = pulse.filter(|p| *p > newest_shown_pulse) {
                                        newest_shown_pulse = p;
                                        shown_pulses.fetch_add(1, Ordering::Relaxed);
                                    }
                                    if io.apply_latency_ms.is_some() {
                                        pending_sent.push(sent);
                                    }
                                }
                            }
                            RemoteBody::ProbeReply { id, t2, t3 } => {
                                let reply = ProbeReply { id, t2, t3 };
                                call(&mut sup, rec, Input::ProbeReply { at, reply });
                            }
                            RemoteBody::RequestAuthority => {
                                let session = a.session;
                                call(&mut sup, rec, Input::RequestAuthority { at, session });
                                probe_target = Some(a.session);
                            }
                            RemoteBody::Goodbye => {
                                call(
                                    &mut sup,
                                    rec,
                                    Input::Close {
                                        at,
                                        session: a.session,
                                    },
                                );
                                keys_by_session.remove(&a.session);
                            }
                        },
                        _ => {
                            report.malformed += 1;
                            security.record(
                                rec,
                                at,
                                "malformed",
                                "authenticated but undecodable".into(),
                            );
                        }
                    }
                }
                Ok(Inbound::Session { session, role, key }) => {
                    let now = site_time(Instant::now());
                    let sup_role = if role == Role::Operator {
                        supervisor::Role::Operator
                    } else {
                        supervisor::Role::Observer
                    };
                    call(
                        &mut sup,
                        rec,
                        Input::Session {
                            at: now,
                            session,
                            role: sup_role,
                        },
                    );
                    keys_by_session.insert(session, (key, role));
                    *report.sessions.entry(role.common_name()).or_default() += 1;
                    if role == Role::Operator {
                        probe_target = Some(session);
                    }
                }
                Ok(Inbound::Alive(session, false)) => {
                    let at = site_time(Instant::now());
                    call(&mut sup, rec, Input::Close { at, session });
                    keys_by_session.remove(&session);
                }
                Ok(Inbound::Alive(_, true)) => {}
                Ok(Inbound::Frame { plane, id, at }) => {
                    let at = site_time(at);
                    call(&mut sup, rec, Input::Frame { at, plane, id });
                }
                Err(TryRecvError::Empty) | Err(TryRecvError::Disconnected) => break,
            }
        }
        let now = site_time(Instant::now());
        while let Ok(action) = io.staff.try_recv() {
            if let Output::Action(Err(e)) = call(&mut sup, rec, Input::Staff { at: now, action }) {
                publish(
                    Outbound::Log,
                    format!("site: staff action {action:?} refused: {e}").into_bytes(),
                );
            }
        }
        let tls = io.tls_refused.load(Ordering::Relaxed);
        if tls != tls_seen {
            let detail = format!(
                "{} TLS handshake(s) refused by the transport",
                tls - tls_seen
            );
            security.record(rec, now, "tls_refused", detail);
            tls_seen = tls;
        }
        let measured = Measured {
            q: Some(drivers.arm.joints()),
            guidewire_current_a: drivers.guidewire.current(),
            catheter_current_a: drivers.catheter.current(),
            driver_fault: drivers.arm.fault(),
        };
        let estop_pressed = drivers.estop.pressed();
        let (out, probe) = journal::tick(&mut sup, now, estop_pressed, &measured);
        if let Some(rec) = rec {
            let entry = Entry {
                input: Input::Tick {
                    at: now,
                    estop_pressed,
                    measured,
                },
                output: Output::Tick {
                    output: out.clone(),
                    probe,
                },
            };
            rec.record(topics::SITE_TICK, now, entry);
        }
        let prev_tick_time = std::mem::replace(&mut last_tick_time, now);
        drivers.arm.command(&out.setpoint, dt);
        if let Some(log) = &io.apply_latency_ms {
            let applied = start.elapsed().as_nanos() as i64;
            if let Ok(mut log) = log.lock() {
                log.extend(
                    pending_sent
                        .drain(..)
                        .map(|sent| (applied - sent) as f64 * 1e-6),
                );
            }
        }
        drivers
            .guidewire
            .command_velocity(out.setpoint.guidewire_velocity, dt);
        drivers
            .catheter
            .command_velocity(out.setpoint.catheter_velocity, dt);
        if let Ok(mut t) = twin.try_lock() {
            *t = crate::drivers::TwinInput {
                q: drivers.arm.joints(),
                guidewire_m: drivers.guidewire.position(),
                catheter_m: drivers.catheter.position(),
            };
        }
        report.ticks += 1;

        rtt_ns.store(
            out.status.rtt.map_or(0, |d| d.as_nanos().max(1) as u64),
            Ordering::Relaxed,
        );
        let state = out.status.state;
        if state != prev_state {
            if report.states.last() != Some(&state.name()) {
                report.states.push(state.name());
            }
            if prev_state == State::Teleop && matches!(state, State::Stopping | State::Hold) {
                let since =
                    last_accept.map_or(f64::NAN, |t| now.saturating_since(t).as_secs_f64() * 1e3);
                let tick_ms = now.saturating_since(prev_tick_time).as_secs_f64() * 1e3;
                publish(
                    Outbound::Log,
                    format!("site: stop after last command {since:.2} ms (this tick came {tick_ms:.2} ms after the previous)")
                        .into_bytes(),
                );
                report.stops.push(StopRecord {
                    at_s: now.as_secs_f64(),
                    cause: reasons_names(out.status.reasons),
                    since_last_command_ms: since,
                });
            }
            prev_state = state;
        }
        while let Some(ev) = sup.poll_event() {
            if let Some(rec) = rec {
                record_event(rec, &ev);
            }
            if let EventKind::StateChanged { from, to, reason } = ev.kind {
                publish(
                    Outbound::Log,
                    format!(
                        "site: {} → {} ({})",
                        from.name(),
                        to.name(),
                        reason.names().join(",")
                    )
                    .into_bytes(),
                );
            }
        }
        let fk = config.arm.forward(&out.setpoint.q);
        let travel = (fk.magnet.translation.vector - start_magnet).norm();
        report.max_magnet_travel_m = report.max_magnet_travel_m.max(travel);

        if let (Some(target), Some(p)) = (probe_target, probe) {
            let msg = SiteToRemote::Probe(wire::ProbeMsg {
                session: target,
                id: p.id,
                t1_ns: p.t1.as_nanos(),
            });
            publish(Outbound::Probe, wire::encode_site_to_remote(&msg));
        }
        if let Some(rec) = rec {
            if Instant::now() >= next_pose {
                next_pose += pose_every;
                rec.record_bulk(topics::TF, now, poses(rec.log_time(now), &fk));
            }
            if !recorder_failed && rec.health().failed.load(Ordering::Relaxed) {
                recorder_failed = true;
                let why = rec
                    .health()
                    .error
                    .lock()
                    .ok()
                    .and_then(|e| e.clone())
                    .unwrap_or_default();
                publish(
                    Outbound::Log,
                    format!("site: RECORDING STOPPED ({why}); control continues, tell staff")
                        .into_bytes(),
                );
            }
        }
        if report.ticks.is_multiple_of(state_every) {
            state_seq += 1;
            let s = &out.status;
            let axis = fk.magnet.rotation * nalgebra::Vector3::z();
            let msg = SiteToRemote::State(Box::new(SiteState {
                seq: state_seq,
                site_time_ns: now.as_nanos(),
                state: state as u8,
                authority: match s.authority {
                    supervisor::Authority::Remote(id) => Some(id),
                    supervisor::Authority::Staff => None,
                },
                reasons: s.reasons.bits(),
                limits: s.limits.bits(),
                speed_scale: s.speed_scale,
                latency_scale: s.latency_scale,
                view_scale: s.view_scale,
                rtt_ns: s.rtt.map(|d| d.as_nanos() as u64),
                view_age_ns: s.view_age.map(|d| d.as_nanos() as u64),
                q: std::array::from_fn(|i| s.q[i]),
                magnet_position: [
                    fk.magnet.translation.vector.x,
                    fk.magnet.translation.vector.y,
                    fk.magnet.translation.vector.z,
                ],
                magnet_axis: [axis.x, axis.y, axis.z],
                guidewire: [s.guidewire.0, s.guidewire.1],
                catheter: [s.catheter.0, s.catheter.1],
                target_field_t: s.target_field_t,
                clearance_m: s.clearance_m,
                condition_number: s.condition_number,
                last_accepted_seq,
                accepted: s.accepted,
                rejected: s.rejected.0,
            }));
            publish(Outbound::State, wire::encode_site_to_remote(&msg));
        }
        // After the tick's work: zenoh workers started since the last look become real-time.
        zenoh_priority.poll(Instant::now());
        if let Some(every) = io.status_every {
            if Instant::now() >= next_status {
                next_status += every;
                let s = &out.status;
                publish(Outbound::Log, format!(
                    "site: {:<12} scale {:.2} rtt {:>6} view {:>6} clearance {:5.1} mm field {:5.1} mT accepted {} refused {} [{}]",
                    state.name(),
                    s.speed_scale,
                    s.rtt.map_or("-".into(), |d| format!("{:.1}ms", d.as_secs_f64() * 1e3)),
                    s.view_age.map_or("-".into(), |d| format!("{:.0}ms", d.as_secs_f64() * 1e3)),
                    s.clearance_m * 1e3,
                    s.target_field_t * 1e3,
                    s.accepted,
                    s.rejected.total(),
                    s.reasons.names().join(",")
                ).into_bytes());
            }
        }
    }

    let _ = handshake_thread.join();
    let _ = publishers.join();
    report.fluoro = relay.and_then(|r| r.join().ok());
    report.recording = recorder.map(Recorder::finish);
    report.outbound_dropped = outbound_dropped;
    report.accepted = sup.accepted();
    for r in supervisor::Rejection::ALL {
        report.rejected.insert(r.name(), sup.rejected().get(r));
    }
    report.handshakes_refused = handshakes_refused.load(Ordering::Relaxed);
    report.tls_refused = io.tls_refused.load(Ordering::Relaxed);
    report.zenoh_threads_realtime = zenoh_priority.raised;
    report.inbound_dropped = dropped.load(Ordering::Relaxed);
    periods.sort_by(f64::total_cmp);
    if !periods.is_empty() {
        let pick = |p: f64| periods[((periods.len() - 1) as f64 * p).round() as usize];
        report.period_us.p50 = pick(0.5);
        report.period_us.p99 = pick(0.99);
        report.period_us.max = periods[periods.len() - 1];
    }
    if let Some(path) = &io.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| path.display().to_string())?;
    }
    let _ = z.close().wait();
    Ok(report)
}
