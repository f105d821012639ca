//! The gate's vocabulary: the participants list's entries, session keys, the bytes an
//! envelope carries, the typed refusals, the certificate policy, the counters, and when the
//! participants list goes out.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use super::{heard, CertRole, Digest};
use crate::protocol::SessionId;

/// One participant in the list every console and the staff panel show (issue #15).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Participant {
    /// The session's short name (the first 8 hex digits of its id; chat shows the same).
    pub session: String,
    /// The role its certificate carries.
    pub role: CertRole,
    /// It holds authority.
    pub holds_authority: bool,
    /// It asked for authority and waits (for the holder's release or a staff grant).
    pub requests_authority: bool,
    /// How well the site hears it.
    pub health: heard::LinkHealth,
    /// The round-trip time the site measures, ms (the holder only: the clock probes go to it).
    pub rtt_ms: Option<f32>,
}

/// A session's 32-byte HMAC-SHA256 key, as the handshake derived it.
///
/// Recorded in the site's journal with the admission so that a replay can re-check every
/// envelope (the key is per session and dies with it; the recording stays at the site,
/// `docs/recording.md`). Its `Debug` form never shows the bytes, and its bytes are wiped when
/// it is dropped (`zeroize`).
#[derive(Clone, PartialEq, Eq)]
pub struct SessionKey(pub [u8; 32]);

impl Drop for SessionKey {
    fn drop(&mut self) {
        zeroize::Zeroize::zeroize(&mut self.0);
    }
}

impl zeroize::ZeroizeOnDrop for SessionKey {}

impl SessionKey {
    /// The key for ring's HMAC.
    pub fn hmac(&self) -> ring::hmac::Key {
        ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &self.0)
    }

    /// The all-zero key a replay uses for a key the recording does not hold (only the
    /// site → remote key can be absent: a replay checks envelopes, it never seals).
    pub fn unrecorded() -> SessionKey {
        SessionKey([0; 32])
    }
}

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SessionKey(..)")
    }
}

/// Serde for a newtype over 32 bytes: 64 hex digits in recordings.
macro_rules! hex32_serde {
    ($ty:ident, $what:literal) => {
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(&crate::record::hex(&self.0))
            }
        }

        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let v = $crate::gate::Bytes::deserialize(d)?;
                let bytes: [u8; 32] =
                    v.0.try_into()
                        .map_err(|_| serde::de::Error::custom(concat!($what, " has 32 bytes")))?;
                Ok($ty(bytes))
            }
        }
    };
}
pub(crate) use hex32_serde;

hex32_serde!(SessionKey, "a session key");

/// Raw bytes as they arrived, recorded as hex.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bytes(pub Vec<u8>);

impl Serialize for Bytes {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&crate::record::hex(&self.0))
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        if text.len() % 2 != 0 {
            return Err(serde::de::Error::custom("odd number of hex digits"));
        }
        let digit = |c: u8| -> Result<u8, D::Error> {
            (c as char)
                .to_digit(16)
                .map(|v| v as u8)
                .ok_or_else(|| serde::de::Error::custom("not a hex digit"))
        };
        text.as_bytes()
            .chunks(2)
            .map(|p| Ok(digit(p[0])? << 4 | digit(p[1])?))
            .collect::<Result<Vec<u8>, D::Error>>()
            .map(Bytes)
    }
}

/// Why the gate refused a handshake or an envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Refusal {
    /// The certificate's role may not open a remote session (site, staff).
    #[error("role {} may not open a remote session", .0.common_name())]
    RoleMayNotOpen(CertRole),
    /// The session table is full.
    #[error("too many sessions open")]
    TableFull,
    /// The session id is already in use.
    #[error("session id already in use")]
    DuplicateSession,
    /// The certificate is on the site's revoked list.
    #[error("revoked certificate")]
    Revoked,
    /// An operator certificate that is not on the site's list of credentialed operators.
    #[error("this operator certificate is not credentialed at this site")]
    NotCredentialed,
    /// The Hello's signed time is too far from the site's clock.
    #[error("stale hello (its time is more than 30 s from the site's)")]
    StaleHello,
    /// This Hello was already taken.
    #[error("replayed hello")]
    ReplayedHello,
    /// Signed no later than a Hello of its certificate the site forgot early to make room in a
    /// flood ([`Freshness`]): it may be that Hello replayed. A console's next Hello, signed
    /// later, is taken.
    #[error("hello signed before one its certificate sent in a flood; send a new one")]
    SupersededHello,
    /// Too many Hellos within the freshness window.
    #[error("too many handshakes; try again shortly")]
    HandshakeFlood,
    /// Too many Hellos of this one certificate within the freshness window
    /// ([`Freshness::PER_CERTIFICATE`]).
    #[error("too many handshakes from this certificate; try again shortly")]
    CertificateFlood,
    /// This certificate already has [`Gate::MAX_SESSIONS_PER_CERTIFICATE`] sessions open.
    #[error("too many sessions open with this certificate")]
    CertificateSessions,
    /// The bytes are not an authenticated envelope.
    #[error("malformed envelope")]
    Malformed,
    /// No open session has this id.
    #[error("unknown session")]
    UnknownSession,
    /// The tag does not verify under the session's key (altered or forged).
    #[error("bad authentication tag")]
    BadTag,
    /// The tag verifies but the body does not decode.
    #[error("authenticated but undecodable")]
    Undecodable,
    /// A proctor message on the command key (it travels on `keys::SiteKeys::proctor_up` only).
    #[error("a proctor message on the command key")]
    WrongKey,
}

impl Refusal {
    /// A stable name (counters, reports, recordings).
    pub fn name(self) -> &'static str {
        match self {
            Refusal::RoleMayNotOpen(_) => "role_may_not_open",
            Refusal::TableFull => "table_full",
            Refusal::DuplicateSession => "duplicate_session",
            Refusal::Revoked => "revoked",
            Refusal::NotCredentialed => "not_credentialed",
            Refusal::StaleHello => "stale_hello",
            Refusal::ReplayedHello => "replayed_hello",
            Refusal::SupersededHello => "superseded_hello",
            Refusal::HandshakeFlood => "handshake_flood",
            Refusal::CertificateFlood => "certificate_flood",
            Refusal::CertificateSessions => "certificate_sessions",
            Refusal::Malformed => "malformed",
            Refusal::UnknownSession => "unknown_session",
            Refusal::BadTag => "bad_tag",
            Refusal::Undecodable => "undecodable",
            Refusal::WrongKey => "wrong_key",
        }
    }
}

/// Which certificates the site lets open a session, by SHA-256 fingerprint (the site's
/// `network.revoked_certificates` and `network.credentialed_operators`); the video link asks
/// the same question, so a certificate the gate refuses gets no frames either.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CertPolicy {
    /// Refused whatever their role.
    pub revoked: BTreeSet<Digest>,
    /// The operator certificates credentialed at this site; `None`: any operator certificate
    /// of the CA (one hospital, its own CA). Observers and staff are not listed here.
    pub operators: Option<BTreeSet<Digest>>,
}

impl CertPolicy {
    /// Whether a verified certificate of `role` whose fingerprint is `certificate` may open a
    /// session (or watch), and if not why.
    pub fn check(&self, role: CertRole, certificate: &Digest) -> Result<(), Refusal> {
        if self.revoked.contains(certificate) {
            return Err(Refusal::Revoked);
        }
        if role == CertRole::Operator
            && self
                .operators
                .as_ref()
                .is_some_and(|listed| !listed.contains(certificate))
        {
            return Err(Refusal::NotCredentialed);
        }
        Ok(())
    }
}

/// What the gate counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct GateCounts {
    /// Envelopes whose tag failed.
    pub bad_tags: u64,
    /// Envelopes for sessions the gate does not know.
    pub unknown_sessions: u64,
    /// Envelopes that did not decode (before or after the tag check).
    pub malformed: u64,
    /// Handshakes refused by role, freshness or because the table was full.
    pub admissions_refused: u64,
    /// Of those, replayed Hellos.
    pub replayed_hellos: u64,
    /// Sessions closed because nothing authenticated came from them within
    /// [`Gate::NEVER_HEARD_CLOSE`] of their admission.
    pub never_heard_closed: u64,
    /// Sessions closed to make room in a full table for a certificate with fewer open
    /// ([`Gate::admit_protecting`]).
    pub evicted: u64,
    /// Hellos forgotten early to make room in a full freshness memory for a certificate with
    /// fewer remembered ([`Freshness::check`]).
    pub hellos_forgotten: u64,
    /// Sessions heard before and then silent for [`Gate::SILENT_CLOSE`], closed.
    pub silent_closed: u64,
    /// Presence losses not acted on because the session was still heard
    /// ([`Gate::keep_on_presence_loss`]).
    pub presence_kept: u64,
    /// Of the sessions whose presence went while they were heard, those closed once they fell
    /// silent ([`Gate::close_absent`]).
    pub absent_closed: u64,
    /// Proctor messages relayed.
    pub proctor_relayed: u64,
    /// Proctor messages refused (gate, limits, role, rate).
    pub proctor_refused: u64,
}

/// When the participants list goes out: every `every` ticks, and at once when who holds or
/// who asks for authority, or how many sessions are open, changed since it last went out (so
/// a console never shows an old holder "holding control" for up to a cadence after a
/// handover, issue #15).
#[derive(Debug, Clone)]
pub struct RosterCadence {
    every: u64,
    sent_for: Option<(crate::supervisor::Authority, Option<SessionId>, usize)>,
}

impl RosterCadence {
    /// A list every `every` ticks (at least 1) and on every change.
    pub fn new(every: u64) -> Self {
        Self {
            every: every.max(1),
            sent_for: None,
        }
    }

    /// Whether the list goes out at `tick`, given who holds authority, the pending request and
    /// the open sessions now; if it does, this is remembered as what it was sent for.
    pub fn due(
        &mut self,
        tick: u64,
        authority: crate::supervisor::Authority,
        pending: Option<SessionId>,
        sessions: usize,
    ) -> bool {
        let now = Some((authority, pending, sessions));
        let due = tick.is_multiple_of(self.every) || self.sent_for != now;
        if due {
            self.sent_for = now;
        }
        due
    }
}
