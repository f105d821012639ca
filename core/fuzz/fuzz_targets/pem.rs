//! PEM from a configuration or PKI folder (`certs::pki::pem_to_der`, rustls-pki-types' parser).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = certs::pki::pem_to_der(text, "CERTIFICATE");
        let _ = certs::pki::pem_to_der(text, "PRIVATE KEY");
    }
});
