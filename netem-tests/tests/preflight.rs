//! `gateway-remote preflight` through the harness (issue #17): real site and pre-flight
//! processes over QUIC + mTLS through the impairment relay, one scenario's link at a time.
//! GO on `lan`, DEGRADED or worse on `lossy-wifi` (late messages, the video), NO-GO on
//! `satellite` (the latency hold) and when the site is down, each with its exit code and its
//! reasons.

use std::path::{Path, PathBuf};
use std::time::Instant;

use netem_tests::preflight::{self, PreflightRun};
use netem_tests::scenario::Scenario;

fn exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_netem-tests"))
}

/// One pre-flight run at a time: each runs a site with biplane fluoroscopy, and two side by side
/// on this 2-core machine slowed the frames under the 12 a second GO needs (CI, 2026-12-23:
/// 11.8 frames/s on `lan`).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn through(name: &str) -> PreflightRun {
    through_with(name, "")
}

/// [`through`], the site's file with `site_config` added.
fn through_with(name: &str, site_config: &str) -> PreflightRun {
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"));
    let mut s = Scenario::load(&file).unwrap();
    s.site_config.push_str(site_config);
    let tag = if site_config.is_empty() {
        ""
    } else {
        "-policy"
    };
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("preflight-{name}{tag}"));
    let r = preflight::run(&s, &exe(), &dir, 5.0).unwrap();
    eprintln!("{name}: exit {:?}\n{:#}\n{}", r.code, r.output, r.stderr);
    r
}

fn reasons(r: &PreflightRun) -> Vec<String> {
    r.output["verdict"]["reasons"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn preflight_says_go_degraded_and_no_go_where_it_should() {
    let _serial = serial();
    // A clean LAN: GO at full speed, both planes at the C-arm's rate, a sub-10 ms RTT.
    let lan = through("lan");
    assert_eq!(
        (lan.code, lan.verdict()),
        (Some(0), "GO"),
        "{:?}",
        reasons(&lan)
    );
    let m = &lan.output["measured"];
    assert_eq!(lan.output["verdict"]["expected_speed_scale"], 1.0);
    for plane in 0..2 {
        let fps = m["frames_per_s"][plane].as_f64().unwrap();
        assert!(fps >= 12.0, "plane {plane}: {fps} frames/s");
    }
    assert!(m["rtt_ms"][0].as_f64().unwrap() < 10.0, "{m}");
    // Judged by what the site said its policy is (its scene), not a guess of the console's.
    assert_eq!(
        lan.output["judged_by"]["from"], "the site's published policy",
        "{}",
        lan.output
    );
    assert!(m["handshake_ms"].as_f64().unwrap() > 0.0, "{m}");
    assert!(m["video_mbit_s"].as_f64().unwrap() > 1.0, "{m}");
    assert!(
        m["up_loss"].is_number(),
        "the site's participants list named this console: {m}"
    );

    // Poor Wi-Fi (5 % loss and bursts, Pareto jitter): never GO, and the reasons say why. The
    // issue asks for DEGRADED. Until 2026-12-24 it was NO-GO for the video: a console that is not
    // driving got full-size frames (~190 kB, 0.8 frames/s, 860 ms old). Since the first console
    // starts at half the side, it gets 12-15 frames/s, and the late messages are what the loss
    // shows as: QUIC resends what was lost, so nothing goes missing, but states come later than
    // the fastest. In seventeen runs (2026-12-25) the p99 was 61-299 ms, over the 50 ms of
    // ITU-T Y.1541, and once 48.5 ms, under it; 11-15 % of the states came more than 20 ms late
    // in the four runs that counted them (over 25 ms: 9.0-12.4 % in five more), none on the LAN,
    // so over 2 % more than 25 ms late is DEGRADED as well. The
    // 100 ms TTL alone, the only bound before, let two CI runs through without the reason and
    // one run here GO. Whatever the video gets, a reason names it whenever it is under the
    // rate or past the stale-view limit.
    let wifi = through("lossy-wifi");
    assert!(
        matches!(
            (wifi.code, wifi.verdict()),
            (Some(4), "DEGRADED") | (Some(5), "NO-GO")
        ),
        "{:?} {}",
        wifi.code,
        wifi.verdict()
    );
    let why = reasons(&wifi);
    assert!(
        why.iter().any(|r| r.contains("later than the fastest")),
        "{why:?}"
    );
    let mw = &wifi.output["measured"];
    // Its RTT is the control path's, timed by the beats' echo (6.4-7.1 ms at p50 in three
    // runs): QUIC's estimate on the video link, which the judge took until 2026-12-25, was
    // ~185 ms at p50 in about three runs of seventeen, its frames' own queue in it.
    let rtt_p50 = mw["rtt_ms"][0].as_f64().unwrap();
    assert!(rtt_p50 < 50.0, "lossy-wifi RTT p50 {rtt_p50} ms: {mw}");
    assert!(mw["video_rtt_ms"][0].as_f64().is_some(), "{mw}");
    let slowest = (0..2)
        .map(|p| mw["frames_per_s"][p].as_f64().unwrap_or(0.0))
        .fold(f64::INFINITY, f64::min);
    let p99 = mw["frame_age_ms"][1].as_f64().unwrap_or(f64::INFINITY);
    if slowest < gateway_core::preflight::MIN_FRAMES_PER_S || p99 > 300.0 {
        assert!(why.iter().any(|r| r.contains("frames")), "{why:?} {mw}");
    }
    // Its late messages measured as such: states at p99 far later than the fastest (48-299 ms
    // measured, against 1.0-2.6 ms on the LAN), and a share of them late, where the LAN has none
    // but a stall of the machine's.
    let late = |r: &PreflightRun| {
        r.output["measured"]["down_delay_spread_ms"][1]
            .as_f64()
            .unwrap()
    };
    assert!(
        late(&wifi) > 5.0 * late(&lan).max(1.0),
        "{} vs {}",
        late(&wifi),
        late(&lan)
    );
    let share = |r: &PreflightRun| r.output["measured"]["down_late_share"].as_f64().unwrap();
    assert!(
        share(&wifi) > gateway_core::gate::heard::LOSSY_ABOVE && share(&lan) < 0.01,
        "late share {} on lossy-wifi, {} on the LAN",
        share(&wifi),
        share(&lan)
    );

    // A geostationary hop: the session stands (the handshake got through at ~560 ms RTT), and
    // the site's latency hold makes it NO-GO.
    let sat = through("satellite");
    assert_eq!(
        (sat.code, sat.verdict()),
        (Some(5), "NO-GO"),
        "{:?}",
        reasons(&sat)
    );
    assert!(
        reasons(&sat).iter().any(|r| r.contains("latency hold")),
        "{:?}",
        reasons(&sat)
    );
    let rtt = sat.output["measured"]["rtt_ms"][0].as_f64().unwrap();
    assert!((500.0..700.0).contains(&rtt), "satellite RTT {rtt} ms");
    assert!(sat.output["measured"]["handshake_ms"].as_f64().unwrap() > 500.0);

    // No site: NO-GO at once, saying why, with no measurement.
    let t = Instant::now();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("preflight-down");
    let down = preflight::site_down(&exe(), &dir).unwrap();
    assert_eq!((down.code, down.verdict()), (Some(5), "NO-GO"), "{down:?}");
    assert!(
        reasons(&down)
            .iter()
            .any(|r| r.contains("could not connect")),
        "{:?}",
        reasons(&down)
    );
    assert!(down.output["measured"].is_null());
    assert!(t.elapsed().as_secs() < 15, "{:?}", t.elapsed());
}

/// A site that runs a stricter stale-view policy than the defaults publishes it, and the
/// pre-flight judges by it without being given the site's file: on the same clean LAN that is GO
/// by the defaults, frames older than this site's 2 ms limit make it NO-GO, and the verdict says
/// which policy it used.
///
/// The limit sits far below any frame age the simulator can give: a 1024² pulse is rendered and
/// JPEG-encoded before it is sent (34 ms a pulse in the test profile, 10.5 ms for one plane's
/// JPEG encode in release: docs/fluoroscopy.md). It was 20 ms until the cheaper render and
/// encode (032daaa) brought the lan's frames to 18 ms at p50 and 22 ms at p99, where the verdict
/// is DEGRADED, not NO-GO (a CI run, 2026-12-24).
#[test]
fn the_preflight_judges_by_the_policy_the_site_publishes() {
    let _serial = serial();
    let strict = through_with(
        "lan",
        "[supervisor.view]\nfull_speed_age_ms = 1.0\nstale_age_ms = 2.0\n",
    );
    assert_eq!(
        (strict.code, strict.verdict()),
        (Some(5), "NO-GO"),
        "{:?}",
        reasons(&strict)
    );
    assert!(
        reasons(&strict)
            .iter()
            .any(|r| r.contains("past the site's 2 ms stale-view limit")),
        "{:?}",
        reasons(&strict)
    );
    let by = &strict.output["judged_by"];
    assert_eq!(by["from"], "the site's published policy", "{by}");
    assert_eq!(by["policy"]["view"]["stale_age_ms"], 2.0, "{by}");
    assert_eq!(by["policy"]["latency"]["hold_rtt_ms"], 400.0, "{by}");
}
