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
//!   receiver reads it whole (at most [`MAX_FRAME_BYTES`]) and hands it to the [`FrameSink`],
//!   which checks it.
//! - **latest frame wins** per plane and kind, one frame in flight: a frame is done when the
//!   console has acknowledged all of it (quinn's `stopped`), not when quinn has buffered it, so
//!   nothing stale waits in the send buffer; the cost is at most one frame per slot per round
//!   trip (about 5 per second per plane at a 160 ms RTT). The relay replaces a frame not yet
//!   started (it is counted superseded); a frame still going out after [`STALL`] is reset as soon as a newer
//!   one is waiting, and the newer goes instead. Nothing old is ever queued, and the newest
//!   frame always arrives.
//! - **socket buffers** of [`SOCKET_BUFFER_BYTES`] on both ends (the kernel's default 208 KiB
//!   drops bursts of a frame's packets on loopback).
//!
//! Each end is one thread with a single-threaded runtime at the normal policy: it only moves
//! and encrypts bytes (the CPU-heavy rendering, encoding and decoding are elsewhere, at nice
//! 10), and zenoh's threads, which carry control, run above it at real-time priority
//! (`crate::remote::ZenohPriority`). At nice 10 behind the renderer the frames aged 10–20 ms
//! more at the median for no gain in control latency.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use quinn::crypto::rustls::{QuicClientConfig, QuicServerConfig};
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer};
use serde::Serialize;
use tokio::sync::watch;

use certs::identity::{unix_now, Usage};
use certs::zenoh_config::TlsFiles;
use certs::Role;
use gateway_core::fluoro::{FrameHeader, Kind};

use crate::viewer::FrameSink;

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
const SLOTS: usize = 4;

fn slot_of(plane: u8, kind: Kind) -> usize {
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
struct Material {
    cert: CertificateDer<'static>,
    key: PrivateKeyDer<'static>,
    ca: Vec<u8>,
    roots: rustls::RootCertStore,
}

fn material(files: &TlsFiles) -> anyhow::Result<Material> {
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
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn transport() -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    // Room for a whole 1.8 MB PNG frame per stream and a few frames in flight.
    t.stream_receive_window(quinn::VarInt::from_u32(4 << 20));
    t.receive_window(quinn::VarInt::from_u32(16 << 20));
    t.send_window(16 << 20);
    t.max_concurrent_uni_streams(quinn::VarInt::from_u32(64));
    t.max_concurrent_bidi_streams(quinn::VarInt::from_u32(0));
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

fn udp_socket(bind: SocketAddr) -> anyhow::Result<(std::net::UdpSocket, Buffers)> {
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

fn peer_role(conn: &quinn::Connection, ca: &[u8], usage: Usage) -> Result<Role, String> {
    let chain = conn
        .peer_identity()
        .and_then(|i| i.downcast::<Vec<CertificateDer<'static>>>().ok())
        .ok_or("no peer certificate")?;
    let leaf = chain.first().ok_or("empty certificate chain")?;
    certs::verify_peer(leaf, ca, unix_now(), usage)
        .map(|p| p.role)
        .map_err(|e| e.to_string())
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("the video link's runtime")
}

/// One end's thread: a single-threaded runtime at the normal policy driving a quinn endpoint
/// on `socket` until stopped, then closing it.
struct LinkThread {
    stop: watch::Sender<bool>,
    thread: Option<JoinHandle<()>>,
}

impl LinkThread {
    fn spawn<F, Fut>(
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

    fn stop(&mut self) {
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

// ---------------------------------------------------------------------------------------------
// The site's end.

/// What the site's end did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ServerStats {
    /// Where it listened.
    pub listen: String,
    /// Socket buffers obtained.
    pub buffers: Buffers,
    /// Consoles connected (operator, observer or staff), in all.
    pub connections: u64,
    /// Connections refused: failed TLS, or a certificate of the wrong role.
    pub refused: u64,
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
}

#[derive(Default)]
struct ServerCounters {
    connections: AtomicU64,
    refused: AtomicU64,
    offered: AtomicU64,
    sent: AtomicU64,
    superseded: AtomicU64,
    reset: AtomicU64,
    bytes: AtomicU64,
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
    /// counter (raised to staff and recorded).
    pub fn start(
        listen: SocketAddr,
        files: &TlsFiles,
        refused: Arc<AtomicU64>,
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
        server.transport_config(transport());
        let (socket, buffers) = udp_socket(listen)?;
        let listen = socket.local_addr()?;
        let counters = Arc::new(ServerCounters::default());
        let slots: Arc<[watch::Sender<Offer>; SLOTS]> =
            Arc::new(std::array::from_fn(|_| watch::Sender::new(None)));
        let link = {
            let (slots, counters) = (slots.clone(), counters.clone());
            let ca = m.ca;
            LinkThread::spawn(socket, Some(server), move |endpoint, stop| async move {
                accept_loop(&endpoint, slots, counters, refused, ca, stop).await;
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
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ServerStats {
            listen: self.listen.to_string(),
            buffers: self.buffers,
            connections: n(&c.connections),
            refused: n(&c.refused),
            offered: n(&c.offered),
            sent: n(&c.sent),
            superseded: n(&c.superseded),
            reset: n(&c.reset),
            bytes: n(&c.bytes),
        }
    }
}

async fn accept_loop(
    endpoint: &quinn::Endpoint,
    slots: Arc<[watch::Sender<Offer>; SLOTS]>,
    counters: Arc<ServerCounters>,
    refused: Arc<AtomicU64>,
    ca: Vec<u8>,
    mut stop: watch::Receiver<bool>,
) {
    let ca: Arc<[u8]> = ca.into();
    loop {
        let incoming = tokio::select! {
            i = endpoint.accept() => match i { Some(i) => i, None => return },
            _ = stop.changed() => return,
        };
        let (slots, counters, refused, ca) =
            (slots.clone(), counters.clone(), refused.clone(), ca.clone());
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
            match peer_role(&conn, &ca, Usage::Client) {
                Ok(role) if role.may_watch() => {}
                _ => {
                    refuse();
                    conn.close(quinn::VarInt::from_u32(1), b"role may not watch");
                    return;
                }
            }
            counters.connections.fetch_add(1, Ordering::Relaxed);
            let feeds: Vec<_> = slots
                .iter()
                .map(|s| {
                    let mut rx = s.subscribe();
                    // A console that joins gets the current frame of every slot at once.
                    rx.mark_changed();
                    let before = rx.borrow().as_ref().map(|(seq, _)| seq - 1);
                    tokio::spawn(feed(conn.clone(), rx, before, counters.clone()))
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
        });
    }
}

/// Send one slot's frames to one console, newest first and one at a time; `last` is the
/// sequence number before the first this console may get.
async fn feed(
    conn: quinn::Connection,
    mut rx: watch::Receiver<Offer>,
    mut last: Option<u64>,
    c: Arc<ServerCounters>,
) {
    while rx.changed().await.is_ok() {
        let Some((seq, msg)) = rx.borrow_and_update().clone() else {
            continue;
        };
        c.superseded.fetch_add(
            seq.saturating_sub(last.map_or(1, |l| l + 1)),
            Ordering::Relaxed,
        );
        last = Some(seq);
        let Ok(mut stream) = conn.open_uni().await else {
            return;
        };
        // Past STALL the frame is dropped for a newer one, but only once there is one: the
        // newest frame always arrives, however slowly (a roadmap, a replay's last frame).
        // Done when the console has acknowledged all of it (`stopped`), not when quinn has
        // buffered it: only then is at most one frame per slot in flight, none queued in the
        // send buffer behind it.
        let send = async {
            stream.write_all(&msg).await.map_err(|_| ())?;
            stream.finish().map_err(|_| ())?;
            match stream.stopped().await {
                Ok(None) => Ok(()),
                _ => Err(()),
            }
        };
        let written = {
            let mut write = std::pin::pin!(send);
            match tokio::time::timeout(STALL, &mut write).await {
                Ok(r) => Some(r),
                Err(_) => tokio::select! {
                    r = &mut write => Some(r),
                    newer = rx.changed() => {
                        if newer.is_err() {
                            return;
                        }
                        // Seen here; the loop's next `changed` must still see it.
                        rx.mark_changed();
                        None
                    }
                },
            }
        };
        match written {
            Some(Ok(())) => {
                c.sent.fetch_add(1, Ordering::Relaxed);
                c.bytes.fetch_add(msg.len() as u64, Ordering::Relaxed);
            }
            // The console stopped the stream (too large for it) or the link went: go on unless
            // the connection is gone.
            Some(Err(())) if conn.close_reason().is_none() => {
                c.reset.fetch_add(1, Ordering::Relaxed);
            }
            Some(Err(())) => return,
            None => {
                let _ = stream.reset(quinn::VarInt::from_u32(0));
                c.reset.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The remote's end.

/// What the remote's end did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ClientStats {
    /// Where it connected.
    pub connect: String,
    /// Socket buffers obtained.
    pub buffers: Buffers,
    /// Handshakes completed on this side with a server of the site's role (in TLS 1.3 the site
    /// can still refuse this end's certificate after that: the link then closes at once).
    pub connections: u64,
    /// Attempts that failed (no site, TLS refused, wrong server role).
    pub failed_attempts: u64,
    /// The last failure, if any.
    pub last_error: Option<String>,
    /// Frame messages received whole (handed to the viewer, which checks them).
    pub received: u64,
    /// Streams the site reset (a frame that stalled) or that broke off.
    pub broken: u64,
    /// Messages over [`MAX_FRAME_BYTES`] (dropped unread).
    pub too_large: u64,
    /// Bytes received whole.
    pub bytes: u64,
}

#[derive(Default)]
struct ClientCounters {
    connections: AtomicU64,
    failed: AtomicU64,
    received: AtomicU64,
    broken: AtomicU64,
    too_large: AtomicU64,
    bytes: AtomicU64,
    last_error: std::sync::Mutex<Option<String>>,
}

/// The remote's end: dials the site, re-dials when the link drops, and hands every frame to the
/// viewer's sink.
pub struct VideoClient {
    link: LinkThread,
    counters: Arc<ClientCounters>,
    connect: SocketAddr,
    buffers: Buffers,
}

impl VideoClient {
    /// Dial `connect` (server name: its IP address, which the site's certificate carries) with
    /// this gateway's certificate.
    pub fn start(
        connect: SocketAddr,
        files: &TlsFiles,
        sink: FrameSink,
    ) -> anyhow::Result<VideoClient> {
        let m = material(files)?;
        let mut tls = rustls::ClientConfig::builder_with_provider(provider())
            .with_protocol_versions(&[&rustls::version::TLS13])
            .context("TLS 1.3")?
            .with_root_certificates(m.roots.clone())
            .with_client_auth_cert(vec![m.cert.clone()], m.key.clone_key())
            .with_context(|| format!("{}: certificate and key", files.cert))?;
        tls.alpn_protocols = vec![ALPN.to_vec()];
        let mut client = quinn::ClientConfig::new(Arc::new(
            QuicClientConfig::try_from(tls).context("QUIC client TLS")?,
        ));
        client.transport_config(transport());
        let bind = match (connect.ip().is_loopback(), connect.ip()) {
            (true, IpAddr::V4(_)) => SocketAddr::from((Ipv4Addr::LOCALHOST, 0)),
            (true, IpAddr::V6(_)) => SocketAddr::from((Ipv6Addr::LOCALHOST, 0)),
            (false, IpAddr::V4(_)) => SocketAddr::from((Ipv4Addr::UNSPECIFIED, 0)),
            (false, IpAddr::V6(_)) => SocketAddr::from((Ipv6Addr::UNSPECIFIED, 0)),
        };
        let (socket, buffers) = udp_socket(bind)?;
        let counters = Arc::new(ClientCounters::default());
        let link = {
            let counters = counters.clone();
            let ca = m.ca;
            LinkThread::spawn(socket, None, move |mut endpoint, stop| async move {
                endpoint.set_default_client_config(client);
                dial_loop(&endpoint, connect, &ca, &sink, &counters, stop).await;
            })?
        };
        Ok(VideoClient {
            link,
            counters,
            connect,
            buffers,
        })
    }

    /// Stop and return the figures.
    pub fn finish(mut self) -> ClientStats {
        self.link.stop();
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ClientStats {
            connect: self.connect.to_string(),
            buffers: self.buffers,
            connections: n(&c.connections),
            failed_attempts: n(&c.failed),
            last_error: c.last_error.lock().ok().and_then(|e| e.clone()),
            received: n(&c.received),
            broken: n(&c.broken),
            too_large: n(&c.too_large),
            bytes: n(&c.bytes),
        }
    }
}

/// How long to wait between attempts to reach the site.
const REDIAL: Duration = Duration::from_millis(500);

async fn dial_loop(
    endpoint: &quinn::Endpoint,
    addr: SocketAddr,
    ca: &[u8],
    sink: &FrameSink,
    c: &Arc<ClientCounters>,
    mut stop: watch::Receiver<bool>,
) {
    let server_name = addr.ip().to_string();
    let fail = |why: String| {
        c.failed.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut e) = c.last_error.lock() {
            *e = Some(why);
        }
    };
    while !*stop.borrow() {
        let attempt = async {
            let conn = endpoint
                .connect(addr, &server_name)
                .map_err(|e| e.to_string())?
                .await
                .map_err(|e| e.to_string())?;
            match peer_role(&conn, ca, Usage::Server) {
                Ok(Role::Site) => Ok(conn),
                Ok(r) => {
                    conn.close(quinn::VarInt::from_u32(1), b"not the site");
                    Err(format!(
                        "the video server's certificate is {r:?}, not the site"
                    ))
                }
                Err(e) => Err(e),
            }
        };
        let result = tokio::select! {
            r = tokio::time::timeout(Duration::from_secs(3), attempt) => r,
            _ = stop.changed() => return,
        };
        let conn = match result {
            Ok(Ok(conn)) => conn,
            Ok(Err(e)) => {
                fail(e);
                sleep_or_stop(&mut stop).await;
                continue;
            }
            Err(_) => {
                fail("timed out".into());
                sleep_or_stop(&mut stop).await;
                continue;
            }
        };
        c.connections.fetch_add(1, Ordering::Relaxed);
        loop {
            let stream = tokio::select! {
                s = conn.accept_uni() => match s { Ok(s) => s, Err(_) => break },
                _ = stop.changed() => return,
            };
            let (sink, c) = (sink.clone(), c.clone());
            tokio::spawn(async move {
                let mut stream = stream;
                match stream.read_to_end(MAX_FRAME_BYTES).await {
                    Ok(msg) => {
                        c.received.fetch_add(1, Ordering::Relaxed);
                        c.bytes.fetch_add(msg.len() as u64, Ordering::Relaxed);
                        sink.ingest(msg, Instant::now());
                    }
                    Err(quinn::ReadToEndError::TooLong) => {
                        c.too_large.fetch_add(1, Ordering::Relaxed);
                        let _ = stream.stop(quinn::VarInt::from_u32(2));
                    }
                    Err(_) => {
                        c.broken.fetch_add(1, Ordering::Relaxed);
                    }
                }
            });
        }
        sleep_or_stop(&mut stop).await;
    }
}

async fn sleep_or_stop(stop: &mut watch::Receiver<bool>) {
    tokio::select! {
        _ = tokio::time::sleep(REDIAL) => {}
        _ = stop.changed() => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gateway_core::fluoro::Codec;
    use gateway_core::time::Time;
    use std::path::PathBuf;

    fn pki(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tsg-video-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        certs::Pki::create_dir(&dir, 2).unwrap();
        dir
    }

    fn header(plane: u8, id: u64) -> FrameHeader {
        FrameHeader {
            plane,
            planes: 2,
            kind: Kind::Live,
            codec: Codec::Jpeg,
            bits: 12,
            quality: 80,
            width: 16,
            height: 16,
            window_lo: 0,
            window_hi: 3600,
            stream: 5,
            id,
            captured: Time::from_nanos(id),
            encoded: Time::from_nanos(id),
        }
    }

    fn wait_until(what: impl Fn() -> bool) -> bool {
        let end = Instant::now() + Duration::from_secs(10);
        while Instant::now() < end {
            if what() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }

    #[test]
    fn an_operator_receives_the_frames_and_a_site_certificate_or_another_ca_is_refused() {
        let dir = pki("roles");
        let refused = Arc::new(AtomicU64::new(0));
        let server = VideoServer::start(
            "127.0.0.1:0".parse().unwrap(),
            &TlsFiles::in_dir(&dir, "site"),
            refused.clone(),
        )
        .unwrap();
        let addr = server.local_addr();
        let sink = FrameSink::new();
        let operator =
            VideoClient::start(addr, &TlsFiles::in_dir(&dir, "operator"), sink.clone()).unwrap();
        assert!(
            wait_until(|| server.consoles() == 1),
            "the operator connects"
        );
        // A 300 kB frame (bigger than a socket buffer's default and a stream window's share).
        let big = vec![7u8; 300_000];
        server.send(&header(0, 2), header(0, 2).encode(&big));
        server.send(&header(1, 3), header(1, 3).encode(b"b"));
        assert!(wait_until(|| sink.stats().received == [1, 1]));

        // A client presenting the site's own certificate is of no watching role; a
        // certificate from another CA fails the handshake.
        let wrong_sink = FrameSink::new();
        let wrong_role =
            VideoClient::start(addr, &TlsFiles::in_dir(&dir, "site"), wrong_sink.clone()).unwrap();
        let other = pki("other-ca");
        let mut foreign = TlsFiles::in_dir(&other, "operator");
        foreign.ca = TlsFiles::in_dir(&dir, "operator").ca;
        let foreign_sink = FrameSink::new();
        let intruder = VideoClient::start(addr, &foreign, foreign_sink.clone()).unwrap();
        assert!(wait_until(|| refused.load(Ordering::Relaxed) >= 2));
        server.send(&header(0, 4), header(0, 4).encode(b"a"));
        assert!(wait_until(|| sink.stats().received == [2, 1]));
        std::thread::sleep(Duration::from_millis(200));
        assert_eq!(wrong_sink.stats().received, [0, 0]);
        assert_eq!(foreign_sink.stats().received, [0, 0]);
        assert_eq!(intruder.finish().received, 0);
        drop(wrong_role);
        let op = operator.finish();
        assert_eq!((op.connections, op.received, op.too_large), (1, 3, 0));
        assert!(op.bytes > 300_000);
        assert!(op.buffers.rcvbuf > 0);
        let s = server.finish();
        assert_eq!(s.connections, 1, "only the operator was kept");
        // Observers (proctors) and staff may watch.
        for role in ["observer", "staff"] {
            let server = VideoServer::start(
                "127.0.0.1:0".parse().unwrap(),
                &TlsFiles::in_dir(&dir, "site"),
                Arc::new(AtomicU64::new(0)),
            )
            .unwrap();
            let c = VideoClient::start(
                server.local_addr(),
                &TlsFiles::in_dir(&dir, role),
                FrameSink::new(),
            )
            .unwrap();
            assert!(wait_until(|| server.consoles() == 1), "{role} watches");
            drop(c);
        }
        assert!(s.refused >= 2);
        assert_eq!(s.offered, 3);
    }

    #[test]
    fn the_remote_refuses_a_server_that_is_not_the_site() {
        let dir = pki("not-site");
        let impostor = VideoServer::start(
            "127.0.0.1:0".parse().unwrap(),
            &TlsFiles::in_dir(&dir, "observer"),
            Arc::new(AtomicU64::new(0)),
        )
        .unwrap();
        let sink = FrameSink::new();
        let client = VideoClient::start(
            impostor.local_addr(),
            &TlsFiles::in_dir(&dir, "operator"),
            sink.clone(),
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(800));
        impostor.send(&header(0, 2), header(0, 2).encode(b"x"));
        std::thread::sleep(Duration::from_millis(300));
        let c = client.finish();
        assert_eq!(c.connections, 0);
        assert!(c.failed_attempts >= 1);
        let why = c.last_error.unwrap_or_default();
        assert!(why.contains("not the site"), "{why}");
        assert_eq!(sink.stats().received, [0, 0]);
    }

    #[test]
    fn frames_offered_faster_than_they_go_are_superseded_not_queued() {
        let dir = pki("latest");
        let server = VideoServer::start(
            "127.0.0.1:0".parse().unwrap(),
            &TlsFiles::in_dir(&dir, "site"),
            Arc::new(AtomicU64::new(0)),
        )
        .unwrap();
        let sink = FrameSink::new();
        let client = VideoClient::start(
            server.local_addr(),
            &TlsFiles::in_dir(&dir, "operator"),
            sink.clone(),
        )
        .unwrap();
        assert!(wait_until(|| server.consoles() == 1));
        // 200 frames of 512 KiB offered back to back: far more than loopback QUIC carries in the
        // time it takes to offer them.
        // Built first, so that offering them takes microseconds.
        let payload = vec![1u8; 1 << 19];
        let frames: Vec<_> = (1..=200)
            .map(|id| (header(0, id), header(0, id).encode(&payload)))
            .collect();
        for (h, msg) in frames {
            server.send(&h, msg);
        }
        // The newest arrives, with at most the one in flight before it: nothing queued.
        let arrived = wait_until(|| sink.waiting(0).is_some_and(|h| h.id == 200));
        let last = sink.waiting(0).map(|h| h.id);
        let c = client.finish();
        let s = server.finish();
        assert!(arrived, "newest not delivered: last {last:?}, {s:?}, {c:?}");
        assert_eq!(s.offered, 200);
        // The first and the newest, at most a few between. (This does not isolate the wait
        // for acknowledgement: with quinn's send buffer as the limit it passes too when the
        // offers are instant; the queue showed only with offers spread out under load.)
        assert!(s.sent <= 5, "sent {} of 200", s.sent);
        assert_eq!(s.sent + s.superseded + s.reset, 200, "{s:?}");
        assert_eq!(c.received, s.sent);
    }

    #[test]
    fn the_default_address_is_the_zenoh_port_plus_one() {
        assert_eq!(
            default_addr("quic/127.0.0.1:7447"),
            Some("127.0.0.1:7448".parse().unwrap())
        );
        assert_eq!(
            default_addr("quic/[::1]:9000?rel=1"),
            Some("[::1]:9001".parse().unwrap())
        );
        assert_eq!(default_addr("quic/localhost:7447"), None);
        assert_eq!(default_addr("quic/127.0.0.1:65535"), None);
    }
}
