//! Recorder throughput (issues #5 and #16): one second of a site session — 500 tick entries
//! (measured input, setpoint, status), 200 command entries, 50 pose messages and 2 × 15
//! fluoroscopy images of 1024×1024 as `foxglove.CompressedImage` (a 150 KiB compressed payload
//! each) — serialized and written with zstd chunks and a signed-checkpoint-sized chain update.
//!
//! Baseline in the same run: the same messages serialized only. Criterion reports time per
//! simulated second (the writer thread's CPU share at that load); the bytes each variant writes
//! are printed. The variants (issue #16, compact recordings):
//! - `json_base64_images_zstd3`: the images as JSON with base64, zstd's default level 3 with
//!   mcap's default worker threads (the recordings before issue #16);
//! - `protobuf_images_zstd3`: the images in protobuf, the same compression;
//! - `protobuf_images_zstd1`: the recorder's chunks now ([`record::write_options`]);
//! - `protobuf_images_uncompressed`: no compression, so the difference is zstd's own cost.

use std::io::Cursor;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{apply, Entry, Input};
use gateway_core::record::{self, schema, topics, Header, RecordWriter};
use gateway_core::supervisor::{Measured, Settings, Supervisor, SupervisorConfig};
use gateway_core::time::{RemoteTime, Time};

/// A message as the recorder is handed it.
enum Body {
    Json(serde_json::Value),
    /// An image's bytes.
    Image(Vec<u8>),
}

struct Second {
    messages: Vec<(&'static str, u64, Body)>,
}

/// How the images are serialized.
#[derive(Clone, Copy)]
enum Images {
    JsonBase64,
    Protobuf,
}

fn serialize(body: &Body, at: u64, images: Images) -> Vec<u8> {
    match (body, images) {
        (Body::Json(v), _) => serde_json::to_vec(v).unwrap(),
        (Body::Image(data), Images::JsonBase64) => {
            use base64::Engine;
            serde_json::to_vec(&serde_json::json!({"timestamp": record::foxglove_time(at), "frame_id": "plane_A", "format": "jpeg", "data": base64::engine::general_purpose::STANDARD.encode(data)})).unwrap()
        }
        (Body::Image(data), Images::Protobuf) => {
            record::proto::CompressedImage::encode_parts(at, "plane_A", data, "jpeg")
        }
    }
}

fn one_second() -> Second {
    let arm = ArmModel::default();
    let settings = Settings::new(&SupervisorConfig::default(), &arm, Default::default()).unwrap();
    let q0 =
        JointVector::from_fn(|i, _| f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i]));
    let mut sup = Supervisor::new(settings, arm, q0, (0.1, 0.05));
    let mut messages = Vec::new();
    // Incompressible bytes, as a JPEG or PNG payload is, different in every image (as frames
    // are: zstd would otherwise find each one in the last).
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    let mut image = || -> Vec<u8> {
        (0..150 * 1024)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 24) as u8
            })
            .collect()
    };
    let mut gate = gateway_core::gate::Gate::new();
    let mut alarms = gateway_core::panel::Alarms::new();
    // One call through the journal, recorded as the site records it.
    let mut journal = |topic: &'static str, input: Input| {
        let output = apply(&mut gate, &mut sup, &mut alarms, &input);
        let at = input.at().as_nanos();
        (
            topic,
            at,
            Body::Json(serde_json::to_value(Entry { input, output }).unwrap()),
        )
    };
    for tick in 0..500u64 {
        let at = Time::from_millis(2 * tick + 1);
        if tick % 5 < 2 {
            let c = TeleopCommand::idle(SessionId(1), tick, RemoteTime(at.as_nanos() as i64), true);
            messages.push(journal(
                topics::SITE_COMMAND,
                Input::Command { at, command: c },
            ));
        }
        let input = Input::Tick {
            at,
            estop_pressed: false,
            measured: Measured {
                q: Some(q0),
                guidewire_current_a: 0.1,
                catheter_current_a: 0.1,
                driver_fault: false,
            },
        };
        messages.push(journal(topics::SITE_TICK, input));
        if tick % 10 == 0 {
            let tf = serde_json::json!({"transforms": [{"timestamp": {"sec": 0, "nsec": 0}, "parent_frame_id": "robot_base", "child_frame_id": "magnet", "translation": {"x": 0.6, "y": 0.0, "z": 0.4}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}]});
            messages.push((topics::TF, at.as_nanos(), Body::Json(tf)));
        }
        if tick % 33 == 0 {
            for topic in [topics::SITE_FLUORO_A, topics::SITE_FLUORO_B] {
                messages.push((topic, at.as_nanos(), Body::Image(image())));
            }
        }
    }
    Second { messages }
}

fn header() -> Header {
    Header {
        format: record::FORMAT.into(),
        file_id: record::hex(&[1; 16]),
        gateway: "site".into(),
        epoch_unix_ns: 0,
        public_key: String::new(),
        certificate: String::new(),
        extra: serde_json::json!({}),
    }
}

/// Serialize, chain, compress and write one simulated second, with a mid-second checkpoint
/// (500 ms chunks). The ECDSA signature itself (~30 µs, timed with the handshake in `certs`) is
/// replaced by a constant here. Returns the file's size.
fn write_second(second: &Second, images: Images, options: mcap::WriteOptions) -> usize {
    let mut w = RecordWriter::create_with(
        options,
        Cursor::new(Vec::with_capacity(16 << 20)),
        [1; 16],
        &schema::SITE_CHANNELS,
        &header(),
        0,
    )
    .unwrap();
    for (k, (topic, t, body)) in second.messages.iter().enumerate() {
        w.write(topic, *t, &serialize(body, *t, images)).unwrap();
        if k == second.messages.len() / 2 {
            w.checkpoint(500_000_000, &|_| vec![0u8; 72]).unwrap();
        }
    }
    w.finish(1_000_000_000, &|_| vec![0u8; 72])
        .unwrap()
        .into_inner()
        .len()
}

/// The recordings before issue #16: zstd's default level and mcap's default threads.
fn zstd_default() -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
}

/// No compression: what zstd itself costs at level 1 is the difference.
fn uncompressed() -> mcap::WriteOptions {
    mcap::WriteOptions::new().compression(None).profile("")
}

/// A variant's name, its images, its MCAP options.
type Variant = (&'static str, Images, fn() -> mcap::WriteOptions);

fn bench(c: &mut Criterion) {
    let second = one_second();
    let n = second.messages.len() as u64;
    let variants: [Variant; 4] = [
        ("json_base64_images_zstd3", Images::JsonBase64, zstd_default),
        ("protobuf_images_zstd3", Images::Protobuf, zstd_default),
        (
            "protobuf_images_zstd1",
            Images::Protobuf,
            record::write_options,
        ),
        (
            "protobuf_images_uncompressed",
            Images::Protobuf,
            uncompressed,
        ),
    ];
    for (name, images, options) in variants {
        let serialized: usize = second
            .messages
            .iter()
            .map(|(_, t, b)| serialize(b, *t, images).len())
            .sum();
        eprintln!(
            "one simulated second, {name}: {n} messages, {:.2} MB serialized, {:.2} MB written",
            serialized as f64 / 1e6,
            write_second(&second, images, options()) as f64 / 1e6
        );
    }
    let mut g = c.benchmark_group("recorder_one_second");
    g.sample_size(20);
    g.throughput(Throughput::Elements(n));
    g.bench_function("serialize_only_baseline", |b| {
        b.iter(|| {
            let mut total = 0;
            for (_, t, body) in &second.messages {
                total += serialize(body, *t, Images::Protobuf).len();
            }
            total
        })
    });
    for (name, images, options) in variants {
        g.bench_function(name, |b| {
            b.iter(|| write_second(&second, images, options()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
