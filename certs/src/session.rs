//! The end-to-end session handshake, so that commands are authenticated by the operator's
//! certificate and not only per transport hop (a zenoh router may sit between the gateways).
//!
//! ```text
//! remote → site  Hello  { n_c, E_c, cert_c, sig_c = ECDSA_c("TSG-HELLO-1" | n_c | E_c) }
//! site → remote  Accept { id, n_c, n_s, E_s, cert_s,
//!                         sig_s = ECDSA_s("TSG-ACCEPT-1" | id | n_c | n_s | E_c | E_s) }
//! key = HKDF-SHA256(salt = n_c | n_s, IKM = X25519(E_c, E_s), info = "TSG-SESSION-1" | id)
//! ```
//!
//! Each side checks the other's certificate against the CA and its role ([`verify_peer`]) and
//! the signature with the certificate's key. The 32-byte key authenticates every later
//! remote → site message with HMAC-SHA256 (`gateway_core::protocol::wire`). A replayed Hello
//! gets a fresh `n_s` and `E_s`; without the ephemeral private key the replayer cannot derive the
//! session key, so its commands fail authentication. Ephemeral keys give forward secrecy.

use ring::agreement::{self, EphemeralPrivateKey, UnparsedPublicKey, X25519};
use ring::hkdf;
use ring::rand::{SecureRandom, SystemRandom};
use ring::signature::{
    self, EcdsaKeyPair, KeyPair, ECDSA_P256_SHA256_ASN1, ECDSA_P256_SHA256_ASN1_SIGNING,
};

use gateway_core::gate::SessionKey;
use gateway_core::protocol::wire::{Accept, Hello};
use gateway_core::protocol::SessionId;

use crate::identity::{verify_peer, PeerIdentity, Usage};
use crate::pki::Identity;
use crate::{CertError, Role};

const HELLO_LABEL: &[u8] = b"TSG-HELLO-1";
const ACCEPT_LABEL: &[u8] = b"TSG-ACCEPT-1";
const KEY_LABEL: &[u8] = b"TSG-SESSION-1";

/// A loaded signing identity: certificate DER and ECDSA key.
pub struct Signer {
    cert_der: Vec<u8>,
    key: EcdsaKeyPair,
    rng: SystemRandom,
}

impl Signer {
    /// From a PEM identity.
    pub fn new(identity: &Identity) -> Result<Self, CertError> {
        let rng = SystemRandom::new();
        let key = EcdsaKeyPair::from_pkcs8(
            &ECDSA_P256_SHA256_ASN1_SIGNING,
            &identity.key_der()?,
            &rng,
        )
        .map_err(|_| CertError::Parse("private key is not an ECDSA P-256 PKCS#8 key".into()))?;
        Ok(Self {
            cert_der: identity.cert_der()?,
            key,
            rng,
        })
    }

    fn sign(&self, parts: &[&[u8]]) -> Result<Vec<u8>, CertError> {
        let msg = parts.concat();
        self.key
            .sign(&self.rng, &msg)
            .map(|s| s.as_ref().to_vec())
            .map_err(|_| CertError::Handshake("signing failed"))
    }

    /// The public key (uncompressed point).
    pub fn public_key(&self) -> &[u8] {
        self.key.public_key().as_ref()
    }

    /// The certificate (DER).
    pub fn cert_der(&self) -> &[u8] {
        &self.cert_der
    }

    /// Sign a recording checkpoint (ECDSA P-256 SHA-256, ASN.1 DER). The message already carries
    /// the recording's own domain label (`gateway_core::record`), distinct from the handshake's.
    pub fn sign_record(&self, msg: &[u8]) -> Result<Vec<u8>, CertError> {
        self.sign(&[msg])
    }
}

fn verify_signature(public_key: &[u8], parts: &[&[u8]], signature: &[u8]) -> Result<(), CertError> {
    signature::UnparsedPublicKey::new(&ECDSA_P256_SHA256_ASN1, public_key)
        .verify(&parts.concat(), signature)
        .map_err(|_| CertError::Handshake("bad signature"))
}

fn random<const N: usize>(rng: &SystemRandom) -> Result<[u8; N], CertError> {
    let mut out = [0u8; N];
    rng.fill(&mut out)
        .map_err(|_| CertError::Handshake("no randomness"))?;
    Ok(out)
}

fn ephemeral(rng: &SystemRandom) -> Result<(EphemeralPrivateKey, [u8; 32]), CertError> {
    let private = EphemeralPrivateKey::generate(&X25519, rng)
        .map_err(|_| CertError::Handshake("key generation"))?;
    let public = private
        .compute_public_key()
        .map_err(|_| CertError::Handshake("key generation"))?;
    let mut out = [0u8; 32];
    out.copy_from_slice(public.as_ref());
    Ok((private, out))
}

struct Len32;
impl hkdf::KeyType for Len32 {
    fn len(&self) -> usize {
        32
    }
}

fn derive(
    private: EphemeralPrivateKey,
    peer_public: &[u8; 32],
    client_nonce: &[u8; 32],
    server_nonce: &[u8; 32],
    session: SessionId,
) -> Result<SessionKey, CertError> {
    let salt = hkdf::Salt::new(
        hkdf::HKDF_SHA256,
        &[client_nonce.as_slice(), server_nonce.as_slice()].concat(),
    );
    let info = [KEY_LABEL, &session.0.to_le_bytes()].concat();
    agreement::agree_ephemeral(
        private,
        &UnparsedPublicKey::new(&X25519, peer_public),
        |shared| {
            let prk = salt.extract(shared);
            let info_parts = [info.as_slice()];
            let okm = prk
                .expand(&info_parts, Len32)
                .map_err(|_| CertError::Handshake("key derivation"))?;
            let mut key = [0u8; 32];
            okm.fill(&mut key)
                .map_err(|_| CertError::Handshake("key derivation"))?;
            Ok(SessionKey(key))
        },
    )
    .map_err(|_| CertError::Handshake("key agreement"))?
}

/// The remote's half-finished handshake.
pub struct ClientHandshake {
    private: EphemeralPrivateKey,
    client_nonce: [u8; 32],
    ephemeral_public: [u8; 32],
}

/// A session both ends agree on.
pub struct Established {
    /// The session id.
    pub session: SessionId,
    /// The HMAC key for remote → site messages (`key.hmac()` for ring).
    pub key: SessionKey,
    /// The verified peer.
    pub peer: PeerIdentity,
}

impl ClientHandshake {
    /// Start: a Hello signed with the remote's identity.
    pub fn start(signer: &Signer) -> Result<(Self, Hello), CertError> {
        let client_nonce = random::<32>(&signer.rng)?;
        let (private, ephemeral_public) = ephemeral(&signer.rng)?;
        let signature = signer.sign(&[HELLO_LABEL, &client_nonce, &ephemeral_public])?;
        Ok((
            Self {
                private,
                client_nonce,
                ephemeral_public,
            },
            Hello {
                client_nonce,
                ephemeral_public,
                certificate: signer.cert_der.clone(),
                signature,
            },
        ))
    }

    /// Finish with the site's Accept: its certificate must be the CA's and have the site role.
    pub fn finish(
        self,
        accept: &Accept,
        ca_der: &[u8],
        now_secs: i64,
    ) -> Result<Established, CertError> {
        if accept.client_nonce != self.client_nonce {
            return Err(CertError::Handshake("accept is for another hello"));
        }
        let peer = verify_peer(&accept.certificate, ca_der, now_secs, Usage::Server)?;
        if peer.role != Role::Site {
            return Err(CertError::Handshake("the peer is not a site"));
        }
        verify_signature(
            &peer.public_key,
            &[
                ACCEPT_LABEL,
                &accept.session.0.to_le_bytes(),
                &accept.client_nonce,
                &accept.server_nonce,
                &self.ephemeral_public,
                &accept.ephemeral_public,
            ],
            &accept.signature,
        )?;
        let key = derive(
            self.private,
            &accept.ephemeral_public,
            &self.client_nonce,
            &accept.server_nonce,
            accept.session,
        )?;
        Ok(Established {
            session: accept.session,
            key,
            peer,
        })
    }
}

/// The site's side: verify a Hello and answer it with a fresh session.
pub fn accept(
    signer: &Signer,
    hello: &Hello,
    ca_der: &[u8],
    now_secs: i64,
    session: SessionId,
) -> Result<(Accept, Established), CertError> {
    let peer = verify_peer(&hello.certificate, ca_der, now_secs, Usage::Client)?;
    verify_signature(
        &peer.public_key,
        &[HELLO_LABEL, &hello.client_nonce, &hello.ephemeral_public],
        &hello.signature,
    )?;
    let server_nonce = random::<32>(&signer.rng)?;
    let (private, ephemeral_public) = ephemeral(&signer.rng)?;
    let signature = signer.sign(&[
        ACCEPT_LABEL,
        &session.0.to_le_bytes(),
        &hello.client_nonce,
        &server_nonce,
        &hello.ephemeral_public,
        &ephemeral_public,
    ])?;
    let key = derive(
        private,
        &hello.ephemeral_public,
        &hello.client_nonce,
        &server_nonce,
        session,
    )?;
    Ok((
        Accept {
            session,
            client_nonce: hello.client_nonce,
            server_nonce,
            ephemeral_public,
            certificate: signer.cert_der.clone(),
            signature,
        },
        Established { session, key, peer },
    ))
}

/// A fresh random session id.
pub fn new_session_id() -> Result<SessionId, CertError> {
    Ok(SessionId(u64::from_le_bytes(random::<8>(
        &SystemRandom::new(),
    )?)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identity::unix_now;
    use crate::pki::Pki;
    use ring::hmac;

    #[test]
    fn both_ends_derive_the_same_key_and_forgeries_fail() {
        let pki = Pki::create("CA", 5).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let site = Signer::new(&pki.issue(Role::Site, 5, &[]).unwrap()).unwrap();
        let op = Signer::new(&pki.issue(Role::Operator, 5, &[]).unwrap()).unwrap();
        let (client, hello) = ClientHandshake::start(&op).unwrap();
        let (acc, at_site) = accept(&site, &hello, &ca, unix_now(), SessionId(77)).unwrap();
        assert_eq!(at_site.peer.role, Role::Operator);
        let at_remote = client.finish(&acc, &ca, unix_now()).unwrap();
        assert_eq!(at_remote.session, SessionId(77));
        let tag = hmac::sign(&at_remote.key.hmac(), b"command");
        hmac::verify(&at_site.key.hmac(), b"command", tag.as_ref()).unwrap();

        // A Hello whose signature does not match its certificate is refused.
        let mut forged = hello.clone();
        forged.ephemeral_public[0] ^= 1;
        assert!(accept(&site, &forged, &ca, unix_now(), SessionId(1)).is_err());
        // A replayed Hello gets a new session whose key the replayer cannot know.
        let (_, replayed) = accept(&site, &hello, &ca, unix_now(), SessionId(78)).unwrap();
        assert!(hmac::verify(&replayed.key.hmac(), b"command", tag.as_ref()).is_err());
        // An operator cannot pose as the site.
        let (client2, hello2) = ClientHandshake::start(&op).unwrap();
        let (fake, _) = accept(&op, &hello2, &ca, unix_now(), SessionId(2)).unwrap();
        assert!(client2.finish(&fake, &ca, unix_now()).is_err());
    }
}
