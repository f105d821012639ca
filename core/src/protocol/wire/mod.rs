//! The wire format: one encode and one decode entry point per direction, a protocol version,
//! unknown versions and message types refused, trailing bytes refused, lengths bounded.
//!
//! Every message starts with the 2-byte magic `TS`, the version byte [`VERSION`] and a type
//! byte. Integers and floats are little-endian. Byte strings carry a u16 length. Layouts are in
//! `docs/protocol.md`.
//!
//! After the session handshake, every remote → site message travels in an [`Authenticated`]
//! envelope: `header | session id | body | HMAC-SHA256 tag`, the tag over everything before it,
//! keyed with the session key both ends derived in the handshake (`certs::session`). The site
//! checks the tag ([`verify_tag`]) before it believes anything in the body, so a zenoh router
//! between the gateways cannot forge or alter commands, and the sequence numbers plus the
//! per-session key defeat replay across and within sessions.
//!
//! Every site → remote message after the handshake (state, probes) travels [`seal`]ed: the
//! message, then one HMAC-SHA256 tag per session it is for, each under that session's
//! site → remote key (the second key the handshake derives). A console believes a message only
//! after [`unseal`] found and checked its own tag, so neither a router nor any other holder of
//! a CA certificate can make a console show a forged state (e-stop cleared, authority granted)
//! or answer a forged probe (issue #13, defect 4).
//!
//! The decoders never panic, whatever the input (tested with random and mutated bytes).

pub use super::remote_to_site::{Authenticated, Hello, RemoteBody, RemoteToSite};
pub use super::site_to_remote::{
    Accept, ProbeMsg, Roster, SceneObstacle, SiteScene, SiteState, SiteToRemote,
};
use super::SessionId;
use crate::gate::heard::{Health, LinkHealth};
use crate::gate::CertRole;
use crate::time::RemoteTime;

mod bytes;

use bytes::{header, read_command, write_command, Reader, Writer};

/// The protocol version this build speaks (2: the Hello carries its signed time; 3: and the
/// name of the site it is for; issue #13).
pub const VERSION: u8 = 3;
/// Magic bytes at the start of every message.
pub const MAGIC: [u8; 2] = *b"TS";
/// Length of the HMAC-SHA256 tag.
pub const TAG_LEN: usize = 32;
/// Largest certificate accepted in a handshake message.
pub const MAX_CERT_LEN: usize = 8192;
/// Largest signature accepted in a handshake message.
pub const MAX_SIGNATURE_LEN: usize = 256;
/// Longest site name in a Hello (a DNS name has at most 253 characters).
pub const MAX_SITE_NAME_LEN: usize = 253;
/// Most sessions one sealed message carries tags for (the gate's session table holds 64).
pub const MAX_SEALED_FOR: usize = 64;
/// Largest message inside a seal: a bound on what one message can make a console hold (a state
/// is 300 bytes; the largest scene, with every list full, 4.1 kB since it names the video
/// stream: `site::scene` tests it).
pub const MAX_SEALED_LEN: usize = 8192;

/// Why bytes could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// The message ended early.
    #[error("message truncated")]
    Truncated,
    /// Not one of our messages.
    #[error("bad magic bytes")]
    BadMagic,
    /// A protocol version this build does not speak.
    #[error("unknown protocol version {0} (this build speaks {VERSION})")]
    UnknownVersion(u8),
    /// An unknown message type.
    #[error("unknown message type {0}")]
    UnknownType(u8),
    /// An enumeration field holds an unknown value.
    #[error("invalid value in field {0}")]
    InvalidField(&'static str),
    /// A length field exceeds its bound.
    #[error("field {0} too long")]
    TooLong(&'static str),
    /// Bytes after the end of the message.
    #[error("{0} trailing bytes")]
    TrailingBytes(usize),
    /// The authentication tag does not match.
    #[error("authentication tag mismatch")]
    BadTag,
    /// An authenticated message was to be encoded without a session key.
    #[error("no session key to authenticate the message")]
    MissingKey,
    /// A site → remote message that should have been sealed was not.
    #[error("not sealed: the site seals every state and probe")]
    NotSealed,
    /// A sealed message carries no tag for this session (the site does not count it open).
    #[error("sealed for other sessions, not this one")]
    NotForSession,
    /// A sealed message whose tag holds but whose inner message does not decrypt with the
    /// run key this session's Accept carried ([`crate::secret`]).
    #[error("sealed message does not decrypt: {0}")]
    Secret(crate::secret::SecretError),
}

// Message type bytes.
const T_HELLO: u8 = 1;
const T_AUTH: u8 = 2;
const T_ACCEPT: u8 = 16;
const T_REJECT: u8 = 17;
const T_PROBE: u8 = 18;
const T_STATE: u8 = 19;
const T_SEALED: u8 = 20;
const T_SCENE: u8 = 21;
const T_PROCTOR: u8 = 22;
const T_ROSTER: u8 = 23;
// Authenticated body kinds.
const B_COMMAND: u8 = 1;
const B_PROBE_REPLY: u8 = 2;
const B_REQUEST_AUTHORITY: u8 = 3;
const B_GOODBYE: u8 = 4;
const B_PROCTOR: u8 = 5;
const B_REQUEST_HANDOVER: u8 = 6;
const B_RELEASE_AUTHORITY: u8 = 7;
const B_BEAT: u8 = 8;

/// Encode a remote → site message. For [`RemoteToSite::Authenticated`] the tag is computed
/// with `key`, the session key, which is then required (a `Hello` ignores it).
pub fn encode_remote_to_site(
    msg: &RemoteToSite,
    key: Option<&ring::hmac::Key>,
) -> Result<Vec<u8>, WireError> {
    Ok(match msg {
        RemoteToSite::Hello(h) => {
            let mut w = Writer::new(T_HELLO);
            w.i64(h.sent_unix_ms);
            w.bytes(&h.client_nonce);
            w.bytes(&h.ephemeral_public);
            w.blob(h.site.as_bytes());
            w.blob(&h.certificate);
            w.blob(&h.signature);
            w.0
        }
        RemoteToSite::Authenticated(a) => {
            let key = key.ok_or(WireError::MissingKey)?;
            let mut w = Writer::new(T_AUTH);
            w.u64(a.session.0);
            match &a.body {
                RemoteBody::Command(c) => {
                    w.u8(B_COMMAND);
                    write_command(&mut w, c);
                }
                RemoteBody::ProbeReply { id, t2, t3 } => {
                    w.u8(B_PROBE_REPLY);
                    w.u64(*id);
                    w.i64(t2.0);
                    w.i64(t3.0);
                }
                RemoteBody::RequestAuthority => w.u8(B_REQUEST_AUTHORITY),
                RemoteBody::RequestHandover => w.u8(B_REQUEST_HANDOVER),
                RemoteBody::ReleaseAuthority => w.u8(B_RELEASE_AUTHORITY),
                RemoteBody::Beat { seq } => {
                    w.u8(B_BEAT);
                    w.u64(*seq);
                }
                RemoteBody::Goodbye => w.u8(B_GOODBYE),
                RemoteBody::Proctor(m) => {
                    w.u8(B_PROCTOR);
                    let json = serde_json::to_vec(m).unwrap_or_default();
                    if json.len() > crate::proctor::MAX_PROCTOR_MESSAGE {
                        return Err(WireError::TooLong("proctor message"));
                    }
                    w.blob(&json);
                }
            }
            let tag = ring::hmac::sign(key, &w.0);
            w.bytes(tag.as_ref());
            w.0
        }
    })
}

/// Decode a remote → site message (the tag of an authenticated one is *not* checked here; call
/// [`verify_tag`] with the session's key first).
pub fn decode_remote_to_site(bytes: &[u8]) -> Result<RemoteToSite, WireError> {
    let (kind, mut r) = header(bytes)?;
    let msg = match kind {
        T_HELLO => RemoteToSite::Hello(Hello {
            sent_unix_ms: r.i64()?,
            client_nonce: r.array()?,
            ephemeral_public: r.array()?,
            site: String::from_utf8(r.blob("site", MAX_SITE_NAME_LEN)?)
                .map_err(|_| WireError::InvalidField("site"))?,
            certificate: r.blob("certificate", MAX_CERT_LEN)?,
            signature: r.blob("signature", MAX_SIGNATURE_LEN)?,
        }),
        T_AUTH => {
            if bytes.len() < 4 + 8 + 1 + TAG_LEN {
                return Err(WireError::Truncated);
            }
            // Parse the body within the signed part only; the tag is the last TAG_LEN bytes.
            let signed = &bytes[..bytes.len() - TAG_LEN];
            let mut r = Reader { b: signed, at: 4 };
            let session = SessionId(r.u64()?);
            let body = match r.u8()? {
                B_COMMAND => RemoteBody::Command(read_command(&mut r, session)?),
                B_PROBE_REPLY => RemoteBody::ProbeReply {
                    id: r.u64()?,
                    t2: RemoteTime(r.i64()?),
                    t3: RemoteTime(r.i64()?),
                },
                B_REQUEST_AUTHORITY => RemoteBody::RequestAuthority,
                B_REQUEST_HANDOVER => RemoteBody::RequestHandover,
                B_RELEASE_AUTHORITY => RemoteBody::ReleaseAuthority,
                B_BEAT => RemoteBody::Beat { seq: r.u64()? },
                B_GOODBYE => RemoteBody::Goodbye,
                B_PROCTOR => {
                    let json = r.blob("proctor message", crate::proctor::MAX_PROCTOR_MESSAGE)?;
                    RemoteBody::Proctor(
                        serde_json::from_slice(&json)
                            .map_err(|_| WireError::InvalidField("proctor message"))?,
                    )
                }
                other => return Err(WireError::UnknownType(other)),
            };
            r.finish()?;
            return Ok(RemoteToSite::Authenticated(Authenticated { session, body }));
        }
        other => return Err(WireError::UnknownType(other)),
    };
    r.finish()?;
    Ok(msg)
}

/// The session id of an authenticated envelope, read without decoding the rest (to find the
/// key that must verify it).
pub fn envelope_session(bytes: &[u8]) -> Result<SessionId, WireError> {
    let (kind, mut r) = header(bytes)?;
    if kind != T_AUTH {
        return Err(WireError::UnknownType(kind));
    }
    Ok(SessionId(r.u64()?))
}

/// Check an authenticated envelope's HMAC-SHA256 tag (constant-time comparison by ring).
pub fn verify_tag(key: &ring::hmac::Key, bytes: &[u8]) -> Result<(), WireError> {
    if bytes.len() < 4 + TAG_LEN {
        return Err(WireError::Truncated);
    }
    let (signed, tag) = bytes.split_at(bytes.len() - TAG_LEN);
    ring::hmac::verify(key, signed, tag).map_err(|_| WireError::BadTag)
}

/// Encode a site → remote message.
pub fn encode_site_to_remote(msg: &SiteToRemote) -> Vec<u8> {
    match msg {
        SiteToRemote::Accept(a) => {
            let mut w = Writer::new(T_ACCEPT);
            w.u64(a.session.0);
            w.u64(a.stream);
            w.u64(a.site_time_ns);
            w.bytes(&a.client_nonce);
            w.bytes(&a.server_nonce);
            w.bytes(&a.ephemeral_public);
            w.blob(&a.certificate);
            w.blob(&a.signature);
            w.bytes(&a.run_key);
            w.0
        }
        SiteToRemote::Reject(reason) => {
            let mut w = Writer::new(T_REJECT);
            let b = reason.as_bytes();
            w.blob(&b[..b.len().min(1024)]);
            w.0
        }
        SiteToRemote::Probe(p) => {
            let mut w = Writer::new(T_PROBE);
            w.u64(p.session.0);
            w.u64(p.id);
            w.u64(p.t1_ns);
            w.0
        }
        SiteToRemote::State(s) => {
            let mut w = Writer::new(T_STATE);
            w.u64(s.seq);
            w.u64(s.site_time_ns);
            w.u8(s.state);
            w.opt_u64(s.authority.map(|a| a.0));
            w.u32(s.reasons);
            w.u32(s.limits);
            w.f64(s.speed_scale);
            w.f64(s.latency_scale);
            w.f64(s.view_scale);
            w.opt_u64(s.rtt_ns);
            w.opt_u64(s.view_age_ns);
            for v in s.q.iter().chain(&s.magnet_position).chain(&s.magnet_axis) {
                w.f64(*v);
            }
            for v in s.guidewire.iter().chain(&s.catheter) {
                w.f64(*v);
            }
            w.f64(s.target_field_t);
            w.f64(s.clearance_m);
            w.f64(s.condition_number);
            w.u64(s.last_accepted_seq);
            w.u64(s.accepted);
            for v in s.rejected {
                w.u64(v);
            }
            w.0
        }
        SiteToRemote::Scene(s) => {
            // JSON inside: the scene is for drawing, a few times a second, and its lists vary.
            let mut w = Writer::new(T_SCENE);
            w.blob(&serde_json::to_vec(s).unwrap_or_default());
            w.0
        }
        SiteToRemote::Proctor(p) => {
            let mut w = Writer::new(T_PROCTOR);
            w.blob(&serde_json::to_vec(p).unwrap_or_default());
            w.0
        }
        SiteToRemote::Roster(r) => {
            // Binary, about 40 bytes a participant: the list for the most sessions fits a seal.
            let mut w = Writer::new(T_ROSTER);
            w.u64(r.site_time_ns);
            w.u8(r.participants.len().min(255) as u8);
            for p in r.participants.iter().take(255) {
                w.blob(p.session.as_bytes());
                w.u8(CertRole::ALL.iter().position(|c| *c == p.role).unwrap_or(0) as u8);
                w.u8(u8::from(p.holds_authority) | u8::from(p.requests_authority) << 1);
                let h = &p.health;
                w.opt_u64(h.heard_ms_ago.map(u64::from));
                w.u32(h.per_s);
                w.opt_u64(h.loss_pct.map(|l| u64::from(l.to_bits())));
                w.u8(Health::ALL.iter().position(|c| *c == h.word).unwrap_or(3) as u8);
                w.opt_u64(p.rtt_ms.map(|v| u64::from(v.to_bits())));
                w.opt_u64(h.echo.map(|e| e.seq));
                w.u32(h.echo.map_or(0, |e| e.held_us));
            }
            w.0
        }
    }
}

/// The tag of a sealed message for one session: HMAC-SHA256 under that session's
/// site → remote key, over the inner message and the session id.
fn seal_tag(key: &ring::hmac::Key, inner: &[u8], session: SessionId) -> ring::hmac::Tag {
    let mut ctx = ring::hmac::Context::with_key(key);
    ctx.update(inner);
    ctx.update(&session.0.to_le_bytes());
    ctx.sign()
}

/// Seal a site → remote message for the sessions in `keys` (their site → remote keys): the
/// encoded message encrypted under the run key (`cipher`, [`crate::secret::Sealer`]), then a
/// tag per session over that. At most [`MAX_SEALED_FOR`] sessions are taken.
pub fn seal<'k>(
    msg: &SiteToRemote,
    keys: impl IntoIterator<Item = (SessionId, &'k ring::hmac::Key)>,
    cipher: &mut crate::secret::Sealer,
) -> Vec<u8> {
    let inner = cipher.encrypt(&encode_site_to_remote(msg));
    let tags: Vec<(SessionId, ring::hmac::Tag)> = keys
        .into_iter()
        .take(MAX_SEALED_FOR)
        .map(|(session, key)| (session, seal_tag(key, &inner, session)))
        .collect();
    let mut w = Writer::new(T_SEALED);
    w.blob(&inner);
    w.u8(tags.len() as u8);
    for (session, tag) in &tags {
        w.u64(session.0);
        w.bytes(tag.as_ref());
    }
    w.0
}

/// Open a sealed message as `session`, whose site → remote key is `key`, from the site named
/// `site` whose run key its Accept carried (`run`): the message only if its tag for this
/// session verifies (constant-time, by ring) and it then decrypts. Anything unsealed is
/// refused ([`WireError::NotSealed`]); a seal without this session's tag is
/// [`WireError::NotForSession`]; one that does not decrypt, [`WireError::Secret`].
pub fn unseal(
    bytes: &[u8],
    session: SessionId,
    key: &ring::hmac::Key,
    run: &crate::secret::RunKey,
    site: &str,
) -> Result<SiteToRemote, WireError> {
    let (kind, mut r) = header(bytes)?;
    if kind != T_SEALED {
        return match kind {
            T_ACCEPT | T_REJECT | T_PROBE | T_STATE | T_SCENE | T_PROCTOR | T_ROSTER => {
                Err(WireError::NotSealed)
            }
            other => Err(WireError::UnknownType(other)),
        };
    }
    let inner = r.blob("sealed message", MAX_SEALED_LEN + crate::secret::OVERHEAD)?;
    let n = r.u8()? as usize;
    if n > MAX_SEALED_FOR {
        return Err(WireError::TooLong("seal tags"));
    }
    let mut mine = None;
    for _ in 0..n {
        let s = SessionId(r.u64()?);
        let tag = r.take(TAG_LEN)?;
        if s == session && mine.is_none() {
            mine = Some(tag);
        }
    }
    r.finish()?;
    let tag = mine.ok_or(WireError::NotForSession)?;
    let mut signed = inner.clone();
    signed.extend_from_slice(&session.0.to_le_bytes());
    ring::hmac::verify(key, &signed, tag).map_err(|_| WireError::BadTag)?;
    let inner = crate::secret::decrypt(run, crate::secret::Purpose::Sealed, site, &inner)
        .map_err(WireError::Secret)?;
    match decode_site_to_remote(&inner)? {
        msg @ (SiteToRemote::State(_)
        | SiteToRemote::Probe(_)
        | SiteToRemote::Scene(_)
        | SiteToRemote::Proctor(_)
        | SiteToRemote::Roster(_)) => Ok(msg),
        _ => Err(WireError::InvalidField("sealed message")),
    }
}

/// Decode a site → remote message.
pub fn decode_site_to_remote(bytes: &[u8]) -> Result<SiteToRemote, WireError> {
    let (kind, mut r) = header(bytes)?;
    let msg = match kind {
        T_ACCEPT => SiteToRemote::Accept(Accept {
            session: SessionId(r.u64()?),
            stream: r.u64()?,
            site_time_ns: r.u64()?,
            client_nonce: r.array()?,
            server_nonce: r.array()?,
            ephemeral_public: r.array()?,
            certificate: r.blob("certificate", MAX_CERT_LEN)?,
            signature: r.blob("signature", MAX_SIGNATURE_LEN)?,
            run_key: r.array()?,
        }),
        T_REJECT => {
            let b = r.blob("reason", 1024)?;
            SiteToRemote::Reject(String::from_utf8_lossy(&b).into_owned())
        }
        T_SCENE => {
            let json = r.blob("scene", MAX_SEALED_LEN)?;
            let scene: SiteScene =
                serde_json::from_slice(&json).map_err(|_| WireError::InvalidField("scene"))?;
            scene
                .check()
                .map_err(|_| WireError::InvalidField("scene"))?;
            SiteToRemote::Scene(Box::new(scene))
        }
        T_PROCTOR => {
            let json = r.blob("proctor message", MAX_SEALED_LEN)?;
            let relayed: crate::proctor::Relayed = serde_json::from_slice(&json)
                .map_err(|_| WireError::InvalidField("proctor message"))?;
            relayed
                .msg
                .check()
                .map_err(|_| WireError::InvalidField("proctor message"))?;
            SiteToRemote::Proctor(Box::new(relayed))
        }
        T_ROSTER => {
            let site_time_ns = r.u64()?;
            let n = r.u8()?;
            let mut participants = Vec::with_capacity(usize::from(n));
            let f32_of = |v: Option<u64>| -> Result<Option<f32>, WireError> {
                v.map(|b| u32::try_from(b).map(f32::from_bits))
                    .transpose()
                    .map_err(|_| WireError::InvalidField("roster"))
            };
            for _ in 0..n {
                let session = String::from_utf8(r.blob("participant", 16)?)
                    .map_err(|_| WireError::InvalidField("participant"))?;
                let role = *CertRole::ALL
                    .get(usize::from(r.u8()?))
                    .ok_or(WireError::InvalidField("participant role"))?;
                let flags = r.u8()?;
                if flags > 3 {
                    return Err(WireError::InvalidField("participant flags"));
                }
                let heard_ms_ago = r
                    .opt_u64("heard")?
                    .map(|v| u32::try_from(v).map_err(|_| WireError::InvalidField("heard")))
                    .transpose()?;
                let per_s = r.u32()?;
                let loss_pct = f32_of(r.opt_u64("loss")?)?;
                let word = *Health::ALL
                    .get(usize::from(r.u8()?))
                    .ok_or(WireError::InvalidField("participant health"))?;
                let rtt_ms = f32_of(r.opt_u64("rtt")?)?;
                let echo_seq = r.opt_u64("echo")?;
                let held_us = r.u32()?;
                let echo = echo_seq.map(|seq| crate::gate::heard::Echo { seq, held_us });
                participants.push(crate::gate::Participant {
                    session,
                    role,
                    holds_authority: flags & 1 != 0,
                    requests_authority: flags & 2 != 0,
                    health: LinkHealth {
                        heard_ms_ago,
                        per_s,
                        loss_pct,
                        word,
                        echo,
                    },
                    rtt_ms,
                });
            }
            let roster = Roster {
                site_time_ns,
                participants,
            };
            roster
                .check()
                .map_err(|_| WireError::InvalidField("roster"))?;
            SiteToRemote::Roster(Box::new(roster))
        }
        T_PROBE => SiteToRemote::Probe(ProbeMsg {
            session: SessionId(r.u64()?),
            id: r.u64()?,
            t1_ns: r.u64()?,
        }),
        T_STATE => SiteToRemote::State(Box::new(SiteState {
            seq: r.u64()?,
            site_time_ns: r.u64()?,
            state: r.u8()?,
            authority: r.opt_u64("authority")?.map(SessionId),
            reasons: r.u32()?,
            limits: r.u32()?,
            speed_scale: r.f64()?,
            latency_scale: r.f64()?,
            view_scale: r.f64()?,
            rtt_ns: r.opt_u64("rtt")?,
            view_age_ns: r.opt_u64("view_age")?,
            q: r.f64s()?,
            magnet_position: r.f64s()?,
            magnet_axis: r.f64s()?,
            guidewire: r.f64s()?,
            catheter: r.f64s()?,
            target_field_t: r.f64()?,
            clearance_m: r.f64()?,
            condition_number: r.f64()?,
            last_accepted_seq: r.u64()?,
            accepted: r.u64()?,
            rejected: {
                let mut v = [0u64; 8];
                for x in &mut v {
                    *x = r.u64()?;
                }
                v
            },
        })),
        other => return Err(WireError::UnknownType(other)),
    };
    r.finish()?;
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::remote_to_site::{ModeRequest, ShownFrame, TeleopCommand};

    /// The run key and the site's key name the tests seal under, as a console has them from its
    /// Accept.
    fn run() -> crate::secret::RunKey {
        crate::secret::RunKey([0; 32])
    }
    const SITE: &str = "localhost";
    fn sealer() -> crate::secret::Sealer {
        crate::secret::Sealer::new(&run(), SITE)
    }

    /// `msg` sealed for session 5 under `k`, then opened as it.
    fn sealed_and_opened(
        msg: &SiteToRemote,
        k: &ring::hmac::Key,
    ) -> Result<SiteToRemote, WireError> {
        unseal(
            &seal(msg, [(SessionId(5), k)], &mut sealer()),
            SessionId(5),
            k,
            &run(),
            SITE,
        )
    }

    fn key() -> ring::hmac::Key {
        ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[7u8; 32])
    }

    fn command() -> TeleopCommand {
        TeleopCommand {
            session: SessionId(9),
            seq: 42,
            sent_at: RemoteTime(-5),
            deadman: true,
            twist: [0.1, -0.2, 0.3, 0.0, 1.0, -1.0],
            guidewire: 0.5,
            catheter: -0.25,
            mode: ModeRequest::GoToPose(3),
            shown_frame: Some(ShownFrame { plane: 1, id: 77 }),
        }
    }

    #[test]
    fn authenticated_command_round_trips_and_verifies() {
        let msg = RemoteToSite::Authenticated(Authenticated {
            session: SessionId(9),
            body: RemoteBody::Command(command()),
        });
        let bytes = encode_remote_to_site(&msg, Some(&key())).unwrap();
        assert_eq!(decode_remote_to_site(&bytes).unwrap(), msg);
        assert_eq!(
            encode_remote_to_site(&msg, None),
            Err(WireError::MissingKey)
        );
        assert_eq!(envelope_session(&bytes).unwrap(), SessionId(9));
        verify_tag(&key(), &bytes).unwrap();
        let other = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[8u8; 32]);
        assert_eq!(verify_tag(&other, &bytes), Err(WireError::BadTag));
        // Any single altered byte fails verification.
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            assert_eq!(verify_tag(&key(), &b), Err(WireError::BadTag), "byte {i}");
        }
    }

    #[test]
    fn versions_types_and_trailing_bytes_are_refused() {
        let bytes = encode_remote_to_site(
            &RemoteToSite::Authenticated(Authenticated {
                session: SessionId(1),
                body: RemoteBody::Goodbye,
            }),
            Some(&key()),
        )
        .unwrap();
        let mut v2 = bytes.clone();
        v2[2] = VERSION + 1;
        assert_eq!(
            decode_remote_to_site(&v2),
            Err(WireError::UnknownVersion(VERSION + 1))
        );
        let mut t = bytes.clone();
        t[3] = 99;
        assert_eq!(decode_remote_to_site(&t), Err(WireError::UnknownType(99)));
        let probe = encode_site_to_remote(&SiteToRemote::Probe(ProbeMsg {
            session: SessionId(1),
            id: 2,
            t1_ns: 3,
        }));
        let mut long = probe.clone();
        long.push(0);
        assert_eq!(
            decode_site_to_remote(&long),
            Err(WireError::TrailingBytes(1))
        );
        assert_eq!(
            decode_site_to_remote(&probe[..probe.len() - 1]),
            Err(WireError::Truncated)
        );
        assert_eq!(
            decode_site_to_remote(b"XX\x01\x12"),
            Err(WireError::BadMagic)
        );
        assert_eq!(decode_site_to_remote(b""), Err(WireError::Truncated));
    }

    #[test]
    fn a_sealed_message_opens_only_for_its_sessions_and_only_unaltered() {
        let probe = SiteToRemote::Probe(ProbeMsg {
            session: SessionId(5),
            id: 7,
            t1_ns: 11,
        });
        let k5 = key();
        let k6 = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[6u8; 32]);
        let bytes = seal(
            &probe,
            [(SessionId(5), &k5), (SessionId(6), &k6)],
            &mut sealer(),
        );
        assert_eq!(
            unseal(&bytes, SessionId(5), &k5, &run(), SITE),
            Ok(probe.clone())
        );
        assert_eq!(
            unseal(&bytes, SessionId(6), &k6, &run(), SITE),
            Ok(probe.clone())
        );
        // Another session's key under this session's tag, and a session it was not sealed for.
        assert_eq!(
            unseal(&bytes, SessionId(5), &k6, &run(), SITE),
            Err(WireError::BadTag)
        );
        assert_eq!(
            unseal(&bytes, SessionId(7), &k5, &run(), SITE),
            Err(WireError::NotForSession)
        );
        // Any single altered byte is refused by a session it touches (another session's tag
        // is not this one's concern), and nothing opens as something other than what was sealed.
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            let opened = [
                unseal(&b, SessionId(5), &k5, &run(), SITE),
                unseal(&b, SessionId(6), &k6, &run(), SITE),
            ];
            assert!(opened.iter().any(Result::is_err), "byte {i}");
            for o in opened.into_iter().flatten() {
                assert_eq!(o, probe, "byte {i}");
            }
        }
        // The message without its seal, as a forger without the key would send it.
        assert_eq!(
            unseal(
                &encode_site_to_remote(&probe),
                SessionId(5),
                &k5,
                &run(),
                SITE
            ),
            Err(WireError::NotSealed)
        );
        // A tag moved to another session does not verify there.
        let mut moved = bytes.clone();
        let at = moved.len() - 2 * (8 + TAG_LEN);
        moved[at..at + 8].copy_from_slice(&7u64.to_le_bytes());
        assert_eq!(
            unseal(&moved, SessionId(7), &k6, &run(), SITE),
            Err(WireError::BadTag)
        );
        // The message is not in the clear in the seal, and a session whose Accept carried
        // another run key (or none) cannot read it, though its tag holds.
        let clear = encode_site_to_remote(&probe);
        assert!(!bytes.windows(clear.len()).any(|w| w == clear));
        assert_eq!(
            unseal(
                &bytes,
                SessionId(5),
                &k5,
                &crate::secret::RunKey([1; 32]),
                SITE
            ),
            Err(WireError::Secret(crate::secret::SecretError::Decrypt))
        );
        assert_eq!(
            unseal(&bytes, SessionId(5), &k5, &run(), "another-site"),
            Err(WireError::Secret(crate::secret::SecretError::Decrypt))
        );
        // Handshake answers are never sealed contents.
        let reject = seal(
            &SiteToRemote::Reject("no".into()),
            [(SessionId(5), &k5)],
            &mut sealer(),
        );
        assert_eq!(
            unseal(&reject, SessionId(5), &k5, &run(), SITE),
            Err(WireError::InvalidField("sealed message"))
        );
    }

    #[test]
    fn a_scene_travels_sealed_and_a_bad_one_is_refused() {
        let k = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[9; 32]);
        let scene = SiteScene {
            site_time_ns: 7,
            arm: vec![[0.0, 0.0, 157.5], [610.0, 0.0, 517.7]],
            magnet_center: [610.0, 0.0, 517.7],
            magnet_axis: [-1.0, 0.0, 0.0],
            magnet_size: [50.0, 50.0],
            target: [610.0, 0.0, 275.0],
            field_mt: [6.2, 80.0],
            working_distance_mm: 242.7,
            clearance_mm: 102.0,
            obstacles: vec![SceneObstacle::Capsule {
                a: [610.0, -600.0, 250.0],
                b: [610.0, -400.0, 250.0],
                radius: 150.0,
            }],
            wire: vec![[630.0, 10.0, 185.0], [626.0, -5.5, 269.7]],
            tip: Some([[626.0, -5.5, 269.7], [627.2, -1.9, 268.1]]),
            poses: vec![crate::protocol::site_to_remote::ScenePose {
                name: "steer into M1".into(),
                center: [536.3, -46.0, 430.5],
                axis: [0.5, 0.26, -0.83],
            }],
            fluoro_stream: Some(0x1234_5678_9abc_def0),
            policy: Some(crate::supervisor::SupervisorConfig::default())
                .and_then(|c| {
                    crate::supervisor::Settings::new(
                        &c,
                        &crate::kinematics::ArmModel::default(),
                        crate::magnet::CylinderMagnet::default(),
                    )
                    .ok()
                })
                .map(|s| s.link_policy()),
            magnet_rotation: Some([0.0, -0.70710677, 0.0, 0.70710677]),
            fluoro_planes: vec![
                crate::protocol::site_to_remote::ScenePlane {
                    detector_px: 1024,
                    spacing_mm: 0.2963,
                    directions: [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
                    centre: [646.0, 0.0, 255.0],
                };
                2
            ],
        };
        let msg = SiteToRemote::Scene(Box::new(scene.clone()));
        let sealed = seal(&msg, [(SessionId(5), &k)], &mut sealer());
        assert_eq!(
            unseal(&sealed, SessionId(5), &k, &run(), SITE),
            Ok(msg.clone())
        );
        assert_eq!(
            unseal(&encode_site_to_remote(&msg), SessionId(5), &k, &run(), SITE),
            Err(WireError::NotSealed)
        );
        // Sealed by the site but not a scene it could have made: refused on decoding.
        let mut too_long = scene.clone();
        too_long.wire = vec![[0.0; 3]; crate::protocol::site_to_remote::MAX_SCENE_POINTS + 1];
        let mut not_finite = scene.clone();
        not_finite.magnet_axis[0] = f32::NAN;
        let mut bad_pose = scene.clone();
        bad_pose.poses[0].axis[2] = f32::INFINITY;
        let mut long_name = scene.clone();
        long_name.poses[0].name = "x".repeat(crate::protocol::site_to_remote::MAX_POSE_NAME + 1);
        let mut many_poses = scene.clone();
        many_poses.poses =
            vec![many_poses.poses[0].clone(); crate::protocol::site_to_remote::MAX_SCENE_POSES + 1];
        let mut three_planes = scene.clone();
        three_planes
            .fluoro_planes
            .push(three_planes.fluoro_planes[0]);
        let mut bad_plane = scene.clone();
        bad_plane.fluoro_planes[1].directions[2][0] = f32::NAN;
        let mut bad_rotation = scene.clone();
        bad_rotation.magnet_rotation = Some([f32::INFINITY, 0.0, 0.0, 1.0]);
        for bad in [
            too_long,
            not_finite,
            bad_pose,
            long_name,
            many_poses,
            three_planes,
            bad_plane,
            bad_rotation,
        ] {
            let b = seal(
                &SiteToRemote::Scene(Box::new(bad)),
                [(SessionId(5), &k)],
                &mut sealer(),
            );
            assert_eq!(
                unseal(&b, SessionId(5), &k, &run(), SITE),
                Err(WireError::InvalidField("scene"))
            );
        }
        // The largest scene the site can make, with its policy, fits a seal for every session.
        use crate::protocol::site_to_remote::{
            MAX_POSE_NAME, MAX_SCENE_OBSTACLES, MAX_SCENE_POINTS, MAX_SCENE_POSES,
        };
        let mut largest = scene;
        largest.wire = vec![[-1234.567, -1234.567, -1234.567]; MAX_SCENE_POINTS];
        largest.obstacles = vec![largest.obstacles[0].clone(); MAX_SCENE_OBSTACLES];
        largest.poses = vec![largest.poses[0].clone(); MAX_SCENE_POSES];
        for p in &mut largest.poses {
            p.name = "x".repeat(MAX_POSE_NAME);
        }
        let msg = SiteToRemote::Scene(Box::new(largest));
        let all: Vec<_> = (0..MAX_SEALED_FOR as u64)
            .map(|s| (SessionId(s), &k))
            .collect();
        assert_eq!(
            unseal(
                &seal(&msg, all, &mut sealer()),
                SessionId(5),
                &k,
                &run(),
                SITE
            ),
            Ok(msg)
        );
    }

    #[test]
    fn proctor_messages_round_trip_both_ways_and_the_largest_fits_a_seal() {
        use crate::proctor::{ProctorMsg, Relayed, Shape, MAX_STROKE_POINTS};
        let stroke = ProctorMsg::Stroke {
            plane: 1,
            frame: 4242,
            shape: Shape::Freehand,
            points: vec![[0.123_456_7, 0.987_654_3]; MAX_STROKE_POINTS],
        };
        let up = RemoteToSite::Authenticated(Authenticated {
            session: SessionId(9),
            body: RemoteBody::Proctor(stroke.clone()),
        });
        let bytes = encode_remote_to_site(&up, Some(&key())).unwrap();
        assert_eq!(decode_remote_to_site(&bytes), Ok(up));
        let k = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[7; 32]);
        let relayed = SiteToRemote::Proctor(Box::new(Relayed {
            seq: 1,
            at_ns: 2,
            author: "0123abcd".into(),
            role: crate::gate::CertRole::Observer,
            msg: stroke,
        }));
        // The largest stroke, relayed, sealed for the most sessions, still opens.
        let all: Vec<_> = (0..MAX_SEALED_FOR as u64)
            .map(|s| (SessionId(s), &k))
            .collect();
        let sealed = seal(&relayed, all, &mut sealer());
        assert_eq!(unseal(&sealed, SessionId(5), &k, &run(), SITE), Ok(relayed));
        // A relayed message the site could not have made (a point outside the image) is refused.
        let bad = SiteToRemote::Proctor(Box::new(Relayed {
            seq: 1,
            at_ns: 2,
            author: "x".into(),
            role: crate::gate::CertRole::Observer,
            msg: ProctorMsg::Pointer {
                plane: 0,
                frame: 1,
                at: [2.0, 0.0],
            },
        }));
        assert_eq!(
            sealed_and_opened(&bad, &k),
            Err(WireError::InvalidField("proctor message"))
        );
    }

    #[test]
    fn the_roster_for_the_most_sessions_fits_a_seal_and_a_bad_one_is_refused() {
        use crate::gate::heard::{Health, LinkHealth};
        use crate::gate::{CertRole, Gate, Participant};
        let k = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &[7; 32]);
        let participant = |i: u64| Participant {
            session: format!("{:08x}", 0xdead_0000 + i),
            role: if i.is_multiple_of(3) {
                CertRole::Operator
            } else {
                CertRole::Observer
            },
            holds_authority: i == 0,
            requests_authority: i == 1,
            health: LinkHealth {
                heard_ms_ago: Some(u32::MAX - i as u32),
                per_s: 200,
                loss_pct: i.is_multiple_of(2).then_some(12.5),
                word: Health::ALL[i as usize % 4],
                echo: (i != 3).then_some(crate::gate::heard::Echo {
                    seq: u64::MAX - i,
                    held_us: u32::MAX,
                }),
            },
            rtt_ms: (i == 0).then_some(41.75),
        };
        let roster = SiteToRemote::Roster(Box::new(Roster {
            site_time_ns: 123,
            participants: (0..Gate::MAX_SESSIONS as u64).map(participant).collect(),
        }));
        let all: Vec<_> = (0..MAX_SEALED_FOR as u64)
            .map(|s| (SessionId(s), &k))
            .collect();
        let sealed = seal(&roster, all, &mut sealer());
        assert_eq!(unseal(&sealed, SessionId(7), &k, &run(), SITE), Ok(roster));
        // A name longer than a session's, or a figure that is not a number, is refused.
        let mut bad = participant(0);
        bad.rtt_ms = Some(f32::NAN);
        let bad = SiteToRemote::Roster(Box::new(Roster {
            site_time_ns: 1,
            participants: vec![bad],
        }));
        assert_eq!(
            sealed_and_opened(&bad, &k),
            Err(WireError::InvalidField("roster"))
        );
        let mut long = participant(0);
        long.session = "x".repeat(17);
        let long = SiteToRemote::Roster(Box::new(Roster {
            site_time_ns: 1,
            participants: vec![long],
        }));
        assert!(sealed_and_opened(&long, &k).is_err());
    }
}
