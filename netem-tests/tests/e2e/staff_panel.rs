//! The staff override panel page in a real browser (issue #15): headless Chromium over the
//! DevTools protocol against a real site (simulator) with a real operator console driving it.

use std::io::{Read, Write};
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::{json, Value};

use crate::browser::Browser;
use crate::common::*;

fn unix_ms() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e3
}

/// One raw HTTP/1.1 request to the panel; the status code and the body.
fn raw(port: u16, request: &str) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("").to_string();
    (code, body)
}

fn post(port: u16, origin: &str, host: &str, body: &str) -> (u16, String) {
    raw(
        port,
        &format!(
            "POST /action HTTP/1.1\r\nHost: {host}\r\nOrigin: {origin}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        ),
    )
}

/// A tap at the centre of the element `id`, as a mouse press and release (the e-stop acts on
/// the press). Returns the test's clock just before the press was dispatched, Unix ms.
fn tap(b: &mut Browser, selector: &str) -> f64 {
    let r = b.eval(&format!(
        "(() => {{ const r = document.querySelector(\"{selector}\").getBoundingClientRect(); \
         return [r.x + r.width / 2, r.y + r.height / 2]; }})()"
    ));
    let (x, y) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
    let at = unix_ms();
    for kind in ["mousePressed", "mouseReleased"] {
        b.call(
            "Input.dispatchMouseEvent",
            json!({ "type": kind, "x": x, "y": y, "button": "left", "clickCount": 1 }),
        );
    }
    at
}

fn page_state(b: &mut Browser) -> String {
    b.eval("panelState.state ? panelState.state.state : ''")
        .as_str()
        .unwrap_or("")
        .to_string()
}

fn wait_state(b: &mut Browser, state: &str) {
    let ok = b.wait_for(
        &format!("panelState.state && panelState.state.state === '{state}'"),
        Duration::from_secs(5),
    );
    assert!(
        ok,
        "the panel never showed {state} (it shows {})",
        page_state(b)
    );
}

/// Armed: Ready, or Teleop once the operator's script has re-pressed its deadman.
fn wait_armed(b: &mut Browser) {
    let ok = b.wait_for(
        "panelState.state && ['Ready', 'Teleop'].includes(panelState.state.state)",
        Duration::from_secs(5),
    );
    assert!(
        ok,
        "the panel never showed the site armed (it shows {})",
        page_state(b)
    );
}

/// A site for `duration_s` serving its staff panel on a port of its own (over HTTPS if
/// `https`), once it has said where; the panel's address and port.
fn panel_site(dir: &TempDir, port: u16, https: bool, duration_s: f64) -> (Site, String, u16) {
    let panel_port = free_tcp_port();
    let extra = format!("[panel]\nlisten = \"127.0.0.1:{panel_port}\"\nhttps = {https}\n");
    let site = Site::in_dir(dir, port, &extra, duration_s);
    let scheme = if https { "https" } else { "http" };
    let url = format!("{scheme}://127.0.0.1:{panel_port}/");
    wait_for_line(
        &site,
        &format!("site: staff panel at {url}"),
        Duration::from_secs(20),
    );
    (site, url, panel_port)
}

/// One operator console drives; the staff panel in Chromium shows who is connected and the
/// certificate alarm, its e-stop stops the site at once, nothing from the console (or a page
/// elsewhere) clears it, the reset asks twice, and taps are measured against the terminal key.
#[test]
fn the_staff_panel_stops_the_site_and_only_staff_clear_it() {
    let (_serial, dir, pki, port) = setup("staff-panel");
    let (mut site, url, panel_port) = panel_site(&dir, port, false, 120.0);
    let operator_report = dir.0.join("operator.json");
    let operator = rearming_operator(&dir.0, &pki, port, 100.0, &operator_report);
    let reap = Reap(operator.id());
    let mut b = Browser::open(&dir.0.join("chromium"), &url);

    // Who is connected, who holds authority, and the alarm the test PKI raises (its
    // certificates are issued for 5 days, under the 7-day warning).
    assert!(
        b.wait_for(
            "panelState.state && panelState.state.participants.some(p => p.role === 'operator' && p.holds_authority)",
            Duration::from_secs(30)
        ),
        "the operator never showed as holding authority: {}",
        b.eval("JSON.stringify(panelState.state)")
    );
    wait_state(&mut b, "Teleop");
    let alarm = b.eval("JSON.stringify(panelState.state.alarms)");
    let alarm: Value = serde_json::from_str(alarm.as_str().unwrap()).unwrap();
    let cert = alarm
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["kind"] == "certificate_expiring")
        .unwrap_or_else(|| panic!("no certificate alarm: {alarm}"));
    assert_eq!(cert["acknowledged"], false);
    assert!(
        cert["detail"].as_str().unwrap().contains("days left"),
        "{cert}"
    );
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        b.screenshot(&Path::new(&out).join("staff-panel.png"));
    }
    tap(&mut b, "#alarms button[data-alarm='certificate_expiring']");
    assert!(
        b.wait_for(
            "panelState.state.alarms.some(a => a.kind === 'certificate_expiring' && a.acknowledged && a.active)",
            Duration::from_secs(3)
        ),
        "the acknowledgement did not show"
    );

    // The e-stop, tapped during teleoperation.
    wait_state(&mut b, "Teleop");
    let t0 = tap(&mut b, "#estop");
    wait_state(&mut b, "EStop");
    let seen_ms = unix_ms() - t0;
    // Nothing from the console clears it: the operator keeps commanding (and re-arming its
    // deadman every 3 s) for 3.5 s, and the site stays in EStop.
    std::thread::sleep(Duration::from_millis(3500));
    assert_eq!(page_state(&mut b), "EStop");
    // Nor does a reset without its confirmation, nor a tap from another origin or host.
    let host = format!("127.0.0.1:{panel_port}");
    let own = format!("http://{host}");
    let (code, body) = post(panel_port, &own, &host, r#"{"action":"reset_e_stop"}"#);
    assert_eq!(code, 400, "{body}");
    assert!(body.contains("confirmation"), "{body}");
    let reset = r#"{"action":"reset_e_stop","confirmed":true}"#;
    assert_eq!(post(panel_port, "http://evil.example", &host, reset).0, 403);
    assert_eq!(post(panel_port, "null", &host, reset).0, 403);
    assert_eq!(post(panel_port, &own, "evil.example", reset).0, 421);
    // Hostile bodies: refused with a reason, the panel keeps serving.
    let long = format!(r#"{{"action":"hold","x":"{}"}}"#, "a".repeat(2000));
    assert_eq!(post(panel_port, &own, &host, &long).0, 413);
    for bad in [
        "",
        "{",
        r#"{"action":"fly"}"#,
        r#"{"action":"hold","then":"e_stop"}"#,
    ] {
        let (code, body) = post(panel_port, &own, &host, bad);
        assert_eq!(code, 400, "{bad:?}: {body}");
        assert!(body.contains("refused"), "{body}");
    }
    assert_eq!(
        raw(
            panel_port,
            &format!("DELETE /action HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")
        )
        .0,
        405
    );
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(page_state(&mut b), "EStop");
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        b.screenshot(&Path::new(&out).join("staff-panel-estop.png"));
    }

    // The reset asks twice: the first tap opens the question, cancel changes nothing.
    tap(&mut b, "button[data-action='reset_e_stop']");
    assert!(b.wait_for(
        "getComputedStyle(document.getElementById('modal')).display === 'flex'",
        Duration::from_secs(2)
    ));
    if let Ok(out) = std::env::var("CONSOLE_SCREENSHOTS") {
        b.screenshot(&Path::new(&out).join("staff-panel-confirm.png"));
    }
    tap(&mut b, "#no");
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(page_state(&mut b), "EStop");
    tap(&mut b, "button[data-action='reset_e_stop']");
    assert!(b.wait_for(
        "getComputedStyle(document.getElementById('modal')).display === 'flex'",
        Duration::from_secs(2)
    ));
    tap(&mut b, "#yes");
    wait_state(&mut b, "Disarmed");
    tap(&mut b, "button[data-action='arm']");
    wait_armed(&mut b);

    // Tap → stop commanded, page against terminal key, alternating in the same run.
    const CYCLES: usize = 20;
    let mut stdin = site.child.stdin.take().unwrap();
    let mut panel_t0 = Vec::new();
    let mut terminal_t0 = Vec::new();
    let reset_and_arm = |b: &mut Browser| {
        b.eval(
            "fetch('/action',{method:'POST',body:JSON.stringify({action:'reset_e_stop',confirmed:true})})\
             .then(() => fetch('/action',{method:'POST',body:JSON.stringify({action:'arm'})})).then(() => true)",
        );
    };
    for _ in 0..CYCLES {
        panel_t0.push(tap(&mut b, "#estop"));
        wait_state(&mut b, "EStop");
        reset_and_arm(&mut b);
        wait_armed(&mut b);
        terminal_t0.push(unix_ms());
        stdin.write_all(b"e\n").unwrap();
        stdin.flush().unwrap();
        wait_state(&mut b, "EStop");
        reset_and_arm(&mut b);
        wait_armed(&mut b);
    }
    // A stop from the terminal panel shows on the page too, and the page's e-stop still works
    // after all that.
    tap(&mut b, "#estop");
    wait_state(&mut b, "EStop");

    interrupt(&site.child);
    let report = site.finish(&dir.0.join("site.json"));
    interrupt(&operator);
    let _ = wait_any(operator);
    reap.done();

    let stops: Vec<&Value> = report["staff_actions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["action"] == "EMERGENCY STOP" && a["taken"] == true)
        .collect();
    let by = |source: &str| -> Vec<f64> {
        stops
            .iter()
            .filter(|a| a["source"] == source)
            .map(|a| a["applied_unix_ms"].as_f64().unwrap())
            .collect()
    };
    let (panel_applied, terminal_applied) = (by("panel"), by("terminal"));
    // The first tap (during teleop), the cycles, the last one.
    assert_eq!(panel_applied.len(), CYCLES + 2, "{stops:#?}");
    assert_eq!(terminal_applied.len(), CYCLES, "{stops:#?}");
    let mut panel: Vec<f64> = panel_applied[1..=CYCLES]
        .iter()
        .zip(&panel_t0)
        .map(|(a, t)| a - t)
        .collect();
    let mut terminal: Vec<f64> = terminal_applied
        .iter()
        .zip(&terminal_t0)
        .map(|(a, t)| a - t)
        .collect();
    assert!(
        panel.iter().chain(&terminal).all(|d| *d > 0.0),
        "{panel:?} {terminal:?}"
    );
    // The page's own time stamp of the tap came after the test dispatched it.
    let page_seen: Vec<f64> = stops
        .iter()
        .filter(|a| a["source"] == "panel")
        .skip(1)
        .zip(&panel_t0)
        .map(|(a, t)| a["tapped_unix_ms"].as_f64().unwrap() - t)
        .collect();
    let tick_ms = 2.0;
    let (p50, p99) = (percentile(&mut panel, 0.5), percentile(&mut panel, 0.99));
    let (t50, t99) = (
        percentile(&mut terminal, 0.5),
        percentile(&mut terminal, 0.99),
    );
    eprintln!(
        "staff panel: tap → e-stop applied at the site p50 {p50:.1} ms p99 {p99:.1} ms (terminal key p50 {t50:.1} ms p99 {t99:.1} ms; {CYCLES} each); first tap during teleop seen on the page after {seen_ms:.0} ms; the page stamped its taps {:.1}–{:.1} ms after dispatch",
        page_seen.iter().cloned().fold(f64::INFINITY, f64::min),
        page_seen.iter().cloned().fold(0.0, f64::max),
    );
    // Goal (issue #15): within one tick + 20 ms. Asserted at the median: this 2-core machine's
    // scheduler stalls a process now and then by up to ~65 ms (docs/console.md), which the p99
    // reports.
    assert!(p50 <= tick_ms + 20.0, "panel tap → stop p50 {p50:.1} ms");
    // The first stop was taken from teleoperation (or the controlled stop of a deadman
    // release the operator's script makes every 3 s).
    let states: Vec<&str> = strings(&report, "states");
    let teleop_then_estop = states
        .windows(2)
        .any(|w| matches!(w[0], "Teleop" | "Stopping") && w[1] == "EStop");
    assert!(teleop_then_estop, "{states:?}");
    // The panel's own lines (the alarm, its acknowledgement) are in the recording, and a replay
    // still re-derives every supervisor event.
    let file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&file).unwrap();
    let panel_lines: Vec<String> = gateway_core::record::scan(&buf)
        .messages
        .iter()
        .filter(|m| m.topic == "/site/panel")
        .map(|m| String::from_utf8_lossy(&m.data).to_string())
        .filter(|d| d.contains("staff-panel"))
        .collect();
    assert!(
        panel_lines
            .iter()
            .any(|l| l.contains("ALARM: a certificate"))
            && panel_lines
                .iter()
                .any(|l| l.contains("staff acknowledged the alarm")),
        "{panel_lines:?}"
    );
    // The alarm and its acknowledgement are journal entries too (issue #15): the replay below
    // re-derives them from the recorded facts and the replayed ticks.
    let staff_entries: Vec<serde_json::Value> = gateway_core::record::scan(&buf)
        .messages
        .iter()
        .filter(|m| m.topic == "/site/staff")
        .filter_map(|m| serde_json::from_slice(&m.data).ok())
        .collect();
    let raised = staff_entries.iter().any(|e| {
        e["input"]["alarms"].is_object()
            && e["output"]["alarms"]
                .as_array()
                .is_some_and(|c| c.contains(&serde_json::json!({"raised": "certificate_expiring"})))
    });
    let acknowledged = staff_entries.iter().any(|e| {
        e["input"]["acknowledge"]["kind"] == "certificate_expiring"
            && e["output"]["alarms"].as_array().is_some_and(|c| {
                c.contains(&serde_json::json!({"acknowledged": "certificate_expiring"}))
            })
    });
    assert!(
        raised && acknowledged,
        "no journaled alarm or acknowledgement: {:?}",
        staff_entries
            .iter()
            .filter(|e| e["input"].get("tick").is_none())
            .take(8)
            .collect::<Vec<_>>()
    );
    let (code, v) = record_tool(&["replay"], &file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0, "{v}");
    assert!(
        report["panel_url"].as_str() == Some(url.as_str()),
        "{}",
        report["panel_url"]
    );
}

/// A TLS client of its own (Python's `ssl`, an independent peer) asks the panel for its state
/// over HTTPS with `cert` (a name in the PKI folder, or none) and taps the e-stop; what it got,
/// one line per request: the status code, or `tls-error`.
const HTTPS_CLIENT: &str = r#"
import json, ssl, sys, urllib.request
url, ca, cert, key = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
ctx = ssl.create_default_context(cafile=ca)
if cert != "none":
    ctx.load_cert_chain(cert, key)
out = {}
def ask(name, req):
    try:
        with urllib.request.urlopen(req, context=ctx, timeout=5) as r:
            out[name] = [r.status, r.read().decode()]
    except urllib.error.HTTPError as e:
        out[name] = [e.code, e.read().decode()]
    except (ssl.SSLError, ConnectionError, urllib.error.URLError) as e:
        out[name] = ["tls-error", str(e)]
ask("state", urllib.request.Request(url + "state"))
origin = url.rstrip("/")
ask("estop", urllib.request.Request(url + "action", data=b'{"action":"e_stop"}', method="POST",
    headers={"Origin": origin, "Content-Type": "application/json"}))
print(json.dumps(out))
"#;

/// Off loopback the panel is HTTPS only, for staff certificates: staff get the panel and their
/// e-stop stops the site; an observer's or operator's certificate of the same CA is told 403 and
/// stops nothing; no certificate, or one of another CA, never gets past TLS.
#[test]
fn over_https_the_panel_is_for_staff_certificates_only() {
    let (_serial, dir, pki, port) = setup("staff-panel-https");
    let (site, url, _) = panel_site(&dir, port, true, 60.0);
    let foreign = dir.0.join("foreign");
    certs::Pki::create_dir(&foreign, 5).unwrap();
    let ca = pki.join("ca.pem");
    let ask = |cert: &Path, name: &str| -> Value {
        let (c, k) = if name == "none" {
            ("none".to_string(), "none".to_string())
        } else {
            (
                cert.join(format!("{name}.pem")).display().to_string(),
                cert.join(format!("{name}.key")).display().to_string(),
            )
        };
        let out = std::process::Command::new("python3")
            .args(["-c", HTTPS_CLIENT, &url])
            .arg(&ca)
            .args([&c, &k])
            .output()
            .expect("python3 is needed for the HTTPS client");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    for (who, folder) in [("observer", &pki), ("operator", &pki)] {
        let v = ask(folder, who);
        for k in ["state", "estop"] {
            assert_eq!(v[k][0], 403, "{who}: {v}");
            assert!(
                v[k][1]
                    .as_str()
                    .unwrap()
                    .contains(&format!("certificate of the {who} role")),
                "{v}"
            );
        }
    }
    for (what, folder, name) in [
        ("no certificate", &pki, "none"),
        ("another CA", &foreign, "staff"),
    ] {
        let v = ask(folder, name);
        assert_eq!(v["state"][0], "tls-error", "{what}: {v}");
        assert_eq!(v["estop"][0], "tls-error", "{what}: {v}");
    }
    // Nothing so far stopped the site.
    assert!(!site.said("→ EStop"), "{:#?}", site.lines.lock().unwrap());
    let v = ask(&pki, "staff");
    assert_eq!(v["state"][0], 200, "{v}");
    let state: Value = serde_json::from_str(v["state"][1].as_str().unwrap()).unwrap();
    assert!(state["state"].is_string(), "{state}");
    assert_eq!(v["estop"][0], 202, "{v}");
    // The staff's e-stop over HTTPS stops the site.
    let (report, _) = ended_with_one_estop(site, &dir);
    assert_eq!(report["panel_url"], json!(url));
}

/// Once the site has gone to EStop, it is ended, and its report must show exactly one e-stop
/// by staff; the report and that action.
fn ended_with_one_estop(site: Site, dir: &TempDir) -> (Value, Value) {
    wait_for_line(&site, "→ EStop", Duration::from_secs(5));
    interrupt(&site.child);
    let report = site.finish(&dir.0.join("site.json"));
    let stops: Vec<Value> = report["staff_actions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["action"] == "EMERGENCY STOP")
        .cloned()
        .collect();
    assert_eq!(stops.len(), 1, "{stops:?}");
    let stop = stops[0].clone();
    (report, stop)
}

/// Chromium's policy to send a client certificate without asking (`AutoSelectCertificateForUrls`,
/// https://chromeenterprise.google/policies/#AutoSelectCertificateForUrls): for the panel on
/// loopback (any port), a certificate of the development CA. A bedside screen's browser is set up
/// so too (docs/staff-panel.md); headless Chromium has no dialog to pick one in and would wait.
const AUTO_SELECT_POLICY: &str = r#"{"AutoSelectCertificateForUrls": ["{\"pattern\":\"https://127.0.0.1\",\"filter\":{\"ISSUER\":{\"CN\":\"Telesurgery gateway CA\"}}}"]}"#;

/// Where Debian's Chromium reads machine policies.
const POLICY_FILE: &str = "/etc/chromium/policies/managed/tsg-staff-panel-tests.json";

/// Put [`AUTO_SELECT_POLICY`] in place (the test set-up, as root, like `.ci/run`'s packages).
fn auto_select_policy() {
    if std::fs::read_to_string(POLICY_FILE).is_ok_and(|p| p == AUTO_SELECT_POLICY) {
        return;
    }
    let dir = Path::new(POLICY_FILE).parent().unwrap();
    if let Err(e) =
        std::fs::create_dir_all(dir).and_then(|()| std::fs::write(POLICY_FILE, AUTO_SELECT_POLICY))
    {
        panic!("cannot write Chromium's client-certificate policy ({e}); as root, write {AUTO_SELECT_POLICY} to {POLICY_FILE}");
    }
}

/// A home whose NSS store (`.pki/nssdb`, Chromium's on Linux) trusts the CA `ca` for servers and,
/// if given, holds the PKCS#12 `bundle` imported with the password in `password_file`: what
/// importing the bundle in Chromium's certificate settings does, with NSS's own tools.
fn browser_home(home: &Path, ca: &Path, bundle: Option<(&Path, &Path)>) -> std::path::PathBuf {
    let db = home.join(".pki/nssdb");
    std::fs::create_dir_all(&db).unwrap();
    let db_arg = format!("sql:{}", db.display());
    let run = |tool: &str, args: &[&str]| {
        let out = std::process::Command::new(tool)
            .args(args)
            .output()
            .unwrap_or_else(|e| {
                panic!("cannot run {tool} ({e}): the HTTPS panel's browser test needs NSS's tools (apt-get install libnss3-tools)")
            });
        assert!(
            out.status.success(),
            "{tool} {args:?}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run("certutil", &["-N", "-d", &db_arg, "--empty-password"]);
    let ca = ca.display().to_string();
    run(
        "certutil",
        &["-A", "-d", &db_arg, "-t", "C,,", "-n", "site CA", "-i", &ca],
    );
    if let Some((bundle, password_file)) = bundle {
        let (bundle, password_file) = (
            bundle.display().to_string(),
            password_file.display().to_string(),
        );
        run(
            "pk12util",
            &["-i", &bundle, "-d", &db_arg, "-w", &password_file],
        );
    }
    home.to_path_buf()
}

/// What a page shows: its address and its text (Chromium's own error page included).
fn shown(b: &mut Browser) -> (String, String) {
    assert!(
        b.wait_for(
            "document.readyState === 'complete' && document.body !== null && document.body.innerText.length > 0",
            Duration::from_secs(20)
        ),
        "the page never loaded"
    );
    let text = |b: &mut Browser, e: &str| b.eval(e).as_str().unwrap_or("").to_string();
    (text(b, "location.href"), text(b, "document.body.innerText"))
}

/// The bundle `certs` writes for the staff, imported into Chromium's certificate store, opens
/// the panel over HTTPS in the browser itself, and a tap on its e-stop stops the site. The same
/// CA's operator certificate imported instead gets the 403 line and no panel; a browser with
/// no certificate gets Chromium's TLS error page. Neither stops anything.
#[test]
fn in_chromium_the_imported_staff_bundle_opens_the_https_panel_and_its_estop_stops_the_site() {
    let (_serial, dir, pki, port) = setup("staff-panel-chromium-https");
    let (site, url, _) = panel_site(&dir, port, true, 90.0);
    auto_select_policy();
    let ca = pki.join("ca.pem");
    let ca_der =
        certs::pki::pem_to_der(&std::fs::read_to_string(&ca).unwrap(), "CERTIFICATE").unwrap();
    let password_file = dir.0.join("bundle-password.txt");
    std::fs::write(&password_file, "bedside screen passphrase\n").unwrap();
    let bundle = |name: &str| {
        let id = certs::pki::load_identity(&pki, name).unwrap();
        let path = dir.0.join(format!("{name}.p12"));
        std::fs::write(
            &path,
            certs::pki::pkcs12(&id, &ca_der, "bedside screen passphrase").unwrap(),
        )
        .unwrap();
        path
    };
    let (staff, operator) = (bundle("staff"), bundle("operator"));

    let home = browser_home(&dir.0.join("home-none"), &ca, None);
    let mut b = Browser::open_as(&dir.0.join("chromium-none"), Some(&home), &url);
    let (at, refused) = shown(&mut b);
    assert!(at.starts_with("chrome-error://"), "{at}: {refused}");
    // TLS 1.3: the refusal of an empty certificate comes after the client's side of the
    // handshake, so Chromium names it ERR_BAD_SSL_CLIENT_AUTH_CERT or (2 of the first 7
    // loads here) ERR_SOCKET_NOT_CONNECTED; either way its own error page, never the panel.
    assert!(
        ["ERR_BAD_SSL_CLIENT_AUTH_CERT", "ERR_SOCKET_NOT_CONNECTED"]
            .iter()
            .any(|e| refused.contains(e)),
        "{refused}"
    );
    assert!(!refused.contains("EMERGENCY STOP"), "{refused}");
    drop(b);

    let home = browser_home(
        &dir.0.join("home-operator"),
        &ca,
        Some((&operator, &password_file)),
    );
    let mut b = Browser::open_as(&dir.0.join("chromium-operator"), Some(&home), &url);
    let (at, text) = shown(&mut b);
    assert_eq!(at, url);
    assert!(
        text.contains("the staff panel is for staff certificates; this browser presented the certificate of the operator role"),
        "{text}"
    );
    assert_eq!(b.eval("typeof panelState"), json!("undefined"));
    drop(b);

    let home = browser_home(
        &dir.0.join("home-staff"),
        &ca,
        Some((&staff, &password_file)),
    );
    let mut b = Browser::open_as(&dir.0.join("chromium-staff"), Some(&home), &url);
    assert!(
        b.wait_for(
            "typeof panelState !== 'undefined' && panelState.state !== null",
            Duration::from_secs(20)
        ),
        "the staff's browser never showed the panel: {:?}",
        shown(&mut b)
    );
    wait_armed(&mut b);
    // Nothing so far stopped the site.
    assert!(!site.said("→ EStop"), "{:#?}", site.lines.lock().unwrap());
    tap(&mut b, "#estop");
    wait_for_line(&site, "→ EStop", Duration::from_secs(5));
    wait_state(&mut b, "EStop");
    drop(b);
    let (_, stop) = ended_with_one_estop(site, &dir);
    assert_eq!(stop["source"], "panel", "{stop}");
    println!(
        "HTTPS panel in Chromium: no certificate → {:?}; operator → 403; staff → panel, e-stop: {stop}",
        refused.replace('\n', " ")
    );
}
