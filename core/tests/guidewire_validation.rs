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

// ---- The tip in the magnet's non-uniform field (torque and body force, thesis eq. 2.46, 4.3.2).

/// The default tip's `E I` (N·m²) and `M A` (N/T), from its configuration (thesis 4.3.1).
fn stiffness_and_moment() -> (f64, f64) {
    let c = gateway_core::guidewire::GuidewireConfig::default();
    let d = c.diameter_mm * 1e-3;
    let e = 3.0 * c.shear_modulus_kpa * 1e3;
    let pi = std::f64::consts::PI;
    (
        e * pi * d.powi(4) / 64.0,
        c.magnetization_ka_per_m * 1e3 * pi * d * d / 4.0,
    )
}

/// An independent solve of the same physics: the rod's force and moment balance,
/// `θ' = m/EI`, `m' = −τ − t × F`, `F' = −f`, `τ = M A t × B(r)`, `f = M A G t`, with
/// `B(r) = b + G r`, integrated from the clamp by RK4 and shot on the three unknowns
/// `m(0), F(0)` to `m(L) = 0, F(L) = 0` by Newton's method. Plane (x along the undeformed tip,
/// y across). Returns θ_L.
fn balance_shooting(b: [f64; 2], g: [[f64; 2]; 2], length: f64, guess_theta: f64) -> f64 {
    let (ei, a) = stiffness_and_moment();
    let steps = 4000;
    let h = length / steps as f64;
    let rhs = |s: [f64; 6]| -> [f64; 6] {
        let (th, m, fx, fy, x, y) = (s[0], s[1], s[2], s[3], s[4], s[5]);
        let (t0, t1) = (th.cos(), th.sin());
        let bx = b[0] + g[0][0] * x + g[0][1] * y;
        let by = b[1] + g[1][0] * x + g[1][1] * y;
        let tau = a * (t0 * by - t1 * bx);
        let f = [
            a * (g[0][0] * t0 + g[0][1] * t1),
            a * (g[1][0] * t0 + g[1][1] * t1),
        ];
        [m / ei, -tau - (t0 * fy - t1 * fx), -f[0], -f[1], t0, t1]
    };
    let end = |u: [f64; 3]| -> [f64; 6] {
        let mut s = [0.0, u[0], u[1], u[2], 0.0, 0.0];
        for _ in 0..steps {
            let k1 = rhs(s);
            let k2 = rhs(std::array::from_fn(|i| s[i] + 0.5 * h * k1[i]));
            let k3 = rhs(std::array::from_fn(|i| s[i] + 0.5 * h * k2[i]));
            let k4 = rhs(std::array::from_fn(|i| s[i] + h * k3[i]));
            for i in 0..6 {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        s
    };
    let residual = |u: [f64; 3]| {
        let s = end(u);
        nalgebra::Vector3::new(s[1], s[2], s[3])
    };
    let bn = (b[0] * b[0] + b[1] * b[1]).sqrt();
    let phi = b[1].atan2(b[0]);
    let mut u = [
        a * bn * length * (phi - 0.5 * guess_theta).sin(),
        a * (g[0][0] * guess_theta.cos() + g[0][1] * guess_theta.sin()) * length,
        a * (g[1][0] * guess_theta.cos() + g[1][1] * guess_theta.sin()) * length,
    ];
    for _ in 0..40 {
        let r = residual(u);
        let scale = [a * bn * length, a * bn, a * bn];
        let mut jac = nalgebra::Matrix3::zeros();
        for j in 0..3 {
            let mut v = u;
            let du = 1e-7 * scale[j];
            v[j] += du;
            jac.set_column(j, &((residual(v) - r) / du));
        }
        let step = jac.lu().solve(&(-r)).expect("a regular Jacobian");
        for j in 0..3 {
            u[j] += step[j];
        }
        if step.iter().zip(scale).all(|(d, s)| d.abs() < 1e-12 * s) {
            break;
        }
    }
    end(u)[0]
}

/// The field and gradient at the tip's base (origin, tip along +x) of the default magnet at
/// `centre` with its moment along `axis`, in the plane z = 0, and the in-plane parts with y
/// toward the field's component across the tip.
fn planar_field(
    centre: [f64; 2],
    axis: [f64; 2],
) -> (gateway_core::magnet::FieldSample, [f64; 2], [[f64; 2]; 2]) {
    let magnet = CylinderMagnet::default();
    let pose = pose_from_axis(
        Point3::new(centre[0], centre[1], 0.0),
        &Vector3::new(axis[0], axis[1], 0.0),
    )
    .unwrap();
    let s = magnet.field_and_gradient(&pose, &Point3::origin()).unwrap();
    let sign = if s.b_t.y < 0.0 { -1.0 } else { 1.0 };
    let g = s.gradient_t_per_m;
    let b = [s.b_t.x, sign * s.b_t.y];
    let gp = [[g[(0, 0)], sign * g[(0, 1)]], [sign * g[(1, 0)], g[(1, 1)]]];
    (s, b, gp)
}

#[test]
fn the_tip_in_the_magnets_field_agrees_with_an_independent_force_and_moment_balance() {
    let wire = Guidewire::default();
    let along = Unit::new_normalize(Vector3::x());
    let mut worst: f64 = 0.0;
    let r = CylinderMagnet::default().radius_m();
    for d_over_r in [2.64, 3.0, 3.67] {
        for azimuth_deg in [60.0_f64, 90.0, 120.0] {
            for flip in [1.0, -1.0] {
                let az = azimuth_deg.to_radians();
                let d = d_over_r * r;
                let centre = [d * az.cos(), d * az.sin()];
                let axis = [flip * az.cos(), flip * az.sin()];
                let (sample, b, g) = planar_field(centre, axis);
                let (tip, _) = wire.solve_in_field(&along, &sample).unwrap();
                let reference = balance_shooting(b, g, wire.length_m(), tip.theta_l_rad);
                let err = (tip.theta_l_rad - reference).to_degrees().abs();
                worst = worst.max(err);
                assert!(
                    err < 0.3,
                    "d/R {d_over_r}, azimuth {azimuth_deg}°, flip {flip}: chain {:.3}°, balance {:.3}°",
                    tip.theta_l_rad.to_degrees(),
                    reference.to_degrees()
                );
            }
        }
    }
    println!("tip in the magnet's field: chain of {} links against the force and moment balance, worst {worst:.4}°",
        gateway_core::guidewire::LINKS);
}

#[test]
fn attraction_bends_the_tip_further_than_repulsion() {
    // Thesis 4.3.2 and Figure 4-10: the magnet at azimuth φ from the straight tip, at working
    // distance d; its moment toward the tip's base side pulls the tip toward it (attraction),
    // flipped it pushes the tip away (repulsion). The body force pulls toward the magnet in
    // both: it adds to the bend in attraction and takes from it in repulsion.
    let wire = Guidewire::default();
    let along = Unit::new_normalize(Vector3::x());
    let r = CylinderMagnet::default().radius_m();
    let mut rows = Vec::new();
    for d_over_r in [2.64, 3.0, 3.67] {
        for azimuth_deg in [60.0_f64, 90.0, 120.0] {
            let az = azimuth_deg.to_radians();
            let d = d_over_r * r;
            let centre = [d * az.cos(), d * az.sin()];
            // Attraction: the moment along the line from the tip's base to the magnet, so the
            // field at the base points at the magnet; repulsion: flipped.
            let attract = planar_field(centre, [az.cos(), az.sin()]).0;
            let repel = planar_field(centre, [-az.cos(), -az.sin()]).0;
            let (ta, na) = wire.solve_in_field(&along, &attract).unwrap();
            let (tr, nr) = wire.solve_in_field(&along, &repel).unwrap();
            // Attraction bends toward the magnet (+y), repulsion away.
            assert!(na.y > 0.0 && nr.y < 0.0, "d/R {d_over_r} az {azimuth_deg}");
            // At 90° the field at the base is across the tip both ways, so the uniform closed
            // form is the same for both and the force alone makes the difference.
            if azimuth_deg == 90.0 {
                assert!((ta.uniform_theta_l_rad - tr.uniform_theta_l_rad).abs() < 1e-9);
                assert!(ta.theta_l_rad > tr.theta_l_rad);
            }
            assert!(
                ta.theta_l_rad > ta.uniform_theta_l_rad,
                "force adds in attraction"
            );
            assert!(
                tr.theta_l_rad < tr.uniform_theta_l_rad,
                "force takes in repulsion"
            );
            rows.push((
                d_over_r,
                azimuth_deg,
                ta.theta_l_rad.to_degrees(),
                tr.theta_l_rad.to_degrees(),
                ta.uniform_theta_l_rad.to_degrees(),
                ta.force_to_torque,
                tr.force_to_torque,
            ));
        }
    }
    // Thesis 4.3.2: larger deflection with the magnet beyond 90° in attraction, before 90° in
    // repulsion.
    for row in rows.chunks(3) {
        let (at60, at90, at120) = (row[0], row[1], row[2]);
        assert!(at120.2 > at90.2 && at60.3 > at90.3, "{row:?}");
    }
    println!("d/R  azimuth  attraction  repulsion  uniform  force/torque (attr, rep)");
    for (d, az, a, rep, u, fa, fr) in &rows {
        println!("{d:4.2}  {az:5.0}°   {a:7.1}°   {rep:7.1}°  {u:6.1}°   {fa:.3}, {fr:.3}");
    }
}
