//! The steerable tip in the magnet's real, non-uniform field: magnetic torque **and** body force
//! (thesis eq. 2.4–2.6 and 2.46; section 4.3.2, Figure 4-10B).
//!
//! The closed form of the parent module holds for a uniform field. Near the magnet the field
//! varies over the tip, and a magnetized segment is pulled toward stronger field: the body force
//! `f = (M·∇)B` per unit volume. The thesis puts its share at 10–20 % of the torque at the
//! working distance, enough to make attraction bend the tip further than repulsion (the force
//! pulls toward the magnet in both modes: with the bend in attraction, against it in repulsion).
//!
//! The field is taken to first order around the base of the segment, `B(r) ≈ B₀ + G (r − r₀)`,
//! with `G_ij = ∂B_i/∂x_j` from [`crate::magnet::CylinderMagnet::field_and_gradient`]. Over a
//! 4 mm segment tens of millimetres from the magnet the second-order term is below a percent of
//! the first. The bend stays in the plane of the undeformed tip and the field across it (as in
//! the uniform case); the field and force components out of that plane are dropped.
//!
//! The tip is the energy minimum of a chain of [`LINKS`] rigid links clamped at the base,
//!
//! ```text
//! E(θ₁…θₙ) = Σ EI/(2hᵢ) (θᵢ − θᵢ₋₁)² − Σ h M A tᵢ·B(rᵢ),   θ₀ = 0,   h = L/n
//! ```
//!
//! (`tᵢ` the direction of link i and θᵢ its angle at its midpoint `rᵢ`, so `h₁ = h/2` from the
//! clamp and `hᵢ = h` after): the magnetic energy `−m·B` gives both the
//! torque `m × B` and the force `∇(m·B)` (thesis eq. 2.4–2.5), so one minimum carries both. It is
//! found by Newton's method with a backtracking line search from the uniform-field solution,
//! which selects the fundamental (stable) branch. Its validation (tests and
//! `core/tests/guidewire_validation.rs`): the uniform-field limit against the elliptic closed
//! form, and the non-uniform case against an independent solve of the rod's force and moment
//! balance (`m' = −τ − t × F`, `F' = −f`) by shooting.

use nalgebra::{DMatrix, DVector, Matrix2, Unit, Vector2, Vector3};

use super::{solve_normalized, Guidewire, GuidewireError};
use crate::magnet::FieldSample;

/// Links of the discretized tip: 64 (the uniform-field limit is then within 0.005° of the
/// closed form up to 80 mT; the error falls as 1/n²).
pub const LINKS: usize = 64;

/// The tip in a non-uniform field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForcedTip {
    /// Free-end angle θ_L, radians, toward the field's component across the undeformed tip.
    pub theta_l_rad: f64,
    /// Free end along the undeformed tip, m.
    pub tip_x_m: f64,
    /// Free end across it (toward the field), m.
    pub tip_y_m: f64,
    /// The same tip without the body force (the torque of the field at the base alone, the
    /// closed form): θ_L, radians.
    pub uniform_theta_l_rad: f64,
    /// The body force's moment about the base over the torque's, at the solution.
    pub force_to_torque: f64,
}

/// The field in the bending plane: basis (t₀, n), in-plane field and gradient.
#[derive(Debug, Clone, Copy)]
struct Plane {
    b: Vector2<f64>,
    g: Matrix2<f64>,
}

impl Guidewire {
    /// The tip whose undeformed direction is `direction`, in the field `field` sampled at its
    /// base (world frame): its free-end angle and position in the bending plane, whose
    /// across-direction is also returned (unit, world frame).
    pub fn solve_in_field(
        &self,
        direction: &Unit<Vector3<f64>>,
        field: &FieldSample,
    ) -> Result<(ForcedTip, Unit<Vector3<f64>>), GuidewireError> {
        let t0 = direction.into_inner();
        let b = field.b_t;
        let g = field.gradient_t_per_m;
        if !(t0.iter().all(|c| c.is_finite()) && t0.norm() > 0.0) {
            return Err(GuidewireError::BadDirection);
        }
        if !(b.iter().chain(g.iter()).all(|c| c.is_finite())) {
            return Err(GuidewireError::BadField(b.norm()));
        }
        let across = b - b.dot(&t0) * t0;
        let n = Unit::try_new(across, 1e-12 * b.norm().max(1e-300))
            .unwrap_or_else(|| Unit::new_normalize(super::any_perpendicular(&t0)));
        let nv = n.into_inner();
        // The gradient is symmetric for a curl-free field; its projection keeps that.
        let gs = 0.5 * (g + g.transpose());
        let plane = Plane {
            b: Vector2::new(b.dot(&t0), b.dot(&nv)),
            g: Matrix2::new(
                t0.dot(&(gs * t0)),
                t0.dot(&(gs * nv)),
                nv.dot(&(gs * t0)),
                nv.dot(&(gs * nv)),
            ),
        };
        let tip = self.solve_plane(&plane)?;
        Ok((tip, n))
    }

    /// `M A` (N/T): magnetic moment per unit length.
    fn moment_per_length(&self) -> f64 {
        self.magnetization_a_per_m * std::f64::consts::PI * self.diameter_m.powi(2) / 4.0
    }

    /// `E I` (N·m²).
    fn bending_stiffness(&self) -> f64 {
        self.youngs_modulus_pa() * std::f64::consts::PI * self.diameter_m.powi(4) / 64.0
    }

    fn solve_plane(&self, p: &Plane) -> Result<ForcedTip, GuidewireError> {
        let chain = Chain {
            n: LINKS,
            h: self.length_m / LINKS as f64,
            ei: self.bending_stiffness(),
            a: self.moment_per_length(),
            b: p.b,
            g: p.g,
        };
        // Start from the closed form of the field at the base, shaped like the uniform-moment
        // cantilever (θ(s) ∝ 1 − (1 − s/L)²).
        let b_norm = p.b.norm();
        let phi = p.b.y.atan2(p.b.x);
        let (uniform, _, _) = solve_normalized(self.normalized_field(b_norm), phi)?;
        let mut theta = DVector::from_fn(LINKS, |i, _| {
            let s = (i as f64 + 1.0) / LINKS as f64;
            uniform * (1.0 - (1.0 - s).powi(2))
        });
        chain.minimize(&mut theta);
        let (x, y) = chain.end(&theta);
        Ok(ForcedTip {
            theta_l_rad: theta[LINKS - 1],
            tip_x_m: x,
            tip_y_m: y,
            uniform_theta_l_rad: uniform,
            force_to_torque: chain.force_to_torque(&theta),
        })
    }
}

/// The discretized tip.
struct Chain {
    n: usize,
    h: f64,
    ei: f64,
    a: f64,
    b: Vector2<f64>,
    g: Matrix2<f64>,
}

fn dir(theta: f64) -> Vector2<f64> {
    Vector2::new(theta.cos(), theta.sin())
}

fn perp(theta: f64) -> Vector2<f64> {
    Vector2::new(-theta.sin(), theta.cos())
}

impl Chain {
    /// Link midpoints relative to the base.
    fn midpoints(&self, theta: &DVector<f64>) -> Vec<Vector2<f64>> {
        let mut r = Vector2::zeros();
        theta
            .iter()
            .map(|&t| {
                let m = r + 0.5 * self.h * dir(t);
                r += self.h * dir(t);
                m
            })
            .collect()
    }

    fn end(&self, theta: &DVector<f64>) -> (f64, f64) {
        let r = theta
            .iter()
            .fold(Vector2::zeros(), |r, &t| r + self.h * dir(t));
        (r.x, r.y)
    }

    fn energy(&self, theta: &DVector<f64>) -> f64 {
        let mid = self.midpoints(theta);
        let mut e = 0.0;
        let mut prev = 0.0;
        for (i, &t) in theta.iter().enumerate() {
            // The first link's angle sits half a link from the clamp: twice the stiffness.
            let span = if i == 0 { 0.5 * self.h } else { self.h };
            e += self.ei / (2.0 * span) * (t - prev).powi(2);
            e -= self.h * self.a * dir(t).dot(&(self.b + self.g * mid[i]));
            prev = t;
        }
        e
    }

    fn gradient(&self, theta: &DVector<f64>) -> DVector<f64> {
        let mid = self.midpoints(theta);
        let n = self.n;
        // Σ_{i>k} t_i, from the free end.
        let mut after = vec![Vector2::zeros(); n + 1];
        for k in (0..n).rev() {
            after[k] = after[k + 1] + dir(theta[k]);
        }
        let gt = self.g.transpose();
        DVector::from_fn(n, |k, _| {
            let mut bend = if k == 0 {
                2.0 * theta[0]
            } else {
                theta[k] - theta[k - 1]
            };
            if k + 1 < n {
                bend -= theta[k + 1] - theta[k];
            }
            let tp = perp(theta[k]);
            let field = tp.dot(&(self.b + self.g * mid[k]));
            let lever = self.h * tp.dot(&(gt * (after[k + 1] + 0.5 * dir(theta[k]))));
            self.ei / self.h * bend - self.h * self.a * (field + lever)
        })
    }

    /// Newton's method with a backtracking line search on the energy; a steepest-descent step
    /// where the Hessian is not positive definite.
    fn minimize(&self, theta: &mut DVector<f64>) {
        let n = self.n;
        let scale = self.ei / self.h; // the gradient's natural size
        for _ in 0..100 {
            let g = self.gradient(theta);
            if g.amax() < 1e-13 * scale {
                return;
            }
            let eps = 1e-7;
            let mut hess = DMatrix::zeros(n, n);
            for j in 0..n {
                let mut t = theta.clone();
                t[j] += eps;
                let gj = (self.gradient(&t) - &g) / eps;
                hess.set_column(j, &gj);
            }
            let hess = 0.5 * (&hess + hess.transpose());
            let step = match hess.clone().cholesky() {
                Some(c) => -c.solve(&g),
                None => -&g / scale,
            };
            let e0 = self.energy(theta);
            let mut alpha = 1.0;
            let mut moved = false;
            while alpha > 1e-6 {
                let trial = &*theta + alpha * &step;
                if self.energy(&trial) <= e0 {
                    *theta = trial;
                    moved = true;
                    break;
                }
                alpha *= 0.5;
            }
            if !moved || step.amax() * alpha < 1e-14 {
                return;
            }
        }
    }

    /// The body force's moment about the base over the field torque's, summed over the links.
    fn force_to_torque(&self, theta: &DVector<f64>) -> f64 {
        let mid = self.midpoints(theta);
        let (mut torque, mut force) = (0.0, 0.0);
        for (i, &t) in theta.iter().enumerate() {
            let d = dir(t);
            let b = self.b + self.g * mid[i];
            torque += self.h * self.a * (d.x * b.y - d.y * b.x);
            let f = self.h * self.a * (self.g.transpose() * d);
            force += mid[i].x * f.y - mid[i].y * f.x;
        }
        if torque.abs() > 0.0 {
            (force / torque).abs()
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn uniform(b_t: f64, phi: f64) -> FieldSample {
        FieldSample {
            b_t: Vector3::new(b_t * phi.cos(), b_t * phi.sin(), 0.0),
            gradient_t_per_m: Matrix3::zeros(),
        }
    }

    #[test]
    fn in_a_uniform_field_the_chain_is_the_closed_form() {
        let wire = Guidewire::default();
        let x = Unit::new_normalize(Vector3::x());
        let mut worst: f64 = 0.0;
        for b_mt in [10.0, 30.0, 50.0, 80.0] {
            for phi_deg in [30.0, 60.0, 90.0, 120.0, 150.0] {
                let phi = f64::to_radians(phi_deg);
                let (tip, n) = wire.solve_in_field(&x, &uniform(b_mt * 1e-3, phi)).unwrap();
                let closed = wire.solve(b_mt * 1e-3, phi).unwrap();
                worst = worst.max((tip.theta_l_rad - closed.theta_l_rad).abs());
                assert!((n.y - 1.0).abs() < 1e-12);
                assert!(
                    (tip.tip_y_m - closed.tip_y_m).abs() < 0.01 * wire.length_m(),
                    "{b_mt} mT {phi_deg}°"
                );
                assert_eq!(tip.force_to_torque, 0.0);
            }
        }
        assert!(
            worst.to_degrees() < 0.02,
            "worst {:.4}°",
            worst.to_degrees()
        );
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let wire = Guidewire::default();
        let x = Unit::new_normalize(Vector3::x());
        let mut bad = uniform(0.05, 1.0);
        bad.gradient_t_per_m[(0, 1)] = f64::NAN;
        assert!(wire.solve_in_field(&x, &bad).is_err());
        let zero = Unit::new_unchecked(Vector3::zeros());
        assert!(wire.solve_in_field(&zero, &uniform(0.05, 1.0)).is_err());
        // No field: straight.
        let (tip, _) = wire.solve_in_field(&x, &uniform(0.0, 1.0)).unwrap();
        assert_eq!(tip.theta_l_rad, 0.0);
    }
}
