//! The console's benchmark (issue #14, "Measure"), one run, real processes: the site
//! (simulator, 2 × 15 frames/s at 1024²), the remote, headless Chromium.
//!
//! - **Input → site**: the deadman pressed → the site enters Teleop (the first tick whose
//!   setpoint follows the operator), and released → the site leaves it; through the console page
//!   (a key event dispatched over the DevTools protocol) against the terminal input (a line on
//!   the keyboard remote's stdin) in the same run, the same site. Both times are taken in this
//!   process: before the input is handed over, and when the site's state line arrives.
//! - **Glass to glass**: capture → painted (the page's acknowledgement, at the remote) against
//!   capture → decoded in the remote, from the same remote and the same frames (its `/stats`),
//!   with Chromium started beforehand so that its start-up is not in them.
//! - **The page's cost**: Chromium's CPU (the browser and every process under it, from
//!   `/proc`), animation frames and painted frames per second, with the 3D view off and on.
//!
//! The figures are printed (and written to `$CONSOLE_BENCH_OUT` if set) for the note and
//! docs/console.md; only that each was measured is asserted, never a time (a timed assertion on
//! this 2-core machine would measure its load, not the code).

use std::io::Write;
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::browser::Browser;
use crate::common::*;
use crate::console::{console_remote, history, mark, space, wait_line};

/// Presses per input path: 30.
const TRIALS: usize = 30;

/// Each measurement window: 10 s.
const WINDOW: Duration = Duration::from_secs(10);

/// p50 and p99 (nearest rank) of `v`, ms.
fn p50_p99(v: &[f64]) -> [f64; 2] {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    [at(0.50), at(0.99)]
}

/// CPU seconds used so far by `root` and every process under it (utime + stime, `/proc`).
pub(crate) fn tree_cpu_s(root: u32) -> f64 {
    let mut procs = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        // After the command name in parentheses: state, ppid, …, utime (14th), stime (15th).
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
            continue;
        };
        let f: Vec<&str> = rest.split_whitespace().collect();
        let num = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        procs.push((pid, num(1) as u32, num(11) + num(12)));
    }
    let mut tree = vec![root];
    let mut i = 0;
    while i < tree.len() {
        let parent = tree[i];
        tree.extend(procs.iter().filter(|p| p.1 == parent).map(|p| p.0));
        i += 1;
    }
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    procs
        .iter()
        .filter(|p| tree.contains(&p.0))
        .map(|p| p.2 as f64 / hz)
        .sum()
}

/// Press and release the deadman `TRIALS` times through `input(down)`; the times (ms) from
/// handing over the input to the site's state line: entering Teleop, leaving it.
fn trials(site: &Site, mut input: impl FnMut(bool)) -> (Vec<f64>, Vec<f64>) {
    let (mut press, mut release) = (Vec::new(), Vec::new());
    for i in 0..TRIALS {
        input(false);
        // 300–316 ms released, varied so that the presses do not lock to the 5 ms command
        // period or the 2 ms control tick.
        std::thread::sleep(Duration::from_millis(300 + (i as u64 * 7) % 17));
        let m = mark(site);
        let t0 = Instant::now();
        input(true);
        let Some(t) = wait_line(site, m, "→ Teleop", Duration::from_secs(2)) else {
            continue;
        };
        press.push(t.duration_since(t0).as_secs_f64() * 1e3);
        std::thread::sleep(Duration::from_millis(200));
        let m = mark(site);
        let t0 = Instant::now();
        input(false);
        if let Some(t) = wait_line(site, m, "Teleop →", Duration::from_secs(2)) {
            release.push(t.duration_since(t0).as_secs_f64() * 1e3);
        }
    }
    (press, release)
}

/// The page over one window: CPU of the browser's process tree and of the gateways, animation
/// frames and painted frames per second.
fn window(b: &mut Browser, gateways: [u32; 2]) -> Value {
    let page = |b: &mut Browser| {
        b.eval("({rafs: consoleState.rafs, gaps: consoleState.longGaps, a: consoleState.paints[0], b: consoleState.paints[1], renders: view3d.renders, draw: consoleState.drawMs.slice().sort((x, y) => x - y)})")
    };
    // The page's main thread: Chromium's own task, script, layout and style times.
    let main = |b: &mut Browser| {
        let m = b.call("Performance.getMetrics", json!({}));
        let get = |name: &str| {
            m["metrics"]
                .as_array()
                .and_then(|a| a.iter().find(|x| x["name"] == name))
                .and_then(|x| x["value"].as_f64())
                .unwrap_or(f64::NAN)
        };
        [
            get("TaskDuration"),
            get("ScriptDuration"),
            get("LayoutDuration") + get("RecalcStyleDuration"),
        ]
    };
    b.call("Performance.enable", json!({}));
    let m0 = main(b);
    let (p0, c0, g0, t0) = (
        page(b),
        tree_cpu_s(b.pid()),
        gateways.map(tree_cpu_s),
        Instant::now(),
    );
    std::thread::sleep(WINDOW);
    let (p1, c1, g1, s) = (
        page(b),
        tree_cpu_s(b.pid()),
        gateways.map(tree_cpu_s),
        t0.elapsed().as_secs_f64(),
    );
    let m1 = main(b);
    let rate = |k: &str| (num(&p1, &[k]) - num(&p0, &[k])) / s;
    let busy = |i: usize| (m1[i] - m0[i]) / s;
    json!({
        "seconds": s,
        "chromium_cpu_cores": (c1 - c0) / s,
        "page_main_thread_busy": {"tasks": busy(0), "script": busy(1), "layout_style": busy(2)},
        "site_cpu_cores": (g1[0] - g0[0]) / s,
        "remote_cpu_cores": (g1[1] - g0[1]) / s,
        "animation_frames_per_s": rate("rafs"),
        "gaps_over_50ms_per_s": rate("gaps"),
        "painted_per_s": [rate("a"), rate("b")],
        "renders_3d_per_s": rate("renders"),
        "draw_ms_sorted_last_100": p1["draw"],
    })
}

fn summary(press: &[f64], release: &[f64]) -> Value {
    json!({
        "presses": press.len(), "press_ms_p50_p99": p50_p99(press),
        "releases": release.len(), "release_ms_p50_p99": p50_p99(release),
    })
}

#[test]
fn console_bench_input_paths_glass_to_glass_and_the_pages_cost() {
    let (_serial, dir, pki, port) = setup("console-bench");
    let site = Site::in_dir(&dir, port, "", 240.0);
    // Chromium first, on a blank page: its start-up is over before anything is measured.
    let profile = TempDir::new("console-bench-chromium");
    let mut b = Browser::open(&profile.0, "about:blank");

    // The terminal path: the keyboard remote, a line on its stdin ("w": deadman and +x; an
    // empty line: released).
    let mut kb = remote_command(port, &pki, "operator")
        .args(["--input", "keyboard", "--duration-s", "90", "--no-record"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let reap_kb = Reap(kb.id());
    let mut stdin = kb.stdin.take().unwrap();
    let mut line = move |down: bool| {
        let _ = writeln!(stdin, "{}", if down { "w" } else { "" });
        let _ = stdin.flush();
    };
    let mut warm = false;
    for _ in 0..30 {
        line(false);
        std::thread::sleep(Duration::from_millis(300));
        let m = mark(&site);
        line(true);
        if wait_line(&site, m, "→ Teleop", Duration::from_secs(1)).is_some() {
            warm = true;
            break;
        }
    }
    assert!(
        warm,
        "the keyboard remote never reached Teleop: {:?}",
        history(&site)
    );
    let terminal = trials(&site, &mut line);
    line(false);
    interrupt(&kb);
    wait_any(kb);
    reap_kb.done();

    // The page path: the console remote, the page in the warm browser.
    let viewer = free_tcp_port();
    let report = dir.0.join("remote.json");
    let remote = console_remote(port, &pki, "operator", viewer, 150.0, &report, &[]);
    let reap = Reap(remote.id());
    b.navigate(&format!("http://127.0.0.1:{viewer}/"));
    assert!(
        b.wait_for(
            "consoleState.open && consoleState.painted[0] !== null && consoleState.painted[1] !== null \
             && consoleState.status.site.authority === 'this console' && consoleState.status.site.view_age_ms < 200",
            Duration::from_secs(30)
        ),
        "the console never had both planes, authority and a fresh view: {}",
        b.eval("JSON.stringify(consoleState.status)")
    );
    let page = trials(&site, |down| space(&mut b, down));
    space(&mut b, false);

    // Glass to glass so far (the remote's distributions since it started: the page's frames,
    // the trials included), then the page's cost with the 3D view off and on.
    let off = window(&mut b, [site.child.id(), remote.id()]);
    let (_, stats) = http_get(viewer, "/stats");
    let stats: Value = serde_json::from_slice(&stats).unwrap();
    b.eval("document.getElementById('show3d').click(); true");
    assert!(
        b.wait_for("view3d.renders >= 2", Duration::from_secs(20)),
        "the 3D view never rendered: {}",
        b.eval("JSON.stringify(view3d)")
    );
    let on = window(&mut b, [site.child.id(), remote.id()]);
    drop(b);
    interrupt(&remote);
    wait_ok(remote);
    reap.done();
    interrupt(&site.child);
    let site_report = site.finish(&dir.0.join("site.json"));

    let (tp, pp) = (p50_p99(&terminal.0), p50_p99(&page.0));
    let result = json!({
        "input_to_site": {
            "terminal": summary(&terminal.0, &terminal.1),
            "page": summary(&page.0, &page.1),
            "page_minus_terminal_press_ms_p50_p99": [pp[0] - tp[0], pp[1] - tp[1]],
        },
        "glass_to_glass": {
            "frames_painted": stats["painted"], "frames_decoded": stats["shown"],
            "capture_to_decoded_ms_p50_p99_max": stats["age_ms"],
            "capture_to_painted_ms_p50_p99_max": stats["painted_age_ms"],
            "decode_ms_p50_p99_max": stats["decode_ms"],
            "site_capture_to_encoded_ms_p50_p99_max": site_report["fluoro"]["capture_to_encoded_ms"],
            "site_frames_sent": site_report["fluoro"]["frames_sent"],
            "site_mean_frame_bytes": site_report["fluoro"]["mean_frame_bytes"],
        },
        "page_3d_off": off,
        "page_3d_on": on,
    });
    println!(
        "console bench: {}",
        serde_json::to_string_pretty(&result).unwrap()
    );
    if let Some(out) = std::env::var_os("CONSOLE_BENCH_OUT") {
        std::fs::write(out, serde_json::to_vec_pretty(&result).unwrap()).unwrap();
    }
    // Each figure was measured: most presses reached the site on both paths, frames were
    // painted and acknowledged, the browser and the gateways ran.
    for (name, (press, release)) in [("terminal", &terminal), ("page", &page)] {
        assert!(
            press.len() >= TRIALS - 3 && release.len() >= TRIALS - 3,
            "{name}: {} presses and {} releases of {TRIALS} reached the site",
            press.len(),
            release.len()
        );
    }
    assert!(num(&stats, &["painted"]) > 100.0, "{stats}");
    for w in [&off, &on] {
        assert!(num(w, &["chromium_cpu_cores"]) > 0.0, "{w}");
        assert!(num(w, &["site_cpu_cores"]) > 0.0, "{w}");
        assert!(num(w, &["animation_frames_per_s"]) > 1.0, "{w}");
    }
    assert!(num(&on, &["renders_3d_per_s"]) > 0.0, "{on}");
}
