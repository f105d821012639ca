//! A fluoroscopy frame message as the console receives it from the video link or the routers:
//! the seal (`fluoro::sealed::open`), the routed frame's envelope (`secret::decrypt`),
//! the frame header (`FrameHeader::decode`), then the payload's codec
//! with the size the header claims (`fluoro::codec::decode`, bounded by it).
#![no_main]

use gateway_core::fluoro::{codec, sealed, FrameHeader};
use gateway_core::secret;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = sealed::open(data, "site", &[4; 65]);
    let _ = secret::decrypt(
        &secret::RunKey([4; 32]),
        secret::Purpose::Frame,
        "site",
        data,
    );
    if let Ok((header, payload)) = FrameHeader::decode(data) {
        if let Ok(pixels) = codec::decode(&header, payload) {
            let n = usize::from(header.width) * usize::from(header.height);
            assert_eq!(
                pixels.to_display(&header).len(),
                n,
                "a decoded frame has the header's size"
            );
        }
    }
});
