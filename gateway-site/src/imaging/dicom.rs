//! A recorded angiography run from DICOM as a fluoroscopy source: one multi-frame X-ray file
//! per plane (`[fluoro] source = "dicom"`, `dicom_files = ["A.dcm"]` or `["A.dcm", "B.dcm"]`),
//! played frame by frame at the pulse rate, read with dicom-rs (`dicom-object`).
//!
//! What is read, and the clear error for anything else (DICOM PS3.3 C.7.6.3 Image Pixel, C.8.7.3
//! X-Ray Image; PS3.5 A.4 native and encapsulated pixel data):
//! - the SOP class must be X-Ray Angiographic, Enhanced XA, X-Ray Radiofluoroscopic or Enhanced
//!   XRF image storage (a CT, an MR or a secondary capture is refused, by name);
//! - Number of Frames > 1 (a single frame is not a run);
//! - one sample per pixel, MONOCHROME1 (inverted on reading, so dense is dark) or MONOCHROME2;
//!   8 or 16 bits allocated, 8–16 stored, unsigned; 1–4096 rows and columns;
//! - native pixel data (implicit or explicit VR little endian). Encapsulated (compressed)
//!   transfer syntaxes such as JPEG Lossless, common for XA, are refused with their UID: the
//!   decoders (dicom-pixeldata with its codecs) are not built in; decompress first (e.g.
//!   `gdcmconv --raw`).
//!
//! Display window: the file's first Window Center / Width if present, else the first frame's
//! minimum and maximum. The file's own frame time is not used: frames go out at the relay's
//! pulse rate. At the end the source stops (the view goes stale on the remote) or starts over
//! (`png_loop`, which applies to every replay).

use std::path::Path;

use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, Tag};

use super::{FluoroSource, SourceError, SourceFrame, TwinInput};

/// SOP classes accepted, with their names (PS3.4 B.5).
pub const XRAY_SOP_CLASSES: [(&str, &str); 4] = [
    (
        "1.2.840.10008.5.1.4.1.1.12.1",
        "X-Ray Angiographic Image Storage",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.12.1.1",
        "Enhanced XA Image Storage",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.12.2",
        "X-Ray Radiofluoroscopic Image Storage",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.12.2.1",
        "Enhanced XRF Image Storage",
    ),
];

/// A few other SOP classes, so the error can name what the file is.
const OTHER_SOP_CLASSES: [(&str, &str); 5] = [
    ("1.2.840.10008.5.1.4.1.1.2", "CT Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.4", "MR Image Storage"),
    (
        "1.2.840.10008.5.1.4.1.1.7",
        "Secondary Capture Image Storage",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.1",
        "Computed Radiography Image Storage",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.1.1",
        "Digital X-Ray Image Storage - For Presentation",
    ),
];

/// Native (uncompressed) transfer syntaxes read.
const NATIVE: [&str; 2] = ["1.2.840.10008.1.2", "1.2.840.10008.1.2.1"];

/// One plane's run, its pixel data kept as read (native, little-endian).
#[derive(Debug, Clone)]
pub struct XaRun {
    /// Frames in the run.
    pub frames: usize,
    /// Columns.
    pub width: u16,
    /// Rows.
    pub height: u16,
    /// Bits stored.
    pub bits: u8,
    /// Display window.
    pub window: (u16, u16),
    bytes_per_sample: usize,
    monochrome1: bool,
    data: Vec<u8>,
}

fn trim(s: &str) -> &str {
    s.trim_end_matches(['\0', ' '])
}

fn sop_name(uid: &str) -> Option<&'static str> {
    XRAY_SOP_CLASSES
        .iter()
        .chain(OTHER_SOP_CLASSES.iter())
        .find(|(u, _)| *u == uid)
        .map(|(_, n)| *n)
}

impl XaRun {
    /// Open and check a file.
    pub fn open(path: &Path) -> Result<XaRun, String> {
        let obj = dicom_object::open_file(path).map_err(|e| format!("not a DICOM file: {e}"))?;
        Self::from_object(&obj)
    }

    /// Check an object read from a file.
    pub fn from_object(obj: &DefaultDicomObject) -> Result<XaRun, String> {
        let sop = obj
            .element_opt(tags::SOP_CLASS_UID)
            .ok()
            .flatten()
            .and_then(|e| e.to_str().ok())
            .map(|s| trim(&s).to_string())
            .unwrap_or_else(|| trim(obj.meta().media_storage_sop_class_uid()).to_string());
        if !XRAY_SOP_CLASSES.iter().any(|(u, _)| *u == sop) {
            return Err(format!(
                "SOP class {sop} ({}) is not an X-ray angiography or fluoroscopy image: a run \
                 is an XA or XRF multi-frame file",
                sop_name(&sop).unwrap_or("unknown")
            ));
        }
        let ts = trim(obj.meta().transfer_syntax()).to_string();
        if !NATIVE.contains(&ts.as_str()) {
            return Err(format!(
                "transfer syntax {ts} is compressed or big-endian: only native little-endian \
                 pixel data is read (decompress it first, e.g. `gdcmconv --raw`)"
            ));
        }
        let int = |tag: Tag, name: &str| -> Result<u32, String> {
            obj.element_opt(tag)
                .map_err(|e| format!("{name}: {e}"))?
                .ok_or_else(|| format!("{name} is missing"))?
                .to_int::<u32>()
                .map_err(|e| format!("{name}: {e}"))
        };
        let frames = match obj.element_opt(tags::NUMBER_OF_FRAMES).ok().flatten() {
            Some(e) => e
                .to_int::<u32>()
                .map_err(|e| format!("Number of Frames: {e}"))?,
            None => 1,
        };
        if frames < 2 {
            return Err(format!(
                "{frames} frame: a fluoroscopy run is a multi-frame file (Number of Frames > 1)"
            ));
        }
        let samples = int(tags::SAMPLES_PER_PIXEL, "Samples per Pixel")?;
        let photometric = obj
            .element_opt(tags::PHOTOMETRIC_INTERPRETATION)
            .ok()
            .flatten()
            .and_then(|e| e.to_str().ok())
            .map(|s| trim(&s).to_string())
            .unwrap_or_default();
        if samples != 1 || !matches!(photometric.as_str(), "MONOCHROME1" | "MONOCHROME2") {
            return Err(format!(
                "{samples} samples per pixel, {photometric:?}: fluoroscopy is grayscale \
                 (MONOCHROME1 or MONOCHROME2)"
            ));
        }
        let (rows, cols) = (int(tags::ROWS, "Rows")?, int(tags::COLUMNS, "Columns")?);
        let max = u32::from(gateway_core::fluoro::MAX_SIDE);
        if rows == 0 || cols == 0 || rows > max || cols > max {
            return Err(format!("{cols}×{rows}: sides of 1–{max} pixels are read"));
        }
        let allocated = int(tags::BITS_ALLOCATED, "Bits Allocated")?;
        let stored = int(tags::BITS_STORED, "Bits Stored")?;
        if !matches!(allocated, 8 | 16) || !(8..=allocated).contains(&stored) {
            return Err(format!(
                "{allocated} bits allocated, {stored} stored: 8 or 16 allocated with 8–16 stored \
                 are read"
            ));
        }
        if int(tags::PIXEL_REPRESENTATION, "Pixel Representation")? != 0 {
            return Err("signed pixel values: X-ray images are unsigned".into());
        }
        let data = obj
            .element(tags::PIXEL_DATA)
            .map_err(|e| format!("Pixel Data: {e}"))?
            .to_bytes()
            .map_err(|e| format!("Pixel Data: {e}"))?
            .into_owned();
        let bytes_per_sample = allocated as usize / 8;
        let need = frames as usize * rows as usize * cols as usize * bytes_per_sample;
        if data.len() < need {
            return Err(format!(
                "Pixel Data holds {} bytes, {frames} frames of {cols}×{rows} at {allocated} bits \
                 need {need}",
                data.len()
            ));
        }
        let mut run = XaRun {
            frames: frames as usize,
            width: cols as u16,
            height: rows as u16,
            bits: stored as u8,
            window: (0, 0),
            bytes_per_sample,
            monochrome1: photometric == "MONOCHROME1",
            data,
        };
        let top = ((1u32 << stored) - 1) as u16;
        let center_width = obj
            .element_opt(tags::WINDOW_CENTER)
            .ok()
            .flatten()
            .and_then(|c| c.to_multi_float64().ok()?.first().copied())
            .zip(
                obj.element_opt(tags::WINDOW_WIDTH)
                    .ok()
                    .flatten()
                    .and_then(|w| w.to_multi_float64().ok()?.first().copied()),
            );
        run.window = match center_width {
            Some((c, w)) if w >= 1.0 && c.is_finite() && w.is_finite() => {
                let lo = (c - w / 2.0).clamp(0.0, f64::from(top));
                let hi = (c + w / 2.0).clamp(0.0, f64::from(top));
                let (mut lo, mut hi) = (lo as u16, hi as u16);
                if run.monochrome1 {
                    (lo, hi) = (top - hi, top - lo);
                }
                if hi > lo {
                    (lo, hi)
                } else {
                    (0, top)
                }
            }
            _ => {
                let first = run.frame(0);
                let lo = first.iter().copied().min().unwrap_or(0);
                let hi = first.iter().copied().max().unwrap_or(top);
                if hi > lo {
                    (lo, hi)
                } else {
                    (0, top)
                }
            }
        };
        Ok(run)
    }

    /// Frame `i`'s values, row-major (stored bits only; MONOCHROME1 inverted).
    pub fn frame(&self, i: usize) -> Vec<u16> {
        let n = usize::from(self.width) * usize::from(self.height);
        let start = i * n * self.bytes_per_sample;
        let bytes = &self.data[start..start + n * self.bytes_per_sample];
        let mask = ((1u32 << self.bits) - 1) as u16;
        let values = match self.bytes_per_sample {
            1 => bytes
                .iter()
                .map(|b| u16::from(*b) & mask)
                .collect::<Vec<_>>(),
            _ => bytes
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) & mask)
                .collect(),
        };
        if self.monochrome1 {
            values.into_iter().map(|v| mask - v).collect()
        } else {
            values
        }
    }
}

/// One or two DICOM runs, one per plane.
pub struct DicomReplay {
    planes: Vec<XaRun>,
    next: usize,
    looping: bool,
}

impl DicomReplay {
    /// Open every file (one per plane, A first); any that fails stops start-up with the file
    /// and the reason.
    pub fn open(files: &[std::path::PathBuf], looping: bool) -> Result<Self, SourceError> {
        let planes = files
            .iter()
            .map(|f| {
                XaRun::open(f).map_err(|why| SourceError {
                    what: format!("fluoro.dicom_files: {}", f.display()),
                    why,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            planes,
            next: 0,
            looping,
        })
    }
}

impl FluoroSource for DicomReplay {
    fn planes(&self) -> u8 {
        self.planes.len() as u8
    }

    fn pulse(&mut self, _input: &TwinInput) -> Vec<SourceFrame> {
        let longest = self.planes.iter().map(|r| r.frames).max().unwrap_or(0);
        if self.next >= longest {
            if !self.looping || longest == 0 {
                return Vec::new();
            }
            self.next = 0;
        }
        let i = self.next;
        self.next += 1;
        self.planes
            .iter()
            .enumerate()
            .filter(|(_, r)| i < r.frames)
            .map(|(plane, r)| SourceFrame {
                plane: plane as u8,
                width: r.width,
                height: r.height,
                bits: r.bits,
                window: r.window,
                pixels: r.frame(i),
            })
            .collect()
    }
}
