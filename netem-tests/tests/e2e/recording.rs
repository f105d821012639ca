//! The black box over real processes: recorded, verified, read by Python, replayed; kill -9;
//! a full disk.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::{json, Value};

use crate::common::*;

#[test]
fn a_session_is_recorded_verified_read_by_python_and_replays_without_divergence() {
    let (_serial, dir, pki, port) = setup("record");
    let site = Site::in_dir(&dir, port, "", 5.0);
    let rr = dir.0.join("remote.json");
    let mut r = rearming_operator(&dir.0, &pki, port, 3.5, &rr);
    assert!(r.wait().unwrap().success());
    let site_report = site.finish(&dir.0.join("site.json"));
    let remote_report = read(&rr);
    let ca = pki.join("ca.pem");

    // The site's file: every channel with the expected counts.
    let site_file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&site_file).unwrap();
    let counts = topic_counts(&buf);
    // Patient images and session keys: the owner's only (issue #13; it was world-readable).
    {
        use std::os::unix::fs::PermissionsExt;
        for f in [&site_file, &recording_in(&dir.0.join("remote-recordings"))] {
            let mode = std::fs::metadata(f).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600, "{}: {mode:o}", f.display());
        }
    }
    let rejected: f64 = site_report["rejected"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_f64().unwrap())
        .sum();
    let accepted = num(&site_report, &["accepted"]);
    assert!(accepted > 300.0, "{site_report}");
    assert_eq!(counts["/site/tick"] as f64, num(&site_report, &["ticks"]));
    assert_eq!(counts["/site/command"] as f64, accepted + rejected);
    assert!(counts["/site/event"] >= 2, "{counts:?}");
    assert!(counts["/site/session"] >= 2, "{counts:?}"); // session + authority request
    assert!(counts["/site/latency"] >= 10, "{counts:?}");
    assert!(counts["/site/frame"] >= 40, "{counts:?}");
    // Both planes' images as foxglove.CompressedImage, and the roadmaps. (The capture-log entry
    // of the last pulse may miss the loop's last tick at shutdown.)
    let images = counts["/site/fluoro/A"] + counts["/site/fluoro/B"];
    assert!(
        (0..=2).contains(&(images - counts["/site/frame"])),
        "{counts:?}"
    );
    assert!(
        counts["/site/fluoro/A"] >= 20 && counts["/site/fluoro/B"] >= 20,
        "{counts:?}"
    );
    assert!(counts["/site/fluoro/roadmap"] >= 2, "{counts:?}");
    assert!(counts["/tf"] >= 100, "{counts:?}");
    // The arm's URDF once, and /tf as its chain: each link on its parent, the magnet on the
    // flange (issue #16), so Foxglove's 3D panel can draw the robot from the file alone.
    assert_eq!(counts["/robot_description"], 1, "{counts:?}");
    let scan = gateway_core::record::scan(&buf);
    let urdf: Value = scan
        .messages
        .iter()
        .find(|m| m.topic == "/robot_description")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .unwrap();
    assert_eq!(
        urdf["data"].as_str().unwrap(),
        gateway_core::kinematics::urdf::urdf(&gateway_core::kinematics::ArmModel::default())
    );
    let tf: Value = scan
        .messages
        .iter()
        .find(|m| m.topic == "/tf")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .unwrap();
    let pairs: Vec<(String, String)> = tf["transforms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["parent_frame_id"].as_str().unwrap().to_string(),
                t["child_frame_id"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert_eq!(pairs.len(), 9, "{pairs:?}");
    assert_eq!(pairs[0], ("robot_base".into(), "link_1".into()));
    assert_eq!(pairs[6], ("link_6".into(), "link_7".into()));
    assert_eq!(pairs[8], ("flange".into(), "magnet".into()));
    assert!(counts["/record/chain"] >= 8, "{counts:?}"); // ≥ one per 500 ms over 5 s
    assert_eq!(counts["/record/session"], 1);
    let stats = &site_report["recording"];
    assert_eq!(stats["closed"], true, "{stats}");
    assert_eq!(num(stats, &["lost_critical"]), 0.0);

    // The remote's file.
    let remote_file = recording_in(&dir.0.join("remote-recordings"));
    let rbuf = std::fs::read(&remote_file).unwrap();
    let rcounts = topic_counts(&rbuf);
    assert_eq!(
        rcounts["/remote/command"] as f64,
        num(&remote_report, &["commands_sent"])
    );
    assert!(rcounts["/remote/site_state"] > 100, "{rcounts:?}");
    assert!(rcounts["/remote/latency"] > 10, "{rcounts:?}");
    assert!(rcounts["/remote/frame"] > 40, "{rcounts:?}");

    // The independent reader agrees on every channel's count, and on the summary.
    for (file, counts) in [(&site_file, &counts), (&remote_file, &rcounts)] {
        let py = python_read(file);
        for (topic, n) in counts {
            assert_eq!(py["topics"][topic].as_u64(), Some(*n), "{topic} in {py}");
        }
        assert_eq!(
            py["summary_messages"].as_u64(),
            Some(counts.values().sum::<u64>())
        );
        assert_eq!(py["json_errors"], 0);
    }
    // The images in protobuf (issue #16: compact recordings), decoded by Google's protobuf
    // runtime from the descriptor set in the file alone, the message type Foxglove's: every one
    // of the right plane, a PNG or JPEG as its format says, stamped with its log time.
    let py = python_read(&site_file);
    for (topic, frames) in [
        ("/site/fluoro/A", json!(["plane_A"])),
        ("/site/fluoro/B", json!(["plane_B"])),
        ("/site/fluoro/roadmap", json!(["plane_A", "plane_B"])),
    ] {
        let seen = &py["images"][topic];
        assert_eq!(
            seen["count"].as_u64(),
            Some(counts[topic]),
            "{topic}: {seen}"
        );
        assert_eq!(seen["errors"], 0, "{topic}: {seen}");
        let mut ids: Vec<Value> = seen["frame_ids"].as_array().unwrap().clone();
        ids.sort_by_key(|v| v.to_string());
        assert_eq!(Value::Array(ids), frames, "{topic}: {seen}");
        // One codec per run (the site's `fluoro.codec`).
        let formats = seen["formats"].as_array().unwrap();
        assert!(
            formats.len() == 1 && ["jpeg", "png"].contains(&formats[0].as_str().unwrap()),
            "{topic}: {seen}"
        );
        // Stored as the bytes: no more than the payload and a few bytes a message.
        assert!(
            num(seen, &["bytes"]) > 1000.0 * counts[topic] as f64,
            "{seen}"
        );
    }
    assert_eq!(
        py["images"].as_object().unwrap().len(),
        3,
        "{}",
        py["images"]
    );
    // And as Foxglove reads it: its MCAP library and protobufjs from the file's descriptor set
    // decode every message of both files, every image as the Python reader saw it.
    for (file, counts) in [(&site_file, &counts), (&remote_file, &rcounts)] {
        let fox = foxglove_read(file);
        assert_eq!(fox["errors"], 0, "{fox}");
        assert_eq!(fox["done"], true, "{fox}");
        for (topic, n) in counts {
            assert_eq!(fox["topics"][topic].as_u64(), Some(*n), "{topic} in {fox}");
        }
    }
    let fox = foxglove_read(&site_file);
    for topic in ["/site/fluoro/A", "/site/fluoro/B", "/site/fluoro/roadmap"] {
        let (seen, by_python) = (&fox["images"][topic], &py["images"][topic]);
        assert_eq!(seen["errors"], 0, "{topic}: {seen}");
        assert_eq!(seen["count"], by_python["count"], "{topic}: {seen}");
        assert_eq!(seen["bytes"], by_python["bytes"], "{topic}: {seen}");
        assert_eq!(seen["formats"], by_python["formats"], "{topic}: {seen}");
    }

    // Both verify, signed by certificates of the right roles from this CA.
    let ca_arg = ca.to_str().unwrap();
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &site_file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["integrity"], "intact");
    assert!(v["signer"].as_str().unwrap().contains("role site"), "{v}");
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &remote_file);
    assert_eq!(code, 0, "{v}");
    assert!(
        v["signer"].as_str().unwrap().contains("role operator"),
        "{v}"
    );
    // Against another CA the signer is not trusted.
    let other = certs::Pki::create_dir(&dir.0.join("other-pki"), 5).unwrap();
    drop(other);
    let other_ca = dir.0.join("other-pki").join("ca.pem");
    let (code, v) = record_tool(&["verify", "--ca", other_ca.to_str().unwrap()], &site_file);
    assert_eq!(code, 1, "{v}");
    assert_eq!(v["signer_trusted"], false);

    // Replay: every recorded decision, tick output and event reproduced.
    let (code, v) = record_tool(&["replay"], &site_file);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["diverged"], 0);
    assert_eq!(
        v["entries"].as_u64().unwrap(),
        counts["/site/command"]
            + counts["/site/tick"]
            + counts["/site/session"]
            + counts["/site/staff"]
            + counts["/site/latency"]
            + counts["/site/frame"]
            + counts.get("/site/gate").copied().unwrap_or(0)
    );

    // One flipped byte in the middle: verify fails.
    let mut flipped = buf.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x01;
    let bad = dir.0.join("flipped.mcap");
    std::fs::write(&bad, &flipped).unwrap();
    let (code, v) = record_tool(&["verify", "--ca", ca_arg], &bad);
    assert_eq!(code, 1, "{v}");
    assert_eq!(v["integrity"], "altered");
}

#[test]
fn kill_9_leaves_a_recording_whose_completed_chunks_read_back_and_recover() {
    let (_serial, dir, pki, port) = setup("record-kill");
    let mut site = Site::in_dir(&dir, port, "", 30.0);
    let rr = dir.0.join("remote.json");
    let mut r = remote(port, &pki, "operator", &script(&dir.0, 0.5), 10.0, &rr, &[]);
    std::thread::sleep(Duration::from_millis(3000));
    site.child.kill().unwrap(); // SIGKILL
    let killed_at = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let _ = site.child.wait();
    let _ = r.kill();
    let _ = r.wait();

    let file = recording_in(&dir.0.join("recordings"));
    let buf = std::fs::read(&file).unwrap();
    let scan = gateway_core::record::scan(&buf);
    assert!(!scan.closed);
    let ticks = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/site/tick")
        .count();
    // About 3.7 s of 1 kHz ticks ran; with 500 ms chunks at most ~0.5 s (+ a stall) is lost.
    assert!(ticks > 1000, "only {ticks} ticks readable after kill -9");
    let (code, v) = record_tool(
        &["verify", "--ca", pki.join("ca.pem").to_str().unwrap()],
        &file,
    );
    assert_eq!(code, 3, "{v}");
    assert_eq!(v["integrity"], "truncated");
    let verified_until = v["verified_until_ns"].as_u64().unwrap();
    let lost_s = killed_at.saturating_sub(verified_until) as f64 * 1e-9;
    assert!(
        lost_s < 1.5,
        "the last signed checkpoint is {lost_s:.2} s before the kill"
    );

    let out = dir.0.join("recovered.mcap");
    let o = Command::new(exe())
        .args(["record", "recover"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recovered = std::fs::read(&out).unwrap();
    let rscan = gateway_core::record::scan(&recovered);
    assert!(rscan.closed && rscan.error.is_none());
    assert_eq!(rscan.messages.len(), scan.messages.len());
    // The independent reader reads the recovered file in full.
    let py = python_read(&out);
    assert_eq!(
        py["topics"]["/site/tick"].as_u64(),
        Some(ticks as u64),
        "{py}"
    );
    // Still authentic up to the same checkpoint, and honest about the rest.
    let (code, v2) = record_tool(
        &["verify", "--ca", pki.join("ca.pem").to_str().unwrap()],
        &out,
    );
    assert_eq!(code, 3, "{v2}");
    assert_eq!(v2["verified_messages"], v["verified_messages"]);
    // And the recovered journal still replays without divergence.
    let (code, v3) = record_tool(&["replay"], &out);
    assert_eq!(code, 0, "{v3}");
}

#[test]
fn a_full_disk_stops_the_recording_not_control() {
    use std::os::unix::process::CommandExt;
    const LIMIT: u64 = 5 << 20;
    let (_serial, dir, pki, port) = setup("record-full");
    let config = site_config(&dir.0, port, "");
    let report = dir.0.join("site.json");
    // A file-size limit of 5 MiB for the site. With biplane images recorded it is hit after
    // about a second here, after some complete chunks; on a loaded VM, where the simulated C-arms
    // render under half their frames, after up to ~5 s (CI once wrote 12 MiB only in the last
    // flush). So the operator starts when the site says the recording stopped, and everything it
    // commands happens after that.
    let mut cmd = Command::new(exe());
    cmd.args(["site", "--arm", "--quiet", "--config"])
        .arg(&config)
        .arg("--report")
        .arg(&report)
        .args(["--duration-s", "14"])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .stdout(Stdio::null());
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: LIMIT,
                rlim_max: LIMIT,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (told_tx, told) = std::sync::mpsc::channel();
    let lines = std::thread::spawn(move || {
        let mut all = Vec::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if line.contains("RECORDING STOPPED") {
                let _ = told_tx.send(line.clone());
            }
            all.push(line);
        }
        all
    });
    // Staff are told during the run, with control going on (not only in the last flush).
    let started = std::time::Instant::now();
    let stopped = told.recv_timeout(Duration::from_secs(9));
    let Ok(stopped) = stopped else {
        let _ = child.kill();
        let _ = child.wait();
        panic!(
            "no RECORDING STOPPED within 9 s: {:#?}",
            lines.join().unwrap()
        );
    };
    assert!(stopped.contains("control continues"), "{stopped}");
    println!(
        "recording stopped {:?} after the site started",
        started.elapsed()
    );
    let rr = dir.0.join("remote.json");
    let mut r = rearming_operator(&dir.0, &pki, port, 3.5, &rr);
    assert!(r.wait().unwrap().success());
    let status = child.wait().unwrap();
    let lines = lines.join().unwrap();
    assert!(status.success(), "site exited with {status}: {lines:#?}");
    let site = read(&report);
    let remote = read(&rr);

    // The recording stopped with the error, and staff were told.
    let rec = &site["recording"];
    assert!(
        rec["error"].as_str().is_some_and(|e| !e.is_empty()),
        "{rec}"
    );
    assert_eq!(rec["closed"], false);
    // Control went on after it: the loop kept its rate, every command came after the failure and
    // was applied, the magnet moved.
    let ticks = num(&site, &["ticks"]);
    assert!(ticks > 0.9 * 14.0 * 500.0 - 400.0, "ticks {ticks}");
    let sent = num(&remote, &["commands_sent"]);
    let accepted = num(&site, &["accepted"]);
    assert!(
        accepted > 0.9 * sent - 50.0,
        "accepted {accepted} of {sent}"
    );
    assert!(num(&site, &["max_magnet_travel_m"]) > 0.005, "{site}");
    assert!(num(&site, &["period_us", "p99"]) < 10_000.0, "{site}");
    // What was written before the limit is readable and authentic up to its last checkpoint.
    let file = recording_in(&dir.0.join("recordings"));
    assert!(std::fs::metadata(&file).unwrap().len() <= LIMIT);
    let v = gateway_core::record::verify(&std::fs::read(&file).unwrap());
    assert_eq!(
        v.integrity,
        gateway_core::record::Integrity::Truncated,
        "{}",
        v.detail
    );
    assert!(v.verified_messages > 100, "{}", v.detail);
}
