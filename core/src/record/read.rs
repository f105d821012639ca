//! Reading a recording: scan, verify, recover, info.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use ring::signature::{UnparsedPublicKey, ECDSA_P256_SHA256_ASN1};
use serde::Serialize;

use super::*;

/// One message read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// Topic.
    pub topic: String,
    /// Log time, ns since the Unix epoch.
    pub log_time: u64,
    /// Payload.
    pub data: Vec<u8>,
}

/// A channel read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Topic.
    pub topic: String,
    /// Message encoding.
    pub message_encoding: String,
    /// Schema name, encoding and text.
    pub schema: Option<(String, String, Vec<u8>)>,
}

/// Everything readable in a recording, in file order.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    /// Messages, in the order they were written.
    pub messages: Vec<RecordedMessage>,
    /// Channels seen.
    pub channels: Vec<ChannelInfo>,
    /// The error that ended reading early, if any (a truncated or damaged file).
    pub error: Option<String>,
    /// The file ends with a footer and the MCAP magic (it was closed).
    pub closed: bool,
}

/// The largest record the readers accept (a chunk, or a message outside one). Without a limit a
/// damaged length field makes the reader allocate whatever it says; chunks are closed at most a
/// second and 8 MiB apart, so 64 MiB is far above anything a gateway writes.
pub const RECORD_LENGTH_LIMIT: usize = 64 << 20;

/// Read every message that can be read, in file order, stopping at the first damaged or missing
/// record. Chunk CRCs are checked before any of a chunk's messages is used, and the data- and
/// summary-section CRCs of a closed file are checked too.
///
/// A file the `mcap` reader itself fails on stops the scan there like any damage, with what was
/// read before it kept: fuzzing found that mcap 0.26's reader overflows a subtraction on an
/// uncompressed chunk whose record runs past the chunk's end (`core/fuzz`, target `recording`;
/// a panic with overflow checks, a wrapped length without them, which the workspace's profiles
/// turn into the same panic), so the reader runs behind `catch_unwind`.
pub fn scan(buf: &[u8]) -> Scan {
    let mut out = Scan {
        closed: buf.ends_with(mcap::MAGIC) && mcap::read::footer(buf).is_ok(),
        ..Default::default()
    };
    let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| scan_into(buf, &mut out)));
    if read.is_err() {
        out.error = Some("the MCAP reader failed on a malformed record (not a recording this gateway wrote intact)".into());
    }
    out
}

fn scan_into(buf: &[u8], out: &mut Scan) {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

    let options = LinearReaderOptions::default()
        .with_skip_end_magic(true)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_record_length_limit(RECORD_LENGTH_LIMIT);
    let mut reader = LinearReader::new_with_options(options);
    let mut rest = buf;
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut channels: HashMap<u16, usize> = HashMap::new();
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
                continue;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => {
                use mcap::records::op;
                if ![op::SCHEMA, op::CHANNEL, op::MESSAGE].contains(&opcode) {
                    continue; // nothing a scan uses, and nothing to trust a length in
                }
                if !lengths_fit(opcode, data) {
                    out.error = Some(format!(
                        "a length inside record 0x{opcode:02x} runs past the record's end"
                    ));
                    break;
                }
                mcap::read::parse_record(opcode, data)
            }
            Err(e) => Err(e),
        };
        match record {
            Ok(Record::Schema { header, data }) => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Ok(Record::Channel(c)) => {
                if let std::collections::hash_map::Entry::Vacant(slot) = channels.entry(c.id) {
                    slot.insert(out.channels.len());
                    out.channels.push(ChannelInfo {
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                        schema: schemas.get(&c.schema_id).cloned(),
                    });
                }
            }
            Ok(Record::Message { header, data }) => {
                let Some(&i) = channels.get(&header.channel_id) else {
                    out.error = Some(format!(
                        "message on undeclared channel {}",
                        header.channel_id
                    ));
                    break;
                };
                out.messages.push(RecordedMessage {
                    topic: out.channels[i].topic.clone(),
                    log_time: header.log_time,
                    data: data.into_owned(),
                });
            }
            Ok(_) => {}
            Err(e) => {
                out.error = Some(e.to_string());
                break;
            }
        }
    }
}

/// Whether every length-prefixed field of a Schema, Channel or Message record
/// (<https://mcap.dev/spec#records>) stays inside the record. mcap's parser allocates what a
/// string's length says before it reads it: fuzzing found a record of a few hundred bytes whose
/// string claimed 3.6 GB (`core/fuzz`, target `recording`).
fn lengths_fit(opcode: u8, data: &[u8]) -> bool {
    struct Fields<'a> {
        data: &'a [u8],
        at: usize,
    }
    impl Fields<'_> {
        fn skip(&mut self, n: usize, end: usize) -> Option<()> {
            self.at = self.at.checked_add(n).filter(|&e| e <= end)?;
            Some(())
        }
        fn len(&mut self, end: usize) -> Option<usize> {
            let b = self.data.get(self.at..self.at.checked_add(4)?)?;
            let n = u32::from_le_bytes(b.try_into().ok()?) as usize;
            self.skip(4, end)?;
            Some(n)
        }
        /// A uint32-length-prefixed string or byte array ending by `end`.
        fn prefixed(&mut self, end: usize) -> Option<()> {
            let n = self.len(end)?;
            self.skip(n, end)
        }
    }
    let end = data.len();
    let mut f = Fields { data, at: 0 };
    let mut fit = || -> Option<()> {
        match opcode {
            mcap::records::op::SCHEMA => {
                f.skip(2, end)?; // id
                f.prefixed(end)?; // name
                f.prefixed(end)?; // encoding
                f.prefixed(end) // data
            }
            mcap::records::op::CHANNEL => {
                f.skip(4, end)?; // id, schema id
                f.prefixed(end)?; // topic
                f.prefixed(end)?; // message encoding
                let map = f.len(end)?; // metadata: its byte length, then key and value strings
                let map_end = f.at.checked_add(map).filter(|&e| e <= end)?;
                while f.at < map_end {
                    f.prefixed(map_end)?;
                    f.prefixed(map_end)?;
                }
                Some(())
            }
            _ => f.skip(22, end), // channel id, sequence, log and publish time; then the data
        }
    };
    fit().is_some()
}

/// What [`verify`] concluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrity {
    /// Every message is covered by a valid signed checkpoint and the file was closed.
    Intact,
    /// The file ends early (a crash or a cut copy): the messages up to the last valid checkpoint
    /// are authentic, the rest is unsigned or missing.
    Truncated,
    /// The content does not match its signatures, or the file is damaged inside.
    Altered,
}

/// The verification report.
#[derive(Debug, Clone, Serialize)]
pub struct Verification {
    /// The conclusion.
    pub integrity: Integrity,
    /// Why, in words.
    pub detail: String,
    /// The gateway that wrote the recording.
    pub gateway: String,
    /// Messages read (excluding checkpoints).
    pub messages: u64,
    /// Valid checkpoints.
    pub checkpoints: u64,
    /// Messages covered by the last valid checkpoint.
    pub verified_messages: u64,
    /// Log time of the last valid checkpoint, ns since the Unix epoch.
    pub verified_until_ns: u64,
    /// When the recording started (the header's epoch), ns since the Unix epoch: the time the
    /// signer's certificate must have been valid at.
    pub started_unix_ns: u64,
    /// The signer's certificate (DER) from the header, for the caller to check against a CA.
    #[serde(skip)]
    pub certificate: Vec<u8>,
    /// The signing key from the header.
    #[serde(skip)]
    pub public_key: Vec<u8>,
}

/// Check a recording's hash chain and signatures (the key is the one in its header; the caller
/// checks that header's certificate against the CA, and that its key is this key).
pub fn verify(buf: &[u8]) -> Verification {
    let scan = scan(buf);
    let mut v = Verification {
        integrity: Integrity::Altered,
        detail: String::new(),
        gateway: String::new(),
        messages: 0,
        checkpoints: 0,
        verified_messages: 0,
        verified_until_ns: 0,
        started_unix_ns: 0,
        certificate: Vec::new(),
        public_key: Vec::new(),
    };
    let Some(first) = scan.messages.first() else {
        v.detail = format!(
            "no readable message{}",
            scan.error.map(|e| format!(" ({e})")).unwrap_or_default()
        );
        return v;
    };
    let header: Header = match (first.topic == topics::SESSION)
        .then(|| serde_json::from_slice(&first.data).ok())
        .flatten()
    {
        Some(h) => h,
        None => {
            v.detail = "the first message is not a recording header".into();
            return v;
        }
    };
    v.gateway = header.gateway.clone();
    v.started_unix_ns = header.epoch_unix_ns;
    let (Some(file_id), Some(public_key), Some(certificate)) = (
        unhex(&header.file_id).and_then(|b| <[u8; 16]>::try_from(b).ok()),
        unhex(&header.public_key),
        unhex(&header.certificate),
    ) else {
        v.detail = "the header's file id, key or certificate is malformed".into();
        return v;
    };
    if header.format != FORMAT {
        v.detail = format!("unknown format {:?}", header.format);
        return v;
    }
    v.public_key = public_key.clone();
    v.certificate = certificate;
    let key = UnparsedPublicKey::new(&ECDSA_P256_SHA256_ASN1, public_key);
    let mut chain = Chain::new(&file_id);
    let mut closed_by_final = false;
    for (i, m) in scan.messages.iter().enumerate() {
        if closed_by_final {
            v.detail = format!("message {i} follows the final checkpoint");
            return v;
        }
        if m.topic != topics::CHAIN {
            chain.push(&m.topic, m.log_time, &m.data);
            v.messages += 1;
            continue;
        }
        let cp: Checkpoint = match serde_json::from_slice(&m.data) {
            Ok(c) => c,
            Err(e) => {
                v.detail = format!("checkpoint {} is malformed: {e}", v.checkpoints + 1);
                return v;
            }
        };
        let signed = Chain::signed_bytes(&file_id, cp.count, &chain.head(), cp.final_);
        let sig_ok = unhex(&cp.signature).is_some_and(|s| key.verify(&signed, &s).is_ok());
        if cp.count != chain.count() || cp.head != hex(&chain.head()) || !sig_ok {
            v.detail = format!(
                "checkpoint {} (covering {} messages) does not match the {} messages before it: \
                 a message was altered, inserted or removed",
                v.checkpoints + 1,
                cp.count,
                chain.count()
            );
            return v;
        }
        v.checkpoints += 1;
        v.verified_messages = chain.count();
        v.verified_until_ns = m.log_time;
        closed_by_final = cp.final_;
    }
    let tail = v.messages - v.verified_messages;
    match (&scan.error, scan.closed, closed_by_final) {
        (Some(e), true, _) => {
            v.integrity = Integrity::Altered;
            v.detail = format!("the file is damaged inside: {e}");
        }
        (None, true, true) => {
            v.integrity = Integrity::Intact;
            v.detail = format!(
                "{} messages, {} signed checkpoints, closed",
                v.messages, v.checkpoints
            );
        }
        (None, true, false) => {
            v.integrity = Integrity::Truncated;
            v.detail = format!(
                "closed without a final checkpoint (recovered?): {} of {} messages verified, {tail} unsigned",
                v.verified_messages, v.messages
            );
        }
        (err, false, _) => {
            v.integrity = Integrity::Truncated;
            v.detail = format!(
                "not closed{}: {} of {} messages verified, {tail} after the last checkpoint",
                err.as_ref().map(|e| format!(" ({e})")).unwrap_or_default(),
                v.verified_messages,
                v.messages
            );
        }
    }
    v
}

/// What [`recover`] did.
#[derive(Debug, Clone, Serialize)]
pub struct Recovery {
    /// Messages copied.
    pub messages: u64,
    /// Why the original ended (if it was damaged or cut).
    pub original_error: Option<String>,
    /// Whether the original was already closed.
    pub original_closed: bool,
}

/// Rewrite every readable message of a (truncated) recording into a valid, closed MCAP file.
/// Messages, topics, schemas and log times are kept exactly, so [`verify`] of the result checks
/// the chain up to the last checkpoint the original had; no new checkpoint is signed.
pub fn recover<W: Write + Seek>(buf: &[u8], sink: W) -> Result<(W, Recovery), RecordError> {
    let scan = scan(buf);
    let mut w = write_options().create(sink)?;
    let mut ids: HashMap<&str, u16> = HashMap::new();
    for c in &scan.channels {
        let schema_id = match &c.schema {
            Some((name, enc, data)) => w.add_schema(name, enc, data)?,
            None => 0,
        };
        let id = w.add_channel(schema_id, &c.topic, &c.message_encoding, &BTreeMap::new())?;
        ids.insert(c.topic.as_str(), id);
    }
    let mut meta = BTreeMap::new();
    meta.insert(
        "original_error".to_string(),
        scan.error.clone().unwrap_or_default(),
    );
    meta.insert("messages".to_string(), scan.messages.len().to_string());
    w.write_metadata(&mcap::records::Metadata {
        name: "tsg-recovered".into(),
        metadata: meta,
    })?;
    for (seq, m) in scan.messages.iter().enumerate() {
        let Some(&channel_id) = ids.get(m.topic.as_str()) else {
            return Err(RecordError::UnknownTopic(m.topic.clone()));
        };
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: seq as u32,
                log_time: m.log_time,
                publish_time: m.log_time,
            },
            &m.data,
        )?;
    }
    w.finish()?;
    Ok((
        w.into_inner(),
        Recovery {
            messages: scan.messages.len() as u64,
            original_error: scan.error,
            original_closed: scan.closed,
        },
    ))
}

/// Per-channel summary for `record info`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TopicInfo {
    /// Messages.
    pub messages: u64,
    /// Payload bytes.
    pub bytes: u64,
    /// First and last log time, ns since the Unix epoch.
    pub first_ns: u64,
    /// Last log time.
    pub last_ns: u64,
    /// Schema name.
    pub schema: String,
}

/// `record info`.
#[derive(Debug, Clone, Serialize)]
pub struct Info {
    /// The header.
    pub header: Option<Header>,
    /// The file was closed.
    pub closed: bool,
    /// The error that ended reading, if any.
    pub error: Option<String>,
    /// Duration from the first to the last message, s.
    pub duration_s: f64,
    /// Per topic.
    pub topics: BTreeMap<String, TopicInfo>,
}

/// Summarize a recording.
pub fn info(buf: &[u8]) -> Info {
    let scan = scan(buf);
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    for c in &scan.channels {
        topics.entry(c.topic.clone()).or_default().schema =
            c.schema.as_ref().map(|s| s.0.clone()).unwrap_or_default();
    }
    for m in &scan.messages {
        let t = topics.entry(m.topic.clone()).or_default();
        if t.messages == 0 {
            t.first_ns = m.log_time;
        }
        t.messages += 1;
        t.bytes += m.data.len() as u64;
        t.last_ns = t.last_ns.max(m.log_time);
    }
    let first = scan.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
    let last = scan.messages.iter().map(|m| m.log_time).max().unwrap_or(0);
    Info {
        header: scan
            .messages
            .first()
            .filter(|m| m.topic == topics::SESSION)
            .and_then(|m| serde_json::from_slice(&m.data).ok()),
        closed: scan.closed,
        error: scan.error,
        duration_s: (last - first) as f64 * 1e-9,
        topics,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcap::records::op;

    fn prefixed(out: &mut Vec<u8>, b: &[u8]) {
        out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        out.extend_from_slice(b);
    }

    #[test]
    fn a_length_past_its_record_is_caught_before_mcap_parses_it() {
        let mut schema = vec![1, 0];
        prefixed(&mut schema, b"foxglove.Log");
        prefixed(&mut schema, b"jsonschema");
        prefixed(&mut schema, b"{}");
        assert!(lengths_fit(op::SCHEMA, &schema));
        for cut in 0..schema.len() {
            assert!(!lengths_fit(op::SCHEMA, &schema[..cut]), "cut at {cut}");
        }
        let mut huge = vec![1, 0];
        huge.extend_from_slice(&u32::MAX.to_le_bytes());
        huge.extend_from_slice(b"name");
        assert!(!lengths_fit(op::SCHEMA, &huge));

        let mut map = Vec::new();
        prefixed(&mut map, b"key");
        prefixed(&mut map, b"value");
        let mut channel = vec![2, 0, 1, 0];
        prefixed(&mut channel, b"/tf");
        prefixed(&mut channel, b"json");
        let good = {
            let mut c = channel.clone();
            prefixed(&mut c, &map);
            c
        };
        assert!(lengths_fit(op::CHANNEL, &good));
        // A value that runs past the map (though not past the record).
        let mut bad_map = Vec::new();
        prefixed(&mut bad_map, b"key");
        bad_map.extend_from_slice(&100u32.to_le_bytes());
        let mut bad = channel.clone();
        prefixed(&mut bad, &bad_map);
        bad.extend_from_slice(&[0; 200]);
        assert!(!lengths_fit(op::CHANNEL, &bad));

        assert!(lengths_fit(op::MESSAGE, &[0; 22]));
        assert!(!lengths_fit(op::MESSAGE, &[0; 21]));
    }
}
