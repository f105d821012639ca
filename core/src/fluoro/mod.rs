//! The fluoroscopy relay's sans-IO parts (issue #7): the frame message, the remote's
//! latest-frame-wins filter, the site's rate and quality adaptation, and the remote's estimate of
//! site time (for a frame's age when shown).
//!
//! ## The frame message (one stream of the video link per frame, docs/fluoroscopy.md)
//!
//! A fixed 64-byte little-endian header, then the encoded image:
//!
//! | bytes | field | meaning |
//! |---|---|---|
//! | 0–3 | magic | `TSGF` |
//! | 4 | version | 1 |
//! | 5 | plane | 0 = A, 1 = B |
//! | 6 | kind | 0 live frame, 1 DSA roadmap |
//! | 7 | codec | [`Codec`] |
//! | 8 | bits | significant bits of the source (8–16; 12 for the simulator) |
//! | 9 | quality | the lossy codec's quality (1–100), 0 for lossless |
//! | 10–11 | width | pixels, 1–4096 |
//! | 12–13 | height | pixels, 1–4096 |
//! | 14–15 | window_lo | source value shown black |
//! | 16–17 | window_hi | source value shown white (> window_lo) |
//! | 18 | planes | planes in the stream: 1 or 2 (the remote reports the stalest of them) |
//! | 19–23 | reserved | zero |
//! | 24–31 | stream | random per source run: a new stream resets the remote's ordering |
//! | 32–39 | id | frame id: 2 × pulse number + plane ([`frame_id`]), increasing within a stream |
//! | 40–47 | captured_ns | site time of the pulse |
//! | 48–55 | encoded_ns | site time the encoding finished |
//! | 56–59 | payload_len | bytes after the header |
//! | 60–63 | reserved | zero |
//!
//! On the direct video link the frame is authenticated by the link's mutual TLS; through the
//! routers it is encrypted for the admitted sessions ([`crate::secret`]) and signed by the site
//! ([`sealed`]), since it is published once for every console.
//! Either way the age the supervisor uses is computed at the site from its own capture log, by
//! the id the remote reports (docs/security.md).

mod adapt;
mod clock;
pub mod codec;
pub mod feed;
pub mod sealed;
mod shown;

pub use adapt::{Adaptation, Adapter, Verdict, Window};
pub use clock::SiteClock;
pub use shown::ShownPlanes;

use serde::Serialize;

use crate::time::Time;

/// Header length in bytes.
pub const HEADER_LEN: usize = 64;
const MAGIC: [u8; 4] = *b"TSGF";
const VERSION: u8 = 1;
/// Largest width or height accepted (a 40 cm detector at 0.1 mm pitch).
pub const MAX_SIDE: u16 = 4096;

/// How the image is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Codec {
    /// PNG, 16-bit grayscale, the source's values unchanged (lossless).
    Png = 1,
    /// Baseline JPEG of the windowed 8-bit image (lossy, low latency).
    Jpeg = 2,
}

impl Codec {
    fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(Codec::Png),
            2 => Some(Codec::Jpeg),
            _ => None,
        }
    }

    /// The `format` of a `foxglove.CompressedImage`.
    pub fn format(self) -> &'static str {
        match self {
            Codec::Png => "png",
            Codec::Jpeg => "jpeg",
        }
    }
}

/// What a frame is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Kind {
    /// A live fluoroscopy pulse.
    Live = 0,
    /// The DSA roadmap of the plane (vessels only), overlaid on live frames.
    Roadmap = 1,
}

/// A frame's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct FrameHeader {
    /// 0 = plane A, 1 = plane B.
    pub plane: u8,
    /// Planes the stream carries (1 or 2): a console shows them all, and reports the stalest.
    pub planes: u8,
    /// Live or roadmap.
    pub kind: Kind,
    /// How the payload is encoded.
    pub codec: Codec,
    /// Significant bits of the source.
    pub bits: u8,
    /// Lossy quality (0 for lossless).
    pub quality: u8,
    /// Width, pixels.
    pub width: u16,
    /// Height, pixels.
    pub height: u16,
    /// Display window: source value shown black.
    pub window_lo: u16,
    /// Display window: source value shown white.
    pub window_hi: u16,
    /// Source run.
    pub stream: u64,
    /// Frame id.
    pub id: u64,
    /// Site time of capture.
    pub captured: Time,
    /// Site time encoding finished.
    pub encoded: Time,
}

/// Why a frame was dropped (counted by name on the remote).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error, Serialize)]
pub enum FrameError {
    /// Shorter than the header.
    #[error("frame shorter than its header")]
    TooShort,
    /// Not a frame message (magic).
    #[error("not a frame (bad magic)")]
    BadMagic,
    /// A version this build does not read.
    #[error("unknown frame version {0}")]
    Version(u8),
    /// Plane other than A or B, or beyond the stream's plane count, or a count other than 1–2.
    #[error("unknown plane {0}")]
    Plane(u8),
    /// Unknown kind byte.
    #[error("unknown frame kind {0}")]
    Kind(u8),
    /// Unknown codec byte.
    #[error("unknown codec {0}")]
    Codec(u8),
    /// Bits outside 8–16.
    #[error("bit depth {0} outside 8–16")]
    Bits(u8),
    /// Width or height zero or above [`MAX_SIDE`].
    #[error("size {0}×{1} outside 1–4096")]
    Size(u16, u16),
    /// Window empty or beyond the bit depth.
    #[error("display window empty or beyond the bit depth")]
    Window,
    /// The payload length disagrees with the message.
    #[error("payload length {declared} but {actual} bytes follow")]
    Length {
        /// Declared in the header.
        declared: u32,
        /// Present.
        actual: usize,
    },
    /// The codec could not decode the payload.
    #[error("payload does not decode")]
    Decode,
    /// The decoded image is not the size or depth the header says.
    #[error("decoded image does not match the header")]
    WrongSize,
    /// Older than or the same as a frame already accepted from this stream and plane.
    #[error("superseded by a newer frame")]
    Superseded,
    /// A frame from the routers that is not a sealed frame message ([`sealed`]).
    #[error("not a sealed frame")]
    Seal,
    /// A sealed frame whose signature is not the site's.
    #[error("the frame's signature is not the site's")]
    Signature,
    /// A signed frame of a stream the site's scene does not name (a replay of another
    /// run, or before the first scene).
    #[error("a frame of a stream the site does not name")]
    Unbound,
    /// A signed message from the routers that is not an encrypted frame ([`crate::secret`]).
    #[error("not an encrypted frame")]
    Cipher,
    /// An encrypted frame that does not open with this session's run key ([`crate::secret`]).
    #[error("the frame does not decrypt with this session's key")]
    Decrypt,
}

impl From<crate::secret::SecretError> for FrameError {
    fn from(e: crate::secret::SecretError) -> Self {
        match e {
            crate::secret::SecretError::NotEnvelope => FrameError::Cipher,
            crate::secret::SecretError::Version(v) => FrameError::Version(v),
            crate::secret::SecretError::Decrypt => FrameError::Decrypt,
        }
    }
}

impl FrameError {
    /// Stable name for counters and reports.
    pub fn name(self) -> &'static str {
        match self {
            FrameError::TooShort => "too_short",
            FrameError::BadMagic => "bad_magic",
            FrameError::Version(_) => "version",
            FrameError::Plane(_) => "plane",
            FrameError::Kind(_) => "kind",
            FrameError::Codec(_) => "codec",
            FrameError::Bits(_) => "bits",
            FrameError::Size(..) => "size",
            FrameError::Window => "window",
            FrameError::Length { .. } => "length",
            FrameError::Decode => "decode",
            FrameError::WrongSize => "wrong_size",
            FrameError::Superseded => "superseded",
            FrameError::Seal => "seal",
            FrameError::Signature => "signature",
            FrameError::Unbound => "unbound_stream",
            FrameError::Cipher => "cipher",
            FrameError::Decrypt => "decrypt",
        }
    }
}

impl FrameHeader {
    /// Encode the header followed by `payload`.
    pub fn encode(&self, payload: &[u8]) -> Vec<u8> {
        let mut b = Vec::with_capacity(HEADER_LEN + payload.len());
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&[
            VERSION,
            self.plane,
            self.kind as u8,
            self.codec as u8,
            self.bits,
            self.quality,
        ]);
        for v in [self.width, self.height, self.window_lo, self.window_hi] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.push(self.planes);
        b.extend_from_slice(&[0; 5]);
        b.extend_from_slice(&self.stream.to_le_bytes());
        b.extend_from_slice(&self.id.to_le_bytes());
        b.extend_from_slice(&self.captured.as_nanos().to_le_bytes());
        b.extend_from_slice(&self.encoded.as_nanos().to_le_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(&[0; 4]);
        debug_assert_eq!(b.len(), HEADER_LEN);
        b.extend_from_slice(payload);
        b
    }

    /// Decode and check a message: the header and the payload slice.
    pub fn decode(msg: &[u8]) -> Result<(FrameHeader, &[u8]), FrameError> {
        if msg.len() < HEADER_LEN {
            return Err(FrameError::TooShort);
        }
        if msg[0..4] != MAGIC {
            return Err(FrameError::BadMagic);
        }
        if msg[4] != VERSION {
            return Err(FrameError::Version(msg[4]));
        }
        let u16_at = |i: usize| u16::from_le_bytes([msg[i], msg[i + 1]]);
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&msg[i..i + 8]);
            u64::from_le_bytes(a)
        };
        let (plane, planes) = (msg[5], msg[18]);
        if !(1..=2).contains(&planes) || plane >= planes {
            return Err(FrameError::Plane(plane));
        }
        let kind = match msg[6] {
            0 => Kind::Live,
            1 => Kind::Roadmap,
            k => return Err(FrameError::Kind(k)),
        };
        let codec = Codec::from_u8(msg[7]).ok_or(FrameError::Codec(msg[7]))?;
        let bits = msg[8];
        if !(8..=16).contains(&bits) {
            return Err(FrameError::Bits(bits));
        }
        let (width, height) = (u16_at(10), u16_at(12));
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(FrameError::Size(width, height));
        }
        let (window_lo, window_hi) = (u16_at(14), u16_at(16));
        let max = ((1u32 << bits) - 1) as u16;
        if window_lo >= window_hi || window_hi > max {
            return Err(FrameError::Window);
        }
        let declared = u32::from_le_bytes([msg[56], msg[57], msg[58], msg[59]]);
        let payload = &msg[HEADER_LEN..];
        if declared as usize != payload.len() {
            return Err(FrameError::Length {
                declared,
                actual: payload.len(),
            });
        }
        Ok((
            FrameHeader {
                plane,
                planes,
                kind,
                codec,
                bits,
                quality: msg[9],
                width,
                height,
                window_lo,
                window_hi,
                stream: u64_at(24),
                id: u64_at(32),
                captured: Time::from_nanos(u64_at(40)),
                encoded: Time::from_nanos(u64_at(48)),
            },
            payload,
        ))
    }

    /// Map a source value to a display level 0–255 through the window.
    pub fn display(&self, v: u16) -> u8 {
        window(v, self.window_lo, self.window_hi)
    }
}

/// Linear display window: `lo` → 0, `hi` → 255, clamped.
pub fn window(v: u16, lo: u16, hi: u16) -> u8 {
    if v <= lo {
        0
    } else if v >= hi {
        255
    } else {
        ((u32::from(v - lo) * 255 + u32::from(hi - lo) / 2) / u32::from(hi - lo)) as u8
    }
}

/// [`window`] over a whole image, through a table of the levels inside the window: one lookup
/// per pixel instead of an integer division, which does not vectorize and was about a third of
/// encoding a 1024² JPEG frame (the `fluoro` benchmark). Same levels as [`window`], pixel for
/// pixel.
pub fn window_all(pixels: &[u16], lo: u16, hi: u16) -> Vec<u8> {
    if hi <= lo {
        return pixels.iter().map(|v| window(*v, lo, hi)).collect();
    }
    let table: Vec<u8> = (lo..hi).map(|v| window(v, lo, hi)).collect();
    pixels
        .iter()
        // At or below `lo` the index is 0 (level 0); from `hi` up it is past the table (255).
        .map(|&v| {
            table
                .get(usize::from(v.saturating_sub(lo)))
                .copied()
                .unwrap_or(255)
        })
        .collect()
}

/// The remote's latest-frame-wins rule, per plane and kind: a frame is shown only if it is newer
/// than every frame already accepted from its stream; a new stream (the site or its source
/// restarted) starts over.
#[derive(Debug, Clone, Default)]
pub struct LatestWins {
    last: [[Option<(u64, u64)>; 2]; 2],
}

impl LatestWins {
    /// Accept or refuse a decoded header.
    pub fn admit(&mut self, h: &FrameHeader) -> Result<(), FrameError> {
        let slot = &mut self.last[usize::from(h.plane.min(1))][h.kind as usize];
        match slot {
            Some((stream, id)) if *stream == h.stream && h.id <= *id => Err(FrameError::Superseded),
            _ => {
                *slot = Some((h.stream, h.id));
                Ok(())
            }
        }
    }
}

/// Halve the image side `shift` times by averaging 2×2 blocks (a remainder row or column is
/// dropped). Returns the new (width, height, pixels).
pub fn downscale(width: u16, height: u16, pixels: &[u16], shift: u8) -> (u16, u16, Vec<u16>) {
    let (mut w, mut h) = (usize::from(width), usize::from(height));
    let mut cur = pixels.to_vec();
    for _ in 0..shift {
        if w < 2 || h < 2 || cur.len() < w * h {
            break;
        }
        let (nw, nh) = (w / 2, h / 2);
        let mut next = Vec::with_capacity(nw * nh);
        for y in 0..nh {
            for x in 0..nw {
                let i = 2 * y * w + 2 * x;
                let sum = u32::from(cur[i])
                    + u32::from(cur[i + 1])
                    + u32::from(cur[i + w])
                    + u32::from(cur[i + w + 1]);
                next.push(((sum + 2) / 4) as u16);
            }
        }
        cur = next;
        (w, h) = (nw, nh);
    }
    (w as u16, h as u16, cur)
}

/// The id of `plane`'s frame of pulse `pulse` (ids grow with the pulse, and both planes of a pulse
/// share its number).
/// A small live JPEG frame's header of pulse `pulse` at 15 pulses/s, for tests.
#[cfg(test)]
pub(crate) fn test_live_header(stream: u64, planes: u8, plane: u8, pulse: u64) -> FrameHeader {
    FrameHeader {
        plane,
        planes,
        kind: Kind::Live,
        codec: Codec::Jpeg,
        bits: 12,
        quality: 80,
        width: 4,
        height: 4,
        window_lo: 0,
        window_hi: 4095,
        stream,
        id: frame_id(pulse, plane),
        captured: Time::from_millis(pulse * 66),
        encoded: Time::from_millis(pulse * 66 + 5),
    }
}

pub fn frame_id(pulse: u64, plane: u8) -> u64 {
    pulse
        .saturating_mul(2)
        .saturating_add(u64::from(plane.min(1)))
}

/// The pulse a frame id belongs to.
pub fn pulse_of(id: u64) -> u64 {
    id / 2
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> FrameHeader {
        FrameHeader {
            plane: 1,
            planes: 2,
            kind: Kind::Live,
            codec: Codec::Jpeg,
            bits: 12,
            quality: 80,
            width: 1024,
            height: 1024,
            window_lo: 0,
            window_hi: 3600,
            stream: 0xfeed,
            id: 42,
            captured: Time::from_nanos(1_000_000),
            encoded: Time::from_nanos(3_000_000),
        }
    }

    #[test]
    fn the_header_round_trips_and_every_bad_field_is_named() {
        let h = header();
        let msg = h.encode(b"payload");
        assert_eq!(msg.len(), HEADER_LEN + 7);
        let (back, payload) = FrameHeader::decode(&msg).unwrap();
        assert_eq!(back, h);
        assert_eq!(payload, b"payload");
        let with = |i: usize, v: u8| {
            let mut m = msg.clone();
            m[i] = v;
            FrameHeader::decode(&m).err()
        };
        assert_eq!(
            FrameHeader::decode(&msg[..10]).err(),
            Some(FrameError::TooShort)
        );
        assert_eq!(with(0, b'X'), Some(FrameError::BadMagic));
        assert_eq!(with(4, 9), Some(FrameError::Version(9)));
        assert_eq!(with(5, 2), Some(FrameError::Plane(2)));
        // Plane B in a stream of one plane, and plane counts of 0 and 3.
        assert_eq!(with(18, 1), Some(FrameError::Plane(1)));
        assert_eq!(with(18, 0), Some(FrameError::Plane(1)));
        assert_eq!(with(18, 3), Some(FrameError::Plane(1)));
        assert_eq!(with(6, 7), Some(FrameError::Kind(7)));
        assert_eq!(with(7, 0), Some(FrameError::Codec(0)));
        assert_eq!(with(8, 17), Some(FrameError::Bits(17)));
        assert_eq!(with(8, 7), Some(FrameError::Bits(7)));
        // Width 1024 is bytes [0x00, 0x04]: a high byte of 0x20 makes it 8192.
        assert_eq!(with(11, 0x20), Some(FrameError::Size(8192, 1024)));
        let mut m = msg.clone();
        m[10] = 0;
        m[11] = 0;
        assert_eq!(
            FrameHeader::decode(&m).err(),
            Some(FrameError::Size(0, 1024))
        );
        // Window: empty, or beyond 12 bits.
        let mut m = msg.clone();
        m[14..16].copy_from_slice(&3600u16.to_le_bytes());
        assert_eq!(FrameHeader::decode(&m).err(), Some(FrameError::Window));
        let mut m = msg.clone();
        m[16..18].copy_from_slice(&5000u16.to_le_bytes());
        assert_eq!(FrameHeader::decode(&m).err(), Some(FrameError::Window));
        // Truncated or padded payloads.
        assert_eq!(
            FrameHeader::decode(&msg[..msg.len() - 1]).err(),
            Some(FrameError::Length {
                declared: 7,
                actual: 6
            })
        );
        let mut m = msg.clone();
        m.push(0);
        assert!(matches!(
            FrameHeader::decode(&m),
            Err(FrameError::Length { .. })
        ));
    }

    #[test]
    fn no_byte_string_panics_the_decoder() {
        let msg = header().encode(&[1, 2, 3]);
        let mut rng = crate::sim::SimRng::new(5);
        for _ in 0..20_000 {
            let mut m = msg.clone();
            let n = (rng.next_u64() % 4) as usize + 1;
            for _ in 0..n {
                let i = (rng.next_u64() as usize) % m.len();
                m[i] = rng.next_u64() as u8;
            }
            let cut = (rng.next_u64() as usize) % (m.len() + 1);
            let _ = FrameHeader::decode(&m[..cut]);
            let _ = FrameHeader::decode(&m);
        }
    }

    #[test]
    fn the_window_maps_to_display_levels() {
        assert_eq!(window(0, 100, 3600), 0);
        assert_eq!(window(100, 100, 3600), 0);
        assert_eq!(window(3600, 100, 3600), 255);
        assert_eq!(window(4095, 100, 3600), 255);
        assert_eq!(window(1850, 100, 3600), 128);
    }

    #[test]
    fn windowing_a_whole_image_gives_each_pixels_level() {
        let every: Vec<u16> = (0..=u16::MAX).collect();
        for (lo, hi) in [
            (100, 3600),
            (0, 4095),
            (0, 1),
            (7, 7),
            (9, 3),
            (0, u16::MAX),
            (65534, 65535),
        ] {
            let one_by_one: Vec<u8> = every.iter().map(|v| window(*v, lo, hi)).collect();
            assert_eq!(window_all(&every, lo, hi), one_by_one, "window {lo}–{hi}");
        }
        assert!(window_all(&[], 0, 10).is_empty());
    }

    #[test]
    fn latest_frame_wins_per_plane_and_stream() {
        let mut f = LatestWins::default();
        let mut h = header();
        assert_eq!(f.admit(&h), Ok(()));
        assert_eq!(f.admit(&h), Err(FrameError::Superseded)); // duplicate
        h.id = 41;
        assert_eq!(f.admit(&h), Err(FrameError::Superseded)); // late
        h.plane = 0;
        assert_eq!(f.admit(&h), Ok(())); // the other plane is independent
        h.plane = 1;
        h.kind = Kind::Roadmap;
        assert_eq!(f.admit(&h), Ok(())); // so is the roadmap
        h.kind = Kind::Live;
        h.id = 43;
        assert_eq!(f.admit(&h), Ok(()));
        // The site restarted: a new stream's ids start again.
        h.stream = 7;
        h.id = 1;
        assert_eq!(f.admit(&h), Ok(()));
    }

    #[test]
    fn downscaling_averages_blocks() {
        let px: Vec<u16> = (0..16).collect(); // 4×4: rows 0..3, 4..7, …
        let (w, h, out) = downscale(4, 4, &px, 1);
        assert_eq!((w, h), (2, 2));
        assert_eq!(out, vec![3, 5, 11, 13]); // (0+1+4+5)/4 = 2.5 → 3, …
        let (w, h, out) = downscale(4, 4, &px, 2);
        assert_eq!((w, h, out.len()), (1, 1, 1));
        assert_eq!(out[0], 8); // (3+5+11+13)/4 = 8
        let (w, h, out) = downscale(5, 3, &[7; 15], 1);
        assert_eq!((w, h), (2, 1));
        assert_eq!(out, vec![7, 7]);
        assert_eq!(downscale(4, 4, &px, 0).2, px);
        // Too small to halve again: stops.
        assert_eq!(downscale(1, 1, &[9], 2), (1, 1, vec![9]));
    }

    #[test]
    fn both_planes_of_a_pulse_share_its_number() {
        assert_eq!(frame_id(7, 0), 14);
        assert_eq!(frame_id(7, 1), 15);
        assert_eq!(pulse_of(frame_id(7, 0)), pulse_of(frame_id(7, 1)));
        assert!(frame_id(8, 0) > frame_id(7, 1));
        assert_eq!(frame_id(u64::MAX, 1), u64::MAX);
    }
}
