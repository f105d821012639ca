//! The vessel phantom and the guidewire's route through it (issue #7, the digital twin).
//!
//! A [`VesselTree`] is a tree of centerline polylines with radii: each segment starts where its
//! parent ends, and a segment without children is a dead end (a distal branch, an aneurysm
//! dome). The bundled [`VesselTree::left_ica_mca`] is modelled on the thesis' left ICA → MCA
//! path (Fig. 5-1, 5-9).
//!
//! A [`Wire`] is the guidewire's route: the segments it entered, from the root. It advances with
//! the inserted length; when its tip reaches a bifurcation it enters the child whose initial
//! direction is nearest the tip's direction, which the caller computes from the magnet pose with
//! [`crate::guidewire::predict_tip`] (the steering the thesis demonstrates: the magnet bends the
//! soft tip toward the wanted branch before it is advanced, section 5.2). Retracted behind a
//! bifurcation, the wire forgets the choice, so it can be steered again. At a dead end the wire
//! cannot advance further (its shape is clamped there and [`WireShape::at_dead_end`] is set).
//!
//! Frames: points are in the patient frame relative to the Circle of Willis, metres (x left,
//! y anterior, z head); the site places that origin at the supervisor's field target.

use nalgebra::{Point3, Unit, Vector3};

use crate::guidewire::TipPose;

/// An invalid vessel tree.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum VesselError {
    /// A segment has fewer than two points, a repeated point, or a non-finite coordinate.
    #[error("vessel segment {0} needs at least two distinct finite points")]
    BadPolyline(usize),
    /// A radius is not a positive finite number.
    #[error("vessel segment {0} radius must be positive and finite")]
    BadRadius(usize),
    /// A child index points nowhere, or not forward (the tree must be acyclic).
    #[error("vessel segment {parent} lists child {child}, which is not a later segment")]
    BadChild {
        /// The parent segment.
        parent: usize,
        /// The child index given.
        child: usize,
    },
    /// A child does not start where its parent ends (within 0.1 mm).
    #[error("vessel segment {child} does not start at the end of its parent {parent}")]
    Disconnected {
        /// The parent segment.
        parent: usize,
        /// The child.
        child: usize,
    },
    /// A segment other than the root has no parent, or more than one.
    #[error("vessel segment {0} must have exactly one parent")]
    Orphan(usize),
}

/// One centerline segment.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Its name (anatomy), for the docs and the viewer.
    pub name: String,
    /// Centerline points, metres.
    pub points: Vec<Point3<f64>>,
    /// Lumen radius, metres.
    pub radius_m: f64,
    /// Segments that branch off at its end.
    pub children: Vec<usize>,
    /// Arc length at each point from the segment's start, metres.
    arc: Vec<f64>,
}

impl Segment {
    /// A segment (checked by [`VesselTree::new`]).
    pub fn new(name: &str, points: Vec<Point3<f64>>, radius_m: f64, children: Vec<usize>) -> Self {
        let mut arc = Vec::with_capacity(points.len());
        let mut s = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                s += (p - points[i - 1]).norm();
            }
            arc.push(s);
        }
        Self {
            name: name.into(),
            points,
            radius_m,
            children,
            arc,
        }
    }

    /// Its length along the centerline, metres.
    pub fn length_m(&self) -> f64 {
        self.arc.last().copied().unwrap_or(0.0)
    }

    /// The point and unit tangent at arc length `s` (clamped to the segment).
    pub fn at(&self, s: f64) -> (Point3<f64>, Unit<Vector3<f64>>) {
        let s = s.clamp(0.0, self.length_m());
        let i = match self.arc.iter().position(|a| *a >= s) {
            Some(0) | None => 1.min(self.points.len() - 1),
            Some(i) => i,
        };
        let (a, b) = (self.points[i - 1], self.points[i]);
        let span = self.arc[i] - self.arc[i - 1];
        let f = if span > 0.0 {
            (s - self.arc[i - 1]) / span
        } else {
            0.0
        };
        (a + (b - a) * f, Unit::new_normalize(b - a))
    }
}

/// A tree of vessel segments; segment 0 is the root (where the wire enters).
#[derive(Debug, Clone, PartialEq)]
pub struct VesselTree {
    segments: Vec<Segment>,
}

impl VesselTree {
    /// Check and build a tree.
    pub fn new(segments: Vec<Segment>) -> Result<Self, VesselError> {
        let mut parents = vec![0usize; segments.len()];
        for (i, s) in segments.iter().enumerate() {
            let finite = s.points.iter().all(|p| p.iter().all(|c| c.is_finite()));
            let distinct = s.points.windows(2).all(|w| (w[1] - w[0]).norm() > 1e-9);
            if s.points.len() < 2 || !finite || !distinct {
                return Err(VesselError::BadPolyline(i));
            }
            if !(s.radius_m.is_finite() && s.radius_m > 0.0) {
                return Err(VesselError::BadRadius(i));
            }
            for &c in &s.children {
                if c <= i || c >= segments.len() {
                    return Err(VesselError::BadChild {
                        parent: i,
                        child: c,
                    });
                }
                parents[c] += 1;
            }
        }
        for (i, s) in segments.iter().enumerate() {
            for &c in &s.children {
                let end = s.points[s.points.len() - 1];
                if (segments[c].points[0] - end).norm() > 1e-4 {
                    return Err(VesselError::Disconnected {
                        parent: i,
                        child: c,
                    });
                }
            }
            if i > 0 && parents[i] != 1 {
                return Err(VesselError::Orphan(i));
            }
        }
        Ok(Self { segments })
    }

    /// The segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// The segment `child` branches off, or none (the root, or not a segment).
    pub fn parent(&self, child: usize) -> Option<usize> {
        self.segments
            .iter()
            .position(|s| s.children.contains(&child))
    }

    /// The phantom modelled on the thesis' left ICA → MCA path (Fig. 5-1, 5-9): the cervical and
    /// petrous ICA rising, the cavernous siphon, the terminus; there the ACA turns medially and
    /// up, the M1 segment runs laterally, and a small aneurysm sits at the terminus; M1 divides
    /// into superior and inferior M2 trunks. Radii from typical adult diameters (ICA 4 mm, M1
    /// 3 mm, M2 and ACA 2 mm); the aneurysm is a 5 mm dome on a short neck.
    pub fn left_ica_mca() -> Self {
        let p = |x: f64, y: f64, z: f64| Point3::new(x * 1e-3, y * 1e-3, z * 1e-3);
        let segments = vec![
            Segment::new(
                "ICA",
                vec![
                    p(20.0, 10.0, -90.0),
                    p(20.0, 8.0, -60.0),
                    p(18.0, 5.0, -35.0),
                    p(16.0, -5.0, -20.0),
                    p(15.0, -12.0, -12.0),
                    p(16.0, -8.0, -4.0),
                    p(17.0, 0.0, -8.0),
                    p(18.0, 4.0, -2.0),
                    p(18.0, 2.0, 4.0),
                ],
                2.0e-3,
                vec![1, 2, 3],
            ),
            Segment::new(
                "M1",
                vec![
                    p(18.0, 2.0, 4.0),
                    p(30.0, 1.0, 6.0),
                    p(42.0, 0.0, 8.0),
                    p(50.0, 0.0, 9.0),
                ],
                1.5e-3,
                vec![4, 5],
            ),
            Segment::new(
                "ACA",
                vec![p(18.0, 2.0, 4.0), p(10.0, 8.0, 10.0), p(4.0, 14.0, 20.0)],
                1.0e-3,
                vec![],
            ),
            Segment::new(
                "aneurysm",
                vec![p(18.0, 2.0, 4.0), p(17.5, 1.5, 9.0)],
                2.5e-3,
                vec![],
            ),
            Segment::new(
                "M2 superior",
                vec![p(50.0, 0.0, 9.0), p(58.0, -2.0, 18.0), p(64.0, -4.0, 30.0)],
                1.0e-3,
                vec![],
            ),
            Segment::new(
                "M2 inferior",
                vec![p(50.0, 0.0, 9.0), p(60.0, 2.0, 4.0), p(68.0, 4.0, -4.0)],
                1.0e-3,
                vec![],
            ),
        ];
        Self::new(segments).expect("the bundled phantom is a valid tree")
    }
}

/// The wire's shape for drawing and steering.
#[derive(Debug, Clone, PartialEq)]
pub struct WireShape {
    /// Points from the entry to the wire's end, along the route's centerline.
    pub points: Vec<Point3<f64>>,
    /// The inserted length actually inside the tree (clamped at 0 and at a dead end), metres.
    pub inserted_m: f64,
    /// The base and undeformed direction of the steerable tip (`tip_length_m` behind the end).
    pub tip: TipPose,
    /// The wire's end reached the end of a branch without children.
    pub at_dead_end: bool,
    /// The segments entered, from the root.
    pub route: Vec<usize>,
}

/// The guidewire's route through a [`VesselTree`].
#[derive(Debug, Clone, PartialEq)]
pub struct Wire {
    route: Vec<usize>,
    tip_length_m: f64,
}

impl Wire {
    /// A wire at the root whose steerable tip is `tip_length_m` long (default 4 mm,
    /// [`crate::guidewire::GuidewireConfig`]).
    pub fn new(tip_length_m: f64) -> Self {
        Self {
            route: vec![0],
            tip_length_m: tip_length_m.max(0.0),
        }
    }

    /// The segments entered so far.
    pub fn route(&self) -> &[usize] {
        &self.route
    }

    fn start_of(&self, tree: &VesselTree, depth: usize) -> f64 {
        self.route[..depth]
            .iter()
            .map(|&i| tree.segments[i].length_m())
            .sum()
    }

    /// The point and tangent at arc length `s` along the current route.
    fn point_at(&self, tree: &VesselTree, s: f64) -> (Point3<f64>, Unit<Vector3<f64>>) {
        let mut start = 0.0;
        for (k, &i) in self.route.iter().enumerate() {
            let seg = &tree.segments[i];
            if s <= start + seg.length_m() || k + 1 == self.route.len() {
                return seg.at(s - start);
            }
            start += seg.length_m();
        }
        tree.segments[0].at(0.0)
    }

    /// Move the wire to `inserted_m` along its route. Entering a bifurcation, `steer` is asked
    /// for the tip's direction given its undeformed pose there (the caller's magnet model); the
    /// child whose first direction is nearest it is entered. Retracted behind a bifurcation, the
    /// choice is forgotten. `tree` must be the tree the wire has always been used with.
    pub fn advance(
        &mut self,
        tree: &VesselTree,
        inserted_m: f64,
        mut steer: impl FnMut(&TipPose) -> Unit<Vector3<f64>>,
    ) -> WireShape {
        let mut s = if inserted_m.is_finite() {
            inserted_m.max(0.0)
        } else {
            0.0
        };
        // Retract past bifurcations.
        while self.route.len() > 1 && s < self.start_of(tree, self.route.len() - 1) {
            self.route.pop();
        }
        // Advance into branches.
        let mut at_dead_end = false;
        loop {
            let last = self.route[self.route.len() - 1];
            let end = self.start_of(tree, self.route.len());
            if s <= end {
                break;
            }
            let seg = &tree.segments[last];
            if seg.children.is_empty() {
                s = end;
                at_dead_end = true;
                break;
            }
            let (base, direction) = self.point_at(tree, (end - self.tip_length_m).max(0.0));
            let pointing = steer(&TipPose {
                base_m: base,
                direction,
            });
            let best = seg
                .children
                .iter()
                .copied()
                .max_by(|&a, &b| {
                    let da = tree.segments[a].at(0.0).1.dot(&pointing);
                    let db = tree.segments[b].at(0.0).1.dot(&pointing);
                    da.total_cmp(&db)
                })
                .unwrap_or(seg.children[0]);
            self.route.push(best);
        }
        self.shape(tree, s, at_dead_end)
    }

    fn shape(&self, tree: &VesselTree, s: f64, at_dead_end: bool) -> WireShape {
        let (base_m, direction) = self.point_at(tree, (s - self.tip_length_m).max(0.0));
        WireShape {
            points: self.route_points(tree, s),
            inserted_m: s,
            tip: TipPose { base_m, direction },
            at_dead_end,
            route: self.route.clone(),
        }
    }

    /// The centerline points of the route from the entry to arc length `s` (the last one
    /// interpolated at `s`).
    pub fn route_points(&self, tree: &VesselTree, s: f64) -> Vec<Point3<f64>> {
        let mut points = Vec::new();
        let mut start = 0.0;
        for &i in &self.route {
            let seg = &tree.segments[i];
            for (p, a) in seg.points.iter().zip(&seg.arc) {
                if start + a >= s {
                    break;
                }
                if points.last() != Some(p) {
                    points.push(*p);
                }
            }
            start += seg.length_m();
        }
        let (end, _) = self.point_at(tree, s.max(0.0));
        if points.last() != Some(&end) {
            points.push(end);
        }
        points
    }

    /// The point at arc length `s` along the route (the microcatheter's marker rides over the
    /// wire, so it is placed on the same route).
    pub fn point_on_route(&self, tree: &VesselTree, s: f64) -> Point3<f64> {
        self.point_at(tree, s.max(0.0)).0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toward(v: Vector3<f64>) -> impl FnMut(&TipPose) -> Unit<Vector3<f64>> {
        move |_| Unit::new_normalize(v)
    }

    #[test]
    fn the_phantom_is_a_connected_tree() {
        let t = VesselTree::left_ica_mca();
        assert_eq!(t.segments().len(), 6);
        let ica = &t.segments()[0];
        assert!(
            (ica.length_m() - 0.1157).abs() < 0.001,
            "{}",
            ica.length_m()
        );
        assert_eq!(ica.children, vec![1, 2, 3]);
    }

    #[test]
    fn the_wire_follows_the_centerline_and_enters_the_branch_it_points_to() {
        let t = VesselTree::left_ica_mca();
        let ica = t.segments()[0].length_m();
        let mut w = Wire::new(4e-3);
        let s = w.advance(&t, 0.05, toward(Vector3::z()));
        assert_eq!(s.route, vec![0]);
        assert!((s.inserted_m - 0.05).abs() < 1e-12);
        // The end lies on the centerline and the tip base 4 mm behind it.
        let (p, _) = t.segments()[0].at(0.05);
        assert!((s.points.last().unwrap() - p).norm() < 1e-12);
        let (b, _) = t.segments()[0].at(0.046);
        assert!((s.tip.base_m - b).norm() < 1e-12);
        // Pointing laterally (+x) at the terminus: M1. Then inferiorly at M1's end: M2 inferior.
        let s = w.advance(&t, ica + 0.005, toward(Vector3::x()));
        assert_eq!(s.route, vec![0, 1]);
        let m1 = t.segments()[1].length_m();
        let s = w.advance(&t, ica + m1 + 0.01, toward(Vector3::new(0.5, 0.0, -1.0)));
        assert_eq!(s.route, vec![0, 1, 5]);
        // Steering no longer matters once inside a branch.
        let s = w.advance(&t, ica + m1 + 0.012, toward(Vector3::z()));
        assert_eq!(s.route, vec![0, 1, 5]);
        // Pulled back into the ICA the choice is forgotten; pointing medially-up enters the ACA.
        let s = w.advance(&t, ica - 0.002, toward(Vector3::z()));
        assert_eq!(s.route, vec![0]);
        let s = w.advance(&t, ica + 0.003, toward(Vector3::new(-0.6, 0.5, 0.6)));
        assert_eq!(s.route, vec![0, 2]);
        // Pointing straight up at the terminus: the aneurysm, a dead end that stops the wire.
        w.advance(&t, 0.0, toward(Vector3::z()));
        let s = w.advance(&t, ica + 0.05, toward(Vector3::z()));
        assert_eq!(s.route, vec![0, 3]);
        assert!(s.at_dead_end);
        let dome = t.segments()[3].length_m();
        assert!((s.inserted_m - (ica + dome)).abs() < 1e-12);
    }

    #[test]
    fn the_steering_callback_sees_the_tip_at_the_bifurcation() {
        let t = VesselTree::left_ica_mca();
        let ica = t.segments()[0].length_m();
        let mut w = Wire::new(4e-3);
        let mut seen = Vec::new();
        w.advance(&t, ica + 0.001, |pose: &TipPose| {
            seen.push(*pose);
            Unit::new_normalize(Vector3::x())
        });
        assert_eq!(seen.len(), 1);
        let (b, d) = t.segments()[0].at(ica - 4e-3);
        assert!((seen[0].base_m - b).norm() < 1e-12);
        assert!((seen[0].direction.into_inner() - d.into_inner()).norm() < 1e-12);
    }

    #[test]
    fn bad_trees_and_bad_inputs_are_refused_or_clamped() {
        let p = |z: f64| Point3::new(0.0, 0.0, z);
        let e = VesselTree::new(vec![Segment::new("a", vec![p(0.0)], 1e-3, vec![])]);
        assert_eq!(e, Err(VesselError::BadPolyline(0)));
        let e = VesselTree::new(vec![Segment::new("a", vec![p(0.0), p(1.0)], 0.0, vec![])]);
        assert_eq!(e, Err(VesselError::BadRadius(0)));
        let e = VesselTree::new(vec![Segment::new("a", vec![p(0.0), p(1.0)], 1e-3, vec![0])]);
        assert!(matches!(e, Err(VesselError::BadChild { .. })));
        let e = VesselTree::new(vec![
            Segment::new("a", vec![p(0.0), p(1.0)], 1e-3, vec![1]),
            Segment::new("b", vec![p(2.0), p(3.0)], 1e-3, vec![]),
        ]);
        assert!(matches!(e, Err(VesselError::Disconnected { .. })));
        let e = VesselTree::new(vec![
            Segment::new("a", vec![p(0.0), p(1.0)], 1e-3, vec![]),
            Segment::new("b", vec![p(1.0), p(3.0)], 1e-3, vec![]),
        ]);
        assert_eq!(e, Err(VesselError::Orphan(1)));
        let t = VesselTree::left_ica_mca();
        let mut w = Wire::new(4e-3);
        for bad in [f64::NAN, -1.0, f64::NEG_INFINITY] {
            let s = w.advance(&t, bad, toward(Vector3::z()));
            assert_eq!(s.inserted_m, 0.0);
            assert_eq!(s.points.len(), 1);
        }
    }
}
