//! A recording handed to `gateway-site record …` (`core::record`: `scan`, `verify`, the image
//! decoder of `record export`): a damaged or hostile file gets a report, never a panic.
#![no_main]

use gateway_core::record::{self, proto::CompressedImage};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // `record::scan` catches the mcap reader's own panics (a malformed file is a damaged file);
    // libfuzzer-sys's hook would abort on them first. Any other panic still unwinds to
    // libfuzzer-sys, which reports it as a crash.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| std::panic::set_hook(Box::new(|_| {})));
    let scan = record::scan(data);
    for m in scan.messages.iter().take(64) {
        let _ = CompressedImage::decode(&m.data);
    }
    let _ = record::verify(data);
    let _ = CompressedImage::decode(data);
});
