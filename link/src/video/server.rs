//! The site's end of the fluoroscopy link: listens, keeps the consoles whose role may watch, and
//! sends each of them the newest frame of every slot, as core's [`Feed`] decides.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use quinn::crypto::rustls::QuicServerConfig;
use serde::Serialize;
use tokio::sync::{oneshot, watch};
use tokio::task::JoinSet;

use certs::identity::Usage;
use certs::{Role, TlsFiles};
use gateway_core::fluoro::feed::{Feed, FeedAction, FeedCounts};
use gateway_core::fluoro::FrameHeader;
use gateway_core::gate::CertPolicy;

use super::{
    material, peer_role, provider, slot_of, transport, udp_socket, Buffers, End, LinkThread, ALPN,
    SLOTS, STALL,
};
use crate::clock::EpochClock;

/// What the site's end did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ServerStats {
    /// Where it listened.
    pub listen: String,
    /// Socket buffers obtained.
    pub buffers: Buffers,
    /// Consoles connected (operator, observer or staff), in all.
    pub connections: u64,
    /// Connections refused: failed TLS, or a certificate of the wrong role or revoked.
    pub refused: u64,
    /// Observer consoles turned away because `CertRole::MAX_WATCHING_OBSERVERS` were watching.
    pub over_capacity: u64,
    /// Frames handed to the link (every plane and kind).
    pub offered: u64,
    /// Frames sent whole to a console (summed over consoles).
    pub sent: u64,
    /// Frames replaced by a newer one before they started (summed over consoles).
    pub superseded: u64,
    /// Frames abandoned: reset after [`STALL`] for a newer one, or stopped by the console.
    pub reset: u64,
    /// Bytes sent whole.
    pub bytes: u64,
    /// QUIC packets sent to consoles, as quinn counts them, over the connections that ended.
    pub packets_sent: u64,
    /// Of those, the packets quinn declared lost (and so resent, and cut its congestion window
    /// for): a path that only reorders should lose none (`REORDER_RTTS`).
    pub packets_lost: u64,
    /// The times quinn cut a congestion window, over the connections that ended.
    pub congestion_events: u64,
}

#[derive(Default)]
pub(crate) struct ServerCounters {
    connections: AtomicU64,
    refused: AtomicU64,
    over_capacity: AtomicU64,
    /// Observers watching now (the operator and staff are not capped).
    observers: AtomicUsize,
    offered: AtomicU64,
    sent: AtomicU64,
    superseded: AtomicU64,
    reset: AtomicU64,
    bytes: AtomicU64,
    packets_sent: AtomicU64,
    packets_lost: AtomicU64,
    congestion_events: AtomicU64,
}

impl ServerCounters {
    /// Add what a feed counted since `seen` (which is then brought up to date).
    fn add(&self, seen: &mut FeedCounts, now: FeedCounts) {
        let d = |a: u64, b: u64| a.saturating_sub(b);
        self.sent
            .fetch_add(d(now.sent, seen.sent), Ordering::Relaxed);
        self.superseded
            .fetch_add(d(now.superseded, seen.superseded), Ordering::Relaxed);
        self.reset
            .fetch_add(d(now.reset, seen.reset), Ordering::Relaxed);
        *seen = now;
    }
}

/// A frame message and its place in its slot's sequence.
type Offer = Option<(u64, Arc<Vec<u8>>)>;

/// The site's end: listens, and sends every console the newest frame of each plane.
pub struct VideoServer {
    slots: Arc<[watch::Sender<Offer>; SLOTS]>,
    seq: [AtomicU64; SLOTS],
    counters: Arc<ServerCounters>,
    link: LinkThread,
    listen: SocketAddr,
    buffers: Buffers,
}

impl VideoServer {
    /// Listen on `listen` with the site's certificate; `refused` is the site's TLS-refusal
    /// counter (raised to staff and recorded). Consoles whose certificate the site's `policy`
    /// refuses (revoked, or an operator it has not credentialed: the gate's own check) are
    /// refused like a wrong role.
    pub fn start(
        listen: SocketAddr,
        files: &TlsFiles,
        refused: Arc<AtomicU64>,
        policy: CertPolicy,
    ) -> anyhow::Result<VideoServer> {
        let m = material(files)?;
        let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
            Arc::new(m.roots.clone()),
            provider(),
        )
        .build()
        .context("client certificate verifier")?;
        let mut tls = rustls::ServerConfig::builder_with_provider(provider())
            .with_protocol_versions(&[&rustls::version::TLS13])
            .context("TLS 1.3")?
            .with_client_cert_verifier(verifier)
            .with_single_cert(vec![m.cert.clone()], m.key.clone_key())
            .with_context(|| format!("{}: certificate and key", files.cert))?;
        tls.alpn_protocols = vec![ALPN.to_vec()];
        let mut server = quinn::ServerConfig::with_crypto(Arc::new(
            QuicServerConfig::try_from(tls).context("QUIC server TLS")?,
        ));
        server.transport_config(transport(End::Site));
        // Connection attempts waiting for the accept loop, and what they may buffer: a flood
        // of attempts costs a bounded amount (quinn's defaults are 65 536 and 100 MiB).
        server
            .max_incoming(64)
            .incoming_buffer_size(64 << 10)
            .incoming_buffer_size_total(4 << 20);
        let (socket, buffers) = udp_socket(listen)?;
        let listen = socket.local_addr()?;
        let counters = Arc::new(ServerCounters::default());
        let slots: Arc<[watch::Sender<Offer>; SLOTS]> =
            Arc::new(std::array::from_fn(|_| watch::Sender::new(None)));
        let link = {
            let (slots, counters) = (slots.clone(), counters.clone());
            let ca = m.ca;
            let policy = Arc::new(policy);
            LinkThread::spawn(socket, Some(server), move |endpoint, stop| async move {
                accept_loop(&endpoint, slots, counters, refused, ca, policy, stop).await;
            })?
        };
        Ok(VideoServer {
            slots,
            seq: Default::default(),
            counters,
            link,
            listen,
            buffers,
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.listen
    }

    /// Offer a frame message (header and payload) to every console: it replaces the plane's
    /// frame of the same kind that has not started yet. Never blocks.
    pub fn send(&self, header: &FrameHeader, msg: Vec<u8>) {
        let slot = slot_of(header.plane, header.kind);
        let seq = self.seq[slot].fetch_add(1, Ordering::Relaxed) + 1;
        self.counters.offered.fetch_add(1, Ordering::Relaxed);
        self.slots[slot].send_replace(Some((seq, Arc::new(msg))));
    }

    /// Consoles connected now.
    pub fn consoles(&self) -> usize {
        self.slots[0].receiver_count()
    }

    /// Stop and return the figures.
    pub fn finish(mut self) -> ServerStats {
        self.link.stop();
        self.stats()
    }

    /// The figures so far.
    pub fn stats(&self) -> ServerStats {
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ServerStats {
            listen: self.listen.to_string(),
            buffers: self.buffers,
            connections: n(&c.connections),
            refused: n(&c.refused),
            over_capacity: n(&c.over_capacity),
            offered: n(&c.offered),
            sent: n(&c.sent),
            superseded: n(&c.superseded),
            reset: n(&c.reset),
            bytes: n(&c.bytes),
            packets_sent: n(&c.packets_sent),
            packets_lost: n(&c.packets_lost),
            congestion_events: n(&c.congestion_events),
        }
    }
}

/// One watching observer counted in [`ServerCounters::observers`] while it lives.
struct Active(Arc<ServerCounters>);

impl Drop for Active {
    fn drop(&mut self) {
        self.0.observers.fetch_sub(1, Ordering::Relaxed);
    }
}

async fn accept_loop(
    endpoint: &quinn::Endpoint,
    slots: Arc<[watch::Sender<Offer>; SLOTS]>,
    counters: Arc<ServerCounters>,
    refused: Arc<AtomicU64>,
    ca: Vec<u8>,
    policy: Arc<CertPolicy>,
    mut stop: watch::Receiver<bool>,
) {
    let ca: Arc<[u8]> = ca.into();
    loop {
        let incoming = tokio::select! {
            i = endpoint.accept() => match i { Some(i) => i, None => return },
            _ = stop.changed() => return,
        };
        let (slots, counters, refused, ca, policy) = (
            slots.clone(),
            counters.clone(),
            refused.clone(),
            ca.clone(),
            policy.clone(),
        );
        let stop = stop.clone();
        tokio::spawn(async move {
            let refuse = || {
                counters.refused.fetch_add(1, Ordering::Relaxed);
                refused.fetch_add(1, Ordering::Relaxed);
            };
            let conn = match incoming.await {
                Ok(c) => c,
                Err(_) => return refuse(),
            };
            let role = match peer_role(&conn, &ca, Usage::Client) {
                Ok((role, print)) if role.may_watch() && policy.check(role, &print).is_ok() => role,
                _ => {
                    refuse();
                    conn.close(quinn::VarInt::from_u32(1), b"may not watch");
                    return;
                }
            };
            // The cap is core's (observers only) and counted on verified consoles, so that
            // connections nobody has authenticated cannot take the operator's slot.
            let watching = counters.observers.load(Ordering::Relaxed);
            if !role.may_join_watch(watching) {
                counters.over_capacity.fetch_add(1, Ordering::Relaxed);
                conn.close(quinn::VarInt::from_u32(3), b"too many observers");
                return;
            }
            let _watching = (role == Role::Observer).then(|| {
                counters.observers.fetch_add(1, Ordering::Relaxed);
                Active(counters.clone())
            });
            counters.connections.fetch_add(1, Ordering::Relaxed);
            let feeds: Vec<_> = slots
                .iter()
                .map(|s| {
                    let mut rx = s.subscribe();
                    // A console that joins gets the current frame of every slot at once.
                    rx.mark_changed();
                    let current = rx.borrow().as_ref().map(|(seq, _)| *seq);
                    tokio::spawn(feed(conn.clone(), rx, current, counters.clone()))
                })
                .collect();
            let mut stop = stop;
            tokio::select! {
                _ = conn.closed() => {}
                _ = stop.changed() => conn.close(quinn::VarInt::from_u32(0), b"site stopping"),
            }
            for f in feeds {
                f.abort();
            }
            let path = conn.stats().path;
            for (counter, v) in [
                (&counters.packets_sent, path.sent_packets),
                (&counters.packets_lost, path.lost_packets),
                (&counters.congestion_events, path.congestion_events),
            ] {
                counter.fetch_add(v, Ordering::Relaxed);
            }
        });
    }
}

/// Send one slot's frames to one console, as [`Feed`] decides; `current` is the slot's newest
/// offer when the console joined (it gets that one at once). Each frame goes on its own stream,
/// in a task of its own, so that on a long path several are in flight
/// ([`frames_in_flight`]); a newer frame's stream has the higher priority, so it is sent first.
async fn feed(
    conn: quinn::Connection,
    mut rx: watch::Receiver<Offer>,
    current: Option<u64>,
    c: Arc<ServerCounters>,
) {
    let clock = EpochClock::starting_now();
    let mut policy = Feed::new(current, STALL);
    let mut counted = Default::default();
    let mut sends: JoinSet<(u64, Result<usize, ()>)> = JoinSet::new();
    let mut cancels: HashMap<u64, oneshot::Sender<()>> = HashMap::new();
    let mut min_rtt = Duration::MAX;
    loop {
        // The smallest RTT seen, not the current one: a queue that the frames themselves build
        // must not let more of them in flight.
        min_rtt = min_rtt.min(conn.rtt());
        policy.set_max_in_flight(frames_in_flight(min_rtt));
        while let Some(action) = policy.poll(clock.now()) {
            match action {
                FeedAction::Start(seq) => {
                    // `Start` is the newest offer the policy knows; the watch may already hold a
                    // newer one (offered since): then the started one is abandoned unsent and the
                    // newer one offered, to be started by the next poll.
                    let (newest, msg) = match rx.borrow_and_update().as_ref() {
                        Some((s, m)) => (Some(*s), (*s == seq).then(|| m.clone())),
                        None => (None, None),
                    };
                    let Some(msg) = msg else {
                        policy.finished(seq, false);
                        if let Some(newer) = newest {
                            policy.offer(newer);
                        }
                        continue;
                    };
                    let Ok(stream) = conn.open_uni().await else {
                        return;
                    };
                    // Newer frames first; both planes of a pulse alike (their slots count offers
                    // in step). Wraps after 2^31 offers (four years at 15 a second): then one
                    // frame goes out behind an older one.
                    let _ = stream.set_priority(seq as i32);
                    let (cancel, cancelled) = oneshot::channel();
                    cancels.insert(seq, cancel);
                    sends.spawn(async move { (seq, send_frame(stream, msg, cancelled).await) });
                }
                FeedAction::Reset(seq) => {
                    if let Some(cancel) = cancels.remove(&seq) {
                        let _ = cancel.send(());
                    }
                }
            }
        }
        c.add(&mut counted, policy.counts());
        let stall = policy.deadline().map(|t| clock.instant(t));
        tokio::select! {
            newer = rx.changed() => {
                if newer.is_err() {
                    return;
                }
                if let Some((s, _)) = rx.borrow_and_update().as_ref() {
                    policy.offer(*s);
                }
            }
            Some(done) = sends.join_next(), if !sends.is_empty() => {
                let Ok((seq, outcome)) = done else { continue };
                cancels.remove(&seq);
                match outcome {
                    Ok(bytes) => {
                        policy.finished(seq, true);
                        c.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
                    }
                    // The console stopped the stream (too large for it), it was reset, or the
                    // link went: go on unless the connection is gone.
                    Err(()) => {
                        policy.finished(seq, false);
                        if conn.close_reason().is_some() {
                            c.add(&mut counted, policy.counts());
                            return;
                        }
                    }
                }
            }
            _ = sleep_until(stall) => {}
        }
    }
}

/// How many frames of a slot may be in flight on a path of this RTT: one more for every
/// [`PIPELINE_RTT`] of it, up to [`Feed::MAX_IN_FLIGHT`]. One frame per slot per round trip
/// gave about 6 frames/s at 150 ms (`intercontinental`, docs/fluoroscopy.md). Not bounded by
/// the congestion window as well: a video link is mostly application-limited, quinn does not
/// grow the window then, and with that bound `intercontinental` fell back to 11.7–12.8
/// frames/s with p99 489–495 ms (against 13.7–13.8 frames/s, p99 389–427 ms without).
fn frames_in_flight(rtt: Duration) -> usize {
    1 + (rtt.as_nanos() / PIPELINE_RTT.as_nanos()) as usize
}

/// The RTT per extra frame in flight: a pulse's period at 15 pulses/s, the rate
/// `../shared/MISSION.md` and the 2025 AJNR study ask for (66.7 ms), less a margin for the
/// frame's own transfer time.
const PIPELINE_RTT: Duration = Duration::from_millis(60);

/// Send one frame on `stream`; done when the console has acknowledged all of it (`stopped`),
/// not when quinn has buffered it. Reset when `cancelled` fires.
async fn send_frame(
    mut stream: quinn::SendStream,
    msg: Arc<Vec<u8>>,
    mut cancelled: oneshot::Receiver<()>,
) -> Result<usize, ()> {
    let outcome = {
        let send = async {
            stream.write_all(&msg).await.map_err(|_| ())?;
            stream.finish().map_err(|_| ())?;
            match stream.stopped().await {
                Ok(None) => Ok(msg.len()),
                _ => Err(()),
            }
        };
        tokio::pin!(send);
        tokio::select! {
            r = &mut send => Some(r),
            Ok(()) = &mut cancelled => None,
        }
    };
    outcome.unwrap_or_else(|| {
        let _ = stream.reset(quinn::VarInt::from_u32(0));
        Err(())
    })
}

/// Sleep until `at`, or forever without a deadline.
async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at.into()).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod pipeline_tests {
    use super::*;

    #[test]
    fn frames_in_flight_follow_the_rtt() {
        let ms = Duration::from_millis;
        // One more per 60 ms of RTT: 1 on a LAN and at 50 ms, 3 at 150 ms, 11 at 600 ms
        // (Feed::set_max_in_flight caps it at Feed::MAX_IN_FLIGHT).
        assert_eq!(frames_in_flight(ms(1)), 1);
        assert_eq!(frames_in_flight(ms(50)), 1);
        assert_eq!(frames_in_flight(ms(150)), 3);
        assert_eq!(frames_in_flight(ms(600)), 11);
    }
}
