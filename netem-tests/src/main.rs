//! netem-tests: the latency and fault-injection harness (docs/netem.md).
//!
//! `run --scenario FILE` runs one scenario, `suite [--quick]` the catalog, `latency` the
//! control-path benchmark, `preflight --scenario FILE` the pre-flight check through a scenario's
//! link. `site` and `remote` are the gateways themselves (the same code as
//! `gateway-site run` and `gateway-remote`): the harness spawns its own binary as both, so a run
//! needs nothing else built.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use netem_tests::run::Broken;
use netem_tests::suite;

/// The gateways' latency and fault-injection harness.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one scenario.
    Run {
        /// The scenario file (TOML, docs/netem.md).
        #[arg(long)]
        scenario: PathBuf,
        /// Write the JSON report here.
        #[arg(long)]
        report_json: Option<PathBuf>,
        /// Write the HTML report here.
        #[arg(long)]
        report_html: Option<PathBuf>,
        /// Work folder (recordings, logs). Default: a temporary folder.
        #[arg(long)]
        work: Option<PathBuf>,
    },
    /// Run the scenario catalog (`netem-tests/scenarios`); reports go to `--out`. The full suite
    /// fails on any failed check; `--quick` fails on safety checks only and reports the
    /// availability ones (docs/netem.md).
    Suite {
        /// Only the scenarios marked `quick` (CI).
        #[arg(long)]
        quick: bool,
        /// Report folder.
        #[arg(long, default_value = "netem-reports")]
        out: PathBuf,
        /// Scenario folder.
        #[arg(long)]
        scenarios: Option<PathBuf>,
    },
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
        report_json: Option<PathBuf>,
    },
    /// The control path through stock zenoh routers (`zenohd`) against the direct path, same
    /// run: 0, 1 and 2 routers on loopback (issue #18, docs/scale.md).
    Routers {
        /// Seconds of teleoperation per topology.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// The operator's control path (direct) while nobody watches, while N observers watch on
    /// their own video links, and while they watch through a stock router (`--video zenoh`),
    /// in one run (issue #18, docs/scale.md).
    Watchers {
        /// Seconds of teleoperation per session.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Observer consoles.
        #[arg(long, default_value_t = 4)]
        observers: usize,
    },
    /// The site's uplink and CPU with 1, 4, 16 and 32 observer consoles, each dialling the
    /// site or all through one stock zenoh router (issue #18, docs/scale.md). Needs root: the
    /// site runs in a network namespace of its own, whose veth counts what it sends.
    Fanout {
        /// Observer counts.
        #[arg(long, value_delimiter = ',', default_value = "1,4,16,32")]
        observers: Vec<usize>,
        /// Seconds measured per point.
        #[arg(long, default_value_t = 10.0)]
        window_s: f64,
        /// With fluoroscopy: direct, each observer on its own video link; through the router,
        /// the site's signed frames published once.
        #[arg(long)]
        video: bool,
        /// One more console points 20 times a second: how soon each observer gets what the
        /// site relays (the 32nd against the first, and from the pointing console).
        #[arg(long)]
        annotate: bool,
    },
    /// A stroke network on one machine: `sites` sites, each with `operators` operator consoles
    /// (the first drives, the others are backups) and `observers` observer consoles, all
    /// through two stock routers in a chain; fails when any site's check fails (issue #18,
    /// docs/scale.md).
    Network {
        /// Sites.
        #[arg(long, default_value_t = 4)]
        sites: usize,
        /// Operator consoles per site.
        #[arg(long, default_value_t = 2)]
        operators: usize,
        /// Observer consoles per site.
        #[arg(long, default_value_t = 8)]
        observers: usize,
        /// Seconds the consoles run.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
    },
    /// The pre-flight check (`gateway-remote preflight`) through a scenario's link to a site
    /// the harness starts; prints its JSON and exits with its code (0 GO, 4 DEGRADED, 5 NO-GO).
    Preflight {
        /// The scenario file whose link to use (its faults and schedule are not applied).
        #[arg(long)]
        scenario: PathBuf,
        /// Seconds to measure.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// The pre-flight check (as `gateway-remote preflight`), for the harness to spawn.
    #[command(hide = true)]
    RemotePreflight(gateway_remote::cli::PreflightArgs),
    /// The site gateway (as `gateway-site run`), for the harness to spawn.
    #[command(hide = true)]
    Site(gateway_site::cli::RunArgs),
    /// The remote gateway (as `gateway-remote`), for the harness to spawn.
    #[command(hide = true)]
    Remote(Box<gateway_remote::cli::Cli>),
    /// The recording tools (as `gateway-site record`), for the end-to-end tests.
    #[command(hide = true)]
    Record {
        #[command(subcommand)]
        command: gateway_site::record_cli::RecordCommand,
    },
}

fn exe() -> PathBuf {
    std::env::current_exe().unwrap_or_else(|_| PathBuf::from("netem-tests"))
}

fn work_dir(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("netem-{name}-{}", std::process::id()))
}

fn print_summary(r: &netem_tests::report::Report) {
    eprintln!(
        "{:<22} {}  one-way p50/p99 {:>6.1}/{:>6.1} ms  stops {:>3}  fault→stop max {:>6.1} ms  accepted {}/{}",
        r.scenario,
        if r.pass { "PASS" } else { "FAIL" },
        r.metrics.command_one_way_ms[0],
        r.metrics.command_one_way_ms[1],
        r.metrics.stops.len(),
        r.metrics.fault_to_stop_ms.iter().cloned().fold(0.0, f64::max),
        r.metrics.accepted,
        r.metrics.sent,
    );
    for c in r.checks.iter().filter(|c| !c.pass) {
        eprintln!(
            "    FAIL {}: {} (limit {}) — {}",
            c.name, c.value, c.limit, c.about
        );
    }
}

/// How a run that produced no verdict is said: "run broke" when a gateway failed (issue #17),
/// "error" when the harness itself did.
fn failure(e: &anyhow::Error) -> String {
    match e.downcast_ref::<Broken>() {
        Some(b) => format!("run broke: {b}"),
        None => format!("error: {e:#}"),
    }
}

/// A benchmark's ending: its result as JSON on stdout (and in `report`, if given), each of
/// `failed`'s checks on stderr; exit 0 only when it ran, was written and no check failed.
fn emit<T: serde::Serialize>(
    result: anyhow::Result<T>,
    report: Option<&std::path::Path>,
    failed: impl FnOnce(&T) -> Vec<String>,
) -> ExitCode {
    let result = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(1);
        }
    };
    let json = serde_json::to_string_pretty(&result).unwrap_or_default();
    println!("{json}");
    if let Some(p) = report {
        if let Err(e) = std::fs::write(p, &json) {
            eprintln!("error: {}: {e}", p.display());
            return ExitCode::from(1);
        }
    }
    let failed = failed(&result);
    for f in &failed {
        eprintln!("FAILED {f}");
    }
    if failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

fn main() -> ExitCode {
    match Cli::parse().command {
        Command::Site(args) => gateway_site::cli::run_site(args),
        Command::Remote(cli) => gateway_remote::cli::run_cli(*cli),
        Command::Record { command } => gateway_site::record_cli::run(&command),
        Command::RemotePreflight(a) => gateway_remote::cli::run_preflight(a),
        Command::Preflight { scenario, seconds } => {
            let s = match netem_tests::scenario::Scenario::load(&scenario) {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            match netem_tests::preflight::run(&s, &exe(), &work_dir(&s.name), seconds) {
                Ok(r) => {
                    eprint!("{}", r.stderr);
                    println!(
                        "{}",
                        serde_json::to_string_pretty(&r.output).unwrap_or_default()
                    );
                    ExitCode::from(r.code.and_then(|c| u8::try_from(c).ok()).unwrap_or(1))
                }
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::from(1)
                }
            }
        }
        Command::Run {
            scenario,
            report_json,
            report_html,
            work,
        } => {
            let s = match netem_tests::scenario::Scenario::load(&scenario) {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            let work = work.unwrap_or_else(|| work_dir(&s.name));
            match suite::run_one(
                &s,
                &exe(),
                &work,
                report_json.as_deref(),
                report_html.as_deref(),
            ) {
                Ok(r) => {
                    print_summary(&r);
                    println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
                    if r.pass {
                        ExitCode::SUCCESS
                    } else {
                        ExitCode::from(1)
                    }
                }
                Err(e) => {
                    eprintln!("{}", failure(&e));
                    ExitCode::from(1)
                }
            }
        }
        Command::Suite {
            quick,
            out,
            scenarios,
        } => {
            let dir = scenarios.unwrap_or_else(suite::catalog_dir);
            let catalog = match suite::catalog(&dir) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(2);
                }
            };
            if let Err(e) = std::fs::create_dir_all(&out) {
                eprintln!("error: {}: {e}", out.display());
                return ExitCode::from(2);
            }
            let mut failed = Vec::new();
            let mut summary = Vec::new();
            for (_, s) in catalog.iter().filter(|(_, s)| s.quick || !quick) {
                let json = out.join(format!("{}.json", s.name));
                let html = out.join(format!("{}.html", s.name));
                match suite::run_one(s, &exe(), &work_dir(&s.name), Some(&json), Some(&html)) {
                    Ok(r) => {
                        print_summary(&r);
                        if !(if quick { r.safety_pass } else { r.pass }) {
                            failed.push(s.name.clone());
                        }
                        summary.push(serde_json::json!({"scenario": s.name, "pass": r.pass, "safety_pass": r.safety_pass, "metrics": r.metrics, "checks": r.checks}));
                    }
                    Err(e) => {
                        eprintln!("{:<22} {}", s.name, failure(&e));
                        failed.push(s.name.clone());
                        summary.push(serde_json::json!({"scenario": s.name, "pass": false, "safety_pass": false, "broke": e.downcast_ref::<Broken>().is_some(), "error": format!("{e:#}")}));
                    }
                }
            }
            let _ = std::fs::write(
                out.join("summary.json"),
                serde_json::to_string_pretty(&summary).unwrap_or_default(),
            );
            if failed.is_empty() {
                eprintln!(
                    "suite: all {} scenarios passed; reports in {}",
                    summary.len(),
                    out.display()
                );
                ExitCode::SUCCESS
            } else {
                eprintln!("suite: FAILED: {failed:?}; reports in {}", out.display());
                ExitCode::from(1)
            }
        }
        Command::Latency {
            seconds,
            pings,
            report_json,
        } => emit(
            netem_tests::latency::run(seconds, pings),
            report_json.as_deref(),
            |_| Vec::new(),
        ),
        Command::Fanout {
            observers,
            window_s,
            video,
            annotate,
        } => emit(
            netem_tests::fanout::run(
                &exe(),
                &observers,
                window_s,
                netem_tests::fanout::FanoutOptions { video, annotate },
            ),
            None,
            |_| Vec::new(),
        ),
        Command::Watchers { seconds, observers } => emit(
            netem_tests::latency::with_watchers(seconds, observers),
            None,
            |_| Vec::new(),
        ),
        Command::Network {
            sites,
            operators,
            observers,
            seconds,
        } => emit(
            netem_tests::network::run(&exe(), sites, operators, observers, seconds),
            None,
            |results| {
                results
                    .sites
                    .iter()
                    .flat_map(|r| {
                        r.checks
                            .iter()
                            .filter(|c| !c.pass)
                            .map(move |c| format!("{}: {} ({})", r.name, c.name, c.detail))
                    })
                    .collect()
            },
        ),
        Command::Routers { seconds } => {
            emit(netem_tests::latency::through_routers(seconds), None, |_| {
                Vec::new()
            })
        }
    }
}
