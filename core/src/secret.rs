//! What the site publishes is for the sessions it admitted (issue #13), not for whoever a
//! router, or the site's own zenoh, lets subscribe.
//!
//! zenoh's access control checks a peer's certificate against the CA and its role's common
//! name, nothing more: its TLS knows no revocation list, and a router is trusted with nothing
//! anyway (docs/security.md). So an observer certificate the site has revoked, or any
//! certificate of the CA the site never admitted, could subscribe to the site's `down/**` keys
//! and read the patient images, the state, the participants list and the proctors' chat,
//! which the site only signs or tags. The site therefore encrypts everything it publishes on
//! them with a key of this run of the site ([`RunKey`], random, never on the network in the
//! clear) and gives that key only to the sessions its gate admits: inside each Accept, under a
//! key derived from that session's handshake (`certs::session`). A revoked certificate gets no
//! Accept, so no key.
//!
//! Each kind of publication ([`Purpose`]) has a key of its own derived from the run key
//! (HMAC-SHA256 of the run key over a label: a PRF, RFC 2104 §6), so that the nonce rules of
//! one never meet another's and an envelope of one kind never opens as another:
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | magic `TSGC` |
//! | 4 | version 1 |
//! | 5–16 | nonce, 96 bits |
//! | 17 … | the message encrypted with AES-256-GCM, then its 16-byte tag |
//!
//! The associated data is the magic, the version, the purpose's label and the site's key name
//! (length-prefixed), so an envelope opens only as its kind, in the space of the site that made
//! it. Frames and the observers' signed messages take random nonces (the site's shell draws
//! them): NIST SP 800-38D §8.3 bounds random nonces at 2³² messages per key, about 4.5 years of
//! biplane video at 30 frames/s. The per-session sealed messages take a counter, which the
//! site's gate keeps for the run (§8.2.1's deterministic construction), since core draws no
//! randomness. The envelope is made before the message is signed or tagged, so a console
//! checks that the site sent it before decrypting.

use ring::aead::{Aad, LessSafeKey, Nonce, UnboundKey, AES_256_GCM};

const MAGIC: [u8; 4] = *b"TSGC";
const VERSION: u8 = 1;
/// Bytes of the nonce.
pub const NONCE_LEN: usize = 12;
/// Bytes of the tag.
pub const TAG_LEN: usize = 16;
/// What the envelope adds to a message.
pub const OVERHEAD: usize = 5 + NONCE_LEN + TAG_LEN;

/// This run of the site's key: 32 random bytes. Its `Debug` form never shows them and they are
/// wiped when it is dropped (`zeroize`).
#[derive(Clone, PartialEq, Eq)]
pub struct RunKey(pub [u8; 32]);

impl Drop for RunKey {
    fn drop(&mut self) {
        zeroize::Zeroize::zeroize(&mut self.0);
    }
}

impl zeroize::ZeroizeOnDrop for RunKey {}

impl std::fmt::Debug for RunKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunKey(..)")
    }
}

/// What an envelope carries; each has its own key and label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// A fluoroscopy frame published for the routers (`fluoro::sealed`), random nonce.
    Frame,
    /// A message signed once for every observer (`protocol::signed`), random nonce.
    Signed,
    /// A message sealed per session (`protocol::wire::seal`), the gate's counter as nonce.
    Sealed,
}

impl Purpose {
    fn label(self) -> &'static [u8] {
        match self {
            Purpose::Frame => b"TSG-SECRET-FRAME-1",
            Purpose::Signed => b"TSG-SECRET-SIGNED-1",
            Purpose::Sealed => b"TSG-SECRET-SEALED-1",
        }
    }
}

/// Why an envelope does not open.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SecretError {
    /// Not an envelope (too short, or another magic).
    #[error("not an encrypted message")]
    NotEnvelope,
    /// A version this build does not read.
    #[error("unknown encryption version {0}")]
    Version(u8),
    /// The key, the kind or the site is not the one it was made with, or a byte changed.
    #[error("does not decrypt with this session's key")]
    Decrypt,
}

impl RunKey {
    fn aead(&self, purpose: Purpose) -> LessSafeKey {
        let sub = ring::hmac::sign(
            &ring::hmac::Key::new(ring::hmac::HMAC_SHA256, &self.0),
            purpose.label(),
        );
        // HMAC-SHA256 gives 32 bytes, AES-256's key length: `new` cannot fail on it.
        LessSafeKey::new(
            UnboundKey::new(&AES_256_GCM, sub.as_ref()).expect("a 32-byte AES-256 key"),
        )
    }
}

/// The nonce of the `n`th sealed message of a run: `n` little-endian, then zeros.
pub fn counter_nonce(n: u64) -> [u8; NONCE_LEN] {
    let mut nonce = [0u8; NONCE_LEN];
    nonce[..8].copy_from_slice(&n.to_le_bytes());
    nonce
}

/// What encrypts the messages the site seals per session ([`crate::protocol::wire::seal`]):
/// the run key (its AES key schedule made once, off the per-message path), the site's key name
/// and the counter that gives each message its nonce. One per run, held by the site's control
/// loop; it never hands out a nonce twice.
pub struct Sealer {
    aead: LessSafeKey,
    site: String,
    next: u64,
}

impl std::fmt::Debug for Sealer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sealer")
            .field("site", &self.site)
            .field("next", &self.next)
            .finish_non_exhaustive()
    }
}

impl Sealer {
    /// For the site named `site`, under this run's `key`.
    pub fn new(key: &RunKey, site: &str) -> Self {
        Sealer {
            aead: key.aead(Purpose::Sealed),
            site: site.to_string(),
            next: 0,
        }
    }

    /// `msg` in an envelope of [`Purpose::Sealed`] with the next nonce.
    pub fn encrypt(&mut self, msg: &[u8]) -> Vec<u8> {
        let nonce = counter_nonce(self.next);
        // 2⁶⁴ messages is far beyond any run (at 10 000 a second, 58 million years).
        self.next = self.next.wrapping_add(1);
        seal_with(&self.aead, Purpose::Sealed, &self.site, nonce, msg)
    }

    /// Messages encrypted so far.
    pub fn count(&self) -> u64 {
        self.next
    }
}

fn aad(purpose: Purpose, site: &str) -> Vec<u8> {
    let label = purpose.label();
    let mut a = Vec::with_capacity(10 + label.len() + site.len());
    a.extend_from_slice(&MAGIC);
    a.push(VERSION);
    a.push(label.len() as u8);
    a.extend_from_slice(label);
    a.extend_from_slice(&(site.len() as u32).to_le_bytes());
    a.extend_from_slice(site.as_bytes());
    a
}

/// The envelope of `msg`, of kind `purpose`, for the site named `site`, under `key` with
/// `nonce` (never used twice for one purpose in a run: random, or the gate's counter).
pub fn encrypt(
    key: &RunKey,
    purpose: Purpose,
    site: &str,
    nonce: [u8; NONCE_LEN],
    msg: &[u8],
) -> Vec<u8> {
    seal_with(&key.aead(purpose), purpose, site, nonce, msg)
}

fn seal_with(
    aead: &LessSafeKey,
    purpose: Purpose,
    site: &str,
    nonce: [u8; NONCE_LEN],
    msg: &[u8],
) -> Vec<u8> {
    let mut b = Vec::with_capacity(OVERHEAD + msg.len());
    b.extend_from_slice(&MAGIC);
    b.push(VERSION);
    b.extend_from_slice(&nonce);
    b.extend_from_slice(msg);
    // Sealing fails only past AES-GCM's 64 GiB per message, far above anything published.
    let tag = aead
        .seal_in_place_separate_tag(
            Nonce::assume_unique_for_key(nonce),
            Aad::from(aad(purpose, site)),
            &mut b[5 + NONCE_LEN..],
        )
        .expect("a message far below AES-GCM's limit");
    b.extend_from_slice(tag.as_ref());
    b
}

/// The message inside an envelope of kind `purpose` for the site named `site`, if it opens
/// with `key`.
pub fn decrypt(
    key: &RunKey,
    purpose: Purpose,
    site: &str,
    bytes: &[u8],
) -> Result<Vec<u8>, SecretError> {
    if bytes.len() < OVERHEAD || bytes[0..4] != MAGIC {
        return Err(SecretError::NotEnvelope);
    }
    if bytes[4] != VERSION {
        return Err(SecretError::Version(bytes[4]));
    }
    let mut nonce = [0u8; NONCE_LEN];
    nonce.copy_from_slice(&bytes[5..5 + NONCE_LEN]);
    let mut body = bytes[5 + NONCE_LEN..].to_vec();
    let len = key
        .aead(purpose)
        .open_in_place(
            Nonce::assume_unique_for_key(nonce),
            Aad::from(aad(purpose, site)),
            &mut body,
        )
        .map_err(|_| SecretError::Decrypt)?
        .len();
    body.truncate(len);
    Ok(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_opens_with_its_key_as_its_kind_in_its_site_and_nowhere_else() {
        let key = RunKey([3; 32]);
        let msg = vec![9u8; 4000];
        let b = encrypt(&key, Purpose::Frame, "site-a.example", [1; 12], &msg);
        assert_eq!(b.len(), msg.len() + OVERHEAD);
        // Not a byte of the message in the clear.
        assert!(!b.windows(64).any(|w| w == &msg[..64]));
        assert_eq!(
            decrypt(&key, Purpose::Frame, "site-a.example", &b).unwrap(),
            msg
        );
        let refused = |k: &RunKey, p: Purpose, site: &str, b: &[u8]| decrypt(k, p, site, b);
        assert_eq!(
            refused(&RunKey([4; 32]), Purpose::Frame, "site-a.example", &b),
            Err(SecretError::Decrypt)
        );
        assert_eq!(
            refused(&key, Purpose::Frame, "site-b.example", &b),
            Err(SecretError::Decrypt)
        );
        // A frame's envelope is not a signed or a sealed message's.
        for other in [Purpose::Signed, Purpose::Sealed] {
            assert_eq!(
                refused(&key, other, "site-a.example", &b),
                Err(SecretError::Decrypt)
            );
        }
        for i in [5, 5 + NONCE_LEN, b.len() / 2, b.len() - 1] {
            let mut t = b.clone();
            t[i] ^= 1;
            assert_eq!(
                refused(&key, Purpose::Frame, "site-a.example", &t),
                Err(SecretError::Decrypt),
                "byte {i}"
            );
        }
        // Another nonce, another envelope; the counter's nonces are distinct.
        assert_ne!(
            encrypt(&key, Purpose::Frame, "site-a.example", [2; 12], &msg),
            b
        );
        assert_ne!(counter_nonce(1), counter_nonce(2));
        assert_eq!(counter_nonce(1)[..8], 1u64.to_le_bytes());
    }

    #[test]
    fn the_sealer_counts_its_nonces_and_opens_as_a_sealed_message() {
        let key = RunKey([3; 32]);
        let mut s = Sealer::new(&key, "s");
        let (a, b) = (s.encrypt(b"one"), s.encrypt(b"one"));
        assert_eq!(s.count(), 2);
        assert_eq!(
            a,
            encrypt(&key, Purpose::Sealed, "s", counter_nonce(0), b"one")
        );
        assert_ne!(a, b, "each message its own nonce");
        assert_eq!(decrypt(&key, Purpose::Sealed, "s", &b).unwrap(), b"one");
        assert_eq!(
            decrypt(&key, Purpose::Signed, "s", &b),
            Err(SecretError::Decrypt)
        );
    }

    #[test]
    fn what_is_not_an_envelope_is_refused_without_panicking() {
        let key = RunKey([3; 32]);
        let p = Purpose::Sealed;
        let b = encrypt(&key, p, "s", [0; 12], b"state");
        assert_eq!(decrypt(&key, p, "s", &[]), Err(SecretError::NotEnvelope));
        assert_eq!(
            decrypt(&key, p, "s", &b[..OVERHEAD - 1]),
            Err(SecretError::NotEnvelope)
        );
        // A frame message in the clear (what the direct link carries) is not an envelope.
        assert_eq!(
            decrypt(&key, p, "s", &[b"TSGF".as_slice(), &[0; 60]].concat()),
            Err(SecretError::NotEnvelope)
        );
        let mut v = b.clone();
        v[4] = 2;
        assert_eq!(decrypt(&key, p, "s", &v), Err(SecretError::Version(2)));
        // An empty message still has its tag.
        let e = encrypt(&key, p, "s", [0; 12], b"");
        assert_eq!(e.len(), OVERHEAD);
        assert_eq!(decrypt(&key, p, "s", &e).unwrap(), b"");
        assert_eq!(format!("{key:?}"), "RunKey(..)");
    }
}
