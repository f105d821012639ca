//! The pre-flight measurement (issue #17): a session with the site like a console's, over the
//! same QUIC/mTLS path, that sends nothing but beats and measures what the link gives: the time
//! to hand-shake, the path's RTT, the site's states as a numbered stream (loss, jitter, how late),
//! how well the site hears this console, both fluoroscopy planes as the link delivers them
//! (frames/s, age, bandwidth),
//! and the clock offset. The verdict is core's ([`gateway_core::preflight::judge`]).
//!
//! Nothing it sends can move anything: no command, no authority request; beats only count the
//! console as heard (`core::gate`).
//!
//! The RTT is timed by the beats' echo in the site's participants list
//! ([`gateway_core::echo`]), the control path's round trip: an observer has no clock probes of
//! the site's, and QUIC's estimate on the video link (`--video link`, reported as
//! `video_rtt_ms`) is inflated by that connection's own queue of frames on a lossy link. With
//! the video link the frames are as it delivers them; through the routers (`--video zenoh`,
//! issue #18) they are the site's signed ones from its fluoro key.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use zenoh::Wait;

use gateway_core::fluoro::{FrameHeader, Kind, SiteClock};
use gateway_core::latency::ChannelStats;
use gateway_core::preflight::Measured;
use gateway_core::protocol::wire::{self, Authenticated, RemoteBody, RemoteToSite};
use gateway_core::supervisor::LinkPolicy;
use gateway_link::stats::Distribution;
use gateway_link::EpochClock;

use super::downlink::Downlink;
use super::fanout::RouterVideo;
use super::session::{
    alive_token, connect, proctor_publisher, Connected, ConsoleIdentity, Current,
};
use super::views::site_views;
use super::RemoteConfig;

/// Beats a second while measuring: 50 (one each 20 ms, so the site's one-second window of how
/// well it hears this console resolves 2 % of loss; `core::gate::heard`).
const BEAT_EVERY: Duration = Duration::from_millis(20);

/// Longest wait for the first frame of both planes before measuring anyway: 5 s (the video
/// link's QUIC handshake takes a few RTTs; at a satellite's 600 ms, about 2 s).
const FIRST_FRAMES_WITHIN: Duration = Duration::from_secs(5);

/// What the measurement collects while it runs (shared with the subscribers' callbacks).
struct Window {
    /// Collecting (after the first frames, until the end).
    on: AtomicBool,
    /// The site's states as a numbered stream.
    states: Mutex<ChannelStats>,
    /// Each state's local arrival minus its site stamp, ns (offset + one-way delay).
    delays: Mutex<Vec<i64>>,
    /// Live frames received whole per plane, and their ages (capture → received), ms.
    frames: Mutex<([u64; 2], Distribution)>,
    /// Live frames received per plane since the start (the video link is up once both have).
    seen: [AtomicU64; 2],
    /// The site's clock as the states tell it (for the frames' age).
    site_clock: Mutex<SiteClock>,
    /// This console's clock.
    local: EpochClock,
}

/// The frames as they arrive whole, read as far as their header: the link's delivery is what is
/// measured, not this machine's decoder (the console's own cost is `console_bench`'s figure).
struct Frames(Arc<Window>);

impl gateway_link::video::FrameIngest for Frames {
    fn ingest(&self, msg: Vec<u8>, at: Instant) {
        let w = &self.0;
        let Ok((h, _)) = FrameHeader::decode(&msg) else {
            return;
        };
        let plane = usize::from(h.plane);
        if h.kind != Kind::Live || plane > 1 {
            return;
        }
        w.seen[plane].fetch_add(1, Ordering::Relaxed);
        if !w.on.load(Ordering::Relaxed) {
            return;
        }
        let age = w
            .site_clock
            .lock()
            .ok()
            .and_then(|c| c.age(h.captured, w.local.at(at).as_nanos()));
        if let Ok(mut fr) = w.frames.lock() {
            fr.0[plane] += 1;
            if let Some(a) = age {
                fr.1.record_ms(a.as_secs_f64() * 1e3);
            }
        }
    }
}

/// Most delays kept: 100 000 (over 16 minutes of states at 100 Hz; a run is seconds).
const MAX_DELAYS: usize = 100_000;

/// Measure the link to the site for `window` (after the session and the first frames); with
/// the policy the site published for its consoles' links, if its scene said it.
/// [`NoSession`](super::session::NoSession) when no session could be had.
pub fn measure(
    config: RemoteConfig,
    window: Duration,
) -> anyhow::Result<(Measured, Option<LinkPolicy>)> {
    let video_addr = config.video_addr;
    let site_name = config.site_name.clone();
    let config = config.settings;
    let Connected {
        identity: ConsoleIdentity { files, role, .. },
        z,
        established: est,
        space,
        handshake_time,
    } = connect(&config, &site_name)?;
    let handshake_ms = handshake_time.as_secs_f64() * 1e3;
    let session = est.session;
    let current = Arc::new(RwLock::new(Current::of(&est, &space)));
    let downlink = Downlink::new(current.clone());
    let token = alive_token(&z, &space, session)?;
    let clock = EpochClock::new(Instant::now());
    // The path's newest RTT, ns (0: none yet), for the frames' age.
    let rtt_ns = Arc::new(AtomicU64::new(0));
    let w = Arc::new(Window {
        on: AtomicBool::new(false),
        states: Mutex::default(),
        delays: Mutex::default(),
        frames: Mutex::new(([0; 2], Distribution::millis())),
        seen: Default::default(),
        site_clock: Mutex::default(),
        local: clock,
    });
    // The site's participants list (how well it hears this console) and its scene (the policy
    // its link is judged by, issue #17).
    let views = site_views(&z, &space, role, &downlink)?;
    let _states = {
        let (w, rtt_ns) = (w.clone(), rtt_ns.clone());
        super::downlink::subscribe_states(&z, &space, role, &downlink, move |s| {
            let now = clock.at(Instant::now()).as_nanos();
            let rtt = Some(rtt_ns.load(Ordering::Relaxed)).filter(|r| *r > 0);
            if let Ok(mut c) = w.site_clock.lock() {
                c.on_state(s.site_time_ns, now, rtt);
            }
            if w.on.load(Ordering::Relaxed) {
                if let Ok(mut c) = w.states.lock() {
                    c.on_packet(s.seq, s.site_time_ns as i64, now as i64);
                }
                if let Ok(mut d) = w.delays.lock() {
                    if d.len() < MAX_DELAYS {
                        d.push(now as i64 - s.site_time_ns as i64);
                    }
                }
            }
        })?
    };

    let (roster, scene) = (&views.roster, &views.scene);
    let frames = Arc::new(Frames(w.clone()));
    let video = match video_addr {
        Some(addr) => Video::Link(gateway_link::video::VideoClient::start(
            addr, &files, frames,
        )?),
        None => Video::Routers(RouterVideo::start(
            &z,
            &space,
            current.clone(),
            views.scene.clone(),
            frames,
        )?),
    };
    let me = gateway_core::panel::short(session);
    let mut echo = gateway_core::echo::EchoRtt::new();
    let mut roster_seen: Option<Instant> = None;
    let beat_up = proctor_publisher(&z, &space)?;
    let key = est.key.hmac();
    let seal = |body: RemoteBody| {
        wire::encode_remote_to_site(
            &RemoteToSite::Authenticated(Authenticated { session, body }),
            Some(&key),
        )
    };
    let mut beat = 0u64;
    let (mut rtts, mut video_rtts) = (Distribution::millis(), Distribution::millis());
    let mut tick = |measuring: bool,
                    rtts: &mut Distribution,
                    video_rtts: &mut Distribution|
     -> anyhow::Result<()> {
        beat += 1;
        let _ = beat_up.put(seal(RemoteBody::Beat { seq: beat })?).wait();
        echo.on_sent(beat, clock.at(Instant::now()));
        // The newest participants list, once: this console's echo in it (the control path's
        // round trip, which the video link's frames do not queue behind).
        let echoed = roster.lock().ok().and_then(|r| {
            let (list, came) = r.as_ref()?;
            if roster_seen == Some(*came) {
                return None;
            }
            roster_seen = Some(*came);
            let mine = list.participants.iter().find(|p| p.session == me)?;
            echo.on_echo(clock.at(*came), mine.health.echo.as_ref()?)
        });
        let quic = match &video {
            Video::Link(v) => v.rtt(),
            Video::Routers(_) => None,
        };
        // The frames' age needs a current figure at every state: QUIC's where there is one.
        if let Some(r) = quic.or(echoed) {
            rtt_ns.store(r.as_nanos() as u64, Ordering::Relaxed);
        }
        if measuring {
            if let Some(r) = echoed {
                rtts.record_us(r.as_secs_f64() * 1e6);
            }
            if let Some(r) = quic {
                video_rtts.record_us(r.as_secs_f64() * 1e6);
            }
        }
        std::thread::sleep(BEAT_EVERY);
        Ok(())
    };
    // Until both planes have been shown once (the video link is up), or long enough.
    let waiting = Instant::now();
    while w.seen.iter().any(|n| n.load(Ordering::Relaxed) == 0)
        && waiting.elapsed() < FIRST_FRAMES_WITHIN
    {
        tick(false, &mut rtts, &mut video_rtts)?;
    }
    let bytes_before = video.bytes();
    w.on.store(true, Ordering::Relaxed);
    let started = Instant::now();
    while started.elapsed() < window {
        tick(true, &mut rtts, &mut video_rtts)?;
    }
    w.on.store(false, Ordering::Relaxed);
    let window_s = started.elapsed().as_secs_f64();
    let bytes = video.bytes().saturating_sub(bytes_before);
    // How well the site heard this console, as its participants list says.
    let up_loss = roster
        .lock()
        .ok()
        .and_then(|r| super::up_loss(&r.as_ref()?.0, session));
    // Goodbye on the command key (an observer's is refused by the ACL there: the site then
    // closes the session when its presence token goes).
    if let Ok(up) = gateway_link::zenoh_config::control_publisher(&z, space.up()) {
        let _ = up.put(seal(RemoteBody::Goodbye)?).wait();
    }
    drop(token);
    video.finish();
    let _ = z.close().wait();

    let states = w.states.lock().map(|c| c.clone()).unwrap_or_default();
    let delays = w.delays.lock().map(|d| d.clone()).unwrap_or_default();
    let (shown, ages) = w
        .frames
        .lock()
        .map(|f| (f.0, f.1.clone()))
        .unwrap_or(([0; 2], Distribution::millis()));
    let p50_p99 = |d: &Distribution| {
        (!d.is_empty()).then(|| {
            let [p50, p99, _] = d.p50_p99_max();
            [p50, p99]
        })
    };
    let video_rtt_ms = p50_p99(&video_rtts);
    // By the echo; by QUIC's estimate only where no echo came (a site that lists no echo).
    let rtt_ms = p50_p99(&rtts).or(video_rtt_ms);
    let min_delay = delays.iter().min().copied();
    let mut spread = Distribution::millis();
    for d in &delays {
        spread.record_us((d - min_delay.unwrap_or(0)) as f64 * 1e-3);
    }
    let [s50, s99, _] = spread.p50_p99_max();
    let half_rtt_ms = rtt_ms.map(|[p50, _]| p50 / 2.0);
    let policy = scene
        .lock()
        .ok()
        .and_then(|s| s.as_ref().and_then(|(s, _)| s.policy.clone()));
    let measured = Measured {
        window_s,
        handshake_ms,
        rtt_ms,
        video_rtt_ms,
        down_jitter_ms: states.jitter_ns * 1e-6,
        down_delay_spread_ms: if delays.is_empty() {
            [0.0; 2]
        } else {
            [s50, s99]
        },
        down_late_share: gateway_core::preflight::late_share(
            delays
                .iter()
                .map(|d| (d - min_delay.unwrap_or(0)) as f64 * 1e-6),
        ),
        down_loss: states.loss_fraction(),
        up_loss,
        frames_per_s: shown.map(|n| n as f64 / window_s),
        frames: shown,
        frame_age_ms: (!ages.is_empty()).then(|| {
            let [p50, p99, _] = ages.p50_p99_max();
            [p50, p99]
        }),
        video_mbit_s: bytes as f64 * 8.0 / window_s / 1e6,
        // Site minus local: local arrival − site stamp = one-way delay − offset, at least; the
        // one-way delay taken as half the RTT.
        clock_offset_ms: min_delay.zip(half_rtt_ms).map(|(d, h)| h - d as f64 * 1e-6),
        clock_error_ms: half_rtt_ms,
    };
    Ok((measured, policy))
}

/// Where the pre-flight's frames come from.
enum Video {
    /// The site's video link.
    Link(gateway_link::video::VideoClient),
    /// The site's signed frames through the routers.
    Routers(RouterVideo),
}

impl Video {
    /// Video bytes received so far.
    fn bytes(&self) -> u64 {
        match self {
            Video::Link(v) => v.bytes(),
            Video::Routers(v) => v.stats().bytes,
        }
    }

    fn finish(self) {
        match self {
            Video::Link(v) => {
                let _ = v.finish();
            }
            Video::Routers(v) => {
                v.finish();
            }
        }
    }
}
