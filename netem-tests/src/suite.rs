//! Running one scenario or the catalog.

use std::path::{Path, PathBuf};

use crate::report::{self, Report};
use crate::scenario::Scenario;

/// The catalog folder (`netem-tests/scenarios`).
pub fn catalog_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios"))
}

/// Every scenario in `dir`, sorted by file name.
pub fn catalog(dir: &Path) -> Result<Vec<(PathBuf, Scenario)>, String> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| Scenario::load(&p).map(|s| (p, s)))
        .collect()
}

/// Run one scenario, write its reports, return the report.
pub fn run_one(
    scenario: &Scenario,
    exe: &Path,
    work: &Path,
    json: Option<&Path>,
    html: Option<&Path>,
) -> anyhow::Result<Report> {
    let out = crate::run::run(scenario, exe, work)?;
    let verdict = crate::judge::judge(scenario, &out)?;
    let report = Report::new(
        &out.backend,
        scenario,
        verdict,
        out.relay.clone(),
        out.faults.clone(),
    );
    if let Some(p) = json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?)?;
    }
    if let Some(p) = html {
        std::fs::write(p, report::html(&report, scenario.duration_s))?;
    }
    Ok(report)
}
