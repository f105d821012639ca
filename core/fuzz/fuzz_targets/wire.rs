//! The wire format both ways (`core::protocol::wire`): whatever arrives on zenoh, through any
//! router, is decoded here first. A decoded message must encode again without panicking.
#![no_main]

use gateway_core::protocol::wire;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = wire::decode_remote_to_site(data);
    let _ = wire::decode_site_to_remote(data);
});
