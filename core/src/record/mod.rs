//! The black box: what a gateway records, how, and how a recording is checked.
//!
//! A recording is one MCAP file (<https://mcap.dev/spec>) per gateway run, with JSON messages and
//! JSON Schemas so that Foxglove and the `mcap` libraries read it. This module is still sans-IO:
//! [`RecordWriter`] writes into a `Write + Seek` sink the caller hands in (a file the shell opened,
//! or a `Vec` in tests), the readers take byte slices, and signing is a callback — the shells own
//! files, threads, clocks and keys (see `gateway_remote::recorder`).
//!
//! ## Integrity (docs/recording.md)
//!
//! Every message except the checkpoints themselves is folded into a SHA-256 hash chain
//! `h_i = SHA256(h_{i-1} ‖ len(topic) ‖ topic ‖ log_time ‖ len(data) ‖ data)`, seeded with
//! `SHA256("TSG-RECORD-1" ‖ file_id)`. At every chunk boundary (at most one second apart) and at
//! close, the writer records a checkpoint `{count, head, final}` on [`topics::CHAIN`], signed with
//! the gateway's certificate key (ECDSA P-256) over
//! `"TSG-RECORD-1" ‖ file_id ‖ count ‖ head ‖ final`. [`verify`] recomputes the chain and checks
//! every signature: an altered, inserted or removed message breaks the next checkpoint; a file cut
//! short (a crash) verifies up to its last checkpoint and is reported as truncated.

pub mod journal;
pub mod schema;

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use ring::digest;
use ring::signature::{UnparsedPublicKey, ECDSA_P256_SHA256_ASN1};
use serde::{Deserialize, Serialize};

/// Channel names (MCAP topics).
pub mod topics {
    /// The recording's header: format, gateway, signer, configuration (first message).
    pub const SESSION: &str = "/record/session";
    /// Signed hash-chain checkpoints.
    pub const CHAIN: &str = "/record/chain";
    /// Records the recorder could not write (disk slow or full), counted by kind.
    pub const GAP: &str = "/record/gap";
    /// Site: every command received, with the supervisor's decision.
    pub const SITE_COMMAND: &str = "/site/command";
    /// Site: every control tick: measured input, setpoint and status (full rate).
    pub const SITE_TICK: &str = "/site/tick";
    /// Site: supervisor events (state and authority changes, limits, staff actions, e-stop).
    pub const SITE_EVENT: &str = "/site/event";
    /// Site: session registration, closing and authority requests.
    pub const SITE_SESSION: &str = "/site/session";
    /// Site: staff actions from the panel and their outcome.
    pub const SITE_STAFF: &str = "/site/staff";
    /// Site: latency samples (probe replies and the RTT/offset computed from them).
    pub const SITE_LATENCY: &str = "/site/latency";
    /// Site: fluoroscopy frames captured.
    pub const SITE_FRAME: &str = "/site/frame";
    /// Site: plane A's fluoroscopy images as sent (`foxglove.CompressedImage`).
    pub const SITE_FLUORO_A: &str = "/site/fluoro/A";
    /// Site: plane B's fluoroscopy images as sent.
    pub const SITE_FLUORO_B: &str = "/site/fluoro/B";
    /// Site: the DSA roadmaps sent (`frame_id` names the plane).
    pub const SITE_ROADMAP: &str = "/site/fluoro/roadmap";
    /// Site: refused envelopes, handshakes and TLS connections.
    pub const SITE_SECURITY: &str = "/site/security";
    /// Both: arm and magnet poses as `foxglove.FrameTransforms`.
    pub const TF: &str = "/tf";
    /// Remote: every command sent.
    pub const REMOTE_COMMAND: &str = "/remote/command";
    /// Remote: site states received.
    pub const REMOTE_SITE_STATE: &str = "/remote/site_state";
    /// Remote: latency (probe replies sent, control-path round trips).
    pub const REMOTE_LATENCY: &str = "/remote/latency";
    /// Remote: events (session, handshake, link) as `foxglove.Log`.
    pub const REMOTE_EVENT: &str = "/remote/event";
    /// Remote: frames received and shown.
    pub const REMOTE_FRAME: &str = "/remote/frame";
}

/// The recording format identifier, also the hash chain's domain label.
pub const FORMAT: &str = "tsg-record/1";
const DOMAIN: &[u8] = b"TSG-RECORD-1";

/// Why writing a recording failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// The MCAP writer or the sink failed (disk full, file too large, I/O error).
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A message for a channel the recording did not declare.
    #[error("unknown channel {0}")]
    UnknownTopic(String),
    /// A message could not be serialized.
    #[error("serializing: {0}")]
    Json(#[from] serde_json::Error),
}

/// Lowercase hex.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes
        .iter()
        .fold(String::with_capacity(bytes.len() * 2), |mut s, b| {
            let _ = write!(s, "{b:02x}");
            s
        })
}

/// Parse lowercase or uppercase hex.
pub fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) || !s.is_ascii() {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).ok())
        .collect()
}

/// The SHA-256 hash chain over recorded messages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chain {
    head: [u8; 32],
    count: u64,
}

impl Chain {
    /// The chain's seed for a file.
    pub fn new(file_id: &[u8; 16]) -> Self {
        let mut ctx = digest::Context::new(&digest::SHA256);
        ctx.update(DOMAIN);
        ctx.update(file_id);
        Self {
            head: to32(ctx.finish()),
            count: 0,
        }
    }

    /// Fold one message in.
    pub fn push(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        let mut ctx = digest::Context::new(&digest::SHA256);
        ctx.update(&self.head);
        ctx.update(&(topic.len() as u64).to_be_bytes());
        ctx.update(topic.as_bytes());
        ctx.update(&log_time.to_be_bytes());
        ctx.update(&(data.len() as u64).to_be_bytes());
        ctx.update(data);
        self.head = to32(ctx.finish());
        self.count += 1;
    }

    /// Messages folded in.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The current head.
    pub fn head(&self) -> [u8; 32] {
        self.head
    }

    /// The bytes a checkpoint's signature covers.
    pub fn signed_bytes(file_id: &[u8; 16], count: u64, head: &[u8; 32], final_: bool) -> Vec<u8> {
        let mut v = Vec::with_capacity(DOMAIN.len() + 16 + 8 + 32 + 1);
        v.extend_from_slice(DOMAIN);
        v.extend_from_slice(file_id);
        v.extend_from_slice(&count.to_be_bytes());
        v.extend_from_slice(head);
        v.push(u8::from(final_));
        v
    }
}

fn to32(d: digest::Digest) -> [u8; 32] {
    let mut out = [0u8; 32];
    out.copy_from_slice(d.as_ref());
    out
}

/// A signed checkpoint, the payload of [`topics::CHAIN`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    /// Messages in the chain so far.
    pub count: u64,
    /// Chain head, hex.
    pub head: String,
    /// The last checkpoint of a cleanly closed recording.
    #[serde(rename = "final")]
    pub final_: bool,
    /// ECDSA P-256 (ASN.1 DER) signature, hex.
    pub signature: String,
}

/// The recording's header, the first message ([`topics::SESSION`]); covered by the chain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// [`FORMAT`].
    pub format: String,
    /// Random per file; binds the chain and signatures to this file.
    pub file_id: String,
    /// `site` or `remote`.
    pub gateway: String,
    /// Wall-clock time at the gateway's epoch (site time 0), ns since the Unix epoch; message log
    /// times are this plus the gateway's monotonic time.
    pub epoch_unix_ns: u64,
    /// The signing key (uncompressed P-256 point), hex.
    pub public_key: String,
    /// The signer's X.509 certificate (DER), hex: `verify --ca` checks it against the CA.
    pub certificate: String,
    /// Gateway-specific: configuration and initial state needed for replay.
    pub extra: serde_json::Value,
}

/// A channel declaration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelSpec {
    /// Topic.
    pub topic: &'static str,
    /// Schema name (`foxglove.*` for Foxglove's own schemas).
    pub schema_name: &'static str,
    /// JSON Schema text.
    pub schema: &'static str,
}

/// Writes a recording into a sink.
pub struct RecordWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    ids: HashMap<&'static str, u16>,
    sequence: u32,
    chain: Chain,
    file_id: [u8; 16],
    checkpoints: u64,
}

impl<W: Write + Seek> RecordWriter<W> {
    /// Start a recording: declare `channels`, write the header. Chunks are zstd-compressed; the
    /// caller decides when a chunk ends by calling [`checkpoint`](Self::checkpoint).
    pub fn create(
        sink: W,
        file_id: [u8; 16],
        channels: &[ChannelSpec],
        header: &Header,
        log_time: u64,
    ) -> Result<Self, RecordError> {
        let mcap = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(concat!("tsg-gateway-core ", env!("CARGO_PKG_VERSION")))
            // The caller closes chunks at checkpoints; this only caps a chunk's size in between.
            .chunk_size(Some(8 << 20))
            .create(sink)?;
        let mut w = Self {
            mcap,
            ids: HashMap::new(),
            sequence: 0,
            chain: Chain::new(&file_id),
            file_id,
            checkpoints: 0,
        };
        let all = [schema::SESSION, schema::CHAIN, schema::GAP];
        for spec in all.iter().chain(channels) {
            if w.ids.contains_key(spec.topic) {
                continue;
            }
            let schema_id =
                w.mcap
                    .add_schema(spec.schema_name, "jsonschema", spec.schema.as_bytes())?;
            let id = w
                .mcap
                .add_channel(schema_id, spec.topic, "json", &BTreeMap::new())?;
            w.ids.insert(spec.topic, id);
        }
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), header.format.clone());
        meta.insert("file_id".to_string(), header.file_id.clone());
        meta.insert("gateway".to_string(), header.gateway.clone());
        meta.insert("public_key".to_string(), header.public_key.clone());
        w.mcap.write_metadata(&mcap::records::Metadata {
            name: "tsg-record".into(),
            metadata: meta,
        })?;
        let data = serde_json::to_vec(header)?;
        w.write(topics::SESSION, log_time, &data)?;
        Ok(w)
    }

    /// Record one message.
    pub fn write(&mut self, topic: &str, log_time: u64, data: &[u8]) -> Result<(), RecordError> {
        if topic == topics::CHAIN {
            return Err(RecordError::UnknownTopic(topic.into()));
        }
        self.raw(topic, log_time, data)?;
        self.chain.push(topic, log_time, data);
        Ok(())
    }

    fn raw(&mut self, topic: &str, log_time: u64, data: &[u8]) -> Result<(), RecordError> {
        let Some(&channel_id) = self.ids.get(topic) else {
            return Err(RecordError::UnknownTopic(topic.into()));
        };
        self.sequence = self.sequence.wrapping_add(1);
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time,
                publish_time: log_time,
            },
            data,
        )?;
        Ok(())
    }

    /// Record a signed checkpoint and end the chunk, so everything so far survives a crash.
    pub fn checkpoint(
        &mut self,
        log_time: u64,
        sign: &dyn Fn(&[u8]) -> Vec<u8>,
    ) -> Result<(), RecordError> {
        self.signed_checkpoint(log_time, sign, false)?;
        self.mcap.flush()?;
        Ok(())
    }

    fn signed_checkpoint(
        &mut self,
        log_time: u64,
        sign: &dyn Fn(&[u8]) -> Vec<u8>,
        final_: bool,
    ) -> Result<(), RecordError> {
        let head = self.chain.head();
        let count = self.chain.count();
        let signature = sign(&Chain::signed_bytes(&self.file_id, count, &head, final_));
        let cp = Checkpoint {
            count,
            head: hex(&head),
            final_,
            signature: hex(&signature),
        };
        let data = serde_json::to_vec(&cp)?;
        self.raw(topics::CHAIN, log_time, &data)?;
        self.checkpoints += 1;
        Ok(())
    }

    /// Messages recorded (excluding checkpoints).
    pub fn messages(&self) -> u64 {
        self.chain.count()
    }

    /// Checkpoints recorded.
    pub fn checkpoints(&self) -> u64 {
        self.checkpoints
    }

    /// Close the recording: a final signed checkpoint, then MCAP's summary and footer.
    pub fn finish(
        mut self,
        log_time: u64,
        sign: &dyn Fn(&[u8]) -> Vec<u8>,
    ) -> Result<W, RecordError> {
        self.signed_checkpoint(log_time, sign, true)?;
        self.mcap.finish()?;
        Ok(self.mcap.into_inner())
    }
}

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
pub fn scan(buf: &[u8]) -> Scan {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

    let mut out = Scan {
        closed: buf.ends_with(mcap::MAGIC) && mcap::read::footer(buf).is_ok(),
        ..Default::default()
    };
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
            Ok(LinearReadEvent::Record { data, opcode }) => mcap::read::parse_record(opcode, data),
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
    out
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
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .create(sink)?;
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

/// A Foxglove time `{sec, nsec}` from ns since the Unix epoch.
pub fn foxglove_time(ns: u64) -> serde_json::Value {
    serde_json::json!({ "sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000 })
}

/// A `foxglove.Log` message (level: 1 debug, 2 info, 3 warning, 4 error, 5 fatal) with an optional
/// structured payload under `event`.
pub fn foxglove_log(
    ns: u64,
    level: u8,
    name: &str,
    message: &str,
    event: Option<serde_json::Value>,
) -> serde_json::Value {
    let mut v = serde_json::json!({
        "timestamp": foxglove_time(ns),
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    });
    if let (Some(e), Some(obj)) = (event, v.as_object_mut()) {
        obj.insert("event".into(), e);
    }
    v
}
