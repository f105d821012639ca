//! Writing a recording: the hash chain, signed checkpoints, the MCAP writer.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use ring::digest;
use serde::{Deserialize, Serialize};

use super::*;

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
    /// The schema, which also says how the channel's messages are encoded.
    pub schema: Schema,
}

/// A channel's schema and so its message encoding (<https://mcap.dev/spec/registry>).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schema {
    /// JSON messages described by this JSON Schema text.
    Json(&'static str),
    /// Protobuf messages of the named type in this `FileDescriptorSet` (the image channels:
    /// [`super::proto`]).
    Protobuf(&'static [u8]),
}

impl Schema {
    /// The MCAP schema encoding.
    pub fn encoding(&self) -> &'static str {
        match self {
            Schema::Json(_) => "jsonschema",
            Schema::Protobuf(_) => "protobuf",
        }
    }

    /// The MCAP message encoding of the channel.
    pub fn message_encoding(&self) -> &'static str {
        match self {
            Schema::Json(_) => "json",
            Schema::Protobuf(_) => "protobuf",
        }
    }

    /// The schema's bytes as MCAP stores them.
    pub fn data(&self) -> &'static [u8] {
        match self {
            Schema::Json(text) => text.as_bytes(),
            Schema::Protobuf(set) => set,
        }
    }
}

/// How a recording's chunks are written (also by [`recover`](super::recover)): zstd at
/// [`ZSTD_LEVEL`] on the writer's own thread.
pub fn write_options() -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(ZSTD_LEVEL)
        .compression_threads(0)
        .profile("")
}

/// zstd's level for the chunks. Most of a site's bytes are PNG and JPEG images, which no level
/// shrinks; the JSON around them (ticks, commands, poses) compresses about as well at level 1
/// as at zstd's default 3. `core/benches/recorder.rs` measures both on one simulated second
/// (results in `docs/recording.md`).
pub const ZSTD_LEVEL: u32 = 1;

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
    /// Start a recording: declare `channels`, write the header. Chunks are compressed as
    /// [`write_options`] says; the caller decides when a chunk ends by calling
    /// [`checkpoint`](Self::checkpoint).
    pub fn create(
        sink: W,
        file_id: [u8; 16],
        channels: &[ChannelSpec],
        header: &Header,
        log_time: u64,
    ) -> Result<Self, RecordError> {
        Self::create_with(write_options(), sink, file_id, channels, header, log_time)
    }

    /// [`create`](Self::create) with other MCAP options (the recorder benchmark compares them).
    pub fn create_with(
        options: mcap::WriteOptions,
        sink: W,
        file_id: [u8; 16],
        channels: &[ChannelSpec],
        header: &Header,
        log_time: u64,
    ) -> Result<Self, RecordError> {
        let mcap = options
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
                    .add_schema(spec.schema_name, spec.schema.encoding(), spec.schema.data())?;
            let id = w.mcap.add_channel(
                schema_id,
                spec.topic,
                spec.schema.message_encoding(),
                &BTreeMap::new(),
            )?;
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
