//! A stroke network on one machine (issue #18): `sites` sites, each with `operators` operator
//! consoles (the first drives; the others are backup consoles that never ask for authority,
//! `--ask-when-told`) and `observers` observer consoles, all through two stock routers in a
//! chain — a spoke router that dials every site and a hub router that dials the spoke; every
//! console dials the hub and names its site. Real processes, for `seconds`; then every site's
//! report and every console's are checked.
//!
//! One CA issues every hospital's experts, and each site credentials its own operators
//! (`network.credentialed_operators`): at each site, the driving operator of the site before it
//! also asks for a session, and is refused (issue #18: one site's operator refused at another).
//!
//! The sites run without fluoroscopy (and so without the fresh-view interlock) and without a
//! recording: 4 × (2 + 8) consoles decoding video would measure this 2-core machine's decoders,
//! not the network (`docs/scale.md`, the watchers benchmark).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::router::{Router, RouterOptions};
use crate::run::free_port;

/// One check of one site.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// What is checked.
    pub name: String,
    /// Whether it held.
    pub pass: bool,
    /// The figures behind it.
    pub detail: String,
}

/// What one site saw.
#[derive(Debug, Clone, Serialize)]
pub struct SiteResult {
    /// Its key name.
    pub name: String,
    /// The checks.
    pub checks: Vec<Check>,
    /// The driving operator's control-path round trip, ms: p50, p99, max.
    pub control_rtt_ms: [f64; 3],
    /// Each console's figures (commands, states, sessions, authority), by its tag.
    pub consoles: Vec<serde_json::Value>,
    /// The site's report.
    pub report: serde_json::Value,
}

/// What the network saw.
#[derive(Debug, Clone, Serialize)]
pub struct NetworkResult {
    /// The machine's CPU busy while the consoles ran, of all its cores (`/proc/stat`).
    pub cpu_busy: f64,
    /// Each site.
    pub sites: Vec<SiteResult>,
}

/// The machine's (busy, total) CPU time so far, in clock ticks (`/proc/stat`'s first line).
fn cpu_ticks() -> (u64, u64) {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let ticks: Vec<u64> = stat
        .lines()
        .next()
        .unwrap_or_default()
        .split_whitespace()
        .skip(1)
        .filter_map(|t| t.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal: idle and iowait are not busy.
    let total: u64 = ticks.iter().take(8).sum();
    let idle = ticks.get(3).copied().unwrap_or(0) + ticks.get(4).copied().unwrap_or(0);
    (total.saturating_sub(idle), total)
}

/// The drive: released 1 s, +x 2 s, −x 2 s, released 1 s (the release re-arms), repeated.
const DRIVE: &str = "repeat_s = 6.0\n[[segments]]\nt_s = 0.0\n[[segments]]\nt_s = 1.0\ndeadman = true\ntwist = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\n[[segments]]\nt_s = 3.0\ndeadman = true\ntwist = [-0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\n[[segments]]\nt_s = 5.0\n";
const IDLE: &str = "[[segments]]\nt_s = 0.0\n";

fn site_name(i: usize) -> String {
    format!("site-{i}.example")
}

/// The identity name of operator `k` of site `i` (its certificate in the shared PKI folder).
fn operator_name(i: usize, k: usize) -> String {
    format!("operator-s{i}-{k}")
}

/// A site's own folder: the CA and its certificate, named for it.
fn site_dir(pki: &Path, root: &Path, i: usize) -> anyhow::Result<PathBuf> {
    let dir = root.join(format!("site-{i}"));
    let own = dir.join("pki");
    std::fs::create_dir_all(&own)?;
    for f in ["ca.pem", "ca.key"] {
        std::fs::copy(pki.join(f), own.join(f))?;
    }
    let id = certs::Pki::load(pki)?.issue(certs::Role::Site, 2, &[site_name(i)])?;
    certs::pki::write_identity(&own, "site", &id)?;
    Ok(dir)
}

fn start_site(
    exe: &Path,
    dir: &Path,
    port: u16,
    operators: &[String],
    seconds: f64,
) -> anyhow::Result<Child> {
    let config = dir.join("site.toml");
    let listed: Vec<String> = operators.iter().map(|f| format!("\"{f}\"")).collect();
    let listed = listed.join(", ");
    std::fs::write(
        &config,
        format!(
            "[network]\nlisten = [\"quic/127.0.0.1:{port}\"]\npki_dir = \"pki\"\ncredentialed_operators = [{listed}]\n[panel]\nenabled = false\n[fluoro]\nenabled = false\n[supervisor.view]\nrequire_fresh_view = false\n[record]\nenabled = false\n"
        ),
    )?;
    crate::run::site_command(&mut Command::new(exe), &config, dir, seconds)?
        .spawn()
        .context("spawning a site")
}

struct Console {
    child: Child,
    report: PathBuf,
    driver: bool,
}

#[allow(clippy::too_many_arguments)]
fn start_console(
    exe: &Path,
    pki: &Path,
    dir: &Path,
    hub: &str,
    site: &str,
    identity: &str,
    tag: &str,
    seconds: f64,
    driver: bool,
) -> anyhow::Result<Console> {
    let script = dir.join(format!("{tag}.toml"));
    std::fs::write(&script, if driver { DRIVE } else { IDLE })?;
    let report = dir.join(format!("{tag}.json"));
    let mut c = Command::new(exe);
    c.args(["remote", "--quiet", "--no-viewer", "--identity", identity])
        .args(["--connect", hub, "--site-name", site, "--video", "zenoh"])
        .args(["--connect-timeout-ms", "10000"])
        .arg("--pki-dir")
        .arg(pki)
        .arg("--script")
        .arg(&script)
        .args(["--duration-s", &seconds.to_string()])
        .arg("--report")
        .arg(&report)
        .arg("--no-record");
    if identity.starts_with("operator") && !driver {
        c.arg("--ask-when-told");
    }
    let child = c
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join(format!("{tag}.log")))?)
        .spawn()
        .context("spawning a console")?;
    Ok(Console {
        child,
        report,
        driver,
    })
}

fn read(path: &Path) -> serde_json::Value {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

fn num(v: &serde_json::Value, path: &[&str]) -> f64 {
    path.iter().fold(v, |v, k| &v[*k]).as_f64().unwrap_or(0.0)
}

/// Run the network for `seconds` and check every site.
pub fn run(
    exe: &Path,
    sites: usize,
    operators: usize,
    observers: usize,
    seconds: f64,
) -> anyhow::Result<NetworkResult> {
    anyhow::ensure!(
        sites >= 1 && operators >= 1,
        "at least one site and one operator"
    );
    let root = std::env::temp_dir().join(format!("netem-network-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let pki = root.join("pki");
    certs::Pki::create_dir(&pki, 2)?;
    let names: Vec<String> = (0..sites).map(site_name).collect();
    let name_refs: Vec<&str> = names.iter().map(String::as_str).collect();
    // The sites outlive the consoles: they start first and stop after.
    let site_seconds = seconds + 60.0 + 0.5 * (operators + observers) as f64 * sites as f64;
    let mut site_procs = Vec::new();
    let mut endpoints = Vec::new();
    let ca = certs::Pki::load(&pki)?;
    for i in 0..sites {
        let dir = site_dir(&pki, &root, i)?;
        let mut credentialed = Vec::new();
        for k in 0..operators {
            let id = ca.issue(certs::Role::Operator, 2, &[])?;
            certs::pki::write_identity(&pki, &operator_name(i, k), &id)?;
            credentialed.push(certs::identity::fingerprint(&id.cert_der()?).to_string());
        }
        let port = free_port()?;
        endpoints.push(format!("quic/127.0.0.1:{port}"));
        site_procs.push((
            start_site(exe, &dir, port, &credentialed, site_seconds)?,
            dir,
        ));
    }
    let spoke = Router::start_with(
        &pki,
        &root,
        "spoke",
        free_port()?,
        &endpoints,
        &RouterOptions::for_sites(&name_refs),
    )?;
    let hub = Router::start_with(
        &pki,
        &root,
        "hub",
        free_port()?,
        std::slice::from_ref(&spoke.endpoint),
        &RouterOptions::for_sites(&name_refs),
    )?;
    let asker = certs::pki::TlsFiles::in_dir(&pki, "observer");
    hub.wait_for_sites(&asker, &name_refs, Duration::from_secs(120))
        .context("the sites through both routers")?;
    let started = Instant::now();
    let cpu_before = cpu_ticks();
    let mut consoles: Vec<Vec<Console>> = Vec::new();
    for (i, (_, dir)) in site_procs.iter().enumerate() {
        let observers = (0..observers).map(|k| ("observer".to_string(), format!("observer-{k}")));
        let operators = (0..operators).map(|k| (operator_name(i, k), format!("operator-{k}")));
        let mut these = Vec::new();
        for (identity, tag) in observers.chain(operators) {
            // The first operator drives; the others are backups.
            let driver = tag == "operator-0";
            these.push(start_console(
                exe,
                &pki,
                dir,
                &hub.endpoint,
                &names[i],
                &identity,
                &tag,
                seconds,
                driver,
            )?);
        }
        consoles.push(these);
    }
    // The driver of the site before each site asks this one too (its console gives up after
    // its connect timeout).
    let mut strays = Vec::new();
    if sites > 1 {
        for (i, (_, dir)) in site_procs.iter().enumerate() {
            let from = (i + sites - 1) % sites;
            strays.push(start_console(
                exe,
                &pki,
                dir,
                &hub.endpoint,
                &names[i],
                &operator_name(from, 0),
                "stray",
                seconds,
                true,
            )?);
        }
    }
    eprintln!(
        "network: {sites} sites × ({operators} operators + {observers} observers) through two routers, {seconds} s"
    );
    // The consoles stop on their own; a console that is still there long after is killed (and
    // its missing report fails its site's checks).
    let by = started + Duration::from_secs_f64(seconds + 60.0);
    for c in consoles.iter_mut().flatten() {
        while c.child.try_wait()?.is_none() && Instant::now() < by {
            std::thread::sleep(Duration::from_millis(200));
        }
        let _ = c.child.kill();
        let _ = c.child.wait();
    }
    let cpu_after = cpu_ticks();
    let cpu_busy = (cpu_after.0 - cpu_before.0) as f64 / (cpu_after.1 - cpu_before.1).max(1) as f64;
    let mut stray_refused = Vec::new();
    for (stray, (_, dir)) in strays.iter_mut().zip(&site_procs) {
        while stray.child.try_wait()?.is_none() && Instant::now() < by {
            std::thread::sleep(Duration::from_millis(200));
        }
        let _ = stray.child.kill();
        let status = stray.child.wait()?;
        let log = std::fs::read_to_string(dir.join("stray.log")).unwrap_or_default();
        stray_refused.push(
            (!status.success() && log.contains("not credentialed at this site"))
                .then_some(())
                .ok_or_else(|| log.lines().last().unwrap_or("").to_string()),
        );
    }
    let mut results = Vec::new();
    for (i, ((mut site, dir), these)) in site_procs.into_iter().zip(consoles).enumerate() {
        // SAFETY: signalling our own child.
        unsafe {
            libc::kill(site.id() as libc::pid_t, libc::SIGINT);
        }
        let _ = site.wait();
        let report = read(&dir.join("site.json"));
        let reports: Vec<(bool, serde_json::Value)> =
            these.iter().map(|c| (c.driver, read(&c.report))).collect();
        let summaries = these
            .iter()
            .zip(&reports)
            .map(|(c, (_, r))| {
                let tag = c
                    .report
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned());
                let mut summary = serde_json::json!({ "console": tag });
                for field in [
                    "commands_sent",
                    "states_received",
                    "sessions_established",
                    "had_authority",
                    "authority_asked",
                    "site_accepted",
                    "control_rtt_ms",
                ] {
                    summary[field] = r[field].clone();
                }
                summary
            })
            .collect();
        let rtt = reports
            .iter()
            .find(|(d, _)| *d)
            .map(|(_, r)| r["control_rtt_ms"].clone())
            .unwrap_or_default();
        let rtt = [0, 1, 2].map(|k| rtt[k].as_f64().unwrap_or(f64::NAN));
        let mut checks = checks(&report, &reports, operators, observers);
        if let Some(refused) = stray_refused.get(i) {
            let from = &names[(i + sites - 1) % sites];
            checks.push(Check {
                name: "another site's operator refused here".into(),
                pass: refused.is_ok() && num(&report, &["handshakes_refused"]) >= 1.0,
                detail: match refused {
                    Ok(()) => format!(
                        "{from}'s driver refused: not credentialed (handshakes refused {})",
                        num(&report, &["handshakes_refused"])
                    ),
                    Err(last) => format!("{from}'s driver was not refused as expected: {last}"),
                },
            });
        }
        results.push(SiteResult {
            name: names[i].clone(),
            checks,
            control_rtt_ms: rtt,
            consoles: summaries,
            report,
        });
    }
    drop(hub);
    drop(spoke);
    let _ = std::fs::remove_dir_all(&root);
    Ok(NetworkResult {
        cpu_busy,
        sites: results,
    })
}

fn checks(
    site: &serde_json::Value,
    consoles: &[(bool, serde_json::Value)],
    operators: usize,
    observers: usize,
) -> Vec<Check> {
    let mut out = Vec::new();
    let mut check = |name: &str, pass: bool, detail: String| {
        out.push(Check {
            name: name.into(),
            pass,
            detail,
        })
    };
    let sessions = |role: &str| num(site, &["sessions", role]);
    check(
        "every console's session, at its own site only",
        sessions("operator") == operators as f64 && sessions("observer") == observers as f64,
        format!(
            "operator sessions {}, observer sessions {}",
            sessions("operator"),
            sessions("observer")
        ),
    );
    let driver = consoles.iter().find(|(d, _)| *d).map(|(_, r)| r);
    let sent = driver.map_or(0.0, |r| num(r, &["commands_sent"]));
    let accepted = num(site, &["accepted"]);
    check(
        "the driving operator's commands taken",
        sent > 0.0 && accepted >= 0.95 * sent && accepted <= sent,
        format!("accepted {accepted} of {sent}"),
    );
    let holders = consoles
        .iter()
        .filter(|(_, r)| r["had_authority"] == true)
        .count();
    let driver_held = driver.is_some_and(|r| r["had_authority"] == true);
    check(
        "authority with the driving operator only (backups and observers never)",
        holders == 1 && driver_held,
        format!("{holders} console(s) held authority, the driver: {driver_held}"),
    );
    for (field, what) in [
        ("bad_tags", "no envelope with a bad tag"),
        ("malformed", "no malformed envelope"),
    ] {
        check(
            what,
            num(site, &[field]) == 0.0,
            format!("{field} {}", num(site, &[field])),
        );
    }
    // A console's last message or two can arrive after its Goodbye closed its session (seen
    // in the router e2e test); another site's console would be thousands of commands.
    let unknown = num(site, &["unknown_sessions"]);
    check(
        "nothing from another site's consoles (at most 2 a console, in flight at its goodbye)",
        unknown <= 2.0 * consoles.len() as f64,
        format!("unknown_sessions {unknown} for {} consoles", consoles.len()),
    );
    let faults = consoles
        .iter()
        .filter(|(_, r)| {
            r["states"]
                .as_array()
                .is_some_and(|s| s.iter().any(|v| v == "Fault"))
        })
        .count();
    let site_fault = site["states"]
        .as_array()
        .is_some_and(|s| s.iter().any(|v| v == "Fault"));
    check(
        "no fault, at the site or at any console",
        faults == 0 && !site_fault,
        format!("{faults} console(s) saw Fault, the site: {site_fault}"),
    );
    let p99 = num(site, &["period_us", "p99"]);
    check(
        "the loop kept its period (p99 under 10 ms)",
        p99 > 0.0 && p99 < 10_000.0,
        format!("period p99 {p99} µs"),
    );
    let moved = num(site, &["max_magnet_travel_m"]);
    check(
        "the arm moved under its operator",
        moved > 0.01,
        format!("magnet travel {moved} m"),
    );
    let unauthenticated: f64 = consoles
        .iter()
        .map(|(_, r)| num(r, &["downlink_refused", "unauthenticated"]))
        .sum();
    check(
        "no console was handed a message it could not authenticate",
        unauthenticated == 0.0,
        format!("unauthenticated {unauthenticated}"),
    );
    out
}
