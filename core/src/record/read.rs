//! Reading a recording: scan, verify, recover, info.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, Write};
use std::ops::ControlFlow;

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

/// One thing read from a recording, in file order ([`read`]).
#[derive(Debug)]
pub enum Item<'a> {
    /// A channel, the first time it is declared.
    Channel(&'a ChannelInfo),
    /// A message, with the channel it is on.
    Message(&'a ChannelInfo, RecordedMessage),
}

/// How [`read`] ended.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct End {
    /// The error that ended reading early, if any (a truncated or damaged file, or the source's
    /// own read error).
    pub error: Option<String>,
    /// The file ends with a footer and the MCAP magic (it was closed). False when the visitor
    /// stopped the reading or the source failed: the end was not reached.
    pub closed: bool,
}

/// The most [`read`] asks of its source at a time. The reader's own hint can be a whole chunk;
/// asking for at most this keeps what a damaged length field makes it allocate to what the file
/// really holds.
const READ_BLOCK: usize = 1 << 20;

/// Read every message that can be read from `src`, in file order, handing each to `visit` as it
/// comes, stopping at the first damaged or missing record or when `visit` breaks. Chunk CRCs are
/// checked before any of a chunk's messages is used, and the data- and summary-section CRCs of a
/// closed file are checked too.
///
/// What is held at once is one record (a chunk, compressed and decompressed: at most 8 MiB as the
/// writer closes them, [`RECORD_LENGTH_LIMIT`] at most for any file), the channels, and the
/// file's first and last bytes, whatever the file's size: `record verify` of a day's recording
/// (tens of GB of images) no longer reads it into memory (issue #13, defect 6;
/// `core/tests/record_memory.rs` measures it). After an error the rest of `src` is still read,
/// without parsing, to learn whether the file was closed, so a file damaged inside is told from
/// one cut short.
///
/// A file the `mcap` reader itself fails on stops the reading there like any damage, with what
/// was read before it kept: fuzzing found that mcap 0.26's reader overflows a subtraction on an
/// uncompressed chunk whose record runs past the chunk's end (`core/fuzz`, target `recording`;
/// a panic with overflow checks, a wrapped length without them, which the workspace's profiles
/// turn into the same panic), so the reader runs behind `catch_unwind`.
pub fn read<R: Read>(mut src: R, mut visit: impl FnMut(Item<'_>) -> ControlFlow<()>) -> End {
    let mut ends = Ends::default();
    let mut end = End::default();
    let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_into(&mut src, &mut visit, &mut ends)
    }));
    let stop = match read {
        Ok(stop) => stop,
        Err(_) => Stop::Damaged(
            "the MCAP reader failed on a malformed record (not a recording this gateway wrote intact)"
                .into(),
        ),
    };
    match stop {
        Stop::Visitor => return end,
        Stop::Source(e) => {
            end.error = Some(format!("reading the file: {e}"));
            return end;
        }
        Stop::Damaged(e) => end.error = Some(e),
        Stop::Done => {}
    }
    // The reader stops at the footer without taking the end magic, or at the damage: the rest of
    // the file says whether it was closed.
    let mut block = vec![0; 64 << 10];
    loop {
        match src.read(&mut block) {
            Ok(0) => break,
            Ok(n) => ends.push(&block[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                end.error.get_or_insert(format!("reading the file: {e}"));
                return end;
            }
        }
    }
    end.closed = ends.closed();
    end
}

/// Why [`read_into`] stopped.
enum Stop {
    /// The end of the records.
    Done,
    /// The visitor broke.
    Visitor,
    /// A damaged or missing record.
    Damaged(String),
    /// The source failed.
    Source(std::io::Error),
}

/// A file's first bytes and its last, all that [`mcap::read::footer`] looks at.
#[derive(Default)]
struct Ends {
    head: Vec<u8>,
    tail: std::collections::VecDeque<u8>,
    len: u64,
}

impl Ends {
    /// More than the footer record (1 + 8 + 20 bytes) and the end magic.
    const TAIL: usize = 64;

    fn push(&mut self, bytes: &[u8]) {
        let head = (mcap::MAGIC.len() - self.head.len().min(mcap::MAGIC.len())).min(bytes.len());
        self.head.extend_from_slice(&bytes[..head]);
        let keep = bytes.len().min(Self::TAIL);
        self.tail.extend(&bytes[bytes.len() - keep..]);
        let over = self.tail.len().saturating_sub(Self::TAIL);
        self.tail.drain(..over);
        self.len += bytes.len() as u64;
    }

    /// As `buf.ends_with(MAGIC) && footer(buf).is_ok()` on the whole file: the magic at both
    /// ends and a footer record before the last.
    fn closed(&self) -> bool {
        // The head, as much of it as the tail does not hold already, then the tail: the whole
        // file when it is short, else its first bytes and its last.
        let before_tail = self.len.saturating_sub(Self::TAIL as u64);
        let head = &self.head[..self.head.len().min(before_tail as usize)];
        let file: Vec<u8> = head.iter().chain(&self.tail).copied().collect();
        file.ends_with(mcap::MAGIC) && mcap::read::footer(&file).is_ok()
    }
}

fn read_into<R: Read>(
    src: &mut R,
    visit: &mut impl FnMut(Item<'_>) -> ControlFlow<()>,
    ends: &mut Ends,
) -> Stop {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

    let options = LinearReaderOptions::default()
        .with_skip_end_magic(true)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_record_length_limit(RECORD_LENGTH_LIMIT);
    let mut reader = LinearReader::new_with_options(options);
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut channels: Vec<ChannelInfo> = Vec::new();
    let mut by_id: HashMap<u16, usize> = HashMap::new();
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let into = reader.insert(need.clamp(1, READ_BLOCK));
                let n = loop {
                    match src.read(into) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Stop::Source(e),
                    }
                };
                ends.push(&into[..n]);
                reader.notify_read(n);
                continue;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => {
                use mcap::records::op;
                if ![op::SCHEMA, op::CHANNEL, op::MESSAGE].contains(&opcode) {
                    continue; // nothing a reader uses, and nothing to trust a length in
                }
                if !lengths_fit(opcode, data) {
                    return Stop::Damaged(format!(
                        "a length inside record 0x{opcode:02x} runs past the record's end"
                    ));
                }
                mcap::read::parse_record(opcode, data)
            }
            Err(e) => Err(e),
        };
        let flow = match record {
            Ok(Record::Schema { header, data }) => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
                ControlFlow::Continue(())
            }
            Ok(Record::Channel(c)) => match by_id.entry(c.id) {
                std::collections::hash_map::Entry::Vacant(slot) => {
                    slot.insert(channels.len());
                    channels.push(ChannelInfo {
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                        schema: schemas.get(&c.schema_id).cloned(),
                    });
                    visit(Item::Channel(&channels[channels.len() - 1]))
                }
                std::collections::hash_map::Entry::Occupied(_) => ControlFlow::Continue(()),
            },
            Ok(Record::Message { header, data }) => {
                let Some(&i) = by_id.get(&header.channel_id) else {
                    return Stop::Damaged(format!(
                        "message on undeclared channel {}",
                        header.channel_id
                    ));
                };
                let channel = &channels[i];
                visit(Item::Message(
                    channel,
                    RecordedMessage {
                        topic: channel.topic.clone(),
                        log_time: header.log_time,
                        data: data.into_owned(),
                    },
                ))
            }
            Ok(_) => ControlFlow::Continue(()),
            Err(e) => return Stop::Damaged(e.to_string()),
        };
        if flow.is_break() {
            return Stop::Visitor;
        }
    }
    Stop::Done
}

/// Read every message that can be read, in file order, into memory ([`read`] collected; for
/// recordings a test or the harness already holds).
pub fn scan(buf: &[u8]) -> Scan {
    let mut out = Scan::default();
    let end = read(buf, |item| {
        match item {
            Item::Channel(c) => out.channels.push(c.clone()),
            Item::Message(_, m) => out.messages.push(m),
        }
        ControlFlow::Continue(())
    });
    out.error = end.error;
    out.closed = end.closed;
    out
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
    verify_from(buf)
}

/// [`verify`] reading from `src` as it goes ([`read`]): a file of any size in the memory of a
/// chunk.
pub fn verify_from<R: Read>(src: R) -> Verification {
    let mut verifier = Verifier::new();
    let end = read(src, |item| match item {
        Item::Message(_, m) => verifier.message(&m),
        Item::Channel(_) => ControlFlow::Continue(()),
    });
    verifier.finish(&end)
}

/// The hash chain and signatures checked one message at a time, for a reader that also does
/// something else with each message in the same pass (`record replay` replays exactly the
/// messages it verified, from one reading of the file).
pub struct Verifier {
    v: Verification,
    /// The file id, the key and the chain so far, once the header has been read.
    chain: Option<([u8; 16], UnparsedPublicKey<Vec<u8>>, Chain)>,
    closed_by_final: bool,
    /// Why the recording is altered, once it is known.
    altered: Option<String>,
}

impl Default for Verifier {
    fn default() -> Self {
        Self::new()
    }
}

impl Verifier {
    /// Before the first message.
    pub fn new() -> Self {
        Self {
            v: Verification {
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
            },
            chain: None,
            closed_by_final: false,
            altered: None,
        }
    }

    /// Take the next message in file order; breaks once the recording is known to be altered
    /// (nothing after that point can be believed, so there is no reason to read on).
    pub fn message(&mut self, m: &RecordedMessage) -> ControlFlow<()> {
        if self.altered.is_some() {
            return ControlFlow::Break(());
        }
        match self.take(m) {
            Ok(()) => ControlFlow::Continue(()),
            Err(why) => {
                self.altered = Some(why);
                ControlFlow::Break(())
            }
        }
    }

    fn take(&mut self, m: &RecordedMessage) -> Result<(), String> {
        let Some((file_id, key, chain)) = &mut self.chain else {
            return self.header(m);
        };
        let v = &mut self.v;
        if self.closed_by_final {
            return Err(format!(
                "message {} follows the final checkpoint",
                v.messages + v.checkpoints
            ));
        }
        if m.topic != topics::CHAIN {
            chain.push(&m.topic, m.log_time, &m.data);
            v.messages += 1;
            return Ok(());
        }
        let cp: Checkpoint = serde_json::from_slice(&m.data)
            .map_err(|e| format!("checkpoint {} is malformed: {e}", v.checkpoints + 1))?;
        let signed = Chain::signed_bytes(file_id, cp.count, &chain.head(), cp.final_);
        let sig_ok = unhex(&cp.signature).is_some_and(|s| key.verify(&signed, &s).is_ok());
        if cp.count != chain.count() || cp.head != hex(&chain.head()) || !sig_ok {
            return Err(format!(
                "checkpoint {} (covering {} messages) does not match the {} messages before it: \
                 a message was altered, inserted or removed",
                v.checkpoints + 1,
                cp.count,
                chain.count()
            ));
        }
        v.checkpoints += 1;
        v.verified_messages = chain.count();
        v.verified_until_ns = m.log_time;
        self.closed_by_final = cp.final_;
        Ok(())
    }

    /// The first message: the recording's header, which the chain starts with.
    fn header(&mut self, first: &RecordedMessage) -> Result<(), String> {
        let v = &mut self.v;
        let header: Header = (first.topic == topics::SESSION)
            .then(|| serde_json::from_slice(&first.data).ok())
            .flatten()
            .ok_or("the first message is not a recording header")?;
        v.gateway = header.gateway.clone();
        v.started_unix_ns = header.epoch_unix_ns;
        let (Some(file_id), Some(public_key), Some(certificate)) = (
            unhex(&header.file_id).and_then(|b| <[u8; 16]>::try_from(b).ok()),
            unhex(&header.public_key),
            unhex(&header.certificate),
        ) else {
            return Err("the header's file id, key or certificate is malformed".into());
        };
        if header.format != FORMAT {
            return Err(format!("unknown format {:?}", header.format));
        }
        v.public_key = public_key.clone();
        v.certificate = certificate;
        let key = UnparsedPublicKey::new(&ECDSA_P256_SHA256_ASN1, public_key);
        let mut chain = Chain::new(&file_id);
        chain.push(&first.topic, first.log_time, &first.data);
        v.messages += 1;
        self.chain = Some((file_id, key, chain));
        Ok(())
    }

    /// The conclusion, once [`read`] has ended as `end` says.
    pub fn finish(self, end: &End) -> Verification {
        let mut v = self.v;
        if let Some(why) = self.altered {
            v.integrity = Integrity::Altered;
            v.detail = why;
            return v;
        }
        if self.chain.is_none() {
            v.detail = format!(
                "no readable message{}",
                end.error
                    .as_ref()
                    .map(|e| format!(" ({e})"))
                    .unwrap_or_default()
            );
            return v;
        }
        let tail = v.messages - v.verified_messages;
        match (&end.error, end.closed, self.closed_by_final) {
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
    recover_from(buf, sink)
}

/// [`recover`] reading from `src` as it goes ([`read`]), each message written as it is read.
/// What the original's reading ended with is written last, as the `tsg-recovered` metadata.
pub fn recover_from<R: Read, W: Write + Seek>(
    src: R,
    sink: W,
) -> Result<(W, Recovery), RecordError> {
    let mut w = write_options().create(sink)?;
    let mut ids: HashMap<String, u16> = HashMap::new();
    let mut messages: u64 = 0;
    let mut failed: Option<RecordError> = None;
    let mut copy = |item: Item<'_>| -> Result<(), RecordError> {
        match item {
            Item::Channel(c) => {
                let schema_id = match &c.schema {
                    Some((name, enc, data)) => w.add_schema(name, enc, data)?,
                    None => 0,
                };
                let id =
                    w.add_channel(schema_id, &c.topic, &c.message_encoding, &BTreeMap::new())?;
                ids.insert(c.topic.clone(), id);
            }
            Item::Message(_, m) => {
                let Some(&channel_id) = ids.get(m.topic.as_str()) else {
                    return Err(RecordError::UnknownTopic(m.topic));
                };
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id,
                        sequence: messages as u32,
                        log_time: m.log_time,
                        publish_time: m.log_time,
                    },
                    &m.data,
                )?;
                messages += 1;
            }
        }
        Ok(())
    };
    let end = read(src, |item| match copy(item) {
        Ok(()) => ControlFlow::Continue(()),
        Err(e) => {
            failed = Some(e);
            ControlFlow::Break(())
        }
    });
    if let Some(e) = failed {
        return Err(e);
    }
    let mut meta = BTreeMap::new();
    meta.insert(
        "original_error".to_string(),
        end.error.clone().unwrap_or_default(),
    );
    meta.insert("messages".to_string(), messages.to_string());
    w.write_metadata(&mcap::records::Metadata {
        name: "tsg-recovered".into(),
        metadata: meta,
    })?;
    w.finish()?;
    Ok((
        w.into_inner(),
        Recovery {
            messages,
            original_error: end.error,
            original_closed: end.closed,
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
    info_from(buf)
}

/// [`info`] reading from `src` as it goes ([`read`]).
pub fn info_from<R: Read>(src: R) -> Info {
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut header = None;
    let mut span: Option<(u64, u64)> = None;
    let end = read(src, |item| {
        match item {
            Item::Channel(c) => {
                topics.entry(c.topic.clone()).or_default().schema =
                    c.schema.as_ref().map(|s| s.0.clone()).unwrap_or_default();
            }
            Item::Message(_, m) => {
                if span.is_none() && m.topic == topics::SESSION {
                    header = serde_json::from_slice(&m.data).ok();
                }
                let (first, last) = span.get_or_insert((m.log_time, m.log_time));
                *first = (*first).min(m.log_time);
                *last = (*last).max(m.log_time);
                let t = topics.entry(m.topic).or_default();
                if t.messages == 0 {
                    t.first_ns = m.log_time;
                }
                t.messages += 1;
                t.bytes += m.data.len() as u64;
                t.last_ns = t.last_ns.max(m.log_time);
            }
        }
        ControlFlow::Continue(())
    });
    let (first, last) = span.unwrap_or((0, 0));
    Info {
        header,
        closed: end.closed,
        error: end.error,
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
