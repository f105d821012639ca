//! The relay's two codecs, pure functions over buffers (no I/O).
//!
//! - **Lossless**: PNG, 16-bit grayscale, the source values unchanged — the `png` crate of the
//!   image-rs project (pure Rust, the `image` crate's own PNG codec), with its fast
//!   `fdeflate`-based compression and the Up filter (rows of a fluoroscopy image are alike).
//!   Noisy 12-bit frames stay large (≈ 1.3 MB per 1024² frame; the benchmark has the figure), so
//!   this is for LAN links and archiving.
//! - **Lossy, low latency**: baseline JPEG of the windowed 8-bit image — `jpeg-encoder` (pure
//!   Rust, the `image` crate's JPEG encoder) and `zune-jpeg` to decode (the `image` crate's JPEG
//!   decoder). JPEG is intra-only, so a lost frame costs nothing later (no reference chain, unlike
//!   a video codec), and it decodes in a few ms; quality is what the adapter turns.
//!
//! Decoding is bounded: the header's size is checked before decoding, and the decoded size and
//! depth must match it ([`FrameError::WrongSize`]).

use super::{Codec, FrameError, FrameHeader};

/// An encoding failure (a bug or a bad argument on the site's side, never network input).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("encoding a frame: {0}")]
pub struct EncodeError(pub String);

/// Encode `pixels` (row-major, `width × height` source values) with `codec`. The lossy codec
/// encodes the image windowed through `window` at `quality` (1–100).
pub fn encode(
    codec: Codec,
    pixels: &[u16],
    width: u16,
    height: u16,
    window: (u16, u16),
    quality: u8,
) -> Result<Vec<u8>, EncodeError> {
    let n = usize::from(width) * usize::from(height);
    if pixels.len() != n || n == 0 {
        return Err(EncodeError(format!(
            "{} pixels for a {width}×{height} image",
            pixels.len()
        )));
    }
    match codec {
        Codec::Png => {
            let mut out = Vec::with_capacity(n * 2);
            let mut e = png::Encoder::new(&mut out, u32::from(width), u32::from(height));
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            e.set_compression(png::Compression::Fast);
            e.set_filter(png::Filter::Up);
            let mut w = e.write_header().map_err(|x| EncodeError(x.to_string()))?;
            let mut be = Vec::with_capacity(n * 2);
            for v in pixels {
                be.extend_from_slice(&v.to_be_bytes());
            }
            w.write_image_data(&be)
                .map_err(|x| EncodeError(x.to_string()))?;
            w.finish().map_err(|x| EncodeError(x.to_string()))?;
            Ok(out)
        }
        Codec::Jpeg => {
            let gray = super::window_all(pixels, window.0, window.1);
            let mut out = Vec::with_capacity(n / 4);
            let e = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
            e.encode(&gray, width, height, jpeg_encoder::ColorType::Luma)
                .map_err(|x| EncodeError(x.to_string()))?;
            Ok(out)
        }
    }
}

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    /// Source values (lossless codec).
    Source(Vec<u16>),
    /// Display levels, already windowed (lossy codec).
    Display(Vec<u8>),
}

impl Pixels {
    /// Display levels through the header's window.
    pub fn to_display(&self, h: &FrameHeader) -> Vec<u8> {
        match self {
            Pixels::Source(v) => super::window_all(v, h.window_lo, h.window_hi),
            Pixels::Display(v) => v.clone(),
        }
    }
}

/// Decode a checked frame's payload; the result has exactly the header's size.
pub fn decode(h: &FrameHeader, payload: &[u8]) -> Result<Pixels, FrameError> {
    let (w, hgt) = (usize::from(h.width), usize::from(h.height));
    match h.codec {
        Codec::Png => {
            let limits = png::Limits {
                bytes: w * hgt * 2 + 4096,
            };
            let d = png::Decoder::new_with_limits(std::io::Cursor::new(payload), limits);
            let mut r = d.read_info().map_err(|_| FrameError::Decode)?;
            let info = r.info();
            if info.width as usize != w
                || info.height as usize != hgt
                || info.color_type != png::ColorType::Grayscale
                || info.bit_depth != png::BitDepth::Sixteen
            {
                return Err(FrameError::WrongSize);
            }
            let mut buf = vec![0u8; w * hgt * 2];
            r.next_frame(&mut buf).map_err(|_| FrameError::Decode)?;
            let max = ((1u32 << h.bits) - 1) as u16;
            Ok(Pixels::Source(
                buf.chunks_exact(2)
                    .map(|b| u16::from_be_bytes([b[0], b[1]]).min(max))
                    .collect(),
            ))
        }
        Codec::Jpeg => {
            // zune-jpeg fills a truncated scan with grey rather than failing; a frame cut short
            // must not be shown as if whole, so the end-of-image marker must be there.
            if !payload.ends_with(&[0xFF, 0xD9]) {
                return Err(FrameError::Decode);
            }
            use zune_jpeg::zune_core::bytestream::ZCursor;
            use zune_jpeg::zune_core::colorspace::ColorSpace;
            use zune_jpeg::zune_core::options::DecoderOptions;
            let options = DecoderOptions::default()
                .jpeg_set_out_colorspace(ColorSpace::Luma)
                .set_max_width(w)
                .set_max_height(hgt);
            let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(payload), options);
            let out = d.decode().map_err(|_| FrameError::Decode)?;
            let info = d.info().ok_or(FrameError::Decode)?;
            if usize::from(info.width) != w
                || usize::from(info.height) != hgt
                || out.len() != w * hgt
            {
                return Err(FrameError::WrongSize);
            }
            Ok(Pixels::Display(out))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fluoro::Kind;
    use crate::time::Time;

    fn image(w: usize, h: usize) -> Vec<u16> {
        let mut rng = crate::sim::SimRng::new(11);
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let base = if (x as i64 - 40).abs() < 3 {
                    1200.0
                } else {
                    3000.0
                };
                let _ = y;
                (base + (rng.uniform() - 0.5) * 300.0) as u16
            })
            .collect()
    }

    fn header(codec: Codec, w: u16, h: u16) -> FrameHeader {
        FrameHeader {
            plane: 0,
            planes: 1,
            kind: Kind::Live,
            codec,
            bits: 12,
            quality: 80,
            width: w,
            height: h,
            window_lo: 0,
            window_hi: 3600,
            stream: 1,
            id: 1,
            captured: Time::ZERO,
            encoded: Time::ZERO,
        }
    }

    #[test]
    fn png_is_lossless() {
        let img = image(96, 64);
        let h = header(Codec::Png, 96, 64);
        let bytes = encode(Codec::Png, &img, 96, 64, (0, 3600), 0).unwrap();
        assert_eq!(decode(&h, &bytes).unwrap(), Pixels::Source(img));
    }

    #[test]
    fn jpeg_is_close_to_the_windowed_image() {
        let img = image(96, 64);
        let h = header(Codec::Jpeg, 96, 64);
        let windowed: Vec<u8> = img.iter().map(|v| h.display(*v)).collect();
        let mut last_err = f64::INFINITY;
        for q in [30u8, 60, 90] {
            let bytes = encode(Codec::Jpeg, &img, 96, 64, (0, 3600), q).unwrap();
            let Pixels::Display(out) = decode(&h, &bytes).unwrap() else {
                panic!("JPEG decodes to display levels");
            };
            let mse = windowed
                .iter()
                .zip(&out)
                .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                .sum::<f64>()
                / out.len() as f64;
            let psnr = 10.0 * (255.0f64.powi(2) / mse).log10();
            assert!(psnr > 25.0, "quality {q}: PSNR {psnr:.1} dB");
            assert!(mse <= last_err * 1.05, "quality {q} not better than lower");
            last_err = mse;
        }
        // The wire (a dark 5-pixel stripe) survives: its column is darker than the background.
        let bytes = encode(Codec::Jpeg, &img, 96, 64, (0, 3600), 60).unwrap();
        let Pixels::Display(out) = decode(&h, &bytes).unwrap() else {
            unreachable!()
        };
        let col = |x: usize| (0..64).map(|y| f64::from(out[y * 96 + x])).sum::<f64>() / 64.0;
        assert!(col(40) < col(10) - 80.0, "{} vs {}", col(40), col(10));
    }

    #[test]
    fn a_payload_that_lies_about_its_size_or_is_garbage_is_refused() {
        let img = image(96, 64);
        for codec in [Codec::Png, Codec::Jpeg] {
            let bytes = encode(codec, &img, 96, 64, (0, 3600), 70).unwrap();
            // The header says another size than the image has (the JPEG decoder refuses an
            // image larger than the header's size before decoding it).
            let r = decode(&header(codec, 64, 64), &bytes);
            assert!(
                matches!(r, Err(FrameError::WrongSize | FrameError::Decode)),
                "{codec:?}: {r:?}"
            );
            let r = decode(&header(codec, 96, 128), &bytes);
            assert_eq!(r, Err(FrameError::WrongSize), "{codec:?}");
            // Truncated, and garbage.
            assert!(decode(&header(codec, 96, 64), &bytes[..bytes.len() / 2]).is_err());
            assert_eq!(
                decode(&header(codec, 96, 64), &[0x55; 300]),
                Err(FrameError::Decode)
            );
            // Flipped bytes in the middle never panic.
            let mut rng = crate::sim::SimRng::new(2);
            for _ in 0..300 {
                let mut b = bytes.clone();
                let i = (rng.next_u64() as usize) % b.len();
                b[i] ^= 1 << (rng.next_u64() % 8);
                let _ = decode(&header(codec, 96, 64), &b);
            }
        }
        assert!(encode(Codec::Png, &img, 10, 10, (0, 1), 0).is_err());
    }
}
