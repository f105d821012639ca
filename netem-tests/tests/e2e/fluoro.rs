//! Fluoroscopy over real processes: biplane frames at the viewer, x-ray pause.

use std::time::Duration;

use serde_json::Value;

use crate::common::*;

#[test]
fn biplane_fluoroscopy_reaches_the_viewer_with_its_age() {
    let (_serial, dir, pki, port) = setup("fluoro");
    let site = Site::in_dir(&dir, port, "", 7.0);
    let viewer = free_tcp_port();
    let viewer_arg = format!("127.0.0.1:{viewer}");
    let r = remote(
        port,
        &pki,
        "operator",
        &script(&dir.0, 1.0),
        5.0,
        &dir.0.join("remote.json"),
        &["--viewer", &viewer_arg],
    );
    std::thread::sleep(Duration::from_millis(3000));
    // The page, both planes at 1024², and the roadmap.
    let (head, page) = http_get(viewer, "/");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(String::from_utf8_lossy(&page).contains("plane B"));
    for plane in ["A", "B"] {
        let (head, body) = http_get(viewer, &format!("/frame/{plane}"));
        assert!(head.starts_with("HTTP/1.1 200"), "{plane}: {head}");
        assert_eq!(body.len(), 16 + 1024 * 1024, "{plane}");
        let age = f32::from_le_bytes(body[12..16].try_into().unwrap());
        assert!(
            age.is_finite() && age > 0.0 && age < 500.0,
            "{plane}: age {age} ms"
        );
        // Not a blank image: the frame has the dark wire and the bright background.
        let px = &body[16..];
        assert!(
            px.iter().any(|v| *v < 120) && px.iter().any(|v| *v > 180),
            "{plane}"
        );
        let (head, _) = http_get(viewer, &format!("/roadmap/{plane}"));
        assert!(head.starts_with("HTTP/1.1 200"), "{plane} roadmap: {head}");
    }
    wait_ok(r);
    let s = site.finish(&dir.0.join("site.json"));
    let rm = read(&dir.0.join("remote.json"));
    let f = &rm["fluoro"];
    println!("site relay: {}", s["fluoro"]);
    println!("remote viewer: {f}");
    // Frames flow on both planes for ~5 s, none dropped as bad. Not a throughput check (that is
    // the release benchmark's, `netem-tests latency`): in this test build on the 2-core VM the
    // relay is CPU-bound (capture → encoded p50 ~115 ms); measured on 2026-12-16 with the code
    // before issue #12 built the same way: 45 sent and 34 shown per plane in 5 s; the CI run of
    // that evening, 38 sent and 27 shown (the simulator itself rendered only 38 pulses of 75).
    // The floor is 2 frames/s per plane shown, which a stalled or one-plane link cannot reach.
    assert!(f["shown"][0].as_f64().unwrap() >= 10.0, "{f}");
    assert!(f["shown"][1].as_f64().unwrap() >= 10.0, "{f}");
    for reason in [
        "too_short",
        "bad_magic",
        "length",
        "decode",
        "wrong_size",
        "codec",
    ] {
        assert!(f["dropped"].get(reason).is_none(), "{reason}: {f}");
    }
    // Age when shown on loopback: capture → render → encode → send → decode. Measured, not a
    // latency target (the release benchmark's p50 is 87–106 ms): this test build on the loaded
    // 2-core VM gave 123–181 ms on 2026-12-16.
    let age_p50 = f["age_ms"][0].as_f64().unwrap();
    assert!(age_p50 > 1.0 && age_p50 < 400.0, "{f}");
    // Every command carried a shown frame, so the supervisor judged the view fresh and moved: a
    // stale view scales motion to 0. How far it moved depends on the frames' age (the view
    // scale falls from 1 as they age), so on this VM's load: over 10 mm in runs here, 7.9 mm in
    // the CI run of 2026-12-16 (age p50 179 ms). The floor is 2 mm; a view stale throughout
    // gives 0.
    assert!(num(&s, &["max_magnet_travel_m"]) > 0.002, "{s}");
    let sent = &s["fluoro"]["frames_sent"];
    assert!(
        sent[0].as_f64().unwrap() >= 15.0 && sent[1].as_f64().unwrap() >= 15.0,
        "{s}"
    );
}

#[test]
fn pausing_x_ray_makes_the_view_stale_and_stops_motion_until_it_resumes() {
    let (_serial, dir, pki, port) = setup("xray");
    // 512² frames: what this test checks is the pause → stale → stop → resume logic, and at
    // 1024² this test build on the loaded 2-core VM did not always keep the view under the
    // 300 ms stale age even before the pause (measured 2026-12-16, with the code before issue
    // #12 too); the full-size stream is the test above's.
    let mut site = Site::in_dir(&dir, port, "[fluoro]\npixels = 512\n", 7.5);
    let r = remote_in(&dir, &pki, port, "operator", 1.0, 6.0, "remote.json");
    // Teleop from ~1 s; x-ray paused at ~2.5 s for 1.5 s.
    std::thread::sleep(Duration::from_millis(2500));
    let stdin = site.child.stdin.as_mut().unwrap();
    use std::io::Write;
    writeln!(stdin, "x").unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    writeln!(stdin, "x").unwrap();
    let out = r.wait_with_output().unwrap();
    assert!(out.status.success());
    let s = site.finish(&dir.0.join("site.json"));
    assert!(num(&s, &["fluoro", "paused_pulses"]) >= 15.0, "{s}");
    // The ticks: the view not stale (scale > 0) in teleop before the pause, 0 (stale) during it
    // with no joint motion, not stale again after it. (Full scale 1 needs frames younger than
    // the ageing threshold, which this test build on the 2-core VM does not always deliver.)
    let buf = std::fs::read(recording_in(&dir.0.join("recordings"))).unwrap();
    let mut phases: Vec<(bool, f64, f64)> = Vec::new(); // (stale, view_scale, |qdot|)
    for m in gateway_core::record::scan(&buf).messages {
        if m.topic != "/site/tick" {
            continue;
        }
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        let status = find_key(&v, "status").unwrap();
        if status["state"] != "Teleop" {
            continue;
        }
        let view = status["view_scale"].as_f64().unwrap();
        let qdot = abs_sum(&status["qdot"]);
        assert!(qdot.is_finite(), "{}", status["qdot"]);
        phases.push((view == 0.0, view, qdot));
    }
    let first_stale = phases
        .iter()
        .position(|p| p.0)
        .expect("the view went stale");
    let last_stale = phases.iter().rposition(|p| p.0).unwrap();
    assert!(
        phases[..first_stale].iter().any(|p| p.1 > 0.0),
        "fresh before the pause"
    );
    assert!(
        phases[last_stale + 1..].iter().any(|p| p.1 > 0.0),
        "fresh again after the resume"
    );
    // Stale for about the 1.5 s pause, less the 300 ms stale age, plus however long the first
    // new frame takes after the resume (1295 ticks of 2 ms seen in this test build on the
    // loaded VM): at least 0.8 s, at most 5 s of the default loop's ticks.
    let hz =
        1e6 / gateway_core::supervisor::config::TimingConfig::default().control_period_us as f64;
    let stale_ticks = phases.iter().filter(|p| p.0).count();
    assert!(
        ((0.8 * hz) as usize..=(5.0 * hz) as usize).contains(&stale_ticks),
        "{stale_ticks} stale ticks at {hz} Hz"
    );
    // No joint motion commanded while stale, after each stale stretch's stop ramp (the view can
    // go stale more than once when frames arrive near the 300 ms limit; each time the arm
    // decelerates within its limits, a few ticks, then stands still).
    let mut run = 0usize;
    let mut moving_while_stale = 0usize;
    for p in &phases {
        run = if p.0 { run + 1 } else { 0 };
        if run > 100 && p.2 >= 1e-9 {
            moving_while_stale += 1;
        }
    }
    assert_eq!(moving_while_stale, 0, "moved while the view was stale");
}
