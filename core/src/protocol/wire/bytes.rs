//! The wire format's byte level: a writer and a bounded reader (little-endian, u16-length
//! byte strings, every read checked), the header check, and the teleoperation command's layout.

use super::{WireError, MAGIC, VERSION};
use crate::protocol::remote_to_site::{ModeRequest, ShownFrame, TeleopCommand};
use crate::protocol::SessionId;
use crate::time::RemoteTime;

pub(super) struct Writer(pub(super) Vec<u8>);

impl Writer {
    pub(super) fn new(kind: u8) -> Self {
        let mut v = Vec::with_capacity(160);
        v.extend_from_slice(&MAGIC);
        v.push(VERSION);
        v.push(kind);
        Writer(v)
    }
    pub(super) fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    pub(super) fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn i64(&mut self, v: i64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn bytes(&mut self, b: &[u8]) {
        self.0.extend_from_slice(b);
    }
    pub(super) fn blob(&mut self, b: &[u8]) {
        // Encoders only see our own bounded values; clamp rather than panic regardless.
        let n = b.len().min(u16::MAX as usize);
        self.u16(n as u16);
        self.0.extend_from_slice(&b[..n]);
    }
    pub(super) fn opt_u64(&mut self, v: Option<u64>) {
        match v {
            Some(x) => {
                self.u8(1);
                self.u64(x);
            }
            None => {
                self.u8(0);
                self.u64(0);
            }
        }
    }
}

pub(super) struct Reader<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).ok_or(WireError::Truncated)?;
        let s = self.b.get(self.at..end).ok_or(WireError::Truncated)?;
        self.at = end;
        Ok(s)
    }
    pub(super) fn array<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }
    pub(super) fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }
    pub(super) fn u16(&mut self) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    pub(super) fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    pub(super) fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    pub(super) fn i64(&mut self) -> Result<i64, WireError> {
        Ok(i64::from_le_bytes(self.array()?))
    }
    pub(super) fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    pub(super) fn blob(&mut self, field: &'static str, max: usize) -> Result<Vec<u8>, WireError> {
        let n = self.u16()? as usize;
        if n > max {
            return Err(WireError::TooLong(field));
        }
        Ok(self.take(n)?.to_vec())
    }
    pub(super) fn bool(&mut self, field: &'static str) -> Result<bool, WireError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(WireError::InvalidField(field)),
        }
    }
    pub(super) fn opt_u64(&mut self, field: &'static str) -> Result<Option<u64>, WireError> {
        let present = self.bool(field)?;
        let v = self.u64()?;
        Ok(present.then_some(v))
    }
    pub(super) fn f64s<const N: usize>(&mut self) -> Result<[f64; N], WireError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64()?;
        }
        Ok(out)
    }
    pub(super) fn finish(&self) -> Result<(), WireError> {
        match self.b.len() - self.at {
            0 => Ok(()),
            n => Err(WireError::TrailingBytes(n)),
        }
    }
}

/// Check magic and version and return the message type and a reader after the header.
pub(super) fn header(bytes: &[u8]) -> Result<(u8, Reader<'_>), WireError> {
    let mut r = Reader { b: bytes, at: 0 };
    if r.array::<2>()? != MAGIC {
        return Err(WireError::BadMagic);
    }
    let version = r.u8()?;
    if version != VERSION {
        return Err(WireError::UnknownVersion(version));
    }
    let kind = r.u8()?;
    Ok((kind, r))
}

pub(super) fn write_command(w: &mut Writer, c: &TeleopCommand) {
    w.u64(c.seq);
    w.i64(c.sent_at.0);
    w.u8(u8::from(c.deadman));
    for v in c.twist {
        w.f64(v);
    }
    w.f64(c.guidewire);
    w.f64(c.catheter);
    match c.mode {
        ModeRequest::Position => {
            w.u8(0);
            w.u8(0)
        }
        ModeRequest::NullSpace => {
            w.u8(1);
            w.u8(0)
        }
        ModeRequest::GoToPose(i) => {
            w.u8(2);
            w.u8(i)
        }
    }
    match c.shown_frame {
        Some(f) => {
            w.u8(1);
            w.u8(f.plane);
            w.u64(f.id);
        }
        None => {
            w.u8(0);
            w.u8(0);
            w.u64(0);
        }
    }
}

pub(super) fn read_command(
    r: &mut Reader<'_>,
    session: SessionId,
) -> Result<TeleopCommand, WireError> {
    let seq = r.u64()?;
    let sent_at = RemoteTime(r.i64()?);
    let deadman = r.bool("deadman")?;
    let twist = r.f64s::<6>()?;
    let guidewire = r.f64()?;
    let catheter = r.f64()?;
    let mode = match (r.u8()?, r.u8()?) {
        (0, 0) => ModeRequest::Position,
        (1, 0) => ModeRequest::NullSpace,
        (2, i) => ModeRequest::GoToPose(i),
        _ => return Err(WireError::InvalidField("mode")),
    };
    let has_frame = r.bool("shown_frame")?;
    let plane = r.u8()?;
    let id = r.u64()?;
    Ok(TeleopCommand {
        session,
        seq,
        sent_at,
        deadman,
        twist,
        guidewire,
        catheter,
        mode,
        shown_frame: has_frame.then_some(ShownFrame { plane, id }),
    })
}
