//! The expert-side gateway's command line (used by the `gateway-remote` binary and by the
//! harness's `netem-tests remote`, which the end-to-end tests spawn).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use crate::input::{InputSource, KeyboardInput, ScriptInput, DEMO_SCRIPT};
use crate::remote::{self, RemoteConfig, RemoteSettings, VideoPath};
use clap::ValueEnum;

/// Where operator input comes from.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum InputKind {
    /// A scripted trajectory from `--script FILE` (`--script demo`: the built-in demo). A
    /// script holds the deadman by itself, so it is never the default.
    Script,
    /// Line-buffered keys on stdin (w/s a/d r/f q/e move, i/k o/l drives, empty line releases).
    Keyboard,
    /// A gamepad through gilrs (build with `--features gamepad`); `--gamepad-mapping` sets the map.
    Gamepad,
    /// The console page in the browser (served at `--viewer`): held keys or the browser's
    /// Gamepad API, and what the page painted is what commands report as seen (issue #14).
    Console,
}

/// Fault injection for the end-to-end tests (feature `fault-injection`).
#[cfg(feature = "fault-injection")]
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum InjectKind {
    /// None.
    None,
    /// Re-send every command 300 ms later.
    Replay,
    /// Flip a bit in every tenth command.
    Tamper,
}

/// Where the site is and who this console is (the console and `preflight` alike).
#[derive(Debug, Clone, clap::Args)]
pub struct SiteLink {
    /// Site endpoint(s).
    #[arg(long, default_value = "quic/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// The site's name signed into the Hello (default: the first endpoint's host); needed when
    /// a router is dialled instead of the site.
    #[arg(long)]
    pub site_name: Option<String>,
    /// PKI folder (ca.pem and the identity's .pem/.key).
    #[arg(long, default_value = "dev-certs")]
    pub pki_dir: PathBuf,
    /// Certificate to present: operator or observer.
    #[arg(long, default_value = "operator")]
    pub identity: String,
    /// Lease announced to the site, ms (more than the path's RTT + a quarter of it, or the
    /// link expires as it opens; see `RemoteSettings::lease_ms`).
    #[arg(long, default_value_t = 2000)]
    pub lease_ms: u64,
    /// How long to try to connect and hand-shake, ms.
    #[arg(long, default_value_t = 5000)]
    pub connect_timeout_ms: u64,
    /// Offer QUIC datagrams for the command stream (zenoh `mixed_rel`), used if the site or
    /// router offers them too (its `[network] datagrams`); docs/netem.md.
    #[arg(long)]
    pub datagrams: bool,
    /// The site's video link, UDP (default: the first --connect endpoint's port + 1).
    #[arg(long)]
    pub video_connect: Option<std::net::SocketAddr>,
    /// Where the fluoroscopy comes from: `link` (the site's video link, a connection of its
    /// own; the operator's) or `zenoh` (through the routers, signed by the site, one copy at
    /// the site for every console; observers and proctors, issue #18).
    #[arg(long, value_enum, default_value_t = VideoPath::Link)]
    pub video: VideoPath,
}

impl SiteLink {
    /// These, on top of `base`.
    fn settings(self, base: RemoteSettings) -> RemoteSettings {
        RemoteSettings {
            connect: self.connect,
            pki_dir: self.pki_dir,
            identity: self.identity,
            lease_ms: self.lease_ms,
            connect_timeout_ms: self.connect_timeout_ms,
            datagrams: self.datagrams,
            video_connect: self.video_connect,
            video: self.video,
            site_name: self.site_name,
            ..base
        }
    }
}

/// Expert-side gateway: operator input to authenticated commands over zenoh/QUIC with mTLS.
#[derive(Debug, Clone, clap::Args)]
pub struct Cli {
    /// Where the site is and who this console is.
    #[command(flatten)]
    pub link: SiteLink,
    /// Command rate, Hz (100–250 typical).
    #[arg(long, default_value_t = 200.0)]
    pub rate_hz: f64,
    /// Input source; required. There is no default: a bare `gateway-remote` used to drive the
    /// demo script with the deadman held (issue #13). `--script FILE` alone means `--input
    /// script`.
    #[arg(long, value_enum)]
    pub input: Option<InputKind>,
    /// Gamepad mapping (TOML) for `--input gamepad`; default: sticks → twist, left shoulder →
    /// deadman, D-pad → drives, North → null-space toggle.
    #[arg(long)]
    pub gamepad_mapping: Option<PathBuf>,
    /// Script file (TOML) for `--input script`; `demo` for the built-in demo script.
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Write a JSON report here at exit.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// No status line.
    #[arg(long)]
    pub quiet: bool,
    /// Fault injection for tests (replay captured commands, or alter them in flight).
    #[cfg(feature = "fault-injection")]
    #[arg(long, value_enum, default_value_t = InjectKind::None)]
    pub inject: InjectKind,
    /// Folder for this gateway's recording (one signed MCAP file per run).
    #[arg(long, default_value = "recordings")]
    pub record_dir: PathBuf,
    /// Do not record.
    #[arg(long)]
    pub no_record: bool,
    /// Fault injection: after this many seconds, step the remote's message clock by
    /// `--clock-step-s`.
    #[cfg(feature = "fault-injection")]
    #[arg(long, requires = "clock_step_s")]
    pub clock_step_at_s: Option<f64>,
    /// The clock step, s (±).
    #[cfg(feature = "fault-injection")]
    #[arg(long, allow_hyphen_values = true)]
    pub clock_step_s: Option<f64>,
    /// Fault injection: run the remote's message clock fast (+) or slow (−) by this many parts
    /// per million (at most ±10000).
    #[cfg(feature = "fault-injection")]
    #[arg(long, allow_hyphen_values = true, default_value_t = 0.0)]
    pub clock_drift_ppm: f64,
    /// Serve the fluoroscopy viewer (a web page with both planes) on this loopback address.
    #[arg(long, default_value = "127.0.0.1:8090")]
    pub viewer: std::net::SocketAddr,
    /// No viewer.
    #[arg(long)]
    pub no_viewer: bool,
    /// Serve OpenIGTLink (3D Slicer's OpenIGTLinkIF) on this loopback address: the frames this
    /// console shows, the magnet and tip poses, the site's state; read-only. Off by default
    /// (the site's own server takes 18944; the demo gives the console 18945).
    #[arg(long)]
    pub igtl: Option<std::net::SocketAddr>,
    /// Ask for authority only when the operator asks on the console page (a proctor with an
    /// operator certificate), not on start nor whenever it is free.
    #[arg(long)]
    pub ask_when_told: bool,
    /// Send a live pointer on plane A every this many milliseconds without a page (at least
    /// 25: the site relays 40 proctor messages a second from one console), for measuring how
    /// annotations reach the other consoles (`netem-tests fanout --annotate`).
    #[arg(long)]
    pub point_every_ms: Option<u64>,
}

/// The exit code when the remote never had a session with the site (it could not connect, or
/// no handshake answer verified). The others: 0 done, 1 failed, 2 bad arguments or settings.
pub const EXIT_NO_SESSION: u8 = 3;

/// Run the remote from parsed arguments.
pub fn run_cli(cli: Cli) -> ExitCode {
    if let Some(d) = cli.duration_s.filter(|d| !(d.is_finite() && *d >= 0.0)) {
        eprintln!("error: --duration-s must be a number of seconds ≥ 0, got {d}");
        return ExitCode::from(2);
    }
    let kind = match (cli.input, &cli.script) {
        (Some(kind), _) => kind,
        (None, Some(_)) => InputKind::Script,
        (None, None) => {
            eprintln!(
                "error: choose the operator's input: --input console (the browser page), \
                 --input keyboard, --input gamepad, or --script FILE (--script demo for the built-in demo; a script holds the deadman \
                 by itself)"
            );
            return ExitCode::from(2);
        }
    };
    let input: Box<dyn InputSource> = match kind {
        InputKind::Keyboard => Box::new(KeyboardInput::spawn()),
        InputKind::Console if cli.no_viewer => {
            eprintln!("error: --input console is the page the viewer serves; drop --no-viewer");
            return ExitCode::from(2);
        }
        InputKind::Console => Box::new(crate::viewer::Console::new().input()),
        InputKind::Gamepad => match gamepad(&cli.gamepad_mapping) {
            Ok(g) => g,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        },
        InputKind::Script => {
            let script = match &cli.script {
                Some(p) if p.as_os_str() == "demo" => ScriptInput::from_toml(DEMO_SCRIPT),
                Some(p) => ScriptInput::load(p),
                None => {
                    eprintln!("error: --input script needs --script FILE (or --script demo)");
                    return ExitCode::from(2);
                }
            };
            match script {
                Ok(s) => Box::new(s),
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            }
        }
    };
    let settings = RemoteSettings {
        rate_hz: cli.rate_hz,
        status_every: (!cli.quiet).then_some(Duration::from_millis(250)),
        duration: cli.duration_s.map(Duration::from_secs_f64),
        report: cli.report,
        epoch: None,
        record_dir: (!cli.no_record).then_some(cli.record_dir),
        viewer: (!cli.no_viewer).then_some(cli.viewer),
        igtl: cli.igtl,
        ask_for_authority: !cli.ask_when_told,
        point_every: cli.point_every_ms.map(Duration::from_millis),
        #[cfg(feature = "fault-injection")]
        faults: match faults(
            cli.inject,
            cli.clock_step_at_s,
            cli.clock_step_s,
            cli.clock_drift_ppm,
        ) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        },
        ..RemoteSettings::default()
    };
    let config = match RemoteConfig::try_from(cli.link.settings(settings)) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    gateway_link::shutdown::stop_on_ctrl_c(shutdown.clone());
    match remote::run(config, input, shutdown) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<remote::NoSession>().is_some() {
                ExitCode::from(EXIT_NO_SESSION)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

#[cfg(feature = "fault-injection")]
fn faults(
    inject: InjectKind,
    at_s: Option<f64>,
    step_s: Option<f64>,
    drift_ppm: f64,
) -> Result<remote::Faults, String> {
    if !(drift_ppm.is_finite() && drift_ppm.abs() <= 10_000.0) {
        return Err(format!(
            "--clock-drift-ppm must be within ±10000, got {drift_ppm}"
        ));
    }
    use remote::Inject;
    Ok(remote::Faults {
        inject: match inject {
            InjectKind::None => Inject::None,
            InjectKind::Replay => Inject::Replay,
            InjectKind::Tamper => Inject::Tamper,
        },
        clock_step: match (at_s, step_s) {
            (Some(at), Some(step)) if at.is_finite() && at >= 0.0 && step.is_finite() => {
                Some((Duration::from_secs_f64(at), (step * 1e9) as i64))
            }
            (None, None) => None,
            _ => return Err("--clock-step-at-s needs --clock-step-s, both finite, at ≥ 0".into()),
        },
        clock_drift_ppm: drift_ppm,
    })
}

#[cfg(feature = "gamepad")]
fn gamepad(mapping: &Option<PathBuf>) -> Result<Box<dyn InputSource>, String> {
    use crate::gamepad::{GamepadInput, GamepadMapping};
    let mapping = match mapping {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            toml::from_str::<GamepadMapping>(&text).map_err(|e| format!("gamepad mapping: {e}"))?
        }
        None => GamepadMapping::default(),
    };
    Ok(Box::new(GamepadInput::spawn(&mapping)?))
}

#[cfg(not(feature = "gamepad"))]
fn gamepad(_mapping: &Option<PathBuf>) -> Result<Box<dyn InputSource>, String> {
    Err("this build has no gamepad support: rebuild gateway-remote with `--features gamepad` (needs libudev-dev on Linux)".into())
}

/// `gateway-remote preflight`: measure the link to the site before a procedure and say GO,
/// DEGRADED or NO-GO (issue #17; `docs/netem.md`, "Pre-flight").
#[derive(Debug, Clone, clap::Args)]
pub struct PreflightArgs {
    /// Where the site is and who this console is (the certificate of the console to be used).
    #[command(flatten)]
    pub link: SiteLink,
    /// Seconds to measure, after the session and the first frames (1–120).
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// The site's configuration file, whose `[supervisor]` policy the verdict is judged against
    /// if the site does not publish its own (a site of this version publishes it in its scene,
    /// and that wins); default: the supervisor's defaults.
    #[arg(long)]
    pub site_config: Option<PathBuf>,
    /// Print the verdict and the measurement as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Pre-flight exit codes: 0 GO, [`EXIT_DEGRADED`], [`EXIT_NO_GO`] (also when the site cannot be
/// reached), 1 the check itself failed (e.g. a missing certificate), 2 bad arguments.
pub const EXIT_DEGRADED: u8 = 4;
/// See [`EXIT_DEGRADED`].
pub const EXIT_NO_GO: u8 = 5;

/// The policy the verdict is judged against: the `[supervisor]` table of the site's file, or
/// the supervisor's defaults.
fn site_policy(path: &Option<PathBuf>) -> Result<gateway_core::supervisor::Settings, String> {
    use gateway_core::kinematics::ArmModel;
    use gateway_core::magnet::CylinderMagnet;
    use gateway_core::supervisor::{Settings, SupervisorConfig};
    let config = match path {
        None => SupervisorConfig::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            let file: toml::Table = text.parse().map_err(|e| format!("{}: {e}", p.display()))?;
            match file.get("supervisor") {
                Some(section) => section
                    .clone()
                    .try_into::<SupervisorConfig>()
                    .map_err(|e| format!("{}: [supervisor] {e}", p.display()))?,
                None => SupervisorConfig::default(),
            }
        }
    };
    Settings::new(&config, &ArmModel::default(), CylinderMagnet::default())
        .map_err(|e| format!("the site's policy: {e}"))
}

/// Run the pre-flight check from parsed arguments.
pub fn run_preflight(a: PreflightArgs) -> ExitCode {
    use gateway_core::preflight::{judge, Level, Verdict};
    if !(a.seconds.is_finite() && (1.0..=120.0).contains(&a.seconds)) {
        eprintln!("error: --seconds must be within 1–120, got {}", a.seconds);
        return ExitCode::from(2);
    }
    let policy = match site_policy(&a.site_config) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let settings = a.link.settings(RemoteSettings {
        record_dir: None,
        viewer: None,
        status_every: None,
        ..RemoteSettings::default()
    });
    let config = match RemoteConfig::try_from(settings) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let from_file = if a.site_config.is_some() {
        "the site's file (--site-config)"
    } else {
        "the supervisor's defaults"
    };
    let (verdict, measured, judged_by) =
        match remote::preflight::measure(config, Duration::from_secs_f64(a.seconds)) {
            Ok((m, published)) => {
                // The site's own policy when it published one the site could have run; the
                // file or the defaults otherwise (core's choice, the console page's too).
                let by =
                    gateway_core::preflight::judged_by(published.as_ref(), || policy, from_file);
                (
                    judge(&m, &by.settings),
                    Some(m),
                    Some((by.from, by.settings.link_policy())),
                )
            }
            Err(e) if e.downcast_ref::<remote::NoSession>().is_some() => {
                (Verdict::no_session(format!("{e:#}")), None, None)
            }
            Err(e) => {
                eprintln!("error: {e:#}");
                return ExitCode::from(1);
            }
        };
    if a.json {
        let policy = judged_by
            .as_ref()
            .map(|(by, p)| serde_json::json!({ "from": by, "policy": p }));
        let out =
            serde_json::json!({ "verdict": verdict, "measured": measured, "judged_by": policy });
        println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
    } else {
        println!(
            "{}  (expected speed scale {:.2})",
            verdict.verdict.word(),
            verdict.expected_speed_scale
        );
        for r in &verdict.reasons {
            println!("  - {r}");
        }
        if let Some((by, p)) = &judged_by {
            println!(
                "  judged by {by}: full speed to {:.0} ms RTT, hold beyond {:.0} ms; view full speed to {:.0} ms, stale at {:.0} ms; command TTL {} ms",
                p.latency.full_speed_rtt_ms,
                p.latency.hold_rtt_ms,
                p.view.full_speed_age_ms,
                p.view.stale_age_ms,
                p.timing.command_ttl_ms
            );
        }
        if let Some(m) = &measured {
            let pair =
                |v: Option<[f64; 2]>| v.map_or("-".into(), |[a, b]| format!("{a:.1} / {b:.1}"));
            println!("  handshake {:.0} ms; RTT p50/p99 {} ms (video link's QUIC estimate {} ms); state jitter {:.1} ms, late p50/p99 {:.1} / {:.1} ms ({:.1} % over {:.0} ms), lost {:.1} % down, {} up",
                m.handshake_ms, pair(m.rtt_ms), pair(m.video_rtt_ms), m.down_jitter_ms, m.down_delay_spread_ms[0], m.down_delay_spread_ms[1], m.down_late_share * 100.0, gateway_core::preflight::LATE_AFTER_MS, m.down_loss * 100.0,
                m.up_loss.map_or("-".into(), |l| format!("{:.1} %", l * 100.0)));
            println!("  video {:.1} / {:.1} frames/s (A / B), age p50/p99 {} ms, {:.1} Mbit/s; clock offset {} ms over {:.1} s",
                m.frames_per_s[0], m.frames_per_s[1], pair(m.frame_age_ms), m.video_mbit_s,
                m.clock_offset_ms.zip(m.clock_error_ms).map_or("-".into(), |(o, e)| format!("{o:.1} ± {e:.1}")), m.window_s);
        }
    }
    match verdict.verdict {
        Level::Go => ExitCode::SUCCESS,
        Level::Degraded => ExitCode::from(EXIT_DEGRADED),
        Level::NoGo => ExitCode::from(EXIT_NO_GO),
    }
}

#[cfg(test)]
mod tests {
    use super::site_policy;
    use std::path::PathBuf;

    fn file(name: &str, text: &str) -> Option<PathBuf> {
        let p = std::env::temp_dir().join(format!("preflight-{}-{name}.toml", std::process::id()));
        std::fs::write(&p, text).unwrap();
        Some(p)
    }

    #[test]
    fn the_preflight_judges_against_the_sites_own_policy_file() {
        let defaults = site_policy(&None).unwrap();
        assert_eq!(defaults.rtt_hold, 0.4);
        // The shipped example reads, and its latency policy is the default one.
        let example = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../gateway-site/config/site.example.toml");
        let p = site_policy(&Some(example)).unwrap();
        assert_eq!(
            (p.rtt_full, p.rtt_hold),
            (defaults.rtt_full, defaults.rtt_hold)
        );
        // A site with a stricter hold: the verdict uses it.
        let strict = file(
            "strict",
            "[supervisor.latency]\nhold_rtt_ms = 300.0\nresume_rtt_ms = 250.0\n",
        );
        assert_eq!(site_policy(&strict).unwrap().rtt_hold, 0.3);
        // Unknown fields and impossible policies are refused, naming what is wrong.
        let unknown = file("unknown", "[supervisor]\nhold_rtt = 1\n");
        assert!(site_policy(&unknown).unwrap_err().contains("hold_rtt"));
        let bad = file("bad", "[supervisor.latency]\nfloor_scale = 2.0\n");
        assert!(site_policy(&bad).unwrap_err().contains("floor_scale"));
        let missing = Some(PathBuf::from("/nonexistent/site.toml"));
        assert!(site_policy(&missing)
            .unwrap_err()
            .contains("/nonexistent/site.toml"));
    }
}
