use super::*;
use nalgebra::Matrix4;

/// Standard DH of the LBR iiwa 14 (α = −90, 90, 90, −90, −90, 90, 0°; d = 0.36, 0, 0.42, 0,
/// 0.40, 0, 0.126 m): an independent formulation used as a reference.
fn dh_flange(q: &JointVector) -> Matrix4<f64> {
    let alpha = [-90.0_f64, 90.0, 90.0, -90.0, -90.0, 90.0, 0.0];
    let d = [0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126];
    let mut t = Matrix4::identity();
    for i in 0..DOF {
        let (st, ct) = q[i].sin_cos();
        let (sa, ca) = alpha[i].to_radians().sin_cos();
        let a = Matrix4::new(
            ct,
            -st * ca,
            st * sa,
            0.0,
            st,
            ct * ca,
            -ct * sa,
            0.0,
            0.0,
            sa,
            ca,
            d[i],
            0.0,
            0.0,
            0.0,
            1.0,
        );
        t *= a;
    }
    t
}

#[test]
fn bundled_description_is_the_lbr_med_14() {
    let arm = ArmModel::default();
    assert_eq!(arm.name(), "KUKA LBR Med 14 R820");
    let fk = arm.forward(&JointVector::zeros());
    let p = fk.flange.translation.vector;
    assert!((p - Vector3::new(0.0, 0.0, 1.306)).norm() < 1e-12, "{p}");
    let limits: Vec<f64> = arm
        .upper_limits()
        .iter()
        .map(|r| r.to_degrees().round())
        .collect();
    assert_eq!(limits, [170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]);
    let speeds: Vec<f64> = arm
        .max_velocity()
        .iter()
        .map(|r| r.to_degrees().round())
        .collect();
    assert_eq!(speeds, [85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0]);
}

#[test]
fn forward_kinematics_agrees_with_dh_reference() {
    let arm = ArmModel::default();
    for k in 0..50 {
        let q = JointVector::from_fn(|i, _| ((k * 7 + i) as f64 * 0.731).sin() * 2.0);
        let fk = arm.forward(&q);
        let dh = dh_flange(&q);
        let r = fk.flange.rotation.to_rotation_matrix();
        for row in 0..3 {
            assert!((fk.flange.translation.vector[row] - dh[(row, 3)]).abs() < 1e-12);
            for col in 0..3 {
                assert!((r[(row, col)] - dh[(row, col)]).abs() < 1e-12, "q = {q}");
            }
        }
    }
}

#[test]
fn magnet_moment_is_perpendicular_to_a7() {
    let arm = ArmModel::default();
    let q = JointVector::from_column_slice(&[0.3, 0.5, -0.2, -1.2, 0.4, 0.9, 0.1]);
    let fk = arm.forward(&q);
    let moment = fk.magnet.rotation * Vector3::z();
    assert!(moment.dot(&fk.joint_axes[6]).abs() < 1e-12);
    // A half turn of A7 reverses the moment (attraction ↔ repulsion).
    let mut flipped = q;
    flipped[6] += std::f64::consts::PI;
    let m2 = arm.forward(&flipped).magnet.rotation * Vector3::z();
    assert!((moment + m2).norm() < 1e-12);
}

#[test]
fn jacobian_matches_finite_differences() {
    let arm = ArmModel::default();
    let q = JointVector::from_column_slice(&[0.2, 0.7, -0.4, -1.4, 0.3, 1.0, -0.5]);
    let fk = arm.forward(&q);
    let j = fk.flange_jacobian();
    let h = 1e-6;
    for i in 0..DOF {
        let mut qp = q;
        let mut qm = q;
        qp[i] += h;
        qm[i] -= h;
        let (a, b) = (arm.forward(&qm).flange, arm.forward(&qp).flange);
        let dv = (b.translation.vector - a.translation.vector) / (2.0 * h);
        let dw = rotation_error(&a.rotation, &b.rotation) / (2.0 * h);
        for r in 0..3 {
            assert!((j[(r, i)] - dv[r]).abs() < 1e-8, "v col {i}");
            assert!((j[(r + 3, i)] - dw[r]).abs() < 1e-8, "w col {i}");
        }
    }
}

#[test]
fn dls_is_the_exact_pseudo_inverse_away_from_singularities() {
    let arm = ArmModel::default();
    let q = JointVector::from_column_slice(&[0.2, 0.7, -0.4, -1.4, 0.3, 1.0, -0.5]);
    let dec = JacobianDecomposition::new(arm.forward(&q).flange_jacobian());
    assert!(dec.sigma_min() > DlsConfig::default().sigma_threshold);
    let dx = Twist::new(0.01, -0.02, 0.005, 0.01, 0.0, -0.02);
    let sol = dec.dls(&dx, &DlsConfig::default());
    assert_eq!(sol.damping, 0.0);
    assert!((dec.jacobian() * sol.dq - dx).norm() < 1e-12);
    // Minimum norm: no component in the null space.
    let n = dec.null_space_projector();
    assert!((n * sol.dq).norm() < 1e-12);
    assert!((dec.jacobian() * n).norm() < 1e-10);
}

#[test]
fn damping_engages_at_the_upright_singularity() {
    let arm = ArmModel::default();
    let dec = JacobianDecomposition::new(arm.forward(&JointVector::zeros()).flange_jacobian());
    assert!(dec.condition_number() > 1e6 || dec.condition_number().is_infinite());
    let dx = Twist::new(0.0, 0.0, 0.01, 0.0, 0.0, 0.0); // along the stretched arm: unreachable
    let sol = dec.dls(&dx, &DlsConfig::default());
    assert!(sol.damping > 0.04);
    assert!(sol.dq.norm() <= dx.norm() / (2.0 * DlsConfig::default().max_damping) + 1e-12);
}

#[test]
fn bad_descriptions_are_rejected_with_a_reason() {
    let base = ArmConfig::from_toml(DEFAULT_ARM_TOML).unwrap();
    let mut six = base.clone();
    six.joints.pop();
    assert_eq!(ArmModel::try_from(&six), Err(ArmConfigError::JointCount(6)));
    let mut zero_axis = base.clone();
    zero_axis.joints[2].axis = [0.0; 3];
    assert!(matches!(
        ArmModel::try_from(&zero_axis),
        Err(ArmConfigError::ZeroAxis { .. })
    ));
    let mut range = base.clone();
    range.joints[0].lower_deg = 200.0;
    assert!(matches!(
        ArmModel::try_from(&range),
        Err(ArmConfigError::BadRange { .. })
    ));
    let mut nan = base;
    nan.joints[1].origin_m[2] = f64::NAN;
    assert!(matches!(
        ArmModel::try_from(&nan),
        Err(ArmConfigError::NonFinite { .. })
    ));
    let unknown = format!("{DEFAULT_ARM_TOML}\nextra_field = 1\n");
    assert!(matches!(
        ArmConfig::from_toml(&unknown),
        Err(ArmConfigError::Parse(_))
    ));
}
