//! The fluoroscopy link: a QUIC connection of its own (quinn) beside zenoh, from the remote to
//! the site, with the same certificates and roles.
//!
//! Why not zenoh: frames of 60 KB–1.8 MB on the zenoh QUIC connection share its one stream (a
//! control message queued behind a frame's fragments waits for them), its congestion window and
//! its socket buffers, which zenoh 1.10 cannot size (`../shared/TRANSPORT-NOTES.md`: 1 MiB
//! messages gave a p99.9 of 59 ms on loopback, 2.9 ms on raw quinn with 4 MiB buffers); and in
//! the latency benchmark the control path's p99 rose 1.2–2.0× with video on zenoh, unrecorded
//! (`docs/fluoroscopy.md`). Here the site listens on its own UDP port (by default the zenoh
//! port + 1), the remote connects, and:
//!
//! - **mutual TLS 1.3**: the site presents `site.pem` and requires a client certificate from the
//!   same CA; after the handshake the peer's role is read with [`certs::verify_peer`] and only
//!   the roles that may watch are kept — operator, observer, staff (`docs/security.md`); a
//!   `site` certificate as a client is closed and counted as refused. The remote checks that the
//!   server's role is `site`.
//! - **one unidirectional stream per frame**: the 64-byte [`FrameHeader`] and the payload; the
//!   receiver reads it whole (at most [`MAX_FRAME_BYTES`]) and hands it to the console's
//!   [`FrameIngest`] (the remote's viewer), which checks it.
//! - **latest frame wins** per plane and kind, one frame in flight on a short path and one
//!   more per 60 ms of RTT on a long one, at most 4 (the rules are core's
//!   [`gateway_core::fluoro::feed::Feed`], tested there in simulated time; [`server`] drives it): a frame is done when the
//!   console has acknowledged all of it (quinn's `stopped`), not when quinn has buffered it, so
//!   little waits in the send buffer; with one in flight a slot sends at most one frame per
//!   round trip (about 6 per second per plane at 150 ms), so a long path pipelines. The newest
//!   frame's stream goes first, and a frame still in flight when a newer one was acknowledged is
//!   reset. The relay replaces a frame not yet
//!   started (it is counted superseded); a frame still going out after [`STALL`] is reset as soon as a newer
//!   one is waiting, and the newer goes instead. Nothing old is ever queued, and the newest
//!   frame always arrives.
//! - **socket buffers** of [`SOCKET_BUFFER_BYTES`] on both ends (the kernel's default 208 KiB
//!   drops bursts of a frame's packets on loopback).
//!
//! Each end is one thread with a single-threaded runtime at the normal policy: it only moves
//! and encrypts bytes (the CPU-heavy rendering, encoding and decoding are elsewhere, at nice
//! 10), and zenoh's threads, which carry control, run above it at real-time priority
//! ([`crate::rt::ZenohPriority`]). At nice 10 behind the renderer the frames aged 10–20 ms
//! more at the median for no gain in control latency.

use std::net::SocketAddr;
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer};
use serde::Serialize;
use tokio::sync::watch;

use certs::identity::{unix_now, Usage};
use certs::{Role, TlsFiles};
use gateway_core::fluoro::Kind;
use gateway_core::gate::Digest;

mod client;
mod server;
#[cfg(test)]
mod tests;

pub use client::{ClientStats, VideoClient};
pub use server::{ServerStats, VideoServer};

/// Where the console's end hands every frame message it received whole (the remote's viewer
/// checks and shows it). Called from the link's thread: it must not block for long.
pub trait FrameIngest: Send + Sync + 'static {
    /// A whole frame message (header and payload) arrived at `at`.
    fn ingest(&self, msg: Vec<u8>, at: Instant);
}

/// ALPN of the link, so nothing else is mistaken for it.
pub const ALPN: &[u8] = b"tsg-fluoro/1";

/// Largest frame message accepted: header and payload. A 1024² 16-bit PNG is about 1.8 MB and
/// a 2048² one under 8 MB; 16 MiB leaves room and bounds the memory a peer can make us hold.
pub const MAX_FRAME_BYTES: usize = 16 << 20;

/// UDP socket buffers asked for, bytes (`../shared/TRANSPORT-NOTES.md`: 4 MiB took raw quinn's
/// 1 MiB-message p99 to 2.9 ms on loopback). As root the kernel's `rmem_max` is bypassed
/// (`SO_RCVBUFFORCE`); otherwise the kernel caps it, and the size obtained is reported.
pub const SOCKET_BUFFER_BYTES: usize = 4 << 20;

/// A frame still going out this long after it started is reset when a newer one is waiting:
/// over three times the 300 ms stale-view limit (MISSION.md, rule 5), it could no longer let
/// the operator move.
pub const STALL: Duration = Duration::from_secs(1);

/// Planes × kinds: live A, live B, roadmap A, roadmap B.
pub(crate) const SLOTS: usize = 4;

pub(crate) fn slot_of(plane: u8, kind: Kind) -> usize {
    usize::from(plane.min(1)) + if kind == Kind::Roadmap { 2 } else { 0 }
}

/// The video link's default address: the first zenoh endpoint's host with the port + 1.
/// `endpoint` is a zenoh locator such as `quic/127.0.0.1:7447` or `quic/[::1]:7447`.
pub fn default_addr(endpoint: &str) -> Option<SocketAddr> {
    let addr = endpoint.strip_prefix("quic/").unwrap_or(endpoint);
    let addr = addr.split(['?', '#']).next()?;
    let mut a: SocketAddr = addr.parse().ok()?;
    a.set_port(a.port().checked_add(1)?);
    Some(a)
}

fn read_pem(path: &str) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {path}"))
}

/// This gateway's certificate and key, and the CA (DER).
pub(crate) struct Material {
    pub(crate) cert: CertificateDer<'static>,
    pub(crate) key: PrivateKeyDer<'static>,
    pub(crate) ca: Vec<u8>,
    pub(crate) roots: rustls::RootCertStore,
}

pub(crate) fn material(files: &TlsFiles) -> anyhow::Result<Material> {
    let der = |path: &str, label: &str| -> anyhow::Result<Vec<u8>> {
        certs::pki::pem_to_der(&read_pem(path)?, label).with_context(|| path.to_string())
    };
    let ca = der(&files.ca, "CERTIFICATE")?;
    let mut roots = rustls::RootCertStore::empty();
    roots
        .add(CertificateDer::from(ca.clone()))
        .with_context(|| format!("{}: not a usable CA certificate", files.ca))?;
    Ok(Material {
        cert: CertificateDer::from(der(&files.cert, "CERTIFICATE")?),
        key: PrivateKeyDer::Pkcs8(PrivatePkcs8KeyDer::from(der(&files.key, "PRIVATE KEY")?)),
        ca,
        roots,
    })
}

/// ring, the project's chosen crypto and what zenoh's QUIC link uses (rustls 0.23.48 marks it
/// deprecated because ring has no post-quantum key exchange; neither has the zenoh link).
#[allow(deprecated)]
pub(crate) fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Which end a transport configuration is for: only the console receives streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum End {
    Site,
    Console,
}

/// How far behind in packet numbers an unacknowledged packet may fall before the site's end of
/// the link calls it lost (quinn's default: 3, RFC 9002 §6.1.1's `kPacketThreshold`, which
/// allows a larger one where reordering is expected).
///
/// The fluoroscopy frames are bursts of 15–250 kB sent at the link's pace; a path that reorders
/// by 15 ms holds a packet back behind tens of its successors. At 3, each such packet was resent
/// for nothing and each cut the congestion window. With [`REORDER_RTTS`] at 3, on the catalog's
/// `duplicate-reorder-storm` (30 % of packets 15 ms late, 5 ms jitter, no loss; 2026-12-24):
/// 100 packets gave frame ages p50/p99 89–116 / 139–202 ms at 14.7–14.9 frames/s in seven of
/// eight single runs, 3 packets 118–150 / 922–975 ms at 8.6–9.6. Of thirteen runs that day
/// (quick suites and the catalog's included), three fell into the adapter's slow mode at
/// 6.6–8.1 frames/s with 1–2 packets lost, and one to 9.3 (docs/fluoroscopy.md).
const REORDER_PACKETS: u32 = 100;

/// How long after a later packet was acknowledged an unacknowledged one is called lost, as a
/// factor of the RTT (quinn's default: 9/8, RFC 9002 §6.1.2's `kTimeThreshold`).
///
/// Reordering is a delay in milliseconds, not in round trips: on a path with a 10 ms RTT, 15 ms
/// of it needs more than twice the RTT. RFC 8985 (RACK) widens its window by up to one more RTT
/// when it sees spurious retransmissions; quinn cannot adapt it, so the link fixes it at three.
/// `duplicate-reorder-storm`, four runs of each interleaved with the site report's
/// `packets_lost`: quinn's defaults declared 189–223 of 1261–1551 packets lost on a path that
/// lost none and cut the window 176–192 times (frame age p99 730–1489 ms, 8.8–10.7 frames/s);
/// these settings 5–9 of 11065–18803, 4–9 cuts (139–202 ms, 14.7–14.9 frames/s). 2 RTTs gave
/// p99 503 ms, 4 RTTs 201 ms. The cost is a later resend of what a lossy path really lost: in
/// the same sitting `lossy-wifi` (5 % loss), `metro-5g`, `continental` and `asymmetric` stayed
/// within their spread between runs (docs/fluoroscopy.md, "Loss detection").
const REORDER_RTTS: f32 = 3.0;

pub(crate) fn transport(end: End) -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    match end {
        End::Console => {
            // Room for a whole 1.8 MB PNG frame per stream and a few frames in flight.
            t.stream_receive_window(quinn::VarInt::from_u32(4 << 20));
            t.receive_window(quinn::VarInt::from_u32(16 << 20));
            t.max_concurrent_uni_streams(quinn::VarInt::from_u32(64));
        }
        End::Site => {
            // The site only sends: a console may open no stream and has no window to fill
            // (issue #13, defect 5: it could open 64 streams of 4 MiB the site never read).
            t.stream_receive_window(quinn::VarInt::from_u32(0));
            t.receive_window(quinn::VarInt::from_u32(64 << 10));
            t.max_concurrent_uni_streams(quinn::VarInt::from_u32(0));
        }
    }
    t.send_window(16 << 20);
    t.packet_threshold(REORDER_PACKETS);
    t.time_threshold(REORDER_RTTS);
    t.max_concurrent_bidi_streams(quinn::VarInt::from_u32(0));
    // No datagrams either way: the link does not use them, and quinn's default would buffer
    // 1.25 MB of them per connection that nobody reads (found by the hostile-console test).
    t.datagram_receive_buffer_size(None);
    // Keep-alive well under the idle timeout; a dead link is noticed in 3 s and re-dialled.
    t.keep_alive_interval(Some(Duration::from_millis(500)));
    t.max_idle_timeout(Some(quinn::IdleTimeout::from(quinn::VarInt::from_u32(
        3_000,
    ))));
    Arc::new(t)
}

/// Socket buffer sizes obtained, bytes (the kernel reports twice what it books).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Buffers {
    /// SO_RCVBUF.
    pub rcvbuf: usize,
    /// SO_SNDBUF.
    pub sndbuf: usize,
}

pub(crate) fn udp_socket(bind: SocketAddr) -> anyhow::Result<(std::net::UdpSocket, Buffers)> {
    let socket = std::net::UdpSocket::bind(bind).with_context(|| format!("binding UDP {bind}"))?;
    let fd = socket.as_raw_fd();
    let size = SOCKET_BUFFER_BYTES as libc::c_int;
    let set = |force: libc::c_int, plain: libc::c_int| {
        // SAFETY: setsockopt on a socket this function owns, with a c_int option value.
        unsafe {
            let p = &size as *const libc::c_int as *const libc::c_void;
            let len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
            if libc::setsockopt(fd, libc::SOL_SOCKET, force, p, len) != 0 {
                libc::setsockopt(fd, libc::SOL_SOCKET, plain, p, len);
            }
        }
    };
    set(libc::SO_RCVBUFFORCE, libc::SO_RCVBUF);
    set(libc::SO_SNDBUFFORCE, libc::SO_SNDBUF);
    let get = |opt: libc::c_int| -> usize {
        let mut v: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: getsockopt into a c_int owned by this frame, with its length.
        unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                opt,
                &mut v as *mut libc::c_int as *mut libc::c_void,
                &mut len,
            );
        }
        v.max(0) as usize
    };
    let buffers = Buffers {
        rcvbuf: get(libc::SO_RCVBUF),
        sndbuf: get(libc::SO_SNDBUF),
    };
    Ok((socket, buffers))
}

pub(crate) fn peer_role(
    conn: &quinn::Connection,
    ca: &[u8],
    usage: Usage,
) -> Result<(Role, Digest), String> {
    let chain = conn
        .peer_identity()
        .and_then(|i| i.downcast::<Vec<CertificateDer<'static>>>().ok())
        .ok_or("no peer certificate")?;
    let leaf = chain.first().ok_or("empty certificate chain")?;
    certs::verify_peer(leaf, ca, unix_now(), usage)
        .map(|p| (p.role, certs::identity::fingerprint(leaf)))
        .map_err(|e| e.to_string())
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("the video link's runtime")
}

/// One end's thread: a single-threaded runtime at the normal policy driving a quinn endpoint
/// on `socket` until stopped, then closing it.
pub(crate) struct LinkThread {
    stop: watch::Sender<bool>,
    thread: Option<JoinHandle<()>>,
}

impl LinkThread {
    pub(crate) fn spawn<F, Fut>(
        socket: std::net::UdpSocket,
        server: Option<quinn::ServerConfig>,
        run: F,
    ) -> anyhow::Result<LinkThread>
    where
        F: FnOnce(quinn::Endpoint, watch::Receiver<bool>) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = ()>,
    {
        let (stop, stop_rx) = watch::channel(false);
        let rt = runtime()?;
        // Made here, so that a failure is start-up's error and not a thread's silent end.
        let endpoint = {
            let _in_runtime = rt.enter();
            quinn::Endpoint::new(
                quinn::EndpointConfig::default(),
                server,
                socket,
                Arc::new(quinn::TokioRuntime),
            )
            .context("the video link's QUIC endpoint")?
        };
        let thread = std::thread::Builder::new()
            .name("fluoro-link".into())
            .spawn(move || {
                rt.block_on(async move {
                    run(endpoint.clone(), stop_rx).await;
                    endpoint.close(quinn::VarInt::from_u32(0), b"stopping");
                    let _ = tokio::time::timeout(Duration::from_millis(300), endpoint.wait_idle())
                        .await;
                });
            })?;
        Ok(LinkThread {
            stop,
            thread: Some(thread),
        })
    }

    pub(crate) fn stop(&mut self) {
        let _ = self.stop.send(true);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LinkThread {
    fn drop(&mut self) {
        self.stop();
    }
}
