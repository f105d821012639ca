//! netem-tests: the latency and fault-injection harness (issue #6 builds it out).
//!
//! Today: `netem-tests latency`, the control-path latency benchmark of issue #4.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The gateways' latency and fault-injection harness.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Control-path latency on loopback — operator input sample to setpoint at the site —
    /// against a raw zenoh ping-pong over the same kind of QUIC + mTLS link, in the same run.
    Latency {
        /// Seconds of teleoperation to measure.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Raw ping-pong round trips.
        #[arg(long, default_value_t = 5000)]
        pings: usize,
        /// Write the JSON result here.
        #[arg(long)]
        report_json: Option<std::path::PathBuf>,
    },
}

fn main() -> ExitCode {
    match Cli::parse().command {
        Command::Latency {
            seconds,
            pings,
            report_json,
        } => match netem_tests::latency::run(seconds, pings) {
            Ok(result) => {
                let json = serde_json::to_string_pretty(&result).unwrap_or_default();
                println!("{json}");
                if let Some(p) = report_json {
                    if let Err(e) = std::fs::write(&p, &json) {
                        eprintln!("error: {}: {e}", p.display());
                        return ExitCode::from(1);
                    }
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::from(1)
            }
        },
    }
}
