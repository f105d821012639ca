//! The magnetic guidewire's steerable tip: the hard-magnetic elastica of thesis section 2.4.3.
//!
//! A straight, axially magnetized slender beam of length L, clamped at s = 0, under a uniform
//! field **B** at angle φ to its undeformed axis obeys (eq. 2.70)
//!
//! ```text
//! (EI/A) θ''(s) + M B sin(φ − θ) = 0,   θ(0) = 0,   θ'(L) = 0
//! ```
//!
//! whose first integral gives the dimensionless relation (eq. 2.75–2.77)
//!
//! ```text
//! N ≡ M B A L² / (E I) = ½ ξ²(φ, θ_L),   ξ = ∫₀^{θ_L} (cos(φ−θ_L) − cos(φ−θ))^{-1/2} dθ
//! ```
//!
//! and the free-end position (eq. 2.80–2.82) `δx/L = X/ξ`, `δy/L = Y/ξ`.
//!
//! The integrals have an inverse-square-root singularity at θ = θ_L. With ψ = φ − θ and the
//! substitution `cos(ψ/2) = k sin α`, `k = cos((φ − θ_L)/2)`, they become elliptic integrals
//! without singularity:
//!
//! ```text
//! ξ = √2 [K(k) − F(α₀, k)],   sin α₀ = cos(φ/2) / k
//! X = √2 [cos φ (ΔF − 2ΔE) + 2k sin φ cos α₀]
//! Y = √2 [sin φ (ΔF − 2ΔE) − 2k cos φ cos α₀]
//! ```
//!
//! where `ΔF = K − F(α₀)` and `ΔE = E(k) − E(α₀)`, evaluated without cancellation through the
//! addition theorem `K − F(α₀) = F(β)`, `E(k) − E(α₀) = E(β) − k² sin α₀ sin β`, `tan α₀ tan β = 1/k'`
//! (DLMF 19.11). `N(θ_L)` increases monotonically from 0 (θ_L = 0) to ∞ (θ_L → φ), so θ_L is found
//! by bisection to 1e-15 rad. At φ = 180° exactly, `N(0⁺) = π²/4` (the buckling load): below it the
//! straight tip is the only solution; above it the bent branch is returned.
//!
//! Stiffness: E = 3G (incompressible neo-Hookean, thesis 2.5), I = πD⁴/64, A = πD²/4 (thesis 3.2).
//! This closed form neglects field gradients. [`predict_tip`] does not: at the working distance
//! the magnetic body force contributes 10–20 % of the torque (thesis 4.3.2), and it solves the
//! tip in the magnet's field to first order, torque and force ([`forced`]).

use nalgebra::{Isometry3, Point3, Unit, Vector3};
use serde::Deserialize;
use std::f64::consts::{FRAC_PI_2, PI};

use crate::elliptic::{ellip_e, ellip_f};
use crate::magnet::{CylinderMagnet, MagnetError};

/// Errors of the guidewire model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GuidewireError {
    /// A parameter is not a positive finite number.
    #[error("guidewire {field} must be a positive finite number, got {value}")]
    BadParameter { field: &'static str, value: f64 },
    /// The field strength is negative or not finite.
    #[error("field strength must be finite and ≥ 0, got {0} T")]
    BadField(f64),
    /// The field angle is outside [−180°, 180°] or not finite.
    #[error("field angle must be within [-180°, 180°], got {0}°")]
    BadAngle(f64),
    /// The tip direction is zero or not finite.
    #[error("tip direction must be a non-zero finite vector")]
    BadDirection,
    /// The field could not be evaluated at the tip.
    #[error(transparent)]
    Magnet(#[from] MagnetError),
}

/// The steerable tip as written in configuration (millimetres, kA/m, kPa).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuidewireConfig {
    /// Outer diameter in millimetres. Default 0.4 mm (thesis 4.3.1: 400 µm OD).
    pub diameter_mm: f64,
    /// Length of the deflecting segment in millimetres. Default 4 mm: the soft end segment L₂,
    /// TPU + NdFeB without the nitinol core, whose modulus is the composite's (thesis 4.3.1).
    pub length_mm: f64,
    /// Remanent magnetization of the jacket in kA/m. Default 128 kA/m (thesis 4.3.1).
    pub magnetization_ka_per_m: f64,
    /// Shear modulus of the jacket in kPa. Default 1210 kPa (thesis 4.3.1, Figure 4-9A).
    pub shear_modulus_kpa: f64,
}

impl Default for GuidewireConfig {
    fn default() -> Self {
        Self {
            diameter_mm: 0.4,
            length_mm: 4.0,
            magnetization_ka_per_m: 128.0,
            shear_modulus_kpa: 1210.0,
        }
    }
}

/// A validated steerable tip (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guidewire {
    diameter_m: f64,
    length_m: f64,
    magnetization_a_per_m: f64,
    shear_modulus_pa: f64,
}

impl TryFrom<&GuidewireConfig> for Guidewire {
    type Error = GuidewireError;

    fn try_from(c: &GuidewireConfig) -> Result<Self, Self::Error> {
        let g = Guidewire {
            diameter_m: c.diameter_mm * 1e-3,
            length_m: c.length_mm * 1e-3,
            magnetization_a_per_m: c.magnetization_ka_per_m * 1e3,
            shear_modulus_pa: c.shear_modulus_kpa * 1e3,
        };
        for (field, value) in [
            ("diameter", g.diameter_m),
            ("length", g.length_m),
            ("magnetization", g.magnetization_a_per_m),
            ("shear modulus", g.shear_modulus_pa),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(GuidewireError::BadParameter { field, value });
            }
        }
        Ok(g)
    }
}

impl Default for Guidewire {
    fn default() -> Self {
        Guidewire::try_from(&GuidewireConfig::default()).expect("defaults are valid")
    }
}

/// Solution of the elastica for one field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipSolution {
    /// Free-end angle θ_L in radians, with the sign of φ.
    pub theta_l_rad: f64,
    /// Free-end position along the undeformed axis, δx, in metres.
    pub tip_x_m: f64,
    /// Free-end position across it, toward the field, δy, in metres.
    pub tip_y_m: f64,
    /// The normalized field M·B·A·L²/(E·I).
    pub normalized_field: f64,
}

impl Guidewire {
    /// Length L of the deflecting segment in metres.
    pub fn length_m(&self) -> f64 {
        self.length_m
    }

    /// Young's modulus E = 3G (incompressible neo-Hookean), in pascals.
    pub fn youngs_modulus_pa(&self) -> f64 {
        3.0 * self.shear_modulus_pa
    }

    /// Normalized field `N = M B A L² / (E I)` for a field strength `b_t` (tesla); with a circular
    /// section this is `16 M B L² / (E D²)` (thesis 3.2).
    pub fn normalized_field(&self, b_t: f64) -> f64 {
        let d = self.diameter_m;
        let area = PI * d * d / 4.0;
        let inertia = PI * d.powi(4) / 64.0;
        self.magnetization_a_per_m * b_t * area * self.length_m.powi(2)
            / (self.youngs_modulus_pa() * inertia)
    }

    /// Tip deflection under a uniform field of strength `b_t` at angle `phi_rad` to the undeformed
    /// tip (eq. 2.77, 2.82).
    pub fn solve(&self, b_t: f64, phi_rad: f64) -> Result<TipSolution, GuidewireError> {
        if !(b_t.is_finite() && b_t >= 0.0) {
            return Err(GuidewireError::BadField(b_t));
        }
        let n = self.normalized_field(b_t);
        let (theta, x, y) = solve_normalized(n, phi_rad)?;
        Ok(TipSolution {
            theta_l_rad: theta,
            tip_x_m: x * self.length_m,
            tip_y_m: y * self.length_m,
            normalized_field: n,
        })
    }
}

/// `ΔF`, `ΔE` and `2k cos α₀` for the elastica at `(φ, θ_L)`, `0 ≤ θ_L < φ ≤ π`.
fn elastica_terms(phi: f64, theta_l: f64) -> (f64, f64, f64) {
    let u = phi - theta_l; // angle between field and free end, in (0, φ]
    let k = (u / 2.0).cos();
    let k_comp = (u / 2.0).sin(); // k' = √(1 − k²), computed without cancellation
    let c = (phi / 2.0).cos();
    // k² − cos²(φ/2) = sin(θ_L/2) sin((φ+u)/2) ≥ 0
    let rest = ((theta_l / 2.0).sin() * ((phi + u) / 2.0).sin())
        .max(0.0)
        .sqrt();
    // sin α₀ = c/k, cos α₀ = rest/k; tan β = 1/(k' tan α₀) = rest / (k' c)
    let (sin_a0, cos_a0) = if k > 0.0 {
        (c / k, rest / k)
    } else {
        (1.0, 0.0)
    };
    let beta = rest.atan2(k_comp * c);
    let delta_f = ellip_f(beta, k);
    let delta_e = ellip_e(beta, k) - k * k * sin_a0 * beta.sin();
    (delta_f, delta_e, 2.0 * k * cos_a0)
}

/// `N(θ_L) = ½ ξ² = ΔF²` (eq. 2.77 with ξ = √2 ΔF).
fn normalized_field_at(phi: f64, theta_l: f64) -> f64 {
    let (delta_f, _, _) = elastica_terms(phi, theta_l);
    delta_f * delta_f
}

/// Solve eq. 2.77 for θ_L given the normalized field `n ≥ 0` and angle `phi_rad ∈ [−π, π]`;
/// returns `(θ_L, δx/L, δy/L)`.
pub fn solve_normalized(n: f64, phi_rad: f64) -> Result<(f64, f64, f64), GuidewireError> {
    if !(n.is_finite() && n >= 0.0) {
        return Err(GuidewireError::BadField(n));
    }
    if !(phi_rad.is_finite() && phi_rad.abs() <= PI + 1e-12) {
        return Err(GuidewireError::BadAngle(phi_rad.to_degrees()));
    }
    let sign = if phi_rad < 0.0 { -1.0 } else { 1.0 };
    let phi = phi_rad.abs().min(PI);
    if n == 0.0 || phi == 0.0 {
        return Ok((0.0, 1.0, 0.0));
    }
    // N(θ_L) rises from N(0⁺) (0, or π²/4 at φ = π) to ∞ as θ_L → φ.
    let n_at_zero = if phi >= PI {
        BUCKLING_NORMALIZED_FIELD
    } else {
        0.0
    };
    if n <= n_at_zero {
        return Ok((0.0, 1.0, 0.0));
    }
    let (mut lo, mut hi) = (0.0_f64, phi);
    while hi - lo > 1e-15 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if normalized_field_at(phi, mid) < n {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let theta = 0.5 * (lo + hi);
    let (delta_f, delta_e, two_k_cos_a0) = elastica_terms(phi, theta);
    let (sin_phi, cos_phi) = phi.sin_cos();
    let common = delta_f - 2.0 * delta_e;
    let x = (cos_phi * common + sin_phi * two_k_cos_a0) / delta_f;
    let y = (sin_phi * common - cos_phi * two_k_cos_a0) / delta_f;
    Ok((sign * theta, x, sign * y))
}

/// Where the undeformed steerable segment is: its base (the clamped end) and its direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipPose {
    /// Base of the steerable segment, world frame, metres.
    pub base_m: Point3<f64>,
    /// Direction of the undeformed segment, world frame.
    pub direction: Unit<Vector3<f64>>,
}

/// Full prediction for a magnet pose and a tip pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipPrediction {
    /// Field at the base of the steerable segment (tesla, world frame).
    pub field_t: Vector3<f64>,
    /// Angle φ between the undeformed tip and the field, radians in [0, π].
    pub phi_rad: f64,
    /// The elastica solution: torque and body force in the field to first order
    /// ([`forced`]).
    pub solution: TipSolution,
    /// θ_L of the uniform-field closed form (the field at the base alone, no body force), for
    /// comparison.
    pub uniform_theta_l_rad: f64,
    /// The body force's moment about the base over the torque's.
    pub force_to_torque: f64,
    /// Free-end position, world frame, metres.
    pub tip_m: Point3<f64>,
    /// Free-end tangent, world frame.
    pub tip_direction: Unit<Vector3<f64>>,
}

/// Magnet pose + tip pose → field and gradient at the tip's base → θ_L and the free end in the
/// world, with the magnetic torque and the body force ([`forced`]); the bending plane is the one
/// spanned by the tip direction and the field.
pub fn predict_tip(
    magnet: &CylinderMagnet,
    magnet_pose: &Isometry3<f64>,
    wire: &Guidewire,
    tip: &TipPose,
) -> Result<TipPrediction, GuidewireError> {
    let t = tip.direction.into_inner();
    if !t.iter().all(|c| c.is_finite()) {
        return Err(GuidewireError::BadDirection);
    }
    let sample = magnet.field_and_gradient(magnet_pose, &tip.base_m)?;
    let b = sample.b_t;
    let phi = (b - b.dot(&t) * t).norm().atan2(b.dot(&t));
    let (forced, n) = wire.solve_in_field(&tip.direction, &sample)?;
    let n = n.into_inner();
    let solution = TipSolution {
        theta_l_rad: forced.theta_l_rad,
        tip_x_m: forced.tip_x_m,
        tip_y_m: forced.tip_y_m,
        normalized_field: wire.normalized_field(b.norm()),
    };
    let tip_m = tip.base_m + solution.tip_x_m * t + solution.tip_y_m * n;
    let (s, c) = solution.theta_l_rad.sin_cos();
    let tip_direction = Unit::new_normalize(c * t + s * n);
    Ok(TipPrediction {
        field_t: b,
        phi_rad: phi,
        solution,
        uniform_theta_l_rad: forced.uniform_theta_l_rad,
        force_to_torque: forced.force_to_torque,
        tip_m,
        tip_direction,
    })
}

fn any_perpendicular(t: &Vector3<f64>) -> Vector3<f64> {
    let helper = if t.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    t.cross(&helper)
}

/// The shooting reference used by the tests and the docs' validation table: integrate eq. 2.70 in
/// normalized arc length `σ = s/L` (`θ'' = −N sin(φ − θ)`, `θ(0) = 0`, `θ'(0) = c`) with classical
/// RK4, independent of the elliptic closed form. The first turning point (where θ' first reaches
/// zero) moves monotonically from σ = 0 to σ = ∞ as `c` grows from 0 to the separatrix, so `c` is
/// found by bisection on "θ' stays positive on [0, 1)", which selects the fundamental (stable,
/// monotonically bending) solution with `θ'(1) = 0`. Returns `(θ_L, δx/L, δy/L)`.
pub fn shooting_reference(n: f64, phi: f64, steps: usize) -> (f64, f64, f64) {
    // Returns the end state and whether θ' stayed positive over the whole length.
    let integrate = |c: f64| -> ([f64; 4], bool) {
        let h = 1.0 / steps as f64;
        let f = |s: [f64; 4]| [s[1], -n * (phi - s[0]).sin(), s[0].cos(), s[0].sin()];
        let mut s = [0.0, c, 0.0, 0.0]; // θ, θ', x, y
        for _ in 0..steps {
            let k1 = f(s);
            let k2 = f(std::array::from_fn(|i| s[i] + 0.5 * h * k1[i]));
            let k3 = f(std::array::from_fn(|i| s[i] + 0.5 * h * k2[i]));
            let k4 = f(std::array::from_fn(|i| s[i] + h * k3[i]));
            for i in 0..4 {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            if s[1] <= 0.0 {
                return (s, false);
            }
        }
        (s, true)
    };
    // Above c = 2√N the motion passes the separatrix, so θ' never vanishes.
    let (mut lo, mut hi) = (0.0, 2.0 * n.sqrt() + 1e-9);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if integrate(mid).1 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let (s, _) = integrate(hi);
    (s[0], s[2], s[3])
}

/// Linear small-deflection limit: `θ_L ≈ (N/2) sin φ`, `δy/L ≈ (N/3) sin φ` (the beam under a
/// uniform distributed moment `M B A sin φ`).
pub fn linear_limit(n: f64, phi: f64) -> (f64, f64) {
    (0.5 * n * phi.sin(), n * phi.sin() / 3.0)
}

pub mod forced;
pub use forced::{ForcedTip, LINKS};

/// The buckling threshold at φ = 180°: `N = π²/4` (`K(0) = π/2` in eq. 2.77).
pub const BUCKLING_NORMALIZED_FIELD: f64 = FRAC_PI_2 * FRAC_PI_2;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_the_thesis_guidewire() {
        let g = Guidewire::default();
        // M·B at 80 mT is the thesis' torque density 10.24 kN/m² (section 4.3.2).
        assert!((g.magnetization_a_per_m * 0.08 - 10_240.0).abs() < 1e-9);
        assert!((g.youngs_modulus_pa() - 3.63e6).abs() < 1e-6);
        let bad = GuidewireConfig {
            length_mm: -1.0,
            ..GuidewireConfig::default()
        };
        assert!(Guidewire::try_from(&bad).is_err());
    }

    #[test]
    fn zero_field_and_aligned_field_leave_the_tip_straight() {
        assert_eq!(solve_normalized(0.0, 1.0).unwrap(), (0.0, 1.0, 0.0));
        assert_eq!(solve_normalized(5.0, 0.0).unwrap(), (0.0, 1.0, 0.0));
    }

    #[test]
    fn antiparallel_field_buckles_only_above_pi_squared_over_four() {
        let (below, _, _) = solve_normalized(BUCKLING_NORMALIZED_FIELD * 0.99, PI).unwrap();
        let (above, _, _) = solve_normalized(BUCKLING_NORMALIZED_FIELD * 1.5, PI).unwrap();
        assert_eq!(below, 0.0);
        assert!(above > 0.5, "{above}");
    }

    #[test]
    fn negative_angle_mirrors() {
        let (tp, xp, yp) = solve_normalized(3.0, 1.2).unwrap();
        let (tn, xn, yn) = solve_normalized(3.0, -1.2).unwrap();
        assert_eq!((tp, xp, yp), (-tn, xn, -yn));
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(solve_normalized(f64::NAN, 1.0).is_err());
        assert!(solve_normalized(1.0, 4.0).is_err());
        assert!(Guidewire::default().solve(-0.1, 1.0).is_err());
    }
}
