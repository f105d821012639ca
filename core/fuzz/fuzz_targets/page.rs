//! What a browser sends: the console page's messages (`core::console::parse`) and a Foxglove
//! client's text messages (`core::foxglove::Subscriptions::handle`, its table bounded by the
//! channels offered).
#![no_main]

use gateway_core::foxglove::Subscriptions;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = gateway_core::console::parse(data) {
        assert!(m.twist.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
    }
    if let Ok(text) = std::str::from_utf8(data) {
        let mut subs = Subscriptions::default();
        let _ = subs.handle(text, 19);
        let _ = subs.handle(text, 19);
    }
});
