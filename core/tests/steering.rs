//! Closed loop through the twin's models: a magnet pose planned for a chosen branch
//! ([`CylinderMagnet::pose_for_field`]) deflects the steerable tip ([`predict_tip`], thesis 2.4.3)
//! so that the wire, advanced through the bifurcation ([`Wire::advance`]), enters that branch —
//! for every branch of the left ICA → MCA phantom — and a pose planned for another branch does
//! not.

use gateway_core::guidewire::{predict_tip, Guidewire, TipPose};
use gateway_core::kinematics::{
    ArmModel, JointVector, REACH_AXIS_TOLERANCE_RAD, REACH_POSITION_TOLERANCE_M,
};
use gateway_core::magnet::CylinderMagnet;
use gateway_core::steer::{plan_branch, plan_every_branch, plan_for_arm, Branch, SteerError};
use gateway_core::supervisor::Settings;
use gateway_core::vessel::{VesselTree, Wire};
use nalgebra::{Isometry3, Point3, Vector3};

/// Field planned at the bifurcation, tesla: 30 mT, inside the thesis' working range (the tip
/// deflects strongly well below it; section 2.4).
const B_T: f64 = 0.030;

/// Branch `child` of `parent` with a field of [`B_T`], the magnet above the head (+z is cranial
/// in the phantom frame).
fn branch(tree: &VesselTree, parent: usize, child: usize) -> Branch<'_> {
    Branch {
        tree,
        parent,
        child,
        field_t: B_T,
        toward: Vector3::z(),
    }
}

/// The pose core plans for `child` of `parent` (`core::steer::plan_branch`).
fn plan(magnet: &CylinderMagnet, tree: &VesselTree, parent: usize, child: usize) -> Isometry3<f64> {
    plan_branch(magnet, &Guidewire::default(), &branch(tree, parent, child))
        .unwrap_or_else(|e| panic!("{e}"))
        .magnet_pose
}

/// Advance `wire` to `inserted_m` with the magnet at `pose`; returns the route.
fn advance(
    wire: &mut Wire,
    tree: &VesselTree,
    magnet: &CylinderMagnet,
    pose: &Isometry3<f64>,
    inserted_m: f64,
) -> Vec<usize> {
    let model = Guidewire::default();
    wire.advance(tree, inserted_m, |tip: &TipPose| {
        predict_tip(magnet, pose, &model, tip)
            .unwrap()
            .tip_direction
    })
    .route
}

#[test]
fn a_pose_planned_for_a_branch_steers_the_wire_into_it_and_only_it() {
    let tree = VesselTree::left_ica_mca();
    let magnet = CylinderMagnet::default();
    let model = Guidewire::default();
    let ica = tree.segments()[0].length_m();
    let m1 = tree.segments()[1].length_m();
    let past = 0.003;

    // At the ICA terminus: M1, ACA, the aneurysm.
    for child in [1, 2, 3] {
        let pose = plan(&magnet, &tree, 0, child);
        let (at, _) = tree.segments()[child].at(0.0);
        let b = magnet.field(&pose, &at).unwrap();
        assert!(
            (b.norm() - B_T).abs() < 1e-3 * B_T,
            "{child}: |B| {}",
            b.norm()
        );
        let mut wire = Wire::new(model.length_m());
        assert_eq!(
            advance(&mut wire, &tree, &magnet, &pose, ica + past),
            vec![0, child],
            "planned for {}",
            tree.segments()[child].name
        );
        // Pulled back behind the terminus and pushed again under a pose planned for another
        // branch, it goes there instead.
        assert_eq!(
            advance(&mut wire, &tree, &magnet, &pose, ica - 0.002),
            vec![0]
        );
        let other = if child == 1 { 2 } else { 1 };
        let route = advance(
            &mut wire,
            &tree,
            &magnet,
            &plan(&magnet, &tree, 0, other),
            ica + past,
        );
        assert_eq!(route, vec![0, other]);
    }

    // Into M1, then at its end into either M2 trunk: the operator re-plans at each bifurcation.
    for child in [4, 5] {
        let mut wire = Wire::new(model.length_m());
        let into_m1 = plan(&magnet, &tree, 0, 1);
        assert_eq!(
            advance(&mut wire, &tree, &magnet, &into_m1, ica + past),
            vec![0, 1]
        );
        let route = advance(
            &mut wire,
            &tree,
            &magnet,
            &plan(&magnet, &tree, 1, child),
            ica + m1 + past,
        );
        assert_eq!(
            route,
            vec![0, 1, child],
            "planned for {}",
            tree.segments()[child].name
        );
    }
}

#[test]
fn an_unreachable_field_is_an_error_not_a_pose() {
    let magnet = CylinderMagnet::default();
    let at = nalgebra::Point3::origin();
    assert!(magnet
        .pose_for_field(&at, &Vector3::x(), 10.0, &Vector3::z())
        .is_err());
    assert!(magnet
        .pose_for_field(&at, &Vector3::zeros(), B_T, &Vector3::z())
        .is_err());
    // The magnet ends up on the requested side, at the working distance.
    let pose = magnet
        .pose_for_field(&at, &Vector3::x(), B_T, &Vector3::new(-1.0, 0.0, 0.0))
        .unwrap();
    let d = magnet.working_distance_m(B_T).unwrap();
    assert!((pose.translation.vector - Vector3::new(-d, 0.0, 0.0)).norm() < 1e-12);
}

#[test]
fn the_arm_reaches_a_planned_pose_clear_of_the_keep_out_volumes_and_it_steers_the_wire() {
    // The phantom at the default field target, the arm from the simulator's start pose
    // (gateway-site's [sim] defaults), as `gateway-site plan steer` does.
    let start =
        JointVector::from_fn(|i, _| [0.0_f64, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i].to_radians());
    let arm = ArmModel::default();
    let settings = Settings::default_for(&arm);
    let origin = settings.field_target.coords;
    let tree = VesselTree::left_ica_mca();
    let magnet = settings.magnet;
    let model = Guidewire::default();
    let ica = tree.segments()[0].length_m();
    for child in [1, 2, 3] {
        let name = &tree.segments()[child].name;
        let p = plan_for_arm(&arm, &settings, &start, &model, &branch(&tree, 0, child))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(p.reach.position_error_m < REACH_POSITION_TOLERANCE_M);
        assert!(p.reach.axis_error_rad < REACH_AXIS_TOLERANCE_RAD);
        assert!(
            p.clearance_m >= settings.stop_distance,
            "{name}: {}",
            p.clearance_m
        );
        for i in 0..7 {
            assert!(p.reach.q[i] >= arm.lower_limits()[i] && p.reach.q[i] <= arm.upper_limits()[i]);
        }
        // Where the arm actually puts the magnet (its roll free), back in the phantom frame:
        // the same field at the branch, and the wire goes in.
        let mut reached = arm.forward(&p.reach.q).magnet;
        let centre = reached.translation.vector;
        reached.translation.vector -= origin;
        let (at, _) = tree.segments()[child].at(0.0);
        let b = magnet.field(&reached, &at).unwrap();
        assert!((b.norm() - B_T).abs() < 1e-2 * B_T, "|B| {}", b.norm());
        let mut wire = Wire::new(model.length_m());
        assert_eq!(
            advance(&mut wire, &tree, &magnet, &reached, ica + 0.003),
            vec![0, child],
            "reached pose for {name}"
        );
        println!(
            "{name}: field turned {:.0}°, magnet at ({:.1}, {:.1}, {:.1}) mm with {:.1} mm clearance, \
             reached in {} iterations ({:.3} mm, {:.3}°); passed over {} too close, {} out of reach",
            p.plan.field_turn_rad.to_degrees(),
            centre.x * 1e3,
            centre.y * 1e3,
            centre.z * 1e3,
            p.clearance_m * 1e3,
            p.reach.iterations,
            p.reach.position_error_m * 1e3,
            p.reach.axis_error_rad.to_degrees(),
            p.passed_over.0,
            p.passed_over.1
        );
    }
    // Not a branch, and out of reach: errors, not poses.
    assert!(matches!(
        plan_branch(&magnet, &model, &branch(&tree, 0, 4)),
        Err(SteerError::NotABranch { .. })
    ));
    let far = Point3::new(3.0, 0.0, 0.0);
    assert!(arm.reach_magnet(&start, &far, &Vector3::z_axis()).is_err());
}

#[test]
fn the_site_plans_every_branch_it_can_and_says_why_not_for_the_others() {
    let start =
        JointVector::from_fn(|i, _| [0.0_f64, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i].to_radians());
    let arm = ArmModel::default();
    let settings = Settings::default_for(&arm);
    let tree = VesselTree::left_ica_mca();
    let model = Guidewire::default();
    let plans = plan_every_branch(&arm, &settings, &start, &model, &tree, B_T);
    // Every segment but the root is a branch of something, in the tree's order.
    let names: Vec<&str> = tree.segments()[1..]
        .iter()
        .map(|s| s.name.as_str())
        .collect();
    assert_eq!(
        plans.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(),
        names
    );
    for (child, (name, plan)) in (1..).zip(&plans) {
        let parent = tree.parent(child).unwrap();
        let alone = plan_for_arm(
            &arm,
            &settings,
            &start,
            &model,
            &branch(&tree, parent, child),
        );
        assert_eq!(plan, &alone, "{name}");
        if let Ok(p) = plan {
            let pose = p.planned_pose(format!("steer into {name}"));
            assert!((pose.moment_axis.norm() - 1.0).abs() < 1e-12);
            let reached = arm.forward(&p.reach.q).magnet.translation.vector;
            assert!((reached - pose.position.coords).norm() < REACH_POSITION_TOLERANCE_M);
        }
        println!(
            "{name}: {}",
            plan.as_ref()
                .map_or_else(|e| e.to_string(), |_| "planned".into())
        );
    }
    assert_eq!(tree.parent(0), None, "the root branches off nothing");
    // The three branches off the ICA are always within reach from the start pose.
    assert!(plans[..3].iter().all(|(_, p)| p.is_ok()));
}
