//! The local demo (README quick start): development certificates (created on first run in
//! ./dev-certs), the site with the simulator, and a scripted remote in the same process over a
//! real QUIC connection with mutual TLS on loopback. Ctrl-C stops both.
//!
//! It lives in the harness crate because it is the one crate that links both gateways: neither
//! gateway depends on the other (issue #12, `docs/architecture.md`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use gateway_core::supervisor::StaffAction;
use gateway_site::config::SiteConfig;
use gateway_site::panel;

/// The local demo: site (simulator) and scripted remote over QUIC with mutual TLS on loopback.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Stop after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// PKI folder for the dev certificates.
    #[arg(long, default_value = "dev-certs")]
    pki_dir: PathBuf,
    /// zenoh's port on 127.0.0.1 (the fluoroscopy link takes the next one).
    #[arg(long, default_value_t = 7447)]
    port: u16,
    /// The remote's fluoroscopy viewer page on 127.0.0.1 at this port.
    #[arg(long, default_value_t = 8090)]
    viewer_port: u16,
    /// The site's OpenIGTLink server (3D Slicer's OpenIGTLinkIF, PLUS) on 127.0.0.1 at this
    /// port; 0 turns it off.
    #[arg(long, default_value_t = gateway_core::igtl::DEFAULT_PORT)]
    igtl_port: u16,
    /// The console's own OpenIGTLink server (a Slicer on the operator's machine: the frames the
    /// console shows, the poses from the site's scene) on 127.0.0.1 at this port; 0 turns it off.
    #[arg(long, default_value_t = gateway_core::igtl::DEFAULT_PORT + 1)]
    console_igtl_port: u16,
    /// The site's live Foxglove WebSocket (Foxglove's "Foxglove WebSocket" connection) on
    /// 127.0.0.1 at this port; 0 turns it off.
    #[arg(long, default_value_t = 8765)]
    foxglove_port: u16,
    /// Drive from the console page in the browser instead of the demo script (hold Space for
    /// the deadman, w/s a/d r/f to move; docs/console.md).
    #[arg(long)]
    console: bool,
}

fn main() -> ExitCode {
    demo(Args::parse())
}

fn demo(args: Args) -> ExitCode {
    let Args {
        duration_s,
        pki_dir,
        port,
        viewer_port,
        igtl_port,
        console_igtl_port,
        foxglove_port,
        console,
    } = args;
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
    let igtl = if igtl_port == 0 {
        String::new()
    } else {
        format!("[igtl]\nenabled = true\nlisten = \"127.0.0.1:{igtl_port}\"\n")
    };
    let foxglove = if foxglove_port == 0 {
        String::new()
    } else {
        format!("[foxglove]\nenabled = true\nlisten = \"127.0.0.1:{foxglove_port}\"\n")
    };
    let text = format!(
        "[network]\nlisten = [\"{endpoint}\"]\npki_dir = \"{}\"\n{igtl}{foxglove}",
        pki_dir.display().to_string().replace('\\', "/")
    );
    let config = match SiteConfig::from_toml(&text, Path::new(".")) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    eprintln!(
        "demo: site listening on {endpoint} (zenoh over QUIC, mutual TLS) and UDP 127.0.0.1:{} \
         (fluoroscopy link, mutual TLS)",
        port.saturating_add(1)
    );
    if console {
        eprintln!(
            "demo: the operator's console: open http://127.0.0.1:{viewer_port}/ (hold Space for the \
             deadman, w/s a/d r/f move the magnet, i/k the guidewire, G goes to the planned pose \
             chosen on the page; nothing moves while the page is hidden or stops painting)"
        );
    } else {
        eprintln!(
            "demo: scripted operator; remote's fluoroscopy viewer at http://127.0.0.1:{viewer_port}/ \
             (--console to drive from the browser instead)"
        );
    }
    let tls_refused = Arc::new(AtomicU64::new(0));
    gateway_site::cli::init_logging(tls_refused.clone());
    let shutdown = Arc::new(AtomicBool::new(false));
    gateway_link::shutdown::stop_on_ctrl_c(shutdown.clone());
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
        let settings = gateway_remote::remote::RemoteSettings {
            connect: vec![endpoint],
            pki_dir: remote_pki,
            viewer: Some(std::net::SocketAddr::from(([127, 0, 0, 1], viewer_port))),
            igtl: (console_igtl_port != 0)
                .then(|| std::net::SocketAddr::from(([127, 0, 0, 1], console_igtl_port))),
            ..Default::default()
        };
        let config = gateway_remote::remote::RemoteConfig::try_from(settings);
        let input: Result<Box<dyn gateway_remote::input::InputSource>, _> = if console {
            Ok(Box::new(gateway_remote::viewer::Console::new().input()))
        } else {
            gateway_remote::input::ScriptInput::from_toml(gateway_remote::input::DEMO_SCRIPT)
                .map(|s| Box::new(s) as Box<dyn gateway_remote::input::InputSource>)
        };
        match (config, input) {
            (Err(e), _) => eprintln!("demo: {e}"),
            (Ok(config), Ok(input)) => {
                if let Err(e) = gateway_remote::remote::run(config, input, remote_shutdown.clone())
                {
                    eprintln!("demo: remote stopped: {e:#}");
                }
            }
            (Ok(_), Err(e)) => eprintln!("demo: {e}"),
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
    let result = gateway_site::site::run(config, io);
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
