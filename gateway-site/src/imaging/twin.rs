//! The digital twin's fluoroscopy: what the simulated C-arms see of the patient.
//!
//! The vessel phantom ([`VesselTree::left_ica_mca`]) sits with its origin (the Circle of Willis)
//! at the supervisor's field target, axes parallel to the robot base frame. The guidewire runs
//! along the centerline to the arc length given by its drive's position (less
//! `sim.entry_offset_mm`); entering a bifurcation it takes the branch nearest the direction its
//! steerable tip points in, computed from the magnet pose with [`predict_tip`] (thesis 2.4.3); the
//! drawn tip is the predicted deflected one. The microcatheter's marker rides on the same route
//! at its own drive's arc length, never ahead of the wire. The magnet is drawn where the arm's
//! forward kinematics puts it, when it is in a plane's field of view.

use nalgebra::{Point3, Unit, Vector3};

use gateway_core::guidewire::{predict_tip, Guidewire, TipPose};
use gateway_core::kinematics::ArmModel;
use gateway_core::magnet::CylinderMagnet;
use gateway_core::vessel::{VesselTree, Wire, WireShape};

use super::xray::{vessel_lines, CArm, Exposure, Renderer, Scene};
use super::{FluoroSource, SourceFrame, TwinInput, WireView};
use crate::config::SiteConfig;

/// The display window of the simulated 12-bit frames: 0 black, just above the background white.
pub const SIM_WINDOW: (u16, u16) = (0, 3600);

/// The simulated biplane C-arm.
pub struct SimFluoro {
    arm: ArmModel,
    magnet: CylinderMagnet,
    wire_model: Guidewire,
    tree: VesselTree,
    wire: Wire,
    origin: Point3<f64>,
    offset_m: f64,
    renderers: Vec<Renderer>,
    last_wire: Option<WireView>,
}

impl SimFluoro {
    /// The twin `config` describes (planes, pixels, seed from `[fluoro]`).
    pub fn new(config: &SiteConfig) -> Self {
        let f = &config.file.fluoro;
        let tree = VesselTree::left_ica_mca();
        let lines = vessel_lines(&tree);
        let iso = Point3::new(
            f.isocentre_mm[0] * 1e-3,
            f.isocentre_mm[1] * 1e-3,
            f.isocentre_mm[2] * 1e-3,
        );
        let renderers = f
            .planes
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let carm = CArm {
                    lao_deg: p.lao_deg,
                    cranial_deg: p.cranial_deg,
                    pixels: f.pixels,
                    ..CArm::default()
                };
                Renderer::new(carm, iso, &lines, Exposure::default(), f.seed + i as u64)
            })
            .collect();
        let wire_model = Guidewire::default();
        Self {
            arm: config.arm.clone(),
            magnet: config.settings.magnet,
            wire: Wire::new(wire_model.length_m()),
            wire_model,
            tree,
            origin: config.settings.field_target,
            offset_m: config.file.sim.entry_offset_mm * 1e-3,
            renderers,
            last_wire: None,
        }
    }

    /// The scene in the patient frame, and the wire's shape.
    pub fn scene(&mut self, input: &TwinInput) -> (Scene, WireShape) {
        let magnet_pose = self.arm.forward(&input.q).magnet;
        let origin = self.origin;
        let (magnet, wire_model) = (&self.magnet, &self.wire_model);
        // The tip's direction under the field: the deflected tangent, or the undeformed one if
        // the model cannot be evaluated there (inside the magnet, non-finite input).
        let steer = |pose: &TipPose| -> Unit<Vector3<f64>> {
            let world = TipPose {
                base_m: pose.base_m + origin.coords,
                direction: pose.direction,
            };
            predict_tip(magnet, &magnet_pose, wire_model, &world)
                .map(|p| p.tip_direction)
                .unwrap_or(pose.direction)
        };
        let shape = self
            .wire
            .advance(&self.tree, input.guidewire_m - self.offset_m, steer);
        let world_tip = TipPose {
            base_m: shape.tip.base_m + origin.coords,
            direction: shape.tip.direction,
        };
        let points = match predict_tip(magnet, &magnet_pose, wire_model, &world_tip) {
            // The steerable segment drawn deflected: the centerline up to its base, then its
            // predicted end.
            Ok(p) => {
                let base_s = (shape.inserted_m - wire_model.length_m()).max(0.0);
                let mut points = self.wire.route_points(&self.tree, base_s);
                let base = points.last().copied();
                self.last_wire = Some(WireView {
                    route: points.iter().map(|q| q + origin.coords).collect(),
                    tip: base.map(|b| [b + origin.coords, p.tip_m]),
                });
                points.push(p.tip_m - origin.coords);
                points
            }
            Err(_) => {
                self.last_wire = Some(WireView {
                    route: shape.points.iter().map(|q| q + origin.coords).collect(),
                    tip: None,
                });
                shape.points.clone()
            }
        };
        let catheter_s = (input.catheter_m - self.offset_m).clamp(0.0, shape.inserted_m);
        let scene = Scene {
            vessels: Vec::new(),
            guidewire: points,
            catheter_marker: Some(self.wire.point_on_route(&self.tree, catheter_s)),
            magnet: Some((
                Point3::from(magnet_pose.translation.vector - origin.coords),
                self.magnet.radius_m().max(self.magnet.half_height_m()),
            )),
        };
        (scene, shape)
    }
}

impl FluoroSource for SimFluoro {
    fn planes(&self) -> u8 {
        self.renderers.len() as u8
    }

    fn wire(&self) -> Option<WireView> {
        self.last_wire.clone()
    }

    fn pulse(&mut self, input: &TwinInput) -> Vec<SourceFrame> {
        let (scene, _) = self.scene(input);
        self.renderers
            .iter_mut()
            .enumerate()
            .map(|(plane, r)| {
                let pixels = r.frame(&scene);
                sim_frame(plane, r, pixels)
            })
            .collect()
    }

    fn roadmaps(&mut self) -> Vec<SourceFrame> {
        self.renderers
            .iter()
            .enumerate()
            .map(|(plane, r)| sim_frame(plane, r, r.roadmap()))
            .collect()
    }
}

/// A simulated plane's 12-bit image as a source frame.
fn sim_frame(plane: usize, r: &Renderer, pixels: Vec<u16>) -> SourceFrame {
    let side = r.carm().pixels as u16;
    SourceFrame {
        plane: plane as u8,
        width: side,
        height: side,
        bits: 12,
        window: SIM_WINDOW,
        pixels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn the_wire_follows_its_drive_the_marker_rides_behind_and_both_planes_are_drawn() {
        let config = SiteConfig::from_toml("[fluoro]\npixels = 128\n", Path::new(".")).unwrap();
        let mut sim = SimFluoro::new(&config);
        let tree = VesselTree::left_ica_mca();
        let input = TwinInput {
            q: config.start,
            guidewire_m: 0.1,
            catheter_m: 0.05,
        };
        let (scene, shape) = sim.scene(&input);
        assert!((shape.inserted_m - 0.1).abs() < 1e-12);
        assert_eq!(shape.route, vec![0]);
        let (marker, _) = tree.segments()[0].at(0.05);
        assert!((scene.catheter_marker.unwrap() - marker).norm() < 1e-9);
        // The drawn wire starts at the entry and ends within a tip length of the centerline end.
        let (end, _) = tree.segments()[0].at(0.1);
        assert_eq!(scene.guidewire[0], tree.segments()[0].points[0]);
        let drawn_end = *scene.guidewire.last().unwrap();
        assert!((drawn_end - end).norm() <= Guidewire::default().length_m() + 1e-9);
        // The magnet where the arm's kinematics put it, in the phantom frame.
        let fk = config.arm.forward(&config.start);
        let (m, _) = scene.magnet.unwrap();
        let expected = fk.magnet.translation.vector - config.settings.field_target.coords;
        assert!((m.coords - expected).norm() < 1e-12);

        // Past the terminus the wire is in the child its deflected tip points to.
        let ica = tree.segments()[0].length_m();
        let past = TwinInput {
            guidewire_m: ica + 0.004,
            ..input
        };
        let (_, shape) = sim.scene(&past);
        assert_eq!(shape.route.len(), 2);
        let base = tree.segments()[0].at(ica - Guidewire::default().length_m());
        let pose = TipPose {
            base_m: base.0 + config.settings.field_target.coords,
            direction: base.1,
        };
        let tip = predict_tip(
            &config.settings.magnet,
            &fk.magnet,
            &Guidewire::default(),
            &pose,
        )
        .unwrap();
        let best = tree.segments()[0]
            .children
            .iter()
            .copied()
            .max_by(|a, b| {
                let da = tree.segments()[*a].at(0.0).1.dot(&tip.tip_direction);
                let db = tree.segments()[*b].at(0.0).1.dot(&tip.tip_direction);
                da.total_cmp(&db)
            })
            .unwrap();
        assert_eq!(shape.route[1], best);
        // The catheter never leads the wire.
        let ahead = TwinInput {
            catheter_m: 0.2,
            ..past
        };
        let (scene, shape) = sim.scene(&ahead);
        let tip_end = sim.wire.point_on_route(&tree, shape.inserted_m);
        assert!((scene.catheter_marker.unwrap() - tip_end).norm() < 1e-9);

        let frames = sim.pulse(&past);
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[1].plane, 1);
        assert!(frames
            .iter()
            .all(|f| f.pixels.len() == 128 * 128 && f.bits == 12 && f.window == SIM_WINDOW));
        // The two planes see the scene from different angles: different images.
        assert_ne!(frames[0].pixels, frames[1].pixels);
        let roads = sim.roadmaps();
        assert_eq!(roads.len(), 2);
        // The roadmap is noise-free: the background is exactly the exposure's level.
        assert_eq!(roads[0].pixels[0], 3000);
        assert!(
            roads[0].pixels.iter().any(|v| *v < 2000),
            "vessels are dark"
        );
    }
}
