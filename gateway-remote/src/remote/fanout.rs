//! Fluoroscopy through the routers (`--video zenoh`, issue #18): the frames the site publishes
//! once on its `fluoro` key, encrypted under its run key and signed with its certificate's
//! key, which a router copies to every console that subscribes, so the site's
//! uplink does not grow with the observers.
//!
//! Nothing is shown unless it is the site's: every message is checked with the public key of
//! the certificate whose Accept this console verified, for the key space it hand-shook in
//! (`gateway_core::fluoro::sealed::open`), then decrypted with the run key that Accept carried
//! for this session (`gateway_core::secret::decrypt`: a certificate the site did not admit,
//! revoked for one, holds no key and reads nothing), and only frames of the stream the site's
//! latest scene names pass (`sealed::Binding`: a router replaying an earlier run's frames is
//! refused). What passes goes to the same [`FrameIngest`] as the direct link's frames (the
//! viewer's latest-wins slots). The check (a SHA-256 over the frame and an ECDSA verification,
//! about a millisecond for a 200 kB frame, then AES-256-GCM) runs on a thread of its own, not
//! in zenoh's callback, behind a queue of [`QUEUE`] messages; a message that finds it full is counted and dropped.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, RecvTimeoutError};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::Wait;

use gateway_core::fluoro::{sealed, FrameHeader};
use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::wire::SiteScene;
use gateway_core::secret;
use gateway_link::video::FrameIngest;

use super::session::Current;
use super::views::Latest;

/// Messages waiting for their check: two frames per plane (a pulse of both planes, and the
/// next); more would only be older frames that latest-wins drops anyway.
pub const QUEUE: usize = 4;

/// What came through the routers.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RouterVideoStats {
    /// Messages received on the site's fluoro key.
    pub received: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Signed by the site, of the stream it names: handed to the viewer.
    pub passed: u64,
    /// Refused, by reason (`seal`, `signature`, `cipher`, `decrypt`, `unbound_stream`, a header
    /// error's name).
    pub refused: BTreeMap<&'static str, u64>,
    /// Dropped because the check's queue was full.
    pub queue_full: u64,
}

/// The subscription and its checking thread; [`RouterVideo::finish`] stops them.
pub struct RouterVideo {
    subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    thread: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<RouterVideoStats>>,
}

impl RouterVideo {
    /// Subscribe to `space`'s frames; the site's key is `current`'s (it follows a re-handshake),
    /// the stream the one `scene` names.
    pub(crate) fn start(
        z: &zenoh::Session,
        space: &SiteKeys,
        current: Arc<RwLock<Current>>,
        scene: Arc<Mutex<Option<Latest<SiteScene>>>>,
        ingest: Arc<dyn FrameIngest>,
    ) -> anyhow::Result<RouterVideo> {
        let stats = Arc::new(Mutex::new(RouterVideoStats::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = sync_channel::<(Vec<u8>, Instant)>(QUEUE);
        let subscriber = {
            let stats = stats.clone();
            z.declare_subscriber(space.fluoro())
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes().into_owned();
                    let full = tx.try_send((bytes, Instant::now())).is_err();
                    if let Ok(mut s) = stats.lock() {
                        s.queue_full += u64::from(full);
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
        };
        let thread = {
            let (stats, stop, site) = (stats.clone(), stop.clone(), space.name().to_string());
            std::thread::Builder::new()
                .name("fluoro-routers".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let (bytes, at) = match rx.recv_timeout(Duration::from_millis(100)) {
                            Ok(m) => m,
                            Err(RecvTimeoutError::Timeout) => continue,
                            Err(RecvTimeoutError::Disconnected) => break,
                        };
                        let Ok((key, run_key)) = current
                            .read()
                            .map(|c| (c.site_key.clone(), c.run_key.clone()))
                        else {
                            break;
                        };
                        let stream = scene
                            .lock()
                            .ok()
                            .and_then(|s| s.as_ref().map(|(s, _)| s.fluoro_stream));
                        let mut binding = sealed::Binding::default();
                        binding.on_scene(stream.flatten());
                        let checked = sealed::open(&bytes, &site, &key).and_then(|envelope| {
                            let msg =
                                secret::decrypt(&run_key, secret::Purpose::Frame, &site, envelope)?;
                            let (h, _) = FrameHeader::decode(&msg)?;
                            binding.check(h.stream)?;
                            Ok(msg)
                        });
                        if let Ok(mut s) = stats.lock() {
                            s.received += 1;
                            s.bytes += bytes.len() as u64;
                            match &checked {
                                Ok(_) => s.passed += 1,
                                Err(e) => *s.refused.entry(e.name()).or_default() += 1,
                            }
                        }
                        if let Ok(msg) = checked {
                            ingest.ingest(msg, at);
                        }
                    }
                })?
        };
        Ok(RouterVideo {
            subscriber: Some(subscriber),
            thread: Some(thread),
            stop,
            stats,
        })
    }

    /// The counts so far.
    pub fn stats(&self) -> RouterVideoStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Stop and count.
    pub fn finish(mut self) -> RouterVideoStats {
        if let Some(s) = self.subscriber.take() {
            let _ = s.undeclare().wait();
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stats()
    }
}
