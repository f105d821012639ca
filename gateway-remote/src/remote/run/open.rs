//! Opening the command loop: the session, the site's feeds and the probe replies, the
//! recorder, the video, OpenIGTLink, the pages and the proctor relay.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use zenoh::Wait;

use certs::Role;
use gateway_core::latency::{ChannelStats, LinkWindow};
use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::wire::{
    self, Authenticated, RemoteBody, RemoteToSite, SiteState, SiteToRemote,
};
use gateway_core::protocol::SessionId;
use gateway_core::record::{schema, topics};
use gateway_core::session_watch::SessionWatch;
use gateway_core::time::{RemoteTime, Time};
use gateway_link::recorder::{self, RecordHandle, Recorder, RecorderOptions};
use gateway_link::rt::{set_realtime_priority, RealtimeGuard, ZenohPriority, ZENOH_PRIORITY};
use gateway_link::stats::Distribution;
use gateway_link::video::VideoClient;
use gateway_link::EpochClock;

use super::proctoring::relay_proctoring;
use super::CommandLoop;
use crate::input::InputSource;
use crate::remote::downlink::Downlink;
use crate::remote::fanout::RouterVideo;
use crate::remote::igtl::{igtl_frame, IGTL_MAX_CLIENTS, IGTL_RATE_HZ};
use crate::remote::session::{
    alive_token, connect, proctor_publisher, Connected, ConsoleIdentity, Current,
};
use crate::remote::status::LiveVerdict;
use crate::remote::views::{site_views, SiteViews};
use crate::remote::{RemoteConfig, RemoteReport, RemoteSettings};
use crate::viewer::FrameSink;

/// The console's clocks: its own, counting from the epoch (the recording, the link's
/// statistics), and the one its commands and probe replies carry (the same, plus the step or
/// drift the harness injects in its builds).
#[derive(Debug, Clone, Copy)]
pub(super) struct Clocks {
    pub(super) clock: EpochClock,
    #[cfg(feature = "fault-injection")]
    epoch: Instant,
    #[cfg(feature = "fault-injection")]
    step: Option<(Duration, i64)>,
    #[cfg(feature = "fault-injection")]
    drift_ppm: f64,
}

impl Clocks {
    #[cfg_attr(not(feature = "fault-injection"), allow(unused_variables))]
    fn new(epoch: Instant, config: &RemoteSettings) -> Self {
        Self {
            clock: EpochClock::new(epoch),
            #[cfg(feature = "fault-injection")]
            epoch,
            #[cfg(feature = "fault-injection")]
            step: config.faults.clock_step,
            #[cfg(feature = "fault-injection")]
            drift_ppm: config.faults.clock_drift_ppm,
        }
    }

    /// The time this console's messages carry.
    pub(super) fn remote_now(&self) -> RemoteTime {
        let ns = self.clock.signed_nanos(Instant::now());
        #[cfg(feature = "fault-injection")]
        let ns = ns
            + (ns as f64 * self.drift_ppm * 1e-6) as i64
            + self.step.map_or(
                0,
                |(at, step)| {
                    if self.epoch.elapsed() >= at {
                        step
                    } else {
                        0
                    }
                },
            );
        RemoteTime(ns)
    }

    /// This console's own time.
    pub(super) fn local(&self) -> Time {
        self.clock.now()
    }
}

/// What the site tells this console, as its subscribers keep it: the newest state, the counts
/// and the state stream's loss and jitter.
pub(super) struct FromSiteFeeds {
    pub(super) latest: Arc<Mutex<Option<(SiteState, Instant)>>>,
    pub(super) received: Arc<AtomicU64>,
    pub(super) arrivals: Arc<Mutex<crate::remote::Arrivals>>,
    /// When each relayed proctor message came (the report's `relayed_arrivals`).
    pub(super) relayed: Arc<Mutex<crate::remote::Arrivals>>,
    /// When each pointer this console sent by itself went (the report's `pointers_sent`).
    pub(super) pointed: Arc<Mutex<crate::remote::Arrivals>>,
    /// The site's states as a sequence-numbered stream: loss and RFC 3550 jitter on the way
    /// down.
    pub(super) stream: Arc<Mutex<ChannelStats>>,
    pub(super) views: SiteViews,
    pub(super) probes_answered: Arc<AtomicU64>,
    /// The site's liveliness: when its token goes away the transport was lost for longer than
    /// the lease, and the site has closed this session; a fresh handshake is needed to go on.
    pub(super) site_lost: Arc<AtomicBool>,
    pub(super) _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl CommandLoop {
    /// Connect and hand-shake, then open everything the loop needs: the site's feeds, the
    /// recorder, the probe replies, the video, OpenIGTLink, the pages, the proctor relay; last,
    /// the loop's real-time priority (on this thread only, after the helpers are spawned).
    pub(super) fn open(
        config: RemoteConfig,
        input: Box<dyn InputSource>,
        shutdown: Arc<AtomicBool>,
    ) -> anyhow::Result<Self> {
        let period = config.period();
        let video_addr = config.video_addr;
        // The Hello names the site this console is for (by default the host it dials, a name
        // in the site's certificate, as its TLS checks): a Hello for one site opens nothing at
        // another.
        let site_name = config.site_name.clone();
        let config = config.settings;
        let Connected {
            identity,
            z,
            established: first,
            space,
            handshake_time,
        } = connect(&config, &site_name)?;
        let session = first.session;
        let current = Arc::new(RwLock::new(Current::of(&first, &space)));
        let downlink = Downlink::new(current.clone());
        let token = Some(alive_token(&z, &space, session)?);
        let up = Arc::new(gateway_link::zenoh_config::control_publisher(
            &z,
            space.up(),
        )?);
        let commands = gateway_link::zenoh_config::command_publisher(&z, space.up())?;
        let start = Instant::now();
        let epoch = config.epoch.unwrap_or(start);
        let clocks = Clocks::new(epoch, &config);
        let recorder = match &config.record_dir {
            Some(dir) => Some(start_recorder(dir, &config, session, &identity, epoch)?),
            None => None,
        };
        let rec = recorder.as_ref().map(Recorder::handle);
        let sink = FrameSink::with_local_clock(clocks.clock);
        let mut site = subscribe_to_site(
            &z,
            &space,
            identity.role,
            &downlink,
            &sink,
            rec.clone(),
            clocks,
        )?;
        let probes = spawn_probe_replies(
            &z,
            &space,
            &downlink,
            &up,
            &current,
            rec.clone(),
            clocks,
            &site,
        )?;
        site._subscribers.push(probes);
        let mut report = RemoteReport {
            session: format!("{:016x}", session.0),
            ..Default::default()
        };
        // The fluoroscopy: the site's video link, or its signed frames through the routers.
        let (video, video_routers) = match video_addr {
            Some(addr) => (
                Some(
                    VideoClient::start(addr, &identity.files, Arc::new(sink.clone()))
                        .with_context(|| format!("the video link to {addr}"))?,
                ),
                None,
            ),
            None => (
                None,
                Some(RouterVideo::start(
                    &z,
                    &space,
                    current.clone(),
                    site.views.scene.clone(),
                    Arc::new(sink.clone()),
                )?),
            ),
        };
        let decoder_stop = Arc::new(AtomicBool::new(false));
        // OpenIGTLink for a Slicer on this machine (issue #16): the frames as this console
        // shows them, placed by the site's C-arm geometry (its scene), and the poses and state.
        let igtl = match config.igtl {
            Some(listen) => {
                let feed = Arc::new(gateway_link::igtl::Feed::default());
                let options = gateway_link::igtl::ServeOptions {
                    listen,
                    rate_hz: IGTL_RATE_HZ,
                    max_clients: IGTL_MAX_CLIENTS,
                };
                let server = gateway_link::igtl::serve(&options, feed.clone(), shutdown.clone())
                    .with_context(|| format!("serving OpenIGTLink on {listen} (--igtl)"))?;
                report.igtl_url = Some(format!("igtl://{}", server.addr));
                if config.status_every.is_some() {
                    eprintln!("remote: OpenIGTLink at igtl://{}", server.addr);
                }
                Some((feed, server))
            }
            None => None,
        };
        let decoder = {
            let rec = rec.clone();
            let igtl_frames = igtl
                .as_ref()
                .map(|(feed, _)| (feed.clone(), site.views.scene.clone()));
            let clock = clocks.clock;
            let local_ns = move |i: Instant| clock.at(i).as_nanos();
            sink.spawn_decoder(decoder_stop.clone(), local_ns, move |f| {
                if let Some((feed, scene)) = igtl_frames.as_ref().filter(|(feed, _)| feed.wanted())
                {
                    igtl_frame(feed, scene, f);
                }
                if let Some(rec) = &rec {
                    let value = serde_json::json!({
                        "plane": f.header.plane,
                        "id": f.header.id,
                        "kind": f.header.kind,
                        "bytes": f.pixels.len(),
                        "age_ms": f.age_ms,
                    });
                    rec.record_bulk(topics::REMOTE_FRAME, clock.now(), value);
                }
            })?
        };
        let console = input.console();
        if let Some(c) = &console {
            // An observer's console page shows no controls, and nothing it sends moves
            // anything.
            c.set_read_only(identity.role != Role::Operator);
            if config.viewer.is_none() {
                bail!("the console input needs the viewer (drop --no-viewer)");
            }
        }
        if let Some(addr) = config.viewer {
            match crate::viewer::serve(addr, sink.clone(), console.clone(), decoder_stop.clone()) {
                Ok(bound) => {
                    report.viewer = Some(format!("http://{bound}/"));
                    if config.status_every.is_some() {
                        eprintln!("remote: fluoroscopy viewer at http://{bound}/");
                    }
                }
                Err(e) if console.is_some() => {
                    bail!("the console page cannot be served on {addr}: {e}")
                }
                Err(e) => eprintln!("remote: no viewer on {addr}: {e}"),
            }
        }
        let relayed = relay_proctoring(
            &z,
            &space,
            identity.role,
            &downlink,
            &current,
            console.as_ref(),
            (&site, config.point_every),
        )?;
        let beat_up = proctor_publisher(&z, &space)?;
        let realtime = set_realtime_priority(40);
        if !realtime && config.status_every.is_some() {
            eprintln!(
                "remote: no real-time priority for the command loop; running at normal priority"
            );
        }
        report.sessions_established = 1;
        let now = Instant::now();
        let asking = identity.role == Role::Operator && config.ask_for_authority;
        let this = Self {
            period,
            site_name,
            shutdown,
            input,
            report,
            handshake_time,
            session,
            current,
            downlink,
            token,
            up,
            commands,
            beat_up,
            watch: SessionWatch::opened(clocks.clock.at(now)),
            not_for_session_seen: 0,
            reconnect: None,
            next_reconnect: now,
            start,
            clocks,
            next: now,
            realtime: RealtimeGuard(realtime),
            zenoh_priority: ZenohPriority::new(ZENOH_PRIORITY, realtime),
            site,
            sink,
            video,
            video_routers,
            decoder_stop,
            decoder,
            igtl,
            next_igtl_pose: now,
            console,
            relayed,
            link_window: LinkWindow::default(),
            live_verdict: LiveVerdict::new(handshake_time),
            next_console_status: now,
            next_status: now,
            forgeries: super::tell::RefusalNote::new(now),
            held_back: super::tell::RefusalNote::new(now),
            recorder,
            rec,
            asking,
            next_authority_request: now + Duration::from_secs(1),
            seq: 0,
            next_idle_command: now,
            sent_at: VecDeque::with_capacity(4096),
            last_acked: 0,
            rtts: Distribution::millis(),
            frames_seen: 0,
            last_frame: None,
            beat_seq: 0,
            next_beat: now,
            echo: gateway_core::echo::EchoRtt::new(),
            roster_timed: None,
            #[cfg(feature = "fault-injection")]
            replay: VecDeque::new(),
            z,
            space,
            identity,
            config,
        };
        this.log(
            2,
            format!("session {:016x} established with the site", session.0),
        );
        if this.asking {
            this.put(RemoteBody::RequestAuthority)?;
        }
        Ok(this)
    }
}

/// This console's recording, its session and settings in the header.
fn start_recorder(
    dir: &std::path::Path,
    config: &RemoteSettings,
    session: SessionId,
    identity: &ConsoleIdentity,
    epoch: Instant,
) -> anyhow::Result<Recorder> {
    let path = recorder::new_path(dir, "remote");
    let extra = serde_json::json!({
        "session": format!("{:016x}", session.0),
        "identity": config.identity,
        "connect": config.connect,
        "rate_hz": config.rate_hz,
        "role": identity.role.common_name(),
        "version": env!("CARGO_PKG_VERSION"),
    });
    let r = Recorder::start(
        &path,
        "remote",
        &schema::REMOTE_CHANNELS,
        extra,
        identity.signer.clone(),
        epoch,
        RecorderOptions::default(),
    )?;
    if config.status_every.is_some() {
        eprintln!("remote: recording to {}", r.path().display());
    }
    Ok(r)
}

/// Subscribe to what the site seals for this console: its liveliness, its states (counted,
/// timed as a stream, recorded, handed to the frame sink for the frames' ages), its scene and
/// participants list.
fn subscribe_to_site(
    z: &zenoh::Session,
    space: &SiteKeys,
    role: Role,
    downlink: &Downlink,
    sink: &FrameSink,
    rec: Option<RecordHandle>,
    clocks: Clocks,
) -> anyhow::Result<FromSiteFeeds> {
    let site_lost = Arc::new(AtomicBool::new(false));
    let site_alive = {
        let lost = site_lost.clone();
        z.liveliness()
            .declare_subscriber(space.alive_site())
            .callback(move |sample| {
                if sample.kind() == zenoh::sample::SampleKind::Delete {
                    lost.store(true, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?
    };
    let latest: Arc<Mutex<Option<(SiteState, Instant)>>> = Arc::new(Mutex::new(None));
    let received = Arc::new(AtomicU64::new(0));
    let arrivals = Arc::new(Mutex::new(crate::remote::Arrivals::default()));
    let stream = Arc::new(Mutex::new(ChannelStats::default()));
    let views = site_views(z, space, role, downlink)?;
    let states = {
        let (latest, count, arrivals, stream) = (
            latest.clone(),
            received.clone(),
            arrivals.clone(),
            stream.clone(),
        );
        let sink = sink.clone();
        let clock = clocks.clock;
        crate::remote::downlink::subscribe_states(z, space, role, downlink, move |s| {
            count.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut a) = arrivals.lock() {
                a.push(s.seq, gateway_link::clock::unix_nanos());
            }
            let now_ns = clock.at(Instant::now()).as_nanos();
            if let Ok(mut c) = stream.lock() {
                c.on_packet(s.seq, s.site_time_ns as i64, now_ns as i64);
            }
            sink.on_state(s.site_time_ns, now_ns, s.rtt_ns);
            if let Some(rec) = &rec {
                rec.record(topics::REMOTE_SITE_STATE, clock.now(), (*s).clone());
            }
            if let Ok(mut l) = latest.lock() {
                *l = Some((*s, Instant::now()));
            }
        })?
    };
    Ok(FromSiteFeeds {
        latest,
        received,
        arrivals,
        relayed: Arc::default(),
        pointed: Arc::default(),
        stream,
        views,
        probes_answered: Arc::new(AtomicU64::new(0)),
        site_lost,
        _subscribers: vec![site_alive, states],
    })
}

/// Probes answered at once from a dedicated thread (the subscriber's callback only stamps them
/// and hands them over), and only those the site sealed for this session (`Downlink::open`).
/// The subscriber returned lives as long as it is held, and the thread with it.
#[allow(clippy::too_many_arguments)]
fn spawn_probe_replies(
    z: &zenoh::Session,
    space: &SiteKeys,
    downlink: &Downlink,
    up: &Arc<zenoh::pubsub::Publisher<'static>>,
    current: &Arc<RwLock<Current>>,
    rec: Option<RecordHandle>,
    clocks: Clocks,
    site: &FromSiteFeeds,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let (probe_tx, probe_rx) = sync_channel::<(u64, RemoteTime)>(64);
    let probe_downlink = downlink.clone();
    let probes = z
        .declare_subscriber(space.probe())
        .callback(move |sample| {
            let t2 = clocks.remote_now();
            if let Some(SiteToRemote::Probe(p)) = probe_downlink.open(&sample.payload().to_bytes())
            {
                let _ = probe_tx.try_send((p.id, t2));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
    let (up, current, answered) = (up.clone(), current.clone(), site.probes_answered.clone());
    std::thread::spawn(move || {
        // Until the subscriber (returned) is dropped, and the sender with it.
        while let Ok((id, t2)) = probe_rx.recv() {
            let t3 = clocks.remote_now();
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
                rec.record(topics::REMOTE_LATENCY, clocks.local(), value);
            }
        }
    });
    Ok(probes)
}
