//! `gateway-site run`: the site process's command line (also spawned by the netem harness).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;
use std::time::Duration;

use gateway_core::supervisor::StaffAction;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

use crate::config::SiteConfig;
use crate::drivers::Drivers;
use crate::panel;
use crate::site::{self, SiteIo, TlsFailureLayer};

/// Arguments of `run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Configuration file (TOML). Without it, the defaults (see config/site.example.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Write a JSON report here at exit.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Arm the system at start (as if staff pressed `a`).
    #[arg(long)]
    pub arm: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// No status line.
    #[arg(long)]
    pub quiet: bool,
}

/// Run the site from parsed arguments.
pub fn run_site(args: RunArgs) -> ExitCode {
    let RunArgs {
        config,
        report,
        arm,
        duration_s,
        quiet,
    } = args;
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
    gateway_link::shutdown::stop_on_ctrl_c(shutdown.clone());
    timer(shutdown.clone(), duration_s);
    let (tx, rx) = sync_channel(64);
    if arm {
        let _ = tx.try_send(StaffAction::Arm);
    }
    let xray_on = Arc::new(AtomicBool::new(true));
    panel::spawn(tx, xray_on.clone(), shutdown.clone(), false);
    if !quiet {
        eprintln!("{}", panel::HELP);
    }
    let status_every = (!quiet).then_some(Duration::from_millis(500));
    let io = match site_io(
        &config,
        rx,
        xray_on,
        shutdown,
        tls_refused,
        status_every,
        report,
    ) {
        Ok(io) => io,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    match site::run(config, io) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// Logging to stderr, with the TLS-refusal counter layer.
pub fn init_logging(tls_refused: Arc<AtomicU64>) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "warn,zenoh::net::routing::hat::peer=error".into());
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
        .with(TlsFailureLayer::new(tls_refused))
        .try_init();
}

/// The I/O both `run` and `demo` hand to the site: the configured drivers (the simulator by
/// default), the panel and its x-ray switch, the shutdown flag.
pub fn site_io(
    config: &SiteConfig,
    staff: std::sync::mpsc::Receiver<StaffAction>,
    xray_on: Arc<AtomicBool>,
    shutdown: Arc<AtomicBool>,
    tls_refused: Arc<AtomicU64>,
    status_every: Option<Duration>,
    report: Option<PathBuf>,
) -> Result<SiteIo, crate::drivers::DriverError> {
    Ok(SiteIo {
        drivers: Drivers::from_config(config)?,
        staff,
        shutdown,
        xray_on,
        tls_refused,
        status_every,
        report,
        epoch: None,
        apply_latency_ms: None,
    })
}

/// Set `shutdown` after `after` seconds.
pub fn timer(shutdown: Arc<AtomicBool>, after: Option<f64>) {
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
