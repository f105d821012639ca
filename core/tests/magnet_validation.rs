//! The cylinder-magnet field against independent references: a direct numerical integration of
//! the magnetic-charge model, the point dipole far away, Cartesian finite differences, and the
//! thesis' numbers (section 4.3, eq. 4.4, Figure 4-12/4-13).

use gateway_core::magnet::{pose_from_axis, CylinderMagnet};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use std::f64::consts::PI;

/// Gauss–Legendre nodes and weights on [0, 1] (Golub–Welsch would be overkill: Newton on P_n).
fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut x = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 0.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        let w = 2.0 / ((1.0 - x * x) * dp * dp);
        out.push(((x + 1.0) / 2.0, w / 2.0));
    }
    out
}

/// The field of the magnetic-charge model: surface charge ±M on the pole faces z = ±b,
/// `B = B_re/(4π) [∫_top (r − r')/|r − r'|³ dA − ∫_bottom …]` (valid outside the magnet), by
/// Gauss–Legendre in radius and the trapezoid rule in angle. Entirely independent of the
/// elliptic-integral code.
fn charge_model_field(m: &CylinderMagnet, p: &Point3<f64>) -> Vector3<f64> {
    let (a, b) = (m.radius_m(), m.half_height_m());
    let radial = gauss_legendre(96);
    let n_angle = 256;
    let mut sum = Vector3::zeros();
    for (sign, zf) in [(1.0, b), (-1.0, -b)] {
        for &(u, w) in &radial {
            let r = u * a;
            for j in 0..n_angle {
                let t = 2.0 * PI * j as f64 / n_angle as f64;
                let src = Vector3::new(r * t.cos(), r * t.sin(), zf);
                let d = p.coords - src;
                let dist3 = d.norm().powi(3);
                sum += sign * d / dist3 * (w * a) * r * (2.0 * PI / n_angle as f64);
            }
        }
    }
    sum * m.remanence_t() / (4.0 * PI)
}

#[test]
fn exact_field_matches_numerical_charge_model_off_axis() {
    let m = CylinderMagnet::default();
    // Points around the magnet at least 0.3 R from the pole faces' edges, where the quadrature
    // is accurate to better than 1e-9 relative.
    let points = [
        (0.03, 0.0, 0.12),
        (0.08, 0.02, 0.09),
        (0.12, -0.05, 0.0),
        (0.0, 0.09, -0.1),
        (0.2, 0.1, 0.3),
        (0.07, 0.0, 0.132),
        (-0.1, -0.1, -0.2),
    ];
    for (x, y, z) in points {
        let p = Point3::new(x, y, z);
        let exact = m.field_local(&p).unwrap();
        let reference = charge_model_field(&m, &p);
        let rel = (exact - reference).norm() / reference.norm();
        assert!(
            rel < 1e-7,
            "at {p}: exact {exact}, charge model {reference}, rel {rel:e}"
        );
    }
}

#[test]
fn far_field_is_the_dipole_within_half_a_percent_at_ten_radii() {
    let m = CylinderMagnet::default();
    for k in 0..24 {
        let polar = PI * (k as f64 + 0.5) / 24.0;
        let azimuth = 0.7 * k as f64;
        let dir = Vector3::new(
            polar.sin() * azimuth.cos(),
            polar.sin() * azimuth.sin(),
            polar.cos(),
        );
        let p = Point3::from(dir * 10.0 * m.radius_m());
        let exact = m.field_local(&p).unwrap();
        let dipole = m.dipole_field_local(&p);
        let rel = (exact - dipole).norm() / dipole.norm();
        assert!(rel < 0.005, "polar {polar}: rel {rel}");
    }
    // And the agreement improves with distance (the quadrupole-free cylinder converges as 1/r²).
    let near = Point3::new(0.0, 0.0, 5.0 * 0.05);
    let far = Point3::new(0.0, 0.0, 20.0 * 0.05);
    let err = |p: &Point3<f64>| {
        (m.field_local(p).unwrap() - m.dipole_field_local(p)).norm()
            / m.dipole_field_local(p).norm()
    };
    assert!(err(&far) < err(&near) / 10.0);
}

#[test]
fn axial_gradient_at_132_mm_is_about_1_75_mt_per_mm() {
    let m = CylinderMagnet::default();
    let s = m
        .field_and_gradient_local(&Point3::new(0.0, 0.0, 0.132))
        .unwrap();
    let dbz_dz_mt_per_mm = s.gradient_t_per_m[(2, 2)]; // T/m == mT/mm
    assert!(
        (-1.80..=-1.75).contains(&dbz_dz_mt_per_mm),
        "dBz/dz at 132 mm = {dbz_dz_mt_per_mm} mT/mm"
    );
    // Analytic derivative of eq. 4.4 as the reference.
    let (a, b) = (0.05_f64, 0.05_f64);
    let d = 0.132;
    let term = |z: f64| a * a / (z * z + a * a).powf(1.5);
    let analytic = 1.45 / 2.0 * (term(d + b) - term(d - b));
    assert!(
        (dbz_dz_mt_per_mm - analytic).abs() < 1e-8 * analytic.abs(),
        "{analytic}"
    );
}

#[test]
fn gradient_matches_cartesian_finite_differences() {
    let m = CylinderMagnet::default();
    for p in [
        Point3::new(0.03, 0.04, 0.12),
        Point3::new(0.1, -0.02, 0.01),
        Point3::new(0.0, 0.0, 0.2),
        Point3::new(-0.06, 0.07, -0.09),
    ] {
        let g = m.field_and_gradient_local(&p).unwrap().gradient_t_per_m;
        let h = 1e-6;
        for j in 0..3 {
            let mut dp = Vector3::zeros();
            dp[j] = h;
            let col =
                (m.field_local(&(p + dp)).unwrap() - m.field_local(&(p - dp)).unwrap()) / (2.0 * h);
            for i in 0..3 {
                assert!(
                    (g[(i, j)] - col[i]).abs() < 1e-6 * g.norm(),
                    "G[{i}{j}] at {p}: {} vs {}",
                    g[(i, j)],
                    col[i]
                );
            }
        }
    }
}

#[test]
fn dipole_torque_and_force() {
    let m = CylinderMagnet::default();
    let s = m
        .field_and_gradient_local(&Point3::new(0.0, 0.0, 0.132))
        .unwrap();
    // A dipole along x on the axis feels a torque toward +z alignment and no force along x.
    let dipole = Vector3::new(1e-3, 0.0, 0.0);
    let torque = s.torque_on_dipole(&dipole);
    assert!((torque - Vector3::new(0.0, -1e-3 * s.b_t.z, 0.0)).norm() < 1e-15);
    // An aligned dipole is pulled toward the magnet: f = m ∂Bz/∂z < 0.
    let aligned = Vector3::new(0.0, 0.0, 1e-3);
    let force = s.force_on_dipole(&aligned);
    assert!((force.z - 1e-3 * s.gradient_t_per_m[(2, 2)]).abs() < 1e-15);
    assert!(force.z < 0.0 && force.x.abs() < 1e-12 && force.y.abs() < 1e-12);
}

fn outside_point() -> impl Strategy<Value = Point3<f64>> {
    (0.0..2.0 * PI, 0.0..0.3f64, -0.3..0.3f64)
        .prop_map(|(t, r, z)| Point3::new(r * t.cos(), r * t.sin(), z))
        .prop_filter("outside the magnet, clear of the edges", |p| {
            CylinderMagnet::default().surface_distance_m(p) > 0.005
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_2026), ..ProptestConfig::default() })]

    #[test]
    fn gradient_is_symmetric_and_traceless(p in outside_point()) {
        let s = CylinderMagnet::default().field_and_gradient_local(&p).unwrap();
        let g = s.gradient_t_per_m;
        let scale = g.norm();
        prop_assert!((g - g.transpose()).norm() < 1e-6 * scale, "curl at {}: {}", p, g);
        prop_assert!(g.trace().abs() < 1e-6 * scale, "div at {}: {}", p, g.trace());
    }

    #[test]
    fn field_is_invariant_under_rotation_about_the_magnet_axis(
        p in outside_point(), angle in -PI..PI
    ) {
        let m = CylinderMagnet::default();
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
        let b = m.field_local(&p).unwrap();
        let b_rot = m.field_local(&(rot * p)).unwrap();
        prop_assert!((rot * b - b_rot).norm() < 1e-12 * b.norm().max(1e-9));
    }

    #[test]
    fn world_frame_transform_is_consistent(
        p in outside_point(), ax in -1.0..1.0f64, ay in -1.0..1.0f64, az in -1.0..1.0f64,
        cx in -0.5..0.5f64, cy in -0.5..0.5f64, cz in -0.5..0.5f64,
    ) {
        prop_assume!(ax * ax + ay * ay + az * az > 0.01);
        let m = CylinderMagnet::default();
        let pose = pose_from_axis(Point3::new(cx, cy, cz), &Vector3::new(ax, ay, az)).unwrap();
        let world = pose * p;
        let local = m.field_and_gradient_local(&p).unwrap();
        let global = m.field_and_gradient(&pose, &world).unwrap();
        let r = pose.rotation.to_rotation_matrix();
        prop_assert!((global.b_t - r * local.b_t).norm() < 1e-12 * local.b_t.norm().max(1e-9));
        prop_assert!((pose.rotation * Vector3::z() - Vector3::new(ax, ay, az).normalize()).norm() < 1e-12);
    }
}
