//! The actuating magnet: exact field and field gradient of an axially magnetized cylinder.
//!
//! The field is the exact magnetostatic solution of a uniformly, axially magnetized cylinder
//! (radius `a`, half-height `b`, remanence `B_re`) in the elliptic-integral form of Derby & Olbert,
//! "Cylindrical magnets and ideal solenoids", Am. J. Phys. 78, 229 (2010), eq. 7 and 8:
//!
//! ```text
//! z± = z ± b,  α± = a / √(z±² + (ρ+a)²),  β± = z± / √(z±² + (ρ+a)²),
//! γ = (a−ρ)/(a+ρ),  k± = √((z±² + (a−ρ)²) / (z±² + (a+ρ)²)),  B₀ = B_re / π
//! B_ρ = B₀ [α₊ cel(k₊, 1, 1, −1) − α₋ cel(k₋, 1, 1, −1)]
//! B_z = B₀ a/(a+ρ) [β₊ cel(k₊, γ², 1, γ) − β₋ cel(k₋, γ², 1, γ)]
//! ```
//!
//! On the axis this reduces to thesis eq. 4.4 (and eq. 4.3, `B(p) = B_re F(p/R)`). It is valid
//! at every point outside the magnet; points inside or on it are rejected with
//! [`MagnetError::InsideMagnet`] because the guidewire can never be there.
//!
//! The gradient `G_ij = ∂B_i/∂x_j` is assembled in Cartesian coordinates from the four
//! cylindrical derivatives `∂B_ρ/∂ρ, ∂B_ρ/∂z, ∂B_z/∂ρ, ∂B_z/∂z`, each a central difference of the
//! exact field with step `h = 1e-5 R` (truncation ≈ h²/6 ≈ 2e-11 relative, rounding ≈ ε/h ≈ 1e-11).
//! No Maxwell identity is imposed, so the symmetry (curl-free) and zero trace (divergence-free) of
//! the result are genuine checks of the field, which the tests make.
//!
//! Frames: the *magnet frame* has its origin at the magnet's centre and its +z axis along the
//! magnetization (south → north). A magnet pose is an [`Isometry3`] from the magnet frame to the
//! world. Everything is SI: metres, tesla, A·m².

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use serde::Deserialize;
use std::f64::consts::PI;

use crate::elliptic::cel;

/// Vacuum permeability μ₀ in T·m/A (CODATA 2018: 1.25663706212e-6).
pub const MU_0: f64 = 1.256_637_062_12e-6;

/// Relative step of the central differences that give the gradient (see the module docs).
const GRADIENT_STEP: f64 = 1e-5;

/// Errors of the magnet model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MagnetError {
    /// The field was asked for inside the magnet or on its surface.
    #[error("point ({x:.4}, {y:.4}, {z:.4}) m (magnet frame) is inside or on the magnet")]
    InsideMagnet { x: f64, y: f64, z: f64 },
    /// A coordinate or parameter was NaN or infinite.
    #[error("non-finite input to the magnet model")]
    NonFinite,
    /// A configured dimension or remanence is not a positive finite number.
    #[error("magnet {field} must be a positive finite number, got {value}")]
    BadParameter { field: &'static str, value: f64 },
    /// The requested on-axis field is outside what the magnet produces outside itself.
    #[error("an on-axis field of {requested_t} T is not reachable outside the magnet (surface field {surface_t} T)")]
    FieldNotReachable { requested_t: f64, surface_t: f64 },
}

/// Magnet description as written in configuration (millimetres, tesla).
///
/// The defaults are the thesis' N52 magnet, D = H = 100 mm, B_re = 1.45 T (section 4.3.6,
/// Figure 4-12).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CylinderMagnetConfig {
    /// Diameter in millimetres. Default 100 mm (thesis 4.3.6).
    pub diameter_mm: f64,
    /// Height (thickness along the magnetization) in millimetres. Default 100 mm (thesis 4.3.6).
    pub height_mm: f64,
    /// Remanence B_re in tesla. Default 1.45 T (N52 grade, thesis Figure 4-12).
    pub remanence_t: f64,
}

impl Default for CylinderMagnetConfig {
    fn default() -> Self {
        Self {
            diameter_mm: 100.0,
            height_mm: 100.0,
            remanence_t: 1.45,
        }
    }
}

/// A validated, axially magnetized cylindrical permanent magnet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CylinderMagnet {
    radius_m: f64,
    half_height_m: f64,
    remanence_t: f64,
}

impl TryFrom<&CylinderMagnetConfig> for CylinderMagnet {
    type Error = MagnetError;

    fn try_from(c: &CylinderMagnetConfig) -> Result<Self, Self::Error> {
        CylinderMagnet::new(c.diameter_mm / 2000.0, c.height_mm / 2000.0, c.remanence_t)
    }
}

impl Default for CylinderMagnet {
    fn default() -> Self {
        Self {
            radius_m: 0.05,
            half_height_m: 0.05,
            remanence_t: 1.45,
        }
    }
}

/// Field and gradient at one point, in whichever frame the point was given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldSample {
    /// Flux density **B** in tesla.
    pub b_t: Vector3<f64>,
    /// Gradient `G_ij = ∂B_i/∂x_j` in tesla per metre.
    pub gradient_t_per_m: Matrix3<f64>,
}

impl FieldSample {
    /// Torque on a point dipole `m` (A·m²): `τ = m × B` (thesis eq. 2.5), in N·m.
    pub fn torque_on_dipole(&self, moment: &Vector3<f64>) -> Vector3<f64> {
        moment.cross(&self.b_t)
    }

    /// Force on a point dipole `m` (A·m²): `f = ∇(m·B) = (∇B)ᵀ m` (thesis eq. 2.4; equal to
    /// `(m·∇)B` because the field is curl-free), in newtons.
    pub fn force_on_dipole(&self, moment: &Vector3<f64>) -> Vector3<f64> {
        self.gradient_t_per_m.transpose() * moment
    }
}

impl CylinderMagnet {
    /// A magnet of the given radius and half-height (metres) and remanence (tesla).
    pub fn new(radius_m: f64, half_height_m: f64, remanence_t: f64) -> Result<Self, MagnetError> {
        for (field, value) in [
            ("radius", radius_m),
            ("half-height", half_height_m),
            ("remanence", remanence_t),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(MagnetError::BadParameter { field, value });
            }
        }
        Ok(Self {
            radius_m,
            half_height_m,
            remanence_t,
        })
    }

    /// Radius R in metres.
    pub fn radius_m(&self) -> f64 {
        self.radius_m
    }

    /// Half of the height (thickness) in metres.
    pub fn half_height_m(&self) -> f64 {
        self.half_height_m
    }

    /// Remanence B_re in tesla.
    pub fn remanence_t(&self) -> f64 {
        self.remanence_t
    }

    /// Magnitude of the magnetic moment, `|m| = (B_re/μ₀) π R² H`, in A·m².
    pub fn moment_a_m2(&self) -> f64 {
        self.remanence_t / MU_0 * PI * self.radius_m.powi(2) * 2.0 * self.half_height_m
    }

    /// On-axis field at distance `d` from the centre (`d > H/2`), closed form. For D = H this is
    /// thesis eq. 4.4: `B = B_re/2 ((d/R+1)/√((d/R+1)²+1) − (d/R−1)/√((d/R−1)²+1))`.
    pub fn on_axis_field_t(&self, d_m: f64) -> f64 {
        let (a, b) = (self.radius_m, self.half_height_m);
        let (zp, zm) = (d_m + b, d_m - b);
        self.remanence_t / 2.0 * (zp / (zp * zp + a * a).sqrt() - zm / (zm * zm + a * a).sqrt())
    }

    /// The on-axis distance from the centre at which the field equals `b_t` (the inverse of
    /// [`Self::on_axis_field_t`], monotonic beyond the pole face), by bisection to 1e-12 m.
    pub fn working_distance_m(&self, b_t: f64) -> Result<f64, MagnetError> {
        if !b_t.is_finite() {
            return Err(MagnetError::NonFinite);
        }
        let surface_t = self.on_axis_field_t(self.half_height_m);
        if b_t <= 0.0 || b_t >= surface_t {
            return Err(MagnetError::FieldNotReachable {
                requested_t: b_t,
                surface_t,
            });
        }
        let mut near = self.half_height_m;
        let mut far = self.half_height_m + self.radius_m;
        while self.on_axis_field_t(far) > b_t {
            near = far;
            far *= 2.0;
        }
        while far - near > 1e-12 {
            let mid = 0.5 * (near + far);
            if self.on_axis_field_t(mid) > b_t {
                near = mid;
            } else {
                far = mid;
            }
        }
        Ok(0.5 * (near + far))
    }

    /// Where to put the magnet so that its field at `at` (world frame) is `b_t` along
    /// `direction`: centred on the line through `at` along `direction`, at the on-axis working
    /// distance ([`Self::working_distance_m`]), magnetized along `direction` (on its axis the
    /// field is parallel to the magnetization on both sides), on the side of `at` that `toward`
    /// points to (e.g. above the patient's head). This is how the operator plans a pose that
    /// steers the tip into a branch (`tests/steering.rs`).
    pub fn pose_for_field(
        &self,
        at: &Point3<f64>,
        direction: &Vector3<f64>,
        b_t: f64,
        toward: &Vector3<f64>,
    ) -> Result<Isometry3<f64>, MagnetError> {
        let n = direction.norm();
        if !(n.is_finite() && n > 0.0 && toward.iter().all(|c| c.is_finite())) {
            return Err(MagnetError::NonFinite);
        }
        let axis = direction / n;
        let d = self.working_distance_m(b_t)?;
        let side = if axis.dot(toward) >= 0.0 { 1.0 } else { -1.0 };
        pose_from_axis(at + axis * (side * d), &axis).ok_or(MagnetError::NonFinite)
    }

    /// True when the point (magnet frame) is strictly outside the closed cylinder.
    pub fn is_outside(&self, p: &Point3<f64>) -> bool {
        p.x.hypot(p.y) > self.radius_m || p.z.abs() > self.half_height_m
    }

    /// Distance from a point (magnet frame) to the magnet's surface; negative inside.
    pub fn surface_distance_m(&self, p: &Point3<f64>) -> f64 {
        let dr = p.x.hypot(p.y) - self.radius_m;
        let dz = p.z.abs() - self.half_height_m;
        if dr <= 0.0 && dz <= 0.0 {
            dr.max(dz)
        } else {
            dr.max(0.0).hypot(dz.max(0.0))
        }
    }

    /// `(B_ρ, B_z)` at radius `rho ≥ 0` and height `z` (magnet frame), Derby & Olbert eq. 7–8.
    fn field_cylindrical(&self, rho: f64, z: f64) -> (f64, f64) {
        let (a, b) = (self.radius_m, self.half_height_m);
        let b0 = self.remanence_t / PI;
        let (zp, zm) = (z + b, z - b);
        let (ap, am) = (a + rho, a - rho);
        let np = (zp * zp + ap * ap).sqrt();
        let nm = (zm * zm + ap * ap).sqrt();
        let kp = ((zp * zp + am * am) / (zp * zp + ap * ap)).sqrt();
        let km = ((zm * zm + am * am) / (zm * zm + ap * ap)).sqrt();
        let gamma = am / ap;
        let g2 = gamma * gamma;
        let b_rho = b0 * (a / np * cel(kp, 1.0, 1.0, -1.0) - a / nm * cel(km, 1.0, 1.0, -1.0));
        let b_z =
            b0 * a / ap * (zp / np * cel(kp, g2, 1.0, gamma) - zm / nm * cel(km, g2, 1.0, gamma));
        (b_rho, b_z)
    }

    /// `(B_ρ, B_z)` extended to negative `rho` by the field's parity (`B_ρ` odd, `B_z` even), so
    /// that central differences can straddle the axis.
    fn field_cylindrical_signed(&self, rho: f64, z: f64) -> (f64, f64) {
        if rho < 0.0 {
            let (b_rho, b_z) = self.field_cylindrical(-rho, z);
            (-b_rho, b_z)
        } else {
            self.field_cylindrical(rho, z)
        }
    }

    fn check_point(&self, p: &Point3<f64>) -> Result<(), MagnetError> {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(MagnetError::NonFinite);
        }
        if !self.is_outside(p) {
            return Err(MagnetError::InsideMagnet {
                x: p.x,
                y: p.y,
                z: p.z,
            });
        }
        Ok(())
    }

    /// Flux density **B** (tesla) at a point given in the magnet frame.
    pub fn field_local(&self, p: &Point3<f64>) -> Result<Vector3<f64>, MagnetError> {
        self.check_point(p)?;
        let rho = p.x.hypot(p.y);
        let (b_rho, b_z) = self.field_cylindrical(rho, p.z);
        let (c, s) = if rho > 0.0 {
            (p.x / rho, p.y / rho)
        } else {
            (1.0, 0.0)
        };
        Ok(Vector3::new(b_rho * c, b_rho * s, b_z))
    }

    /// Field and gradient at a point given in the magnet frame.
    pub fn field_and_gradient_local(&self, p: &Point3<f64>) -> Result<FieldSample, MagnetError> {
        self.check_point(p)?;
        let rho = p.x.hypot(p.y);
        let z = p.z;
        // Keep every stencil point outside the magnet: the step never exceeds a third of the
        // distance to the surface.
        let h = (GRADIENT_STEP * self.radius_m).min(self.surface_distance_m(p) / 3.0);
        let (b_rho, b_z) = self.field_cylindrical(rho, z);
        let (rp, zp_) = self.field_cylindrical_signed(rho + h, z);
        let (rm, zm_) = self.field_cylindrical_signed(rho - h, z);
        let (ru, zu) = self.field_cylindrical(rho, z + h);
        let (rd, zd) = self.field_cylindrical(rho, z - h);
        let inv = 0.5 / h;
        let d_brho_drho = (rp - rm) * inv;
        let d_bz_drho = (zp_ - zm_) * inv;
        let d_brho_dz = (ru - rd) * inv;
        let d_bz_dz = (zu - zd) * inv;
        // B_ρ/ρ → ∂B_ρ/∂ρ on the axis (B_ρ is odd in ρ).
        let brho_over_rho = if rho > h { b_rho / rho } else { d_brho_drho };
        let (c, s) = if rho > 0.0 {
            (p.x / rho, p.y / rho)
        } else {
            (1.0, 0.0)
        };
        let b = Vector3::new(b_rho * c, b_rho * s, b_z);
        let off = (d_brho_drho - brho_over_rho) * c * s;
        let g = Matrix3::new(
            d_brho_drho * c * c + brho_over_rho * s * s,
            off,
            d_brho_dz * c,
            off,
            d_brho_drho * s * s + brho_over_rho * c * c,
            d_brho_dz * s,
            d_bz_drho * c,
            d_bz_drho * s,
            d_bz_dz,
        );
        Ok(FieldSample {
            b_t: b,
            gradient_t_per_m: g,
        })
    }

    /// Field and gradient at a world point, for a magnet at `pose` (magnet frame → world).
    pub fn field_and_gradient(
        &self,
        pose: &Isometry3<f64>,
        p_world: &Point3<f64>,
    ) -> Result<FieldSample, MagnetError> {
        let local = pose.inverse_transform_point(p_world);
        let sample = self.field_and_gradient_local(&local)?;
        let r = pose.rotation.to_rotation_matrix();
        let r = r.matrix();
        Ok(FieldSample {
            b_t: r * sample.b_t,
            gradient_t_per_m: r * sample.gradient_t_per_m * r.transpose(),
        })
    }

    /// Field only, at a world point, for a magnet at `pose`.
    pub fn field(
        &self,
        pose: &Isometry3<f64>,
        p_world: &Point3<f64>,
    ) -> Result<Vector3<f64>, MagnetError> {
        let local = pose.inverse_transform_point(p_world);
        Ok(pose.rotation * self.field_local(&local)?)
    }

    /// The point-dipole approximation `B = μ₀/(4π r³) (3 (m·r̂) r̂ − m)` in the magnet frame, used
    /// only to check the exact field far away.
    pub fn dipole_field_local(&self, p: &Point3<f64>) -> Vector3<f64> {
        let r = p.coords;
        let d = r.norm();
        let m = Vector3::z() * self.moment_a_m2();
        let r_hat = r / d;
        MU_0 / (4.0 * PI * d.powi(3)) * (3.0 * m.dot(&r_hat) * r_hat - m)
    }
}

/// A magnet pose from its centre and its magnetization direction (world frame). The rotation
/// about the magnetization axis is irrelevant to the field (axial symmetry), so the shortest
/// rotation from +z is used.
pub fn pose_from_axis(center: Point3<f64>, axis: &Vector3<f64>) -> Option<Isometry3<f64>> {
    let n = axis.norm();
    if !(n.is_finite() && n > 0.0 && center.coords.iter().all(|c| c.is_finite())) {
        return None;
    }
    let rotation = nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &(axis / n))
        .unwrap_or_else(|| {
            // Antiparallel to +z: a half turn about x.
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
        });
    Some(Isometry3::from_parts(center.coords.into(), rotation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn thesis_eq_4_4(d_over_r: f64, b_re: f64) -> f64 {
        let x = d_over_r;
        b_re / 2.0
            * ((x + 1.0) / ((x + 1.0).powi(2) + 1.0).sqrt()
                - (x - 1.0) / ((x - 1.0).powi(2) + 1.0).sqrt())
    }

    #[test]
    fn default_config_is_the_thesis_magnet() {
        let m = CylinderMagnet::try_from(&CylinderMagnetConfig::default()).unwrap();
        assert_eq!(m, CylinderMagnet::default());
        assert!(CylinderMagnet::new(0.0, 0.05, 1.45).is_err());
        assert!(CylinderMagnet::new(0.05, f64::NAN, 1.45).is_err());
    }

    #[test]
    fn elliptic_form_reproduces_eq_4_4_on_the_axis() {
        let m = CylinderMagnet::default();
        for i in 0..200 {
            let d_over_r = 1.0001 + i as f64 * 0.05;
            let expected = thesis_eq_4_4(d_over_r, 1.45);
            // Exactly on the axis, and a hair off it (where the elliptic terms are non-trivial).
            for rho in [0.0, 1e-7] {
                let b = m
                    .field_local(&Point3::new(rho, 0.0, d_over_r * 0.05))
                    .unwrap();
                assert!(
                    ((b.z - expected) / expected).abs() < 1e-9,
                    "d/R = {d_over_r}: {} vs {expected}",
                    b.z
                );
            }
        }
    }

    #[test]
    fn working_range_field_values() {
        let m = CylinderMagnet::default();
        let at_264 = m
            .field_local(&Point3::new(0.0, 0.0, 2.64 * 0.05))
            .unwrap()
            .z;
        let at_367 = m
            .field_local(&Point3::new(0.0, 0.0, 3.67 * 0.05))
            .unwrap()
            .z;
        assert!((at_264 * 1e3 - 80.1).abs() < 0.05, "{at_264}");
        assert!((at_367 * 1e3 - 30.0).abs() < 0.05, "{at_367}");
        let d = m.working_distance_m(0.080).unwrap();
        assert!((d / 0.05 - 2.64).abs() < 0.01, "{d}");
        assert!(m.working_distance_m(2.0).is_err());
        assert!(m.working_distance_m(-0.01).is_err());
    }

    #[test]
    fn inside_points_are_rejected() {
        let m = CylinderMagnet::default();
        assert!(matches!(
            m.field_local(&Point3::new(0.0, 0.0, 0.0)),
            Err(MagnetError::InsideMagnet { .. })
        ));
        assert!(m.field_local(&Point3::new(0.05, 0.0, 0.05)).is_err());
        assert!(matches!(
            m.field_local(&Point3::new(f64::NAN, 0.0, 0.2)),
            Err(MagnetError::NonFinite)
        ));
    }
}
