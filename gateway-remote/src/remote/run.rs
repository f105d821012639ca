//! The connection and the fixed-rate command loop: operator input → authenticated commands over
//! zenoh/QUIC with mutual TLS; probe replies; the status line.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use zenoh::Wait;

use certs::Role;
use gateway_core::console::AuthorityIntent;
use gateway_core::latency::{ChannelStats, LinkHealth, LinkWindow};
use gateway_core::preflight::{self, LiveJudge, LiveSample};
use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::remote_to_site::{ModeRequest, ShownFrame, TeleopCommand};
use gateway_core::protocol::wire::{
    self, Authenticated, RemoteBody, RemoteToSite, Roster, SiteScene, SiteState, SiteToRemote,
};
use gateway_core::record::{self, schema, topics};
use gateway_core::session_watch::SessionWatch;
use gateway_core::supervisor::{LinkPolicy, Reason, Settings, State};
use gateway_core::time::RemoteTime;
use gateway_link::recorder::{self, Recorder, RecorderOptions};
use gateway_link::rt::{set_realtime_priority, RealtimeGuard, ZenohPriority, ZENOH_PRIORITY};
use gateway_link::EpochClock;

use super::downlink::Downlink;
use super::session::{
    alive_token, connect, handshake, proctor_publisher, Connected, ConsoleIdentity, Current,
};
use super::{RemoteConfig, RemoteReport};
use crate::input::InputSource;

/// The newest of a site message, and when it came.
pub(crate) type Latest<T> = (Box<T>, Instant);

/// An observer console's beat period: 50 ms, twenty a second, half the site's `late`
/// threshold (`gateway_core::gate::heard::LATE_AFTER`, 100 ms), so that `late` means a beat
/// missed. At 100 ms, the threshold itself, a console beating on time (taken from a 200 Hz
/// loop, so 100–105 ms apart) showed `late` at the end of every period: seen in CI as an
/// observer's `late` in the participants list of an otherwise quiet run.
const BEAT_EVERY: Duration = Duration::from_millis(50);

fn state_name(code: u8) -> &'static str {
    State::from_code(code).map_or("?", State::name)
}

/// The link as the status line shows it: up only while authenticated state keeps coming;
/// forged messages arriving are a fault of their own, never a healthy link.
fn link_word(since_authentic: Duration, forged_now: bool) -> &'static str {
    match (
        since_authentic <= gateway_core::console::SITE_STATE_STALE_AFTER,
        forged_now,
    ) {
        (true, false) => "up",
        (true, true) => "up+FORGED",
        (false, true) => "UNAUTHENTICATED",
        (false, false) => "STALE",
    }
}

/// The link as the console page is told of it: core's windowed health, and whether forged or
/// altered site messages are arriving now.
#[derive(Debug, Clone, Copy)]
struct LinkNow {
    health: LinkHealth,
    forged_now: bool,
}

/// The pre-flight's verdict kept up on the console page (issue #17): [`LiveJudge`]'s figures
/// over the link window, judged by the policy the site publishes in its scene (else the
/// supervisor's defaults, and the page says so: [`preflight::judged_by`]).
struct LiveVerdict {
    judge: LiveJudge,
    /// The policy last judged by, and what core chose for it.
    by: Option<(Option<LinkPolicy>, preflight::JudgedBy)>,
}

impl LiveVerdict {
    fn new(handshake: Duration) -> Self {
        Self {
            judge: LiveJudge::new(handshake.as_secs_f64() * 1e3),
            by: None,
        }
    }

    fn update(
        &mut self,
        now: gateway_core::time::Time,
        sample: &LiveSample,
        published: Option<&LinkPolicy>,
    ) -> serde_json::Value {
        let measured = self.judge.observe(now, sample);
        let by = match self.by.take() {
            Some((p, by)) if p.as_ref() == published => (p, by),
            _ => {
                let defaults =
                    || Settings::default_for(&gateway_core::kinematics::ArmModel::default());
                let by = preflight::judged_by(published, defaults, "the supervisor's defaults");
                (published.cloned(), by)
            }
        };
        let verdict = preflight::judge(&measured, &by.1.settings);
        let value = serde_json::json!({
            "verdict": verdict.verdict,
            "reasons": verdict.reasons,
            "expected_speed_scale": verdict.expected_speed_scale,
            "judged_by": by.1.from,
            "rtt_from": self.judge.rtt_from(),
            "measured": measured,
        });
        self.by = Some(by);
        value
    }
}

/// What the console page is told every [`STATUS_EVERY`](crate::viewer::console::STATUS_EVERY):
/// the site's state and every reason in words, authority, the link, what this console sends.
/// The newest message of one kind the site sealed for this session on `key` (and when it came),
/// kept by a subscriber (returned: it lives as long as it is held).
#[allow(clippy::type_complexity)]
fn keep_latest<T: Send + 'static>(
    z: &zenoh::Session,
    key: String,
    downlink: &Downlink,
    pick: fn(SiteToRemote) -> Option<Box<T>>,
) -> anyhow::Result<(Arc<Mutex<Option<Latest<T>>>>, zenoh::pubsub::Subscriber<()>)> {
    let latest: Arc<Mutex<Option<Latest<T>>>> = Arc::new(Mutex::new(None));
    let subscriber = {
        let latest = latest.clone();
        let downlink = downlink.clone();
        z.declare_subscriber(key)
            .callback(move |sample| {
                if let Some(m) = downlink.open(&sample.payload().to_bytes()).and_then(pick) {
                    if let Ok(mut l) = latest.lock() {
                        *l = Some((m, Instant::now()));
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
    };
    Ok((latest, subscriber))
}

/// The newest scene and participants list the site sealed for this console, as they come.
pub(crate) struct SiteViews {
    /// The site's 3D scene (its arm, magnet, keep-out volumes, twin, and the policy for this
    /// link, issue #17), for the console's 3D view.
    pub(crate) scene: Arc<Mutex<Option<Latest<SiteScene>>>>,
    /// Who is connected with their link health (issue #15), for the participants list.
    pub(crate) roster: Arc<Mutex<Option<Latest<Roster>>>>,
    _subscribers: [zenoh::pubsub::Subscriber<()>; 2],
}

/// Subscribe to the site's scene and participants list ([`SiteViews`]).
pub(crate) fn site_views(
    z: &zenoh::Session,
    space: &gateway_core::protocol::keys::SiteKeys,
    downlink: &Downlink,
) -> anyhow::Result<SiteViews> {
    let (scene, scenes) = keep_latest(z, space.scene(), downlink, |m| match m {
        SiteToRemote::Scene(s) => Some(s),
        _ => None,
    })?;
    let (roster, rosters) = keep_latest(z, space.roster(), downlink, |m| match m {
        SiteToRemote::Roster(r) => Some(r),
        _ => None,
    })?;
    Ok(SiteViews {
        scene,
        roster,
        _subscribers: [scenes, rosters],
    })
}

/// What the console has of the site's messages: the newest state (and when it came), the
/// newest scene and participants list (and their ages).
struct FromSite<'a> {
    latest: Option<&'a (SiteState, Instant)>,
    scene: Option<(&'a SiteScene, Duration)>,
    roster: Option<(&'a Roster, Duration)>,
}

fn console_status(
    role: Role,
    session: gateway_core::protocol::SessionId,
    link: LinkNow,
    from_site: FromSite<'_>,
    sent: &crate::input::OperatorInput,
    console: &crate::viewer::Console,
    verdict: serde_json::Value,
) -> String {
    let FromSite {
        latest,
        scene,
        roster,
    } = from_site;
    let (health, forged_now) = (link.health, link.forged_now);
    let site = latest.map(|(s, received)| {
        serde_json::json!({
            "state": state_name(s.state),
            "authority": match s.authority {
                Some(a) if a == session => "this console",
                Some(_) => "another console",
                None => "none",
            },
            "reasons": Reason::from_bits_truncate(s.reasons).names(),
            "speed_scale": s.speed_scale,
            "rtt_ms": s.rtt_ns.map(|n| n as f64 * 1e-6),
            "view_age_ms": s.view_age_ns.map(|n| n as f64 * 1e-6),
            "link": link_word(received.elapsed(), forged_now),
            "since_state_ms": received.elapsed().as_secs_f64() * 1e3,
            "down_jitter_ms": health.down_jitter_ms,
            "down_loss": health.down_loss,
            "commands_accepted": health.commands_accepted,
        })
    });
    serde_json::json!({
        "role": role.common_name(),
        // As the site names this console to the others (chat and drawings' author).
        "session": gateway_core::panel::short(session),
        "controls": !console.read_only(),
        "site": site,
        "link": latest.map_or(if forged_now { "UNAUTHENTICATED" } else { "waiting" }, |(_, r)| link_word(r.elapsed(), forged_now)),
        "sent": {
            "deadman": sent.deadman, "twist": sent.twist, "guidewire": sent.guidewire, "catheter": sent.catheter,
            "mode": match sent.mode {
                ModeRequest::Position => serde_json::json!("position"),
                ModeRequest::NullSpace => serde_json::json!("null space"),
                ModeRequest::GoToPose(i) => serde_json::json!({ "goto": i }),
            },
        },
        "page_fault": console.fault().map(|f| f.describe()),
        "scene": scene.map(|(s, _)| s),
        "scene_age_ms": scene.map(|(_, age)| age.as_secs_f64() * 1e3),
        "awaiting_release": console.awaiting_release(),
        "participants": roster.map(|(r, _)| &r.participants),
        "roster_age_ms": roster.map(|(_, age)| age.as_secs_f64() * 1e3),
        "verdict": verdict,
    })
    .to_string()
}

/// The console's OpenIGTLink server's pose and status rate: 20 Hz, the site's default
/// (`igtl.rate_hz`: Slicer's tracking panels refresh at about that).
const IGTL_RATE_HZ: f64 = 20.0;
/// Its clients at once: 4 (a Slicer or two on the operator's own machine).
const IGTL_MAX_CLIENTS: usize = 4;

/// A live frame this console showed, for its OpenIGTLink clients: placed where the site's
/// scene says its plane lies; none before the scene has said.
fn igtl_frame(
    feed: &gateway_link::igtl::Feed,
    scene: &Mutex<Option<Latest<SiteScene>>>,
    f: &crate::viewer::Shown,
) {
    let h = &f.header;
    if h.kind != gateway_core::fluoro::Kind::Live {
        return;
    }
    let plane = scene.lock().ok().and_then(|s| {
        s.as_ref()?
            .0
            .fluoro_planes
            .get(usize::from(h.plane))
            .copied()
    });
    let Some(plane) = plane else { return };
    let age_ns = f.age_ms.map_or(0, |a| (a * 1e6) as u64);
    feed.on_frame(
        h.plane,
        gateway_link::igtl::PlaneFrame {
            id: h.id,
            unix_ns: gateway_link::clock::unix_nanos().saturating_sub(age_ns),
            geometry: plane.geometry(h.width, h.height),
            pixels: gateway_link::igtl::FramePixels::U8(f.pixels.clone()),
        },
    );
}

/// The magnet's and the tip's poses from the site's newest scene, and its state (received
/// `since_state` ago: a stale one is reported as a time-out, never as current), for this
/// console's OpenIGTLink clients (the site's own server sends the same from its loop).
fn igtl_pose(
    scene: &SiteScene,
    state: &SiteState,
    since_state: Duration,
) -> Option<gateway_link::igtl::Pose> {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let [x, y, z, w] = scene.magnet_rotation?;
    let rotation =
        UnitQuaternion::from_quaternion(Quaternion::new(w.into(), x.into(), y.into(), z.into()));
    let v = |p: [f32; 3]| Vector3::new(p[0].into(), p[1].into(), p[2].into());
    let q = rotation.coords;
    let st = State::from_code(state.state)?;
    let reasons = Reason::from_bits_truncate(state.reasons);
    let (status, state_name) = gateway_core::igtl::console_status_of(st, reasons, since_state);
    let words = if state_name == "NoSiteState" {
        format!(
            "no state from the site for {} ms (the last said {}: {})",
            since_state.as_millis(),
            st.name(),
            gateway_core::panel::reason_words(reasons).join("; ")
        )
    } else {
        gateway_core::panel::reason_words(reasons).join("; ")
    };
    Some(gateway_link::igtl::Pose {
        unix_ns: gateway_link::clock::unix_nanos(),
        magnet: gateway_core::igtl::pose_rows(&rotation, v(scene.magnet_center)),
        magnet_quaternion: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
        tip: scene
            .tip
            .map(|[base, end]| gateway_core::igtl::tip_rows(v(base), v(end))),
        status,
        state: state_name,
        reasons: words,
    })
}

/// Connect, hand-shake, and send commands until `shutdown` (or the configured duration).
pub fn run(
    config: RemoteConfig,
    mut input: Box<dyn InputSource>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<RemoteReport> {
    let period = config.period();
    let video_addr = config.video_addr;
    // The Hello names the site this console is for (by default the host it dials, a name in the
    // site's certificate, as its TLS checks): a Hello for one site opens nothing at another.
    let site_name = config.site_name.clone();
    let config = config.settings;
    let Connected {
        identity:
            ConsoleIdentity {
                files,
                signer,
                ca_der,
                role,
            },
        z,
        established: first,
        space,
        handshake_time,
    } = connect(&config, &site_name)?;
    let mut session = first.session;
    let current = Arc::new(RwLock::new(Current::of(&first)));
    let downlink = Downlink::new(current.clone());
    let mut token = Some(alive_token(&z, &space, session)?);
    // The site's liveliness: when its token goes away the transport was lost for longer than the
    // lease, and the site has closed this session; a fresh handshake is needed to go on.
    let site_lost = Arc::new(AtomicBool::new(false));
    let _site_alive = {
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
    let up = Arc::new(gateway_link::zenoh_config::control_publisher(
        &z,
        space.up(),
    )?);
    let start = Instant::now();
    let epoch = config.epoch.unwrap_or(start);
    let mut report = RemoteReport {
        session: format!("{:016x}", session.0),
        ..Default::default()
    };
    let clock = EpochClock::new(epoch);
    #[cfg(feature = "fault-injection")]
    let (clock_step, drift_ppm) = (config.faults.clock_step, config.faults.clock_drift_ppm);
    let remote_now = move || {
        let ns = clock.signed_nanos(Instant::now());
        #[cfg(feature = "fault-injection")]
        let ns = ns
            + (ns as f64 * drift_ppm * 1e-6) as i64
            + clock_step.map_or(0, |(at, step)| if epoch.elapsed() >= at { step } else { 0 });
        RemoteTime(ns)
    };
    let local_time = move || clock.now();
    let recorder = match &config.record_dir {
        Some(dir) => {
            let path = recorder::new_path(dir, "remote");
            let extra = serde_json::json!({
                "session": format!("{:016x}", session.0),
                "identity": config.identity,
                "connect": config.connect,
                "rate_hz": config.rate_hz,
                "role": role.common_name(),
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
    let probe_downlink = downlink.clone();
    let _probes = z
        .declare_subscriber(space.probe())
        .callback(move |sample| {
            let t2 = remote_now();
            // Only a probe the site sealed for this session is answered (`Downlink::open`).
            if let Some(SiteToRemote::Probe(p)) = probe_downlink.open(&sample.payload().to_bytes())
            {
                let _ = probe_tx.try_send((p.id, t2));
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
    let state_arrivals = Arc::new(Mutex::new(super::StateArrivals::default()));
    // The site's states as a sequence-numbered stream: loss and RFC 3550 jitter on the way down.
    let state_stream = Arc::new(Mutex::new(ChannelStats::default()));
    let sink = crate::viewer::FrameSink::with_local_clock(clock);
    let local_ns = move |i: Instant| clock.at(i).as_nanos();
    let _states = {
        let latest = latest_state.clone();
        let count = states_received.clone();
        let arrivals = state_arrivals.clone();
        let stream = state_stream.clone();
        let rec = rec.clone();
        let sink = sink.clone();
        let downlink = downlink.clone();
        z.declare_subscriber(space.state())
            .callback(move |sample| {
                if let Some(SiteToRemote::State(s)) = downlink.open(&sample.payload().to_bytes()) {
                    count.fetch_add(1, Ordering::Relaxed);
                    if let Ok(mut a) = arrivals.lock() {
                        a.on_state(s.seq, gateway_link::clock::unix_nanos());
                    }
                    let now_ns = local_ns(Instant::now());
                    if let Ok(mut c) = stream.lock() {
                        c.on_packet(s.seq, s.site_time_ns as i64, now_ns as i64);
                    }
                    sink.on_state(s.site_time_ns, now_ns, s.rtt_ns);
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
    let views = site_views(&z, &space, &downlink)?;
    let (latest_scene, latest_roster) = (views.scene.clone(), views.roster.clone());
    // The fluoroscopy: the site's video link, or its signed frames through the routers.
    let (video, video_routers) = match video_addr {
        Some(addr) => (
            Some(
                gateway_link::video::VideoClient::start(addr, &files, Arc::new(sink.clone()))
                    .with_context(|| format!("the video link to {addr}"))?,
            ),
            None,
        ),
        None => (
            None,
            Some(super::fanout::RouterVideo::start(
                &z,
                &space,
                current.clone(),
                latest_scene.clone(),
                Arc::new(sink.clone()),
            )?),
        ),
    };
    let decoder_stop = Arc::new(AtomicBool::new(false));
    // OpenIGTLink for a Slicer on this machine (issue #16): the frames as this console shows
    // them, placed by the site's C-arm geometry (its scene), and the poses and state.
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
            .map(|(feed, _)| (feed.clone(), latest_scene.clone()));
        sink.spawn_decoder(decoder_stop.clone(), local_ns, move |f| {
            if let Some((feed, scene)) = igtl_frames.as_ref().filter(|(feed, _)| feed.wanted()) {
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
                rec.record_bulk(topics::REMOTE_FRAME, local_time(), value);
            }
        })?
    };
    let console = input.console();
    if let Some(c) = &console {
        // An observer's console page shows no controls, and nothing it sends moves anything.
        c.set_read_only(role != Role::Operator);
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
    // Chat and telestration (issue #15): the page's messages sealed with this session's key on
    // the proctor key (never the command key), and what the site relays to the page.
    let proctor_up = proctor_publisher(&z, &space)?;
    if let Some(messages) = console.as_ref().and_then(|c| c.take_proctor_messages()) {
        let current = current.clone();
        std::thread::Builder::new()
            .name("proctor".into())
            .spawn(move || {
                while let Ok(msg) = messages.recv() {
                    let Ok((session, key)) = current.read().map(|c| (c.session, c.key.clone()))
                    else {
                        break;
                    };
                    let envelope = RemoteToSite::Authenticated(Authenticated {
                        session,
                        body: RemoteBody::Proctor(msg),
                    });
                    if let Ok(bytes) = wire::encode_remote_to_site(&envelope, Some(&key)) {
                        let _ = proctor_up.put(bytes).wait();
                    }
                }
            })?;
    }
    let _relayed = {
        let downlink = downlink.clone();
        let console = console.clone();
        z.declare_subscriber(space.proctor_down())
            .callback(move |sample| {
                if let (Some(SiteToRemote::Proctor(r)), Some(c)) =
                    (downlink.open(&sample.payload().to_bytes()), &console)
                {
                    c.on_relayed(*r);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
    };
    let mut next_console_status = Instant::now();
    let mut next_igtl_pose = Instant::now();
    let mut link_window = LinkWindow::default();
    let mut live_verdict = LiveVerdict::new(handshake_time);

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
    let is_operator = role == Role::Operator;
    // Whether this console asks for authority by itself (on start, and whenever the staff hold
    // it); after the operator hands over on the page, only when asked again.
    let mut asking = is_operator && config.ask_for_authority;
    if asking {
        let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();
    }
    // An observer's beats (it may not put on the command key, whose commands are every other
    // console's heartbeat): the site's participants list tells how well it hears each console.
    let beat_up = proctor_publisher(&z, &space)?;
    let mut beat_seq = 0u64;
    let mut next_beat = Instant::now();
    let mut next_idle_command = Instant::now();

    let mut next = Instant::now();
    let mut seq = 0u64;
    let mut sent_at: VecDeque<(u64, Instant)> = VecDeque::with_capacity(4096);
    let mut rtts = gateway_link::stats::Distribution::millis();
    let mut last_acked = 0u64;
    #[cfg(feature = "fault-injection")]
    let mut replay: VecDeque<(Instant, Vec<u8>)> = VecDeque::new();
    let mut frames_seen = 0u64;
    let mut last_frame: Option<ShownFrame> = None;
    let mut next_status = Instant::now();
    let mut unauthenticated_seen = 0u64;
    let mut next_forgery_note = Instant::now();
    let mut next_authority_request = Instant::now() + Duration::from_secs(1);
    let mut next_reconnect = Instant::now();
    #[allow(clippy::type_complexity)]
    let mut reconnect: Option<
        std::sync::mpsc::Receiver<anyhow::Result<(certs::session::Established, SiteKeys)>>,
    > = None;
    let realtime = set_realtime_priority(40);
    let mut zenoh_priority = ZenohPriority::new(ZENOH_PRIORITY, realtime);
    // Back to normal when this function returns, however it returns.
    let _normal_again = RealtimeGuard(realtime);
    if !realtime && config.status_every.is_some() {
        eprintln!("remote: no real-time priority for the command loop; running at normal priority");
    }
    report.sessions_established = 1;
    let mut not_for_session_seen = 0;
    let mut watch = SessionWatch::opened(clock.at(Instant::now()));
    while !shutdown.load(Ordering::Relaxed) && config.duration.is_none_or(|d| start.elapsed() < d) {
        zenoh_priority.poll(Instant::now());
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        }
        next += period;
        // The site's states still arrive but are no longer sealed for this session: the site
        // closed it (core's `session_watch`; issue #18, a router that died took the console's
        // presence with it, and the site's liveliness Delete may never come through the next).
        let now_t = clock.at(Instant::now());
        let not_for_session = downlink.counts().not_for_session;
        if not_for_session > not_for_session_seen {
            not_for_session_seen = not_for_session;
            watch.on_foreign(now_t);
        }
        if let Some(at) = latest_state
            .lock()
            .ok()
            .and_then(|l| l.as_ref().map(|(_, at)| *at))
        {
            watch.on_own(clock.at(at));
        }
        if watch.closed_by_site(now_t) && !site_lost.load(Ordering::Relaxed) {
            site_lost.store(true, Ordering::Relaxed);
            log_event(
                3,
                format!(
                    "the site no longer seals its states for session {:016x}: a new handshake",
                    session.0
                ),
            );
        }
        // The site closed this session when the link went down for longer than the lease: open
        // a new one on a helper thread (a handshake can take seconds on a bad link, and the
        // command stream must not wait for it), then switch to it. The operator re-arms anyway.
        if site_lost.load(Ordering::Relaxed)
            && reconnect.is_none()
            && Instant::now() >= next_reconnect
        {
            let (tx, rx) = sync_channel(1);
            let (z2, signer2, ca2) = (z.clone(), signer.clone(), ca_der.clone());
            let (site2, space2) = (site_name.clone(), space.clone());
            std::thread::spawn(move || {
                let _ = tx.send(handshake(
                    &z2,
                    &signer2,
                    &ca2,
                    &site2,
                    Duration::from_millis(3000),
                    Some(&space2),
                ));
            });
            reconnect = Some(rx);
        }
        let finished = reconnect.as_ref().and_then(|rx| rx.try_recv().ok());
        if let Some(result) = finished {
            reconnect = None;
            next_reconnect = Instant::now() + Duration::from_millis(500);
            match result {
                Ok((est, _)) => {
                    site_lost.store(false, Ordering::Relaxed);
                    token = None;
                    match alive_token(&z, &space, est.session) {
                        Ok(t) => token = Some(t),
                        Err(e) => log_event(3, format!("liveliness token: {e}")),
                    }
                    session = est.session;
                    watch = SessionWatch::opened(clock.at(Instant::now()));
                    // A new session's verdict starts over: the site may have restarted (its
                    // states' numbering and clock with it), and the old window is another
                    // session's.
                    live_verdict = LiveVerdict::new(handshake_time);
                    if let Ok(mut c) = current.write() {
                        *c = Current::of(&est);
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
                    if asking {
                        let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();
                    }
                }
                Err(e) => log_event(3, format!("re-handshake failed: {e:#}")),
            }
        }
        let sample = input.sample(start.elapsed());
        let shown_frame = input.shown(sink.newest_shown());
        if shown_frame != last_frame {
            frames_seen += 1;
            last_frame = shown_frame;
        }
        // Commands at the full rate only from the authority holder. An operator console that
        // does not hold it sends one every BEAT_EVERY: its heartbeat at the site, and the
        // site's grant (in the next state) turns it into control. An observer sends none: its
        // beats are its heartbeat and the access-control list refuses its puts on the command
        // key. Idle consoles at 200 a second were load through every router (docs/scale.md).
        let latest = latest_state.lock().ok().and_then(|l| l.clone());
        let holding = latest
            .as_ref()
            .is_some_and(|(s, _)| s.authority == Some(session));
        let command_due = is_operator && (holding || Instant::now() >= next_idle_command);
        if command_due {
            if !holding {
                next_idle_command = Instant::now() + BEAT_EVERY;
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
            #[allow(unused_mut)]
            let mut bytes = send(RemoteBody::Command(command))?;
            #[cfg(feature = "fault-injection")]
            {
                use super::Inject;
                if config.faults.inject == Inject::Tamper && seq.is_multiple_of(10) {
                    let i = bytes.len() / 2;
                    bytes[i] ^= 0x04;
                }
                if config.faults.inject == Inject::Replay {
                    replay.push_back((Instant::now() + Duration::from_millis(300), bytes.clone()));
                }
            }
            let _ = up.put(bytes).wait();
            #[cfg(feature = "fault-injection")]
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
        }
        if let Some((s, received)) = &latest {
            let mine = s.authority == Some(session);
            report.had_authority |= mine;
            let name = state_name(s.state);
            if report.states.last() != Some(&name) {
                report.states.push(name);
            }
            // Only a sequence number this console sent counts: after another console held
            // authority the site's last accepted number is that console's (a higher one would
            // otherwise hide every one of ours).
            let ours = sent_at.iter().find(|(q, _)| *q == s.last_accepted_seq);
            if mine && s.last_accepted_seq > last_acked && ours.is_some() {
                last_acked = s.last_accepted_seq;
                if let Some((_, t)) = ours {
                    let rtt = received.saturating_duration_since(*t).as_secs_f64() * 1e3;
                    rtts.record_ms(rtt);
                    if let Some(rec) = &rec {
                        let value = serde_json::json!({ "control_rtt_ms": rtt, "seq": s.last_accepted_seq });
                        rec.record(topics::REMOTE_LATENCY, local_time(), value);
                    }
                }
            }
            if asking && !mine && s.authority.is_none() && Instant::now() >= next_authority_request
            {
                next_authority_request = Instant::now() + Duration::from_secs(1);
                let _ = up.put(send(RemoteBody::RequestAuthority)?).wait();
            }
            report.site_rtt_ms = s.rtt_ns.map(|n| n as f64 * 1e-6);
            report.site_accepted = s.accepted;
            report.site_rejected = s.rejected;
        }
        // The operator's ask on the page: for control (also from another console, a handover
        // request), or to hand it over. The site decides; the state and the roster show it.
        if let Some(intent) = console.as_ref().and_then(|c| c.take_authority_intent()) {
            let (body, what) = match intent {
                AuthorityIntent::Request => {
                    asking = true;
                    report.authority_asked += 1;
                    (RemoteBody::RequestHandover, "asked for control")
                }
                AuthorityIntent::Release => {
                    asking = false;
                    report.authority_released += 1;
                    (RemoteBody::ReleaseAuthority, "handed control over")
                }
            };
            let _ = up.put(send(body)?).wait();
            log_event(2, format!("the operator {what} on the console page"));
        }
        if role == Role::Observer && Instant::now() >= next_beat {
            next_beat = Instant::now() + BEAT_EVERY;
            beat_seq += 1;
            let _ = beat_up
                .put(send(RemoteBody::Beat { seq: beat_seq })?)
                .wait();
        }
        if let (Some((feed, _)), Some((state, received))) = (&igtl, &latest) {
            if feed.wanted() && Instant::now() >= next_igtl_pose {
                next_igtl_pose = Instant::now() + Duration::from_secs_f64(1.0 / IGTL_RATE_HZ);
                let scene = latest_scene.lock().ok().and_then(|s| s.clone());
                let since = received.elapsed();
                if let Some(pose) = scene.and_then(|(scene, _)| igtl_pose(&scene, state, since)) {
                    feed.on_pose(pose);
                }
            }
        }
        if let Some(c) = &console {
            if Instant::now() >= next_console_status {
                next_console_status = Instant::now() + crate::viewer::console::STATUS_EVERY;
                let scene = latest_scene.lock().ok().and_then(|s| s.clone());
                let roster = latest_roster.lock().ok().and_then(|r| r.clone());
                if let Some((r, _)) = &roster {
                    report.participants = r.participants.clone();
                }
                let stream = state_stream.lock().map(|c| c.clone()).unwrap_or_default();
                let health = link_window.update(
                    clock.now(),
                    &stream,
                    latest
                        .as_ref()
                        .is_some_and(|(s, _)| s.authority == Some(session)),
                    report.commands_sent,
                    latest.as_ref().map_or(0, |(s, _)| s.accepted),
                );
                let link = LinkNow {
                    health,
                    forged_now: downlink.counts().unauthenticated > unauthenticated_seen,
                };
                let seen = LiveSample {
                    // The site measures it only for the holder (its clock probes).
                    probe_rtt_ms: latest
                        .as_ref()
                        .filter(|(s, _)| s.authority == Some(session))
                        .and_then(|(s, _)| s.rtt_ns)
                        .map(|ns| ns as f64 * 1e-6),
                    video_rtt_ms: video
                        .as_ref()
                        .and_then(|v| v.rtt())
                        .map(|d| d.as_secs_f64() * 1e3),
                    newest_state: latest.as_ref().map(|(s, received)| {
                        let here = clock.at(*received).as_nanos() as i64;
                        (s.seq, here - s.site_time_ns as i64)
                    }),
                    shown: sink.stats().shown,
                    newest_frame: [0, 1].map(|p| {
                        let f = sink.live(p)?;
                        Some((f.header.id, f.age_ms?))
                    }),
                    video_bytes: video
                        .as_ref()
                        .map(|v| v.bytes())
                        .or_else(|| video_routers.as_ref().map(|r| r.stats().bytes)),
                    health: Some(health),
                    up_loss: roster
                        .as_ref()
                        .and_then(|(r, _)| super::up_loss(r, session)),
                };
                let published = scene.as_ref().and_then(|(s, _)| s.policy.as_ref());
                let verdict = live_verdict.update(clock.now(), &seen, published);
                c.set_status(console_status(
                    role,
                    session,
                    link,
                    FromSite {
                        latest: latest.as_ref(),
                        scene: scene.as_ref().map(|(s, at)| (&**s, at.elapsed())),
                        roster: roster.as_ref().map(|(r, at)| (&**r, at.elapsed())),
                    },
                    &sample,
                    c,
                    verdict,
                ));
            }
        }
        // Forged or altered site messages are a fault the operator must see, and recorded.
        let refused = downlink.counts().unauthenticated;
        let forged_now = refused > unauthenticated_seen;
        if forged_now && Instant::now() >= next_forgery_note {
            next_forgery_note = Instant::now() + Duration::from_secs(1);
            let text = format!(
                "UNAUTHENTICATED site messages refused: {} so far (not sealed for this session by the site: forged or altered on the way; not shown)",
                refused
            );
            log_event(4, text.clone());
            if config.status_every.is_some() {
                eprintln!("remote: {text}");
            }
            unauthenticated_seen = refused;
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
                        link_word(received.elapsed(), forged_now),
                        if sample.deadman { "held" } else { "released" },
                        Reason::from_bits_truncate(s.reasons).names().join(",")
                    ),
                    None if forged_now => eprintln!(
                        "remote[{}]: NO AUTHENTICATED SITE STATE (unauthenticated messages refused)",
                        input.name()
                    ),
                    None => eprintln!("remote[{}]: waiting for site state", input.name()),
                }
            }
        }
    }
    let _ = up.put(send(RemoteBody::Goodbye)?).wait();
    drop(token);
    log_event(2, "goodbye sent; session ends".into());
    if let Some(v) = video {
        report.video_link = v.finish();
    }
    report.video_routers = video_routers.map(super::fanout::RouterVideo::finish);
    report.zenoh_threads_realtime = zenoh_priority.raised;
    decoder_stop.store(true, Ordering::Relaxed);
    if let Some((_, server)) = igtl {
        report.igtl = Some(server.finish());
    }
    let _ = decoder.join();
    report.recording = recorder.map(Recorder::finish);
    report.states_received = states_received.load(Ordering::Relaxed);
    report.state_arrivals = state_arrivals
        .lock()
        .map(|a| a.to_vec())
        .unwrap_or_default();
    report.probes_answered = probes_answered.load(Ordering::Relaxed);
    report.frames_seen = frames_seen;
    report.fluoro = sink.stats();
    report.downlink_refused = downlink.counts();
    report.console = console.as_ref().map(|c| c.counts());
    report.beats_sent = beat_seq;
    if !rtts.is_empty() {
        report.control_rtt_ms = rtts.p50_p99_max();
    }
    if let Some(path) = &config.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    let _ = z.close().wait();
    Ok(report)
}
