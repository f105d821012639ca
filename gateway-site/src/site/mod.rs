//! The site gateway's shell: zenoh on QUIC with mutual TLS around the sans-IO core.
//!
//! Threads: the **control loop** ([`control::ControlLoop`], fixed rate, owns the session gate,
//! the supervisor and the drivers), the **handshake** thread ([`handshake`]: verifies Hellos and
//! asks the loop to admit them), the **publisher** ([`publish`]) and zenoh's own. Zenoh callbacks
//! only stamp the arrival time and hand bytes to a bounded channel; every decision — admission,
//! the envelope check, the command, the probe's target — is made by core in the control loop
//! and journaled.
//!
//! | module | what |
//! |---|---|
//! | [`control`] | the control loop, step by step: drain inbound, staff input, tick, apply, publish, record |
//! | [`handshake`] | the Hello queryable's thread |
//! | [`proctor`] | teleproctoring: the proctor queue, relayed chat and drawings, their recording |
//! | [`publish`] | the bounded queue to the publishing thread |
//! | [`records`] | events, security records and poses for the recording |
//! | [`report`] | the JSON report, and the layer counting refused TLS handshakes |
//! | [`staff`] | the loop's end of the staff panel page: taps in, alarms and the panel's state out |

pub mod control;
pub mod handshake;
pub mod proctor;
pub mod publish;
pub mod records;
pub mod report;
pub mod scene;
pub mod staff;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use zenoh::Wait;

use certs::session::Signer;
use certs::{Role, TlsFiles};
use gateway_core::gate::{HelloStamp, Refusal, SessionKey};
use gateway_core::protocol::keys;
use gateway_core::protocol::SessionId;
use gateway_core::record::schema;
use gateway_core::supervisor::StaffAction;
use gateway_link::recorder::{self, Recorder, RecorderOptions};
use gateway_link::EpochClock;

pub use report::{PeriodStats, SiteReport, StopRecord, TlsFailureLayer};

use crate::config::SiteConfig;
use crate::drivers::Drivers;

/// What the zenoh side, the handshake thread and the relay hand to the control loop.
pub enum Inbound {
    /// An envelope on the command key and its arrival time.
    Up(Vec<u8>, Instant),
    /// A verified Hello: the gate admits or refuses it and answers on `reply`.
    Hello {
        /// The session id the handshake assigned.
        session: SessionId,
        /// The role the verified certificate carries.
        role: Role,
        /// The derived session key (remote → site).
        key: SessionKey,
        /// The site → remote key (state and probes are sealed with it).
        down_key: SessionKey,
        /// The Hello's digest and times, for the gate's freshness and replay check.
        hello: HelloStamp,
        /// Where the gate's answer goes.
        reply: SyncSender<Result<(), Refusal>>,
    },
    /// A remote's liveliness token appeared (true) or vanished (false).
    Alive(SessionId, bool),
    /// The fluoroscopy relay captured a frame.
    Frame {
        /// Plane.
        plane: u8,
        /// Frame id.
        id: u64,
        /// Capture instant.
        at: Instant,
    },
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
    for (branch, plan) in &config.branch_plans {
        match plan {
            Ok(i) => eprintln!("site: planned pose {i}: steer into {branch}"),
            Err(why) => eprintln!("site: no planned pose for {branch}: {why}"),
        }
    }
    let pki = &config.file.network.pki_dir;
    let files = TlsFiles::in_dir(pki, "site");
    let identity =
        certs::pki::load_identity(pki, "site").context("loading the site certificate")?;
    let signer = Arc::new(Signer::new(&identity).context("loading the site key")?);
    let ca_der = certs::pki::pem_to_der(
        &std::fs::read_to_string(&files.ca).with_context(|| files.ca.clone())?,
        "CERTIFICATE",
    )?;
    // The site's key space, `tsg/<name>/…`, from its certificate (issue #18): the consoles
    // derive the same name from the certificate of the Accept they verify.
    let space = certs::identity::site_key_name(signer.cert_der())
        .map_err(anyhow::Error::from)
        .and_then(|name| Ok(keys::SiteKeys::new(&name)?))
        .context("the site certificate's key name")?;
    eprintln!(
        "site: key space {}/ (answers handshakes for {})",
        space.handshake().trim_end_matches("/handshake"),
        signer.names().join(", ")
    );
    let network = &config.file.network;
    if !network.connect.is_empty() {
        // The site dials its routers (issue #18) with its own certificate: a router's TLS
        // refuses a client certificate without the ClientAuth usage, and would refuse it on
        // every retry, silently, for the whole run.
        certs::verify_peer(
            signer.cert_der(),
            &ca_der,
            certs::identity::unix_now(),
            certs::identity::Usage::Client,
        )
        .context(
            "network.connect: the site dials routers, so its certificate must be a client's too \
             (ClientAuth); issue it again with `certs issue --role site` (site certificates \
             issued before the site could dial out are servers only)",
        )?;
        eprintln!(
            "site: dialling {} (and again whenever a link drops)",
            network.connect.join(", ")
        );
    }
    let (listen, connect) = if network.datagrams {
        use gateway_link::zenoh_config::with_datagrams;
        (
            with_datagrams(&network.listen),
            with_datagrams(&network.connect),
        )
    } else {
        (network.listen.clone(), network.connect.clone())
    };
    let zconfig =
        gateway_link::zenoh_config::site(&files, &listen, &connect, network.lease_ms, &space);
    let zconfig = zenoh::Config::from_json5(&zconfig.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
    let z = zenoh::open(zconfig)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh open: {e}"))?;

    let clock = EpochClock::new(io.epoch.unwrap_or_else(Instant::now));
    // The live Foxglove socket (issue #16), if on: fed by the recorder with what it writes.
    let live = config.file.foxglove.enabled.then(|| {
        gateway_link::foxglove::Live::new(
            &schema::SITE_CHANNELS,
            &[gateway_core::record::topics::ROBOT_DESCRIPTION],
        )
    });
    let recorder = start_recorder(&config, &io.drivers, signer.clone(), clock, live.clone())?;
    let rec = recorder.as_ref().map(Recorder::handle);
    let foxglove_url = match &live {
        Some(live) => Some(start_foxglove(&config, live.clone(), &io)?),
        None => None,
    };
    // The arm's URDF, once, so a viewer of the recording has the robot its /tf moves.
    if let Some(rec) = &rec {
        let urdf = gateway_core::kinematics::urdf::urdf(&config.arm);
        rec.record(
            gateway_core::record::topics::ROBOT_DESCRIPTION,
            gateway_core::time::Time::ZERO,
            serde_json::json!({ "data": urdf }),
        );
    }

    let (tx, rx) = sync_channel::<Inbound>(8192);
    let dropped = Arc::new(AtomicU64::new(0));
    let up_tx = tx.clone();
    let up_dropped = dropped.clone();
    let _up = z
        .declare_subscriber(space.up())
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes().into_owned();
            if up_tx.try_send(Inbound::Up(bytes, Instant::now())).is_err() {
                up_dropped.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
    // Chat and telestration: a queue of their own, so a drawing proctor never crowds out the
    // operator's commands (issue #15).
    let (proctor_tx, proctor_rx) = sync_channel::<(Vec<u8>, Instant)>(proctor::QUEUE);
    let proctor_dropped = Arc::new(AtomicU64::new(0));
    let proctor_drops = proctor_dropped.clone();
    let _proctor = z
        .declare_subscriber(space.proctor_up())
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes().into_owned();
            if proctor_tx.try_send((bytes, Instant::now())).is_err() {
                proctor_drops.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
    let alive_tx = tx.clone();
    let alive_dropped = dropped.clone();
    let _alive = z
        .liveliness()
        .declare_subscriber(space.alive_remotes())
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let Some(id) = key
                .rsplit('/')
                .next()
                .and_then(|hex| u64::from_str_radix(hex, 16).ok())
            else {
                return;
            };
            let present = sample.kind() == zenoh::sample::SampleKind::Put;
            // Counted with the other inbound drops, never lost silently (issue #13).
            if alive_tx
                .try_send(Inbound::Alive(SessionId(id), present))
                .is_err()
            {
                alive_dropped.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;

    // This run's key: everything published on `down/**` is encrypted under it, and only the
    // Accepts carry it (issue #13, `gateway_core::secret`).
    let run_key = Arc::new(crate::relay::random_run_key()?);
    // Every frame once on zenoh, encrypted and signed, for the consoles whose video comes
    // through the routers (issue #18); below everything else at a router, dropped rather than
    // queued.
    let fanout = if config.file.fluoro.enabled && config.file.fluoro.fanout {
        Some(crate::relay::Fanout {
            publisher: z
                .declare_publisher(space.fluoro())
                .priority(zenoh::qos::Priority::DataLow)
                .congestion_control(zenoh::qos::CongestionControl::Drop)
                .wait()
                .map_err(|e| anyhow::anyhow!("publisher: {e}"))?,
            signer: signer.clone(),
            key_name: space.name().to_string(),
            run_key: run_key.clone(),
            rng: ring::rand::SystemRandom::new(),
        })
    } else {
        None
    };
    // What the site signs once for every observer is of this run's stream, which every Accept
    // names (`protocol::signed`): a router cannot replay another run's.
    let signed_stream = crate::relay::random_stream();
    let handshakes_refused = Arc::new(AtomicU64::new(0));
    let handshakes_dropped = Arc::new(AtomicU64::new(0));
    let handshake_thread = handshake::spawn(
        &z,
        handshake::Handshakes {
            signer: signer.clone(),
            ca_der,
            tx: tx.clone(),
            refused: handshakes_refused.clone(),
            dropped: handshakes_dropped.clone(),
            recorder: rec.clone(),
            clock,
            shutdown: io.shutdown.clone(),
            signed_stream,
            run_key: run_key.clone(),
        },
    )?;
    let (publisher, publisher_thread) = publish::spawn(
        &z,
        &space,
        signer.clone(),
        run_key.clone(),
        io.shutdown.clone(),
    )?;
    let _token = z
        .liveliness()
        .declare_token(space.alive_site())
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;

    let report_to = io.report.clone();
    let (panel, panel_url) = start_panel(&config, &io, &identity)?;
    // OpenIGTLink for 3D Slicer and PLUS (issue #16), if on: read-only.
    let igtl = if config.file.igtl.enabled {
        let feed = Arc::new(gateway_link::igtl::Feed::default());
        let server = gateway_link::igtl::serve(
            &config.file.igtl.serve_options(),
            feed.clone(),
            io.shutdown.clone(),
        )
        .with_context(|| {
            format!(
                "serving OpenIGTLink on {} (igtl.listen)",
                config.file.igtl.listen
            )
        })?;
        eprintln!(
            "site: OpenIGTLink (3D Slicer, PLUS) at {} (read-only: FluoroA, FluoroB, MagnetToRobotBase, TipToRobotBase, Supervisor)",
            server.addr
        );
        Some((feed, server))
    } else {
        None
    };
    let mut control = control::ControlLoop::new(
        &config,
        io,
        control::Wiring {
            inbound: rx,
            frames: tx,
            inbound_dropped: dropped,
            publisher,
            recorder: rec,
            clock,
            panel,
            proctor: proctor_rx,
            proctor_dropped,
            igtl: igtl.as_ref().map(|(feed, _)| feed.clone()),
            fanout,
            signed_stream,
            sealer: gateway_core::secret::Sealer::new(&run_key, space.name()),
        },
    )?;
    control.run();
    let _ = handshake_thread.join();
    let _ = publisher_thread.join();
    let told = control.recorder_failure_told();
    let mut report = control.finish();
    report.recording = recorder.map(Recorder::finish);
    // Writing can also fail in the last flush, after the loop: staff are told then too (the
    // consoles' publisher has stopped, so on the site's own terminal).
    if let Some(why) = report.recording.as_ref().and_then(|r| r.error.as_ref()) {
        if !told {
            eprintln!("site: RECORDING STOPPED ({why}) while closing the file; tell staff");
        }
    }
    report.handshakes_refused += handshakes_refused.load(Ordering::Relaxed);
    report.handshakes_dropped = handshakes_dropped.load(Ordering::Relaxed);
    report.panel_url = panel_url;
    if let Some((_, server)) = igtl {
        report.igtl_url = Some(format!("igtl://{}", server.addr));
        report.igtl = Some(server.finish());
    }
    report.foxglove = live.map(|l| l.report());
    report.foxglove_url = foxglove_url;
    if let Some(path) = &report_to {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| path.display().to_string())?;
    }
    let _ = z.close().wait();
    Ok(report)
}

/// Serve the staff panel page (if enabled) and print its address; the loop's end of it.
fn start_panel(
    config: &SiteConfig,
    io: &SiteIo,
    identity: &certs::Identity,
) -> anyhow::Result<(Option<staff::StaffPanel>, Option<String>)> {
    let pc = &config.file.panel;
    if !pc.enabled {
        return Ok((None, None));
    }
    let (tx, rx) = sync_channel(64);
    let shared = crate::panel::web::PanelShared::new(tx);
    let site_files = TlsFiles::in_dir(&config.file.network.pki_dir, "site");
    let https = if pc.https {
        let names = certs::identity::network_names(&identity.cert_der()?)?;
        let tls = gateway_link::http::Https::new(&site_files)
            .context("the staff panel's HTTPS (the site's certificate)")?;
        Some((tls, names))
    } else {
        None
    };
    let serving = crate::panel::web::Serving { https };
    let bound =
        crate::panel::web::serve(pc.listen, shared.clone(), serving, io.shutdown.clone())
            .with_context(|| format!("serving the staff panel on {} (panel.listen)", pc.listen))?;
    let url = format!("{}://{bound}/", if pc.https { "https" } else { "http" });
    eprintln!("site: staff panel at {url}");
    // The panel warns before the site's certificate or its CA ends.
    let ca = certs::pki::pem_to_der(
        &std::fs::read_to_string(&site_files.ca).unwrap_or_default(),
        "CERTIFICATE",
    )
    .ok();
    let end = [identity.cert_der().ok(), ca]
        .into_iter()
        .flatten()
        .filter_map(|der| certs::identity::not_after_unix(&der).ok())
        .min();
    let panel = staff::StaffPanel::new(rx, shared, io.xray_on.clone(), end, config.settings.period);
    Ok((Some(panel), Some(url)))
}

/// Serve the live Foxglove socket and print its address.
fn start_foxglove(
    config: &SiteConfig,
    live: Arc<gateway_link::foxglove::Live>,
    io: &SiteIo,
) -> anyhow::Result<String> {
    let fc = &config.file.foxglove;
    let options = gateway_link::foxglove::ServeOptions {
        listen: fc.listen,
        origins: fc.origins.clone(),
        max_clients: fc.max_clients,
        name: "telesurgery gateway site (read-only)".into(),
    };
    let bound = gateway_link::foxglove::serve(options, live, io.shutdown.clone())
        .with_context(|| format!("serving Foxglove on {} (foxglove.listen)", fc.listen))?;
    let url = format!("ws://{bound}/");
    eprintln!("site: Foxglove WebSocket at {url} (read-only: the recording's channels, live)");
    Ok(url)
}

/// Start the site's recording (if enabled), with what a replay needs in its header.
fn start_recorder(
    config: &SiteConfig,
    drivers: &Drivers,
    signer: Arc<Signer>,
    clock: EpochClock,
    live: Option<Arc<gateway_link::foxglove::Live>>,
) -> anyhow::Result<Option<Recorder>> {
    let rc = &config.file.record;
    if !rc.enabled {
        return Ok(None);
    }
    let q0 = drivers.arm.joints();
    let path = recorder::new_path(&rc.dir, "site");
    let extra = serde_json::json!({
        "config_toml": config.source_toml,
        "arm_toml": config.arm_toml,
        "q0": q0.as_slice(),
        "drives0": [drivers.guidewire.position(), drivers.catheter.position()],
        "version": env!("CARGO_PKG_VERSION"),
    });
    let options = RecorderOptions {
        chunk_period: Duration::from_millis(rc.chunk_ms),
        fsync: rc.fsync,
        live,
        ..Default::default()
    };
    let r = Recorder::start(
        &path,
        "site",
        &schema::SITE_CHANNELS,
        extra,
        signer,
        clock.epoch(),
        options,
    )
    .with_context(|| format!("starting the recording in {}", rc.dir.display()))?;
    eprintln!("site: recording to {}", r.path().display());
    Ok(Some(r))
}
