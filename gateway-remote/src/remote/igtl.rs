//! This console's OpenIGTLink server (issue #16): the frames as it shows them and the poses and
//! state from the site's scene, for a 3D Slicer on the operator's machine. Read-only.

use std::sync::Mutex;
use std::time::Duration;

use gateway_core::protocol::wire::{SiteScene, SiteState};
use gateway_core::supervisor::{Reason, State};

use super::views::Latest;

/// The console's OpenIGTLink server's pose and status rate: 20 Hz, the site's default
/// (`igtl.rate_hz`: Slicer's tracking panels refresh at about that).
pub(super) const IGTL_RATE_HZ: f64 = 20.0;
/// Its clients at once: 4 (a Slicer or two on the operator's own machine).
pub(super) const IGTL_MAX_CLIENTS: usize = 4;

/// A live frame this console showed, for its OpenIGTLink clients: placed where the site's
/// scene says its plane lies; none before the scene has said.
pub(super) fn igtl_frame(
    feed: &gateway_link::igtl::Feed,
    scene: &Mutex<Option<Latest<SiteScene>>>,
    f: &crate::viewer::Shown,
) {
    let h = &f.header;
    if h.kind != gateway_core::fluoro::Kind::Live {
        return;
    }
    let plane = scene.lock().ok().and_then(|s| {
        s.as_ref()?
            .0
            .fluoro_planes
            .get(usize::from(h.plane))
            .copied()
    });
    let Some(plane) = plane else { return };
    let age_ns = f.age_ms.map_or(0, |a| (a * 1e6) as u64);
    feed.on_frame(
        h.plane,
        gateway_link::igtl::PlaneFrame {
            id: h.id,
            unix_ns: gateway_link::clock::unix_nanos().saturating_sub(age_ns),
            geometry: plane.geometry(h.width, h.height),
            pixels: gateway_link::igtl::FramePixels::U8(f.pixels.clone()),
        },
    );
}

/// The magnet's and the tip's poses from the site's newest scene, and its state (received
/// `since_state` ago: a stale one is reported as a time-out, never as current), for this
/// console's OpenIGTLink clients (the site's own server sends the same from its loop).
pub(super) fn igtl_pose(
    scene: &SiteScene,
    state: &SiteState,
    since_state: Duration,
) -> Option<gateway_link::igtl::Pose> {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let [x, y, z, w] = scene.magnet_rotation?;
    let rotation =
        UnitQuaternion::from_quaternion(Quaternion::new(w.into(), x.into(), y.into(), z.into()));
    let v = |p: [f32; 3]| Vector3::new(p[0].into(), p[1].into(), p[2].into());
    let q = rotation.coords;
    let st = State::from_code(state.state)?;
    let reasons = Reason::from_bits_truncate(state.reasons);
    let (status, state_name) = gateway_core::igtl::console_status_of(st, reasons, since_state);
    let words = if state_name == "NoSiteState" {
        format!(
            "no state from the site for {} ms (the last said {}: {})",
            since_state.as_millis(),
            st.name(),
            gateway_core::panel::reason_words(reasons).join("; ")
        )
    } else {
        gateway_core::panel::reason_words(reasons).join("; ")
    };
    Some(gateway_link::igtl::Pose {
        unix_ns: gateway_link::clock::unix_nanos(),
        magnet: gateway_core::igtl::pose_rows(&rotation, v(scene.magnet_center)),
        magnet_quaternion: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
        tip: scene
            .tip
            .map(|[base, end]| gateway_core::igtl::tip_rows(v(base), v(end))),
        status,
        state: state_name,
        reasons: words,
    })
}
