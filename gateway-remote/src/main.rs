//! gateway-remote binary: a thin shell over the library.

use clap::{Parser, Subcommand};

/// Expert-side gateway: operator input to authenticated commands over zenoh/QUIC with mTLS.
#[derive(Debug, Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    cli: gateway_remote::cli::Cli,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Measure the link to the site (RTT, jitter, loss, video, clock, handshake) and say GO,
    /// DEGRADED or NO-GO against the site's policy; exit 0, 4 or 5.
    Preflight(gateway_remote::cli::PreflightArgs),
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    match args.command {
        Some(Command::Preflight(a)) => gateway_remote::cli::run_preflight(a),
        None => gateway_remote::cli::run_cli(args.cli),
    }
}
