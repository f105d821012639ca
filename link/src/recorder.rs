//! The recorder shell both gateways use: a bounded queue, a writer thread, a file.
//!
//! The control loop only moves values into a queue (`try_send`, never blocking); the writer
//! thread serializes them, writes them with [`gateway_core::record::RecordWriter`], and every
//! `chunk_period` (≤ 1 s) records a signed checkpoint and ends the chunk, then `fsync`s, so that
//! a crash loses at most the last period and `record recover` can rebuild the rest.
//!
//! Two queues, two policies (`docs/recording.md`):
//! - **critical** (commands and decisions, ticks, events, sessions, security): large; the writer
//!   drains it first. If it still overflows (the disk stalled for tens of seconds), records are
//!   lost, counted, and the loss is written as a gap record when writing resumes;
//! - **bulk** (frames, poses): small; dropped first when the disk is slow, counted, recorded as
//!   a gap.
//!
//! A write error (disk full, file size limit) stops writing for good: the file keeps every
//! completed chunk, the gateway keeps running, and [`Health`] says what happened so the gateway
//! can raise it to staff. Nothing here can block or stop control.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use certs::session::Signer;
use gateway_core::record::{self, topics, ChannelSpec, Header, RecordWriter};
use gateway_core::time::Time;

use crate::clock::EpochClock;

/// Recorder settings.
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    /// How often a signed checkpoint ends a chunk. Default 500 ms (issue #5: chunks of at most
    /// 1 s, so a crash loses at most that much).
    pub chunk_period: Duration,
    /// Critical queue length. Default 131 072 records: about 110 s of a site's ticks at 1 kHz
    /// plus commands at 200 Hz and events, so a stalled disk has over a minute before anything
    /// critical is lost.
    pub critical_capacity: usize,
    /// Bulk queue length. Default 64 (about 2 s of biplane frames at 15 fps).
    pub bulk_capacity: usize,
    /// Call `fsync` at every checkpoint (power-loss safety; costs the writer thread, not control).
    pub fsync: bool,
    /// Where each record is also offered as it is written: the live Foxglove socket
    /// ([`crate::foxglove`]). Default none.
    pub live: Option<Arc<crate::foxglove::Live>>,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            chunk_period: Duration::from_millis(500),
            critical_capacity: 131_072,
            bulk_capacity: 64,
            fsync: true,
            live: None,
        }
    }
}

/// Counters the gateway reads to raise recording problems.
#[derive(Debug, Default)]
pub struct Health {
    /// Messages written.
    pub written: AtomicU64,
    /// Payload bytes written.
    pub bytes: AtomicU64,
    /// Bulk records dropped (queue full, or after a write error).
    pub dropped_bulk: AtomicU64,
    /// Critical records lost (queue full, or after a write error).
    pub lost_critical: AtomicU64,
    /// Records that could not be serialized (a value JSON cannot hold): each is lost alone, counted
    /// here and in the next gap record; the recording goes on.
    pub unserializable: AtomicU64,
    /// Writing failed for good.
    pub failed: AtomicBool,
    /// The write error, if any.
    pub error: Mutex<Option<String>>,
}

/// Final figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RecorderStats {
    /// The file.
    pub path: PathBuf,
    /// Messages written.
    pub written: u64,
    /// Payload bytes written.
    pub bytes: u64,
    /// Bulk records dropped.
    pub dropped_bulk: u64,
    /// Critical records lost.
    pub lost_critical: u64,
    /// Records that could not be serialized.
    pub unserializable: u64,
    /// Checkpoints written.
    pub checkpoints: u64,
    /// The write error, if writing failed.
    pub error: Option<String>,
    /// Whether the file was closed cleanly (final signed checkpoint, summary, footer).
    pub closed: bool,
}

type Serializer = Box<dyn FnOnce() -> serde_json::Result<Vec<u8>> + Send>;

struct Item {
    topic: &'static str,
    at: Time,
    body: Serializer,
}

/// A cloneable handle for recording from any thread.
#[derive(Clone)]
pub struct RecordHandle {
    critical: SyncSender<Item>,
    bulk: SyncSender<Item>,
    health: Arc<Health>,
    epoch_unix_ns: u64,
}

impl RecordHandle {
    /// Record a critical value (serialized as JSON on the writer thread). Never blocks.
    pub fn record<T: Serialize + Send + 'static>(&self, topic: &'static str, at: Time, value: T) {
        let item = Item {
            topic,
            at,
            body: Box::new(move || serde_json::to_vec(&value)),
        };
        if self.critical.try_send(item).is_err() {
            self.health.lost_critical.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Record a bulk value (frames, poses): dropped first when the disk is slow. Never blocks.
    pub fn record_bulk<T: Serialize + Send + 'static>(
        &self,
        topic: &'static str,
        at: Time,
        value: T,
    ) {
        self.bulk(Item {
            topic,
            at,
            body: Box::new(move || serde_json::to_vec(&value)),
        });
    }

    /// Record a bulk message of a channel that is not JSON (the images in protobuf), `encode`d
    /// on the writer thread. Never blocks.
    pub fn record_bulk_encoded(
        &self,
        topic: &'static str,
        at: Time,
        encode: impl FnOnce() -> Vec<u8> + Send + 'static,
    ) {
        self.bulk(Item {
            topic,
            at,
            body: Box::new(move || Ok(encode())),
        });
    }

    fn bulk(&self, item: Item) {
        if self.bulk.try_send(item).is_err() {
            self.health.dropped_bulk.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The counters.
    pub fn health(&self) -> &Health {
        &self.health
    }

    /// The log time (wall-clock ns since the Unix epoch) of gateway time `at`.
    pub fn log_time(&self, at: Time) -> u64 {
        self.epoch_unix_ns + at.as_nanos()
    }
}

/// A file whose `flush` reaches the disk (mcap calls `flush` at the end of every chunk).
struct DurableFile {
    inner: BufWriter<File>,
    fsync: bool,
}

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()?;
        if self.fsync {
            self.inner.get_ref().sync_data()?;
        }
        Ok(())
    }
}

impl Seek for DurableFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// The running recorder.
pub struct Recorder {
    handle: RecordHandle,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<RecorderStats>>,
    path: PathBuf,
}

/// A file name for a new recording in `dir`: `<gateway>-<UTC date-time>-<random>.mcap`.
pub fn new_path(dir: &Path, gateway: &str) -> PathBuf {
    let tag = random_id().unwrap_or_default();
    let secs = crate::clock::unix_nanos() / 1_000_000_000;
    let (d, s) = ((secs / 86_400) as i64, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = d + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    dir.join(format!(
        "{gateway}-{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z-{}.mcap",
        s / 3600,
        (s / 60) % 60,
        s % 60,
        &record::hex(&tag)[..8]
    ))
}

impl Recorder {
    /// Create the file and start the writer thread. `epoch` is the instant the gateway's
    /// [`Time`] counts from; log times are wall-clock nanoseconds at that instant plus `Time`.
    pub fn start(
        path: &Path,
        gateway: &str,
        channels: &[ChannelSpec],
        extra: serde_json::Value,
        signer: Arc<Signer>,
        epoch: Instant,
        options: RecorderOptions,
    ) -> anyhow::Result<Recorder> {
        ignore_sigxfsz();
        let file_id = random_id()?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
        }
        let file = create_private(path).with_context(|| path.display().to_string())?;
        let sink = DurableFile {
            inner: BufWriter::with_capacity(1 << 20, file),
            fsync: options.fsync,
        };
        let clock = EpochClock::new(epoch);
        let epoch_unix_ns = crate::clock::unix_nanos().saturating_sub(clock.now().as_nanos());
        let header = Header {
            format: record::FORMAT.into(),
            file_id: record::hex(&file_id),
            gateway: gateway.into(),
            epoch_unix_ns,
            public_key: record::hex(signer.public_key()),
            certificate: record::hex(signer.cert_der()),
            extra,
        };
        let now = clock.now();
        let writer = RecordWriter::create(
            sink,
            file_id,
            channels,
            &header,
            epoch_unix_ns + now.as_nanos(),
        )
        .context("starting the recording")?;
        let (ctx, crx) = sync_channel(options.critical_capacity);
        let (btx, brx) = sync_channel(options.bulk_capacity);
        let health = Arc::new(Health::default());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let health = health.clone();
            let stop = stop.clone();
            let path = path.to_path_buf();
            std::thread::Builder::new()
                .name("recorder".into())
                .spawn(move || {
                    // Serializing, hashing and compressing images is the heaviest work in a
                    // gateway; it never holds up control (the queues), and below zenoh's
                    // threads it cannot starve them either. The critical queue holds ~60 s.
                    crate::rt::set_background_priority();
                    WriterLoop {
                        writer: Some(writer),
                        critical: crx,
                        bulk: brx,
                        health,
                        signer,
                        clock,
                        epoch_unix_ns,
                        options,
                        reported_bulk: 0,
                        reported_critical: 0,
                        reported_unserializable: 0,
                    }
                    .run(&stop, path)
                })?
        };
        Ok(Recorder {
            handle: RecordHandle {
                critical: ctx,
                bulk: btx,
                health,
                epoch_unix_ns,
            },
            stop,
            thread: Some(thread),
            path: path.to_path_buf(),
        })
    }

    /// A handle for recording.
    pub fn handle(&self) -> RecordHandle {
        self.handle.clone()
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Write what is queued, sign the final checkpoint and close the file.
    pub fn finish(mut self) -> RecorderStats {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct WriterLoop {
    writer: Option<RecordWriter<DurableFile>>,
    critical: Receiver<Item>,
    bulk: Receiver<Item>,
    health: Arc<Health>,
    signer: Arc<Signer>,
    clock: EpochClock,
    epoch_unix_ns: u64,
    options: RecorderOptions,
    reported_bulk: u64,
    reported_critical: u64,
    reported_unserializable: u64,
}

impl WriterLoop {
    fn log_time(&self, at: Time) -> u64 {
        self.epoch_unix_ns + at.as_nanos()
    }

    fn now(&self) -> Time {
        self.clock.now()
    }

    fn fail(&mut self, e: record::RecordError) {
        eprintln!("recorder: writing failed, recording stopped: {e}");
        if let Ok(mut slot) = self.health.error.lock() {
            *slot = Some(e.to_string());
        }
        self.health.failed.store(true, Ordering::Relaxed);
        self.writer = None;
    }

    fn write(&mut self, item: Item, critical: bool) {
        let live = self.options.live.clone().filter(|l| l.wanted(item.topic));
        let lost = |health: &Health| {
            let counter = if critical {
                &health.lost_critical
            } else {
                &health.dropped_bulk
            };
            counter.fetch_add(1, Ordering::Relaxed);
        };
        if self.writer.is_none() && live.is_none() {
            lost(&self.health);
            return;
        }
        // A value that cannot be serialized is this record's problem, not the disk's: it is
        // lost alone and counted (the next gap record says so). It used to stop the recording,
        // and after a disk failure it overwrote the disk's error with its own.
        let data = match (item.body)() {
            Ok(d) => d,
            Err(e) => {
                if self.health.unserializable.fetch_add(1, Ordering::Relaxed) == 0 {
                    eprintln!(
                        "recorder: a {} record could not be serialized: {e}",
                        item.topic
                    );
                }
                return;
            }
        };
        let t = self.log_time(item.at);
        // Live first: a Foxglove watching the site sees it even after the disk failed.
        if let Some(live) = live {
            live.offer(item.topic, t, &data);
        }
        if self.writer.is_none() {
            lost(&self.health);
            return;
        }
        let result = self.writer.as_mut().map(|w| w.write(item.topic, t, &data));
        match result {
            Some(Ok(())) => {
                self.health.written.fetch_add(1, Ordering::Relaxed);
                self.health
                    .bytes
                    .fetch_add(data.len() as u64, Ordering::Relaxed);
            }
            Some(Err(e)) => self.fail(e),
            None => {}
        }
    }

    /// Write a gap record when records were dropped or lost since the last one.
    fn gap(&mut self) {
        let bulk = self.health.dropped_bulk.load(Ordering::Relaxed);
        let critical = self.health.lost_critical.load(Ordering::Relaxed);
        let unserializable = self.health.unserializable.load(Ordering::Relaxed);
        if self.writer.is_none()
            || (bulk == self.reported_bulk
                && critical == self.reported_critical
                && unserializable == self.reported_unserializable)
        {
            return;
        }
        let reason = if unserializable > self.reported_unserializable {
            "a record could not be serialized"
        } else {
            "queue full (disk slower than the data rate)"
        };
        let value = serde_json::json!({
            "dropped_bulk": bulk - self.reported_bulk,
            "lost_critical": critical - self.reported_critical,
            "unserializable": unserializable - self.reported_unserializable,
            "reason": reason,
        });
        self.reported_bulk = bulk;
        self.reported_critical = critical;
        self.reported_unserializable = unserializable;
        let now = self.now();
        self.write(
            Item {
                topic: topics::GAP,
                at: now,
                body: Box::new(move || serde_json::to_vec(&value)),
            },
            true,
        );
    }

    fn checkpoint(&mut self) {
        let t = self.log_time(self.now());
        let signer = self.signer.clone();
        let result = self
            .writer
            .as_mut()
            .map(|w| w.checkpoint(t, &|m| signer.sign_record(m).unwrap_or_default()));
        if let Some(Err(e)) = result {
            self.fail(e);
        }
    }

    fn run(mut self, stop: &AtomicBool, path: PathBuf) -> RecorderStats {
        let mut next_checkpoint = Instant::now() + self.options.chunk_period;
        loop {
            let stopping = stop.load(Ordering::Relaxed);
            let wait = next_checkpoint.saturating_duration_since(Instant::now());
            match self
                .critical
                .recv_timeout(wait.min(Duration::from_millis(20)))
            {
                Ok(item) => self.write(item, true),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => {}
            }
            // Critical first, all of it; then a bounded number of bulk records, so a burst of
            // frames cannot delay commands and events by more than a few frames' writing.
            while let Ok(item) = self.critical.try_recv() {
                self.write(item, true);
            }
            for _ in 0..4 {
                match self.bulk.try_recv() {
                    Ok(item) => self.write(item, false),
                    Err(_) => break,
                }
            }
            self.gap();
            if Instant::now() >= next_checkpoint {
                next_checkpoint += self.options.chunk_period;
                if next_checkpoint < Instant::now() {
                    next_checkpoint = Instant::now() + self.options.chunk_period;
                }
                self.checkpoint();
            }
            if stopping {
                while let Ok(item) = self.critical.try_recv() {
                    self.write(item, true);
                }
                while let Ok(item) = self.bulk.try_recv() {
                    self.write(item, false);
                }
                self.gap();
                break;
            }
        }
        let checkpoints = self.writer.as_ref().map_or(0, |w| w.checkpoints());
        let t = self.log_time(self.now());
        let mut closed = false;
        if let Some(w) = self.writer.take() {
            let signer = self.signer.clone();
            match w.finish(t, &|m| signer.sign_record(m).unwrap_or_default()) {
                Ok(mut sink) => closed = sink.flush().is_ok(),
                Err(e) => self.fail(e),
            }
        }
        RecorderStats {
            path,
            written: self.health.written.load(Ordering::Relaxed),
            bytes: self.health.bytes.load(Ordering::Relaxed),
            dropped_bulk: self.health.dropped_bulk.load(Ordering::Relaxed),
            lost_critical: self.health.lost_critical.load(Ordering::Relaxed),
            unserializable: self.health.unserializable.load(Ordering::Relaxed),
            checkpoints: checkpoints + u64::from(closed),
            error: self.health.error.lock().ok().and_then(|e| e.clone()),
            closed,
        }
    }
}

fn random_id() -> anyhow::Result<[u8; 16]> {
    use ring::rand::SecureRandom;
    let mut id = [0u8; 16];
    ring::rand::SystemRandom::new()
        .fill(&mut id)
        .map_err(|_| anyhow::anyhow!("no random source for the recording id"))?;
    Ok(id)
}

/// Create a new recording readable and writable by its owner only (0600): it holds patient
/// images and the session keys (`docs/recording.md`). It used to be created with the process
/// umask, world-readable (issue #13, defect 6). A file already there is not replaced.
fn create_private(path: &Path) -> std::io::Result<File> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    options.open(path)
}

/// A file-size limit (`ulimit -f`) must make writes fail with EFBIG, which the recorder handles,
/// instead of killing the gateway with SIGXFSZ.
fn ignore_sigxfsz() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_IGN has no preconditions.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// A record JSON cannot hold (a map with non-string keys) is lost alone: the records after
    /// it are written, the gap record names it, the recording closes with no error. Before, one
    /// such record stopped the recording, and after a disk failure replaced the disk's error.
    #[test]
    fn a_record_that_cannot_be_serialized_is_lost_alone_and_the_recording_goes_on() {
        let dir = std::env::temp_dir().join(format!("tsg-recorder-unser-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let pki = dir.join("pki");
        certs::Pki::create_dir(&pki, 2).unwrap();
        let id = certs::pki::load_identity(&pki, "site").unwrap();
        let signer = Arc::new(Signer::new(&id).unwrap());
        let path = dir.join("site.mcap");
        let rec = Recorder::start(
            &path,
            "site",
            &[record::schema::SITE_EVENT],
            serde_json::json!({}),
            signer,
            Instant::now(),
            RecorderOptions {
                fsync: false,
                ..Default::default()
            },
        )
        .unwrap();
        let h = rec.handle();
        let bad: BTreeMap<(u8, u8), u8> = [((1, 2), 3)].into_iter().collect();
        assert!(
            serde_json::to_vec(&bad).is_err(),
            "the test needs a value JSON refuses"
        );
        h.record(topics::SITE_EVENT, Time::ZERO, serde_json::json!({"n": 1}));
        h.record(topics::SITE_EVENT, Time::ZERO, bad);
        h.record(topics::SITE_EVENT, Time::ZERO, serde_json::json!({"n": 2}));
        let stats = rec.finish();
        assert_eq!(stats.error, None);
        assert!(stats.closed);
        assert_eq!(stats.unserializable, 1);
        assert_eq!(stats.lost_critical, 0);

        let scan = record::scan(&std::fs::read(&path).unwrap());
        assert_eq!(scan.error, None);
        let events: Vec<serde_json::Value> = scan
            .messages
            .iter()
            .filter(|m| m.topic == topics::SITE_EVENT)
            .map(|m| serde_json::from_slice(&m.data).unwrap())
            .collect();
        assert_eq!(
            events,
            [serde_json::json!({"n": 1}), serde_json::json!({"n": 2})]
        );
        let gaps: Vec<serde_json::Value> = scan
            .messages
            .iter()
            .filter(|m| m.topic == topics::GAP)
            .map(|m| serde_json::from_slice(&m.data).unwrap())
            .collect();
        assert_eq!(gaps.len(), 1, "{gaps:?}");
        assert_eq!(gaps[0]["unserializable"], 1);
        assert_eq!(gaps[0]["reason"], "a record could not be serialized");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
