//! gateway-remote binary: a thin shell over the library.

use clap::Parser;

/// Expert-side gateway: operator input to authenticated commands over zenoh/QUIC with mTLS.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    cli: gateway_remote::cli::Cli,
}

fn main() -> std::process::ExitCode {
    gateway_remote::cli::run_cli(Args::parse().cli)
}
