//! Recorder throughput (issue #5): one second of a site session — 500 tick entries (measured
//! input, setpoint, status), 200 command entries, 50 pose messages and 2 × 15 fluoroscopy images
//! of 1024×1024 as `foxglove.CompressedImage` (a 150 KiB compressed payload each, base64 in JSON)
//! — serialized and written with zstd chunks and a signed-checkpoint-sized chain update.
//!
//! Baseline in the same run: the same messages serialized to JSON only. Criterion reports time
//! per simulated second; throughput is printed per element (messages) and per byte. The time
//! per simulated second is the writer thread's CPU share at that load.

use std::io::Cursor;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{apply, Entry, Input};
use gateway_core::record::{self, schema, topics, Header, RecordWriter};
use gateway_core::supervisor::{Measured, Settings, Supervisor, SupervisorConfig};
use gateway_core::time::{RemoteTime, Time};

struct Second {
    messages: Vec<(&'static str, u64, serde_json::Value)>,
}

fn one_second() -> Second {
    let arm = ArmModel::default();
    let settings = Settings::new(&SupervisorConfig::default(), &arm, Default::default()).unwrap();
    let q0 =
        JointVector::from_fn(|i, _| f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i]));
    let mut sup = Supervisor::new(settings, arm, q0, (0.1, 0.05));
    let mut messages = Vec::new();
    let image: String = {
        // Incompressible bytes, as a JPEG or JPEG-LS payload is, in base64.
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let bytes: Vec<u8> = (0..150 * 1024)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 24) as u8
            })
            .collect();
        bytes
            .chunks(3)
            .flat_map(|c| {
                const A: &[u8; 64] =
                    b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
                let n = (u32::from(c[0]) << 16)
                    | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
                    | u32::from(*c.get(2).unwrap_or(&0));
                (0..4).map(move |k| A[((n >> (18 - 6 * k)) & 63) as usize] as char)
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
            serde_json::to_value(Entry { input, output }).unwrap(),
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
            messages.push((topics::TF, at.as_nanos(), tf));
        }
        if tick % 33 == 0 {
            for plane in ["A", "B"] {
                let img = serde_json::json!({"timestamp": {"sec": 0, "nsec": at.as_nanos()}, "frame_id": plane, "format": "jpeg", "data": image});
                messages.push((topics::SITE_FRAME, at.as_nanos(), img));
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
/// replaced by a constant here.
fn write_second(second: &Second) -> usize {
    let mut w = RecordWriter::create(
        Cursor::new(Vec::with_capacity(16 << 20)),
        [1; 16],
        &schema::SITE_CHANNELS,
        &header(),
        0,
    )
    .unwrap();
    for (k, (topic, t, v)) in second.messages.iter().enumerate() {
        w.write(topic, *t, &serde_json::to_vec(v).unwrap()).unwrap();
        if k == second.messages.len() / 2 {
            w.checkpoint(500_000_000, &|_| vec![0u8; 72]).unwrap();
        }
    }
    w.finish(1_000_000_000, &|_| vec![0u8; 72])
        .unwrap()
        .into_inner()
        .len()
}

fn bench(c: &mut Criterion) {
    let second = one_second();
    let n = second.messages.len() as u64;
    let bytes: u64 = second
        .messages
        .iter()
        .map(|(_, _, v)| serde_json::to_vec(v).unwrap().len() as u64)
        .sum();
    eprintln!(
        "one simulated second: {n} messages, {:.2} MB of JSON",
        bytes as f64 / 1e6
    );
    let mut g = c.benchmark_group("recorder_one_second");
    g.sample_size(20);
    g.throughput(Throughput::Elements(n));
    g.bench_function("serialize_only_baseline", |b| {
        b.iter(|| {
            let mut total = 0;
            for (_, _, v) in &second.messages {
                total += serde_json::to_vec(v).unwrap().len();
            }
            total
        })
    });
    g.bench_function("serialize_chain_and_write_zstd_mcap", |b| {
        b.iter(|| write_second(&second))
    });
    g.finish();
    let mut g = c.benchmark_group("recorder_one_second_bytes");
    g.sample_size(10);
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("serialize_chain_and_write_zstd_mcap", |b| {
        b.iter(|| write_second(&second))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
