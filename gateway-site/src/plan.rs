//! `gateway-site plan …`: pre-procedural planning from the core models, JSON on stdout.
//!
//! Every subcommand is a pure function from its arguments to a JSON value ([`run`]), so the tests
//! call it directly and the binary only prints. Bad arguments give a clear message and exit
//! code 2 (clap's usage-error code, reused for domain errors such as a point inside the magnet).

use clap::{Args, Subcommand};
use gateway_core::guidewire::{shooting_reference, Guidewire, GuidewireConfig};
use gateway_core::kinematics::{ArmConfig, ArmModel, JointVector, DEFAULT_ARM_TOML};
use gateway_core::magnet::{pose_from_axis, CylinderMagnet, CylinderMagnetConfig};
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use serde_json::{json, Value};
use std::path::PathBuf;

/// Errors of the planning commands; all are the caller's input.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// A list argument did not have the expected number of finite numbers.
    #[error("--{arg}: expected {expected} comma-separated numbers, got {got:?}")]
    BadList {
        arg: &'static str,
        expected: usize,
        got: String,
    },
    /// An argument is out of its range.
    #[error("{0}")]
    OutOfRange(String),
    /// The arm description could not be read or is invalid.
    #[error("arm description {path}: {reason}")]
    Arm { path: String, reason: String },
    /// The magnet model refused the input.
    #[error(transparent)]
    Magnet(#[from] gateway_core::magnet::MagnetError),
    /// The guidewire model refused the input.
    #[error(transparent)]
    Guidewire(#[from] gateway_core::guidewire::GuidewireError),
}

/// The planning subcommands.
#[derive(Debug, Subcommand)]
pub enum PlanCommand {
    /// Forward kinematics: flange and magnet-centre poses for the given joint angles.
    Fk(JointArgs),
    /// The arm as a URDF (links robot_base, link_1…7, flange, magnet), printed as XML: the
    /// shipped core/config/lbr_med14_r820.urdf is this for the bundled arm.
    Urdf(ArmArgs),
    /// The 6×7 geometric Jacobian at the flange (rows vx vy vz wx wy wz, per rad).
    Jacobian(JointArgs),
    /// Field and gradient of the magnet at a point (metres; axis = magnetization direction).
    Field(FieldArgs),
    /// Guidewire tip deflection under a uniform field (hard-magnetic elastica, thesis 2.4.3).
    Tip(TipArgs),
    /// On-axis distance from the magnet centre at which the field has the given strength.
    WorkingDistance(WorkingDistanceArgs),
    /// The models' validation table: expected values (thesis, references) against computed.
    Validate,
    /// Where to put the magnet so the guidewire enters a branch of the vessel phantom (closed
    /// loop through the tip model, torque and body force), and the arm's joint angles to put it
    /// there clear of the keep-out volumes (the site's configuration, or the defaults).
    Steer(SteerArgs),
}

/// The branch to steer into.
#[derive(Debug, Args)]
pub struct SteerArgs {
    /// Branch of the left ICA → MCA phantom: M1, ACA, aneurysm, M2-superior, M2-inferior (the
    /// wire must be planned into M1 first for the M2 trunks).
    #[arg(long)]
    pub branch: String,
    /// Field at the branch's entry, mT. Default 30 mT (the thesis' working range is 30–80 mT,
    /// section 4.3; the tip deflects well at its low end).
    #[arg(long = "field-mT", default_value_t = 30.0)]
    pub field_mt: f64,
    /// The site's configuration (arm, magnet, keep-out volumes, field target, start pose).
    /// Default: the built-in defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Joint angles to start the search from, degrees (default: the configuration's
    /// `[sim] start_joints_deg`).
    #[arg(long, allow_hyphen_values = true)]
    pub from_joints_deg: Option<String>,
}

/// Joint angles and an optional arm description.
#[derive(Debug, Args)]
pub struct JointArgs {
    /// Seven joint angles in degrees, comma-separated: q1,q2,q3,q4,q5,q6,q7.
    #[arg(long, allow_hyphen_values = true)]
    pub joints_deg: String,
    /// Arm description (TOML, see core/config/lbr_med14_r820.toml). Default: KUKA LBR Med 14 R820.
    #[arg(long)]
    pub arm: Option<PathBuf>,
}

/// An arm description.
#[derive(Debug, Args)]
pub struct ArmArgs {
    /// Arm description (TOML, see core/config/lbr_med14_r820.toml). Default: KUKA LBR Med 14 R820.
    #[arg(long)]
    pub arm: Option<PathBuf>,
}

/// Magnet pose and field point.
#[derive(Debug, Args)]
pub struct FieldArgs {
    /// Magnet centre x,y,z in metres.
    #[arg(long, allow_hyphen_values = true)]
    pub magnet_center: String,
    /// Magnetization direction ax,ay,az (south → north); normalized.
    #[arg(long, allow_hyphen_values = true)]
    pub magnet_axis: String,
    /// Field point x,y,z in metres (outside the magnet).
    #[arg(long, allow_hyphen_values = true)]
    pub point: String,
}

/// Field and guidewire parameters for the tip model.
#[derive(Debug, Args)]
pub struct TipArgs {
    /// Field strength B in mT (≥ 0).
    #[arg(long = "field-mT")]
    pub field_mt: f64,
    /// Angle φ between the field and the undeformed tip, degrees, in [-180, 180].
    #[arg(long, allow_hyphen_values = true)]
    pub angle_deg: f64,
    /// Deflecting segment length L in mm. Default 4 mm (soft end segment L₂, thesis 4.3.1).
    #[arg(long)]
    pub length_mm: Option<f64>,
    /// Outer diameter in mm. Default 0.4 mm (thesis 4.3.1).
    #[arg(long)]
    pub diameter_mm: Option<f64>,
    /// Remanent magnetization in kA/m. Default 128 kA/m (thesis 4.3.1).
    #[arg(long = "magnetization-kA-per-m")]
    pub magnetization_ka_per_m: Option<f64>,
    /// Shear modulus in kPa. Default 1210 kPa (thesis 4.3.1).
    #[arg(long = "shear-modulus-kPa")]
    pub shear_modulus_kpa: Option<f64>,
}

/// Field strength to find on the axis.
#[derive(Debug, Args)]
pub struct WorkingDistanceArgs {
    /// On-axis field strength in mT.
    #[arg(long = "field-mT")]
    pub field_mt: f64,
}

/// Parse `n` comma-separated finite numbers.
pub fn parse_list<const N: usize>(arg: &'static str, text: &str) -> Result<[f64; N], PlanError> {
    let bad = || PlanError::BadList {
        arg,
        expected: N,
        got: text.to_string(),
    };
    let values: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    if values.len() != N || !values.iter().all(|v| v.is_finite()) {
        return Err(bad());
    }
    let mut out = [0.0; N];
    out.copy_from_slice(&values);
    Ok(out)
}

fn load_arm(path: &Option<PathBuf>) -> Result<ArmModel, PlanError> {
    let (name, text) = match path {
        None => ("(bundled)".to_string(), DEFAULT_ARM_TOML.to_string()),
        Some(p) => (
            p.display().to_string(),
            std::fs::read_to_string(p).map_err(|e| PlanError::Arm {
                path: p.display().to_string(),
                reason: e.to_string(),
            })?,
        ),
    };
    let arm_error = |reason: String| PlanError::Arm {
        path: name.clone(),
        reason,
    };
    let config = ArmConfig::from_toml(&text).map_err(|e| arm_error(e.to_string()))?;
    ArmModel::try_from(&config).map_err(|e| arm_error(e.to_string()))
}

fn joints(args: &JointArgs, arm: &ArmModel) -> Result<JointVector, PlanError> {
    let deg = parse_list::<7>("joints-deg", &args.joints_deg)?;
    let q = JointVector::from_fn(|i, _| deg[i].to_radians());
    for i in 0..7 {
        let (lo, hi) = (arm.lower_limits()[i], arm.upper_limits()[i]);
        if q[i] < lo || q[i] > hi {
            return Err(PlanError::OutOfRange(format!(
                "--joints-deg: joint {} = {}° is outside its range [{:.1}°, {:.1}°]",
                arm.joint_names()[i],
                deg[i],
                lo.to_degrees(),
                hi.to_degrees()
            )));
        }
    }
    Ok(q)
}

fn pose_json(pose: &Isometry3<f64>) -> Value {
    let r = pose.rotation.to_rotation_matrix();
    let t = pose.translation.vector;
    json!({
        "position_m": [t.x, t.y, t.z],
        "rotation": rows3(r.matrix()),
    })
}

fn rows3(m: &Matrix3<f64>) -> Value {
    json!((0..3)
        .map(|r| (0..3).map(|c| m[(r, c)]).collect::<Vec<_>>())
        .collect::<Vec<_>>())
}

fn vec3(v: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2])
}

/// Run one planning command and return its JSON answer.
pub fn run(command: &PlanCommand) -> Result<Value, PlanError> {
    match command {
        PlanCommand::Fk(args) => {
            let arm = load_arm(&args.arm)?;
            let fk = arm.forward(&joints(args, &arm)?);
            Ok(json!({
                "arm": arm.name(),
                "flange": pose_json(&fk.flange),
                "magnet_center": pose_json(&fk.magnet),
            }))
        }
        PlanCommand::Urdf(args) => {
            let arm = load_arm(&args.arm)?;
            Ok(Value::String(gateway_core::kinematics::urdf::urdf(&arm)))
        }
        PlanCommand::Jacobian(args) => {
            let arm = load_arm(&args.arm)?;
            let j = arm.forward(&joints(args, &arm)?).flange_jacobian();
            let rows: Vec<Vec<f64>> = (0..6)
                .map(|r| (0..7).map(|c| j[(r, c)]).collect())
                .collect();
            Ok(
                json!({ "arm": arm.name(), "rows": ["vx", "vy", "vz", "wx", "wy", "wz"], "jacobian": rows }),
            )
        }
        PlanCommand::Field(args) => {
            let magnet = CylinderMagnet::default();
            let center = parse_list::<3>("magnet-center", &args.magnet_center)?;
            let axis = parse_list::<3>("magnet-axis", &args.magnet_axis)?;
            let point = parse_list::<3>("point", &args.point)?;
            let pose =
                pose_from_axis(Point3::from(vec3(&center)), &vec3(&axis)).ok_or_else(|| {
                    PlanError::OutOfRange("--magnet-axis: must be a non-zero vector".into())
                })?;
            let s = magnet.field_and_gradient(&pose, &Point3::from(vec3(&point)))?;
            let b = s.b_t * 1e3;
            Ok(json!({
                "b_mT": [b.x, b.y, b.z],
                "b_norm_mT": b.norm(),
                // T/m and mT/mm are the same number.
                "gradient_mT_per_mm": rows3(&s.gradient_t_per_m),
            }))
        }
        PlanCommand::Tip(args) => {
            let defaults = GuidewireConfig::default();
            let config = GuidewireConfig {
                diameter_mm: args.diameter_mm.unwrap_or(defaults.diameter_mm),
                length_mm: args.length_mm.unwrap_or(defaults.length_mm),
                magnetization_ka_per_m: args
                    .magnetization_ka_per_m
                    .unwrap_or(defaults.magnetization_ka_per_m),
                shear_modulus_kpa: args.shear_modulus_kpa.unwrap_or(defaults.shear_modulus_kpa),
            };
            let wire = Guidewire::try_from(&config)?;
            if !(args.angle_deg.is_finite() && args.angle_deg.abs() <= 180.0) {
                return Err(PlanError::OutOfRange(format!(
                    "--angle-deg: must be within [-180, 180], got {}",
                    args.angle_deg
                )));
            }
            let sol = wire.solve(args.field_mt * 1e-3, args.angle_deg.to_radians())?;
            Ok(json!({
                "theta_l_deg": sol.theta_l_rad.to_degrees(),
                "tip_mm": [sol.tip_x_m * 1e3, sol.tip_y_m * 1e3],
                "normalized_field": sol.normalized_field,
            }))
        }
        PlanCommand::WorkingDistance(args) => {
            let magnet = CylinderMagnet::default();
            let d = magnet.working_distance_m(args.field_mt * 1e-3)?;
            Ok(json!({ "d_mm": d * 1e3, "d_over_r": d / magnet.radius_m() }))
        }
        PlanCommand::Validate => Ok(validation_table()),
        PlanCommand::Steer(args) => steer(args),
    }
}

fn steer(args: &SteerArgs) -> Result<Value, PlanError> {
    use gateway_core::steer::{plan_for_arm, Branch};
    use gateway_core::vessel::VesselTree;
    if !(args.field_mt.is_finite() && args.field_mt > 0.0) {
        return Err(PlanError::OutOfRange(format!(
            "--field-mT: must be a positive number, got {}",
            args.field_mt
        )));
    }
    let config = match &args.config {
        Some(path) => crate::config::SiteConfig::load(path),
        None => crate::config::SiteConfig::from_toml("", std::path::Path::new(".")),
    }
    .map_err(|e| PlanError::OutOfRange(e.to_string()))?;
    let start = match &args.from_joints_deg {
        Some(text) => parse_list::<7>("from-joints-deg", text)?,
        None => config.file.sim.start_joints_deg,
    };
    let q0 = JointVector::from_fn(|i, _| start[i].to_radians());
    let tree = VesselTree::left_ica_mca();
    let segments = tree.segments();
    let names: Vec<&str> = segments.iter().map(|s| s.name.as_str()).collect();
    let branch = names
        .iter()
        .position(|n| n.eq_ignore_ascii_case(&args.branch.replace(['-', '_'], " ")))
        .and_then(|c| Some((c, tree.parent(c)?)));
    let (child, parent) = branch.ok_or_else(|| {
        PlanError::OutOfRange(format!(
            "--branch: {:?} is not a branch of the phantom; one of {}",
            args.branch,
            names[1..].join(", ")
        ))
    })?;
    let wire = Guidewire::default();
    let branch = Branch {
        tree: &tree,
        parent,
        child,
        field_t: args.field_mt * 1e-3,
        toward: Vector3::z(),
    };
    let plan = plan_for_arm(&config.arm, &config.settings, &q0, &wire, &branch)
        .map_err(|e| PlanError::OutOfRange(e.to_string()))?;
    let axis = plan.magnet_pose.rotation * Vector3::z();
    let tip = &plan.plan.tip;
    Ok(json!({
        "branch": segments[child].name,
        "from": segments[parent].name,
        "field_mT": args.field_mt,
        "field_turn_deg": plan.plan.field_turn_rad.to_degrees(),
        "magnet_center_mm": (plan.magnet_pose.translation.vector * 1e3).as_slice(),
        "magnet_axis": axis.as_slice(),
        "clearance_mm": plan.clearance_m * 1e3,
        "joints_deg": plan.reach.q.iter().map(|q| q.to_degrees()).collect::<Vec<_>>(),
        "reach_error_mm": plan.reach.position_error_m * 1e3,
        "reach_axis_error_deg": plan.reach.axis_error_rad.to_degrees(),
        "tip": {
            "theta_l_deg": tip.solution.theta_l_rad.to_degrees(),
            "uniform_field_theta_l_deg": tip.uniform_theta_l_rad.to_degrees(),
            "force_to_torque": tip.force_to_torque,
            "field_at_tip_mT": tip.field_t.norm() * 1e3,
        },
        "passed_over": { "keep_out": plan.passed_over.0, "out_of_reach": plan.passed_over.1 },
    }))
}

/// The validation table of `docs/models.md`: each row names what is checked, the expected value
/// and its source, and the value the models compute.
pub fn validation_table() -> Value {
    let magnet = CylinderMagnet::try_from(&CylinderMagnetConfig::default())
        .expect("default magnet is valid");
    let r = magnet.radius_m();
    let on_axis = |d_over_r: f64| {
        magnet
            .field_local(&Point3::new(0.0, 0.0, d_over_r * r))
            .map(|b| b.z * 1e3)
            .unwrap_or(f64::NAN)
    };
    let gradient = magnet
        .field_and_gradient_local(&Point3::new(0.0, 0.0, 0.132))
        .map(|s| s.gradient_t_per_m[(2, 2)])
        .unwrap_or(f64::NAN);
    let far = Point3::from(Vector3::new(0.3, 0.2, 0.35).normalize() * 10.0 * r);
    let dipole_err = magnet
        .field_local(&far)
        .map(|b| {
            (b - magnet.dipole_field_local(&far)).norm() / magnet.dipole_field_local(&far).norm()
        })
        .unwrap_or(f64::NAN);
    let wire = Guidewire::default();
    let tip = |b_mt: f64, phi_deg: f64| {
        wire.solve(b_mt * 1e-3, phi_deg.to_radians())
            .map(|s| (s.theta_l_rad.to_degrees(), s.normalized_field))
            .unwrap_or((f64::NAN, f64::NAN))
    };
    let (t80, n80) = tip(80.0, 90.0);
    let (t80_135, _) = tip(80.0, 135.0);
    let shoot = |n: f64, phi_deg: f64| {
        shooting_reference(n, phi_deg.to_radians(), 4000)
            .0
            .to_degrees()
    };
    let arm = ArmModel::default();
    let flange_zero = arm
        .forward(&JointVector::zeros())
        .flange
        .translation
        .vector
        .z;
    json!([
        { "quantity": "B on axis at d/R = 2.64 (mT)", "expected": 80.1, "source": "thesis 4.3.6", "computed": on_axis(2.64) },
        { "quantity": "B on axis at d/R = 3.67 (mT)", "expected": 30.0, "source": "thesis 4.3.6", "computed": on_axis(3.67) },
        { "quantity": "dBz/dz on axis at 132 mm (mT/mm)", "expected": -1.75, "source": "thesis 4.3.2 (magnitude)", "computed": gradient },
        { "quantity": "relative deviation from the dipole at 10 R", "expected": "< 0.005", "source": "far-field limit", "computed": dipole_err },
        { "quantity": "normalized field M·B·A·L²/(E·I), 80 mT, L = 4 mm", "expected": 4.514, "source": "16 M B L² / (3 G D²)", "computed": n80 },
        { "quantity": "θ_L (deg), 80 mT, φ = 90°, L = 4 mm", "expected": shoot(n80, 90.0), "source": "RK4 shooting of eq. 2.70", "computed": t80 },
        { "quantity": "θ_L (deg), 80 mT, φ = 135°, L = 4 mm", "expected": shoot(n80, 135.0), "source": "RK4 shooting of eq. 2.70", "computed": t80_135 },
        { "quantity": "flange height at q = 0 (m)", "expected": 1.306, "source": "LBR iiwa 14 R820 datasheet (0.36 + 0.42 + 0.40 + 0.126)", "computed": flange_zero },
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_are_parsed_strictly() {
        assert_eq!(
            parse_list::<3>("point", "1, -2,3.5").unwrap(),
            [1.0, -2.0, 3.5]
        );
        assert!(parse_list::<3>("point", "1,2").is_err());
        assert!(parse_list::<3>("point", "1,2,x").is_err());
        assert!(parse_list::<3>("point", "1,2,NaN").is_err());
        assert!(parse_list::<3>("point", "1,2,3,4").is_err());
    }

    #[test]
    fn joints_outside_their_range_are_refused() {
        let args = JointArgs {
            joints_deg: "0,130,0,0,0,0,0".into(),
            arm: None,
        };
        let err = run(&PlanCommand::Fk(args)).unwrap_err().to_string();
        assert!(err.contains("A2") && err.contains("130"), "{err}");
    }

    #[test]
    fn steer_plans_a_reachable_pose_for_a_branch_and_refuses_what_is_not_one() {
        let args = |branch: &str, field_mt: f64| SteerArgs {
            branch: branch.into(),
            field_mt,
            config: None,
            from_joints_deg: None,
        };
        let v = run(&PlanCommand::Steer(args("ACA", 30.0))).unwrap();
        assert_eq!(v["branch"], "ACA");
        assert_eq!(v["joints_deg"].as_array().unwrap().len(), 7);
        assert!(v["reach_error_mm"].as_f64().unwrap() < 0.1, "{v}");
        // At least the supervisor's default stop distance (20 + 5 mm) from every keep-out.
        assert!(v["clearance_mm"].as_f64().unwrap() >= 25.0, "{v}");
        let m2 = run(&PlanCommand::Steer(args("m2-inferior", 30.0))).unwrap();
        assert_eq!(m2["from"], "M1");
        for (branch, field) in [
            ("ICA", 30.0),
            ("basilar", 30.0),
            ("M1", -1.0),
            ("M1", 5000.0),
        ] {
            assert!(
                run(&PlanCommand::Steer(args(branch, field))).is_err(),
                "{branch} {field}"
            );
        }
    }
}
