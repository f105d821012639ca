//! The black box: what a gateway records, how, and how a recording is checked.
//!
//! A recording is one MCAP file (<https://mcap.dev/spec>) per gateway run, with JSON messages and
//! JSON Schemas, and the fluoroscopy images in Foxglove's protobuf `CompressedImage` ([`proto`]),
//! so that Foxglove and the `mcap` libraries read it. This module is still sans-IO:
//! [`RecordWriter`] writes into a `Write + Seek` sink the caller hands in (a file the shell opened,
//! or a `Vec` in tests), the readers take a `Read` source the same way ([`read`], one chunk held
//! at a time) or a byte slice, and signing is a callback — the shells own
//! files, threads, clocks and keys (see `gateway_link::recorder`).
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
pub mod proto;
mod read;
mod replay;
pub mod schema;
mod write;

pub use read::*;
pub use write::*;

/// Channel names (MCAP topics).
pub mod topics {
    /// The recording's header: format, gateway, signer, configuration (first message).
    pub const SESSION: &str = "/record/session";
    /// Signed hash-chain checkpoints.
    pub const CHAIN: &str = "/record/chain";
    /// Records the recorder could not write (disk slow or full), counted by kind.
    pub const GAP: &str = "/record/gap";
    /// Site: the staff panel's own lines (alarms raised, acknowledged, cleared; x-ray paused and
    /// resumed), as `foxglove.Log`. Not the supervisor's events, which are on [`SITE_EVENT`].
    pub const SITE_PANEL: &str = "/site/panel";
    /// Site: the arm's URDF (`kinematics::urdf`), once when the recording starts, as a
    /// `std_msgs/String` (`data`): the robot description Foxglove's 3D panel can take from a
    /// topic, its links placed from [`TF`].
    pub const ROBOT_DESCRIPTION: &str = "/robot_description";
    /// Site: proctor messages through the gate, relayed or refused (journal).
    pub const SITE_PROCTOR: &str = "/site/proctor";
    /// Site: the relayed chat, as `foxglove.Log` (author, role, text).
    pub const PROCTOR_CHAT: &str = "/proctor/chat";
    /// Site: telestration on plane A, as `foxglove.ImageAnnotations` in the image's pixels.
    pub const PROCTOR_ANNOTATIONS_A: &str = "/site/fluoro/A/annotations";
    /// Site: telestration on plane B.
    pub const PROCTOR_ANNOTATIONS_B: &str = "/site/fluoro/B/annotations";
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
    /// Site: refused envelopes, handshakes and TLS connections (`foxglove.Log`, budgeted).
    pub const SITE_SECURITY: &str = "/site/security";
    /// Site: every envelope the session gate refused, as raw bytes with the refusal (journal).
    pub const SITE_GATE: &str = "/site/gate";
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
