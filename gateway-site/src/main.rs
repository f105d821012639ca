//! gateway-site binary: a thin shell over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use gateway_core::supervisor::StaffAction;
use gateway_site::config::SiteConfig;
use gateway_site::site;
use gateway_site::{panel, plan};

/// Hospital-site gateway for magnetic stroke intervention: the only authority over motion.
///
/// `run` starts the site (simulator by default) listening on QUIC with mutual TLS; `demo` also
/// creates development certificates on first use and runs a scripted remote in the same
/// process; `plan` answers pre-procedural planning questions. The configuration file is TOML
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
    /// The local demo: dev certificates (created on first run in ./dev-certs), the site with the
    /// simulator, and a scripted remote, over QUIC with mutual TLS on loopback. Ctrl-C stops both.
    Demo {
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
        /// PKI folder for the dev certificates.
        #[arg(long, default_value = "dev-certs")]
        pki_dir: PathBuf,
        /// Port on 127.0.0.1.
        #[arg(long, default_value_t = 7447)]
        port: u16,
        /// The remote's fluoroscopy viewer page on 127.0.0.1 at this port.
        #[arg(long, default_value_t = 8090)]
        viewer_port: u16,
    },
    /// Run the expert-side gateway (the same as the `gateway-remote` binary).
    Remote(Box<gateway_remote::cli::Cli>),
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
        Command::Demo {
            duration_s,
            pki_dir,
            port,
            viewer_port,
        } => demo(duration_s, pki_dir, port, viewer_port),
        Command::Remote(cli) => gateway_remote::cli::run_cli(*cli),
    }
}

fn demo(duration_s: Option<f64>, pki_dir: PathBuf, port: u16, viewer_port: u16) -> ExitCode {
    match certs::pki::ensure_dev_pki(&pki_dir) {
        Ok(true) => eprintln!(
            "demo: created development certificates in {}",
            pki_dir.display()
        ),
        Ok(false) => eprintln!("demo: using the certificates in {}", pki_dir.display()),
        Err(e) => {
            eprintln!("error: creating dev certificates: {e}");
            return ExitCode::from(1);
        }
    }
    let endpoint = format!("quic/127.0.0.1:{port}");
    let text = format!(
        "[network]\nlisten = [\"{endpoint}\"]\npki_dir = \"{}\"\n",
        pki_dir.display().to_string().replace('\\', "/")
    );
    let config = match SiteConfig::from_toml(&text, Path::new(".")) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let tls_refused = Arc::new(AtomicU64::new(0));
    gateway_site::cli::init_logging(tls_refused.clone());
    let shutdown = Arc::new(AtomicBool::new(false));
    gateway_remote::cli::stop_on_ctrl_c(shutdown.clone());
    gateway_site::cli::timer(shutdown.clone(), duration_s);
    let (tx, rx) = sync_channel(64);
    let _ = tx.try_send(StaffAction::Arm);
    let xray_on = Arc::new(AtomicBool::new(true));
    panel::spawn(tx, xray_on.clone(), shutdown.clone(), false);
    eprintln!("{}", panel::HELP);
    let remote_shutdown = shutdown.clone();
    let remote_pki = pki_dir.clone();
    let remote = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(500));
        let config = gateway_remote::remote::RemoteConfig {
            connect: vec![endpoint],
            pki_dir: remote_pki,
            viewer: Some(std::net::SocketAddr::from(([127, 0, 0, 1], viewer_port))),
            ..Default::default()
        };
        let input =
            gateway_remote::input::ScriptInput::from_toml(gateway_remote::input::DEMO_SCRIPT);
        match input {
            Ok(input) => {
                if let Err(e) =
                    gateway_remote::remote::run(config, Box::new(input), remote_shutdown.clone())
                {
                    eprintln!("demo: remote stopped: {e:#}");
                }
            }
            Err(e) => eprintln!("demo: {e}"),
        }
    });
    let io = match gateway_site::cli::site_io(
        &config,
        rx,
        xray_on,
        shutdown.clone(),
        tls_refused,
        Some(Duration::from_secs(1)),
        None,
    ) {
        Ok(io) => io,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let result = site::run(config, io);
    shutdown.store(true, Ordering::Relaxed);
    let _ = remote.join();
    match result {
        Ok(r) => {
            eprintln!(
                "demo: {} ticks, {} commands accepted, magnet moved up to {:.1} mm, loop period p99 {:.0} µs",
                r.ticks,
                r.accepted,
                r.max_magnet_travel_m * 1e3,
                r.period_us.p99
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
