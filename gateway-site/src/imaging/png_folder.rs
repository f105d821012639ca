//! A recorded angiography run as a fluoroscopy source: a folder of 8- or 16-bit grayscale PNG
//! frames, played in file-name order at the pulse rate.
//!
//! Layout: the folder's `*.png` files are plane A; or subfolders `A` and `B` hold one plane
//! each (biplane). 8-bit frames are windowed 0–255; 16-bit frames with the minimum and maximum of
//! each plane's first frame (a 12-bit detector's values in a 16-bit file keep their contrast).
//! A frame that does not read is skipped and counted; at the end the source stops (or starts
//! over with `png_loop`), and the view goes stale on the remote. DICOM multi-frame runs are
//! [`super::dicom`]'s.

use std::path::{Path, PathBuf};

use super::{FluoroSource, SourceError, SourceFrame, TwinInput};

/// A folder of PNG frames.
pub struct PngFolder {
    planes: Vec<Vec<PathBuf>>,
    /// Each plane's display window, from its first frame.
    windows: Vec<(u16, u16)>,
    next: usize,
    looping: bool,
    /// Frames that did not read (skipped).
    pub unreadable: u64,
}

fn pngs_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
        .collect();
    v.sort();
    Ok(v)
}

/// Read one grayscale PNG: (width, height, bits, values).
pub fn read_png(path: &Path) -> Result<(u16, u16, u8, Vec<u16>), String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let d = png::Decoder::new(std::io::BufReader::new(file));
    let mut r = d.read_info().map_err(|e| e.to_string())?;
    let info = r.info();
    let (w, h) = (info.width, info.height);
    if info.color_type != png::ColorType::Grayscale {
        return Err(format!(
            "{:?} image: fluoroscopy frames must be grayscale",
            info.color_type
        ));
    }
    let bits = match info.bit_depth {
        png::BitDepth::Eight => 8,
        png::BitDepth::Sixteen => 16,
        other => return Err(format!("{other:?} bit depth: 8 or 16 bits are read")),
    };
    let max = u32::from(gateway_core::fluoro::MAX_SIDE);
    if w == 0 || h == 0 || w > max || h > max {
        return Err(format!("{w}×{h}: sides of 1–{max} pixels are read"));
    }
    let mut buf = vec![0u8; (w * h) as usize * usize::from(bits / 8)];
    r.next_frame(&mut buf).map_err(|e| e.to_string())?;
    let values = if bits == 8 {
        buf.iter().map(|v| u16::from(*v)).collect()
    } else {
        buf.chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect()
    };
    Ok((w as u16, h as u16, bits, values))
}

impl PngFolder {
    /// Open `dir`; the first frame of each plane must read.
    pub fn open(dir: &Path, looping: bool) -> Result<Self, SourceError> {
        let err = |why: String| SourceError {
            what: format!("fluoro.png_dir = {}", dir.display()),
            why,
        };
        let (a, b) = (dir.join("A"), dir.join("B"));
        let planes = if a.is_dir() {
            let mut p = vec![pngs_in(&a).map_err(|e| err(e.to_string()))?];
            if b.is_dir() {
                p.push(pngs_in(&b).map_err(|e| err(e.to_string()))?);
            }
            p
        } else {
            vec![pngs_in(dir).map_err(|e| err(e.to_string()))?]
        };
        let mut windows = Vec::new();
        for (i, files) in planes.iter().enumerate() {
            let first = files
                .first()
                .ok_or_else(|| err(format!("plane {}: no .png frames", ["A", "B"][i])))?;
            let (_, _, bits, v) =
                read_png(first).map_err(|e| err(format!("{}: {e}", first.display())))?;
            windows.push(window_for(bits, &v));
        }
        Ok(Self {
            planes,
            windows,
            next: 0,
            looping,
            unreadable: 0,
        })
    }
}

fn window_for(bits: u8, v: &[u16]) -> (u16, u16) {
    if bits == 8 {
        return (0, 255);
    }
    let lo = v.iter().copied().min().unwrap_or(0);
    let hi = v.iter().copied().max().unwrap_or(u16::MAX);
    if hi > lo {
        (lo, hi)
    } else {
        (0, u16::MAX)
    }
}

impl FluoroSource for PngFolder {
    fn planes(&self) -> u8 {
        self.planes.len() as u8
    }

    fn pulse(&mut self, _input: &TwinInput) -> Vec<SourceFrame> {
        let mut out = Vec::new();
        let longest = self.planes.iter().map(Vec::len).max().unwrap_or(0);
        if self.next >= longest {
            if !self.looping || longest == 0 {
                return out;
            }
            self.next = 0;
        }
        for (plane, files) in self.planes.iter().enumerate() {
            let Some(path) = files.get(self.next) else {
                continue;
            };
            match read_png(path) {
                Ok((width, height, bits, pixels)) => {
                    // A later frame of another depth than the first: its full range.
                    let max = ((1u32 << bits) - 1) as u16;
                    let (lo, hi) = self.windows[plane];
                    let window = if hi <= max { (lo, hi) } else { (0, max) };
                    out.push(SourceFrame {
                        plane: plane as u8,
                        width,
                        height,
                        bits,
                        window,
                        pixels,
                    });
                }
                Err(_) => self.unreadable += 1,
            }
        }
        self.next += 1;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, w: u32, h: u32, depth: png::BitDepth, data: &[u8]) {
        let f = std::fs::File::create(path).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
        e.set_color(png::ColorType::Grayscale);
        e.set_depth(depth);
        e.write_header().unwrap().write_image_data(data).unwrap();
    }

    fn input() -> TwinInput {
        TwinInput::default()
    }

    #[test]
    fn a_biplane_folder_plays_in_order_and_stops_at_its_end() {
        let dir = std::env::temp_dir().join(format!("png-replay-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("A")).unwrap();
        std::fs::create_dir_all(dir.join("B")).unwrap();
        for k in 0..3u8 {
            write_png(
                &dir.join(format!("A/{k:03}.png")),
                4,
                2,
                png::BitDepth::Eight,
                &[k; 8],
            );
            let v: Vec<u8> = (0..8u16)
                .flat_map(|i| (1000 + i * 100 + u16::from(k)).to_be_bytes())
                .collect();
            write_png(
                &dir.join(format!("B/{k:03}.png")),
                4,
                2,
                png::BitDepth::Sixteen,
                &v,
            );
        }
        std::fs::write(dir.join("A/003.png"), b"not a png").unwrap();
        let mut s = PngFolder::open(&dir, false).unwrap();
        assert_eq!(s.planes(), 2);
        for k in 0..3u16 {
            let f = s.pulse(&input());
            assert_eq!(f.len(), 2);
            assert_eq!(f[0].pixels, vec![k; 8]);
            assert_eq!((f[0].bits, f[0].window), (8, (0, 255)));
            assert_eq!(f[1].bits, 16);
            assert_eq!(f[1].pixels[0], 1000 + k);
            assert_eq!(f[1].window, (1000, 1700)); // the first frame's range
        }
        // The broken fourth A frame is skipped and counted; then the source has nothing more.
        assert!(s.pulse(&input()).is_empty());
        assert_eq!(s.unreadable, 1);
        assert!(s.pulse(&input()).is_empty());
        // Looping starts over.
        let mut s = PngFolder::open(&dir, true).unwrap();
        for _ in 0..4 {
            s.pulse(&input());
        }
        assert_eq!(s.pulse(&input())[0].pixels, vec![0; 8]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_folder_without_frames_or_with_colour_frames_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("png-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let e = PngFolder::open(&dir, false).err().unwrap().to_string();
        assert!(
            e.contains("no .png frames") && e.contains("fluoro.png_dir"),
            "{e}"
        );
        let f = std::fs::File::create(dir.join("0.png")).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), 1, 1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&[1, 2, 3])
            .unwrap();
        let e = PngFolder::open(&dir, false).err().unwrap().to_string();
        assert!(e.contains("grayscale"), "{e}");
        let e = PngFolder::open(&dir.join("missing"), false).err().unwrap();
        assert!(e.to_string().contains("missing"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
