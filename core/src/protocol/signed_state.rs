//! The site's state published once for every observer console (issue #18), signed by the site.
//!
//! Every console must believe only what the site sent. For the consoles that may act on it
//! (operators) the state is sealed per session ([`super::wire::seal`]): one HMAC tag for each,
//! which also ties it to that session. For observers that tag costs the site's uplink 40 bytes
//! per observer on every state, 100 times a second, and a router copies the whole list to each:
//! 32 observers were 207.8 kB/s of uplink through a router against 54.0 kB/s for one
//! (docs/scale.md). Observers therefore take the state signed once with the key of the site's
//! certificate, as the frames through the routers are ([`crate::fluoro::sealed`], the same
//! layout under the magic `TSGT`):
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | magic `TSGT` |
//! | 4 | version 1 |
//! | 5 | signature length `n` |
//! | 6 … 6+n | ECDSA P-256 SHA-256 signature, ASN.1 DER, over the label `TSG-STATE-1`, the site's key name and the rest |
//! | 6+n … 14+n | the state stream, `u64` little-endian (random per run of the site) |
//! | 14+n … | the state message ([`super::wire::encode_site_to_remote`] of a `State`) |
//!
//! A signature says who made the state, not when, nor for which run of the site: a router could
//! replay the states of an earlier run, whose sequence numbers may be higher than the new run's.
//! The site's scene, sealed per session, names the stream of this run
//! ([`super::site_to_remote::SiteScene::state_stream`]), and an observer believes only states of
//! that stream ([`StateBinding`]); within it, only a state newer than the newest it has.

use super::site_to_remote::SiteState;
use super::wire::{self, SiteToRemote};
use crate::fluoro::sealed::{self, MAX_SIGNATURE_LEN};
use crate::fluoro::FrameError;

const MAGIC: [u8; 4] = *b"TSGT";
const LABEL: &[u8] = b"TSG-STATE-1";

/// Why a signed state is not believed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StateRefusal {
    /// Not a signed state, a version this build does not read, or a signature that does not
    /// hold for this site's key.
    #[error("signed state: {0}")]
    Seal(FrameError),
    /// Signed, but of a stream the site's latest sealed scene does not name (another run of
    /// the site, or no scene yet).
    #[error("signed state of a stream the site's scene does not name")]
    Unbound,
    /// Signed, of the stream, but not a state message, or not one this build reads.
    #[error("signed message is not a state")]
    NotAState,
    /// Not newer than the newest state believed.
    #[error("signed state not newer than the newest")]
    Old,
}

impl StateRefusal {
    /// A short name for counts.
    pub fn name(&self) -> &'static str {
        match self {
            StateRefusal::Seal(FrameError::Signature) => "signature",
            StateRefusal::Seal(_) => "seal",
            StateRefusal::Unbound => "unbound_stream",
            StateRefusal::NotAState => "not_a_state",
            StateRefusal::Old => "old",
        }
    }
}

/// What the site signs for `stream`: the stream and the state message.
pub fn body(stream: u64, state: &SiteState) -> Vec<u8> {
    let msg = wire::encode_site_to_remote(&SiteToRemote::State(Box::new(state.clone())));
    let mut b = Vec::with_capacity(8 + msg.len());
    b.extend_from_slice(&stream.to_le_bytes());
    b.extend_from_slice(&msg);
    b
}

/// The digest the site's key signs for `body` at the site named `site`.
pub fn digest(site: &str, body: &[u8]) -> [u8; 32] {
    sealed::digest_with(LABEL, site, body)
}

/// The signed state: prefix, `signature` (over [`digest`]), then `body`.
pub fn seal(signature: &[u8], body: &[u8]) -> Result<Vec<u8>, StateRefusal> {
    if signature.len() > MAX_SIGNATURE_LEN {
        return Err(StateRefusal::Seal(FrameError::Seal));
    }
    sealed::seal_with(MAGIC, signature, body).map_err(StateRefusal::Seal)
}

/// Which states an observer believes: of the stream the site's latest sealed scene names, newer
/// than the newest believed. Until a scene has named one, none.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StateBinding {
    stream: Option<u64>,
    /// The newest state believed: its stream and sequence number (kept while no scene names a
    /// stream, so that the same run's older states stay refused after a re-handshake).
    newest: Option<(u64, u64)>,
}

impl StateBinding {
    /// The site's latest sealed scene named `stream` (None: no scene, e.g. just after a
    /// re-handshake).
    pub fn on_scene(&mut self, stream: Option<u64>) {
        self.stream = stream;
    }

    /// Check `bytes` from the site named `site`, whose certificate's public key is
    /// `public_key`: the state if it is believed (and it is then the newest).
    pub fn open(
        &mut self,
        bytes: &[u8],
        site: &str,
        public_key: &[u8],
    ) -> Result<SiteState, StateRefusal> {
        let body =
            sealed::open_with(MAGIC, LABEL, bytes, site, public_key).map_err(StateRefusal::Seal)?;
        let (stream, msg) = body
            .split_first_chunk::<8>()
            .ok_or(StateRefusal::NotAState)?;
        let stream = u64::from_le_bytes(*stream);
        if self.stream != Some(stream) {
            return Err(StateRefusal::Unbound);
        }
        let Ok(SiteToRemote::State(state)) = wire::decode_site_to_remote(msg) else {
            return Err(StateRefusal::NotAState);
        };
        if self
            .newest
            .is_some_and(|(s, n)| s == stream && state.seq <= n)
        {
            return Err(StateRefusal::Old);
        }
        self.newest = Some((stream, state.seq));
        Ok(*state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fluoro::sealed::tests::key;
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

    fn signed(k: &EcdsaKeyPair, site: &str, stream: u64, s: &SiteState) -> Vec<u8> {
        let b = body(stream, s);
        let sig = k.sign(&SystemRandom::new(), &digest(site, &b)).unwrap();
        seal(sig.as_ref(), &b).unwrap()
    }

    #[test]
    fn an_observer_believes_the_sites_states_of_its_run_in_order_and_nothing_else() {
        let (site, other) = (key(), key());
        let pk = site.public_key().as_ref();
        let mut b = StateBinding::default();
        let s5 = signed(&site, "a", 7, &state(5));
        // No scene yet: no stream named, nothing believed.
        assert_eq!(b.open(&s5, "a", pk), Err(StateRefusal::Unbound));
        b.on_scene(Some(7));
        assert_eq!(b.open(&s5, "a", pk), Ok(state(5)));
        // The same again, or an older one: not newer.
        assert_eq!(b.open(&s5, "a", pk), Err(StateRefusal::Old));
        let s4 = signed(&site, "a", 7, &state(4));
        assert_eq!(b.open(&s4, "a", pk), Err(StateRefusal::Old));
        // Another site's key; this site's state shown in another site's space; one bit off.
        let s6 = signed(&site, "a", 7, &state(6));
        let forged = signed(&other, "a", 7, &state(6));
        assert_eq!(
            b.open(&forged, "a", pk).map_err(|e| e.name()),
            Err("signature")
        );
        assert_eq!(b.open(&s6, "b", pk).map_err(|e| e.name()), Err("signature"));
        let mut flipped = s6.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        assert_eq!(
            b.open(&flipped, "a", pk).map_err(|e| e.name()),
            Err("signature")
        );
        assert_eq!(b.open(&s6, "a", pk), Ok(state(6)));
        // A re-handshake with the same run: the scene is forgotten, then named again; an
        // older state of the run that a router holds back and replays stays refused.
        b.on_scene(None);
        assert_eq!(b.open(&s5, "a", pk), Err(StateRefusal::Unbound));
        b.on_scene(Some(7));
        assert_eq!(b.open(&s5, "a", pk), Err(StateRefusal::Old));
        // The site restarted: its new run's scene names a new stream. A replayed state of the
        // old run (numbered far higher) is refused; the new run's first state is believed.
        let replayed = signed(&site, "a", 7, &state(90_000));
        b.on_scene(Some(8));
        assert_eq!(b.open(&replayed, "a", pk), Err(StateRefusal::Unbound));
        assert_eq!(
            b.open(&signed(&site, "a", 8, &state(1)), "a", pk),
            Ok(state(1))
        );
    }

    #[test]
    fn malformed_signed_states_are_refused_without_panicking() {
        let site = key();
        let pk = site.public_key().as_ref();
        let mut b = StateBinding::default();
        b.on_scene(Some(1));
        for bytes in [&b""[..], b"TSGT", b"TSGT\x01\x00", b"TSGS\x01\x01x"] {
            assert!(matches!(b.open(bytes, "a", pk), Err(StateRefusal::Seal(_))));
        }
        // Signed by the site but not a state: a body too short for a stream, or another message.
        for body in [
            vec![1u8; 4],
            [1u64.to_le_bytes().to_vec(), b"junk".to_vec()].concat(),
        ] {
            let sig = site
                .sign(&SystemRandom::new(), &digest("a", &body))
                .unwrap();
            let bytes = seal(sig.as_ref(), &body).unwrap();
            assert_eq!(b.open(&bytes, "a", pk), Err(StateRefusal::NotAState));
        }
        assert!(seal(&[1; 73], b"x").is_err());
    }
}
