//! OpenIGTLink, the protocol 3D Slicer and PLUS speak (issue #16): the messages the gateways
//! send (IMAGE, TRANSFORM, POSITION, STATUS) and the check of what a client sends them.
//!
//! Sans-IO: bytes in, bytes out; the server that carries them is the shell's. The layout is the
//! protocol's version 2 (header version 1, no extended header), which every Slicer and PLUS
//! release reads; a client's version-3 messages (header version 2) are read to their end and
//! dropped like any other. Everything is big-endian (the OpenIGTLink specification, "Header"):
//!
//! | bytes | field |
//! |---|---|
//! | 2 | header version |
//! | 12 | message type, ASCII, NUL-padded |
//! | 20 | device name, ASCII, NUL-padded |
//! | 8 | timestamp: seconds since the Unix epoch (high 32 bits) and a fraction of 2⁻³² s |
//! | 8 | body size |
//! | 8 | CRC-64 (ECMA-182) of the body |
//!
//! Read-only by design: nothing a client sends commands anything. [`Incoming`] only frames a
//! client's bytes so that a well-behaved one (Slicer sends STATUS and capability messages)
//! is read and ignored, and a bad or oversized one is refused so that its connection — only
//! its — is closed.

use crc::{Crc, CRC_64_ECMA_182};

/// The header's size, bytes.
pub const HEADER_LEN: usize = 58;

/// The port OpenIGTLink servers listen on by default, as Slicer's OpenIGTLinkIF expects.
pub const DEFAULT_PORT: u16 = 18944;

/// The largest body a client's message may have: 64 KiB (clients send status and capability
/// messages of a few hundred bytes; nothing they send is used).
pub const MAX_INCOMING_BODY: u64 = 64 * 1024;

/// The CRC the protocol puts in every header: CRC-64/ECMA-182 (polynomial 0x42F0E1EBA9EA3693,
/// not reflected, initial value and final XOR 0; check value 0x6C40DF5F0B497347).
pub fn crc64(body: &[u8]) -> u64 {
    const CRC: Crc<u64> = Crc::<u64>::new(&CRC_64_ECMA_182);
    CRC.checksum(body)
}

/// A timestamp as the header carries it: whole seconds since the Unix epoch in the high 32 bits,
/// the fraction of a second in units of 2⁻³² s in the low 32.
pub fn timestamp(unix_ns: u64) -> u64 {
    let secs = unix_ns / 1_000_000_000;
    let frac = ((unix_ns % 1_000_000_000) << 32) / 1_000_000_000;
    (secs << 32) | frac
}

/// A message header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    /// 1 (protocol versions 1 and 2) or 2 (version 3, with an extended header).
    pub version: u16,
    /// The message type (`IMAGE`, `TRANSFORM`, …), at most 12 bytes.
    pub kind: String,
    /// The device name, at most 20 bytes.
    pub device: String,
    /// The raw timestamp ([`timestamp`]).
    pub timestamp: u64,
    /// The body's size, bytes.
    pub body_size: u64,
    /// The body's CRC-64.
    pub crc: u64,
}

/// Why a client's bytes were refused (its connection is closed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IgtlError {
    /// A header version other than 1 or 2.
    #[error("OpenIGTLink header version {0} (1 or 2 expected)")]
    Version(u16),
    /// A type or device name that is not printable ASCII.
    #[error("the message {0} is not printable ASCII")]
    NotAscii(&'static str),
    /// A body larger than [`MAX_INCOMING_BODY`].
    #[error("a body of {0} bytes (at most {MAX_INCOMING_BODY})")]
    TooLarge(u64),
    /// The body's CRC does not match the header's.
    #[error("the body's CRC-64 does not match its header")]
    BadCrc,
}

fn name_field(bytes: &[u8], what: &'static str) -> Result<String, IgtlError> {
    let end = bytes.iter().position(|b| *b == 0).unwrap_or(bytes.len());
    let (text, pad) = bytes.split_at(end);
    if !text.iter().all(|b| (0x20..0x7f).contains(b)) || pad.iter().any(|b| *b != 0) {
        return Err(IgtlError::NotAscii(what));
    }
    Ok(String::from_utf8_lossy(text).into_owned())
}

impl Header {
    /// Read a header from its 58 bytes.
    pub fn parse(b: &[u8; HEADER_LEN]) -> Result<Header, IgtlError> {
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            u64::from_be_bytes(a)
        };
        let version = u16::from_be_bytes([b[0], b[1]]);
        if !(1..=2).contains(&version) {
            return Err(IgtlError::Version(version));
        }
        Ok(Header {
            version,
            kind: name_field(&b[2..14], "type")?,
            device: name_field(&b[14..34], "device name")?,
            timestamp: u64_at(34),
            body_size: u64_at(42),
            crc: u64_at(50),
        })
    }

    /// The 58 bytes.
    pub fn to_bytes(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..2].copy_from_slice(&self.version.to_be_bytes());
        put_name(&mut b[2..14], &self.kind);
        put_name(&mut b[14..34], &self.device);
        b[34..42].copy_from_slice(&self.timestamp.to_be_bytes());
        b[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        b[50..58].copy_from_slice(&self.crc.to_be_bytes());
        b
    }
}

/// `name` into a NUL-padded field, cut to the field (ASCII only: anything else becomes `_`).
fn put_name(field: &mut [u8], name: &str) {
    for (f, c) in field.iter_mut().zip(name.bytes()) {
        *f = if (0x20..0x7f).contains(&c) { c } else { b'_' };
    }
}

/// A whole message: the header (version 1, its size and CRC computed) and the body.
pub fn message(kind: &str, device: &str, timestamp: u64, body: &[u8]) -> Vec<u8> {
    let header = Header {
        version: 1,
        kind: kind.into(),
        device: device.into(),
        timestamp,
        body_size: body.len() as u64,
        crc: crc64(body),
    };
    let mut out = Vec::with_capacity(HEADER_LEN + body.len());
    out.extend_from_slice(&header.to_bytes());
    out.extend_from_slice(body);
    out
}

fn floats(out: &mut Vec<u8>, v: &[f32]) {
    for x in v {
        out.extend_from_slice(&x.to_be_bytes());
    }
}

/// A TRANSFORM: the upper 3×4 of a homogeneous transform, `m[row][col]`, translation in mm,
/// sent column by column (R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ, the specification's
/// order, which pyigtl and Slicer read).
pub fn transform(device: &str, timestamp: u64, m: &[[f32; 4]; 3]) -> Vec<u8> {
    let columns: Vec<f32> = (0..4).flat_map(|c| [m[0][c], m[1][c], m[2][c]]).collect();
    let mut body = Vec::with_capacity(48);
    floats(&mut body, &columns);
    message("TRANSFORM", device, timestamp, &body)
}

/// The upper 3×4 of the pose `rotation` at `translation_mm`, as [`transform`] sends it.
pub fn pose_rows(
    rotation: &nalgebra::UnitQuaternion<f64>,
    translation_mm: nalgebra::Vector3<f64>,
) -> [[f32; 4]; 3] {
    let r = rotation.to_rotation_matrix();
    let m = r.matrix();
    std::array::from_fn(|i| {
        [
            m[(i, 0)] as f32,
            m[(i, 1)] as f32,
            m[(i, 2)] as f32,
            translation_mm[i] as f32,
        ]
    })
}

/// The predicted wire tip's pose from the steerable segment's base and free end, mm: at the
/// free end, z along the tip (a tip along −z gets a half turn about x). Both gateways send
/// `TipToRobotBase` this way.
pub fn tip_rows(base_mm: nalgebra::Vector3<f64>, end_mm: nalgebra::Vector3<f64>) -> [[f32; 4]; 3] {
    use nalgebra::{Rotation3, UnitQuaternion, Vector3};
    let r = Rotation3::rotation_between(&Vector3::z(), &(end_mm - base_mm))
        .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
    pose_rows(&UnitQuaternion::from_rotation_matrix(&r), end_mm)
}

/// A POSITION: a position in mm and an orientation quaternion (x, y, z, w).
pub fn position(device: &str, timestamp: u64, p: [f32; 3], q: [f32; 4]) -> Vec<u8> {
    let mut body = Vec::with_capacity(28);
    floats(&mut body, &p);
    floats(&mut body, &q);
    message("POSITION", device, timestamp, &body)
}

/// STATUS codes the gateways send (the specification's table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum StatusCode {
    /// 1: OK (teleoperation or ready).
    Ok = 1,
    /// 3: panic mode (the emergency stop).
    Panic = 3,
    /// 7: time out (the link to the operator lost: commands expired).
    TimeOut = 7,
    /// 13: not ready (disarmed, holding, stopping).
    NotReady = 13,
    /// 14: manual mode (staff in local control).
    ManualMode = 14,
    /// 18: hardware failure (a fault).
    HardwareFailure = 18,
}

/// A STATUS: code ([`StatusCode`], or any of the specification's), subcode, an error name (at most 20 bytes) and a message, NUL-terminated.
pub fn status(
    device: &str,
    timestamp: u64,
    code: u16,
    subcode: i64,
    name: &str,
    text: &str,
) -> Vec<u8> {
    let mut body = Vec::with_capacity(30 + text.len() + 1);
    body.extend_from_slice(&code.to_be_bytes());
    body.extend_from_slice(&subcode.to_be_bytes());
    let mut field = [0u8; 20];
    put_name(&mut field, name);
    body.extend_from_slice(&field);
    body.extend(text.bytes().filter(|b| *b != 0));
    body.push(0);
    message("STATUS", device, timestamp, &body)
}

/// Where an IMAGE lies: its size in pixels, the spacing (mm per pixel) along i and j, the unit
/// directions of i, j and k in the receiver's frame, and the position of the image's centre in
/// mm (the specification places the image by its centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageGeometry {
    /// Columns (i) and rows (j); one slice.
    pub size: [u16; 2],
    /// Spacing along i, j and k, mm.
    pub spacing: [f32; 3],
    /// Unit direction of i, j and k.
    pub directions: [[f32; 3]; 3],
    /// The centre, mm.
    pub centre: [f32; 3],
}

/// Grey pixels, row by row.
#[derive(Debug, Clone, Copy)]
pub enum Pixels<'a> {
    /// 8-bit (scalar type 3, uint8).
    U8(&'a [u8]),
    /// 16-bit (scalar type 5, uint16; sent big-endian), a detector's raw counts.
    U16(&'a [u16]),
}

impl Pixels<'_> {
    fn len(&self) -> usize {
        match self {
            Pixels::U8(p) => p.len(),
            Pixels::U16(p) => p.len(),
        }
    }
}

/// The STATUS a console's OpenIGTLink server sends for the site's state it last received,
/// `since_state` ago: the site's own mapping ([`status_of`]) while states keep coming; once the
/// newest is older than [`crate::console::SITE_STATE_STALE_AFTER`], time out (7) named
/// `NoSiteState`: the console no longer knows what the site does, and a Slicer beside it must
/// not keep showing the last state as current.
pub fn console_status_of(
    state: crate::supervisor::State,
    reasons: crate::supervisor::Reason,
    since_state: std::time::Duration,
) -> (StatusCode, &'static str) {
    if since_state > crate::console::SITE_STATE_STALE_AFTER {
        (StatusCode::TimeOut, "NoSiteState")
    } else {
        status_of(state, reasons)
    }
}

/// An IMAGE of grey pixels in the RAS frame: the 72-byte image header (version 1, one
/// component, the scalar type, endian 1 = big, coordinate 1 = RAS, the size, the matrix
/// (direction × spacing for i, j, k, then the centre), the whole image as the subvolume) and
/// the pixels. None if the pixels do not match the size.
pub fn image(
    device: &str,
    timestamp: u64,
    g: &ImageGeometry,
    pixels: Pixels<'_>,
) -> Option<Vec<u8>> {
    let [w, h] = g.size;
    if pixels.len() != usize::from(w) * usize::from(h) || w == 0 || h == 0 {
        return None;
    }
    let scalar = match pixels {
        Pixels::U8(_) => 3,
        Pixels::U16(_) => 5,
    };
    let mut body = Vec::with_capacity(72 + pixels.len() * 2);
    body.extend_from_slice(&1u16.to_be_bytes());
    body.extend_from_slice(&[1, scalar, 1, 1]);
    for v in [w, h, 1] {
        body.extend_from_slice(&v.to_be_bytes());
    }
    for (d, s) in g.directions.iter().zip(g.spacing) {
        floats(&mut body, &[d[0] * s, d[1] * s, d[2] * s]);
    }
    floats(&mut body, &g.centre);
    for v in [0, 0, 0, w, h, 1] {
        body.extend_from_slice(&v.to_be_bytes());
    }
    match pixels {
        Pixels::U8(p) => body.extend_from_slice(p),
        Pixels::U16(p) => body.extend(p.iter().flat_map(|v| v.to_be_bytes())),
    }
    Some(message("IMAGE", device, timestamp, &body))
}

/// The STATUS the supervisor's state is shown as (the specification's codes): OK while the
/// system may move (ready, teleoperation), manual mode under the staff's local control, panic on
/// the emergency stop, time out when the remote's commands expired, hardware failure on a fault,
/// not ready otherwise (disarmed, stopping, holding). With the state's name as the error name.
pub fn status_of(
    state: crate::supervisor::State,
    reasons: crate::supervisor::Reason,
) -> (StatusCode, &'static str) {
    use crate::supervisor::{Reason, State};
    let code = match state {
        State::Ready | State::Teleop => StatusCode::Ok,
        State::LocalControl => StatusCode::ManualMode,
        State::EStop => StatusCode::Panic,
        State::Fault => StatusCode::HardwareFailure,
        State::Stopping | State::Hold if reasons.contains(Reason::COMMAND_EXPIRED) => {
            StatusCode::TimeOut
        }
        State::Disarmed | State::Stopping | State::Hold => StatusCode::NotReady,
    };
    (code, state.name())
}

/// A client's byte stream, framed: each message's header is checked as soon as its 58 bytes are
/// in, its body counted off and checked against the header's CRC, then dropped. Memory stays
/// within one header and one body of at most [`MAX_INCOMING_BODY`].
#[derive(Debug, Default)]
pub struct Incoming {
    header: Vec<u8>,
    body: Option<(Header, Vec<u8>)>,
    /// Whole messages read (and ignored).
    pub messages: u64,
}

impl Incoming {
    /// Take `bytes` as they came; an error closes the connection (the rest is not read).
    pub fn push(&mut self, mut bytes: &[u8]) -> Result<(), IgtlError> {
        while !bytes.is_empty() {
            match &mut self.body {
                None => {
                    let want = HEADER_LEN - self.header.len();
                    let take = want.min(bytes.len());
                    self.header.extend_from_slice(&bytes[..take]);
                    bytes = &bytes[take..];
                    if self.header.len() == HEADER_LEN {
                        let mut raw = [0u8; HEADER_LEN];
                        raw.copy_from_slice(&self.header);
                        self.header.clear();
                        let h = Header::parse(&raw)?;
                        if h.body_size > MAX_INCOMING_BODY {
                            return Err(IgtlError::TooLarge(h.body_size));
                        }
                        self.body = Some((h, Vec::new()));
                    }
                }
                Some((h, body)) => {
                    let want = h.body_size as usize - body.len();
                    let take = want.min(bytes.len());
                    body.extend_from_slice(&bytes[..take]);
                    bytes = &bytes[take..];
                }
            }
            if let Some((h, body)) = &self.body {
                if body.len() as u64 == h.body_size {
                    if crc64(body) != h.crc {
                        return Err(IgtlError::BadCrc);
                    }
                    self.body = None;
                    self.messages += 1;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
