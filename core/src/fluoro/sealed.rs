//! Frames published once for every console through the routers (issue #18), signed by the site.
//!
//! On the direct video link a frame needs no signature of its own: the QUIC connection is
//! mutual TLS with the site's certificate. Through a router it is one zenoh publication on the
//! site's key space (`tsg/<site>/down/fluoro`) that the router copies to every subscribed
//! console, so the router, which is trusted with nothing (docs/security.md), could otherwise
//! paint whatever it likes on a proctor's screen. The site therefore signs each frame with the
//! key of its certificate (ECDSA P-256, SHA-256: the handshake's key) and the console checks it
//! with the public key of the certificate whose Accept it verified:
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | magic `TSGS` |
//! | 4 | version 1 |
//! | 5 | signature length `n` (at most [`MAX_SIGNATURE_LEN`]) |
//! | 6 … 6+n | ECDSA P-256 SHA-256 signature, ASN.1 DER, over [`digest`] |
//! | 6+n … | the frame message ([`super::FrameHeader::encode`]) |
//!
//! The digest covers a domain label, the site's key name and the whole frame message, so a
//! frame signed for one site is refused in another's space. A signature says who made the
//! frame, not when: a router could replay a frame of an earlier run of the site. The frame's
//! `stream` (random per run of the site's relay) is therefore named in the site's scene, which
//! is sealed per session, and a console shows only frames of that stream ([`Binding`]); within
//! a stream the latest-wins rule refuses anything not newer than what was shown.

use ring::digest::{Context, SHA256};
use ring::signature::{UnparsedPublicKey, ECDSA_P256_SHA256_ASN1};

use super::FrameError;

const MAGIC: [u8; 4] = *b"TSGS";
const VERSION: u8 = 1;
const LABEL: &[u8] = b"TSG-FRAME-1";
/// Longest ASN.1 DER ECDSA P-256 signature (two 33-byte integers and their framing).
pub const MAX_SIGNATURE_LEN: usize = 72;

/// What the site signs: SHA-256 over the label, the key name (length-prefixed) and the frame
/// message.
pub fn digest(site: &str, msg: &[u8]) -> [u8; 32] {
    digest_with(LABEL, site, msg)
}

/// SHA-256 over `label`, the key name (length-prefixed) and `msg`: a signature over it is good
/// for one kind of message (the label) of one site.
pub fn digest_with(label: &[u8], site: &str, msg: &[u8]) -> [u8; 32] {
    let mut c = Context::new(&SHA256);
    c.update(label);
    c.update(&(site.len() as u32).to_le_bytes());
    c.update(site.as_bytes());
    c.update(msg);
    let mut out = [0u8; 32];
    out.copy_from_slice(c.finish().as_ref());
    out
}

/// The sealed message: prefix, signature, then the frame message.
pub fn seal(signature: &[u8], msg: &[u8]) -> Result<Vec<u8>, FrameError> {
    seal_with(MAGIC, signature, msg)
}

/// [`seal`] with another magic: the same layout for another kind of signed message
/// (`protocol::signed`).
pub fn seal_with(magic: [u8; 4], signature: &[u8], msg: &[u8]) -> Result<Vec<u8>, FrameError> {
    if signature.is_empty() || signature.len() > MAX_SIGNATURE_LEN {
        return Err(FrameError::Seal);
    }
    let mut b = Vec::with_capacity(6 + signature.len() + msg.len());
    b.extend_from_slice(&magic);
    b.push(VERSION);
    b.push(signature.len() as u8);
    b.extend_from_slice(signature);
    b.extend_from_slice(msg);
    Ok(b)
}

/// Check a sealed message from the site named `site` whose certificate's public key is
/// `public_key` (uncompressed point); the frame message inside if the signature holds.
pub fn open<'a>(bytes: &'a [u8], site: &str, public_key: &[u8]) -> Result<&'a [u8], FrameError> {
    open_with(MAGIC, LABEL, bytes, site, public_key)
}

/// [`open`] for a message sealed with [`seal_with`] under `magic`, signed over
/// [`digest_with`]`(label, …)`.
pub fn open_with<'a>(
    magic: [u8; 4],
    label: &[u8],
    bytes: &'a [u8],
    site: &str,
    public_key: &[u8],
) -> Result<&'a [u8], FrameError> {
    if bytes.len() < 6 || bytes[0..4] != magic {
        return Err(FrameError::Seal);
    }
    if bytes[4] != VERSION {
        return Err(FrameError::Version(bytes[4]));
    }
    let n = usize::from(bytes[5]);
    if n == 0 || n > MAX_SIGNATURE_LEN || bytes.len() < 6 + n {
        return Err(FrameError::Seal);
    }
    let (signature, msg) = bytes[6..].split_at(n);
    UnparsedPublicKey::new(&ECDSA_P256_SHA256_ASN1, public_key)
        .verify(&digest_with(label, site, msg), signature)
        .map_err(|_| FrameError::Signature)?;
    Ok(msg)
}

/// Which stream of frames a console shows from the routers: the one the site's latest authentic
/// scene names. Until a scene has named one, nothing is shown.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Binding {
    stream: Option<u64>,
}

impl Binding {
    /// The site's scene named `stream` (None: its relay is off).
    pub fn on_scene(&mut self, stream: Option<u64>) {
        self.stream = stream;
    }

    /// Whether a frame of `stream` may be shown.
    pub fn check(&self, stream: u64) -> Result<(), FrameError> {
        match self.stream {
            Some(s) if s == stream => Ok(()),
            _ => Err(FrameError::Unbound),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use ring::rand::SystemRandom;
    use ring::signature::{EcdsaKeyPair, KeyPair, ECDSA_P256_SHA256_ASN1_SIGNING};

    /// A fresh P-256 key (for this module's tests and `protocol::signed`'s).
    pub(crate) fn key() -> EcdsaKeyPair {
        let rng = SystemRandom::new();
        let pkcs8 = EcdsaKeyPair::generate_pkcs8(&ECDSA_P256_SHA256_ASN1_SIGNING, &rng).unwrap();
        EcdsaKeyPair::from_pkcs8(&ECDSA_P256_SHA256_ASN1_SIGNING, pkcs8.as_ref(), &rng).unwrap()
    }

    fn sealed(k: &EcdsaKeyPair, site: &str, msg: &[u8]) -> Vec<u8> {
        let sig = k.sign(&SystemRandom::new(), &digest(site, msg)).unwrap();
        seal(sig.as_ref(), msg).unwrap()
    }

    #[test]
    fn a_frame_signed_by_the_site_opens_with_its_key_and_nothing_else_does() {
        let (site, other) = (key(), key());
        let msg = vec![7u8; 5000];
        let b = sealed(&site, "site-a.example", &msg);
        let pk = site.public_key().as_ref();
        assert_eq!(open(&b, "site-a.example", pk).unwrap(), &msg[..]);
        // Another site's key, or this site's frame presented in another site's space.
        assert_eq!(
            open(&b, "site-a.example", other.public_key().as_ref()),
            Err(FrameError::Signature)
        );
        assert_eq!(open(&b, "site-b.example", pk), Err(FrameError::Signature));
        // One bit changed anywhere in the frame.
        for i in [6 + usize::from(b[5]), b.len() / 2, b.len() - 1] {
            let mut t = b.clone();
            t[i] ^= 1;
            assert_eq!(
                open(&t, "site-a.example", pk),
                Err(FrameError::Signature),
                "byte {i}"
            );
        }
    }

    #[test]
    fn malformed_seals_are_refused_without_panicking() {
        let site = key();
        let pk = site.public_key().as_ref();
        let b = sealed(&site, "s", b"frame");
        assert_eq!(open(&[], "s", pk), Err(FrameError::Seal));
        assert_eq!(open(&b[..5], "s", pk), Err(FrameError::Seal));
        assert_eq!(
            open(&b[..6 + usize::from(b[5]) - 1], "s", pk),
            Err(FrameError::Seal)
        );
        let mut v = b.clone();
        v[4] = 2;
        assert_eq!(open(&v, "s", pk), Err(FrameError::Version(2)));
        let mut z = b.clone();
        z[5] = 0;
        assert_eq!(open(&z, "s", pk), Err(FrameError::Seal));
        let mut long = b.clone();
        long[5] = 200;
        assert_eq!(open(&long, "s", pk), Err(FrameError::Seal));
        // An unsealed frame message (what the direct link carries) is not a sealed one.
        assert_eq!(open(b"TSGF....", "s", pk), Err(FrameError::Seal));
        assert_eq!(seal(&[], b"x"), Err(FrameError::Seal));
        assert_eq!(seal(&[1; 73], b"x"), Err(FrameError::Seal));
    }

    #[test]
    fn only_the_stream_the_sealed_scene_names_is_shown() {
        let mut b = Binding::default();
        assert_eq!(b.check(5), Err(FrameError::Unbound));
        b.on_scene(Some(5));
        assert_eq!(b.check(5), Ok(()));
        assert_eq!(b.check(6), Err(FrameError::Unbound));
        // The site restarted its relay: the old stream is no longer shown.
        b.on_scene(Some(6));
        assert_eq!(b.check(5), Err(FrameError::Unbound));
        b.on_scene(None);
        assert_eq!(b.check(6), Err(FrameError::Unbound));
    }
}
