//! The remote's fluoroscopy side: receive, check, decode, show — and a local web page to look at
//! it.
//!
//! The video link ([`crate::video`]) hands every frame message to [`FrameSink::ingest`], which
//! only checks the frame header ([`FrameHeader::decode`]) and puts the message into its plane's
//! single slot: a newer frame overwrites one not yet decoded (latest frame wins,
//! counted as `overwritten`), so no queue of old frames can build up. A decoder thread takes the
//! slots, refuses anything older than what is already shown ([`LatestWins`]), decodes
//! ([`codec::decode`]), windows to 8-bit and shows it. Every command reports the stalest of the
//! planes' newest live frames shown ([`FrameSink::newest_shown`]); a frame's age when shown is capture (site time,
//! mapped to local time by [`SiteClock`]) to shown. Bad frames are dropped with a counted reason.
//!
//! The viewer ([`serve`]) is a small HTTP server on a loopback address: `/` is a page with both
//! planes drawn on canvases (the DSA roadmap overlaid if wanted), each frame's age, the counters;
//! `/frame/A` and `/frame/B` give the newest frame (16-byte header: width u16, height u16, id u64,
//! age ms f32, little-endian; then the 8-bit pixels), `/roadmap/A|B` the roadmap, `/stats` JSON.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

use gateway_core::fluoro::{
    codec, FrameError, FrameHeader, Kind, LatestWins, ShownPlanes, SiteClock,
};
use gateway_core::protocol::remote_to_site::ShownFrame;
use gateway_link::stats::Distribution;
use gateway_link::EpochClock;

/// A frame on screen.
#[derive(Debug, Clone)]
pub struct Shown {
    /// Its header.
    pub header: FrameHeader,
    /// Display levels, row-major.
    pub pixels: Arc<Vec<u8>>,
    /// Capture to shown, ms (None before the site clock is estimated).
    pub age_ms: Option<f64>,
    /// When it was shown.
    pub at: Instant,
}

/// What the viewer counted.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ViewStats {
    /// Messages received on the fluoroscopy keys, per plane (after the header check).
    pub received: [u64; 2],
    /// Live frames shown, per plane.
    pub shown: [u64; 2],
    /// Roadmaps shown.
    pub roadmaps: u64,
    /// Frames overwritten in their slot by a newer one before being decoded (latest wins).
    pub overwritten: u64,
    /// Frames dropped, by reason ([`FrameError::name`]).
    pub dropped: BTreeMap<&'static str, u64>,
    /// Capture to shown, ms: p50, p99, max (live frames).
    pub age_ms: [f64; 3],
    /// Decode time, ms: p50, p99, max.
    pub decode_ms: [f64; 3],
    /// Live frames the console page acknowledged as painted (`--input console`).
    pub painted: u64,
    /// Capture to the page's acknowledgement of having painted it, ms: p50, p99, max (the
    /// glass-to-glass age, against `age_ms`, capture to decoded).
    pub painted_age_ms: [f64; 3],
}

struct State {
    slots: [Option<(Vec<u8>, Instant)>; 4],
    live: [Option<Shown>; 2],
    roadmap: [Option<Shown>; 2],
    /// What commands report (core's stalest-plane rule).
    shown: ShownPlanes,
    stats: ViewStats,
    ages: Distribution,
    decodes: Distribution,
    painted_ages: Distribution,
}

impl Default for State {
    fn default() -> Self {
        Self {
            slots: Default::default(),
            live: Default::default(),
            roadmap: Default::default(),
            shown: ShownPlanes::default(),
            stats: ViewStats::default(),
            ages: Distribution::millis(),
            decodes: Distribution::millis(),
            painted_ages: Distribution::millis(),
        }
    }
}

/// Receives frames and keeps what is shown.
#[derive(Clone, Default)]
pub struct FrameSink {
    state: Arc<(Mutex<State>, Condvar)>,
    clock: Arc<Mutex<SiteClock>>,
    /// The local clock site states are mapped with (for ages measured outside the decoder).
    local: Option<EpochClock>,
    /// Told of every live frame shown (the page's waiting frame requests).
    fresh: Arc<tokio::sync::Notify>,
}

impl gateway_link::video::FrameIngest for FrameSink {
    fn ingest(&self, msg: Vec<u8>, at: Instant) {
        FrameSink::ingest(self, msg, at);
    }
}

impl FrameSink {
    /// An empty sink.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty sink whose [`on_state`](Self::on_state) is fed with `local`'s time.
    pub fn with_local_clock(local: EpochClock) -> Self {
        Self {
            local: Some(local),
            ..Self::default()
        }
    }

    /// A message arrived on a fluoroscopy key (zenoh's callback: cheap, never blocks long).
    pub fn ingest(&self, msg: Vec<u8>, at: Instant) {
        let (lock, cv) = &*self.state;
        let Ok(mut s) = lock.lock() else { return };
        match FrameHeader::decode(&msg) {
            Err(e) => *s.stats.dropped.entry(e.name()).or_default() += 1,
            Ok((h, _)) => {
                let plane = usize::from(h.plane);
                s.stats.received[plane] += 1;
                let slot = plane * 2 + h.kind as usize;
                // A frame that arrives after a newer one of its stream (their streams raced)
                // does not displace it.
                let older = s.slots[slot].as_ref().is_some_and(|(m, _)| {
                    FrameHeader::decode(m).is_ok_and(|(w, _)| w.stream == h.stream && w.id > h.id)
                });
                if older {
                    *s.stats
                        .dropped
                        .entry(FrameError::Superseded.name())
                        .or_default() += 1;
                } else {
                    if s.slots[slot].replace((msg, at)).is_some() {
                        s.stats.overwritten += 1;
                    }
                    cv.notify_one();
                }
            }
        }
    }

    /// The header of the live frame of `plane` waiting for the decoder, if any.
    #[cfg(test)]
    pub(crate) fn waiting(&self, plane: usize) -> Option<FrameHeader> {
        let s = self.state.0.lock().ok()?;
        let (msg, _) = s.slots.get(plane * 2)?.as_ref()?;
        FrameHeader::decode(msg).ok().map(|(h, _)| h)
    }

    /// What is notified when a live frame is shown (a frame request waits on it).
    pub fn fresh(&self) -> Arc<tokio::sync::Notify> {
        self.fresh.clone()
    }

    /// A site state arrived (for the site-clock estimate).
    pub fn on_state(&self, site_ns: u64, local_ns: u64, rtt_ns: Option<u64>) {
        if let Ok(mut c) = self.clock.lock() {
            c.on_state(site_ns, local_ns, rtt_ns);
        }
    }

    /// What commands report: the stalest of the planes' newest live frames shown, nothing
    /// until every plane of the stream has been shown ([`ShownPlanes`], docs/hazards.md H-03b).
    pub fn newest_shown(&self) -> Option<ShownFrame> {
        self.state.0.lock().ok()?.shown.report()
    }

    /// The newest live frame of a plane.
    pub fn live(&self, plane: usize) -> Option<Shown> {
        self.state
            .0
            .lock()
            .ok()
            .and_then(|s| s.live.get(plane).cloned().flatten())
    }

    /// The roadmap of a plane.
    pub fn roadmap(&self, plane: usize) -> Option<Shown> {
        self.state
            .0
            .lock()
            .ok()
            .and_then(|s| s.roadmap.get(plane).cloned().flatten())
    }

    /// The counters so far.
    pub fn stats(&self) -> ViewStats {
        match self.state.0.lock() {
            Ok(s) => {
                let mut st = s.stats.clone();
                st.age_ms = s.ages.p50_p99_max();
                st.decode_ms = s.decodes.p50_p99_max();
                st.painted_age_ms = s.painted_ages.p50_p99_max();
                st
            }
            Err(_) => ViewStats::default(),
        }
    }

    /// The console page acknowledged having painted this live frame, at `at`.
    pub fn on_painted(&self, h: &FrameHeader, at: Instant) {
        let age = self
            .local
            .and_then(|l| self.clock.lock().ok()?.age(h.captured, l.at(at).as_nanos()))
            .map(|d| d.as_secs_f64() * 1e3);
        if let Ok(mut s) = self.state.0.lock() {
            s.stats.painted += 1;
            if let Some(a) = age {
                s.painted_ages.record_ms(a);
            }
        }
    }

    fn drop_reason(&self, e: FrameError) {
        if let Ok(mut s) = self.state.0.lock() {
            *s.stats.dropped.entry(e.name()).or_default() += 1;
        }
    }

    /// Decode what is waiting, once: returns the frames shown. `local_ns` gives the local clock
    /// (the same one [`on_state`](Self::on_state) is fed with).
    pub fn decode_pending(
        &self,
        filter: &mut LatestWins,
        local_ns: &dyn Fn(Instant) -> u64,
    ) -> Vec<Shown> {
        let taken: Vec<(Vec<u8>, Instant)> = match self.state.0.lock() {
            Ok(mut s) => s.slots.iter_mut().filter_map(Option::take).collect(),
            Err(_) => return Vec::new(),
        };
        let mut shown = Vec::new();
        for (msg, _arrived) in taken {
            let Ok((h, payload)) = FrameHeader::decode(&msg) else {
                continue; // checked on arrival
            };
            if let Err(e) = filter.admit(&h) {
                self.drop_reason(e);
                continue;
            }
            let t0 = Instant::now();
            let pixels = match codec::decode(&h, payload) {
                Ok(p) => p.to_display(&h),
                Err(e) => {
                    self.drop_reason(e);
                    continue;
                }
            };
            let at = Instant::now();
            let decode_ms = (at - t0).as_secs_f64() * 1e3;
            let age_ms = self
                .clock
                .lock()
                .ok()
                .and_then(|c| c.age(h.captured, local_ns(at)))
                .map(|d| d.as_secs_f64() * 1e3);
            let frame = Shown {
                header: h,
                pixels: Arc::new(pixels),
                age_ms,
                at,
            };
            if let Ok(mut s) = self.state.0.lock() {
                let plane = usize::from(h.plane);
                s.decodes.record_ms(decode_ms);
                match h.kind {
                    Kind::Live => {
                        s.stats.shown[plane] += 1;
                        if let Some(a) = age_ms {
                            s.ages.record_ms(a);
                        }
                        s.shown.on_shown(&h);
                        s.live[plane] = Some(frame.clone());
                    }
                    Kind::Roadmap => {
                        s.stats.roadmaps += 1;
                        s.roadmap[plane] = Some(frame.clone());
                    }
                }
            }
            if h.kind == Kind::Live {
                self.fresh.notify_waiters();
            }
            shown.push(frame);
        }
        shown
    }

    /// Run the decoder until `shutdown`; `on_shown` is told of every frame shown.
    pub fn spawn_decoder(
        &self,
        shutdown: Arc<AtomicBool>,
        local_ns: impl Fn(Instant) -> u64 + Send + 'static,
        on_shown: impl Fn(&Shown) + Send + 'static,
    ) -> std::io::Result<JoinHandle<()>> {
        let sink = self.clone();
        std::thread::Builder::new()
            .name("fluoro-decode".into())
            .spawn(move || {
                gateway_link::rt::set_background_priority();
                let mut filter = LatestWins::default();
                while !shutdown.load(Ordering::Relaxed) {
                    {
                        let (lock, cv) = &*sink.state;
                        let Ok(guard) = lock.lock() else { return };
                        let waiting = guard.slots.iter().any(Option::is_some);
                        if !waiting {
                            let _ = cv.wait_timeout(guard, Duration::from_millis(100));
                        }
                    }
                    for f in sink.decode_pending(&mut filter, &local_ns) {
                        on_shown(&f);
                    }
                }
            })
    }
}

pub use console::{Console, ConsoleInput};
pub use http::serve;

pub mod console;
mod http;

#[cfg(test)]
mod tests;
