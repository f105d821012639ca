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

#[cfg(test)]
mod tests {
    use super::{Args, Command};
    use clap::{CommandFactory, Parser};

    #[test]
    fn the_console_and_preflight_parse_side_by_side() {
        Args::command().debug_assert();
        let a = Args::try_parse_from(["gateway-remote", "--input", "console"]).unwrap();
        assert!(a.command.is_none());
        assert_eq!(a.cli.link.connect, ["quic/127.0.0.1:7447"]);
        let p = Args::try_parse_from([
            "gateway-remote",
            "preflight",
            "--connect",
            "quic/10.0.0.2:7447",
            "--json",
            "--seconds",
            "3",
        ])
        .unwrap();
        let Some(Command::Preflight(p)) = p.command else {
            panic!("not the preflight command");
        };
        assert_eq!(p.link.connect, ["quic/10.0.0.2:7447"]);
        assert!(p.json);
        assert_eq!(p.seconds, 3.0);
        // The console's flags are not the preflight's.
        assert!(
            Args::try_parse_from(["gateway-remote", "preflight", "--input", "console"]).is_err()
        );
    }
}
