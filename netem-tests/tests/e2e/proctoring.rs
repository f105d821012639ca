//! Teleproctoring (issue #15) with real processes: the site (simulator), an operator, three
//! proctors each with their own observer certificate and console page (one headless Chromium,
//! a window each), and the staff panel.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::browser::Browser;
use crate::common::*;
use crate::console::console_remote;
use crate::console_bench::tree_cpu_s;

fn value(b: &mut Browser, expr: &str) -> Value {
    let v = b.eval(&format!("JSON.stringify({expr})"));
    serde_json::from_str(v.as_str().unwrap_or("null")).unwrap_or(Value::Null)
}

/// The control path's RTT p50/p99 (command → acknowledging state) of an operator that drives
/// for `seconds` (its own process, so each phase has its own figures).
fn operator_phase(dir: &TempDir, pki: &Path, port: u16, seconds: f64, name: &str) -> [f64; 2] {
    let report = dir.0.join(format!("{name}.json"));
    let r = remote(
        port,
        pki,
        "operator",
        &script(&dir.0, 0.5),
        seconds,
        &report,
        &[],
    );
    wait_ok(r);
    let rm = read(&report);
    assert!(num(&rm, &["commands_sent"]) > 100.0, "{rm}");
    let rtt = |i: usize| {
        rm["control_rtt_ms"][i]
            .as_f64()
            .filter(|v| *v > 0.0)
            .unwrap_or_else(|| panic!("no control RTT (no command acknowledged): {rm}"))
    };
    [rtt(0), rtt(1)]
}

/// Two proctors' pages (`urls`, of the consoles `names`), each showing both participants; the
/// first draws for 8 s: the pointer latency to the second, ms, p50 and p99, and how many
/// pointer messages arrived.
/// The pointer latency from the first page to the second, p50 and p99 (ms), how many arrived,
/// and the second page's live link verdict at the end.
fn drawing_latency(profile: &Path, urls: &[String], names: &[&str]) -> (f64, f64, usize, Value) {
    let mut b = Browser::open(profile, &urls[0]);
    let pages = [b.current_page(), b.add_page(&urls[1])];
    for (i, p) in pages.iter().enumerate() {
        b.use_page(p);
        assert!(
            b.wait_for(
                "consoleState.open && consoleState.status && consoleState.status.site && consoleState.status.participants && consoleState.status.participants.length === 2",
                Duration::from_secs(40)
            ),
            "{}'s page: {}",
            names[i],
            b.eval("JSON.stringify(consoleState.status)")
        );
    }
    b.use_page(&pages[0]);
    b.eval(DRAW);
    std::thread::sleep(Duration::from_secs(8));
    b.eval("clearInterval(window.drawing), true");
    std::thread::sleep(Duration::from_millis(500));
    let mut latency = pointer_latency(&mut b, &pages[0], &pages[1..]);
    b.use_page(&pages[1]);
    let verdict = b.eval("consoleState.status.verdict");
    (
        percentile(&mut latency, 0.5),
        percentile(&mut latency, 0.99),
        latency.len(),
        verdict,
    )
}

/// A proctor's live verdict has a round trip, from `from`.
fn assert_rtt_from(verdict: &Value, from: &str) {
    assert_eq!(verdict["rtt_from"], from, "{verdict}");
    let p50 = verdict["measured"]["rtt_ms"][0].as_f64();
    assert!(p50.is_some_and(|r| r > 0.0), "{verdict}");
    assert!(
        !strings(verdict, "reasons")
            .iter()
            .any(|r| r.contains("no round-trip time")),
        "{verdict}"
    );
}

/// Pointer latency (ms) from the page `from` to each of `to`: its pointer messages as the
/// others received them (Unix ms on both sides, the same machine's clock), matched by the x each
/// pointer names (0.1 + k / 10000). Asserts that nine in ten arrived.
fn pointer_latency(b: &mut Browser, from: &(String, String), to: &[(String, String)]) -> Vec<f64> {
    b.use_page(from);
    let me = value(b, "consoleState.status.session");
    let sent = value(b, "proctorState.sent");
    let own: std::collections::HashMap<i64, f64> = sent
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["x"].is_number())
        .map(|s| {
            (
                (s["x"].as_f64().unwrap() * 1e6).round() as i64,
                s["t"].as_f64().unwrap(),
            )
        })
        .collect();
    let mut latency = Vec::new();
    for p in to {
        b.use_page(p);
        let got = value(b, "proctorState.got");
        let from_first: Vec<(i64, f64)> = got
            .as_array()
            .unwrap()
            .iter()
            .filter(|g| g["author"] == me && g["x"].is_number())
            .map(|g| {
                (
                    (g["x"].as_f64().unwrap() * 1e6).round() as i64,
                    g["t"].as_f64().unwrap(),
                )
            })
            .collect();
        assert!(
            from_first.len() * 10 >= own.len() * 9,
            "{} of the drawer's {} pointer messages arrived",
            from_first.len(),
            own.len()
        );
        latency.extend(
            from_first
                .iter()
                .filter_map(|(x, g)| own.get(x).map(|s| g - s)),
        );
    }
    latency
}

/// Draw continuously on the page: a pointer at 20 Hz and a freehand stroke every 500 ms, both
/// planes (what a proctor does while explaining).
const DRAW: &str = "(() => { let k = 0; window.drawing = setInterval(() => { k++; \
    const x = 0.1 + (k % 8000) / 10000, y = 0.4 + 0.2 * Math.cos(k / 10); \
    proctorSend({kind:'pointer', plane: k % 2, frame: 1, at: [x, y]}); \
    if (k % 10 === 0) proctorSend({kind:'stroke', plane: k % 2, frame: 1, shape:'freehand', \
      points: Array.from({length: 60}, (_, j) => [0.2 + j / 200, 0.5 + 0.1 * Math.sin(j / 5)])}); \
  }, 50); return true; })()";

#[test]
fn proctors_chat_and_draw_on_every_console_and_nothing_they_send_moves_anything() {
    let (_serial, dir, pki, port) = setup("proctoring");
    let panel_port = free_tcp_port();
    let extra = format!("[fluoro]\npixels = 256\n[panel]\nlisten = \"127.0.0.1:{panel_port}\"\n");
    let site = Site::in_dir(&dir, port, &extra, 170.0);
    // The site's CPU while the operator drives alone, with three proctors connected, and with
    // them drawing: each phase the same length, the same operator script.
    let site_cpu = |phase: &mut dyn FnMut() -> [f64; 2]| {
        let before = tree_cpu_s(site.child.id());
        let rtt = phase();
        (rtt, tree_cpu_s(site.child.id()) - before)
    };
    let (_, cpu_alone) = site_cpu(&mut || operator_phase(&dir, &pki, port, 8.0, "alone"));
    let names = ["proctor1", "proctor2", "proctor3"];
    let mut remotes = Vec::new();
    let mut urls = Vec::new();
    for n in names {
        issue_as(&pki, certs::Role::Observer, n);
        let viewer = free_tcp_port();
        let r = console_remote(
            port,
            &pki,
            n,
            viewer,
            140.0,
            &dir.0.join(format!("{n}.json")),
            &[],
        );
        remotes.push((Reap(r.id()), r));
        urls.push(format!("http://127.0.0.1:{viewer}/"));
    }
    let mut b = Browser::open(&dir.0.join("chromium"), &urls[0]);
    let mut pages = vec![b.current_page()];
    pages.push(b.add_page(&urls[1]));
    pages.push(b.add_page(&urls[2]));
    for (i, p) in pages.iter().enumerate() {
        b.use_page(p);
        assert!(
            b.wait_for(
                "consoleState.open && consoleState.status && consoleState.status.site && consoleState.planes[0].drawn && consoleState.planes[1].drawn",
                Duration::from_secs(40)
            ),
            "{}'s page never showed the view: {}",
            names[i],
            b.eval("JSON.stringify(consoleState.status)")
        );
    }

    // Control path, quiet then with three proctors drawing continuously: same site, same pages.
    let (quiet, cpu_quiet) = site_cpu(&mut || operator_phase(&dir, &pki, port, 8.0, "quiet"));
    for p in &pages {
        b.use_page(p);
        b.eval(DRAW);
    }
    let (drawing, cpu_drawing) = site_cpu(&mut || operator_phase(&dir, &pki, port, 8.0, "drawing"));
    // Per proctor, in percent of one core over the phase (the phase's length as the operator's
    // run, its start-up included: about 8.5 s).
    let per = |more: f64, less: f64| (more - less) / 3.0 / 8.5 * 100.0;
    eprintln!(
        "proctoring: site CPU s per phase: alone {cpu_alone:.2}, three proctors connected {cpu_quiet:.2}, drawing {cpu_drawing:.2}; per added proctor ~{:.1} % of a core connected, ~{:.1} % more drawing",
        per(cpu_quiet, cpu_alone),
        per(cpu_drawing, cpu_quiet)
    );
    for p in &pages {
        b.use_page(p);
        b.eval("clearInterval(window.drawing), true");
    }
    // Annotation latency: proctor1's messages as the other two received them.
    let mut latency = pointer_latency(&mut b, &pages[0], &pages[1..]);
    let (a50, a99) = (
        percentile(&mut latency, 0.5),
        percentile(&mut latency, 0.99),
    );
    eprintln!(
        "proctoring: annotation drawer → other consoles p50 {a50:.1} ms p99 {a99:.1} ms ({} deliveries); control-path RTT p50/p99 quiet {:.1}/{:.1} ms, three proctors drawing {:.1}/{:.1} ms (p99 ratio {:.2})",
        latency.len(),
        quiet[0],
        quiet[1],
        drawing[0],
        drawing[1],
        drawing[1] / quiet[1]
    );
    // A guard, not the goal: on this 2-core machine three pages, four remotes and the site share
    // the cores, and the median ranged 44–145 ms over runs (docs/proctoring.md). Teleproctoring
    // products aim at 200–400 ms (issue #15).
    assert!(
        a50 < 250.0,
        "annotation latency p50 {a50:.1} ms on loopback"
    );

    // A stroke drawn with the mouse on proctor1's plane A: on the other consoles, with the
    // frame it was drawn on.
    b.use_page(&pages[0]);
    b.eval("document.querySelector('input[name=tool][value=freehand]').click(), true");
    let r = b.eval(
        "(() => { const r = document.getElementById('aA').getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()",
    );
    let (x, y, w, h) = (
        r[0].as_f64().unwrap(),
        r[1].as_f64().unwrap(),
        r[2].as_f64().unwrap(),
        r[3].as_f64().unwrap(),
    );
    let shown = b.eval("consoleState.planes[0].drawn.id").as_u64().unwrap();
    let mouse = |b: &mut Browser, kind: &str, fx: f64, fy: f64| {
        b.call(
            "Input.dispatchMouseEvent",
            json!({ "type": kind, "x": x + fx * w, "y": y + fy * h, "button": "left", "buttons": 1, "clickCount": 1 }),
        );
    };
    mouse(&mut b, "mousePressed", 0.2, 0.2);
    for i in 1..=20 {
        mouse(
            &mut b,
            "mouseMoved",
            0.2 + i as f64 * 0.02,
            0.2 + i as f64 * 0.01,
        );
    }
    mouse(&mut b, "mouseReleased", 0.6, 0.4);
    // The stroke is anchored to the frame shown when it began: one shown between the reads
    // before the press and after the release (on a loaded machine the events can take a few
    // frames' time to dispatch: an e2e run here with a build beside it saw frame 730 outside
    // shown + 2).
    let shown_after = b.eval("consoleState.planes[0].drawn.id").as_u64().unwrap();
    for p in &pages[1..] {
        b.use_page(p);
        assert!(
            b.wait_for(
                &format!("proctorState.ann.some(a => a.msg.kind === 'stroke' && a.msg.plane === 0 && a.msg.points.length > 5 && a.msg.frame >= {shown} && a.msg.frame <= {shown_after} && a.msg.points[0][0] > 0.15 && a.msg.points[0][0] < 0.25)"),
                Duration::from_secs(3)
            ),
            "the stroke did not reach this console: {}",
            b.eval("JSON.stringify(proctorState.ann.map(a => a.msg).filter(m => m.kind === 'stroke').slice(-1))")
        );
    }

    // Chat with markup in it: shown literally everywhere, nothing runs.
    b.use_page(&pages[1]);
    let payload =
        "<img src=x onerror=\"window.pwned=1\"><script>window.pwned=2</script> advance 2 mm";
    b.eval(&format!(
        "document.getElementById('chatin').value = {}; document.getElementById('chatsend').click(); true",
        json!(payload)
    ));
    for (i, p) in pages.iter().enumerate() {
        b.use_page(p);
        assert!(
            b.wait_for(
                &format!(
                    "document.getElementById('chatlog').textContent.includes({})",
                    json!(payload)
                ),
                Duration::from_secs(3)
            ),
            "{}: the chat line did not arrive as text: {}",
            names[i],
            b.eval("document.getElementById('chatlog').textContent")
        );
        assert_eq!(b.eval("typeof window.pwned"), json!("undefined"));
        assert_eq!(
            b.eval("document.querySelectorAll('#chatlog img, #chatlog script').length"),
            json!(0)
        );
        // Typing in the chat box is text, not controls (and an observer has none anyway).
        assert_eq!(b.eval("consoleState.status.sent.deadman"), json!(false));
    }
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        b.use_page(&pages[2]);
        b.screenshot(&Path::new(&out).join("proctoring.jpg"));
    }

    // A proctor may not clear everyone's drawings (the operator may); a flood is cut at the
    // site; a chat line afterwards still reaches everyone.
    b.use_page(&pages[2]);
    b.eval("proctorSend({kind:'clear', everyone:true})");
    b.eval("(() => { for (let i = 0; i < 300; i++) proctorSend({kind:'chat', text:'flood ' + i}); return true; })()");
    std::thread::sleep(Duration::from_millis(2500));
    b.use_page(&pages[1]);
    b.eval("proctorSend({kind:'chat', text:'after the flood'})");
    b.use_page(&pages[0]);
    assert!(
        b.wait_for(
            "document.getElementById('chatlog').textContent.includes('after the flood')",
            Duration::from_secs(3)
        ),
        "chat after the flood did not arrive"
    );
    assert!(
        b.eval("proctorState.ann.some(a => a.msg.kind === 'stroke')") == json!(true),
        "a proctor's clear-all cleared the drawings"
    );

    // The staff panel's log shows the chat.
    let (_, body) = http_get(panel_port, "/state");
    let panel: Value = serde_json::from_slice(&body).unwrap();
    assert!(
        panel["log"].as_array().unwrap().iter().any(|l| l["text"]
            .as_str()
            .unwrap_or("")
            .contains("chat from observer")),
        "{panel}"
    );
    assert_eq!(
        panel["participants"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| p["role"] == "observer")
            .count(),
        3,
        "{panel}"
    );

    drop(b);
    stop_all(remotes);
    let started = Instant::now();
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    assert!(started.elapsed() < Duration::from_secs(20));
    eprintln!(
        "proctoring: site loop period over the run µs {}; proctor messages {}",
        s["period_us"], s["proctor"]
    );
    let relayed = num(&s, &["proctor", "relayed"]);
    assert!(relayed > 300.0, "{}", s["proctor"]);
    assert!(
        num(&s, &["proctor", "refused", "not_allowed"]) >= 1.0,
        "{}",
        s["proctor"]
    );
    assert!(
        num(&s, &["proctor", "refused", "rate_limited"]) >= 100.0,
        "{}",
        s["proctor"]
    );
    // Nothing the proctors sent was a command: the only accepted commands are the operator's,
    // and no observer command reached the supervisor.
    assert_eq!(num(&s, &["rejected", "NoAuthority"]), 0.0, "{s}");
    assert_eq!(num(&s, &["sessions", "observer"]), 3.0, "{s}");

    // The recording: chat and annotations on their channels, declared from the start.
    let file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&file).unwrap();
    let scan = gateway_core::record::scan(&buf);
    let chat: Vec<_> = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/proctor/chat")
        .collect();
    assert!(
        chat.iter()
            .any(|m| String::from_utf8_lossy(&m.data).contains("after the flood")),
        "{} chat messages recorded",
        chat.len()
    );
    let annotations = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/site/fluoro/A/annotations")
        .count();
    assert!(
        annotations > 10,
        "{annotations} annotation messages on plane A"
    );
    let counts = topic_counts(&buf);
    assert!(counts.get("/site/proctor").copied().unwrap_or(0) as f64 >= relayed);
    // The replay re-derives every relay and refusal (rate limits included) from the recording.
    let (code, v) = record_tool(&["replay"], &file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0, "{v}");
}

#[test]
fn through_the_harness_at_continental_delay_a_drawing_reaches_the_other_proctor_within_a_round_trip(
) {
    // Each proctor's console through an impairment relay of its own with the catalog's
    // `continental` link (25 ms each way, 2 ms jitter), so a pointer crosses the delay twice:
    // drawer → site, site → the other console.
    let (_serial, dir, pki, port) = setup("proctoring-continental");
    let site = Site::in_dir(&dir, port, "[fluoro]\npixels = 256\n", 120.0);
    let scenario = netem_tests::scenario::Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/continental.toml"),
    )
    .unwrap();
    let plan = scenario.plan().unwrap();
    let site_addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let video_addr: std::net::SocketAddr = format!("127.0.0.1:{}", port + 1).parse().unwrap();
    let names = ["proctor1", "proctor2"];
    let mut remotes = Vec::new();
    let mut relays = Vec::new();
    let mut urls = Vec::new();
    for (i, n) in names.iter().enumerate() {
        issue_as(&pki, certs::Role::Observer, n);
        let relay = netem_tests::relay::Relay::start(
            site_addr,
            video_addr,
            plan.up.clone(),
            plan.down.clone(),
            scenario.seed + i as u64,
            Vec::new(),
        )
        .unwrap();
        let viewer = free_tcp_port();
        let video = relay.video_addr.to_string();
        let r = crate::console::console_remote(
            relay.addr.port(),
            &pki,
            n,
            viewer,
            100.0,
            &dir.0.join(format!("{n}.json")),
            &["--video-connect", &video],
        );
        remotes.push((Reap(r.id()), r));
        relays.push(relay);
        urls.push(format!("http://127.0.0.1:{viewer}/"));
    }
    let (a50, a99, arrived, verdict) = drawing_latency(&dir.0.join("chromium"), &urls, &names);
    stop_all(remotes);
    let relayed: Vec<_> = relays.into_iter().map(|r| r.finish()).collect();
    // An observer with its own video link: timed by the participants list's echo (the
    // control path's), not by QUIC's estimate on the link that carries the frames.
    assert_rtt_from(&verdict, "the participants list's echo");
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    eprintln!(
        "proctoring at continental delay (25 ms each way, twice): annotation drawer → other console p50 {a50:.1} ms p99 {a99:.1} ms ({} deliveries); relays forwarded up {:?} down {:?}",
        arrived,
        relayed.iter().map(|r| r.up_out).collect::<Vec<_>>(),
        relayed.iter().map(|r| r.down_out).collect::<Vec<_>>(),
    );
    // The path crosses the delay twice: no faster than 50 ms, or the relay was not in it.
    assert!(a50 >= 50.0, "p50 {a50:.1} ms: the relay's delay is missing");
    // Teleproctoring products aim at 200–400 ms (issue #15); a guard as on loopback.
    assert!(a50 < 250.0, "annotation latency p50 {a50:.1} ms");
    assert_eq!(num(&s, &["sessions", "observer"]), 2.0, "{s}");
}

#[test]
fn through_a_stock_router_proctors_see_the_signed_fluoroscopy_and_a_drawing_reaches_the_other() {
    // Two proctors' consoles dial one zenohd, not the site (issue #18): their chat, drawings,
    // state and fluoroscopy (`--video zenoh`, the site's signed frames) all come through it.
    let (_serial, dir, pki, port) = setup("proctoring-router");
    let site = Site::in_dir(&dir, port, "[fluoro]\npixels = 256\n", 120.0);
    let router = router_to_dev_site(&pki, &dir, port);
    let router_port: u16 = router.endpoint.rsplit(':').next().unwrap().parse().unwrap();
    let names = ["proctor1", "proctor2"];
    let mut remotes = Vec::new();
    let mut urls = Vec::new();
    for n in names {
        issue_as(&pki, certs::Role::Observer, n);
        let viewer = free_tcp_port();
        let r = crate::console::console_remote(
            router_port,
            &pki,
            n,
            viewer,
            100.0,
            &dir.0.join(format!("{n}.json")),
            &["--site-name", "localhost", "--video", "zenoh"],
        );
        remotes.push((Reap(r.id()), r));
        urls.push(format!("http://127.0.0.1:{viewer}/"));
    }
    let (a50, a99, arrived, verdict) = drawing_latency(&dir.0.join("chromium"), &urls, &names);
    stop_all(remotes);
    // Through the router it has neither the site's probes nor a video link: the participants
    // list's echo of its beats times its round trip.
    println!("a proctor's live verdict through one zenohd: {verdict}");
    assert_rtt_from(&verdict, "the participants list's echo");
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    drop(router);
    let reports: Vec<Value> = names
        .iter()
        .map(|n| read(&dir.0.join(format!("{n}.json"))))
        .collect();
    eprintln!(
        "proctoring through one zenohd: annotation drawer → other console p50 {a50:.1} ms p99 {a99:.1} ms ({} deliveries); frames through the router {:?}; painted {:?}; site fan-out {}",
        arrived,
        reports.iter().map(|r| r["video_routers"].clone()).collect::<Vec<_>>(),
        reports.iter().map(|r| r["fluoro"]["painted"].clone()).collect::<Vec<_>>(),
        s["fluoro"]["fanout"]
    );
    assert!(
        a50 < 250.0,
        "annotation latency p50 {a50:.1} ms through the router"
    );
    for r in &reports {
        // The pages painted the site's frames, which came through the router, signed.
        assert!(num(r, &["video_routers", "passed"]) > 100.0, "{r}");
        assert!(num(r, &["fluoro", "painted"]) > 50.0, "{r}");
        assert_eq!(
            r["video_routers"]["refused"]["signature"]
                .as_f64()
                .unwrap_or(0.0),
            0.0,
            "{r}"
        );
    }
    assert_eq!(num(&s, &["sessions", "observer"]), 2.0, "{s}");
    assert!(num(&s, &["fluoro", "fanout", "frames"]) > 100.0, "{s}");
}
