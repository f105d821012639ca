//! gateway-remote: the expert-side gateway.
//!
//! Not built yet: the transport, operator input and console arrive with issue #4. Until then this
//! binary says so and exits non-zero rather than pretending to connect.

fn main() -> std::process::ExitCode {
    eprintln!(
        "gateway-remote: the Zenoh/QUIC link and operator input are not implemented yet (issue #4)"
    );
    std::process::ExitCode::from(1)
}
