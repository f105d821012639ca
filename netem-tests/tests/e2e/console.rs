//! The operator's console page in a real browser (issue #14): headless Chromium over the
//! DevTools protocol against a real site (simulator) and a real remote with `--input console`.

use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

use crate::browser::Browser;
use crate::common::*;

/// A remote whose input is the console page, served on `viewer_port`, with `extra` arguments.
pub(crate) fn console_remote(
    port: u16,
    pki: &Path,
    identity: &str,
    viewer_port: u16,
    duration_s: f64,
    report: &Path,
    extra: &[&str],
) -> Child {
    remote_command(port, pki, identity)
        .args(extra)
        .args([
            "--input",
            "console",
            "--viewer",
            &format!("127.0.0.1:{viewer_port}"),
            "--duration-s",
            &duration_s.to_string(),
            "--no-record",
        ])
        .arg("--report")
        .arg(report)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// A console page's remote, its page on a port of its own, its report at `report`.
pub(crate) struct PageConsole {
    child: Child,
    reap: Reap,
    /// The port the page is served on.
    pub(crate) viewer: u16,
    /// Where the remote writes its report when it ends.
    pub(crate) report: std::path::PathBuf,
}

impl PageConsole {
    /// A remote as `identity` for `duration_s`, reporting to `dir/report`.
    pub(crate) fn start(
        dir: &TempDir,
        pki: &Path,
        port: u16,
        identity: &str,
        report: &str,
        duration_s: f64,
    ) -> PageConsole {
        let viewer = free_tcp_port();
        let report = dir.0.join(report);
        let child = console_remote(port, pki, identity, viewer, duration_s, &report, &[]);
        PageConsole {
            reap: Reap(child.id()),
            child,
            viewer,
            report,
        }
    }

    /// The page's address.
    pub(crate) fn url(&self) -> String {
        format!("http://127.0.0.1:{}/", self.viewer)
    }

    /// Ends the remote as Ctrl-C would; it must exit 0. Its report, read.
    pub(crate) fn finish(self) -> serde_json::Value {
        interrupt(&self.child);
        wait_ok(self.child);
        self.reap.done();
        read(&self.report)
    }
}

/// What a [`page_run`] holds until the test ends: the test lock and Chromium's profile.
pub(crate) struct Held {
    _serial: std::sync::MutexGuard<'static, ()>,
    _profile: TempDir,
    /// The site's zenoh port (a test that restarts the site starts the new one there).
    port: u16,
}

/// A site (with `site_extra` in its file) and a console page of `identity` open in Chromium,
/// once the page says `ready` (a JavaScript expression), within 30 s.
pub(crate) fn page_run(
    name: &str,
    site_extra: &str,
    identity: &str,
    ready: &str,
) -> (Held, TempDir, Site, PageConsole, Browser) {
    let (serial, dir, pki, port) = setup(name);
    let site = Site::in_dir(&dir, port, site_extra, 40.0);
    let console = PageConsole::start(
        &dir,
        &pki,
        port,
        identity,
        &format!("{identity}.json"),
        25.0,
    );
    let profile = TempDir::new(&format!("{name}-chromium"));
    let mut b = Browser::open(&profile.0, &console.url());
    assert!(
        b.wait_for(ready, Duration::from_secs(30)),
        "{name}: the page never got to `{ready}`: {}",
        b.eval("JSON.stringify(consoleState.status)")
    );
    let held = Held {
        _serial: serial,
        _profile: profile,
        port,
    };
    (held, dir, site, console, b)
}

/// The site's state-change lines ("site: A → B (reasons)") after line `from`, with their
/// arrival times.
pub(crate) fn transitions(site: &Site, from: usize) -> Vec<(Instant, String)> {
    site.lines.lock().unwrap()[from..]
        .iter()
        .filter(|(_, l)| l.contains(" → "))
        .cloned()
        .collect()
}

/// Wait for a state line after `from` that contains `what`; when it came.
pub(crate) fn wait_line(
    site: &Site,
    from: usize,
    what: &str,
    timeout: Duration,
) -> Option<Instant> {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if let Some((at, _)) = transitions(site, from)
            .into_iter()
            .find(|(_, l)| l.contains(what))
        {
            return Some(at);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    None
}

/// The site's last state lines, for a failure's message.
pub(crate) fn history(site: &Site) -> Vec<String> {
    let t = transitions(site, 0);
    t[t.len().saturating_sub(12)..]
        .iter()
        .map(|(_, l)| l.clone())
        .collect()
}

pub(crate) fn mark(site: &Site) -> usize {
    site.lines.lock().unwrap().len()
}

pub(crate) fn space(b: &mut Browser, down: bool) {
    b.key(down, " ", "Space", 32);
}

fn forward(b: &mut Browser, down: bool) {
    b.key(down, "w", "KeyW", 87);
}

/// Press the deadman (after a release) and drive +x until the site is in Teleop. A try can
/// miss when this 2-core machine stalls a gateway while Chromium renders (the commands expire
/// and the site holds, as it must): up to three tries.
pub(crate) fn drive(b: &mut Browser, site: &Site, what: &str) {
    for _ in 0..3 {
        space(b, false);
        forward(b, false);
        std::thread::sleep(Duration::from_millis(200));
        let m = mark(site);
        space(b, true);
        forward(b, true);
        if wait_line(site, m, "→ Teleop", Duration::from_secs(2)).is_some() {
            std::thread::sleep(Duration::from_millis(300));
            if in_teleop(site) {
                return;
            }
        }
    }
    panic!(
        "{what}: holding the deadman key did not start teleoperation: {:?}; page {}",
        history(site),
        b.eval("JSON.stringify({status: consoleState.status, keys: [...consoleState.keys], beats: consoleState.beats, rafs: consoleState.rafs, longGaps: consoleState.longGaps, maxGap: consoleState.maxGap})")
    );
}

pub(crate) fn in_teleop(site: &Site) -> bool {
    transitions(site, 0)
        .last()
        .is_some_and(|(_, l)| l.ends_with("→ Teleop ()"))
}

/// How a stop went.
enum Stop {
    /// The deadman released by the page's action stopped teleoperation after this many ms.
    Released(f64),
    /// Something else stopped it first (a stall: commands expired), not a measurement.
    Interfered(String),
}

/// Drive, then `act` on the page and time the site leaving Teleop; `undo` afterwards.
fn stop_by(
    b: &mut Browser,
    site: &Site,
    what: &str,
    act: &mut dyn FnMut(&mut Browser),
    undo: &mut dyn FnMut(&mut Browser),
) -> Stop {
    drive(b, site, what);
    let m = mark(site);
    let t0 = Instant::now();
    act(b);
    let at = wait_line(site, m, "Teleop →", Duration::from_secs(2));
    undo(b);
    let Some(at) = at else {
        panic!("{what}: the site kept Teleop: {:?}", history(site));
    };
    let line = transitions(site, m)
        .into_iter()
        .find(|(_, l)| l.contains("Teleop →"))
        .map(|(_, l)| l)
        .unwrap_or_default();
    if line.contains("DEADMAN_RELEASED") {
        Stop::Released(at.saturating_duration_since(t0).as_secs_f64() * 1e3)
    } else {
        Stop::Interfered(line)
    }
}

#[test]
fn the_console_page_drives_the_arm_and_a_hidden_or_frozen_page_stops_it_within_ttl() {
    let (_serial, dir, pki, port) = setup("console");
    let site = Site::in_dir(&dir, port, "", 90.0);
    let remote = PageConsole::start(&dir, &pki, port, "operator", "remote.json", 70.0);
    let url = remote.url();
    let profile = TempDir::new("console-chromium");
    let mut b = Browser::open(&profile.0, &url);

    // The page loads, both planes paint, the socket is open and this console has authority.
    assert!(
        b.wait_for(
            "consoleState.open && consoleState.painted[0] !== null && consoleState.painted[1] !== null \
             && consoleState.status && consoleState.status.site && consoleState.status.site.authority === 'this console'",
            Duration::from_secs(20)
        ),
        "the console never showed both planes with authority: {}",
        b.eval("JSON.stringify({open: consoleState.open, painted: consoleState.painted, status: consoleState.status})")
    );
    // Both planes carry their id and age on the canvas.
    let tags = b.eval(
        "[document.getElementById('tA').textContent, document.getElementById('tB').textContent]",
    );
    for t in tags.as_array().unwrap() {
        let t = t.as_str().unwrap();
        assert!(t.contains("frame ") && t.contains(" ms"), "plane tag {t:?}");
    }
    // Pixels, not just "no error": both planes show an image with contrast on the screen (a
    // screenshot of each canvas's middle), and the worker that draws them says the same.
    for plane in ["cA", "cB"] {
        let spread = b.screen_spread(plane);
        assert!(
            spread > 40,
            "{plane} is flat on the screen: spread {spread}"
        );
    }
    let drawn = b.eval("consoleState.spread");
    assert!(
        drawn[0].as_f64().unwrap_or(0.0) > 40.0 && drawn[1].as_f64().unwrap_or(0.0) > 40.0,
        "the worker drew flat planes: {drawn}"
    );

    // Holding the deadman key moves the arm: the magnet in the site's scene moves by more than
    // 0.3 mm (it stands still to the 0.1 mm the scene is rounded to) (once the site's view is fresh enough for it to allow speed: on this loaded machine
    // the view ages past the site's 300 ms limit now and then, and the site rightly holds).
    // The page's first seconds (Chromium starting, the script compiled, the first frames) load
    // this machine: wait for a view the site would let move (younger than its 200 ms
    // full-speed age) before asking for motion.
    let settled = b.wait_for(
        "consoleState.status.site.view_age_ms !== null && consoleState.status.site.view_age_ms < 200",
        Duration::from_secs(20),
    );
    println!(
        "view settled: {settled}, {}",
        b.eval("consoleState.status.site.view_age_ms")
    );
    let at_rest = b.eval("consoleState.status.scene.magnet_center");
    let moved_expr = format!(
        "(() => {{ const a = {at_rest}, c = consoleState.status.scene.magnet_center; \
         return Math.hypot(c[0] - a[0], c[1] - a[1], c[2] - a[2]) > 0.3; }})()"
    );
    let mut moved = false;
    for attempt in 0..4 {
        drive(&mut b, &site, &format!("motion {attempt}"));
        if b.wait_for(&moved_expr, Duration::from_secs(4)) {
            moved = true;
            break;
        }
    }
    let now_at = b.eval("consoleState.status.scene.magnet_center");
    assert!(
        moved,
        "holding the deadman and w did not move the magnet: {at_rest} → {now_at}; {}",
        b.eval("JSON.stringify(consoleState.status.site)")
    );
    println!("the magnet moved from {at_rest} to {now_at} (mm) under the page's keys");
    // The link's health as the page shows it: on loopback the site accepted (nearly) every
    // command of this console, the states come with little loss and jitter.
    let site_now = b.eval("consoleState.status.site");
    println!("link health on the page: {site_now}");
    assert!(
        num(&site_now, &["commands_accepted"]) > 0.5
            && num(&site_now, &["down_loss"]) < 0.5
            && num(&site_now, &["down_jitter_ms"]) < 100.0,
        "{site_now}"
    );
    let rows = b.eval("document.getElementById('status').textContent");
    assert!(
        rows.as_str()
            .is_some_and(|t| t.contains("jitter") && t.contains("commands accepted")),
        "{rows}"
    );
    space(&mut b, false);
    forward(&mut b, false);

    // Releasing the deadman key stops it. A frozen page (no script,
    // no animation frames) and a hidden one (another page in front) stop it too, within the TTL
    // + one tick, three times each. (A frozen page: its script paused by the debugger, as a
    // hung page; a hidden one: see `Browser::hide`.)
    let ttl_plus_tick_ms = 100.0 + 2.0;
    let (mut released_ms, mut frozen_ms, mut hidden_ms) = (Vec::new(), Vec::new(), Vec::new());
    let mut interfered = Vec::new();
    for attempt in 0..12 {
        if frozen_ms.len() >= 3 && hidden_ms.len() >= 3 && !released_ms.is_empty() {
            break;
        }
        let what = format!("attempt {attempt}");
        let stop = if released_ms.is_empty() {
            let r = stop_by(&mut b, &site, &what, &mut |b| space(b, false), &mut |_| {});
            if let Stop::Released(v) = r {
                released_ms.push(v);
                continue;
            }
            r
        } else if frozen_ms.len() <= hidden_ms.len() {
            let r = stop_by(&mut b, &site, &what, &mut |b| b.freeze(true), &mut |b| {
                b.freeze(false)
            });
            if let Stop::Released(v) = r {
                frozen_ms.push(v);
                // Thawed with the key still down: nothing moves until it is released and
                // pressed again.
                let m = mark(&site);
                std::thread::sleep(Duration::from_millis(700));
                assert!(
                    transitions(&site, m)
                        .iter()
                        .all(|(_, l)| !l.contains("→ Teleop")),
                    "{what}: motion resumed by itself after the thaw: {:?}",
                    transitions(&site, m)
                );
                assert_eq!(
                    b.eval("consoleState.status.awaiting_release"),
                    json!(true),
                    "the page shows the deadman withheld"
                );
                continue;
            }
            r
        } else {
            let r = stop_by(&mut b, &site, &what, &mut |b| b.hide(true), &mut |b| {
                b.hide(false)
            });
            if let Stop::Released(v) = r {
                hidden_ms.push(v);
                continue;
            }
            r
        };
        if let Stop::Interfered(line) = stop {
            interfered.push(line);
        }
    }
    // A second console page (another tab on the same address) is refused the controls while
    // this one holds them, and this one keeps them.
    let second = b.cover(&url);
    std::thread::sleep(Duration::from_secs(1));
    b.uncover(&second);
    assert!(
        b.wait_for(
            "consoleState.open && consoleState.status.page_fault === null",
            Duration::from_secs(3)
        ),
        "the first page lost the controls to a second one: {}",
        b.eval("JSON.stringify(consoleState.status)")
    );
    assert!(!released_ms.is_empty() && frozen_ms.len() >= 3 && hidden_ms.len() >= 3,
        "released {released_ms:?}, frozen {frozen_ms:?}, hidden {hidden_ms:?}; stopped by something else: {interfered:?}");
    println!(
        "console page: deadman key released → site leaves Teleop after {released_ms:?} ms; frozen → {frozen_ms:?} ms; \
         hidden → {hidden_ms:?} ms (TTL + one tick = {ttl_plus_tick_ms} ms; the page counts as gone after 50 ms of silence); \
         stopped first by something else (a stalled machine) {} times: {interfered:?}",
        interfered.len()
    );
    for v in released_ms.iter().chain(&frozen_ms).chain(&hidden_ms) {
        assert!(
            *v <= ttl_plus_tick_ms,
            "a stop took {v:.1} ms: frozen {frozen_ms:?}, hidden {hidden_ms:?}"
        );
    }

    // A frozen review frame never counts as a fresh view: with the deadman held and the view
    // frozen, the site's stale-view policy takes the speed to zero.
    // (Frozen first, then driven: Teleop with the deadman held, and the speed held at zero.)
    b.key(true, "p", "KeyP", 80);
    b.key(false, "p", "KeyP", 80);
    let stale = "consoleState.status.site.state === 'Teleop' && consoleState.status.site.reasons.includes('STALE_VIEW') \
                 && consoleState.status.site.speed_scale === 0";
    let mut frozen_held = false;
    for attempt in 0..3 {
        drive(&mut b, &site, &format!("frozen frame {attempt}"));
        if b.wait_for(stale, Duration::from_secs(3)) {
            frozen_held = true;
            break;
        }
    }
    assert!(
        frozen_held,
        "a frozen frame counted as fresh: {}",
        b.eval("JSON.stringify(consoleState.status)")
    );
    let view_age = b.eval("consoleState.status.site.view_age_ms");
    b.screenshot(&dir.0.join("console-frozen.jpg"));
    b.key(true, "p", "KeyP", 80);
    b.key(false, "p", "KeyP", 80);
    space(&mut b, false);
    forward(&mut b, false);
    // Live again: the picture once both planes have a fresh frame on them.
    b.wait_for(
        "['tA', 'tB'].every(t => document.getElementById(t).className === 'tag')",
        Duration::from_secs(3),
    );
    b.screenshot(&dir.0.join("console.jpg"));
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        for f in ["console.jpg", "console-frozen.jpg"] {
            let _ = std::fs::copy(dir.0.join(f), Path::new(&out).join(f));
        }
    }
    let page = b.eval("JSON.stringify({rafs: consoleState.rafs, seconds: performance.now() / 1e3, longGaps: consoleState.longGaps, maxGap: consoleState.maxGap, renders3d: view3d.renders, render3dMs: view3d.renderMs})");
    drop(b);

    let r = remote.finish();
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let c = &r["console"];
    assert!(num(c, &["busy"]) >= 1.0, "the second page was refused: {c}");
    assert_eq!(num(c, &["refused"]), 0.0, "{c}");
    assert!(num(c, &["faults"]) >= 6.0, "{c}");
    // An arm never driven reports 0 (the observer's test).
    let travel = num(&s, &["max_magnet_travel_m"]);
    assert!(travel > 1e-3, "{s}");
    let f = &r["fluoro"];
    assert!(num(f, &["painted"]) > 100.0, "{f}");
    println!(
        "the page's animation frames (freezes and hides included): {page}; magnet travel {:.2} mm",
        travel * 1e3
    );
    println!(
        "view age at the site with the frame frozen: {view_age} ms; capture → painted (page's acknowledgement) ms p50/p99/max {} \
         against capture → decoded {} in the same run",
        f["painted_age_ms"], f["age_ms"]
    );
}

#[test]
fn an_observers_console_page_has_no_controls_and_its_keys_move_nothing() {
    let (_held, dir, site, observer, mut b) = page_run(
        "console-observer",
        "",
        "observer",
        "consoleState.open && consoleState.status && consoleState.status.site && consoleState.painted[0] !== null",
    );
    assert_eq!(
        b.eval("getComputedStyle(document.getElementById('controls')).display"),
        json!("none")
    );
    let m = mark(&site);
    for _ in 0..3 {
        space(&mut b, false);
        std::thread::sleep(Duration::from_millis(200));
        space(&mut b, true);
        forward(&mut b, true);
        std::thread::sleep(Duration::from_millis(800));
    }
    // The keys did reach the page (held as the test left them), and the remote sent nothing.
    assert_eq!(
        b.eval("[...consoleState.keys].includes(' ') && [...consoleState.keys].includes('w')"),
        json!(true)
    );
    assert_eq!(b.eval("consoleState.status.sent.deadman"), json!(false));
    assert!(
        transitions(&site, m)
            .iter()
            .all(|(_, l)| !l.contains("→ Teleop")),
        "{:?}",
        transitions(&site, m)
    );
    drop(b);
    observer.finish();

    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    assert_eq!(num(&s, &["max_magnet_travel_m"]), 0.0, "{s}");
}

#[test]
fn a_web_page_from_elsewhere_cannot_open_the_console_socket() {
    let (_serial, dir, pki, port) = setup("console-origin");
    let site = Site::in_dir(&dir, port, "", 30.0);
    let remote = PageConsole::start(&dir, &pki, port, "operator", "remote.json", 15.0);
    let viewer = remote.viewer;
    std::thread::sleep(Duration::from_secs(2));
    let upgrade = |origin: Option<&str>| -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", viewer)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
        let origin = origin.map_or(String::new(), |o| format!("Origin: {o}\r\n"));
        write!(
            s,
            "GET /console HTTP/1.1\r\nHost: 127.0.0.1:{viewer}\r\n{origin}Upgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
        )
        .unwrap();
        let mut buf = [0u8; 512];
        let n = s.read(&mut buf).unwrap_or(0);
        String::from_utf8_lossy(&buf[..n])
            .lines()
            .next()
            .unwrap_or("")
            .to_string()
    };
    for origin in [None, Some("http://evil.example"), Some("null")] {
        let status = upgrade(origin);
        assert!(status.contains(" 403 "), "{origin:?}: {status}");
    }
    let own = format!("http://127.0.0.1:{viewer}");
    assert!(upgrade(Some(&own)).contains(" 101 "), "its own page may");
    remote.finish();

    interrupt(&site.child);
    site.finish(&dir.0.join("site.json"));
}

/// The magnet's distance (mm) and angle (°) from planned pose `i`, from the site's scene.
fn from_pose(b: &mut Browser, i: usize) -> (f64, f64) {
    let v = b.eval(&format!(
        "(() => {{ const s = consoleState.status.scene, p = s.poses[{i}], c = s.magnet_center, a = s.magnet_axis; \
         return [Math.hypot(p.center[0] - c[0], p.center[1] - c[1], p.center[2] - c[2]), \
         Math.acos(Math.min(1, p.axis[0] * a[0] + p.axis[1] * a[1] + p.axis[2] * a[2])) * 180 / Math.PI]; }})()"
    ));
    let at = |k: usize| v[k].as_f64().unwrap_or_else(|| panic!("pose distance {v}"));
    (at(0), at(1))
}

#[test]
fn the_3d_view_draws_the_sites_scene_and_its_plans_and_the_arm_goes_to_a_branch_plan_while_held() {
    let (_held, dir, site, remote, mut b) = page_run(
        "console-3d",
        "",
        "operator",
        "consoleState.status && consoleState.status.scene",
    );
    // Off until turned on: nothing rendered.
    assert_eq!(b.eval("view3d.renders"), json!(0));
    b.eval("document.getElementById('show3d').click(); true");
    // The site's own scene: its arm (9 points: 7 joints, flange, magnet), its three keep-out
    // volumes, its twin's wire and predicted tip; and the pixels show the arm (orange) and the
    // magnet (red), not just "no error".
    assert!(
        b.wait_for("view3d.renders >= 3", Duration::from_secs(20)),
        "the 3D view never rendered: {}",
        b.eval("JSON.stringify(view3d)")
    );
    let scene = b.eval("consoleState.status.scene");
    assert_eq!(scene["arm"].as_array().unwrap().len(), 9, "{scene}");
    // The site's policy as its scene says it (issue #17), on the page in words.
    assert_eq!(scene["policy"]["latency"]["hold_rtt_ms"], 400.0, "{scene}");
    assert!(
        b.wait_for(
            "document.getElementById('status').textContent.includes('policy')",
            Duration::from_secs(5)
        ),
        "no policy row"
    );
    let table = b.eval("document.getElementById('status').textContent");
    assert!(
        table.as_str().unwrap().contains(
            "full speed to 100 ms RTT, hold beyond 400 ms · view: full speed to 200 ms, stale at 300 ms · command TTL 100 ms"
        ),
        "{table}"
    );
    // The live verdict beside it is judged by that same published policy.
    assert_eq!(
        b.eval("consoleState.status.verdict.judged_by"),
        json!("the site's published policy")
    );
    assert_eq!(scene["obstacles"].as_array().unwrap().len(), 3, "{scene}");
    assert!(
        scene["wire"].as_array().unwrap().len() > 2 && scene["tip"].is_array(),
        "{scene}"
    );
    let px = b.eval("view3d.pixels()");
    let lit = num(&px, &["lit"]) / num(&px, &["total"]);
    println!(
        "3D view pixels: {px}; render times, ms (software rendering): {}",
        b.eval("view3d.renderMs")
    );
    assert!(lit > 0.05, "the 3D view is empty: {px}");
    assert!(
        num(&px, &["red"]) > 100.0 && num(&px, &["orange"]) > 300.0,
        "no arm or magnet drawn: {px}"
    );

    // The site planned every branch of its phantom (sim.plan_branches_field_mt, 30 mT) and
    // lists the plans as its planned poses; the page lists them, and the selected one is drawn
    // as a ghost magnet (cyan pixels).
    let names = b.eval("consoleState.status.scene.poses.map(p => p.name)");
    assert_eq!(
        names,
        json!([
            "steer into M1",
            "steer into ACA",
            "steer into aneurysm",
            "steer into M2 superior",
            "steer into M2 inferior"
        ]),
        "the site's planned poses"
    );
    assert!(
        b.wait_for(
            "document.querySelectorAll('#poselist input').length === 5",
            Duration::from_secs(5)
        ),
        "the page does not list the poses: {}",
        b.eval("document.getElementById('poselist').innerHTML")
    );
    b.eval("document.querySelector('#poselist input[value=\"0\"]').click(); true");
    assert!(
        b.wait_for(
            "view3d.pixels() && view3d.pixels().ghost > 200",
            Duration::from_secs(10)
        ),
        "no ghost of the selected pose drawn: {}",
        b.eval("JSON.stringify(view3d.pixels())")
    );

    // Go to it: hold the deadman and G. The site moves the magnet toward the pose it planned
    // (at its go-to speed, 10 mm/s by default), and stops when G is let go.
    let (d0, a0) = from_pose(&mut b, 0);
    let mut reached = None;
    for attempt in 0..3 {
        space(&mut b, false);
        b.key(false, "g", "KeyG", 71);
        std::thread::sleep(Duration::from_millis(200));
        let m = mark(&site);
        space(&mut b, true);
        b.key(true, "g", "KeyG", 71);
        if wait_line(&site, m, "→ Teleop", Duration::from_secs(2)).is_none() {
            println!("go to pose, try {attempt}: no Teleop: {:?}", history(&site));
            continue;
        }
        // What the remote sends (its status to the page, every 100 ms).
        assert!(
            b.wait_for(
                "consoleState.status.sent.mode.goto === 0",
                Duration::from_secs(1)
            ),
            "the remote does not send go-to-pose 0: {}",
            b.eval("JSON.stringify(consoleState.status.sent)")
        );
        let closer = format!(
            "(() => {{ const s = consoleState.status.scene, p = s.poses[0], c = s.magnet_center; \
             return Math.hypot(p.center[0] - c[0], p.center[1] - c[1], p.center[2] - c[2]) < {} ; }})()",
            d0 - 8.0
        );
        if b.wait_for(&closer, Duration::from_secs(6)) {
            reached = Some(from_pose(&mut b, 0));
            break;
        }
    }
    let (d1, a1) = reached.unwrap_or_else(|| {
        panic!(
            "holding the deadman and G did not bring the magnet 8 mm nearer pose 0 (from {d0:.1} mm): {:?}; {}",
            history(&site),
            b.eval("JSON.stringify(consoleState.status.site)")
        )
    });
    b.key(false, "g", "KeyG", 71);
    assert!(
        b.wait_for(
            "consoleState.status.sent.mode === 'position'",
            Duration::from_secs(2)
        ),
        "letting go of G did not end go-to-pose: {}",
        b.eval("JSON.stringify(consoleState.status.sent)")
    );
    space(&mut b, false);
    println!(
        "go to 'steer into M1': {d0:.1} mm / {a0:.1}° → {d1:.1} mm / {a1:.1}° from the pose while held"
    );
    assert!(
        a1 <= a0 + 0.5,
        "the magnet turned away from the pose: {a0}° → {a1}°"
    );
    b.eval("document.getElementById('c3d').scrollIntoView({block: 'center'}); true");
    std::thread::sleep(Duration::from_millis(300));
    b.screenshot(&dir.0.join("console-3d.jpg"));
    if std::env::var_os("E2E_KEEP").is_some() {
        b.screenshot(&dir.0.join("console-3d.png"));
    }
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        let _ = std::fs::copy(
            dir.0.join("console-3d.jpg"),
            Path::new(&out).join("console-3d.jpg"),
        );
    }
    // A list that changes under the selection (the site restarted with other poses) drops it:
    // the same index may name another pose now.
    let dropped = b.eval(
        "(() => { const before = consoleState.goto, s = consoleState.status.scene; \
         poses(Object.assign({}, s, {poses: s.poses.slice().reverse()})); return [before, consoleState.goto]; })()",
    );
    assert_eq!(
        dropped,
        json!([0, null]),
        "selection across a changed pose list"
    );
    drop(b);
    remote.finish();
    interrupt(&site.child);
    site.finish(&dir.0.join("site.json"));
}

/// The pre-flight's verdict kept up on the console page (issue #17): over the last 10 s of the
/// session, by the policy the site publishes. A site whose stale-view limit is 2 ms makes the
/// page say NO-GO with that reason, while the RTT and the frames are measured (it is not NO-GO
/// for having nothing); the row is coloured as a stop. When the site restarts, the new
/// session's verdict starts over, by the new site's policy.
///
/// The limit is below any age a rendered and encoded 1024² frame can have (a JPEG encode alone
/// is 10.5 ms in release, docs/fluoroscopy.md). It was 20 ms, which a run on 2026-12-24 passed
/// with frames 20.3 ms old at p50, once the site's render and encode had got cheaper (032daaa).
#[test]
fn the_console_page_keeps_the_preflight_verdict_up_by_the_sites_published_policy() {
    let (held, dir, site, remote, mut b) = page_run(
        "console-verdict",
        "[supervisor.view]\nfull_speed_age_ms = 1.0\nstale_age_ms = 2.0\n",
        "operator",
        "consoleState.status && consoleState.status.verdict && \
         consoleState.status.verdict.measured && \
         consoleState.status.verdict.measured.window_s >= 4",
    );
    let v = b.eval("consoleState.status.verdict");
    println!("the page's verdict: {v}");
    assert_eq!(v["verdict"], "NO-GO", "{v}");
    assert_eq!(v["judged_by"], "the site's published policy", "{v}");
    let reasons: Vec<&str> = strings(&v, "reasons");
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("past the site's 2 ms stale-view limit")),
        "{v}"
    );
    // Measured, not missing: an RTT, both planes' frames, their ages.
    let m = &v["measured"];
    assert!(m["rtt_ms"][0].as_f64().is_some(), "{v}");
    assert!(
        ["the site's probes", "the participants list's echo"]
            .contains(&v["rtt_from"].as_str().unwrap()),
        "{v}"
    );
    assert!(m["frames_per_s"][0].as_f64().unwrap() > 3.0, "{v}");
    assert!(m["frames_per_s"][1].as_f64().unwrap() > 3.0, "{v}");
    assert!(m["frame_age_ms"][0].as_f64().unwrap() > 2.0, "{v}");
    assert!(
        !reasons
            .iter()
            .any(|r| r.contains("no live frame") || r.contains("no round-trip")),
        "{v}"
    );
    // On the page, in words, coloured as a stop.
    let row = b.eval(
        "(() => { const r = [...document.querySelectorAll('#status tr')].find(t => t.cells[0].textContent === 'link verdict'); \
         return r ? [r.cells[1].textContent, r.cells[1].className] : null; })()",
    );
    let text = row[0].as_str().unwrap_or_default();
    assert!(
        text.starts_with("NO-GO · expected speed ×0.00")
            && text.contains("judged by the site's published policy"),
        "{row}"
    );
    assert_eq!(row[1], "bad", "{row}");
    let table = b.eval("document.getElementById('status').textContent");
    assert!(
        table
            .as_str()
            .unwrap()
            .contains("past the site's 2 ms stale-view limit"),
        "{table}"
    );
    b.eval("document.getElementById('status').scrollIntoView({block: 'center'}); true");
    std::thread::sleep(Duration::from_millis(300));
    b.screenshot(&dir.0.join("console-verdict.jpg"));
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        let _ = std::fs::copy(
            dir.0.join("console-verdict.jpg"),
            Path::new(&out).join("console-verdict.jpg"),
        );
    }

    // The site restarts, with the supervisor's default policy: the console opens a new session
    // and its verdict starts over (the old window is another session's, its RTTs and frames
    // another site's), so the first verdict of the new session covers only the new session.
    let old_session = b.eval("consoleState.status.session");
    let mut site = site;
    let _ = site.child.kill();
    let _ = site.child.wait();
    let killed = Instant::now();
    let site = Site::in_dir(&dir, held.port, "", 30.0);
    let new_session = format!(
        "consoleState.status && consoleState.status.session !== {old_session} && \
         consoleState.status.link === 'up' && consoleState.status.verdict && \
         consoleState.status.verdict.measured"
    );
    assert!(
        b.wait_for(&new_session, Duration::from_secs(15)),
        "no new session after the site restarted: {}",
        b.eval("JSON.stringify(consoleState.status)")
    );
    let v = b.eval("consoleState.status.verdict");
    let window = v["measured"]["window_s"].as_f64().unwrap();
    let since_kill = killed.elapsed().as_secs_f64();
    println!("after the restart ({since_kill:.1} s after the kill): {v}");
    assert!(
        window < since_kill - 0.5 && window < 4.0,
        "the verdict's window ({window:.1} s) reaches back before the new session ({since_kill:.1} s since the old site was killed): {v}"
    );
    // Nor is it judged by the old site's policy: the old session's scene is forgotten with it
    // (before, the first verdicts after the restart still said "past the site's 2 ms").
    assert!(
        !v["reasons"].as_array().unwrap().iter().any(|r| r
            .as_str()
            .is_some_and(|r| r.contains("site's 2 ms stale-view"))),
        "the new session's first verdict is judged by the old site's policy: {v}"
    );
    // And once its frames are in, it is judged by the new site's policy alone.
    assert!(
        b.wait_for(
            "consoleState.status.verdict.measured.window_s >= 2 && \
             !consoleState.status.verdict.reasons.some(r => r.includes(\"site's 2 ms stale-view\"))",
            Duration::from_secs(8)
        ),
        "{}",
        b.eval("JSON.stringify(consoleState.status.verdict)")
    );
    drop(b);
    remote.finish();
    interrupt(&site.child);
    site.finish(&dir.0.join("site.json"));
}
