//! Fluoroscopy relay costs per 1024² frame (issue #7): the simulated C-arm's render, and encode
//! and decode per codec, with the bytes per frame printed. Baseline in the same run: a plain copy
//! of the 12-bit frame (the least any relay does per frame).

use criterion::{criterion_group, criterion_main, Criterion};
use gateway_core::fluoro::{codec, Codec, FrameHeader, Kind};
use gateway_core::time::Time;
use gateway_site::config::SiteConfig;
use gateway_site::imaging::twin::{SimFluoro, SIM_WINDOW};
use gateway_site::imaging::{FluoroSource, TwinInput};
use std::hint::black_box;

fn header(codec: Codec, side: u16) -> FrameHeader {
    FrameHeader {
        plane: 0,
        planes: 1,
        kind: Kind::Live,
        codec,
        bits: 12,
        quality: 80,
        width: side,
        height: side,
        window_lo: SIM_WINDOW.0,
        window_hi: SIM_WINDOW.1,
        stream: 1,
        id: 1,
        captured: Time::ZERO,
        encoded: Time::ZERO,
    }
}

fn fluoro(c: &mut Criterion) {
    let config = SiteConfig::from_toml("", std::path::Path::new(".")).expect("defaults");
    let mut sim = SimFluoro::new(&config);
    let input = TwinInput {
        q: config.start,
        guidewire_m: 0.12,
        catheter_m: 0.06,
    };
    let frame = sim.pulse(&input).remove(0);
    let side = frame.width;
    c.bench_function("baseline_copy_1024", |b| {
        b.iter(|| black_box(frame.pixels.clone()))
    });
    c.bench_function("render_biplane_1024", |b| {
        b.iter(|| black_box(sim.pulse(black_box(&input))))
    });
    for (name, codec, quality) in [
        ("png", Codec::Png, 0u8),
        ("jpeg_q80", Codec::Jpeg, 80),
        ("jpeg_q50", Codec::Jpeg, 50),
        ("jpeg_q30", Codec::Jpeg, 30),
    ] {
        let bytes = codec::encode(codec, &frame.pixels, side, side, SIM_WINDOW, quality).unwrap();
        println!("{name}: {} bytes per 1024² frame", bytes.len());
        c.bench_function(&format!("encode_{name}_1024"), |b| {
            b.iter(|| {
                black_box(codec::encode(
                    codec,
                    black_box(&frame.pixels),
                    side,
                    side,
                    SIM_WINDOW,
                    quality,
                ))
            })
        });
        let h = header(codec, side);
        c.bench_function(&format!("decode_{name}_1024"), |b| {
            b.iter(|| black_box(codec::decode(&h, black_box(&bytes))))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = fluoro
}
criterion_main!(benches);
