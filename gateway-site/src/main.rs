//! gateway-site binary: a thin shell over the library.

use clap::{Parser, Subcommand};
use gateway_site::plan;
use std::process::ExitCode;

/// Hospital-site gateway for magnetic stroke intervention.
#[derive(Debug, Parser)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Pre-procedural planning from the arm, magnet and guidewire models (JSON on stdout).
    Plan {
        #[command(subcommand)]
        command: plan::PlanCommand,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Plan { command } => match plan::run(&command) {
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
    }
}
