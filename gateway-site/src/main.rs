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
use gateway_site::drivers::Drivers;
use gateway_site::site::{self, SiteIo, TlsFailureLayer};
use gateway_site::{panel, plan};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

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
    Run {
        /// Configuration file (TOML). Without it, the defaults (see config/site.example.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write a JSON report here at exit.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Arm the system at start (as if staff pressed `a`).
        #[arg(long)]
        arm: bool,
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
        /// No status line.
        #[arg(long)]
        quiet: bool,
    },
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
    },
    /// Run the expert-side gateway (the same as the `gateway-remote` binary).
    Remote(gateway_remote::cli::Cli),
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

fn init_logging(tls_refused: Arc<AtomicU64>) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "warn,zenoh::net::routing::hat::peer=error".into());
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
        .with(TlsFailureLayer::new(tls_refused))
        .try_init();
}

/// The simulator-backed I/O both `run` and `demo` hand to the site.
fn simulated_io(
    config: &SiteConfig,
    staff: std::sync::mpsc::Receiver<StaffAction>,
    shutdown: Arc<AtomicBool>,
    tls_refused: Arc<AtomicU64>,
    status_every: Option<Duration>,
    report: Option<PathBuf>,
) -> SiteIo {
    SiteIo {
        drivers: Drivers::simulated(config.start, config.file.sim.servo_lag_ms * 1e-3),
        staff,
        shutdown,
        tls_refused,
        status_every,
        report,
        epoch: None,
        apply_latency_ms: None,
    }
}

fn timer(shutdown: Arc<AtomicBool>, after: Option<f64>) {
    if let Some(s) = after {
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(s.max(0.0)));
            shutdown.store(true, Ordering::Relaxed);
        });
    }
}

fn load_config(path: &Option<PathBuf>) -> Result<SiteConfig, String> {
    match path {
        Some(p) => SiteConfig::load(p).map_err(|e| e.to_string()),
        None => SiteConfig::from_toml("", Path::new(".")).map_err(|e| e.to_string()),
    }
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
        Command::Run {
            config,
            report,
            arm,
            duration_s,
            quiet,
        } => {
            let config = match load_config(&config)
                .and_then(|c| c.check_pki().map(|_| c).map_err(|e| e.to_string()))
            {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            let tls_refused = Arc::new(AtomicU64::new(0));
            init_logging(tls_refused.clone());
            let shutdown = Arc::new(AtomicBool::new(false));
            gateway_remote::cli::stop_on_ctrl_c(shutdown.clone());
            timer(shutdown.clone(), duration_s);
            let (tx, rx) = sync_channel(64);
            if arm {
                let _ = tx.try_send(StaffAction::Arm);
            }
            panel::spawn(tx, shutdown.clone(), false);
            if !quiet {
                eprintln!("{}", panel::HELP);
            }
            let status_every = (!quiet).then_some(Duration::from_millis(500));
            let io = simulated_io(&config, rx, shutdown, tls_refused, status_every, report);
            match site::run(config, io) {
                Ok(_) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::from(1)
                }
            }
        }
        Command::Demo {
            duration_s,
            pki_dir,
            port,
        } => demo(duration_s, pki_dir, port),
        Command::Remote(cli) => gateway_remote::cli::run_cli(cli),
    }
}

fn demo(duration_s: Option<f64>, pki_dir: PathBuf, port: u16) -> ExitCode {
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
    init_logging(tls_refused.clone());
    let shutdown = Arc::new(AtomicBool::new(false));
    gateway_remote::cli::stop_on_ctrl_c(shutdown.clone());
    timer(shutdown.clone(), duration_s);
    let (tx, rx) = sync_channel(64);
    let _ = tx.try_send(StaffAction::Arm);
    panel::spawn(tx, shutdown.clone(), false);
    eprintln!("{}", panel::HELP);
    let remote_shutdown = shutdown.clone();
    let remote_pki = pki_dir.clone();
    let remote = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(500));
        let config = gateway_remote::remote::RemoteConfig {
            connect: vec![endpoint],
            pki_dir: remote_pki,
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
    let io = simulated_io(
        &config,
        rx,
        shutdown.clone(),
        tls_refused,
        Some(Duration::from_secs(1)),
        None,
    );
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
