//! Keep-out geometry: distances from the magnet to the head, the table and the C-arms.
//!
//! The magnet (a cylinder) is represented by its bounding sphere, radius `√(R² + (H/2)²)`
//! (70.7 mm for the default magnet). That is conservative: it overstates how close the magnet is
//! by up to `√(R² + (H/2)²) − min(R, H/2)` (20.7 mm) when a flat face or the side points at the
//! obstacle, and never understates it, so a clearance computed this way is always at least the
//! true one.
//!
//! Obstacles: the head as an axis-aligned ellipsoid (exact point distance by Eberly's bisection,
//! "Distance from a point to an ellipse, an ellipsoid, or a hyperellipsoid", 2013), the table as
//! an axis-aligned box, each C-arm as a capsule. Each distance comes with the outward unit normal
//! at the closest point, which the limit pipeline uses to find the approaching component.

use nalgebra::{Point3, Vector3};

/// One keep-out volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Obstacle {
    /// Axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre.
        center: Point3<f64>,
        /// Semi-axes along x, y, z (m).
        semi_axes: Vector3<f64>,
    },
    /// Axis-aligned box.
    Box {
        /// Centre.
        center: Point3<f64>,
        /// Half extents (m).
        half_extents: Vector3<f64>,
    },
    /// Capsule: the points within `radius` of the segment a–b.
    Capsule {
        /// Segment end.
        a: Point3<f64>,
        /// Segment end.
        b: Point3<f64>,
        /// Radius (m).
        radius: f64,
    },
}

/// Signed distance from a point to an obstacle's surface (negative inside) and the outward
/// unit normal there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceDistance {
    /// Metres; negative inside.
    pub distance: f64,
    /// Unit vector from the obstacle toward the point.
    pub normal: Vector3<f64>,
}

fn normalize_or(v: Vector3<f64>, fallback: Vector3<f64>) -> Vector3<f64> {
    let n = v.norm();
    if n > 1e-15 {
        v / n
    } else {
        fallback
    }
}

impl Obstacle {
    /// Distance from `p` to the surface.
    pub fn distance(&self, p: &Point3<f64>) -> SurfaceDistance {
        match *self {
            Obstacle::Ellipsoid { center, semi_axes } => {
                ellipsoid_distance(&(p - center), &semi_axes)
            }
            Obstacle::Box {
                center,
                half_extents,
            } => {
                let d = p - center;
                let q = d.abs() - half_extents;
                let outside = q.map(|c| c.max(0.0));
                let sign = d.map(|c| if c < 0.0 { -1.0 } else { 1.0 });
                if outside.norm() > 0.0 {
                    SurfaceDistance {
                        distance: outside.norm(),
                        normal: (outside / outside.norm()).component_mul(&sign),
                    }
                } else {
                    // Inside: the nearest face.
                    let (axis, depth) =
                        q.iter().enumerate().fold((0, f64::MIN), |best, (i, &v)| {
                            if v > best.1 {
                                (i, v)
                            } else {
                                best
                            }
                        });
                    let mut n = Vector3::zeros();
                    n[axis] = sign[axis];
                    SurfaceDistance {
                        distance: depth,
                        normal: n,
                    }
                }
            }
            Obstacle::Capsule { a, b, radius } => {
                let ab = b - a;
                let len2 = ab.norm_squared();
                let t = if len2 > 0.0 {
                    ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let closest = a + ab * t;
                let d = p - closest;
                SurfaceDistance {
                    distance: d.norm() - radius,
                    normal: normalize_or(d, Vector3::z()),
                }
            }
        }
    }
}

/// Eberly's robust distance to the ellipsoid `Σ (xᵢ/aᵢ)² = 1` from `y` (relative to its centre).
fn ellipsoid_distance(y: &Vector3<f64>, a: &Vector3<f64>) -> SurfaceDistance {
    let level = (y.x / a.x).powi(2) + (y.y / a.y).powi(2) + (y.z / a.z).powi(2);
    let gradient = Vector3::new(y.x / (a.x * a.x), y.y / (a.y * a.y), y.z / (a.z * a.z));
    if level <= 1.0 {
        // Inside (never the magnet's centre in practice): a conservative negative depth.
        let depth = (1.0 - level.sqrt()) * a.min();
        return SurfaceDistance {
            distance: -depth,
            normal: normalize_or(gradient, Vector3::z()),
        };
    }
    // Outside: the closest point is xᵢ = aᵢ² yᵢ / (t + aᵢ²) for the root t > 0 of
    // F(t) = Σ (aᵢ yᵢ / (t + aᵢ²))² − 1, which decreases on t > 0; F(a_max |y|) ≤ 0.
    let f = |t: f64| {
        (0..3)
            .map(|i| (a[i] * y[i] / (t + a[i] * a[i])).powi(2))
            .sum::<f64>()
            - 1.0
    };
    let (mut lo, mut hi) = (0.0, a.max() * y.norm());
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if f(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let t = 0.5 * (lo + hi);
    let closest = Vector3::new(
        a.x * a.x * y.x / (t + a.x * a.x),
        a.y * a.y * y.y / (t + a.y * a.y),
        a.z * a.z * y.z / (t + a.z * a.z),
    );
    let d = y - closest;
    SurfaceDistance {
        distance: d.norm(),
        normal: normalize_or(d, normalize_or(gradient, Vector3::z())),
    }
}

/// The nearest obstacle to a sphere of radius `r` at `center`: clearance (surface to surface)
/// and the outward normal, or `None` with no obstacles.
pub fn nearest_clearance(
    obstacles: &[Obstacle],
    center: &Point3<f64>,
    r: f64,
) -> Option<(usize, SurfaceDistance)> {
    obstacles
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let mut d = o.distance(center);
            d.distance -= r;
            (i, d)
        })
        .min_by(|a, b| a.1.distance.total_cmp(&b.1.distance))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_ellipsoid_is_exact() {
        let e = Obstacle::Ellipsoid {
            center: Point3::new(1.0, 0.0, 0.0),
            semi_axes: Vector3::new(0.1, 0.1, 0.1),
        };
        let d = e.distance(&Point3::new(1.0, 0.0, 0.5));
        assert!((d.distance - 0.4).abs() < 1e-12);
        assert!((d.normal - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn ellipsoid_distance_matches_brute_force() {
        let a = Vector3::new(0.115, 0.075, 0.095);
        let e = Obstacle::Ellipsoid {
            center: Point3::origin(),
            semi_axes: a,
        };
        for p in [
            Point3::new(0.2, 0.1, 0.15),
            Point3::new(0.0, 0.0, 0.3),
            Point3::new(-0.13, 0.02, 0.0),
            Point3::new(0.05, -0.2, 0.1),
        ] {
            let d = e.distance(&p);
            // Brute force over a fine parametrization of the surface.
            let mut best = f64::MAX;
            let n = 600;
            for i in 0..=n {
                let th = std::f64::consts::PI * i as f64 / n as f64;
                for j in 0..(2 * n) {
                    let ph = std::f64::consts::PI * j as f64 / n as f64;
                    let s = Point3::new(
                        a.x * th.sin() * ph.cos(),
                        a.y * th.sin() * ph.sin(),
                        a.z * th.cos(),
                    );
                    best = best.min((p - s).norm());
                }
            }
            assert!(
                d.distance <= best + 1e-9 && d.distance > best - 2e-4,
                "{p}: {} vs {best}",
                d.distance
            );
        }
    }

    #[test]
    fn box_and_capsule() {
        let b = Obstacle::Box {
            center: Point3::origin(),
            half_extents: Vector3::new(1.0, 1.0, 0.1),
        };
        let d = b.distance(&Point3::new(0.5, 0.5, 0.3));
        assert!((d.distance - 0.2).abs() < 1e-12 && (d.normal - Vector3::z()).norm() < 1e-12);
        let inside = b.distance(&Point3::new(0.0, 0.0, 0.05));
        assert!((inside.distance + 0.05).abs() < 1e-12);
        let c = Obstacle::Capsule {
            a: Point3::new(0.0, 0.0, 0.0),
            b: Point3::new(0.0, 1.0, 0.0),
            radius: 0.1,
        };
        let d = c.distance(&Point3::new(0.3, 0.5, 0.4));
        assert!((d.distance - 0.4).abs() < 1e-12);
        let beyond = c.distance(&Point3::new(0.0, 1.5, 0.0));
        assert!((beyond.distance - 0.4).abs() < 1e-12);
    }
}
