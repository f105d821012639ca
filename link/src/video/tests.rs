//! The link over real sockets on loopback (the send policy itself is tested in core, in
//! simulated time: `gateway_core::fluoro::feed`).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::*;
use gateway_core::fluoro::{Codec, FrameHeader};
use gateway_core::gate::CertPolicy;
use gateway_core::time::Time;

/// A console's sink for the tests: counts whole messages per plane, keeps the newest header.
#[derive(Default)]
struct Sink {
    received: Mutex<[u64; 2]>,
    newest: Mutex<[Option<FrameHeader>; 2]>,
}

impl FrameIngest for Sink {
    fn ingest(&self, msg: Vec<u8>, _at: Instant) {
        if let Ok((h, _)) = FrameHeader::decode(&msg) {
            let p = usize::from(h.plane.min(1));
            self.received.lock().unwrap()[p] += 1;
            self.newest.lock().unwrap()[p] = Some(h);
        }
    }
}

impl Sink {
    fn new() -> Arc<Sink> {
        Arc::new(Sink::default())
    }
    fn received(&self) -> [u64; 2] {
        *self.received.lock().unwrap()
    }
    fn newest(&self, plane: usize) -> Option<FrameHeader> {
        self.newest.lock().unwrap()[plane]
    }
}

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

/// A video server on a free loopback port with `role`'s certificate from `dir`.
fn serve(dir: &std::path::Path, role: &str) -> VideoServer {
    let refused = Arc::new(AtomicU64::new(0));
    VideoServer::start(
        "127.0.0.1:0".parse().unwrap(),
        &TlsFiles::in_dir(dir, role),
        refused,
        CertPolicy::default(),
    )
    .unwrap()
}

/// A console watching `addr` with `role`'s certificate from `dir`, and what it receives.
fn watch(addr: SocketAddr, dir: &std::path::Path, role: &str) -> (VideoClient, Arc<Sink>) {
    let sink = Sink::new();
    let client = VideoClient::start(addr, &TlsFiles::in_dir(dir, role), sink.clone()).unwrap();
    (client, sink)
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
        CertPolicy::default(),
    )
    .unwrap();
    let addr = server.local_addr();
    let sink = Sink::new();
    let operator = VideoClient::start(
        addr,
        &TlsFiles::in_dir(&dir, "operator"),
        sink.clone() as Arc<dyn FrameIngest>,
    )
    .unwrap();
    assert!(
        wait_until(|| server.consoles() == 1),
        "the operator connects"
    );
    // A 300 kB frame (bigger than a socket buffer's default and a stream window's share).
    let big = vec![7u8; 300_000];
    server.send(&header(0, 2), header(0, 2).encode(&big));
    server.send(&header(1, 3), header(1, 3).encode(b"b"));
    assert!(wait_until(|| sink.received() == [1, 1]));

    // A client presenting the site's own certificate is of no watching role; a
    // certificate from another CA fails the handshake.
    let wrong_sink = Sink::new();
    let wrong_role = VideoClient::start(
        addr,
        &TlsFiles::in_dir(&dir, "site"),
        wrong_sink.clone() as Arc<dyn FrameIngest>,
    )
    .unwrap();
    let other = pki("other-ca");
    let mut foreign = TlsFiles::in_dir(&other, "operator");
    foreign.ca = TlsFiles::in_dir(&dir, "operator").ca;
    let foreign_sink = Sink::new();
    let intruder =
        VideoClient::start(addr, &foreign, foreign_sink.clone() as Arc<dyn FrameIngest>).unwrap();
    assert!(wait_until(|| refused.load(Ordering::Relaxed) >= 2));
    server.send(&header(0, 4), header(0, 4).encode(b"a"));
    assert!(wait_until(|| sink.received() == [2, 1]));
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(wrong_sink.received(), [0, 0]);
    assert_eq!(foreign_sink.received(), [0, 0]);
    assert_eq!(intruder.finish().received, 0);
    drop(wrong_role);
    let op = operator.finish();
    assert_eq!((op.connections, op.received, op.too_large), (1, 3, 0));
    assert!(op.bytes > 300_000);
    assert!(op.buffers.rcvbuf > 0);
    // quinn's own counts of the connection are added when it ends: 300 kB are over 200 packets.
    assert!(wait_until(|| server.stats().packets_sent > 200));
    let s = server.finish();
    assert!(s.packets_lost <= s.packets_sent && s.congestion_events <= s.packets_lost);
    assert_eq!(s.connections, 1, "only the operator was kept");
    // Observers (proctors) and staff may watch.
    for role in ["observer", "staff"] {
        let server = serve(&dir, "site");
        let (c, _) = watch(server.local_addr(), &dir, role);
        assert!(wait_until(|| server.consoles() == 1), "{role} watches");
        drop(c);
    }
    assert!(s.refused >= 2);
    assert_eq!(s.offered, 3);
}

#[test]
fn the_remote_refuses_a_server_that_is_not_the_site() {
    let dir = pki("not-site");
    let impostor = serve(&dir, "observer");
    let (client, sink) = watch(impostor.local_addr(), &dir, "operator");
    std::thread::sleep(Duration::from_millis(800));
    impostor.send(&header(0, 2), header(0, 2).encode(b"x"));
    std::thread::sleep(Duration::from_millis(300));
    let c = client.finish();
    assert_eq!(c.connections, 0);
    assert!(c.failed_attempts >= 1);
    // Refused by TLS already: an observer's certificate is a client's, not a server's
    // (`certs::Pki::issue`); the role check behind it ("not the site") stays for any other.
    let why = c.last_error.unwrap_or_default();
    assert!(
        why.contains("extended key usage for server authentication"),
        "{why}"
    );
    assert_eq!(sink.received(), [0, 0]);
}

#[test]
fn frames_offered_faster_than_they_go_are_superseded_not_queued() {
    let dir = pki("latest");
    let server = serve(&dir, "site");
    let (client, sink) = watch(server.local_addr(), &dir, "operator");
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
    let arrived = wait_until(|| sink.newest(0).is_some_and(|h| h.id == 200));
    let last = sink.newest(0).map(|h| h.id);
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

#[test]
fn a_revoked_console_certificate_gets_no_frames() {
    an_operator_the_policy_refuses_gets_no_frames("revoked", |operator| CertPolicy {
        revoked: [operator].into(),
        operators: None,
    });
}

#[test]
fn an_operator_the_site_has_not_credentialed_gets_no_frames() {
    // Another hospital's operator, of the same CA: this site lists none of its own here.
    an_operator_the_policy_refuses_gets_no_frames("uncredentialed", |_| CertPolicy {
        revoked: Default::default(),
        operators: Some(Default::default()),
    });
}

fn an_operator_the_policy_refuses_gets_no_frames(
    name: &str,
    policy: impl Fn(gateway_core::gate::Digest) -> CertPolicy,
) {
    let dir = pki(name);
    let operator_cert = certs::pki::load_identity(&dir, "operator")
        .unwrap()
        .cert_der()
        .unwrap();
    let refused = Arc::new(AtomicU64::new(0));
    let server = VideoServer::start(
        "127.0.0.1:0".parse().unwrap(),
        &TlsFiles::in_dir(&dir, "site"),
        refused.clone(),
        policy(certs::identity::fingerprint(&operator_cert)),
    )
    .unwrap();
    let (revoked, revoked_sink) = watch(server.local_addr(), &dir, "operator");
    let (observer, observer_sink) = watch(server.local_addr(), &dir, "observer");
    assert!(
        wait_until(|| server.consoles() == 1),
        "the observer watches"
    );
    assert!(wait_until(|| refused.load(Ordering::Relaxed) >= 1));
    server.send(&header(0, 2), header(0, 2).encode(b"frame"));
    assert!(wait_until(|| observer_sink.received() == [1, 0]));
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(revoked_sink.received(), [0, 0]);
    assert_eq!(revoked.finish().received, 0);
    drop(observer);
    assert_eq!(server.finish().connections, 1);
}

#[test]
fn observers_beyond_the_cap_are_turned_away_the_operator_never_is() {
    const CAP: usize = certs::Role::MAX_WATCHING_OBSERVERS;
    let dir = pki("cap");
    let server = serve(&dir, "site");
    let addr = server.local_addr();
    let mut consoles: Vec<_> = (0..CAP + 3)
        .map(|_| watch(addr, &dir, "observer"))
        .collect();
    assert!(wait_until(|| server.consoles() == CAP));
    assert!(wait_until(|| server.stats().over_capacity >= 3));
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.consoles(), CAP, "never more observers than the cap");
    // The operator joins a full house: it is not turned away.
    let (operator, operator_sink) = watch(addr, &dir, "operator");
    assert!(wait_until(|| server.consoles() == CAP + 1));
    // Those inside get frames.
    server.send(&header(0, 2), header(0, 2).encode(b"frame"));
    assert!(wait_until(|| operator_sink.received() == [1, 0]));
    assert!(wait_until(|| consoles
        .iter()
        .filter(|(_, sink)| sink.received() == [1, 0])
        .count()
        == CAP));
    // An observer leaves: a waiting one (they re-dial) takes its place.
    let inside = consoles
        .iter()
        .position(|(_, sink)| sink.received() == [1, 0])
        .unwrap();
    let (leaving, _) = consoles.swap_remove(inside);
    let connections = server.stats().connections;
    drop(leaving.finish());
    assert!(wait_until(|| server.stats().connections > connections));
    assert!(wait_until(|| server.consoles() == CAP + 1));
    for (c, _) in consoles {
        drop(c.finish());
    }
    drop(operator.finish());
    let s = server.finish();
    assert!(s.over_capacity >= 3, "{}", s.over_capacity);
}

#[test]
fn a_hostile_console_can_open_no_stream_towards_the_site_and_others_still_get_frames() {
    let dir = pki("hostile");
    let server = serve(&dir, "site");
    let addr = server.local_addr();
    let (honest, honest_sink) = watch(addr, &dir, "observer");
    // A console of its own making (a real operator certificate, but not our client): it tries
    // to open streams towards the site, as the 64 × 4 MiB windows of defect 5 invited.
    let m = material(&TlsFiles::in_dir(&dir, "operator")).unwrap();
    let mut tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .unwrap()
        .with_root_certificates(m.roots.clone())
        .with_client_auth_cert(vec![m.cert.clone()], m.key.clone_key())
        .unwrap();
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let client = quinn::ClientConfig::new(Arc::new(
        quinn::crypto::rustls::QuicClientConfig::try_from(tls).unwrap(),
    ));
    let rt = runtime().unwrap();
    let (uni, bi, datagrams) = rt.block_on(async {
        let mut endpoint = quinn::Endpoint::client("127.0.0.1:0".parse().unwrap()).unwrap();
        endpoint.set_default_client_config(client);
        let conn = endpoint.connect(addr, "127.0.0.1").unwrap().await.unwrap();
        let wait = Duration::from_millis(800);
        let uni = tokio::time::timeout(wait, conn.open_uni()).await.is_ok();
        let bi = tokio::time::timeout(wait, conn.open_bi()).await.is_ok();
        // Datagrams are off at the site: nothing to fill that way either.
        let datagrams = conn.max_datagram_size();
        (uni, bi, datagrams)
    });
    assert!(!uni, "the site granted a unidirectional stream");
    assert!(!bi, "the site granted a bidirectional stream");
    assert_eq!(datagrams, None, "the site accepts datagrams");
    // The honest console still gets what the site sends.
    assert!(wait_until(|| server.consoles() >= 1));
    server.send(&header(0, 9), header(0, 9).encode(b"frame"));
    assert!(wait_until(|| honest_sink.received() == [1, 0]));
    drop(honest.finish());
    drop(server.finish());
}
