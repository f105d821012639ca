//! The hard-magnetic elastica (thesis 2.4.3) against a direct numerical shooting solution of
//! eq. 2.70, its linear small-field limit, its large-field limit, and its monotonicity.

use gateway_core::guidewire::{
    linear_limit, predict_tip, shooting_reference, solve_normalized, Guidewire, TipPose,
};
use gateway_core::magnet::{pose_from_axis, CylinderMagnet};
use nalgebra::{Point3, Unit, Vector3};
use proptest::prelude::*;

#[test]
fn agrees_with_shooting_to_a_tenth_of_a_degree() {
    let mut worst_deg: f64 = 0.0;
    let mut worst_pos: f64 = 0.0;
    for &phi_deg in &[10.0, 45.0, 90.0, 135.0, 170.0, 179.0] {
        for &n in &[0.2, 1.0, 3.0, 8.0, 20.0, 60.0] {
            let phi = f64::to_radians(phi_deg);
            let (theta, x, y) = solve_normalized(n, phi).unwrap();
            let (theta_ref, x_ref, y_ref) = shooting_reference(n, phi, 4000);
            let err_deg = (theta - theta_ref).to_degrees().abs();
            let err_pos = (x - x_ref).hypot(y - y_ref);
            worst_deg = worst_deg.max(err_deg);
            worst_pos = worst_pos.max(err_pos);
            assert!(
                err_deg < 0.1,
                "φ = {phi_deg}°, N = {n}: θ_L = {}°, shooting {}°",
                theta.to_degrees(),
                theta_ref.to_degrees()
            );
            assert!(
                err_pos < 1e-3,
                "φ = {phi_deg}°, N = {n}: tip ({x}, {y}) vs ({x_ref}, {y_ref})"
            );
        }
    }
    // Closed form and shooting agree far better than the 0.1° the issue asks for.
    assert!(worst_deg < 1e-4, "worst θ_L difference {worst_deg}°");
    assert!(worst_pos < 1e-6, "worst tip difference {worst_pos} L");
}

#[test]
fn small_field_matches_the_linear_beam() {
    for &phi_deg in &[30.0, 90.0, 150.0] {
        let phi = f64::to_radians(phi_deg);
        let n = 1e-3;
        let (theta, x, y) = solve_normalized(n, phi).unwrap();
        let (theta_lin, y_lin) = linear_limit(n, phi);
        assert!(
            ((theta - theta_lin) / theta_lin).abs() < 2e-3,
            "{phi_deg}: {theta} vs {theta_lin}"
        );
        assert!(
            ((y - y_lin) / y_lin).abs() < 2e-3,
            "{phi_deg}: {y} vs {y_lin}"
        );
        assert!((x - 1.0).abs() < 1e-5);
    }
}

#[test]
fn tip_aligns_with_a_strong_field() {
    for &phi_deg in &[20.0, 90.0, 160.0, 180.0] {
        let phi = f64::to_radians(phi_deg);
        let (theta, _, _) = solve_normalized(1e4, phi).unwrap();
        assert!(
            (theta - phi).abs() < 0.05,
            "{phi_deg}°: θ_L = {}°",
            theta.to_degrees()
        );
    }
}

#[test]
fn near_antiparallel_fields_are_continuous_and_solved() {
    // Just below 180° the solution exists for every N and approaches the buckled branch.
    for &phi_deg in &[179.0, 179.9, 179.99, 180.0] {
        let (theta, x, y) = solve_normalized(5.0, f64::to_radians(phi_deg)).unwrap();
        assert!(theta.is_finite() && x.is_finite() && y.is_finite());
        assert!(
            theta.to_degrees() > 100.0,
            "{phi_deg}°: θ_L = {}°",
            theta.to_degrees()
        );
        assert!(
            (x * x + y * y).sqrt() <= 1.0 + 1e-12,
            "the chord cannot exceed the length"
        );
    }
}

#[test]
fn thesis_guidewire_in_the_working_range() {
    // The default tip (4 mm soft segment) at 80 mT and 30 mT, field perpendicular.
    let wire = Guidewire::default();
    let strong = wire.solve(0.080, f64::to_radians(90.0)).unwrap();
    let weak = wire.solve(0.030, f64::to_radians(90.0)).unwrap();
    assert!(strong.theta_l_rad > weak.theta_l_rad);
    assert!(
        (strong.normalized_field - 4.514).abs() < 0.01,
        "{}",
        strong.normalized_field
    );
    assert!(strong.theta_l_rad.to_degrees() > 60.0 && strong.theta_l_rad.to_degrees() < 90.0);
}

#[test]
fn full_prediction_bends_toward_the_field_in_its_plane() {
    let magnet = CylinderMagnet::default();
    let wire = Guidewire::default();
    // Magnet 132 mm above the tip base (d/R = 2.64), moment along +x (the field at the tip is
    // then roughly along −x, antiparallel to the moment off the side of a dipole).
    let pose = pose_from_axis(Point3::new(0.0, 0.0, 0.132), &Vector3::x()).unwrap();
    let tip = TipPose {
        base_m: Point3::origin(),
        direction: Unit::new_normalize(Vector3::y()),
    };
    let p = predict_tip(&magnet, &pose, &wire, &tip).unwrap();
    assert!(
        p.field_t.norm() > 0.02 && p.field_t.norm() < 0.08,
        "{}",
        p.field_t
    );
    assert!(
        (p.phi_rad.to_degrees() - 90.0).abs() < 1.0,
        "{}",
        p.phi_rad.to_degrees()
    );
    // The free end stays in the plane of tip direction and field, and leans toward the field.
    let normal = tip.direction.cross(&p.field_t).normalize();
    assert!((p.tip_m.coords.dot(&normal)).abs() < 1e-12);
    assert!(p.tip_m.coords.dot(&p.field_t) > 0.0);
    assert!(
        p.tip_direction.dot(&p.field_t.normalize()) > tip.direction.dot(&p.field_t.normalize())
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_2026), ..ProptestConfig::default() })]

    #[test]
    fn theta_is_monotonic_in_field_and_bounded_by_phi(
        phi in 0.01..std::f64::consts::PI, n1 in 0.0..200.0f64, dn in 0.01..50.0f64
    ) {
        let (t1, _, _) = solve_normalized(n1, phi).unwrap();
        let (t2, _, _) = solve_normalized(n1 + dn, phi).unwrap();
        prop_assert!(t2 >= t1, "θ_L({}) = {} > θ_L({}) = {}", n1, t1, n1 + dn, t2);
        prop_assert!(t2 <= phi + 1e-12 && t1 >= 0.0);
    }

    #[test]
    fn free_end_stays_within_reach(phi in 0.01..std::f64::consts::PI, n in 0.0..500.0f64) {
        let (_, x, y) = solve_normalized(n, phi).unwrap();
        prop_assert!(x * x + y * y <= 1.0 + 1e-9);
        prop_assert!(y >= -1e-12, "bends toward the field side");
    }
}
