//! Planning the magnet for a branch: where to put it so that the steerable tip, advanced through
//! a bifurcation, enters the branch the operator chose (thesis chapter 5: the magnet is placed
//! for attractive or repulsive steering at each bifurcation, then the wire is advanced).
//!
//! The plan is closed loop through the tip model ([`predict_tip`]: torque and body force): the
//! field at the branch's entry, of the chosen strength, is turned in the plane of the tip's
//! undeformed direction and the branch's first direction, from the tip toward the branch and
//! beyond in 5° steps, until the predicted deflected tip points nearer to the branch than to any
//! of its siblings (the elastica bends the tip only part of the way to the field, so a field
//! along the branch is not always enough). The magnet pose that gives that field comes from
//! [`CylinderMagnet::pose_for_field`], on the side `toward` says (above the head by default).
//! Everything is in the phantom's frame; the caller places it (the site puts its origin at the
//! field target).

use nalgebra::{Isometry3, Unit, Vector3};

use crate::guidewire::{predict_tip, Guidewire, GuidewireError, TipPose, TipPrediction};
use crate::kinematics::{ArmModel, JointVector, Reach};
use crate::magnet::{CylinderMagnet, MagnetError};
use crate::supervisor::config::PlannedPose;
use crate::supervisor::keepout::nearest_clearance;
use crate::supervisor::pipeline::magnet_bounding_radius;
use crate::supervisor::Settings;
use crate::vessel::VesselTree;

/// Step of the field's turn from the tip toward the branch: 5°.
pub const TURN_STEP_DEG: f64 = 5.0;

/// The largest turn tried: 170° (past it the field is nearly antiparallel to the tip, where the
/// bend direction is not determined).
pub const MAX_TURN_DEG: f64 = 170.0;

/// A plan for one branch.
#[derive(Debug, Clone, PartialEq)]
pub struct SteerPlan {
    /// Magnet pose, phantom frame (origin at the magnet's centre, +z along its moment).
    pub magnet_pose: Isometry3<f64>,
    /// How far the field is turned from the tip's undeformed direction toward the branch, rad.
    pub field_turn_rad: f64,
    /// The tip predicted at the bifurcation under that pose.
    pub tip: TipPrediction,
    /// The tip's base (the steerable segment's clamped end) at the bifurcation, phantom frame.
    pub tip_base: TipPose,
}

/// Why no plan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SteerError {
    /// `child` is not a branch of `parent`.
    #[error("segment {child} is not a branch of segment {parent}")]
    NotABranch { parent: usize, child: usize },
    /// No field in the plane steers the tip into the branch.
    #[error("no field of {field_mt} mT in the plane steers the tip into {branch}")]
    Unsteerable { branch: String, field_mt: f64 },
    /// The magnet model refused (a field strength it cannot make outside itself, …).
    #[error(transparent)]
    Magnet(#[from] MagnetError),
    /// The tip model refused.
    #[error(transparent)]
    Guidewire(#[from] GuidewireError),
    /// Every pose that steers is inside a keep-out's stop distance or out of the arm's reach.
    #[error("no pose that steers into {branch} is both clear of the keep-out volumes and within the arm's reach ({keep_out} too close, {unreachable} out of reach)")]
    NoReachablePose {
        branch: String,
        keep_out: usize,
        unreachable: usize,
    },
}

/// A plan the site's arm can carry out.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmPlan {
    /// The steering plan (phantom frame).
    pub plan: SteerPlan,
    /// The magnet pose in the robot's base frame (the phantom's origin at the field target).
    pub magnet_pose: Isometry3<f64>,
    /// Joint angles that put the magnet there.
    pub reach: Reach,
    /// The magnet's clearance to the nearest keep-out volume there (bounding sphere), m.
    pub clearance_m: f64,
    /// Candidates passed over: inside a keep-out's stop distance, out of reach.
    pub passed_over: (usize, usize),
}

/// A branch to steer into: the tip at the end of `parent` enters `child`, with a field of
/// `field_t` at the branch's entry, the magnet on the `toward` side of it.
#[derive(Debug, Clone, Copy)]
pub struct Branch<'a> {
    /// The vessel tree, phantom frame.
    pub tree: &'a VesselTree,
    /// The segment the tip is in.
    pub parent: usize,
    /// The branch of `parent` to enter.
    pub child: usize,
    /// The field's strength at the branch's entry, T.
    pub field_t: f64,
    /// The side the magnet goes on.
    pub toward: Vector3<f64>,
}

impl Branch<'_> {
    fn name(&self) -> String {
        self.tree.segments()[self.child].name.clone()
    }

    fn unsteerable(&self) -> SteerError {
        SteerError::Unsteerable {
            branch: self.name(),
            field_mt: self.field_t * 1e3,
        }
    }
}

impl ArmPlan {
    /// The plan as a pose the supervisor's go-to-pose mode can be sent to.
    pub fn planned_pose(&self, name: String) -> PlannedPose {
        PlannedPose {
            name,
            position: nalgebra::Point3::from(self.magnet_pose.translation.vector),
            moment_axis: self.magnet_pose.rotation * Vector3::z(),
        }
    }
}

/// Plan for the site's arm: the first of [`branch_candidates`] whose magnet keeps at least the
/// supervisor's stop distance from every keep-out volume (so the supervisor would let the magnet
/// get there) and that the arm reaches from `q0` ([`ArmModel::reach_magnet`]). The phantom sits
/// with its origin at `settings.field_target`, as in the site's twin.
pub fn plan_for_arm(
    arm: &ArmModel,
    settings: &Settings,
    q0: &JointVector,
    wire: &Guidewire,
    branch: &Branch,
) -> Result<ArmPlan, SteerError> {
    let magnet = &settings.magnet;
    let radius = magnet_bounding_radius(settings);
    let (mut keep_out, mut unreachable) = (0, 0);
    for plan in branch_candidates(magnet, wire, branch)? {
        let mut pose = plan.magnet_pose;
        pose.translation.vector += settings.field_target.coords;
        let centre = nalgebra::Point3::from(pose.translation.vector);
        let clearance = nearest_clearance(&settings.obstacles, &centre, radius)
            .map_or(f64::INFINITY, |(_, d)| d.distance);
        if clearance < settings.stop_distance {
            keep_out += 1;
            continue;
        }
        let axis = Unit::new_normalize(pose.rotation * Vector3::z());
        match arm.reach_magnet(q0, &centre, &axis) {
            Ok(reach) => {
                return Ok(ArmPlan {
                    plan,
                    magnet_pose: pose,
                    reach,
                    clearance_m: clearance,
                    passed_over: (keep_out, unreachable),
                })
            }
            Err(_) => unreachable += 1,
        }
    }
    Err(SteerError::NoReachablePose {
        branch: branch.name(),
        keep_out,
        unreachable,
    })
}

/// The site's plan for every branch of `tree`, in the tree's order: for each segment with a
/// parent, [`plan_for_arm`] from `q0` with a field of `b_t`, the magnet above (`+z`). A branch
/// that cannot be planned keeps its reason. The site lists the plans it has as planned poses, so
/// that the console's "plan to branch" is a go-to-pose to a pose the site itself planned, checked
/// and journaled (`sim.plan_branches_field_mt`).
pub fn plan_every_branch(
    arm: &ArmModel,
    settings: &Settings,
    q0: &JointVector,
    wire: &Guidewire,
    tree: &VesselTree,
    b_t: f64,
) -> Vec<(String, Result<ArmPlan, SteerError>)> {
    let segments = tree.segments();
    (0..segments.len())
        .filter_map(|child| {
            let parent = tree.parent(child)?;
            let branch = Branch {
                tree,
                parent,
                child,
                field_t: b_t,
                toward: Vector3::z(),
            };
            let plan = plan_for_arm(arm, settings, q0, wire, &branch);
            Some((segments[child].name.clone(), plan))
        })
        .collect()
}

/// Every plan that steers the tip into `branch`: each field turn that does (smallest first), the
/// magnet on the branch's `toward` side of its entry and then on the other. The caller keeps the first its arm can
/// reach clear of the keep-out volumes.
pub fn branch_candidates(
    magnet: &CylinderMagnet,
    wire: &Guidewire,
    branch: &Branch,
) -> Result<Vec<SteerPlan>, SteerError> {
    let mut plans = Vec::new();
    let sides = [branch.toward, -branch.toward];
    search(magnet, wire, branch, &sides, |p| {
        plans.push(p);
        true
    })?;
    Ok(plans)
}

/// Plan the magnet so the tip enters `branch`, the magnet on its `toward` side: the smallest
/// field turn that does.
pub fn plan_branch(
    magnet: &CylinderMagnet,
    wire: &Guidewire,
    branch: &Branch,
) -> Result<SteerPlan, SteerError> {
    let mut first = None;
    search(magnet, wire, branch, &[branch.toward], |p| {
        first = Some(p);
        false
    })?;
    first.ok_or_else(|| branch.unsteerable())
}

/// Hand `keep` every plan that steers into the branch, turn by turn and side by side, until it
/// returns false; [`SteerError::Unsteerable`] if there is none.
fn search(
    magnet: &CylinderMagnet,
    wire: &Guidewire,
    branch: &Branch,
    sides: &[Vector3<f64>],
    mut keep: impl FnMut(SteerPlan) -> bool,
) -> Result<(), SteerError> {
    let steps = (MAX_TURN_DEG / TURN_STEP_DEG) as usize;
    let mut found = false;
    for step in 0..=steps {
        for side in sides {
            if let Some(plan) = plan_at_turn(magnet, wire, branch, side, step)? {
                found = true;
                if !keep(plan) {
                    return Ok(());
                }
            }
        }
    }
    if found {
        Ok(())
    } else {
        Err(branch.unsteerable())
    }
}

/// The plan at field turn `step` × [`TURN_STEP_DEG`], the magnet on the `toward` side, if it
/// steers into the branch.
fn plan_at_turn(
    magnet: &CylinderMagnet,
    wire: &Guidewire,
    branch: &Branch,
    toward: &Vector3<f64>,
    step: usize,
) -> Result<Option<SteerPlan>, SteerError> {
    let (parent, child) = (branch.parent, branch.child);
    let segments = branch.tree.segments();
    let not_a_branch = SteerError::NotABranch { parent, child };
    let seg = segments.get(parent).ok_or(not_a_branch.clone())?;
    if !seg.children.contains(&child) {
        return Err(not_a_branch);
    }
    let (base, t) = seg.at(seg.length_m() - wire.length_m());
    let (at, d) = segments[child].at(0.0);
    let t = t.into_inner();
    let across = d.into_inner() - t * t.dot(&d);
    let across = Unit::try_new(across, 1e-9)
        .map(Unit::into_inner)
        .unwrap_or_else(|| Vector3::z().cross(&t).normalize());
    let nearest = |dir: &Vector3<f64>| {
        seg.children.iter().copied().max_by(|a, b| {
            let da = segments[*a].at(0.0).1.dot(dir);
            let db = segments[*b].at(0.0).1.dot(dir);
            da.total_cmp(&db)
        })
    };
    let tip_base = TipPose {
        base_m: base,
        direction: Unit::new_normalize(t),
    };
    let turn = (step as f64 * TURN_STEP_DEG).to_radians();
    let field = t * turn.cos() + across * turn.sin();
    let pose = magnet.pose_for_field(&at, &field, branch.field_t, toward)?;
    let tip = predict_tip(magnet, &pose, wire, &tip_base)?;
    Ok(
        (nearest(&tip.tip_direction) == Some(child)).then_some(SteerPlan {
            magnet_pose: pose,
            field_turn_rad: turn,
            tip,
            tip_base,
        }),
    )
}
