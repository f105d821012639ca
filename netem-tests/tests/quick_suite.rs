//! The quick scenario suite with the userspace backend (what CI runs): real gateway processes,
//! real QUIC + mTLS through the impairment relay, judged from the site's recording.

use std::process::Command;

#[test]
fn the_quick_suite_passes_and_reports_its_fields() {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("netem-quick");
    let _ = std::fs::remove_dir_all(&out);
    let status = Command::new(env!("CARGO_BIN_EXE_netem-tests"))
        .args(["suite", "--quick", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(status.success(), "{summary:#}");
    let runs = summary.as_array().unwrap();
    assert!(runs.len() >= 6, "{summary:#}");
    for run in runs {
        let name = run["scenario"].as_str().unwrap();
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(report["scenario"], name);
        assert_eq!(report["backend"], "userspace-udp-relay");
        let checks = report["checks"].as_array().unwrap();
        // Every safety check passes; availability checks are reported (docs/netem.md).
        assert_eq!(
            report["safety_pass"], true,
            "{name}: {:#}",
            report["checks"]
        );
        for c in checks.iter().filter(|c| c["safety"] == true) {
            assert_eq!(c["pass"], true, "{name}: {c}");
        }
        for c in checks.iter().filter(|c| c["pass"] == false) {
            eprintln!(
                "{name}: availability check {} = {} (limit {}) not met",
                c["name"], c["value"], c["limit"]
            );
        }
        for field in ["name", "value", "limit", "pass", "safety"] {
            // A figure that could not be measured (no frame shown: no frame age) is null, and
            // its check fails; a safety check is always measured.
            let unmeasured_ok = |c: &serde_json::Value| {
                field == "value" && c["pass"] == false && c["safety"] == false
            };
            assert!(
                checks
                    .iter()
                    .all(|c| !c[field].is_null() || unmeasured_ok(c)),
                "{name}: {field}"
            );
        }
        // The safety checks are always there.
        for must in [
            "stale_commands_applied",
            "out_of_order_or_duplicate_applied",
            "motion_without_rearm",
            "deadman_stop_late_ms",
        ] {
            assert!(checks.iter().any(|c| c["name"] == must), "{name}: {must}");
        }
        if name == "duplicate-reorder-storm" {
            // The video link takes reordered packets for late, not lost (link/src/video/mod.rs,
            // `REORDER_RTTS`): with quinn's defaults 14-15 % of its packets were declared lost
            // on this path that loses none, with the link's 0.05 %. The floor on packets sent
            // only says video ran: the adapter's slow mode (docs/fluoroscopy.md) sent 652 in a
            // catalog run, with 2 lost.
            let [sent, lost] = [0, 1].map(|i| {
                report["metrics"]["video_packets_sent_lost"][i]
                    .as_u64()
                    .unwrap()
            });
            assert!(
                sent > 200 && lost * 100 < sent * 2,
                "{name}: {lost} of {sent} video packets declared lost on a path that loses none"
            );
        }
        let html = std::fs::read_to_string(out.join(format!("{name}.html"))).unwrap();
        assert!(html.matches("<svg").count() >= 3, "{name}: plots");
        // Through stock zenoh routers (issue #18): the run says so, and the killed hub router
        // stopped the site like a dead console.
        if name == "router-killed" {
            assert!(
                report["topology"]
                    .as_str()
                    .unwrap()
                    .starts_with("hub and spoke"),
                "{}",
                report["topology"]
            );
            let stops = checks
                .iter()
                .find(|c| c["name"] == "stops_at_least")
                .unwrap();
            assert_eq!(stops["pass"], true, "{stops}");
            assert!(report["faults"].to_string().contains("router 1 killed"));
        } else if name.starts_with("router-redundant") {
            // Two routers side by side: the console's first dies, the site stops, the session
            // comes back through the second (the site opened a second session). In the
            // `site-dials` run the site dialled both routers, which dialled nobody.
            let topology = report["topology"].as_str().unwrap();
            assert!(topology.starts_with("two redundant"), "{topology}");
            assert_eq!(
                topology.ends_with("the site dials its router(s), listening for nothing"),
                name.ends_with("site-dials"),
                "{name}: {topology}"
            );
            for must in [
                "stops_at_least",
                "sessions_at_least",
                "motion_without_rearm",
            ] {
                let c = checks.iter().find(|c| c["name"] == must).unwrap();
                assert_eq!(c["pass"], true, "{name}: {c}");
            }
            assert!(report["faults"].to_string().contains("router 0 killed"));
        } else if name.ends_with("-datagrams") {
            // The command stream in QUIC datagrams (issue #17): the run says so.
            assert_eq!(
                report["topology"], "direct; commands in QUIC datagrams",
                "{name}"
            );
        } else {
            assert_eq!(report["topology"], "direct", "{name}");
        }
    }
    assert!(
        [
            "router-killed",
            "router-redundant",
            "router-redundant-site-dials",
            "flapping-below-ttl-datagrams",
            "duplicate-reorder-storm",
        ]
        .iter()
        .all(|n| runs.iter().any(|r| r["scenario"] == *n)),
        "the quick suite runs the hub-and-spoke and the redundant routers, dialled and dialling, \
         commands in datagrams, and the reordering storm"
    );
}

#[test]
fn a_bad_scenario_is_refused_with_the_field() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("netem-bad");
    std::fs::create_dir_all(&dir).unwrap();
    for (text, needle) in [
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[link]\nloss = 1.5\n", "loss"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[link]\ndelay = 5\n", "unknown field"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 0.5\n", "duration_s"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[link]\ndistribution = \"cauchy\"\n", "distribution"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[[faults]]\nkind = \"kill_remote\"\nat_s = 30.0\n", "at_s"),
        // What the processes cannot do is refused before anything starts (issue #17): today's
        // remote takes one clock step, a script must be finite, the site's config must parse.
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[[faults]]\nkind = \"clock_step\"\nat_s = 2.0\nstep_s = 1.0\n[[faults]]\nkind = \"clock_step\"\nat_s = 5.0\nstep_s = -1.0\n", "one clock step"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[operator]\nscript = \"[[segments]]\\nt_s = 0.0\\ndeadman = true\\ntwist = [nan, 0.0, 0.0, 0.0, 0.0, 0.0]\\n\"\n", "operator.script"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\nsite_config = \"[supervisor]\\nno_such_field = 1\\n\"\n", "site_config"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[flap]\nstart_s = 1.0\nperiod_s = 1.0\ndown_s = 1.5\n", "flap"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[[faults]]\nkind = \"clock_drift\"\nppm = 1e9\n", "ppm"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[operator]\nlease_ms = 0\n", "operator.lease_ms"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[[faults]]\nkind = \"kill_remote\"\nat_s = 3.0\n[[faults]]\nkind = \"clock_step\"\nat_s = 5.0\nstep_s = 1.0\n", "after the remote is killed"),
        // Routers (issue #18): at most two, and a router fault names one the topology has.
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[topology]\nrouters = 3\n", "topology.routers"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[topology]\nrouters = 1\n[[faults]]\nkind = \"kill_router\"\nat_s = 3.0\nrouter = 1\n", "the topology has 1 router"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[topology]\nhops = 1\n", "unknown field"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[topology]\nrouters = 1\nredundant = true\n", "topology.redundant"),
        ("name = \"x\"\ndescription = \"\"\nduration_s = 10.0\n[topology]\nsite_dials = true\n", "topology.site_dials"),
    ] {
        let p = dir.join("bad.toml");
        std::fs::write(&p, text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_netem-tests"))
            .args(["run", "--scenario"])
            .arg(&p)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{text}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{text}: {err}");
    }
}

#[test]
fn a_run_whose_site_cannot_start_broke_and_is_never_a_pass() {
    // The config parses (so validation lets it through), but the site cannot open the physical
    // e-stop's serial line and exits at start-up: the harness must say the run broke and fail,
    // not judge an empty recording whose safety checks would all pass (issue #17).
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("netem-broke");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("broke.toml");
    std::fs::write(
        &p,
        "name = \"broke\"\ndescription = \"\"\nduration_s = 5.0\nsite_config = \"[drivers]\\nestop_serial = \\\"/nonexistent/estop-tty\\\"\\n\"\n",
    )
    .unwrap();
    let started = std::time::Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_netem-tests"))
        .args(["run", "--scenario"])
        .arg(&p)
        .arg("--report-json")
        .arg(dir.join("broke.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("run broke: the site exited"), "{err}");
    assert!(err.contains("estop-tty"), "the site's own reason: {err}");
    assert!(
        !dir.join("broke.json").exists(),
        "a broken run has no verdict"
    );
    // Found at once, not after the run's 5 s.
    assert!(
        started.elapsed().as_secs_f64() < 5.0,
        "{:?}",
        started.elapsed()
    );
}
