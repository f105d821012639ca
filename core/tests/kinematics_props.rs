//! Property tests of the arm kinematics: the Jacobian predicts small motions, the damped
//! least-squares solve has a bounded residual, and the null-space projector is one.

use gateway_core::kinematics::{
    rotation_error, ArmModel, DlsConfig, JacobianDecomposition, JointVector, Twist, DOF,
};
use proptest::prelude::*;

fn joints_within_limits() -> impl Strategy<Value = JointVector> {
    let arm = ArmModel::default();
    let (lo, hi) = (*arm.lower_limits(), *arm.upper_limits());
    proptest::array::uniform7(0.0..1.0f64)
        .prop_map(move |u| JointVector::from_fn(|i, _| lo[i] + u[i] * (hi[i] - lo[i])))
}

fn small_increment() -> impl Strategy<Value = JointVector> {
    proptest::array::uniform7(-1e-4..1e-4f64).prop_map(|d| JointVector::from_column_slice(&d))
}

fn twist() -> impl Strategy<Value = Twist> {
    proptest::array::uniform6(-0.05..0.05f64).prop_map(|d| Twist::from_column_slice(&d))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 10_000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_2026), ..ProptestConfig::default() })]

    #[test]
    fn jacobian_predicts_small_motions(q in joints_within_limits(), dq in small_increment()) {
        let arm = ArmModel::default();
        let a = arm.forward(&q);
        let b = arm.forward(&(q + dq));
        for (j, pa, pb, ra, rb) in [
            (a.flange_jacobian(), a.flange.translation.vector, b.flange.translation.vector,
             a.flange.rotation, b.flange.rotation),
            (a.magnet_jacobian(), a.magnet.translation.vector, b.magnet.translation.vector,
             a.magnet.rotation, b.magnet.rotation),
        ] {
            let predicted = j * dq;
            let dv = pb - pa;
            let dw = rotation_error(&ra, &rb);
            // Second-order remainder: |J| |δq|² with |δq| ≤ 2.7e-4 and |J| ≲ 2 → ≲ 2e-7.
            let err = (predicted.fixed_rows::<3>(0) - dv).norm()
                + (predicted.fixed_rows::<3>(3) - dw).norm();
            prop_assert!(err < 5e-7, "err {} at q = {}", err, q);
        }
    }

    #[test]
    fn dls_residual_is_bounded(q in joints_within_limits(), dx in twist()) {
        let arm = ArmModel::default();
        let config = DlsConfig::default();
        let dec = JacobianDecomposition::new(arm.forward(&q).magnet_jacobian());
        let sol = dec.dls(&dx, &config);
        let residual = (dec.jacobian() * sol.dq - dx).norm();
        // Never worse than not moving at all (δq = 0 is feasible in the DLS objective) …
        prop_assert!(residual <= dx.norm() * (1.0 + 1e-9));
        // … exact where undamped …
        if sol.damping == 0.0 {
            prop_assert!(residual < 1e-9 * dx.norm().max(1e-12), "residual {}", residual);
        } else {
            // … and the joint step stays bounded at singularities.
            prop_assert!(sol.dq.norm() <= dx.norm() / (2.0 * sol.damping) + 1e-12);
        }
        // The damped residual is bounded by λ²/(σ_min² + λ²) |δx| (the largest filter factor).
        let s2 = dec.sigma_min().powi(2);
        let l2 = sol.damping.powi(2);
        prop_assert!(residual <= l2 / (s2 + l2).max(1e-300) * dx.norm() + 1e-9 * dx.norm());
    }

    #[test]
    fn null_space_projector_is_a_projector_onto_ker_j(q in joints_within_limits(), v in proptest::array::uniform7(-1.0..1.0f64)) {
        let arm = ArmModel::default();
        let dec = JacobianDecomposition::new(arm.forward(&q).magnet_jacobian());
        let n = dec.null_space_projector();
        let v = JointVector::from_column_slice(&v);
        let nv = n * v;
        // N spans the numerical kernel (singular values below 1e-6 σ_max), so J N v is bounded
        // by that cutoff, not by zero, close to a singularity.
        let sigma_max = dec.singular_values().max();
        prop_assert!(
            (dec.jacobian() * nv).norm() <= 1e-6 * sigma_max * v.norm() + 1e-9,
            "J N v = {}", dec.jacobian() * nv
        );
        prop_assert!((n * nv - nv).norm() < 1e-9, "not idempotent");
        prop_assert!((n - n.transpose()).norm() < 1e-9, "not symmetric");
        prop_assert!(nv.norm() <= v.norm() + 1e-9);
    }
}

#[test]
fn null_space_motion_keeps_the_magnet_pose() {
    // Reconfiguring the arm along N keeps the magnet still to first order (thesis 4.2.3).
    let arm = ArmModel::default();
    let q = JointVector::from_column_slice(&[0.1, 0.6, 0.2, -1.3, -0.2, 0.8, 0.3]);
    let fk = arm.forward(&q);
    let dec = JacobianDecomposition::new(fk.magnet_jacobian());
    let step = dec.null_space_projector() * JointVector::from_element(1e-4);
    assert!(
        step.norm() > 1e-5,
        "the 7-DOF arm has a one-dimensional null space"
    );
    let moved = arm.forward(&(q + step));
    let dp = (moved.magnet.translation.vector - fk.magnet.translation.vector).norm();
    let dr = rotation_error(&fk.magnet.rotation, &moved.magnet.rotation).norm();
    assert!(dp < 1e-7 && dr < 1e-7, "dp {dp}, dr {dr}");
    assert_eq!(DOF, 7);
}
