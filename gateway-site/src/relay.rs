//! The fluoroscopy relay's site side: a thread of its own that pulses the source, encodes each
//! plane's frame and hands it to the video link ([`gateway_link::video::VideoServer`]: a QUIC
//! connection of its own per console, beside zenoh, so frames never wait in front of control
//! and state or share their congestion window), where a frame not yet started is replaced by a
//! newer one rather than queued.
//!
//! Latest frame wins on this side too: the thread never catches up on missed pulses (a late
//! pulse is skipped and counted), and nothing is queued between capture and send. Each capture
//! is reported to the control loop (the supervisor's frame log, for the stale-view policy) before
//! the frame is published. Quality, image size and rate follow [`Adapter`] (the decisions are
//! the core's), fed with the pulses the operator's accepted commands report shown, the commands
//! accepted and the site's RTT, all counted by the control loop. Every frame sent is recorded as
//! a `foxglove.CompressedImage` in protobuf, its bytes as sent (bulk: dropped first if the disk is
//! slow).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

use gateway_core::fluoro::{
    self, codec, frame_id, Adaptation, Adapter, Codec, FrameHeader, Kind, Verdict, Window,
};
use gateway_core::record::proto::CompressedImage;
use gateway_core::record::topics;
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;
use gateway_link::stats::Distribution;
use gateway_link::video::{ServerStats, VideoServer};
use gateway_link::EpochClock;

use crate::config::FluoroConfig;
use crate::imaging::{FluoroSource, SourceFrame, TwinInput, WireView};

/// What the relay thread shares with the control loop.
pub struct RelayIo {
    /// The source.
    pub source: Box<dyn FluoroSource>,
    /// The twin's input, written by the control loop every tick (without waiting).
    pub twin: Arc<Mutex<TwinInput>>,
    /// X-ray on (staff can pause and resume it: `x` on the panel).
    pub xray_on: Arc<AtomicBool>,
    /// Distinct pulses the operator's accepted commands reported shown, so far (the control loop
    /// counts them: [`gateway_core::fluoro::pulse_of`]).
    pub shown_pulses: Arc<AtomicU64>,
    /// The newest pulse they reported shown.
    pub newest_shown_pulse: Arc<AtomicU64>,
    /// Commands accepted from the operator so far (the control loop counts them).
    pub commands_accepted: Arc<AtomicU64>,
    /// The site's RTT estimate, ns (0: none), written by the control loop every tick.
    pub rtt_ns: Arc<AtomicU64>,
    /// The guidewire the last pulse imaged (the twin's), for the consoles' 3D view.
    pub wire: Arc<Mutex<Option<WireView>>>,
    /// Called at each capture with (plane, id, capture instant), before the frame is sent.
    pub on_capture: Box<dyn Fn(u8, u64, Instant) + Send>,
    /// Stop.
    pub shutdown: Arc<AtomicBool>,
    /// The recording, if any.
    pub recorder: Option<RecordHandle>,
    /// Site time's epoch.
    pub epoch: Instant,
    /// The OpenIGTLink server's feed, if it is on: each live frame's raw pixels and where they
    /// lie (the configured C-arm of each plane).
    pub igtl: Option<Arc<gateway_link::igtl::Feed>>,
    /// The patient frame's origin in the robot base frame, mm: the phantom sits at the
    /// supervisor's field target, axes parallel (`imaging::twin`), so an image's centre in the
    /// robot base frame is this plus the configured isocentre.
    pub patient_origin_mm: [f64; 3],
    /// This run's stream id (random: [`random_stream`]), which the site's scene names.
    pub stream: u64,
    /// Frames for the consoles that take their video through the routers, if on.
    pub fanout: Option<Fanout>,
}

/// Every frame once on zenoh, encrypted under this run's key and signed by the site, for
/// the consoles that take their video through the routers (issue #18,
/// `gateway_core::fluoro::sealed`): the router copies it to each of them, and only the sessions
/// the site admitted hold the key to read it (issue #13, `gateway_core::secret`).
pub struct Fanout {
    /// On the site's `fluoro` key (DataLow, drop).
    pub publisher: zenoh::pubsub::Publisher<'static>,
    /// The site's certificate key.
    pub signer: Arc<certs::session::Signer>,
    /// The site's key name (bound into every signature and every encryption).
    pub key_name: String,
    /// This run's key ([`random_run_key`]), which every Accept carries for its session.
    pub run_key: Arc<gateway_core::secret::RunKey>,
    /// For each frame's nonce.
    pub rng: ring::rand::SystemRandom,
}

impl Fanout {
    /// Encrypt, sign and publish `msg` if any console subscribes (zenoh's matching status:
    /// nothing is encrypted, signed or sent otherwise).
    fn publish(&self, msg: &[u8], stats: &mut FanoutStats) {
        use ring::rand::SecureRandom;
        use zenoh::Wait;
        if !crate::site::publish::subscribed(&self.publisher) {
            return;
        }
        let mut nonce = [0u8; gateway_core::secret::NONCE_LEN];
        if self.rng.fill(&mut nonce).is_err() {
            // Never a fixed nonce: without randomness the frame is not sent.
            stats.sign_errors += 1;
            return;
        }
        let envelope = gateway_core::secret::encrypt(
            &self.run_key,
            gateway_core::secret::Purpose::Frame,
            &self.key_name,
            nonce,
            msg,
        );
        let digest = fluoro::sealed::digest(&self.key_name, &envelope);
        let sealed = self
            .signer
            .sign_digest(&digest)
            .ok()
            .and_then(|sig| fluoro::sealed::seal(&sig, &envelope).ok());
        let Some(sealed) = sealed else {
            stats.sign_errors += 1;
            return;
        };
        stats.bytes += sealed.len() as u64;
        match self.publisher.put(sealed).wait() {
            Ok(()) => stats.frames += 1,
            Err(_) => stats.put_errors += 1,
        }
    }
}

/// What the fan-out published.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FanoutStats {
    /// Frames signed and published (only while a console subscribed).
    pub frames: u64,
    /// Their bytes, signatures included.
    pub bytes: u64,
    /// Frames not sent for want of a signature or of randomness for their nonce.
    pub sign_errors: u64,
    /// Frames zenoh refused.
    pub put_errors: u64,
}

/// What the relay did (part of the site's report).
#[derive(Debug, Clone, Default, Serialize)]
pub struct RelayStats {
    /// Pulses taken (both planes in one pulse).
    pub pulses: u64,
    /// Frames published, per plane.
    pub frames_sent: [u64; 2],
    /// Roadmaps published.
    pub roadmaps_sent: u64,
    /// Bytes published (headers included).
    pub bytes_sent: u64,
    /// Pulses skipped because the thread was late (latest wins: no catching up).
    pub late_skipped: u64,
    /// Pulses with nothing from the source (ended or failing).
    pub source_empty: u64,
    /// Pulses not taken while x-ray was paused.
    pub paused_pulses: u64,
    /// Frames that failed to encode.
    pub encode_errors: u64,
    /// Time from capture to the end of encoding, ms: p50, p99, max.
    pub capture_to_encoded_ms: [f64; 3],
    /// Bytes per frame: mean.
    pub mean_frame_bytes: f64,
    /// Adaptation changes, in order, with the window that made each (and the windows that
    /// moved the RTT floor, which change nothing).
    pub adaptations: Vec<AdaptationChange>,
    /// How many windows reached each verdict.
    pub verdicts: BTreeMap<Verdict, u64>,
    /// The video link.
    pub link: ServerStats,
    /// The fan-out through the routers (zero when off).
    pub fanout: FanoutStats,
}

/// One adaptation change in [`RelayStats::adaptations`].
#[derive(Debug, Clone, Serialize)]
pub struct AdaptationChange {
    /// Site time, s.
    pub at_s: f64,
    /// Lossy quality.
    pub quality: u8,
    /// The image side is divided by this.
    pub divisor: u16,
    /// Frames per second per plane.
    pub rate_hz: f64,
    /// The window that decided it.
    pub window: Window,
}

/// A key for this run of the site (`gateway_core::secret`): 32 bytes from the system's
/// generator (a site that has none does not start).
pub fn random_run_key() -> anyhow::Result<gateway_core::secret::RunKey> {
    use ring::rand::SecureRandom;
    let mut key = gateway_core::secret::RunKey([0; 32]);
    ring::rand::SystemRandom::new()
        .fill(&mut key.0)
        .map_err(|_| anyhow::anyhow!("no randomness for the run key"))?;
    Ok(key)
}

/// A stream id for this run of the relay.
pub fn random_stream() -> u64 {
    use ring::rand::SecureRandom;
    let mut b = [0u8; 8];
    let _ = ring::rand::SystemRandom::new().fill(&mut b);
    u64::from_le_bytes(b)
}

/// Start the relay thread, sending through `link`.
pub fn spawn(
    link: VideoServer,
    config: &FluoroConfig,
    io: RelayIo,
) -> anyhow::Result<JoinHandle<RelayStats>> {
    let config = config.clone();
    let thread = std::thread::Builder::new()
        .name("fluoro-relay".into())
        .spawn(move || {
            let mut stats = relay_loop(config, io, &link);
            stats.link = link.finish();
            stats
        })?;
    Ok(thread)
}

fn relay_loop(config: FluoroConfig, mut io: RelayIo, link: &VideoServer) -> RelayStats {
    let mut stats = RelayStats::default();
    gateway_link::rt::set_background_priority();
    let clock = EpochClock::new(io.epoch);
    let lossless = config.codec == Codec::Png;
    let mut adapter = Adapter::new(
        config.quality,
        if lossless {
            config.quality
        } else {
            config.min_quality
        },
        config.rate_hz,
        config.min_rate_hz,
    )
    .starting_low();
    let stream = io.stream;
    let planes = io.source.planes().clamp(1, 2);
    // Where each plane's frames lie, for the OpenIGTLink server: the same geometry the scene
    // gives the consoles, so both gateways' servers place a frame alike.
    let geometry = scene_planes(&config, io.patient_origin_mm);
    let mut pulse = 0u64;
    let mut encode_ms = Distribution::millis();
    let mut frame_bytes = 0u64;
    let mut next = Instant::now();
    let mut next_roadmap = Instant::now();
    let roadmap_every = Duration::from_millis(config.roadmap_every_ms);
    let send = |frame: &SourceFrame,
                kind: Kind,
                id: u64,
                captured: Instant,
                quality: u8,
                stats: &mut RelayStats|
     -> Option<(Vec<u8>, f64)> {
        let payload = match codec::encode(
            config.codec,
            &frame.pixels,
            frame.width,
            frame.height,
            frame.window,
            quality,
        ) {
            Ok(p) => p,
            Err(_) => {
                stats.encode_errors += 1;
                return None;
            }
        };
        let encoded = Instant::now();
        let t = |i: Instant| clock.at(i);
        let header = FrameHeader {
            plane: frame.plane,
            planes,
            kind,
            codec: config.codec,
            bits: frame.bits,
            quality: if lossless { 0 } else { quality },
            width: frame.width,
            height: frame.height,
            window_lo: frame.window.0,
            window_hi: frame.window.1,
            stream,
            id,
            captured: t(captured),
            encoded: t(encoded),
        };
        let msg = header.encode(&payload);
        stats.bytes_sent += msg.len() as u64;
        if frame.plane < planes {
            if let Some(f) = &io.fanout {
                f.publish(&msg, &mut stats.fanout);
            }
            link.send(&header, msg);
        }
        Some((payload, (encoded - captured).as_secs_f64() * 1e3))
    };
    while !io.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        }
        let period = Duration::from_secs_f64(1.0 / adapter.current().rate_hz);
        next += period;
        if Instant::now() > next {
            // Later than a whole period: skip the missed pulses instead of bursting.
            stats.late_skipped += 1;
            next = Instant::now() + period;
        }
        adapter.on_consoles(link.consoles());
        adapter.on_shown(
            io.shown_pulses.load(Ordering::Relaxed),
            io.newest_shown_pulse.load(Ordering::Relaxed),
        );
        adapter.on_commands_total(io.commands_accepted.load(Ordering::Relaxed));
        match io.rtt_ns.load(Ordering::Relaxed) {
            0 => {}
            ns => adapter.on_rtt(Duration::from_nanos(ns)),
        }
        let at = clock.now();
        let changed = adapter.tick(at);
        if let Some(window) = adapter.take_window() {
            *stats.verdicts.entry(window.verdict).or_default() += 1;
            if changed.is_some() || window.verdict == Verdict::ForeignQueue {
                let a = adapter.current();
                stats.adaptations.push(AdaptationChange {
                    at_s: at.as_secs_f64(),
                    quality: a.quality,
                    divisor: 1 << a.downscale,
                    rate_hz: a.rate_hz,
                    window,
                });
            }
        }
        if !io.xray_on.load(Ordering::Relaxed) {
            stats.paused_pulses += 1;
            continue;
        }
        let Adaptation {
            quality, downscale, ..
        } = adapter.current();
        if Instant::now() >= next_roadmap {
            next_roadmap = Instant::now() + roadmap_every;
            for rm in io.source.roadmaps() {
                let id = frame_id(pulse, rm.plane);
                if let Some((payload, _)) =
                    send(&rm, Kind::Roadmap, id, Instant::now(), quality, &mut stats)
                {
                    stats.roadmaps_sent += 1;
                    if let Some(rec) = &io.recorder {
                        record_image(
                            rec,
                            topics::SITE_ROADMAP,
                            clock.now(),
                            rm.plane,
                            payload,
                            config.codec,
                        );
                    }
                }
            }
        }
        let input = io.twin.lock().map(|t| *t).ok();
        let Some(input) = input else { break };
        let captured = Instant::now();
        let frames = io.source.pulse(&input);
        if let Some(w) = io.source.wire() {
            if let Ok(mut shared) = io.wire.try_lock() {
                *shared = Some(w);
            }
        }
        stats.pulses += 1;
        if frames.is_empty() {
            stats.source_empty += 1;
            continue;
        }
        pulse = adapter.on_sent(clock.now());
        for mut f in frames {
            if downscale > 0 {
                let (w, h, px) = fluoro::downscale(f.width, f.height, &f.pixels, downscale);
                (f.width, f.height, f.pixels) = (w, h, px);
            }
            let id = frame_id(pulse, f.plane);
            (io.on_capture)(f.plane, id, captured);
            if let (Some(feed), Some(plane)) = (
                io.igtl.as_ref().filter(|feed| feed.wanted()),
                geometry.get(usize::from(f.plane)),
            ) {
                let unix_ns = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64)
                    .saturating_sub(captured.elapsed().as_nanos() as u64);
                feed.on_frame(
                    f.plane,
                    gateway_link::igtl::PlaneFrame {
                        id,
                        unix_ns,
                        geometry: plane.geometry(f.width, f.height),
                        pixels: gateway_link::igtl::FramePixels::U16(f.pixels.clone()),
                    },
                );
            }
            if let Some((payload, ms)) = send(&f, Kind::Live, id, captured, quality, &mut stats) {
                stats.frames_sent[usize::from(f.plane.min(1))] += 1;
                frame_bytes += payload.len() as u64;
                encode_ms.record_ms(ms);
                if let Some(rec) = &io.recorder {
                    let topic =
                        [topics::SITE_FLUORO_A, topics::SITE_FLUORO_B][usize::from(f.plane.min(1))];
                    let at = clock.at(captured);
                    record_image(rec, topic, at, f.plane, payload, config.codec);
                }
            }
        }
    }
    let sent = stats.frames_sent[0] + stats.frames_sent[1];
    if sent > 0 {
        stats.mean_frame_bytes = frame_bytes as f64 / sent as f64;
    }
    if !encode_ms.is_empty() {
        stats.capture_to_encoded_ms = encode_ms.p50_p99_max();
    }
    stats
}

fn record_image(
    rec: &RecordHandle,
    topic: &'static str,
    at: Time,
    plane: u8,
    data: Vec<u8>,
    codec: Codec,
) {
    let unix_ns = rec.log_time(at);
    let frame_id = ["plane_A", "plane_B"][usize::from(plane.min(1))];
    rec.record_bulk_encoded(topic, at, move || {
        CompressedImage::encode_parts(unix_ns, frame_id, &data, codec.format())
    });
}

/// Each plane's full-size geometry, for the consoles' scene and this site's own OpenIGTLink
/// server alike (issue #16: both place a frame with [`ScenePlane::geometry`](gateway_core::protocol::site_to_remote::ScenePlane::geometry)):
/// `patient_origin_mm` is the field target, the planes' isocentre is offset from it.
pub fn scene_planes(
    config: &FluoroConfig,
    patient_origin_mm: [f64; 3],
) -> Vec<gateway_core::protocol::site_to_remote::ScenePlane> {
    let iso: [f64; 3] = std::array::from_fn(|k| patient_origin_mm[k] + config.isocentre_mm[k]);
    let full = u16::try_from(config.pixels).unwrap_or(u16::MAX);
    config
        .planes
        .iter()
        .take(2)
        .map(|plane| {
            let carm = crate::imaging::xray::CArm {
                lao_deg: plane.lao_deg,
                cranial_deg: plane.cranial_deg,
                pixels: config.pixels,
                ..Default::default()
            };
            let g = carm.image_geometry(iso, full, full);
            gateway_core::protocol::site_to_remote::ScenePlane {
                detector_px: full,
                spacing_mm: g.spacing[0],
                directions: g.directions,
                centre: g.centre,
            }
        })
        .collect()
}
