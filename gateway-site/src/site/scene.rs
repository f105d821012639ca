//! The 3D scene for the consoles (issue #14): the site's own arm, magnet, keep-out volumes and
//! twin, so that a console draws the site as it is configured and never a layout of its own.

use gateway_core::kinematics::ForwardKinematics;
use gateway_core::protocol::site_to_remote::{
    ScenePlane, ScenePose, MAX_POSE_NAME, MAX_SCENE_POINTS, MAX_SCENE_POSES,
};
use gateway_core::protocol::wire::{SceneObstacle, SiteScene};
use gateway_core::supervisor::keepout::Obstacle;
use gateway_core::supervisor::Settings;
use gateway_core::time::Time;
use nalgebra::{Point3, Vector3};

use crate::imaging::WireView;

/// Scenes per second: 5 (a 3D view of a magnet moving at most 25 mm/s steps 5 mm between
/// scenes; the state, at 50 Hz, carries what a stop needs).
pub const SCENE_RATE_HZ: f64 = 5.0;

/// Millimetres, rounded to 0.1 mm (the scene's JSON stays small).
fn mm(p: &Point3<f64>) -> [f32; 3] {
    let r = |v: f64| ((v * 1e4).round() / 10.0) as f32;
    [r(p.x), r(p.y), r(p.z)]
}

/// Millimetres at f32's precision, unrounded: the poses a console's OpenIGTLink server sends
/// (the magnet's centre, the tip) are the site's own, not a drawing's 0.1 mm.
fn mm_exact(p: &Point3<f64>) -> [f32; 3] {
    [(p.x * 1e3) as f32, (p.y * 1e3) as f32, (p.z * 1e3) as f32]
}

fn mm_v(v: &Vector3<f64>) -> [f32; 3] {
    mm(&Point3::from(*v))
}

/// The scene at a tick, with the tick's |B| at the target (T) and clearance (m).
pub fn build(
    now: Time,
    (target_field_t, clearance_m): (f64, f64),
    fk: &ForwardKinematics,
    settings: &Settings,
    wire: Option<WireView>,
    (fluoro_stream, fluoro_planes): (Option<u64>, &[ScenePlane]),
) -> SiteScene {
    let magnet = Point3::from(fk.magnet.translation.vector);
    let axis = fk.magnet.rotation * Vector3::z();
    let mut arm: Vec<[f32; 3]> = fk.joint_origins.iter().map(mm).collect();
    arm.push(mm(&Point3::from(fk.flange.translation.vector)));
    arm.push(mm(&magnet));
    let obstacles = settings
        .obstacles
        .iter()
        .take(gateway_core::protocol::site_to_remote::MAX_SCENE_OBSTACLES)
        .map(|o| match *o {
            Obstacle::Ellipsoid { center, semi_axes } => SceneObstacle::Ellipsoid {
                center: mm(&center),
                semi_axes: mm_v(&semi_axes),
            },
            Obstacle::Box {
                center,
                half_extents,
            } => SceneObstacle::Box {
                center: mm(&center),
                half_extents: mm_v(&half_extents),
            },
            Obstacle::Capsule { a, b, radius } => SceneObstacle::Capsule {
                a: mm(&a),
                b: mm(&b),
                radius: (radius * 1e3) as f32,
            },
        })
        .collect();
    let (route, tip) = match wire {
        Some(w) => {
            // Every n-th point, the last one kept: at most MAX_SCENE_POINTS.
            let n = w.route.len().div_ceil(MAX_SCENE_POINTS - 1).max(1);
            let mut route: Vec<[f32; 3]> = w.route.iter().step_by(n).map(mm).collect();
            if let Some(last) = w.route.last() {
                if w.route.len() > 1 && (w.route.len() - 1) % n != 0 {
                    route.push(mm(last));
                }
            }
            (route, w.tip.map(|[a, b]| [mm_exact(&a), mm_exact(&b)]))
        }
        None => (Vec::new(), None),
    };
    let poses = settings
        .planned_poses
        .iter()
        .take(MAX_SCENE_POSES)
        .map(|p| ScenePose {
            name: cut(&p.name, MAX_POSE_NAME),
            center: mm(&p.position),
            axis: unit(&p.moment_axis),
        })
        .collect();
    let m = &settings.magnet;
    SiteScene {
        site_time_ns: now.as_nanos(),
        arm,
        magnet_center: mm_exact(&magnet),
        magnet_axis: unit(&axis),
        magnet_size: [
            (m.radius_m() * 1e3) as f32,
            (m.half_height_m() * 1e3) as f32,
        ],
        target: mm(&settings.field_target),
        field_mt: [
            (target_field_t * 1e3) as f32,
            (settings.max_field * 1e3) as f32,
        ],
        working_distance_mm: ((magnet - settings.field_target).norm() * 1e3) as f32,
        clearance_mm: (clearance_m * 1e3) as f32,
        obstacles,
        wire: route,
        tip,
        poses,
        fluoro_stream,
        // Set by the control loop, which holds the stream of its signed states.
        // What a console's link is judged by (issue #17: its pre-flight reads it here).
        policy: Some(settings.link_policy()),
        magnet_rotation: {
            let q = fk.magnet.rotation.coords;
            Some([q.x as f32, q.y as f32, q.z as f32, q.w as f32])
        },
        fluoro_planes: fluoro_planes.iter().take(2).copied().collect(),
    }
}

fn unit(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// `name`, cut to at most `max` bytes at a character boundary.
fn cut(name: &str, max: usize) -> String {
    let mut end = name.len().min(max);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name[..end].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use gateway_core::kinematics::{ArmModel, JointVector};
    use gateway_core::protocol::wire::{encode_site_to_remote, seal, unseal, SiteToRemote};
    use gateway_core::protocol::SessionId;

    /// The run key and the site's key name the tests seal under, as a console has them from its
    /// Accept.
    fn run() -> gateway_core::secret::RunKey {
        gateway_core::secret::RunKey([0; 32])
    }
    const SITE: &str = "localhost";
    fn sealer() -> gateway_core::secret::Sealer {
        gateway_core::secret::Sealer::new(&run(), SITE)
    }

    #[test]
    fn the_largest_scene_fits_a_seal_and_opens() {
        let arm = ArmModel::default();
        let mut settings = Settings::default_for(&arm);
        // More planned poses than a scene lists, with long names of several-byte characters.
        settings.planned_poses = (0..20)
            .map(|i| gateway_core::supervisor::config::PlannedPose {
                name: format!("{i} {}", "é".repeat(40)),
                position: Point3::new(-1234.5678, -2345.678, -3456.789 + i as f64),
                moment_axis: Vector3::new(-0.577_350_269, -0.577_350_269, -0.577_350_269),
            })
            .collect();
        let fk = arm.forward(&JointVector::from_fn(|i, _| 0.1 * i as f64));
        // A long route, far from the origin (the longest numbers), and a tip.
        let far = |i: usize| Point3::new(-1234.5678 + i as f64 * 1e-3, -2345.678, -3456.789);
        let wire = WireView {
            route: (0..5000).map(far).collect(),
            tip: Some([far(1), far(2)]),
        };
        let scene = build(
            Time::from_millis(1),
            (0.05, 0.1),
            &fk,
            &settings,
            Some(wire),
            (
                Some(u64::MAX),
                &[ScenePlane {
                    detector_px: u16::MAX,
                    spacing_mm: -1234.5678,
                    directions: [[-0.577_350_3; 3]; 3],
                    centre: [-1234.5678, -2345.678, -3456.789],
                }; 2],
            ),
        );
        assert!(scene.wire.len() <= MAX_SCENE_POINTS);
        assert_eq!(scene.fluoro_stream, Some(u64::MAX));
        assert_eq!(scene.wire.last(), Some(&mm(&far(4999))));
        assert_eq!(scene.poses.len(), MAX_SCENE_POSES);
        assert!(
            scene.poses[7].name.starts_with("7 é") && scene.poses[7].name.len() <= MAX_POSE_NAME
        );
        assert_eq!(scene.check(), Ok(()));
        let msg = SiteToRemote::Scene(Box::new(scene));
        let inner = encode_site_to_remote(&msg).len();
        assert!(
            inner < gateway_core::protocol::wire::MAX_SEALED_LEN,
            "{inner} bytes"
        );
        let k = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[3; 32]);
        let sealed = seal(&msg, [(SessionId(1), &k)], &mut sealer());
        assert_eq!(unseal(&sealed, SessionId(1), &k, &run(), SITE), Ok(msg));
    }
}
