//! The image channels in protobuf (issue #16: compact recordings).
//!
//! Fluoroscopy images are PNG or JPEG already; as JSON their bytes had to be base64 (a third
//! more, which zstd then spent its time squeezing back out). These channels are
//! `foxglove.CompressedImage` in Foxglove's own protobuf schema instead, the bytes as they are, and
//! the schema is the `FileDescriptorSet` a protobuf reader builds its decoder from
//! (<https://mcap.dev/spec/registry#protobuf>): `foxglove/CompressedImage.proto` with its one
//! dependency, `google/protobuf/timestamp.proto`. Both files are encoded here as the published
//! generated code has them (the tests compare the bytes with `foxglove-schemas-protobuf` 0.4.0's
//! `CompressedImage_pb2.py` and with protobuf's own `Timestamp` descriptor), so Foxglove and the
//! Python `mcap-protobuf-support` decoder read the recording with no `.proto` file of ours.
//!
//! The encoding is the protobuf wire format (<https://protobuf.dev/programming-guides/encoding/>):
//! only varints and length-delimited fields are needed. [`CompressedImage::decode`] reads it back
//! (for `record export` and the tests) and refuses anything out of bounds with a clear error.

/// The wire types used here.
const VARINT: u64 = 0;
const I64: u64 = 1;
const LEN: u64 = 2;
const I32: u64 = 5;

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u32, wire: u64) {
    varint(out, (u64::from(field) << 3) | wire);
}

/// A varint field (proto3: a zero is not written).
fn uint(out: &mut Vec<u8>, field: u32, v: u64) {
    if v != 0 {
        key(out, field, VARINT);
        varint(out, v);
    }
}

/// A length-delimited field: bytes, a string or an embedded message.
fn bytes(out: &mut Vec<u8>, field: u32, b: &[u8]) {
    key(out, field, LEN);
    varint(out, b.len() as u64);
    out.extend_from_slice(b);
}

/// A singular string (proto3: an empty one is not written).
fn text(out: &mut Vec<u8>, field: u32, s: &str) {
    if !s.is_empty() {
        bytes(out, field, s.as_bytes());
    }
}

/// `foxglove/CompressedImage.proto`'s `FileDescriptorProto` as Foxglove publishes it: the bytes
/// `foxglove-schemas-protobuf` 0.4.0 (PyPI, MIT) registers in `CompressedImage_pb2.py`.
const COMPRESSED_IMAGE_FILE: &[u8] = b"\n\x1efoxglove/CompressedImage.proto\x12\x08foxglove\x1a\x1fgoogle/protobuf/timestamp.proto\"p\n\x0fCompressedImage\x12-\n\ttimestamp\x18\x01 \x01(\x0b2\x1a.google.protobuf.Timestamp\x12\x10\n\x08frame_id\x18\x04 \x01(\t\x12\x0c\n\x04data\x18\x02 \x01(\x0c\x12\x0e\n\x06format\x18\x03 \x01(\tb\x06proto3";

/// `google/protobuf/timestamp.proto`'s `FileDescriptorProto` as protobuf 7.37 (PyPI, BSD-3)
/// serializes it, with its name, package, message and syntax only: the file options (Java and C#
/// package names, …) are for code generators, not decoders.
const TIMESTAMP_FILE: &[u8] = b"\n\x1fgoogle/protobuf/timestamp.proto\x12\x0fgoogle.protobuf\";\n\tTimestamp\x12\x18\n\x07seconds\x18\x01 \x01(\x03R\x07seconds\x12\x14\n\x05nanos\x18\x02 \x01(\x05R\x05nanosb\x06proto3";

const SET_LEN: usize = 2 + TIMESTAMP_FILE.len() + 3 + COMPRESSED_IMAGE_FILE.len();

// The set's framing below writes a one-byte and a two-byte length.
const _: () = assert!(TIMESTAMP_FILE.len() < 0x80);
const _: () = assert!(COMPRESSED_IMAGE_FILE.len() >= 0x80 && COMPRESSED_IMAGE_FILE.len() < 0x4000);

const fn descriptor_set() -> [u8; SET_LEN] {
    let mut out = [0u8; SET_LEN];
    // FileDescriptorSet.file = 1, length-delimited, the dependency first.
    out[0] = 0x0a;
    out[1] = TIMESTAMP_FILE.len() as u8;
    let mut i = 0;
    while i < TIMESTAMP_FILE.len() {
        out[2 + i] = TIMESTAMP_FILE[i];
        i += 1;
    }
    let at = 2 + TIMESTAMP_FILE.len();
    out[at] = 0x0a;
    out[at + 1] = (COMPRESSED_IMAGE_FILE.len() as u8 & 0x7f) | 0x80;
    out[at + 2] = (COMPRESSED_IMAGE_FILE.len() >> 7) as u8;
    let mut i = 0;
    while i < COMPRESSED_IMAGE_FILE.len() {
        out[at + 3 + i] = COMPRESSED_IMAGE_FILE[i];
        i += 1;
    }
    out
}

/// The schema of a `foxglove.CompressedImage` channel: the `FileDescriptorSet` of
/// `google/protobuf/timestamp.proto` and `foxglove/CompressedImage.proto`, dependency first.
pub const COMPRESSED_IMAGE_SCHEMA: &[u8] = &descriptor_set();

/// A `foxglove.CompressedImage`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CompressedImage {
    /// The capture time, ns since the Unix epoch.
    pub unix_ns: u64,
    /// The plane's frame (`plane_A`, `plane_B`).
    pub frame_id: String,
    /// The encoded image as sent.
    pub data: Vec<u8>,
    /// `jpeg` or `png`.
    pub format: String,
}

/// Why bytes are not a `foxglove.CompressedImage`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The bytes end inside a field.
    #[error("truncated at byte {0}")]
    Truncated(usize),
    /// A varint longer than ten bytes.
    #[error("varint too long at byte {0}")]
    Varint(usize),
    /// A wire type protobuf does not have (3 and 4, groups, included).
    #[error("wire type {1} at byte {0}")]
    WireType(usize, u64),
    /// A known field of the wrong wire type, or a string that is not UTF-8.
    #[error("field {0} is malformed")]
    Field(u64),
}

struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn varint(&mut self) -> Result<u64, DecodeError> {
        let start = self.at;
        let mut v = 0u64;
        for shift in (0..70).step_by(7) {
            let Some(&b) = self.buf.get(self.at) else {
                return Err(DecodeError::Truncated(self.at));
            };
            self.at += 1;
            if shift == 63 && b > 1 {
                return Err(DecodeError::Varint(start));
            }
            v |= u64::from(b & 0x7f) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err(DecodeError::Varint(start))
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], DecodeError> {
        let end = usize::try_from(n)
            .ok()
            .and_then(|n| self.at.checked_add(n))
            .filter(|&end| end <= self.buf.len())
            .ok_or(DecodeError::Truncated(self.at))?;
        let b = &self.buf[self.at..end];
        self.at = end;
        Ok(b)
    }

    /// The next field: its number, and its value (a varint, or the bytes of any other type).
    fn next(&mut self) -> Result<Option<(u64, Value<'a>)>, DecodeError> {
        if self.at == self.buf.len() {
            return Ok(None);
        }
        let at = self.at;
        let key = self.varint()?;
        let value = match key & 7 {
            VARINT => Value::Varint(self.varint()?),
            I64 => Value::Bytes(self.take(8)?),
            LEN => {
                let n = self.varint()?;
                Value::Bytes(self.take(n)?)
            }
            I32 => Value::Bytes(self.take(4)?),
            other => return Err(DecodeError::WireType(at, other)),
        };
        Ok(Some((key >> 3, value)))
    }
}

enum Value<'a> {
    Varint(u64),
    Bytes(&'a [u8]),
}

impl CompressedImage {
    /// The protobuf encoding.
    pub fn encode(&self) -> Vec<u8> {
        Self::encode_parts(self.unix_ns, &self.frame_id, &self.data, &self.format)
    }

    /// The protobuf encoding of an image from its parts (no copy of `data` first).
    pub fn encode_parts(unix_ns: u64, frame_id: &str, data: &[u8], format: &str) -> Vec<u8> {
        let mut ts = Vec::with_capacity(12);
        uint(&mut ts, 1, unix_ns / 1_000_000_000);
        uint(&mut ts, 2, unix_ns % 1_000_000_000);
        let mut out = Vec::with_capacity(data.len() + 64);
        bytes(&mut out, 1, &ts);
        text(&mut out, 4, frame_id);
        if !data.is_empty() {
            bytes(&mut out, 2, data);
        }
        text(&mut out, 3, format);
        out
    }

    /// The image in Foxglove's JSON form of the schema (`data` in base64), as `record export`
    /// prints it.
    pub fn to_json(&self) -> serde_json::Value {
        use base64::Engine;
        serde_json::json!({
            "timestamp": super::foxglove_time(self.unix_ns),
            "frame_id": self.frame_id,
            "data": base64::engine::general_purpose::STANDARD.encode(&self.data),
            "format": self.format,
        })
    }

    /// Read one back. Unknown fields are skipped, as protobuf readers do; a negative or
    /// out-of-range time is refused.
    pub fn decode(buf: &[u8]) -> Result<Self, DecodeError> {
        let mut image = CompressedImage {
            unix_ns: 0,
            frame_id: String::new(),
            data: Vec::new(),
            format: String::new(),
        };
        let utf8 = |field: u64, b: &[u8]| {
            String::from_utf8(b.to_vec()).map_err(|_| DecodeError::Field(field))
        };
        let mut r = Reader { buf, at: 0 };
        while let Some((number, value)) = r.next()? {
            match (number, value) {
                (1, Value::Bytes(ts)) => {
                    let (mut seconds, mut nanos) = (0u64, 0u64);
                    let mut t = Reader { buf: ts, at: 0 };
                    while let Some((n, v)) = t.next()? {
                        match (n, v) {
                            (1, Value::Varint(s)) => seconds = s,
                            (2, Value::Varint(ns)) => nanos = ns,
                            (1 | 2, _) => return Err(DecodeError::Field(1)),
                            _ => {}
                        }
                    }
                    image.unix_ns = (nanos < 1_000_000_000)
                        .then(|| seconds.checked_mul(1_000_000_000)?.checked_add(nanos))
                        .flatten()
                        .ok_or(DecodeError::Field(1))?;
                }
                (2, Value::Bytes(b)) => image.data = b.to_vec(),
                (3, Value::Bytes(b)) => image.format = utf8(3, b)?,
                (4, Value::Bytes(b)) => image.frame_id = utf8(4, b)?,
                (n @ 1..=4, _) => return Err(DecodeError::Field(n)),
                _ => {}
            }
        }
        Ok(image)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schema_is_a_descriptor_set_of_the_two_published_files_dependency_first() {
        let mut r = Reader {
            buf: COMPRESSED_IMAGE_SCHEMA,
            at: 0,
        };
        let mut files = Vec::new();
        while let Some((n, v)) = r.next().unwrap() {
            let Value::Bytes(b) = v else {
                panic!("field {n}")
            };
            assert_eq!(n, 1);
            files.push(b);
        }
        assert_eq!(files, [TIMESTAMP_FILE, COMPRESSED_IMAGE_FILE]);
        // The message's fields as Foxglove numbers them: timestamp 1, data 2, format 3, frame 4.
        for (name, number) in [
            ("timestamp", 1),
            ("data", 2),
            ("format", 3),
            ("frame_id", 4),
        ] {
            let mut want = vec![0x0a, name.len() as u8];
            want.extend_from_slice(name.as_bytes());
            want.extend_from_slice(&[0x18, number]);
            assert!(
                COMPRESSED_IMAGE_FILE.windows(want.len()).any(|w| w == want),
                "{name}"
            );
        }
    }

    #[test]
    fn an_image_round_trips_and_its_bytes_are_carried_as_they_are() {
        let data: Vec<u8> = (0..70_000u32).map(|i| (i * 7919 % 251) as u8).collect();
        let image = CompressedImage {
            unix_ns: 1_766_534_400_123_456_789,
            frame_id: "plane_B".into(),
            data: data.clone(),
            format: "png".into(),
        };
        let enc = image.encode();
        // Key 0x0a, the 11-byte timestamp; 0x22 "plane_B"; 0x12, a 3-byte length, the bytes.
        assert_eq!(&enc[..2], &[0x0a, 11]);
        assert_eq!(&enc[13..15], &[0x22, 7]);
        assert_eq!(&enc[22..26], &[0x12, 0xf0, 0xa2, 0x04]);
        assert_eq!(&enc[26..26 + data.len()], &data[..]);
        assert_eq!(enc.len(), 26 + data.len() + 5);
        assert_eq!(CompressedImage::decode(&enc).unwrap(), image);
    }

    #[test]
    fn malformed_images_are_refused_without_panicking() {
        let good = CompressedImage::encode_parts(5_000_000_001, "plane_A", b"\xff\xd8jpeg", "jpeg");
        // Every prefix is either a whole image (cut between fields) or a clear error.
        for n in 0..good.len() {
            match CompressedImage::decode(&good[..n]) {
                Ok(_) | Err(DecodeError::Truncated(_)) => {}
                Err(e) => panic!("prefix {n}: {e}"),
            }
        }
        assert_eq!(
            CompressedImage::decode(&[0x12, 0xff, 0xff, 0xff, 0xff, 0x0f]),
            Err(DecodeError::Truncated(6))
        );
        assert_eq!(
            CompressedImage::decode(&[0x0b]),
            Err(DecodeError::WireType(0, 3))
        );
        assert_eq!(
            CompressedImage::decode(&[0x10, 1]),
            Err(DecodeError::Field(2))
        );
        assert_eq!(
            CompressedImage::decode(&[0x1a, 2, 0xc3, 0x28]),
            Err(DecodeError::Field(3))
        );
        let mut long = vec![0x08];
        long.extend_from_slice(&[0x80; 10]);
        long.push(0x01);
        assert_eq!(CompressedImage::decode(&long), Err(DecodeError::Varint(1)));
        assert_eq!(
            CompressedImage::decode(&[0x08, 1]),
            Err(DecodeError::Field(1))
        );
        // Unknown fields are skipped; a time past u64 ns is refused.
        let mut with_unknown = vec![0x78, 5, 0x7d, 1, 2, 3, 4];
        with_unknown.extend_from_slice(&good);
        assert_eq!(
            CompressedImage::decode(&with_unknown).unwrap().unix_ns,
            5_000_000_001
        );
        let mut late = Vec::new();
        uint(&mut late, 1, u64::MAX / 1_000_000_000 + 1);
        let mut far = Vec::new();
        bytes(&mut far, 1, &late);
        assert_eq!(CompressedImage::decode(&far), Err(DecodeError::Field(1)));
    }
}
