//! Closed loop through the twin's models: a magnet pose planned for a chosen branch
//! ([`CylinderMagnet::pose_for_field`]) deflects the steerable tip ([`predict_tip`], thesis 2.4.3)
//! so that the wire, advanced through the bifurcation ([`Wire::advance`]), enters that branch —
//! for every branch of the left ICA → MCA phantom — and a pose planned for another branch does
//! not.

use gateway_core::guidewire::{predict_tip, Guidewire, TipPose};
use gateway_core::magnet::CylinderMagnet;
use gateway_core::vessel::{VesselTree, Wire};
use nalgebra::{Isometry3, Unit, Vector3};

/// Field planned at the bifurcation, tesla: 30 mT, inside the thesis' working range (the tip
/// deflects strongly well below it; section 2.4).
const B_T: f64 = 0.030;

/// The magnet above the head (+z is cranial in the phantom frame).
fn above() -> Vector3<f64> {
    Vector3::z()
}

/// Plan the pose for `child` of `parent` in closed loop through the tip model: the field in the
/// plane of the tip's undeformed direction and the branch's first direction, turned from the tip
/// towards the branch and beyond in 5° steps, until the predicted deflected tip points nearer to
/// the branch than to any sibling (the elastica bends the tip only part of the way to the
/// field, so a field along the branch is not always enough).
fn plan(magnet: &CylinderMagnet, tree: &VesselTree, parent: usize, child: usize) -> Isometry3<f64> {
    let model = Guidewire::default();
    let seg = &tree.segments()[parent];
    let (base, t) = seg.at(seg.length_m() - model.length_m());
    let (at, d) = tree.segments()[child].at(0.0);
    let t = t.into_inner();
    let across = (d.into_inner() - t * t.dot(&d)).normalize();
    let nearest = |dir: &Vector3<f64>| {
        seg.children
            .iter()
            .copied()
            .max_by(|a, b| {
                let da = tree.segments()[*a].at(0.0).1.dot(dir);
                let db = tree.segments()[*b].at(0.0).1.dot(dir);
                da.total_cmp(&db)
            })
            .unwrap()
    };
    for step in 0..=34 {
        let alpha = (step as f64 * 5.0).to_radians();
        let field = t * alpha.cos() + across * alpha.sin();
        let pose = magnet.pose_for_field(&at, &field, B_T, &above()).unwrap();
        let tip = TipPose {
            base_m: base,
            direction: Unit::new_normalize(t),
        };
        let p = predict_tip(magnet, &pose, &model, &tip).unwrap();
        if nearest(&p.tip_direction) == child {
            return pose;
        }
    }
    panic!(
        "no field in the plane steers into {}",
        tree.segments()[child].name
    );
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
        .pose_for_field(&at, &Vector3::x(), 10.0, &above())
        .is_err());
    assert!(magnet
        .pose_for_field(&at, &Vector3::zeros(), B_T, &above())
        .is_err());
    // The magnet ends up on the requested side, at the working distance.
    let pose = magnet
        .pose_for_field(&at, &Vector3::x(), B_T, &Vector3::new(-1.0, 0.0, 0.0))
        .unwrap();
    let d = magnet.working_distance_m(B_T).unwrap();
    assert!((pose.translation.vector - Vector3::new(-d, 0.0, 0.0)).norm() < 1e-12);
}
