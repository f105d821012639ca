//! The console's stalest-plane rule: what every command reports as the frame shown.
//!
//! Each plane's newest live frame shown is kept; a command reports the **stalest** of them, so
//! one plane frozen while the other runs still ages the view (docs/hazards.md H-03b), and
//! nothing at all until every plane of the stream has been shown. A new stream (the site or its
//! source restarted: its clock and ids start again) replaces the old one's frames, which the new
//! site has never captured.

use super::{FrameHeader, Kind};
use crate::protocol::remote_to_site::ShownFrame;
use crate::time::Time;

/// Per plane, the newest live frame shown.
#[derive(Debug, Clone, Default)]
pub struct ShownPlanes {
    /// (stream, capture time, frame) per plane.
    newest: [Option<(u64, Time, ShownFrame)>; 2],
    /// Planes the current stream carries (1 or 2).
    planes: u8,
}

impl ShownPlanes {
    /// A frame with this header was shown (painted). Roadmaps do not count: they are not live.
    pub fn on_shown(&mut self, h: &FrameHeader) {
        if h.kind != Kind::Live {
            return;
        }
        if self.newest.iter().flatten().any(|(st, ..)| *st != h.stream) {
            self.newest = [None, None];
        }
        self.planes = h.planes;
        let plane = usize::from(h.plane.min(1));
        if self.newest[plane].is_none_or(|(_, t, _)| h.captured >= t) {
            self.newest[plane] = Some((
                h.stream,
                h.captured,
                ShownFrame {
                    plane: h.plane,
                    id: h.id,
                },
            ));
        }
    }

    /// The id of the newest live frame shown on `plane`, if any.
    pub fn newest(&self, plane: usize) -> Option<u64> {
        self.newest.get(plane)?.map(|(_, _, f)| f.id)
    }

    /// What a command reports: the stalest plane's newest frame; None until every plane of the
    /// stream has been shown.
    pub fn report(&self) -> Option<ShownFrame> {
        let mut stalest: Option<(Time, ShownFrame)> = None;
        for p in 0..usize::from(self.planes.clamp(1, 2)) {
            let (_, captured, frame) = self.newest[p]?;
            if stalest.is_none_or(|(t, _)| captured < t) {
                stalest = Some((captured, frame));
            }
        }
        stalest.map(|(_, f)| f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fluoro::frame_id;

    fn live(stream: u64, planes: u8, plane: u8, pulse: u64) -> FrameHeader {
        crate::fluoro::test_live_header(stream, planes, plane, pulse)
    }

    fn shown(pulse: u64, plane: u8) -> Option<ShownFrame> {
        Some(ShownFrame {
            plane,
            id: frame_id(pulse, plane),
        })
    }

    #[test]
    fn the_stalest_plane_is_reported_and_nothing_before_both_are_shown() {
        let mut s = ShownPlanes::default();
        assert_eq!(s.report(), None);
        s.on_shown(&live(1, 2, 0, 1));
        assert_eq!(s.report(), None, "plane B never shown");
        s.on_shown(&live(1, 2, 1, 1));
        assert_eq!(
            s.report(),
            shown(1, 0),
            "same pulse: either, the first found"
        );
        // Plane A runs on to pulse 100 while plane B stays frozen at pulse 1.
        for pulse in 2..=100 {
            s.on_shown(&live(1, 2, 0, pulse));
        }
        assert_eq!(
            s.report(),
            shown(1, 1),
            "the frozen plane is what the view's age is"
        );
        s.on_shown(&live(1, 2, 1, 99));
        assert_eq!(s.report(), shown(99, 1));
    }

    #[test]
    fn an_older_frame_never_replaces_a_newer_and_roadmaps_do_not_count() {
        let mut s = ShownPlanes::default();
        s.on_shown(&live(1, 1, 0, 10));
        s.on_shown(&live(1, 1, 0, 9));
        assert_eq!(s.report(), shown(10, 0));
        let mut road = live(1, 1, 0, 50);
        road.kind = Kind::Roadmap;
        s.on_shown(&road);
        assert_eq!(s.report(), shown(10, 0), "a roadmap is not a fresh view");
    }

    #[test]
    fn a_new_stream_replaces_the_old_one_frames() {
        let mut s = ShownPlanes::default();
        s.on_shown(&live(1, 2, 0, 500));
        s.on_shown(&live(1, 2, 1, 500));
        // The site restarted: stream 2 starts again from pulse 1 with a new clock.
        s.on_shown(&live(2, 2, 0, 1));
        assert_eq!(s.report(), None, "the new stream's plane B not shown yet");
        s.on_shown(&live(2, 2, 1, 1));
        assert_eq!(s.report(), shown(1, 0));
    }
}
