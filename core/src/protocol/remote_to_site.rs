//! Remote → site: what the expert's gateway sends.

use super::SessionId;
use crate::time::RemoteTime;

/// Operation mode the operator asks for (thesis 4.2.2–4.2.3). The site decides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum ModeRequest {
    /// Position control of the magnet: the twist moves the magnet (default).
    #[default]
    Position,
    /// Null-space reconfiguration: the arm's elbow moves, the magnet pose stays fixed; the first
    /// twist axis sets the speed along the null space.
    NullSpace,
    /// Go to the pre-planned magnet pose with this index, speed-limited, while the deadman is held.
    GoToPose(u8),
}

/// The newest fluoroscopy frame the expert's console has shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ShownFrame {
    /// Imaging plane (0 = A, 1 = B).
    pub plane: u8,
    /// Frame identifier assigned by the site when the frame was captured.
    pub id: u64,
}

/// One teleoperation command, sent at a fixed rate (default 200 Hz) whether or not the operator
/// moves, so that silence means loss.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TeleopCommand {
    /// The sending session.
    pub session: SessionId,
    /// Strictly increasing per session.
    pub seq: u64,
    /// Remote clock when sent.
    pub sent_at: RemoteTime,
    /// The enabling (deadman) control is held.
    pub deadman: bool,
    /// Normalized twist `[vx vy vz wx wy wz]`, each in [−1, 1], in the robot base frame
    /// (angular part about the magnet centre).
    #[serde(with = "crate::serde_util::float_array")]
    pub twist: [f64; 6],
    /// Normalized guidewire drive velocity in [−1, 1] (+ advances).
    #[serde(with = "crate::serde_util::float")]
    pub guidewire: f64,
    /// Normalized microcatheter drive velocity in [−1, 1] (+ advances).
    #[serde(with = "crate::serde_util::float")]
    pub catheter: f64,
    /// Requested mode.
    pub mode: ModeRequest,
    /// Newest frame shown on the console, if any.
    pub shown_frame: Option<ShownFrame>,
}

impl TeleopCommand {
    /// A command that holds still with the deadman in the given state.
    pub fn idle(session: SessionId, seq: u64, sent_at: RemoteTime, deadman: bool) -> Self {
        Self {
            session,
            seq,
            sent_at,
            deadman,
            twist: [0.0; 6],
            guidewire: 0.0,
            catheter: 0.0,
            mode: ModeRequest::Position,
            shown_frame: None,
        }
    }
}

/// Client side of the session handshake (see `certs::session`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Hello {
    /// The remote's wall clock when it sent this, Unix ms (signed; the site refuses a Hello
    /// outside its freshness window, `gate::freshness`).
    pub sent_unix_ms: i64,
    /// Fresh random nonce.
    pub client_nonce: [u8; 32],
    /// Ephemeral X25519 public key.
    pub ephemeral_public: [u8; 32],
    /// The site this Hello is for: the host the console dialled, one of the names in the
    /// site's certificate (signed; a site refuses a Hello for another, issue #13 defect 4).
    pub site: String,
    /// The sender's certificate (DER).
    pub certificate: Vec<u8>,
    /// ECDSA P-256 signature over the handshake transcript.
    pub signature: Vec<u8>,
}

/// The body of an authenticated remote → site message.
#[derive(Debug, Clone, PartialEq)]
pub enum RemoteBody {
    /// A teleoperation command (its `session` equals the envelope's).
    Command(TeleopCommand),
    /// Reply to a site probe.
    ProbeReply {
        /// Probe id.
        id: u64,
        /// Remote receive time.
        t2: RemoteTime,
        /// Remote send time.
        t3: RemoteTime,
    },
    /// Ask for authority.
    RequestAuthority,
    /// Ask for authority on purpose, also from the console holding it (a handover request,
    /// issue #15; `Supervisor::request_handover`).
    RequestHandover,
    /// Give authority up (`Supervisor::release_authority`).
    ReleaseAuthority,
    /// The remote is leaving.
    Goodbye,
    /// An observer console's heartbeat, numbered, a few times a second (on `keys::SiteKeys::proctor_up`
    /// only: an observer may not put on the command key, whose commands are every other
    /// console's heartbeat). The site counts it for the participants' link health; nothing
    /// else.
    Beat {
        /// Counts up by one per beat: gaps are loss.
        seq: u64,
    },
    /// Chat or telestration (on `keys::SiteKeys::proctor_up` only; never reaches the supervisor).
    Proctor(crate::proctor::ProctorMsg),
}

/// An authenticated envelope as decoded, before its tag is checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Authenticated {
    /// The session whose key must verify the tag.
    pub session: SessionId,
    /// The body.
    pub body: RemoteBody,
}

/// Remote → site messages.
#[derive(Debug, Clone, PartialEq)]
pub enum RemoteToSite {
    /// Handshake request.
    Hello(Hello),
    /// Anything after the handshake.
    Authenticated(Authenticated),
}
