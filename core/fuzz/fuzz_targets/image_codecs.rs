//! The image codecs behind a valid frame header (random headers rarely pass `frame`'s checks):
//! the first byte picks PNG or JPEG, the next four the size (at most 1024²), the rest is the
//! payload the PNG or JPEG decoder gets.
#![no_main]

use gateway_core::fluoro::{codec, Codec, FrameHeader, Kind};
use gateway_core::time::Time;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 5 {
        return;
    }
    let side = |b: [u8; 2]| 1 + u16::from_le_bytes(b) % 1024;
    let codec = if data[0] & 1 == 0 {
        Codec::Png
    } else {
        Codec::Jpeg
    };
    let header = FrameHeader {
        plane: 0,
        planes: 1,
        kind: Kind::Live,
        codec,
        bits: if codec == Codec::Png { 16 } else { 8 },
        quality: if codec == Codec::Png { 0 } else { 80 },
        width: side([data[1], data[2]]),
        height: side([data[3], data[4]]),
        window_lo: 0,
        window_hi: 65535,
        stream: 1,
        id: 1,
        captured: Time::ZERO,
        encoded: Time::ZERO,
    };
    if let Ok(pixels) = codec::decode(&header, &data[5..]) {
        let n = usize::from(header.width) * usize::from(header.height);
        assert_eq!(
            pixels.to_display(&header).len(),
            n,
            "a decoded frame has the header's size"
        );
    }
});
