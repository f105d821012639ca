//! The site's live Foxglove WebSocket (issue #16), from a client written here from Foxglove's
//! ws-protocol v1 spec (https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md): it asks
//! for Foxglove's subprotocol, reads the server's info and channels, subscribes by channel id as
//! Foxglove does, and decodes the binary Message Data it receives. Against a real site (the
//! simulator, its biplane C-arm) with an operator driving.

use std::collections::HashMap;
use std::net::TcpStream;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use base64::Engine;
use serde_json::{json, Value};
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use gateway_core::record::proto::CompressedImage;
use gateway_core::record::schema::SITE_CHANNELS;
use gateway_core::record::Schema;

use crate::common::*;

type Socket = WebSocket<MaybeTlsStream<TcpStream>>;

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// Open the socket at `port` with these request headers; the HTTP status when refused.
fn open(port: u16, headers: &[(&'static str, &str)]) -> Result<(Socket, Option<String>), u16> {
    let mut req = format!("ws://127.0.0.1:{port}/")
        .into_client_request()
        .unwrap();
    for (k, v) in headers {
        req.headers_mut()
            .insert(*k, HeaderValue::from_str(v).unwrap());
    }
    match tungstenite::connect(req) {
        Ok((ws, resp)) => {
            if let MaybeTlsStream::Plain(s) = ws.get_ref() {
                s.set_read_timeout(Some(Duration::from_millis(200)))
                    .unwrap();
            }
            let protocol = resp
                .headers()
                .get("sec-websocket-protocol")
                .and_then(|v| v.to_str().ok())
                .map(str::to_string);
            Ok((ws, protocol))
        }
        Err(tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("ws://127.0.0.1:{port}/: {e}"),
    }
}

/// As Foxglove connects.
fn foxglove(port: u16) -> Socket {
    let (ws, protocol) = open(port, &[("sec-websocket-protocol", "foxglove.websocket.v1")])
        .unwrap_or_else(|s| panic!("refused with {s}"));
    assert_eq!(protocol.as_deref(), Some("foxglove.websocket.v1"));
    ws
}

/// What arrives on the socket.
#[derive(Debug)]
enum Got {
    Text(Value),
    /// Message Data: subscription id, log time (Unix ns), payload, when received (Unix ns).
    Data(u32, u64, Vec<u8>, u64),
    Closed,
}

/// The next message, or none within the read timeout.
fn next(ws: &mut Socket) -> Option<Got> {
    match ws.read() {
        Ok(Message::Text(t)) => Some(Got::Text(serde_json::from_str(t.as_str()).unwrap())),
        Ok(Message::Binary(b)) => {
            let got = unix_ns();
            assert!(b.len() >= 13, "a Message Data is at least 13 bytes");
            assert_eq!(b[0], 0x01, "Message Data's opcode");
            let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
            let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
            Some(Got::Data(sub, t, b[13..].to_vec(), got))
        }
        Ok(_) => None,
        Err(tungstenite::Error::Io(e))
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            None
        }
        Err(_) => Some(Got::Closed),
    }
}

/// Everything for `secs`.
fn collect(ws: &mut Socket, secs: f64) -> Vec<Got> {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let mut all = Vec::new();
    while Instant::now() < end {
        match next(ws) {
            Some(Got::Closed) => {
                all.push(Got::Closed);
                break;
            }
            Some(g) => all.push(g),
            None => {}
        }
    }
    all
}

fn send(ws: &mut Socket, v: Value) {
    ws.send(Message::text(v.to_string())).unwrap();
}

fn statuses(all: &[Got]) -> Vec<&Value> {
    all.iter()
        .filter_map(|g| match g {
            Got::Text(v) if v["op"] == "status" => Some(v),
            _ => None,
        })
        .collect()
}

/// The messages of a JSON channel's subscription: log time, message, when received.
fn data_of(all: &[Got], sub: u32) -> Vec<(u64, Value, u64)> {
    payloads_of(all, sub)
        .map(|(t, b, at)| {
            let v =
                serde_json::from_slice(b).unwrap_or_else(|e| panic!("payload is not JSON: {e}"));
            (t, v, at)
        })
        .collect()
}

/// The messages of an image channel's subscription, decoded from protobuf.
fn images_of(all: &[Got], sub: u32) -> Vec<(u64, CompressedImage, u64)> {
    payloads_of(all, sub)
        .map(|(t, b, at)| {
            let image = CompressedImage::decode(b)
                .unwrap_or_else(|e| panic!("not a foxglove.CompressedImage: {e}"));
            (t, image, at)
        })
        .collect()
}

fn payloads_of(all: &[Got], sub: u32) -> impl Iterator<Item = (u64, &[u8], u64)> {
    all.iter().filter_map(move |g| match g {
        Got::Data(s, t, b, at) if *s == sub => Some((*t, &b[..], *at)),
        _ => None,
    })
}

/// Foxglove, live: the server's info and the recording's channels (topics, schemas), then what
/// it subscribes to and nothing else: the arm's URDF at once (it is recorded once, at the start),
/// both fluoroscopy planes as images that decode, the arm's poses, the supervisor's ticks; an
/// unsubscribed channel stops. Bad requests get a status and change nothing; a page from
/// another origin, a request for another host, a client without Foxglove's subprotocol and one
/// too many are refused at the upgrade; a client that stops reading is closed and slows no one.
/// Nothing of it reaches control: the operator drives throughout.
#[test]
fn foxglove_gets_the_recordings_channels_live_and_nothing_it_sends_reaches_the_site() {
    let (_serial, dir, pki, port) = setup("foxglove");
    let fox = free_tcp_port();
    let extra = format!("[foxglove]\nenabled = true\nlisten = \"127.0.0.1:{fox}\"\n");
    let site = Site::in_dir(&dir, port, &extra, 60.0);
    wait_for_line(
        &site,
        &format!("site: Foxglove WebSocket at ws://127.0.0.1:{fox}/"),
        Duration::from_secs(20),
    );
    let operator_report = dir.0.join("operator.json");
    let operator = rearming_operator(&dir.0, &pki, port, 30.0, &operator_report);
    let reap = Reap(operator.id());

    // Refused at the upgrade, before any data.
    let proto = ("sec-websocket-protocol", "foxglove.websocket.v1");
    assert_eq!(open(fox, &[]).err(), Some(400), "without the subprotocol");
    assert_eq!(
        open(fox, &[proto, ("origin", "https://evil.example")]).err(),
        Some(403),
        "a page from elsewhere"
    );
    assert_eq!(
        open(fox, &[proto, ("host", &format!("rebound.example:{fox}"))]).err(),
        Some(421),
        "a name that only resolves to loopback"
    );

    let mut ws = foxglove(fox);
    let hello = collect(&mut ws, 0.5);
    let texts: Vec<&Value> = hello
        .iter()
        .filter_map(|g| match g {
            Got::Text(v) => Some(v),
            _ => None,
        })
        .collect();
    assert_eq!(texts[0]["op"], "serverInfo", "{texts:?}");
    assert_eq!(
        texts[0]["capabilities"],
        json!([]),
        "read-only: no capability"
    );
    assert_eq!(texts[1]["op"], "advertise", "{texts:?}");
    let channels = texts[1]["channels"].as_array().unwrap();
    // The recording's channels, one for one.
    assert_eq!(channels.len(), SITE_CHANNELS.len());
    let mut id = HashMap::new();
    for spec in SITE_CHANNELS.iter() {
        let c = channels
            .iter()
            .find(|c| c["topic"] == spec.topic)
            .unwrap_or_else(|| panic!("{} not advertised", spec.topic));
        assert_eq!(c["encoding"], spec.schema.message_encoding());
        assert_eq!(c["schemaEncoding"], spec.schema.encoding());
        assert_eq!(c["schemaName"], spec.schema_name);
        // A JSON Schema as its text; the images' protobuf descriptor set in base64 (the spec's
        // Advertise example).
        let schema = c["schema"].as_str().unwrap();
        match spec.schema {
            Schema::Json(text) => assert_eq!(schema, text),
            Schema::Protobuf(set) => assert_eq!(
                base64::engine::general_purpose::STANDARD
                    .decode(schema)
                    .unwrap(),
                set
            ),
        }
        id.insert(spec.topic, c["id"].as_u64().unwrap() as u32);
    }
    let wanted = [
        ("/robot_description", 10),
        ("/site/fluoro/A", 11),
        ("/site/fluoro/B", 12),
        ("/tf", 13),
        ("/site/tick", 14),
    ];
    let subscriptions: Vec<Value> = wanted
        .iter()
        .map(|(t, s)| json!({"id": s, "channelId": id[t]}))
        .collect();
    send(
        &mut ws,
        json!({"op": "subscribe", "subscriptions": subscriptions}),
    );
    let all = collect(&mut ws, 4.0);
    assert!(statuses(&all).is_empty(), "{:?}", statuses(&all));
    let subs: Vec<u32> = wanted.iter().map(|(_, s)| *s).collect();
    assert!(
        all.iter()
            .all(|g| !matches!(g, Got::Data(s, ..) if !subs.contains(s))),
        "data for a subscription never made"
    );
    let urdf = data_of(&all, 10);
    assert_eq!(urdf.len(), 1, "the URDF once, at the subscription");
    assert!(
        urdf[0].1["data"].as_str().unwrap().contains("<robot"),
        "{}",
        urdf[0].1
    );
    let now = unix_ns();
    let mut lag_ms = Vec::new();
    for (plane, sub) in [("A", 11), ("B", 12)] {
        let frames = images_of(&all, sub);
        // 15 pulses a second per plane, over 4 s.
        assert!(frames.len() >= 30, "plane {plane}: {} frames", frames.len());
        for (t, img, got) in &frames {
            assert_eq!(img.frame_id, format!("plane_{plane}"));
            let magic: &[u8] = match img.format.as_str() {
                "jpeg" => &[0xff, 0xd8, 0xff],
                "png" => b"\x89PNG",
                f => panic!("format {f}"),
            };
            assert!(
                img.data.starts_with(magic),
                "plane {plane}: not a {}",
                img.format
            );
            // The image's own time is its capture, the message's log time.
            assert_eq!(img.unix_ns, *t);
            assert!(
                *t <= now && now - t < 10_000_000_000,
                "log time {t}, now {now}"
            );
            lag_ms.push((*got as f64 - *t as f64) / 1e6);
        }
    }
    let poses = data_of(&all, 13);
    assert!(poses.len() >= 100, "{} poses in 4 s (50 Hz)", poses.len());
    for (_, p, _) in &poses {
        let magnet = p["transforms"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["child_frame_id"] == "magnet")
            .unwrap_or_else(|| panic!("no magnet in {p}"));
        assert!(magnet["translation"]["x"].as_f64().unwrap().is_finite());
    }
    let mut pose_lag: Vec<f64> = poses
        .iter()
        .map(|(t, _, got)| (*got as f64 - *t as f64) / 1e6)
        .collect();
    let ticks = data_of(&all, 14);
    assert!(ticks.len() >= 1000, "{} ticks in 4 s", ticks.len());
    assert!(ticks.windows(2).all(|w| w[0].0 <= w[1].0), "ticks in order");

    // Bad requests: a status each, and the subscriptions stand.
    ws.send(Message::binary(vec![0x01, 0, 0, 0, 0, b'x']))
        .unwrap();
    for bad in [
        json!("not an object"),
        json!({"op": "subscribe", "subscriptions": [{"id": 99, "channelId": 999}]}),
        json!({"op": "advertise", "channels": [{"id": 1, "topic": "/site/command", "encoding": "json", "schemaName": "x"}]}),
        json!({"op": "setParameters", "parameters": [{"name": "/supervisor/max_speed", "value": 10}]}),
    ] {
        send(&mut ws, bad);
    }
    // And the pose channel is unsubscribed.
    send(
        &mut ws,
        json!({"op": "unsubscribe", "subscriptionIds": [13]}),
    );
    let after = collect(&mut ws, 1.0);
    let said = statuses(&after);
    assert_eq!(said.len(), 5, "{said:?}");
    assert!(said.iter().all(|s| s["level"] == 2), "{said:?}");
    assert!(
        images_of(&after, 11).len() >= 5,
        "frames go on after the bad requests"
    );
    let late = collect(&mut ws, 1.0);
    assert!(data_of(&late, 13).is_empty(), "poses after unsubscribing");
    assert!(data_of(&late, 14).len() >= 200, "ticks go on");

    // Four clients at most (foxglove.max_clients): the fifth is refused.
    let others: Vec<Socket> = (0..3).map(|_| foxglove(fox)).collect();
    assert_eq!(open(fox, &[proto]).err(), Some(503), "one client too many");
    drop(others);

    // A client that subscribes to both planes and stops reading: closed, and this one is fed on.
    let waited = Instant::now();
    let mut stalled = loop {
        match open(fox, &[proto]) {
            Ok((s, _)) => break s,
            Err(503) if waited.elapsed() < Duration::from_secs(5) => {
                std::thread::sleep(Duration::from_millis(100))
            }
            Err(e) => panic!("the closed clients' places were not freed: {e}"),
        }
    };
    send(
        &mut stalled,
        json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": id["/site/fluoro/A"]}, {"id": 2, "channelId": id["/site/fluoro/B"]}, {"id": 3, "channelId": id["/site/tick"]}]}),
    );
    let meanwhile = collect(&mut ws, 10.0);
    assert!(
        images_of(&meanwhile, 11).len() >= 100,
        "{} frames to the reading client while another stalled",
        images_of(&meanwhile, 11).len()
    );
    let stalled_end = collect(&mut stalled, 20.0);
    assert!(
        matches!(stalled_end.last(), Some(Got::Closed)),
        "the stalled client was never closed"
    );
    drop(ws);

    interrupt(&operator);
    let _ = wait_any(operator);
    reap.done();
    let op = read(&operator_report);
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let f = &s["foxglove"];
    assert!(num(f, &["clients"]) >= 4.0, "{f}");
    assert!(num(f, &["refused"]) >= 4.0, "{f}");
    assert!(num(f, &["client_errors"]) >= 5.0, "{f}");
    assert!(num(f, &["sent"]) > 1000.0, "{f}");
    assert_eq!(s["foxglove_url"], json!(format!("ws://127.0.0.1:{fox}/")));
    // Control went on: the operator drove, nothing the clients sent was a staff action.
    assert!(num(&s, &["accepted"]) > 1000.0, "{s}");
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.005, "{s}");
    assert!(
        s["staff_actions"]
            .as_array()
            .unwrap()
            .iter()
            .all(|a| a["action"] == "arm" && a["source"] == "terminal"),
        "only the test's own arm: {}",
        s["staff_actions"]
    );
    assert!(num(&op, &["commands_sent"]) > 1000.0, "{op}");
    println!(
        "foxglove: recorded → received, frames ms p50/p99 {:.1}/{:.1} ({} frames), poses {:.1}/{:.1} ({}); ticks {} in 4 s; server {f}",
        percentile(&mut lag_ms, 0.5),
        percentile(&mut lag_ms, 0.99),
        lag_ms.len(),
        percentile(&mut pose_lag, 0.5),
        percentile(&mut pose_lag, 0.99),
        pose_lag.len(),
        ticks.len()
    );
}
