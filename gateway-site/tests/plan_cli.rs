//! The planning CLI as a user runs it: JSON on stdout, exit code 2 and a message on bad input.

use serde_json::Value;
use std::process::Command;

/// `gateway-site plan ARGS`, the arguments as a user types them (split at spaces).
fn plan(args: &str) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gateway-site"))
        .arg("plan")
        .args(args.split_whitespace())
        .output()
        .expect("run gateway-site");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(args: &str) -> Value {
    let (code, stdout, stderr) = plan(args);
    assert_eq!(code, 0, "{args}: {stderr}");
    serde_json::from_str(&stdout).expect("stdout is JSON")
}

#[test]
fn fk_reports_flange_and_magnet_poses() {
    let v = json("fk --joints-deg 0,0,0,0,0,0,0");
    let z = v["flange"]["position_m"][2].as_f64().unwrap();
    assert!((z - 1.306).abs() < 1e-12);
    assert_eq!(v["magnet_center"]["rotation"].as_array().unwrap().len(), 3);
    // Magnet centre 80 mm beyond the flange along A7 at q = 0.
    let mz = v["magnet_center"]["position_m"][2].as_f64().unwrap();
    assert!((mz - 1.386).abs() < 1e-12);
}

#[test]
fn jacobian_is_six_by_seven() {
    let v = json("jacobian --joints-deg 10,30,-20,-60,15,45,5");
    let rows = v["jacobian"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    assert!(rows.iter().all(|r| r.as_array().unwrap().len() == 7));
}

#[test]
fn field_tip_and_working_distance() {
    let f = json("field --magnet-center 0,0,0.132 --magnet-axis 0,0,-1 --point 0,0,0");
    assert!((f["b_norm_mT"].as_f64().unwrap() - 80.1).abs() < 0.05);
    let g = f["gradient_mT_per_mm"][2][2].as_f64().unwrap();
    assert!((-1.80..=-1.75).contains(&g), "{g}");
    let t = json("tip --field-mT 80 --angle-deg 90 --length-mm 4");
    let theta = t["theta_l_deg"].as_f64().unwrap();
    assert!(theta > 60.0 && theta < 75.0, "{theta}");
    assert_eq!(t["tip_mm"].as_array().unwrap().len(), 2);
    let w = json("working-distance --field-mT 30");
    assert!((w["d_over_r"].as_f64().unwrap() - 3.67).abs() < 0.01);
}

#[test]
fn bad_arguments_exit_2_with_a_message() {
    for args in [
        "fk --joints-deg 1,2,3",
        "fk --joints-deg 0,0,0,0,0,0,999",
        "field --magnet-center 0,0,0 --magnet-axis 0,0,1 --point 0,0,0.01",
        "field --magnet-center 0,0,0 --magnet-axis 0,0,0 --point 0,0,1",
        "tip --field-mT -5 --angle-deg 90",
        "tip --field-mT 80 --angle-deg 200",
        "tip --field-mT 80 --angle-deg 90 --length-mm 0",
        "working-distance --field-mT 5000",
        "no-such-command",
        "fk --joints-deg 0,0,0,0,0,0,0 --arm /nonexistent.toml",
    ] {
        let (code, stdout, stderr) = plan(args);
        assert_eq!(code, 2, "{args}: stdout {stdout}");
        assert!(!stderr.trim().is_empty(), "{args}: no message");
        assert!(stdout.trim().is_empty(), "{args}: printed {stdout}");
    }
}
