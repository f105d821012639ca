//! gateway-site binary: a thin shell over the library.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gateway_site::plan;

/// Hospital-site gateway for magnetic stroke intervention: the only authority over motion.
///
/// `run` starts the site (simulator by default) listening on QUIC with mutual TLS; `plan`
/// answers pre-procedural planning questions; `record` reads recordings. (The one-command demo,
/// site and remote together, is `cargo run -p netem-tests --bin demo`: this crate never links
/// the remote's.) The configuration file is TOML
/// with unknown fields refused; `config/site.example.toml` lists every field and its default.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the site gateway.
    Run(gateway_site::cli::RunArgs),
    /// Pre-procedural planning from the arm, magnet and guidewire models (JSON on stdout).
    Plan {
        #[command(subcommand)]
        command: plan::PlanCommand,
    },
    /// The black box's tools: info, verify, recover, export, replay (docs/recording.md).
    Record {
        #[command(subcommand)]
        command: gateway_site::record_cli::RecordCommand,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Record { command } => gateway_site::record_cli::run(&command),
        Command::Plan { command } => match plan::run(&command) {
            // Text (the URDF) as it is; everything else as JSON.
            Ok(serde_json::Value::String(text)) => {
                print!("{text}");
                ExitCode::SUCCESS
            }
            Ok(value) => {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&value).unwrap_or_default()
                );
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        },
        Command::Run(args) => gateway_site::cli::run_site(args),
    }
}
