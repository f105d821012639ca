//! The run report: JSON (fields in `docs/netem.md`) and an HTML page with plots drawn by
//! plotters' SVG backend (latency CDF, stop timeline, speed scale against RTT).

use plotters::prelude::*;
use serde::Serialize;

use gateway_core::supervisor::State;

use crate::judge::{Check, Metrics, Series, Verdict};
use crate::relay::RelayStats;
use crate::run::Backend;

/// The JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Which impairment backend ran, and why.
    pub backend: String,
    /// Why that backend.
    pub backend_note: String,
    /// How the console reached the site (`scenario::Topology::name`).
    pub topology: String,
    /// Scenario name.
    pub scenario: String,
    /// Its description.
    pub description: String,
    /// Every check passed.
    pub pass: bool,
    /// Every safety check passed (what `suite --quick` gates on).
    pub safety_pass: bool,
    /// The checks: name, value, limit, pass, safety, about.
    pub checks: Vec<Check>,
    /// Figures.
    pub metrics: Metrics,
    /// Relay counters.
    pub relay: RelayStats,
    /// Faults as applied: (wall ns, label).
    pub faults: Vec<(u64, String)>,
    /// Plot data.
    pub series: Series,
}

impl Report {
    /// Assemble.
    pub fn new(
        backend: &Backend,
        scenario: &crate::scenario::Scenario,
        verdict: Verdict,
        relay: RelayStats,
        faults: Vec<(u64, String)>,
    ) -> Self {
        Report {
            backend: backend.name.clone(),
            backend_note: backend.note.clone(),
            topology: if scenario.datagrams {
                format!("{}; commands in QUIC datagrams", scenario.topology.name())
            } else {
                scenario.topology.name()
            },
            scenario: scenario.name.clone(),
            description: scenario.description.clone(),
            pass: verdict.pass,
            safety_pass: verdict.safety_pass,
            checks: verdict.checks,
            metrics: verdict.metrics,
            relay,
            faults,
            series: verdict.series,
        }
    }
}

fn svg(draw: impl FnOnce(&mut String) -> Result<(), String>) -> String {
    let mut out = String::new();
    match draw(&mut out) {
        Ok(()) => out,
        Err(e) => format!("<p>plot failed: {}</p>", html_escape(&e)),
    }
}

fn latency_cdf(v: &[f64]) -> String {
    svg(|out| {
        let root = SVGBackend::with_string(out, (640, 320)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let max = v.last().copied().unwrap_or(1.0).max(1.0) * 1.05;
        let mut chart = ChartBuilder::on(&root)
            .caption("Command one-way delay, CDF", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..max, 0.0..1.0)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("ms")
            .y_desc("fraction")
            .draw()
            .map_err(|e| e.to_string())?;
        let n = v.len().max(1) as f64;
        chart
            .draw_series(LineSeries::new(
                v.iter().enumerate().map(|(i, x)| (*x, (i + 1) as f64 / n)),
                &BLUE,
            ))
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())
    })
}

fn timeline(s: &Series, duration: f64) -> String {
    svg(|out| {
        let root = SVGBackend::with_string(out, (640, 280)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root)
            .caption("State over time (faults shaded)", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..duration, 0.0..8.0)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("s")
            .y_labels(8)
            .y_label_formatter(&|y| {
                u8::try_from(*y as i64)
                    .ok()
                    .and_then(State::from_code)
                    .map_or(String::new(), |s| s.name().to_string())
            })
            .draw()
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(s.faults.iter().map(|(a, b, _)| {
                Rectangle::new([(*a, 0.0), (b.min(duration), 8.0)], RED.mix(0.15).filled())
            }))
            .map_err(|e| e.to_string())?;
        let mut pts: Vec<(f64, f64)> = Vec::new();
        let mut last = 0.0;
        for (t, st) in &s.states {
            pts.push((*t, last));
            last = f64::from(*st);
            pts.push((*t, last));
        }
        pts.push((duration, last));
        chart
            .draw_series(LineSeries::new(pts, &BLACK))
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())
    })
}

fn scale_vs_rtt(s: &Series) -> String {
    svg(|out| {
        let root = SVGBackend::with_string(out, (640, 320)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let max = s
            .scale_vs_rtt
            .iter()
            .map(|p| p.0)
            .fold(0.0, f64::max)
            .max(450.0);
        let mut chart = ChartBuilder::on(&root)
            .caption("Latency speed scale against RTT", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..max, 0.0..1.05)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("RTT, ms")
            .y_desc("scale")
            .draw()
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(
                s.scale_vs_rtt
                    .iter()
                    .map(|(r, k)| Circle::new((*r, *k), 2, BLUE.filled())),
            )
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())
    })
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The HTML page.
pub fn html(r: &Report, duration_s: f64) -> String {
    let rows: String = r
        .checks
        .iter()
        .map(|c| {
            format!(
                "<tr class=\"{}\"><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td><td>{}</td></tr>\n",
                if c.pass { "ok" } else { "bad" },
                html_escape(&c.name),
                c.value,
                c.limit,
                if c.pass { "pass" } else { "FAIL" },
                html_escape(&c.about)
            )
        })
        .collect();
    let m = &r.metrics;
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>netem {name}</title>\
<style>body{{font-family:sans-serif;max-width:960px;margin:auto}}td,th{{padding:2px 8px;text-align:left}}\
tr.bad{{background:#fdd}}tr.ok{{background:#efe}}</style></head><body>\
<h1>{name}: {verdict}</h1><p>{desc}</p><p>Backend: <b>{backend}</b> — {note}</p><p>Topology: {topology}</p>\
<table><tr><th>check</th><th>value</th><th>limit</th><th></th><th>meaning</th></tr>{rows}</table>\
<h2>Figures</h2><ul><li>commands sent {sent}, accepted {acc}; refused {rej:?}</li>\
<li>command one-way p50/p99/max {ow:.1?} ms; site RTT p50/p99/max {rtt:.1?} ms</li>\
<li>frame age p50/p99 {fa:.1?} ms; tracking error max {te:.2} deg; Teleop share {ts:.2}</li>\
<li>fault → stop {fs:.1?} ms</li><li>relay: {relay:?}</li></ul>\
{cdf}{tl}{sc}</body></html>",
        name = html_escape(&r.scenario),
        verdict = if r.pass { "PASS" } else { "FAIL" },
        desc = html_escape(&r.description),
        backend = html_escape(&r.backend),
        note = html_escape(&r.backend_note),
        topology = html_escape(&r.topology),
        sent = m.sent,
        acc = m.accepted,
        rej = m.rejected,
        ow = m.command_one_way_ms,
        rtt = m.rtt_ms,
        fa = m.frame_age_ms,
        te = m.tracking_error_max_deg,
        ts = m.teleop_share,
        fs = m.fault_to_stop_ms,
        relay = (r.relay.up_in, r.relay.up_dropped, r.relay.down_in, r.relay.down_dropped),
        cdf = latency_cdf(&r.series.command_one_way_ms),
        tl = timeline(&r.series, duration_s),
        sc = scale_vs_rtt(&r.series),
    )
}
