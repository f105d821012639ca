//! Synthetic fluoroscopy (issue #7, first part): a C-arm's projection of the scene into a
//! 12-bit image, as the simulator's fluoroscopy source will produce it.
//!
//! Geometry: a point source and a flat detector on a C-arm rotating about the isocentre; the
//! angles are the clinical ones (LAO/RAO about the patient's long axis, cranial/caudal about the
//! left–right axis; e.g. CRA 28° / RAO 12.5°). Image formation: a 12-bit background, each object
//! attenuating the pixels it covers (the vessel roadmap faintly, as a DSA-like roadmap; the
//! radiopaque guidewire and the catheter marker darkly; the magnet almost completely), then
//! quantum noise drawn from a seeded generator (Gaussian approximation of Poisson statistics at
//! the configured photon count), so a frame repeats exactly from its seed.

use nalgebra::{Point3, Rotation3, Vector3};

use gateway_core::sim::SimRng;

/// A C-arm plane's geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct CArm {
    /// Rotation about the patient's long (head–foot) axis, degrees: + LAO, − RAO.
    pub lao_deg: f64,
    /// Rotation about the left–right axis, degrees: + cranial, − caudal.
    pub cranial_deg: f64,
    /// Source to isocentre, m. Default 0.75 m (typical neuro C-arm).
    pub source_iso_m: f64,
    /// Source to detector, m. Default 1.2 m.
    pub source_detector_m: f64,
    /// Detector size (square), m. Default 0.30 m (a 30 cm flat panel).
    pub detector_m: f64,
    /// Pixels per side. Default 1024 (thesis 5.1).
    pub pixels: usize,
}

impl Default for CArm {
    fn default() -> Self {
        Self {
            lao_deg: 0.0,
            cranial_deg: 0.0,
            source_iso_m: 0.75,
            source_detector_m: 1.2,
            detector_m: 0.30,
            pixels: 1024,
        }
    }
}

/// Objects in the scene, in the patient frame (metres; x left, y posterior→anterior beam axis
/// at 0°, z head).
#[derive(Debug, Clone, Default)]
pub struct Scene {
    /// Vessel centerlines with their radius, m.
    pub vessels: Vec<(Vec<Point3<f64>>, f64)>,
    /// The guidewire's points (inserted part).
    pub guidewire: Vec<Point3<f64>>,
    /// The microcatheter's radiopaque marker.
    pub catheter_marker: Option<Point3<f64>>,
    /// The magnet: centre and radius (when in the field of view it darkens the image).
    pub magnet: Option<(Point3<f64>, f64)>,
}

/// Exposure settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Background level, 12-bit counts. Default 3000.
    pub background: f64,
    /// Photons per pixel at the background level (sets the quantum noise: σ = level/√n).
    /// Default 400 (σ ≈ 5 % at background, visibly noisy like low-dose fluoroscopy).
    pub photons: f64,
    /// Roadmap transmission. Default 0.9 (faint).
    pub vessel: f64,
    /// Guidewire transmission. Default 0.45 (dark).
    pub guidewire: f64,
    /// Marker transmission. Default 0.3.
    pub marker: f64,
    /// Magnet transmission. Default 0.05.
    pub magnet: f64,
}

impl Default for Exposure {
    fn default() -> Self {
        Self {
            background: 3000.0,
            photons: 400.0,
            vessel: 0.9,
            guidewire: 0.45,
            marker: 0.3,
            magnet: 0.05,
        }
    }
}

impl CArm {
    pub(crate) fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), self.lao_deg.to_radians())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), self.cranial_deg.to_radians())
    }

    /// Project a point (relative to the isocentre) to pixel coordinates (column, row), or None
    /// behind the source. At 0°/0° the beam runs along +y (source posterior), the image's
    /// columns along x and rows down along −z.
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        let local = self.rotation().inverse() * p.coords;
        let depth = self.source_iso_m + local.y; // distance from the source along the beam
        if depth <= 1e-6 {
            return None;
        }
        let magnification = self.source_detector_m / depth;
        let pitch = self.detector_m / self.pixels as f64;
        let c = self.pixels as f64 / 2.0;
        Some((
            c + local.x * magnification / pitch,
            c - local.z * magnification / pitch,
        ))
    }

    /// Where a `width` × `height` image of this C-arm lies, for OpenIGTLink (issue #16): at the
    /// isocentre `iso_mm` (the image's centre), columns along the rotated x axis and rows down
    /// the rotated −z axis (as [`project`](Self::project) draws them), the beam's direction as
    /// the third axis, and the spacing the detector's pitch scaled back to the isocentre plane
    /// (pitch / magnification), times the downscaling if the image is smaller than the detector.
    pub fn image_geometry(
        &self,
        iso_mm: [f64; 3],
        width: u16,
        height: u16,
    ) -> gateway_core::igtl::ImageGeometry {
        let r = self.rotation();
        let axis = |v: Vector3<f64>| {
            let d = r * v;
            [d.x as f32, d.y as f32, d.z as f32]
        };
        let pitch_mm = self.detector_m / self.pixels as f64 / self.magnification() * 1e3;
        let scale = |n: u16| (pitch_mm * self.pixels as f64 / f64::from(n.max(1))) as f32;
        gateway_core::igtl::ImageGeometry {
            size: [width, height],
            spacing: [scale(width), scale(height), scale(width)],
            directions: [axis(Vector3::x()), axis(-Vector3::z()), axis(Vector3::y())],
            centre: iso_mm.map(|v| v as f32),
        }
    }

    /// The magnification at the isocentre (detector size over the imaged field there).
    pub fn magnification(&self) -> f64 {
        self.source_detector_m / self.source_iso_m
    }
}

/// Multiply `img` by `t` inside radius `r_px` of segment a–b (pixel coordinates), once per pixel
/// of one object: `mask` marks the pixels the object already covers, so the round joints of a
/// polyline's segments do not darken twice.
fn stamp_segment(
    img: &mut [f32],
    mask: &mut [bool],
    n: usize,
    a: (f64, f64),
    b: (f64, f64),
    r_px: f64,
    t: f32,
) {
    let r = r_px.max(0.5);
    let (x0, x1) = (a.0.min(b.0) - r, a.0.max(b.0) + r);
    let (y0, y1) = (a.1.min(b.1) - r, a.1.max(b.1) + r);
    let clamp = |v: f64| v.max(0.0).min((n - 1) as f64) as usize;
    if x1 < 0.0 || y1 < 0.0 || x0 > (n - 1) as f64 || y0 > (n - 1) as f64 {
        return;
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    for y in clamp(y0)..=clamp(y1) {
        for x in clamp(x0)..=clamp(x1) {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let s = if len2 > 0.0 {
                (((px - a.0) * dx + (py - a.1) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (qx, qy) = (a.0 + s * dx - px, a.1 + s * dy - py);
            let i = y * n + x;
            if qx * qx + qy * qy <= r * r && !mask[i] {
                mask[i] = true;
                img[i] *= t;
            }
        }
    }
}

/// The image formation for one plane: the static part (the vessel roadmap's transmission) is
/// computed once, and the quantum noise is drawn from a table of standard normal deviates made
/// once from the seed, read at a random offset per frame. Per frame only the moving objects
/// (guidewire, marker, magnet) are drawn and the noise applied: a few ms per 1024² frame instead
/// of a Box–Muller draw per pixel (the `fluoro` benchmark has the figures).
pub struct Renderer {
    carm: CArm,
    isocentre: Point3<f64>,
    exposure: Exposure,
    vessels: Vec<f32>,
    noise: Vec<f32>,
    rng: SimRng,
}

impl Renderer {
    /// A renderer for `carm` looking at `isocentre`, with the static `vessels` (centerlines and
    /// radii, patient frame) and the noise table drawn from `seed`.
    pub fn new(
        carm: CArm,
        isocentre: Point3<f64>,
        vessels: &[(Vec<Point3<f64>>, f64)],
        exposure: Exposure,
        seed: u64,
    ) -> Self {
        let n = carm.pixels;
        let mut img = vec![1.0f32; n * n];
        let mut r = Self {
            carm,
            isocentre,
            exposure,
            vessels: Vec::new(),
            noise: Vec::new(),
            rng: SimRng::new(seed),
        };
        for (line, radius) in vessels {
            r.polyline(&mut img, line, *radius, r.exposure.vessel as f32);
        }
        r.vessels = img;
        // Two frames' worth of N(0, 1), Box–Muller.
        let mut table = SimRng::new(seed ^ 0x5EED_F1A0_0000_0001);
        r.noise = (0..2 * n * n)
            .map(|_| {
                let (u1, u2) = (table.uniform().max(1e-12), table.uniform());
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
            })
            .collect();
        r
    }

    /// The geometry.
    pub fn carm(&self) -> &CArm {
        &self.carm
    }

    fn px(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        self.carm.project(&Point3::from(p - self.isocentre))
    }

    fn radius_px(&self, p: &Point3<f64>, r: f64) -> f64 {
        let local = self.carm.rotation().inverse() * (p - self.isocentre);
        let pitch = self.carm.detector_m / self.carm.pixels as f64;
        r * self.carm.source_detector_m / (self.carm.source_iso_m + local.y) / pitch
    }

    fn polyline(&self, img: &mut [f32], pts: &[Point3<f64>], r: f64, t: f32) {
        let n = self.carm.pixels;
        let mut mask = vec![false; n * n];
        for w in pts.windows(2) {
            if let (Some(a), Some(b)) = (self.px(&w[0]), self.px(&w[1])) {
                stamp_segment(img, &mut mask, n, a, b, self.radius_px(&w[0], r), t);
            }
        }
    }

    fn spot(&self, img: &mut [f32], c: &Point3<f64>, r: f64, t: f64) {
        let n = self.carm.pixels;
        let mut mask = vec![false; n * n];
        if let Some(p) = self.px(c) {
            stamp_segment(img, &mut mask, n, p, p, self.radius_px(c, r), t as f32);
        }
    }

    /// One live frame: 12-bit values (0–4095), row-major, `pixels`² of them. `scene.vessels`
    /// is ignored (the static vessels were given to [`Renderer::new`]).
    pub fn frame(&mut self, scene: &Scene) -> Vec<u16> {
        let n = self.carm.pixels;
        let mut img = self.vessels.clone();
        // The guidewire is 0.4 mm thick (MISSION.md); at least a pixel wide on the detector.
        self.polyline(
            &mut img,
            &scene.guidewire,
            0.2e-3,
            self.exposure.guidewire as f32,
        );
        if let Some(m) = &scene.catheter_marker {
            self.spot(&mut img, m, 0.6e-3, self.exposure.marker);
        }
        if let Some((c, r)) = &scene.magnet {
            self.spot(&mut img, c, *r, self.exposure.magnet);
        }
        let offset = (self.rng.next_u64() % (n * n) as u64) as usize;
        let noise = &self.noise[offset..offset + n * n];
        let bg = self.exposure.background as f32;
        let photons = self.exposure.photons as f32;
        img.iter()
            .zip(noise)
            .map(|(t, z)| {
                // Quantum noise: Poisson with mean photons·t, scaled to the level (Gaussian
                // approximation): σ = level / √(photons·t).
                let level = bg * t;
                let sigma = level / (photons * t).max(1.0).sqrt();
                to_level(level + sigma * z)
            })
            .collect()
    }

    /// The plane's DSA roadmap: the contrast-filled vessels dark on a flat background, without
    /// noise (a subtracted, averaged image), same size and window as the live frames.
    pub fn roadmap(&self) -> Vec<u16> {
        let bg = self.exposure.background as f32;
        let v = self.exposure.vessel as f32;
        self.vessels
            .iter()
            .map(|t| {
                // Map the faint live transmission (v) to strong roadmap contrast (0.4).
                let contrast = if *t < 1.0 {
                    1.0 - (1.0 - *t) / (1.0 - v) * 0.6
                } else {
                    1.0
                };
                to_level(bg * contrast.max(0.0))
            })
            .collect()
    }
}

/// A 12-bit level, rounded to the nearest (halves up), clamped to 0–4095. Clamped first, so
/// `+ 0.5` and truncation round as `f32::round` does for every value but the few just under a
/// half; `round` itself is a library call on baseline x86-64 (no SSE4.1), which kept the
/// per-pixel noise loop from vectorizing: it was a quarter of the render's time.
fn to_level(x: f32) -> u16 {
    (x.clamp(0.0, 4095.0) + 0.5) as u16
}

/// Render one frame from scratch (vessels included), as [`Renderer`] does: for tests and tools.
pub fn render(
    carm: &CArm,
    isocentre: &Point3<f64>,
    scene: &Scene,
    exposure: &Exposure,
    seed: u64,
) -> Vec<u16> {
    Renderer::new(carm.clone(), *isocentre, &scene.vessels, *exposure, seed).frame(scene)
}

/// The vessel phantom modelled on the thesis' left ICA → MCA path (Fig. 5-1, 5-9), as
/// centerlines with radii for drawing ([`gateway_core::vessel::VesselTree::left_ica_mca`]).
pub fn left_ica_mca_phantom() -> Vec<(Vec<Point3<f64>>, f64)> {
    vessel_lines(&gateway_core::vessel::VesselTree::left_ica_mca())
}

/// A vessel tree's segments as centerlines with radii.
pub fn vessel_lines(tree: &gateway_core::vessel::VesselTree) -> Vec<(Vec<Point3<f64>>, f64)> {
    tree.segments()
        .iter()
        .map(|s| (s.points.clone(), s.radius_m))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_follows_the_c_arm_geometry() {
        let c = CArm::default();
        let (u, v) = c.project(&Point3::origin()).unwrap();
        assert!((u - 512.0).abs() < 1e-9 && (v - 512.0).abs() < 1e-9);
        // 10 mm to the left of the isocentre, magnified 1.2/0.75 = 1.6, 0.293 mm pixels.
        let (u, _) = c.project(&Point3::new(0.01, 0.0, 0.0)).unwrap();
        let expected = 512.0 + 0.01 * 1.6 / (0.30 / 1024.0);
        assert!((u - expected).abs() < 1e-6, "{u} vs {expected}");
        // Along the beam a point stays on the central ray; nearer the source it magnifies more.
        let (u, v) = c.project(&Point3::new(0.0, -0.2, 0.0)).unwrap();
        assert!((u - 512.0).abs() < 1e-9 && (v - 512.0).abs() < 1e-9);
        let near = c.project(&Point3::new(0.01, -0.2, 0.0)).unwrap().0 - 512.0;
        let far = c.project(&Point3::new(0.01, 0.2, 0.0)).unwrap().0 - 512.0;
        assert!(near > far && far > 0.0);
        // Head up is image up (smaller row).
        assert!(c.project(&Point3::new(0.0, 0.0, 0.01)).unwrap().1 < 512.0);
        // LAO 90°: the beam runs along x, so a lateral offset stays central.
        let lateral = CArm {
            lao_deg: 90.0,
            ..CArm::default()
        };
        let (u, _) = lateral.project(&Point3::new(0.05, 0.0, 0.0)).unwrap();
        assert!((u - 512.0).abs() < 1e-6, "{u}");
        // Behind the source: not imaged.
        assert!(c.project(&Point3::new(0.0, -0.8, 0.0)).is_none());
    }

    #[test]
    fn a_frame_shows_the_objects_with_noise_and_repeats_from_its_seed() {
        let carm = CArm {
            lao_deg: -12.5,
            cranial_deg: 28.0,
            pixels: 256,
            ..CArm::default()
        };
        let iso = Point3::origin();
        let vessels = left_ica_mca_phantom();
        let guidewire: Vec<Point3<f64>> = vessels[0].0.clone();
        let scene = Scene {
            vessels,
            guidewire: guidewire.clone(),
            catheter_marker: Some(guidewire[4]),
            magnet: None,
        };
        let e = Exposure::default();
        let a = render(&carm, &iso, &scene, &e, 7);
        let b = render(&carm, &iso, &scene, &e, 7);
        let c = render(&carm, &iso, &scene, &e, 8);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 256 * 256);
        assert!(a.iter().all(|v| *v <= 4095));
        // Background: a corner, mean ≈ 3000, noise σ ≈ 3000/√400 = 150.
        let corner: Vec<f64> = (0..40)
            .flat_map(|y| (0..40).map(move |x| (x, y)))
            .map(|(x, y)| f64::from(a[y * 256 + x]))
            .collect();
        let mean = corner.iter().sum::<f64>() / corner.len() as f64;
        let sd =
            (corner.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / corner.len() as f64).sqrt();
        assert!((mean - 3000.0).abs() < 15.0, "{mean}");
        assert!((sd - 150.0).abs() < 15.0, "{sd}");
        // On the guidewire (inside the ICA roadmap) the image is dark: ≈ 3000·0.9·0.45.
        let (u, v) = carm.project(&guidewire[2]).unwrap();
        let (u, v) = (u as usize, v as usize);
        let mut on_wire: Vec<f64> = Vec::new();
        for y in v - 1..=v + 1 {
            for x in u - 1..=u + 1 {
                on_wire.push(f64::from(a[y * 256 + x]));
            }
        }
        let darkest = on_wire.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(darkest < 3000.0 * 0.9 * 0.45 + 400.0, "{on_wire:?}");
        // Without noise the levels are exact.
        let clean = Exposure { photons: 1e12, ..e };
        let z = render(&carm, &iso, &scene, &clean, 1);
        assert_eq!(z[0], 3000);
        assert!(z.contains(&((3000.0 * 0.9f64 * 0.45).round() as u16)));
    }
}
