//! Where fluoroscopy frames come from, behind one trait: the digital twin's biplane C-arm
//! ([`twin`], rendered by [`xray`]), a folder of PNG frames ([`png_folder`]), multi-frame X-ray
//! DICOM runs ([`dicom`]). The relay thread (`crate::relay`) pulses the source, encodes and
//! hands the frames to the video link; the frame message and the link's policy are core's
//! (`gateway_core::fluoro`).
//!
//! | module | what |
//! |---|---|
//! | [`xray`] | the synthetic C-arm: projection of the vessel phantom, guidewire, marker and magnet into 12-bit frames |
//! | [`twin`] | the simulated biplane source on the digital twin's state |
//! | [`png_folder`] | a recorded run as a folder of PNG frames |
//! | [`dicom`] | a recorded run as multi-frame XA/XRF DICOM files |

pub mod dicom;
pub mod png_folder;
pub mod twin;
pub mod xray;

use gateway_core::kinematics::JointVector;

use crate::config::{FluoroSourceKind, SiteConfig};

/// One image of one plane from a fluoroscopy source.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceFrame {
    /// 0 = plane A, 1 = plane B.
    pub plane: u8,
    /// Width, pixels.
    pub width: u16,
    /// Height, pixels.
    pub height: u16,
    /// Significant bits of the values (8–16).
    pub bits: u8,
    /// Display window (source value shown black, shown white).
    pub window: (u16, u16),
    /// Row-major values, `width × height`.
    pub pixels: Vec<u16>,
}

/// What a simulated source needs to draw a pulse: the arm's measured joints and the drives'
/// measured positions (the control loop publishes them every tick).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TwinInput {
    /// Measured joints, rad.
    pub q: JointVector,
    /// Guidewire drive position, m.
    pub guidewire_m: f64,
    /// Microcatheter drive position, m.
    pub catheter_m: f64,
}

/// The twin's guidewire as the console's 3D view draws it, robot base frame, metres.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WireView {
    /// Along the route, from the entry to the steerable segment's base.
    pub route: Vec<nalgebra::Point3<f64>>,
    /// The steerable segment's base and its predicted free end (torque and body force).
    pub tip: Option<[nalgebra::Point3<f64>; 2]>,
}

/// A fluoroscopy source: the simulator's C-arm ([`twin::SimFluoro`]), a recorded run
/// ([`png_folder::PngFolder`], [`dicom::DicomReplay`]), or a frame grabber on a real C-arm. The relay thread calls
/// [`pulse`](FluoroSource::pulse) at the pulse rate and stamps the capture time itself.
pub trait FluoroSource: Send {
    /// Planes this source delivers (1 or 2).
    fn planes(&self) -> u8;
    /// The guidewire the last pulse imaged, if this source knows it (the twin does; a recorded
    /// run or a real C-arm does not).
    fn wire(&self) -> Option<WireView> {
        None
    }
    /// One pulse: a frame per plane; empty when the source has nothing more (a replay that
    /// ended, a grabber that lost its signal), which makes the view go stale on the remote.
    fn pulse(&mut self, input: &TwinInput) -> Vec<SourceFrame>;
    /// The DSA roadmap of each plane, if the source has one.
    fn roadmaps(&mut self) -> Vec<SourceFrame> {
        Vec::new()
    }
}

/// A source that could not be opened (start-up stops with this, naming the file and why).
#[derive(Debug, thiserror::Error)]
#[error("{what}: {why}")]
pub struct SourceError {
    /// Which source and file.
    pub what: String,
    /// Why.
    pub why: String,
}

/// The source `config`'s `[fluoro]` section asks for.
pub fn open(config: &SiteConfig) -> Result<Box<dyn FluoroSource>, SourceError> {
    let f = &config.file.fluoro;
    Ok(match (f.source, &f.png_dir) {
        (FluoroSourceKind::Png, Some(dir)) => {
            Box::new(png_folder::PngFolder::open(dir, f.png_loop)?)
        }
        (FluoroSourceKind::Dicom, _) => {
            Box::new(dicom::DicomReplay::open(&f.dicom_files, f.png_loop)?)
        }
        _ => Box::new(twin::SimFluoro::new(config)),
    })
}
