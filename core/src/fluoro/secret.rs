//! Frames through the routers are for the sessions the site admitted (issue #13), not for
//! whoever a router lets subscribe.
//!
//! A router checks a console's certificate against the CA and its role's common name, nothing
//! more: zenoh's TLS knows no revocation list, and a router is trusted with nothing anyway
//! (docs/security.md). So an observer certificate the site has revoked, or any certificate of
//! the CA the site never admitted, could subscribe to the site's `fluoro` key there and read
//! patient images, which [`super::sealed`] only signs. The site therefore encrypts every frame
//! it publishes for the routers with a key of this run of the site ([`FrameKey`], random, never
//! on the network in the clear) and gives that key only to the sessions its gate admits: inside
//! each Accept, under a key derived from that session's handshake (`certs::session`). A revoked
//! certificate gets no Accept, so no key.
//!
//! The signed message ([`super::sealed::seal`]) is then this envelope, not the frame message:
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | magic `TSGC` |
//! | 4 | version 1 |
//! | 5–16 | nonce, 96 bits, random per frame (the caller's) |
//! | 17 … | the frame message encrypted with AES-256-GCM, then its 16-byte tag |
//!
//! The associated data is the magic, the version and the site's key name (length-prefixed), so
//! a frame opens only in the space of the site that encrypted it. The site signs the envelope,
//! so a console checks the signature first and decrypts only what the site sent. Random nonces
//! under one key are safe for far more frames than a run has: NIST SP 800-38D §8.3 bounds them
//! at 2³² invocations per key (about 4.5 years of biplane video at 30 frames/s).

use ring::aead::{Aad, LessSafeKey, Nonce, UnboundKey, AES_256_GCM};

use super::FrameError;

const MAGIC: [u8; 4] = *b"TSGC";
const VERSION: u8 = 1;
/// Bytes of the nonce.
pub const NONCE_LEN: usize = 12;
/// Bytes of the tag.
pub const TAG_LEN: usize = 16;
/// What the envelope adds to a frame message.
pub const OVERHEAD: usize = 5 + NONCE_LEN + TAG_LEN;

/// The key this run of the site encrypts its routed frames with: 32 random bytes. Its `Debug`
/// form never shows them and they are wiped when it is dropped (`zeroize`).
#[derive(Clone, PartialEq, Eq)]
pub struct FrameKey(pub [u8; 32]);

impl Drop for FrameKey {
    fn drop(&mut self) {
        zeroize::Zeroize::zeroize(&mut self.0);
    }
}

impl zeroize::ZeroizeOnDrop for FrameKey {}

impl std::fmt::Debug for FrameKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FrameKey(..)")
    }
}

impl FrameKey {
    fn aead(&self) -> LessSafeKey {
        // 32 bytes is AES-256's key length: `new` cannot fail on it.
        LessSafeKey::new(UnboundKey::new(&AES_256_GCM, &self.0).expect("a 32-byte AES-256 key"))
    }
}

fn aad(site: &str) -> Vec<u8> {
    let mut a = Vec::with_capacity(9 + site.len());
    a.extend_from_slice(&MAGIC);
    a.push(VERSION);
    a.extend_from_slice(&(site.len() as u32).to_le_bytes());
    a.extend_from_slice(site.as_bytes());
    a
}

/// The envelope of `msg` for the site named `site`, under `key` with `nonce` (fresh per frame:
/// the site draws it at random).
pub fn encrypt(key: &FrameKey, site: &str, nonce: [u8; NONCE_LEN], msg: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(OVERHEAD + msg.len());
    b.extend_from_slice(&MAGIC);
    b.push(VERSION);
    b.extend_from_slice(&nonce);
    let mut body = msg.to_vec();
    // Sealing fails only past AES-GCM's 64 GiB per message, far above a frame (1–4 MiB).
    let tag = key
        .aead()
        .seal_in_place_separate_tag(
            Nonce::assume_unique_for_key(nonce),
            Aad::from(aad(site)),
            &mut body,
        )
        .expect("a frame is far below AES-GCM's message limit");
    b.extend_from_slice(&body);
    b.extend_from_slice(tag.as_ref());
    b
}

/// The frame message inside an envelope for the site named `site`, if it opens with `key`:
/// [`FrameError::Cipher`] for anything that is not an envelope,
/// [`FrameError::Version`] for another version, [`FrameError::Decrypt`] when the key or the
/// site is not the one it was made with or a byte changed.
pub fn decrypt(key: &FrameKey, site: &str, bytes: &[u8]) -> Result<Vec<u8>, FrameError> {
    if bytes.len() < OVERHEAD || bytes[0..4] != MAGIC {
        return Err(FrameError::Cipher);
    }
    if bytes[4] != VERSION {
        return Err(FrameError::Version(bytes[4]));
    }
    let mut nonce = [0u8; NONCE_LEN];
    nonce.copy_from_slice(&bytes[5..5 + NONCE_LEN]);
    let mut body = bytes[5 + NONCE_LEN..].to_vec();
    let len = key
        .aead()
        .open_in_place(
            Nonce::assume_unique_for_key(nonce),
            Aad::from(aad(site)),
            &mut body,
        )
        .map_err(|_| FrameError::Decrypt)?
        .len();
    body.truncate(len);
    Ok(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_opens_with_its_key_in_its_site_and_nowhere_else() {
        let key = FrameKey([3; 32]);
        let msg = vec![9u8; 4000];
        let b = encrypt(&key, "site-a.example", [1; 12], &msg);
        assert_eq!(b.len(), msg.len() + OVERHEAD);
        // Not a byte of the frame in the clear.
        assert!(!b.windows(64).any(|w| w == &msg[..64]));
        assert_eq!(decrypt(&key, "site-a.example", &b).unwrap(), msg);
        assert_eq!(
            decrypt(&FrameKey([4; 32]), "site-a.example", &b),
            Err(FrameError::Decrypt)
        );
        assert_eq!(
            decrypt(&key, "site-b.example", &b),
            Err(FrameError::Decrypt)
        );
        for i in [5, 5 + NONCE_LEN, b.len() / 2, b.len() - 1] {
            let mut t = b.clone();
            t[i] ^= 1;
            assert_eq!(
                decrypt(&key, "site-a.example", &t),
                Err(FrameError::Decrypt),
                "byte {i}"
            );
        }
        // Another nonce, another envelope.
        assert_ne!(encrypt(&key, "site-a.example", [2; 12], &msg), b);
    }

    #[test]
    fn what_is_not_an_envelope_is_refused_without_panicking() {
        let key = FrameKey([3; 32]);
        let b = encrypt(&key, "s", [0; 12], b"frame");
        assert_eq!(decrypt(&key, "s", &[]), Err(FrameError::Cipher));
        assert_eq!(
            decrypt(&key, "s", &b[..OVERHEAD - 1]),
            Err(FrameError::Cipher)
        );
        // A frame message in the clear (what the direct link carries) is not an envelope.
        assert_eq!(
            decrypt(&key, "s", &[b"TSGF".as_slice(), &[0; 60]].concat()),
            Err(FrameError::Cipher)
        );
        let mut v = b.clone();
        v[4] = 2;
        assert_eq!(decrypt(&key, "s", &v), Err(FrameError::Version(2)));
        // An empty message still has its tag.
        let e = encrypt(&key, "s", [0; 12], b"");
        assert_eq!(e.len(), OVERHEAD);
        assert_eq!(decrypt(&key, "s", &e).unwrap(), b"");
        assert_eq!(format!("{key:?}"), "FrameKey(..)");
    }
}
