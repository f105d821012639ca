//! What the site publishes once for every observer console (issue #18), signed by the site:
//! the state, the scene, the participants list and the relayed chat and telestration.
//!
//! Every console must believe only what the site sent. For the consoles that may act on it
//! (operators, staff) a message is sealed per session ([`super::wire::seal`]): one HMAC tag for
//! each, which also ties it to that session. For observers that tag costs the site's uplink 40
//! bytes per observer on every message, and a router copies the whole list to each: 32
//! observers were 207.8 kB/s of uplink through a router against 54.0 kB/s for one
//! (docs/scale.md). Observers therefore take these messages signed once with the key of the
//! site's certificate, as the frames through the routers are ([`crate::fluoro::sealed`], the
//! same layout under the magic `TSGD`):
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | magic `TSGD` |
//! | 4 | version 1 |
//! | 5 | signature length `n` |
//! | 6 … 6+n | ECDSA P-256 SHA-256 signature, ASN.1 DER, over the label `TSG-DOWN-1`, the site's key name and the rest |
//! | 6+n … 14+n | the stream, `u64` little-endian (random per run of the site) |
//! | 14+n … | the message ([`super::wire::encode_site_to_remote`] of a `State`, `Scene`, `Roster` or `Proctor`), encrypted under the run key ([`crate::secret`], [`Purpose::Signed`]) |
//!
//! The site signs the stream and the envelope, so a console checks the signature before it
//! decrypts; only a session the site admitted has the run key (its Accept carried it), so an
//! observer certificate the site revoked, which a router still lets subscribe, reads nothing.
//! The stream stays in the clear (every Accept names it anyway) so that a message of another
//! run of the site, which has another run key, is refused as of another run before any
//! decryption, never counted as a forgery.
//!
//! A signature says who made a message, not when, nor for which run of the site or for which
//! session: a router could replay the messages of an earlier run, whose numbers may be higher
//! than the new run's. The site's Accept names the stream of this run
//! ([`super::site_to_remote::Accept::stream`], covered by its signature over the handshake); an
//! observer believes only messages of its session's Accept's stream ([`Binding`]), and of each
//! kind only one newer than the newest it has (by the state's and the relayed message's
//! sequence numbers and the scene's and the participants list's site time, each counted up by
//! the site).

use super::wire::{self, SiteToRemote};
use crate::fluoro::sealed::{self, MAX_SIGNATURE_LEN};
use crate::fluoro::FrameError;
use crate::secret::{self, Purpose, RunKey};

const MAGIC: [u8; 4] = *b"TSGD";
const LABEL: &[u8] = b"TSG-DOWN-1";

/// Why a signed message is not believed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// Not a signed message, a version this build does not read, or a signature that does not
    /// hold for this site's key.
    #[error("signed message: {0}")]
    Seal(FrameError),
    /// Signed, but of a stream this session's Accept does not name (another run of the site).
    #[error("signed message of a stream the site's Accept does not name")]
    Unbound,
    /// Signed, but not a message the site signs (a state, a scene, a participants list, a
    /// relayed proctor message), or not one this build reads.
    #[error("signed message is not a state, scene, participants list or relayed message")]
    NotSignable,
    /// Not newer than the newest of its kind believed.
    #[error("signed message not newer than the newest of its kind")]
    Old,
}

impl Refusal {
    /// A short name for counts.
    pub fn name(&self) -> &'static str {
        match self {
            Refusal::Seal(FrameError::Signature) => "signature",
            Refusal::Seal(FrameError::Decrypt) => "decrypt",
            Refusal::Seal(FrameError::Cipher) => "cipher",
            Refusal::Seal(_) => "seal",
            Refusal::Unbound => "unbound_stream",
            Refusal::NotSignable => "not_signable",
            Refusal::Old => "old",
        }
    }

    /// Whether the message was forged or altered on the way (a signature that does not hold,
    /// a signed body that does not decrypt with this session's run key or is not a message the
    /// site signs), not merely late or of another run.
    pub fn forged(&self) -> bool {
        matches!(self, Refusal::Seal(_) | Refusal::NotSignable)
    }
}

/// The kinds of message the site signs once, each numbered in its own order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// [`SiteToRemote::State`], by its `seq`.
    State,
    /// [`SiteToRemote::Scene`], by its `site_time_ns`.
    Scene,
    /// [`SiteToRemote::Roster`], by its `site_time_ns`.
    Roster,
    /// [`SiteToRemote::Proctor`], by the relay's `seq`.
    Proctor,
}

impl Kind {
    const ALL: usize = 4;

    /// The kind of `msg` and its number in that kind's order, if the site signs it.
    pub fn of(msg: &SiteToRemote) -> Option<(Kind, u64)> {
        match msg {
            SiteToRemote::State(s) => Some((Kind::State, s.seq)),
            SiteToRemote::Scene(s) => Some((Kind::Scene, s.site_time_ns)),
            SiteToRemote::Roster(r) => Some((Kind::Roster, r.site_time_ns)),
            SiteToRemote::Proctor(p) => Some((Kind::Proctor, p.seq)),
            _ => None,
        }
    }
}

/// What the site signs for `stream`: the stream and the message.
pub fn body(stream: u64, msg: &SiteToRemote) -> Vec<u8> {
    let msg = wire::encode_site_to_remote(msg);
    let mut b = Vec::with_capacity(8 + msg.len());
    b.extend_from_slice(&stream.to_le_bytes());
    b.extend_from_slice(&msg);
    b
}

/// The digest the site's key signs for `body` at the site named `site`.
pub fn digest(site: &str, body: &[u8]) -> [u8; 32] {
    sealed::digest_with(LABEL, site, body)
}

/// The signed message: prefix, `signature` (over [`digest`]), then `body`.
pub fn seal(signature: &[u8], body: &[u8]) -> Result<Vec<u8>, Refusal> {
    if signature.len() > MAX_SIGNATURE_LEN {
        return Err(Refusal::Seal(FrameError::Seal));
    }
    sealed::seal_with(MAGIC, signature, body).map_err(Refusal::Seal)
}

/// The body ([`body`]) with its message encrypted under this run's key with `nonce` (random:
/// the site's shell draws it), for the site named `site`: what the site signs ([`digest`]).
pub fn encrypt(run: &RunKey, site: &str, nonce: [u8; secret::NONCE_LEN], body: &[u8]) -> Vec<u8> {
    let (stream, msg) = body.split_at(body.len().min(8));
    [
        stream,
        &secret::encrypt(run, Purpose::Signed, site, nonce, msg),
    ]
    .concat()
}

/// Check `bytes` from the site named `site`, whose certificate's public key is `public_key`,
/// for a session whose Accept named the stream `accepted` and carried the run key `run`: the
/// stream and message if the site signed them for that run (whether to believe it is
/// [`Binding`]'s). A message of another run is [`Refusal::Unbound`] before any decryption.
/// Stateless, so that a console checks signatures without holding a lock.
pub fn open(
    bytes: &[u8],
    site: &str,
    public_key: &[u8],
    (accepted, run): (u64, &RunKey),
) -> Result<(u64, SiteToRemote), Refusal> {
    let body = sealed::open_with(MAGIC, LABEL, bytes, site, public_key).map_err(Refusal::Seal)?;
    let (stream, envelope) = body.split_first_chunk::<8>().ok_or(Refusal::NotSignable)?;
    let stream = u64::from_le_bytes(*stream);
    if stream != accepted {
        return Err(Refusal::Unbound);
    }
    let msg = secret::decrypt(run, Purpose::Signed, site, envelope)
        .map_err(|e| Refusal::Seal(e.into()))?;
    let msg = wire::decode_site_to_remote(&msg).map_err(|_| Refusal::NotSignable)?;
    if Kind::of(&msg).is_none() {
        return Err(Refusal::NotSignable);
    }
    Ok((stream, msg))
}

/// Which signed messages an observer believes: of the stream its session's Accept named, and
/// of each kind newer than the newest believed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Binding {
    /// The newest believed of each kind: its stream and number (kept across sessions, so that
    /// the same run's older messages stay refused after a re-handshake).
    newest: [Option<(u64, u64)>; Kind::ALL],
}

impl Binding {
    /// Whether to believe `msg` of `stream` ([`open`]) for a session whose Accept named
    /// `accepted`; if so it is now the newest of its kind.
    pub fn admit(&mut self, accepted: u64, stream: u64, msg: &SiteToRemote) -> Result<(), Refusal> {
        if stream != accepted {
            return Err(Refusal::Unbound);
        }
        let (kind, n) = Kind::of(msg).ok_or(Refusal::NotSignable)?;
        let newest = &mut self.newest[kind as usize];
        if newest.is_some_and(|(s, m)| s == stream && n <= m) {
            return Err(Refusal::Old);
        }
        *newest = Some((stream, n));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fluoro::sealed::tests::key;
    use crate::protocol::site_to_remote::{ProbeMsg, Roster, SiteState};
    use crate::protocol::SessionId;
    use ring::rand::SystemRandom;
    use ring::signature::{EcdsaKeyPair, KeyPair};

    fn state(seq: u64) -> SiteState {
        SiteState {
            seq,
            site_time_ns: seq * 10_000_000,
            state: 3,
            authority: None,
            reasons: 0,
            limits: 0,
            speed_scale: 1.0,
            latency_scale: 1.0,
            view_scale: 1.0,
            rtt_ns: None,
            view_age_ns: Some(80_000_000),
            q: [0.1; 7],
            magnet_position: [0.0, 0.0, 0.3],
            magnet_axis: [0.0, 0.0, 1.0],
            guidewire: [0.0; 2],
            catheter: [0.0; 2],
            target_field_t: 0.03,
            clearance_m: 0.1,
            condition_number: 4.0,
            last_accepted_seq: 0,
            accepted: 0,
            rejected: [0; 8],
        }
    }

    /// This run's key, as the console has it from its Accept.
    fn run() -> RunKey {
        RunKey([5; 32])
    }

    /// `body` encrypted under `run_key` and signed with `k`, as the site publishes it.
    fn signed_body(k: &EcdsaKeyPair, site: &str, run_key: &RunKey, body: &[u8]) -> Vec<u8> {
        let envelope = encrypt(run_key, site, [9; 12], body);
        let sig = k
            .sign(&SystemRandom::new(), &digest(site, &envelope))
            .unwrap();
        seal(sig.as_ref(), &envelope).unwrap()
    }

    fn signed(k: &EcdsaKeyPair, site: &str, stream: u64, msg: &SiteToRemote) -> Vec<u8> {
        signed_body(k, site, &run(), &body(stream, msg))
    }

    fn st(seq: u64) -> SiteToRemote {
        SiteToRemote::State(Box::new(state(seq)))
    }

    fn roster(t: u64) -> SiteToRemote {
        SiteToRemote::Roster(Box::new(Roster {
            site_time_ns: t,
            participants: Vec::new(),
        }))
    }

    /// Open and admit, as a console does whose Accept named `accepted`.
    fn believe(
        b: &mut Binding,
        accepted: u64,
        bytes: &[u8],
        site: &str,
        pk: &[u8],
    ) -> Result<SiteToRemote, Refusal> {
        let (stream, msg) = open(bytes, site, pk, (accepted, &run()))?;
        b.admit(accepted, stream, &msg)?;
        Ok(msg)
    }

    #[test]
    fn an_observer_believes_the_sites_messages_of_its_run_in_order_and_nothing_else() {
        let (site, other) = (key(), key());
        let pk = site.public_key().as_ref();
        let mut b = Binding::default();
        let s5 = signed(&site, "a", 7, &st(5));
        assert_eq!(believe(&mut b, 7, &s5, "a", pk), Ok(st(5)));
        // The same again, or an older one: not newer.
        assert_eq!(believe(&mut b, 7, &s5, "a", pk), Err(Refusal::Old));
        let s4 = signed(&site, "a", 7, &st(4));
        assert_eq!(believe(&mut b, 7, &s4, "a", pk), Err(Refusal::Old));
        // Each kind in its own order: a participants list numbered below the newest state's is
        // believed, then not again.
        let r3 = signed(&site, "a", 7, &roster(3));
        assert_eq!(believe(&mut b, 7, &r3, "a", pk), Ok(roster(3)));
        assert_eq!(believe(&mut b, 7, &r3, "a", pk), Err(Refusal::Old));
        // Another site's key; this site's state shown in another site's space; one bit off.
        let s6 = signed(&site, "a", 7, &st(6));
        let forged = signed(&other, "a", 7, &st(6));
        let refused = |r: Result<SiteToRemote, Refusal>| r.map_err(|e| (e.name(), e.forged()));
        assert_eq!(
            refused(believe(&mut b, 7, &forged, "a", pk)),
            Err(("signature", true))
        );
        assert_eq!(
            refused(believe(&mut b, 7, &s6, "b", pk)),
            Err(("signature", true))
        );
        let mut flipped = s6.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        assert_eq!(
            refused(believe(&mut b, 7, &flipped, "a", pk)),
            Err(("signature", true))
        );
        // Signed by the site but under another run's key (or read by a console that has none):
        // it does not open; nor does a body the site signed unencrypted.
        let other_key = signed_body(&site, "a", &RunKey([6; 32]), &body(7, &st(6)));
        assert_eq!(
            refused(believe(&mut b, 7, &other_key, "a", pk)),
            Err(("decrypt", true))
        );
        let plain_body = body(7, &st(6));
        let plain = seal(
            site.sign(&SystemRandom::new(), &digest("a", &plain_body))
                .unwrap()
                .as_ref(),
            &plain_body,
        )
        .unwrap();
        assert_eq!(
            refused(believe(&mut b, 7, &plain, "a", pk)),
            Err(("cipher", true))
        );
        // The state in the clear is nowhere in what the site publishes.
        let clear = wire::encode_site_to_remote(&st(6));
        assert!(!s6.windows(clear.len()).any(|w| w == clear));
        assert_eq!(believe(&mut b, 7, &s6, "a", pk), Ok(st(6)));
        // A re-handshake with the same run (its Accept names the same stream): an older state
        // of the run that a router held back and replays stays refused.
        assert_eq!(believe(&mut b, 7, &s5, "a", pk), Err(Refusal::Old));
        // The site restarted: the new run's Accept names a new stream. A replayed state of the
        // old run (numbered far higher) is refused; the new run's first state is believed.
        let replayed = signed(&site, "a", 7, &st(90_000));
        assert_eq!(
            believe(&mut b, 8, &replayed, "a", pk),
            Err(Refusal::Unbound)
        );
        assert!(!Refusal::Unbound.forged() && !Refusal::Old.forged());
        // The restarted site's own messages (its new stream, its new run key) reaching a
        // console still on the old session: of another run, not forged, though they do not
        // decrypt with the old key.
        let new_run = signed_body(&site, "a", &RunKey([8; 32]), &body(8, &st(2)));
        assert_eq!(
            refused(believe(&mut b, 7, &new_run, "a", pk)),
            Err(("unbound_stream", false))
        );
        assert_eq!(
            believe(&mut b, 8, &signed(&site, "a", 8, &st(1)), "a", pk),
            Ok(st(1))
        );
    }

    #[test]
    fn malformed_signed_messages_are_refused_without_panicking() {
        let site = key();
        let pk = site.public_key().as_ref();
        for bytes in [&b""[..], b"TSGD", b"TSGD\x01\x00", b"TSGS\x01\x01x"] {
            assert!(matches!(
                open(bytes, "a", pk, (1, &run())),
                Err(Refusal::Seal(_))
            ));
        }
        // Signed by the site but not a message it signs: a body too short for a stream, junk,
        // or a message it only ever seals per session (a probe).
        let probe = wire::encode_site_to_remote(&SiteToRemote::Probe(ProbeMsg {
            session: SessionId(1),
            id: 1,
            t1_ns: 1,
        }));
        let short = seal(
            site.sign(&SystemRandom::new(), &digest("a", &[1; 4]))
                .unwrap()
                .as_ref(),
            &[1; 4],
        )
        .unwrap();
        assert_eq!(
            open(&short, "a", pk, (1, &run())),
            Err(Refusal::NotSignable)
        );
        for body in [
            [1u64.to_le_bytes().to_vec(), b"junk".to_vec()].concat(),
            [1u64.to_le_bytes().to_vec(), probe].concat(),
        ] {
            let bytes = signed_body(&site, "a", &run(), &body);
            assert_eq!(
                open(&bytes, "a", pk, (1, &run())),
                Err(Refusal::NotSignable)
            );
        }
        assert!(seal(&[1; 73], b"x").is_err());
    }
}
