use std::io::{Read, Write};
use std::net::TcpStream;

use super::*;
use gateway_core::fluoro::{Codec, FrameHeader};
use gateway_core::time::Time;
use gateway_link::http::HEADER_TIMEOUT;

fn frame(plane: u8, id: u64, codec: Codec, w: u16) -> Vec<u8> {
    frame_in(2, plane, id, codec, w)
}

/// A frame of a single-plane stream.
fn mono(id: u64, codec: Codec, w: u16) -> Vec<u8> {
    frame_in(1, 0, id, codec, w)
}

fn frame_in(planes: u8, plane: u8, id: u64, codec: Codec, w: u16) -> Vec<u8> {
    let pixels: Vec<u16> = (0..usize::from(w) * 8).map(|i| (i % 4000) as u16).collect();
    let payload = codec::encode(codec, &pixels, w, 8, (0, 3600), 70).unwrap();
    FrameHeader {
        plane,
        planes,
        kind: Kind::Live,
        codec,
        bits: 12,
        quality: 70,
        width: w,
        height: 8,
        window_lo: 0,
        window_hi: 3600,
        stream: 9,
        id,
        captured: Time::from_nanos(id * 1_000_000),
        encoded: Time::from_nanos(id * 1_000_000),
    }
    .encode(&payload)
}

#[test]
fn bad_frames_are_dropped_with_a_counted_reason_and_good_ones_shown() {
    let sink = FrameSink::new();
    let mut filter = LatestWins::default();
    let local = |_: Instant| 0u64;
    let now = Instant::now();
    // Garbage, a truncated frame, an unknown codec.
    sink.ingest(b"hello".to_vec(), now);
    let good = frame(0, 5, Codec::Jpeg, 16);
    sink.ingest(good[..good.len() - 3].to_vec(), now);
    let mut bad_codec = good.clone();
    bad_codec[7] = 9;
    sink.ingest(bad_codec, now);
    // A header that says 32 pixels wide on a 16-pixel image: decodes to the wrong size.
    let mut wrong = frame(1, 6, Codec::Png, 16);
    wrong[10..12].copy_from_slice(&32u16.to_le_bytes());
    sink.ingest(wrong, now);
    assert!(sink.decode_pending(&mut filter, &local).is_empty());
    // A good frame is shown; an older one after it is superseded.
    sink.ingest(good.clone(), now);
    assert_eq!(sink.decode_pending(&mut filter, &local).len(), 1);
    sink.ingest(frame(0, 4, Codec::Jpeg, 16), now);
    assert!(sink.decode_pending(&mut filter, &local).is_empty());
    // Two arrive before the decoder runs: only the newer is decoded; an older one arriving
    // after them does not displace it.
    sink.ingest(mono(7, Codec::Png, 16), now);
    sink.ingest(mono(8, Codec::Png, 16), now);
    sink.ingest(mono(6, Codec::Png, 16), now);
    let shown = sink.decode_pending(&mut filter, &local);
    assert_eq!(shown.len(), 1);
    assert_eq!(shown[0].header.id, 8);
    let s = sink.stats();
    assert_eq!(s.dropped.get("too_short"), Some(&1));
    assert_eq!(s.dropped.get("length"), Some(&1));
    assert_eq!(s.dropped.get("codec"), Some(&1));
    assert_eq!(s.dropped.get("wrong_size"), Some(&1));
    assert_eq!(s.dropped.get("superseded"), Some(&2));
    assert_eq!(s.overwritten, 1);
    assert_eq!(s.shown, [2, 0]);
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 8 }));
}

#[test]
fn after_a_site_restart_the_new_stream_is_reported_not_the_old_frame() {
    let sink = FrameSink::new();
    let mut filter = LatestWins::default();
    let local = |_: Instant| 0u64;
    sink.ingest(mono(900, Codec::Png, 16), Instant::now());
    sink.decode_pending(&mut filter, &local);
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 900 }));
    // The restarted site: another stream, its clock and ids from the start again.
    let mut restarted = mono(2, Codec::Png, 16);
    restarted[24..32].copy_from_slice(&77u64.to_le_bytes());
    sink.ingest(restarted, Instant::now());
    assert_eq!(sink.decode_pending(&mut filter, &local).len(), 1);
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 2 }));
}

#[test]
fn with_two_planes_commands_report_the_stalest_and_nothing_until_both_are_shown() {
    let sink = FrameSink::new();
    let mut filter = LatestWins::default();
    let local = |_: Instant| 0u64;
    let mut show = |m: Vec<u8>| {
        sink.ingest(m, Instant::now());
        sink.decode_pending(&mut filter, &local);
    };
    // Plane A only: half the view is missing, so no frame is reported (the site then
    // treats the view as stale and allows no motion).
    show(frame(0, 10, Codec::Png, 16));
    assert_eq!(sink.newest_shown(), None);
    show(frame(1, 11, Codec::Png, 16));
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 10 }));
    // Plane B freezes while A goes on: B's last frame is what commands report, so its age
    // keeps growing at the site even though A is fresh.
    for id in [12, 14, 16, 18] {
        show(frame(0, id, Codec::Png, 16));
    }
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 1, id: 11 }));
    show(frame(1, 19, Codec::Png, 16));
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 18 }));
    // A single-plane stream after a restart: plane A alone is the whole view.
    let mut restarted = mono(2, Codec::Png, 16);
    restarted[24..32].copy_from_slice(&78u64.to_le_bytes());
    show(restarted);
    assert_eq!(sink.newest_shown(), Some(ShownFrame { plane: 0, id: 2 }));
}

#[test]
fn the_viewer_serves_the_page_the_frames_and_the_counters() {
    let sink = FrameSink::new();
    let mut filter = LatestWins::default();
    sink.on_state(0, 0, Some(0));
    sink.ingest(frame(1, 3, Codec::Png, 16), Instant::now());
    sink.decode_pending(&mut filter, &|_| 10_000_000);
    let stop = Arc::new(AtomicBool::new(false));
    let refused = serve(
        "0.0.0.0:0".parse().unwrap(),
        sink.clone(),
        None,
        stop.clone(),
    );
    assert!(refused.is_err());
    let addr = serve("127.0.0.1:0".parse().unwrap(), sink, None, stop.clone()).unwrap();
    let get = |path: &str| {
        let mut s = TcpStream::connect(addr).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: localhost:{}\r\nConnection: close\r\n\r\n",
            addr.port()
        )
        .unwrap();
        let mut out = Vec::new();
        s.read_to_end(&mut out).unwrap();
        let split = out.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        (
            String::from_utf8_lossy(&out[..split]).to_string(),
            out[split + 4..].to_vec(),
        )
    };
    let (head, body) = get("/");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(String::from_utf8_lossy(&body).contains("canvas"));
    let (head, body) = get("/frame/B");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert_eq!(body.len(), 16 + 16 * 8);
    assert_eq!(u16::from_le_bytes([body[0], body[1]]), 16);
    assert_eq!(u64::from_le_bytes(body[4..12].try_into().unwrap()), 3);
    // Captured at 3 ms site time, shown at 10 ms local, offset 0: 7 ms old.
    let age = f32::from_le_bytes(body[12..16].try_into().unwrap());
    assert!((age - 7.0).abs() < 0.01, "{age}");
    assert!(get("/frame/B?have=3").0.starts_with("HTTP/1.1 204"));
    assert!(get("/frame/A").0.starts_with("HTTP/1.1 404"));
    assert!(get("/frame/C").0.starts_with("HTTP/1.1 404"));
    let (_, body) = get("/stats");
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["shown"][1], 1);
    stop.store(true, Ordering::Relaxed);
}

#[test]
fn a_frame_waiting_for_the_decoder_is_replaced_by_a_newer_one_never_by_an_older() {
    let sink = FrameSink::new();
    let now = Instant::now();
    sink.ingest(frame(0, 10, Codec::Jpeg, 16), now);
    // Streams race: an older frame of the same stream arrives after the newer one.
    sink.ingest(frame(0, 8, Codec::Jpeg, 16), now);
    assert_eq!(sink.waiting(0).map(|h| h.id), Some(10));
    sink.ingest(frame(0, 12, Codec::Jpeg, 16), now);
    assert_eq!(sink.waiting(0).map(|h| h.id), Some(12));
    let st = sink.stats();
    assert_eq!(st.overwritten, 1, "{st:?}");
    assert_eq!(st.dropped.get("superseded"), Some(&1), "{st:?}");
    assert_eq!(st.received, [3, 0]);
}

/// `GET /` with `host`, on a fresh connection; the status line.
fn status_for_host(addr: std::net::SocketAddr, host: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET / HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    String::from_utf8_lossy(&out)
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

/// A viewer with nothing to show on a free loopback port, and its stop flag.
fn serve_empty() -> (std::net::SocketAddr, Arc<AtomicBool>) {
    let stop = Arc::new(AtomicBool::new(false));
    let addr = serve(
        "127.0.0.1:0".parse().unwrap(),
        FrameSink::new(),
        None,
        stop.clone(),
    )
    .unwrap();
    (addr, stop)
}

#[test]
fn only_requests_for_localhost_are_answered() {
    let (addr, stop) = serve_empty();
    let port = addr.port();
    for host in [
        format!("localhost:{port}"),
        format!("127.0.0.1:{port}"),
        "localhost".to_string(),
    ] {
        assert!(
            status_for_host(addr, &host).starts_with("HTTP/1.1 200"),
            "{host}"
        );
    }
    // DNS rebinding: a page from another origin whose name resolves to 127.0.0.1.
    for host in [
        format!("evil.example:{port}"),
        format!("localhost:{}", port.wrapping_add(1)),
        "127.0.0.1.evil.example".to_string(),
        String::new(),
    ] {
        assert!(
            status_for_host(addr, &host).starts_with("HTTP/1.1 421"),
            "{host:?}"
        );
    }
    stop.store(true, Ordering::Relaxed);
}

#[test]
fn a_slowloris_neither_holds_the_page_nor_keeps_its_connections() {
    let (addr, stop) = serve_empty();
    let host = format!("localhost:{}", addr.port());
    // 100 clients that send their request head a byte at a time, slowly.
    let mut slow: Vec<TcpStream> = (0..100)
        .map(|_| {
            let mut s = TcpStream::connect(addr).unwrap();
            s.write_all(b"GET / HTTP/1.1\r\nHo").unwrap();
            s
        })
        .collect();
    let started = Instant::now();
    // A real client meanwhile: answered now, not after the slow ones (the old server served one
    // connection at a time and waited 0.5 s per byte).
    for _ in 0..5 {
        assert!(status_for_host(addr, &host).starts_with("HTTP/1.1 200"));
        for s in &mut slow {
            let _ = s.write_all(b"s");
        }
    }
    assert!(
        started.elapsed() < HEADER_TIMEOUT,
        "five page loads took {:?} beside the slowloris",
        started.elapsed()
    );
    // The slow clients are cut off once the head has taken longer than HEADER_TIMEOUT.
    let mut closed = 0;
    for s in &mut slow {
        s.set_read_timeout(Some(HEADER_TIMEOUT * 3)).unwrap();
        let mut buf = [0u8; 256];
        // hyper answers 408 or just closes; either way the read ends.
        match s.read(&mut buf) {
            Ok(_) => closed += 1,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => closed += 1,
            Err(_) => {}
        }
    }
    assert_eq!(closed, slow.len(), "slow connections still open");
    stop.store(true, Ordering::Relaxed);
}
