//! The shipped URDF (issue #16) against the supervisor's kinematics: an independent reader of
//! the file (`urdf_fk.py`, written from the URDF specification in plain Python) computes the
//! flange and magnet poses for random joint sets, and they equal `ArmModel::forward`'s.

use std::io::Write;
use std::process::{Command, Stdio};

use gateway_core::kinematics::{ArmConfig, ArmModel, JointVector};

/// The largest position and rotation differences between `arm`'s forward kinematics and the
/// independent reader's for the URDF in `file`, over 200 random joint sets within the limits.
fn differences(arm: &ArmModel, file: &std::path::Path, seed: u64) -> (f64, f64) {
    let mut rng = gateway_core::sim::SimRng::new(seed);
    let sets: Vec<JointVector> = (0..200)
        .map(|_| {
            JointVector::from_fn(|i, _| {
                let (lo, hi) = (arm.lower_limits()[i], arm.upper_limits()[i]);
                lo + (hi - lo) * rng.uniform()
            })
        })
        .collect();
    let input: Vec<Vec<f64>> = sets.iter().map(|q| q.iter().copied().collect()).collect();
    let mut child = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/e2e/urdf_fk.py"))
        .arg(file)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 is needed for the independent URDF reader");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(serde_json::to_string(&input).unwrap().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let poses: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(poses.len(), sets.len());
    let mut worst = (0.0f64, 0.0f64);
    for (q, p) in sets.iter().zip(&poses) {
        let fk = arm.forward(q);
        for (name, iso) in [("flange", fk.flange), ("magnet", fk.magnet)] {
            let m = iso.to_homogeneous();
            for r in 0..3 {
                for c in 0..4 {
                    let d = (p[name][r][c].as_f64().unwrap() - m[(r, c)]).abs();
                    if c == 3 {
                        worst.0 = worst.0.max(d);
                    } else {
                        worst.1 = worst.1.max(d);
                    }
                }
            }
        }
    }
    worst
}

#[test]
fn the_urdfs_forward_kinematics_is_the_supervisors_for_random_joints() {
    // The shipped file, for the bundled arm.
    let shipped = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../core/config/lbr_med14_r820.urdf"
    ));
    let worst = differences(&ArmModel::default(), shipped, 0x5eed);
    eprintln!(
        "urdf: shipped, 200 joint sets, largest difference {:.1e} m in position, {:.1e} in rotation",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-12 && worst.1 < 1e-12, "{worst:?}");
    // The bundled arm's joint frames are not rotated and its magnet turns about one axis only,
    // which would hide a wrong roll-pitch-yaw order: the same check on an arm whose every joint
    // frame is rotated about all three axes and whose magnet is tilted.
    let mut config = ArmConfig::from_toml(gateway_core::kinematics::DEFAULT_ARM_TOML).unwrap();
    for (i, j) in config.joints.iter_mut().enumerate() {
        let k = i as f64;
        j.origin_rpy_rad = [0.3 - 0.1 * k, -0.2 + 0.07 * k, 0.5 - 0.13 * k];
    }
    config.magnet_mount.moment_axis = [0.3, 0.2, 0.9];
    let arm = ArmModel::try_from(&config).unwrap();
    let dir = std::env::temp_dir().join(format!("urdf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tilted.urdf");
    std::fs::write(&file, gateway_core::kinematics::urdf::urdf(&arm)).unwrap();
    let worst = differences(&arm, &file, 0xbeef);
    eprintln!(
        "urdf: tilted frames, largest difference {:.1e} m, {:.1e}",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "{worst:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
