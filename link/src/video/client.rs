//! The console's end of the fluoroscopy link: dials the site, checks that the server is the
//! site, re-dials when the link drops, and hands every whole frame message to its
//! [`FrameIngest`].

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use quinn::crypto::rustls::QuicClientConfig;
use serde::Serialize;
use tokio::sync::watch;

use certs::identity::Usage;
use certs::{Role, TlsFiles};

use super::{
    material, peer_role, provider, transport, udp_socket, Buffers, End, FrameIngest, LinkThread,
    ALPN, MAX_FRAME_BYTES,
};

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
    /// The connection's smoothed RTT (quinn's estimate), µs; 0 while not connected.
    rtt_us: AtomicU64,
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
        sink: Arc<dyn FrameIngest>,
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
        client.transport_config(transport(End::Console));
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

    /// The link's round-trip time as QUIC estimates it now (smoothed, from its acknowledgements;
    /// sampled every [`RTT_SAMPLE`]), None while not connected.
    pub fn rtt(&self) -> Option<Duration> {
        match self.counters.rtt_us.load(Ordering::Relaxed) {
            0 => None,
            us => Some(Duration::from_micros(us)),
        }
    }

    /// Bytes of frame messages received whole so far.
    pub fn bytes(&self) -> u64 {
        self.counters.bytes.load(Ordering::Relaxed)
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

/// How often the connection's RTT estimate is read: 20 ms (fifty samples a second for the
/// pre-flight check's percentiles).
pub const RTT_SAMPLE: Duration = Duration::from_millis(20);

async fn dial_loop(
    endpoint: &quinn::Endpoint,
    addr: SocketAddr,
    ca: &[u8],
    sink: &Arc<dyn FrameIngest>,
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
                Ok((Role::Site, _)) => Ok(conn),
                Ok((r, _)) => {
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
        let mut sample = tokio::time::interval(RTT_SAMPLE);
        loop {
            let stream = tokio::select! {
                s = conn.accept_uni() => match s { Ok(s) => s, Err(_) => break },
                _ = sample.tick() => {
                    let us = conn.rtt().as_micros().clamp(1, u128::from(u64::MAX)) as u64;
                    c.rtt_us.store(us, Ordering::Relaxed);
                    continue;
                }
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
        c.rtt_us.store(0, Ordering::Relaxed);
        sleep_or_stop(&mut stop).await;
    }
}

async fn sleep_or_stop(stop: &mut watch::Receiver<bool>) {
    tokio::select! {
        _ = tokio::time::sleep(REDIAL) => {}
        _ = stop.changed() => {}
    }
}
