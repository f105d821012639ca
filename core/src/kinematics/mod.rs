//! Kinematics of the 7-DOF serial arm that carries the magnet (thesis section 4.2.2).
//!
//! The arm is described URDF-style (each joint: an origin in its parent's frame and a rotation
//! axis in its own frame) by an [`ArmConfig`], parsed from TOML with unknown fields rejected and
//! then checked once into an [`ArmModel`]. The default is KUKA's LBR Med 14 R820
//! (`config/lbr_med14_r820.toml`), with the joint directions of KUKA's own description.
//!
//! - Forward kinematics to the flange and to the magnet centre ([`ArmModel::forward`]).
//! - The 6×7 geometric Jacobian, rows `vx vy vz wx wy wz` (thesis eq. 4.1).
//! - Damped least squares `δq = Jᵀ (J Jᵀ + λ² I)⁻¹ δx` (thesis eq. 4.2 with damping), with λ
//!   growing as the smallest singular value falls below a threshold ([`DlsConfig`]).
//! - The null-space projector `N = I − J⁺ J`.
//!
//! Joint angles are radians, lengths metres, twists `[m/s or m; rad/s or rad]`.

use nalgebra::{
    Isometry3, Matrix6, Point3, SMatrix, SVector, Translation3, Unit, UnitQuaternion, Vector3,
    Vector6,
};
use serde::Deserialize;

/// Number of joints.
pub const DOF: usize = 7;
/// A joint-space vector (positions, velocities or increments).
pub type JointVector = SVector<f64, DOF>;
/// The geometric Jacobian, rows `vx vy vz wx wy wz`.
pub type Jacobian = SMatrix<f64, 6, DOF>;
/// A Cartesian twist or increment `[vx vy vz wx wy wz]`.
pub type Twist = Vector6<f64>;
/// A 7×7 joint-space matrix.
pub type JointMatrix = SMatrix<f64, DOF, DOF>;

/// The default arm description, KUKA LBR Med 14 R820.
pub const DEFAULT_ARM_TOML: &str = include_str!("../../config/lbr_med14_r820.toml");

/// Errors in an arm description.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ArmConfigError {
    /// The TOML did not parse or had unknown or missing fields.
    #[error("arm description: {0}")]
    Parse(String),
    /// The arm does not have exactly seven joints.
    #[error("arm description has {0} joints; this gateway drives 7-DOF arms")]
    JointCount(usize),
    /// A number is NaN or infinite.
    #[error("joint {joint}: {field} is not finite")]
    NonFinite { joint: String, field: &'static str },
    /// An axis or the magnet's moment direction has zero length.
    #[error("{what}: axis has zero length")]
    ZeroAxis { what: String },
    /// A joint's lower limit is not below its upper limit.
    #[error("joint {joint}: lower limit {lower}° is not below upper limit {upper}°")]
    BadRange {
        joint: String,
        lower: f64,
        upper: f64,
    },
    /// A joint speed is not positive.
    #[error("joint {joint}: max_velocity_deg_s must be > 0, got {value}")]
    BadVelocity { joint: String, value: f64 },
}

/// One revolute joint, as in a URDF `<joint type="revolute">`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// Joint name (KUKA: A1 … A7).
    pub name: String,
    /// Origin of the joint frame in the parent frame, metres (URDF `origin xyz`).
    pub origin_m: [f64; 3],
    /// Orientation of the joint frame in the parent frame, roll-pitch-yaw radians
    /// (URDF `origin rpy`). Default zero, as in KUKA's description.
    #[serde(default)]
    pub origin_rpy_rad: [f64; 3],
    /// Rotation axis in the joint frame (URDF `axis`); normalized on load.
    pub axis: [f64; 3],
    /// Lower position limit, degrees (datasheet).
    pub lower_deg: f64,
    /// Upper position limit, degrees (datasheet).
    pub upper_deg: f64,
    /// Maximum joint speed, degrees per second (datasheet).
    pub max_velocity_deg_s: f64,
}

/// The flange (mounting face) relative to the last joint frame.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlangeConfig {
    /// Flange origin in the last joint's frame, metres.
    pub origin_m: [f64; 3],
}

/// Where the magnet sits on the flange.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagnetMountConfig {
    /// Magnet centre in the flange frame, metres.
    pub center_m: [f64; 3],
    /// Magnetization direction (south → north) in the flange frame; perpendicular to the last
    /// joint's axis by default (thesis 4.3.6). Normalized on load.
    pub moment_axis: [f64; 3],
}

/// A 7-DOF arm description as written in TOML.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// Model name, for logs and recordings.
    pub name: String,
    /// The joints from base to flange; exactly seven.
    pub joints: Vec<JointConfig>,
    /// The flange relative to the last joint.
    pub flange: FlangeConfig,
    /// The magnet relative to the flange.
    pub magnet_mount: MagnetMountConfig,
}

impl ArmConfig {
    /// Parse a TOML arm description (unknown fields are errors).
    pub fn from_toml(text: &str) -> Result<Self, ArmConfigError> {
        toml::from_str(text).map_err(|e| ArmConfigError::Parse(e.to_string()))
    }
}

/// A validated 7-DOF arm: joint origins and axes, limits, flange and magnet mount.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmModel {
    name: String,
    joint_names: [String; DOF],
    origins: [Isometry3<f64>; DOF],
    axes: [Unit<Vector3<f64>>; DOF],
    flange: Isometry3<f64>,
    magnet_mount: Isometry3<f64>,
    lower: JointVector,
    upper: JointVector,
    max_velocity: JointVector,
}

fn finite3(v: &[f64; 3], joint: &str, field: &'static str) -> Result<Vector3<f64>, ArmConfigError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(Vector3::new(v[0], v[1], v[2]))
    } else {
        Err(ArmConfigError::NonFinite {
            joint: joint.to_string(),
            field,
        })
    }
}

fn unit(v: Vector3<f64>, what: &str) -> Result<Unit<Vector3<f64>>, ArmConfigError> {
    Unit::try_new(v, 1e-12).ok_or_else(|| ArmConfigError::ZeroAxis {
        what: what.to_string(),
    })
}

impl TryFrom<&ArmConfig> for ArmModel {
    type Error = ArmConfigError;

    fn try_from(c: &ArmConfig) -> Result<Self, Self::Error> {
        if c.joints.len() != DOF {
            return Err(ArmConfigError::JointCount(c.joints.len()));
        }
        let mut origins = [Isometry3::identity(); DOF];
        let mut axes = [Vector3::z_axis(); DOF];
        let mut lower = JointVector::zeros();
        let mut upper = JointVector::zeros();
        let mut max_velocity = JointVector::zeros();
        for (i, j) in c.joints.iter().enumerate() {
            let xyz = finite3(&j.origin_m, &j.name, "origin_m")?;
            let rpy = finite3(&j.origin_rpy_rad, &j.name, "origin_rpy_rad")?;
            let axis = finite3(&j.axis, &j.name, "axis")?;
            // URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z.
            let rotation = UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z);
            origins[i] = Isometry3::from_parts(Translation3::from(xyz), rotation);
            axes[i] = unit(axis, &format!("joint {}", j.name))?;
            for (field, value) in [
                ("lower_deg", j.lower_deg),
                ("upper_deg", j.upper_deg),
                ("max_velocity_deg_s", j.max_velocity_deg_s),
            ] {
                if !value.is_finite() {
                    return Err(ArmConfigError::NonFinite {
                        joint: j.name.clone(),
                        field,
                    });
                }
            }
            if j.lower_deg >= j.upper_deg {
                return Err(ArmConfigError::BadRange {
                    joint: j.name.clone(),
                    lower: j.lower_deg,
                    upper: j.upper_deg,
                });
            }
            if j.max_velocity_deg_s <= 0.0 {
                return Err(ArmConfigError::BadVelocity {
                    joint: j.name.clone(),
                    value: j.max_velocity_deg_s,
                });
            }
            lower[i] = j.lower_deg.to_radians();
            upper[i] = j.upper_deg.to_radians();
            max_velocity[i] = j.max_velocity_deg_s.to_radians();
        }
        let flange = Isometry3::from_parts(
            Translation3::from(finite3(&c.flange.origin_m, "flange", "origin_m")?),
            UnitQuaternion::identity(),
        );
        let center = finite3(&c.magnet_mount.center_m, "magnet_mount", "center_m")?;
        let moment = unit(
            finite3(&c.magnet_mount.moment_axis, "magnet_mount", "moment_axis")?,
            "magnet_mount.moment_axis",
        )?;
        let magnet_mount = crate::magnet::pose_from_axis(Point3::from(center), &moment)
            .ok_or_else(|| ArmConfigError::ZeroAxis {
                what: "magnet_mount.moment_axis".into(),
            })?;
        Ok(ArmModel {
            name: c.name.clone(),
            joint_names: std::array::from_fn(|i| c.joints[i].name.clone()),
            origins,
            axes,
            flange,
            magnet_mount,
            lower,
            upper,
            max_velocity,
        })
    }
}

impl Default for ArmModel {
    /// The KUKA LBR Med 14 R820 of `config/lbr_med14_r820.toml`.
    fn default() -> Self {
        let config = ArmConfig::from_toml(DEFAULT_ARM_TOML).expect("the bundled arm TOML parses");
        ArmModel::try_from(&config).expect("the bundled arm TOML is valid")
    }
}

/// Poses computed by forward kinematics.
#[derive(Debug, Clone, PartialEq)]
pub struct ForwardKinematics {
    /// World position of each joint's axis (the joint frame's origin).
    pub joint_origins: [Point3<f64>; DOF],
    /// World direction of each joint's axis.
    pub joint_axes: [Unit<Vector3<f64>>; DOF],
    /// Flange pose in the base frame.
    pub flange: Isometry3<f64>,
    /// Magnet pose in the base frame (origin at the magnet's centre, +z along its moment).
    pub magnet: Isometry3<f64>,
}

impl ForwardKinematics {
    /// The geometric Jacobian for the point `p` rigidly attached to the last link:
    /// column i = `[zᵢ × (p − oᵢ); zᵢ]`.
    pub fn jacobian_at(&self, p: &Point3<f64>) -> Jacobian {
        let mut j = Jacobian::zeros();
        for i in 0..DOF {
            let z = self.joint_axes[i].into_inner();
            let v = z.cross(&(p - self.joint_origins[i]));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// The Jacobian at the flange origin (the `plan jacobian` output).
    pub fn flange_jacobian(&self) -> Jacobian {
        self.jacobian_at(&Point3::from(self.flange.translation.vector))
    }

    /// The Jacobian at the magnet centre (what teleoperation of the magnet uses).
    pub fn magnet_jacobian(&self) -> Jacobian {
        self.jacobian_at(&Point3::from(self.magnet.translation.vector))
    }
}

impl ArmModel {
    /// Model name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Joint names, base to flange.
    pub fn joint_names(&self) -> &[String; DOF] {
        &self.joint_names
    }

    /// Lower joint limits, radians.
    pub fn lower_limits(&self) -> &JointVector {
        &self.lower
    }

    /// Upper joint limits, radians.
    pub fn upper_limits(&self) -> &JointVector {
        &self.upper
    }

    /// Hardware maximum joint speeds, rad/s.
    pub fn max_velocity(&self) -> &JointVector {
        &self.max_velocity
    }

    /// The magnet's pose relative to the flange.
    pub fn magnet_mount(&self) -> &Isometry3<f64> {
        &self.magnet_mount
    }

    /// Forward kinematics at joint angles `q` (radians).
    /// Each joint's transform from its parent link to its own (the URDF's joint: origin, then
    /// the rotation about its axis by `q`), base to tip, then the flange on the last link and
    /// the magnet on the flange: the chain the site's `/tf` publishes.
    pub fn chain(&self, q: &JointVector) -> [Isometry3<f64>; DOF + 2] {
        let mut out = [Isometry3::identity(); DOF + 2];
        for i in 0..DOF {
            out[i] = self.origins[i] * UnitQuaternion::from_axis_angle(&self.axes[i], q[i]);
        }
        out[DOF] = self.flange;
        out[DOF + 1] = self.magnet_mount;
        out
    }

    pub fn forward(&self, q: &JointVector) -> ForwardKinematics {
        let mut t = Isometry3::identity();
        let mut joint_origins = [Point3::origin(); DOF];
        let mut joint_axes = [Vector3::z_axis(); DOF];
        for i in 0..DOF {
            t *= self.origins[i];
            joint_origins[i] = Point3::from(t.translation.vector);
            joint_axes[i] = t.rotation * self.axes[i];
            t *= UnitQuaternion::from_axis_angle(&self.axes[i], q[i]);
        }
        let flange = t * self.flange;
        let magnet = flange * self.magnet_mount;
        ForwardKinematics {
            joint_origins,
            joint_axes,
            flange,
            magnet,
        }
    }
}

/// Damping of the least-squares inverse near singularities.
///
/// `λ² = λ_max² (1 − (σ_min/ε)²)` when `σ_min < ε`, else 0: the numerical filter of
/// Maciejewski & Klein (1988) and Chiaverini (1997, IEEE Trans. Robot. Autom. 13(3)), which leaves
/// the exact pseudo-inverse (thesis eq. 4.2) untouched away from singularities and bounds
/// `|δq| ≤ |δx| / (2λ_max)` at them.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DlsConfig {
    /// Singular-value threshold ε below which damping starts. Default 0.05 (the LBR's smallest
    /// singular value in its usual working poses is 0.1–0.4 with the mixed m / rad Jacobian).
    pub sigma_threshold: f64,
    /// Maximum damping λ_max, reached at an exact singularity. Default 0.05 (Chiaverini 1997 uses
    /// the same order as ε).
    pub max_damping: f64,
}

impl Default for DlsConfig {
    fn default() -> Self {
        Self {
            sigma_threshold: 0.05,
            max_damping: 0.05,
        }
    }
}

/// The eigen-decomposition of `J Jᵀ`, shared by the DLS solve, the condition number and the
/// null-space projector so that each control tick decomposes once.
#[derive(Debug, Clone)]
pub struct JacobianDecomposition {
    jacobian: Jacobian,
    eigenvectors: Matrix6<f64>,
    /// Eigenvalues of `J Jᵀ` (squared singular values of J), clamped at 0.
    eigenvalues: Vector6<f64>,
}

/// The result of one damped least-squares solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DlsSolution {
    /// The joint increment or velocity.
    pub dq: JointVector,
    /// The damping λ used.
    pub damping: f64,
}

impl JacobianDecomposition {
    /// Decompose `J Jᵀ` (symmetric 6×6).
    pub fn new(jacobian: Jacobian) -> Self {
        let jjt = jacobian * jacobian.transpose();
        let eig = nalgebra::SymmetricEigen::new(jjt);
        Self {
            jacobian,
            eigenvectors: eig.eigenvectors,
            eigenvalues: eig.eigenvalues.map(|e| e.max(0.0)),
        }
    }

    /// The Jacobian.
    pub fn jacobian(&self) -> &Jacobian {
        &self.jacobian
    }

    /// Singular values of J, unordered.
    pub fn singular_values(&self) -> Vector6<f64> {
        self.eigenvalues.map(f64::sqrt)
    }

    /// Smallest singular value σ_min.
    pub fn sigma_min(&self) -> f64 {
        self.eigenvalues.min().sqrt()
    }

    /// Condition number σ_max/σ_min (infinite at an exact singularity), the measure MoveIt Servo
    /// slows and halts on.
    pub fn condition_number(&self) -> f64 {
        let min = self.eigenvalues.min();
        if min <= 0.0 {
            f64::INFINITY
        } else {
            (self.eigenvalues.max() / min).sqrt()
        }
    }

    /// Yoshikawa's manipulability `w = √det(J Jᵀ)`.
    pub fn manipulability(&self) -> f64 {
        self.eigenvalues.iter().product::<f64>().sqrt()
    }

    /// `δq = Jᵀ (J Jᵀ + λ² I)⁻¹ δx` with λ from [`DlsConfig`].
    pub fn dls(&self, dx: &Twist, config: &DlsConfig) -> DlsSolution {
        let sigma_min = self.sigma_min();
        let eps = config.sigma_threshold;
        let lambda2 = if sigma_min < eps {
            config.max_damping.powi(2) * (1.0 - (sigma_min / eps).powi(2))
        } else {
            0.0
        };
        let v = &self.eigenvectors;
        let mut y = v.transpose() * dx;
        for i in 0..6 {
            let d = self.eigenvalues[i] + lambda2;
            y[i] = if d > 0.0 { y[i] / d } else { 0.0 };
        }
        DlsSolution {
            dq: self.jacobian.transpose() * (v * y),
            damping: lambda2.sqrt(),
        }
    }

    /// The null-space projector `N = I − J⁺ J`, built as `Σ vᵢ vᵢᵀ` over the eigenvectors of
    /// `JᵀJ` whose singular value is below `1e-6 σ_max` (the numerical kernel of J). Built that
    /// way it is an orthogonal projector to rounding error even close to a singularity, where
    /// forming `J⁺` would square the condition number.
    pub fn null_space_projector(&self) -> JointMatrix {
        let jtj = self.jacobian.transpose() * self.jacobian;
        let eig = nalgebra::SymmetricEigen::new(jtj);
        let cutoff = eig.eigenvalues.max().max(0.0) * 1e-12;
        let mut n = JointMatrix::zeros();
        for i in 0..DOF {
            if eig.eigenvalues[i] <= cutoff {
                let v = eig.eigenvectors.column(i);
                n += v * v.transpose();
            }
        }
        n
    }
}

/// The orientation difference `log(R_b R_aᵀ)` as a rotation vector (world frame): the angular
/// part of the twist that takes pose `a` to pose `b`.
pub fn rotation_error(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> Vector3<f64> {
    (b * a.inverse()).scaled_axis()
}

/// The magnet is reached when its centre is within this of the target: 0.1 mm (a tenth of the
/// keep-out's 1 mm braking distance, docs/supervisor.md).
pub const REACH_POSITION_TOLERANCE_M: f64 = 1e-4;

/// … and its axis within this of the target axis: 1 mrad (0.06°; the field direction at the
/// tip moves by about as much).
pub const REACH_AXIS_TOLERANCE_RAD: f64 = 1e-3;

/// A joint configuration that puts the magnet at a pose, its roll about its own axis left free
/// (the field of an axially magnetized cylinder does not depend on it).
#[derive(Debug, Clone, PartialEq)]
pub struct Reach {
    /// Joint angles, radians, within the arm's limits.
    pub q: JointVector,
    /// Distance of the magnet's centre from the target, m.
    pub position_error_m: f64,
    /// Angle between the magnet's axis and the target axis, rad.
    pub axis_error_rad: f64,
    /// Iterations used.
    pub iterations: usize,
}

/// The arm could not put the magnet at the pose within its joint limits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the arm cannot put the magnet there within its joint limits: {:.1} mm and {:.2}° off after {iterations} iterations", position_error_m * 1e3, axis_error_rad.to_degrees())]
pub struct Unreachable {
    /// Closest distance of the magnet's centre to the target, m.
    pub position_error_m: f64,
    /// Axis angle error there, rad.
    pub axis_error_rad: f64,
    /// Iterations used.
    pub iterations: usize,
}

impl ArmModel {
    /// Inverse kinematics of the magnet: from `q0`, joint angles that put the magnet's centre at
    /// `centre` with its moment along `axis`, by damped least squares on the magnet Jacobian
    /// (the teleoperation solver, [`JacobianDecomposition::dls`]) with each step at most 20 mm
    /// and 0.2 rad, joints at a limit held there; at most 500 iterations.
    pub fn reach_magnet(
        &self,
        q0: &JointVector,
        centre: &Point3<f64>,
        axis: &Unit<Vector3<f64>>,
    ) -> Result<Reach, Unreachable> {
        let clamp =
            |q: JointVector| JointVector::from_fn(|i, _| q[i].clamp(self.lower[i], self.upper[i]));
        let mut q = clamp(*q0);
        let (mut best_p, mut best_a) = (f64::INFINITY, f64::INFINITY);
        for iterations in 0..500 {
            let fk = self.forward(&q);
            let ep = centre.coords - fk.magnet.translation.vector;
            let z = fk.magnet.rotation * Vector3::z();
            let angle = z.angle(axis);
            best_p = best_p.min(ep.norm());
            best_a = best_a.min(angle);
            if ep.norm() < REACH_POSITION_TOLERANCE_M && angle < REACH_AXIS_TOLERANCE_RAD {
                return Ok(Reach {
                    q,
                    position_error_m: ep.norm(),
                    axis_error_rad: angle,
                    iterations,
                });
            }
            // The rotation taking the magnet's axis onto the target's (about any perpendicular
            // when they are opposite).
            let cross = z.cross(axis);
            let turn = if cross.norm() > 1e-9 {
                cross.normalize() * angle
            } else if angle > 1.0 {
                z.cross(&Vector3::x())
                    .try_normalize(1e-9)
                    .unwrap_or(Vector3::y())
                    * angle
            } else {
                Vector3::zeros()
            };
            let ep = ep * (0.02 / ep.norm().max(0.02));
            let turn = turn * (0.2 / turn.norm().max(0.2));
            let dx = Twist::new(ep.x, ep.y, ep.z, turn.x, turn.y, turn.z);
            // A joint at its limit that the step would push further is taken out of the
            // Jacobian and the step solved again with the others (otherwise the clamp undoes
            // part of every step and the solve stalls short of the target).
            let mut j = fk.magnet_jacobian();
            let mut dq = JointVector::zeros();
            for _ in 0..DOF {
                dq = JacobianDecomposition::new(j)
                    .dls(&dx, &DlsConfig::default())
                    .dq;
                let stuck = (0..DOF).find(|&i| {
                    j.column(i).norm() > 0.0
                        && ((q[i] <= self.lower[i] && dq[i] < 0.0)
                            || (q[i] >= self.upper[i] && dq[i] > 0.0))
                });
                match stuck {
                    Some(i) => j.column_mut(i).fill(0.0),
                    None => break,
                }
            }
            q = clamp(q + dq);
        }
        Err(Unreachable {
            position_error_m: best_p,
            axis_error_rad: best_a,
            iterations: 500,
        })
    }
}

pub mod urdf;

#[cfg(test)]
mod tests;
