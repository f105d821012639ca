//! The end-to-end session handshake, so that commands are authenticated by the operator's
//! certificate and not only per transport hop (a zenoh router may sit between the gateways).
//!
//! ```text
//! remote → site  Hello  { t_c, n_c, E_c, cert_c, sig_c = ECDSA_c(h_c) }
//!                h_c = SHA-256("TSG-HELLO-3" | t_c | n_c | E_c | SHA-256(cert_c) | len | site)
//! site → remote  Accept { id, σ, t_s, n_c, n_s, E_s, cert_s, sig_s = ECDSA_s(h_s) }
//!                h_s = SHA-256("TSG-ACCEPT-5" | h_c | id | σ | t_s | n_s | E_s | SHA-256(cert_s))
//! k_up   = HKDF-SHA256(salt = h_s, IKM = X25519(E_c, E_s), info = "TSG-UP-3" | id)
//! k_down = HKDF-SHA256(salt = h_s, IKM = X25519(E_c, E_s), info = "TSG-DOWN-3" | id)
//! k_box  = HKDF-SHA256(salt = h_s, IKM = X25519(E_c, E_s), info = "TSG-RUN-KEY-1" | id)
//! Accept.run_key = AES-256-GCM(k_box, nonce = 0, aad = h_s, K_r)
//! ```
//!
//! Each signature covers a hash of the transcript so far, the way TLS 1.3's CertificateVerify
//! does (RFC 8446 §4.4.3), with its own label (so neither can stand for the other or for a
//! recording's checkpoint). The remote signs its time `t_c` (Unix ms), its nonce, its ephemeral
//! key and its certificate; the site signs all of that (as `h_c`) with its own nonce, ephemeral
//! key and certificate and the session id. So:
//! - an Accept answers exactly one Hello from exactly one certificate: another certificate
//!   holder who re-signs an operator's nonce and key gets an Accept the operator refuses (the
//!   unknown-key-share of version 1, where the Accept did not cover the client's certificate);
//! - a replayed Hello is refused by the site's gate, by its time and its digest `h_c`
//!   (`gateway_core::gate::freshness`); even if it were not, the replayer lacks E_c's private
//!   key and cannot derive the session's keys;
//! - the two directions have their own keys. `k_up` authenticates every remote → site message
//!   with HMAC-SHA256 (`gateway_core::protocol::wire`); `k_down` seals every site → remote
//!   message after the handshake (state, probes: `wire::seal`), so a console believes only
//!   what the site sent for its session;
//! - `K_r`, the key this run of the site encrypts everything it publishes on `down/**` with
//!   (frames, state, participants, chat: `gateway_core::secret`), reaches only the sessions the site admits: it travels
//!   in the Accept encrypted under `k_box`, which only the two ends of this handshake derive
//!   (a key used once, so the zero nonce is safe). The signature cannot cover it (`k_box`
//!   comes from `h_s`), but AES-GCM's tag under `k_box`, with `h_s` as associated data, binds
//!   it to this transcript: whoever alters it or moves it to another Accept is refused;
//! - `σ`, the stream of what the site signs once for every observer in this run
//!   (`gateway_core::protocol::signed`), is bound to the session: an observer believes only
//!   signed messages of its Accept's stream, so a router cannot replay another run's;
//! - `t_s`, the site's time when it signed (its own clock, ns since it started), answers the
//!   console's fresh nonce, so the console knows how far the site's clock had run at the
//!   least and refuses any later message of the site that is too old to show as live
//!   (`gateway_core::protocol::site_clock`: one a router held back, or replayed from earlier
//!   in the same run).
//!
//! Each side checks the other's certificate against the CA and its role ([`verify_peer`]) and
//! the signature with the certificate's key. Ephemeral keys give forward secrecy.

use ring::aead;
use ring::agreement::{self, EphemeralPrivateKey, UnparsedPublicKey, X25519};
use ring::digest::{digest, SHA256};
use ring::hkdf;
use ring::rand::{SecureRandom, SystemRandom};
use ring::signature::{
    self, EcdsaKeyPair, KeyPair, ECDSA_P256_SHA256_ASN1, ECDSA_P256_SHA256_ASN1_SIGNING,
};

use gateway_core::gate::{Digest, SessionKey};
use gateway_core::protocol::site_to_remote::RUN_KEY_BOX_LEN;
use gateway_core::protocol::wire::{Accept, Hello};
use gateway_core::protocol::SessionId;
use gateway_core::secret::RunKey;

use crate::identity::{verify_peer, PeerIdentity, Usage};
use crate::pki::Identity;
use crate::{CertError, Role};

const HELLO_LABEL: &[u8] = b"TSG-HELLO-3";
const ACCEPT_LABEL: &[u8] = b"TSG-ACCEPT-5";
const UP_LABEL: &[u8] = b"TSG-UP-3";
const DOWN_LABEL: &[u8] = b"TSG-DOWN-3";
const BOX_LABEL: &[u8] = b"TSG-RUN-KEY-1";

/// A loaded signing identity: certificate DER and ECDSA key.
pub struct Signer {
    cert_der: Vec<u8>,
    /// The network names in the certificate (DNS names and IP addresses as text): the names a
    /// Hello may give for this site.
    names: Vec<String>,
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
        let cert_der = identity.cert_der()?;
        Ok(Self {
            names: crate::identity::network_names(&cert_der)?,
            cert_der,
            key,
            rng,
        })
    }

    /// The network names in this identity's certificate.
    pub fn names(&self) -> &[String] {
        &self.names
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

    /// Sign a frame published through the routers: its digest, which carries the frame's own
    /// domain label (`gateway_core::fluoro::sealed::digest`).
    pub fn sign_digest(&self, digest: &[u8; 32]) -> Result<Vec<u8>, CertError> {
        self.sign(&[digest])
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

fn sha256(parts: &[&[u8]]) -> [u8; 32] {
    let mut out = [0u8; 32];
    out.copy_from_slice(digest(&SHA256, &parts.concat()).as_ref());
    out
}

/// `h_c`: what the remote signs, and the digest the site's gate remembers.
fn hello_hash(
    sent_unix_ms: i64,
    nonce: &[u8; 32],
    ephemeral: &[u8; 32],
    cert_der: &[u8],
    site: &str,
) -> [u8; 32] {
    sha256(&[
        HELLO_LABEL,
        &sent_unix_ms.to_le_bytes(),
        nonce,
        ephemeral,
        &sha256(&[cert_der]),
        &(site.len() as u16).to_le_bytes(),
        site.as_bytes(),
    ])
}

/// `h_s`: what the site signs, the whole transcript.
fn accept_hash(
    hello: &[u8; 32],
    grant: &Grant,
    nonce: &[u8; 32],
    ephemeral: &[u8; 32],
    cert_der: &[u8],
) -> [u8; 32] {
    sha256(&[
        ACCEPT_LABEL,
        hello,
        &grant.session.0.to_le_bytes(),
        &grant.stream.to_le_bytes(),
        &grant.site_time_ns.to_le_bytes(),
        nonce,
        ephemeral,
        &sha256(&[cert_der]),
    ])
}

/// The session's keys: remote → site, site → remote, and the one the run key travels
/// under in the Accept.
struct Derived {
    up: SessionKey,
    down: SessionKey,
    run_box: SessionKey,
}

fn derive(
    private: EphemeralPrivateKey,
    peer_public: &[u8; 32],
    transcript: &[u8; 32],
    session: SessionId,
) -> Result<Derived, CertError> {
    let salt = hkdf::Salt::new(hkdf::HKDF_SHA256, transcript);
    let id = session.0.to_le_bytes();
    agreement::agree_ephemeral(
        private,
        &UnparsedPublicKey::new(&X25519, peer_public),
        |shared| {
            let prk = salt.extract(shared);
            let key = |label: &[u8]| {
                let info = [label, id.as_slice()];
                let okm = prk
                    .expand(&info, Len32)
                    .map_err(|_| CertError::Handshake("key derivation"))?;
                let mut key = [0u8; 32];
                okm.fill(&mut key)
                    .map_err(|_| CertError::Handshake("key derivation"))?;
                Ok::<_, CertError>(SessionKey(key))
            };
            Ok(Derived {
                up: key(UP_LABEL)?,
                down: key(DOWN_LABEL)?,
                run_box: key(BOX_LABEL)?,
            })
        },
    )
    .map_err(|_| CertError::Handshake("key agreement"))?
}

/// AES-256-GCM under the session's box key, which is used for this one message (so the
/// nonce may be fixed), with the transcript's hash as associated data.
fn box_key(key: &SessionKey) -> aead::LessSafeKey {
    aead::LessSafeKey::new(
        aead::UnboundKey::new(&aead::AES_256_GCM, &key.0).expect("a 32-byte AES-256 key"),
    )
}

fn seal_run_key(
    key: &SessionKey,
    transcript: &[u8; 32],
    run: &RunKey,
) -> Result<[u8; RUN_KEY_BOX_LEN], CertError> {
    let mut out = [0u8; RUN_KEY_BOX_LEN];
    out[..32].copy_from_slice(&run.0);
    let tag = box_key(key)
        .seal_in_place_separate_tag(
            aead::Nonce::assume_unique_for_key([0; 12]),
            aead::Aad::from(transcript),
            &mut out[..32],
        )
        .map_err(|_| CertError::Handshake("sealing the run key"))?;
    out[32..].copy_from_slice(tag.as_ref());
    Ok(out)
}

fn open_run_key(
    key: &SessionKey,
    transcript: &[u8; 32],
    sealed: &[u8; RUN_KEY_BOX_LEN],
) -> Result<RunKey, CertError> {
    let mut b = *sealed;
    let mut run = RunKey([0; 32]);
    let opened = match box_key(key).open_in_place(
        aead::Nonce::assume_unique_for_key([0; 12]),
        aead::Aad::from(transcript),
        &mut b,
    ) {
        Ok(k) => {
            run.0.copy_from_slice(k);
            Ok(())
        }
        Err(_) => Err(CertError::Handshake("the run key does not open")),
    };
    zeroize::Zeroize::zeroize(&mut b);
    opened.map(|()| run)
}

/// The remote's half-finished handshake.
pub struct ClientHandshake {
    private: EphemeralPrivateKey,
    client_nonce: [u8; 32],
    hello_hash: [u8; 32],
    /// The site this Hello is for: the Accept's certificate must carry the name.
    site: String,
}

/// A session both ends agree on.
pub struct Established {
    /// The session id.
    pub session: SessionId,
    /// The HMAC key for remote → site messages (`key.hmac()` for ring).
    pub key: SessionKey,
    /// The key for site → remote messages: the site seals state and probes with it.
    pub down_key: SessionKey,
    /// The stream of what the site signs once for every observer in this run (the Accept's).
    pub stream: u64,
    /// This run of the site's key for what it publishes on `down/**` (from the Accept,
    /// opened with this session's box key).
    pub run_key: RunKey,
    /// The site's time when it signed the Accept, ns.
    pub site_time_ns: u64,
    /// The verified peer.
    pub peer: PeerIdentity,
    /// The Hello's digest (`h_c`), for the site's freshness and replay check.
    pub hello: Digest,
}

impl ClientHandshake {
    /// Start: a Hello for the site named `site` (the host the console dials), signed with the
    /// remote's identity, stamped with its wall clock `now_unix_ms`.
    pub fn start(
        signer: &Signer,
        now_unix_ms: i64,
        site: &str,
    ) -> Result<(Self, Hello), CertError> {
        if site.len() > gateway_core::protocol::wire::MAX_SITE_NAME_LEN {
            return Err(CertError::Handshake("site name too long"));
        }
        let client_nonce = random::<32>(&signer.rng)?;
        let (private, ephemeral_public) = ephemeral(&signer.rng)?;
        let hello_hash = hello_hash(
            now_unix_ms,
            &client_nonce,
            &ephemeral_public,
            &signer.cert_der,
            site,
        );
        let signature = signer.sign(&[&hello_hash])?;
        Ok((
            Self {
                private,
                client_nonce,
                hello_hash,
                site: site.to_string(),
            },
            Hello {
                sent_unix_ms: now_unix_ms,
                client_nonce,
                ephemeral_public,
                site: site.to_string(),
                certificate: signer.cert_der.clone(),
                signature,
            },
        ))
    }

    /// Check an Accept without finishing: it is for this Hello, from a certificate of the CA
    /// with the site role, signed over this Hello as sent. A console that reads every answer
    /// to its query keeps its handshake for the one that passes.
    pub fn verify(
        &self,
        accept: &Accept,
        ca_der: &[u8],
        now_secs: i64,
    ) -> Result<(PeerIdentity, [u8; 32]), CertError> {
        if accept.client_nonce != self.client_nonce {
            return Err(CertError::Handshake("accept is for another hello"));
        }
        let peer = verify_peer(&accept.certificate, ca_der, now_secs, Usage::Server)?;
        if peer.role != Role::Site {
            return Err(CertError::Handshake("the peer is not a site"));
        }
        // The site this console asked for, not any site of the CA: with several sites on one
        // router every one of them hears the Hello (issue #18), and another site that answered
        // it anyway (its own check skipped) would otherwise get the operator's commands.
        if !crate::identity::network_names(&accept.certificate)?.contains(&self.site) {
            return Err(CertError::OtherSite(self.site.clone()));
        }
        let transcript = accept_hash(
            &self.hello_hash,
            &Grant::of(accept),
            &accept.server_nonce,
            &accept.ephemeral_public,
            &accept.certificate,
        );
        verify_signature(&peer.public_key, &[&transcript], &accept.signature)?;
        Ok((peer, transcript))
    }

    /// Finish with the site's Accept ([`ClientHandshake::verify`]), deriving both keys.
    pub fn finish(
        self,
        accept: &Accept,
        ca_der: &[u8],
        now_secs: i64,
    ) -> Result<Established, CertError> {
        let (peer, transcript) = self.verify(accept, ca_der, now_secs)?;
        let keys = derive(
            self.private,
            &accept.ephemeral_public,
            &transcript,
            accept.session,
        )?;
        let run_key = open_run_key(&keys.run_box, &transcript, &accept.run_key)?;
        Ok(Established {
            session: accept.session,
            key: keys.up,
            down_key: keys.down,
            stream: accept.stream,
            run_key,
            site_time_ns: accept.site_time_ns,
            peer,
            hello: Digest(self.hello_hash),
        })
    }
}

/// What the site grants in an Accept, under its signature: the session, this run's stream of
/// what the site signs once for every observer, and the site's time as it signs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grant {
    /// The fresh session's id.
    pub session: SessionId,
    /// The run's stream (`gateway_core::protocol::signed`).
    pub stream: u64,
    /// The site's clock, ns (`gateway_core::protocol::site_clock`).
    pub site_time_ns: u64,
}

impl Grant {
    fn of(accept: &Accept) -> Self {
        Grant {
            session: accept.session,
            stream: accept.stream,
            site_time_ns: accept.site_time_ns,
        }
    }
}

/// The site's side: verify a Hello and answer it with the `grant` (a fresh session, bound to
/// the run's stream, stamped with the site's time) and the run's `run_key`, for this
/// session only. Whether the Hello is fresh and
/// new is the gate's decision (`gateway_core::gate::Gate::admit`), from [`Established::hello`]
/// and the Hello's time.
pub fn accept(
    signer: &Signer,
    hello: &Hello,
    ca_der: &[u8],
    now_secs: i64,
    grant: Grant,
    run_key: &RunKey,
) -> Result<(Accept, Established), CertError> {
    let Grant {
        session,
        stream,
        site_time_ns,
    } = grant;
    let peer = verify_peer(&hello.certificate, ca_der, now_secs, Usage::Client)?;
    let hello_hash = hello_hash(
        hello.sent_unix_ms,
        &hello.client_nonce,
        &hello.ephemeral_public,
        &hello.certificate,
        &hello.site,
    );
    verify_signature(&peer.public_key, &[&hello_hash], &hello.signature)?;
    // A Hello is for one site: the name the console dialled must be one of this site's
    // (a Hello captured at another site of the same CA opens nothing here).
    if !signer.names.contains(&hello.site) {
        return Err(CertError::OtherSite(hello.site.clone()));
    }
    let server_nonce = random::<32>(&signer.rng)?;
    let (private, ephemeral_public) = ephemeral(&signer.rng)?;
    let transcript = accept_hash(
        &hello_hash,
        &grant,
        &server_nonce,
        &ephemeral_public,
        &signer.cert_der,
    );
    let signature = signer.sign(&[&transcript])?;
    let keys = derive(private, &hello.ephemeral_public, &transcript, session)?;
    let run_key_box = seal_run_key(&keys.run_box, &transcript, run_key)?;
    Ok((
        Accept {
            session,
            stream,
            site_time_ns,
            client_nonce: hello.client_nonce,
            server_nonce,
            ephemeral_public,
            certificate: signer.cert_der.clone(),
            signature,
            run_key: run_key_box,
        },
        Established {
            session,
            key: keys.up,
            down_key: keys.down,
            stream,
            run_key: run_key.clone(),
            site_time_ns,
            peer,
            hello: Digest(hello_hash),
        },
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

    const NOW_MS: i64 = 1_800_000_000_000;

    /// Session `n` of the run's stream 9, signed at the site's 5 s.
    fn grant(n: u64) -> Grant {
        Grant {
            session: SessionId(n),
            stream: 9,
            site_time_ns: 5_000_000_000,
        }
    }

    /// The site's run key in these tests.
    fn frames() -> RunKey {
        RunKey([7; 32])
    }

    #[test]
    fn a_frame_the_site_signs_opens_with_the_key_of_its_certificate_as_the_console_reads_it() {
        use gateway_core::fluoro::sealed;
        let pki = Pki::create("CA", 5).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let site = Signer::new(&pki.issue(Role::Site, 5, &[]).unwrap()).unwrap();
        let msg = vec![3u8; 20_000];
        let sig = site
            .sign_digest(&sealed::digest("localhost", &msg))
            .unwrap();
        let b = sealed::seal(&sig, &msg).unwrap();
        // The console's key is the one in the Accept's certificate (`verify_peer`).
        let peer = verify_peer(site.cert_der(), &ca, unix_now(), Usage::Server).unwrap();
        assert_eq!(peer.public_key, site.public_key());
        assert_eq!(
            sealed::open(&b, "localhost", &peer.public_key),
            Ok(&msg[..])
        );
    }

    #[test]
    fn both_ends_derive_the_same_keys_and_forgeries_fail() {
        let pki = Pki::create("CA", 5).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let site = Signer::new(&pki.issue(Role::Site, 5, &[]).unwrap()).unwrap();
        let op = Signer::new(&pki.issue(Role::Operator, 5, &[]).unwrap()).unwrap();
        let (client, hello) = ClientHandshake::start(&op, NOW_MS, "localhost").unwrap();
        assert_eq!(hello.sent_unix_ms, NOW_MS);
        let (acc, at_site) = accept(&site, &hello, &ca, unix_now(), grant(77), &frames()).unwrap();
        assert_eq!(at_site.peer.role, Role::Operator);
        // The observers' signed stream is signed into the Accept: changed by a router on the
        // way (to another run's, whose signed messages it would replay), it does not verify.
        let mut restreamed = acc.clone();
        restreamed.stream = 10;
        assert!(client.verify(&restreamed, &ca, unix_now()).is_err());
        // So is the site's time: set back by a router, it would let older messages of the
        // run pass as fresh.
        let mut retimed_accept = acc.clone();
        retimed_accept.site_time_ns -= 3_000_000_000;
        assert!(client.verify(&retimed_accept, &ca, unix_now()).is_err());
        let at_remote = client.finish(&acc, &ca, unix_now()).unwrap();
        assert_eq!(at_remote.session, SessionId(77));
        assert_eq!((at_remote.stream, at_site.stream), (9, 9));
        assert_eq!(
            (at_remote.site_time_ns, at_site.site_time_ns),
            (5_000_000_000, 5_000_000_000)
        );
        assert_eq!(
            at_remote.hello, at_site.hello,
            "both ends hash the same Hello"
        );
        let tag = hmac::sign(&at_remote.key.hmac(), b"command");
        hmac::verify(&at_site.key.hmac(), b"command", tag.as_ref()).unwrap();
        // One key per direction.
        assert_eq!(at_remote.down_key, at_site.down_key);
        assert_ne!(at_site.key, at_site.down_key);
        // The run key reached the console, and only as a sealed box: not in the
        // Accept in the clear.
        assert_eq!(
            (&at_remote.run_key, &at_site.run_key),
            (&frames(), &frames())
        );
        let wire = gateway_core::protocol::wire::encode_site_to_remote(
            &gateway_core::protocol::wire::SiteToRemote::Accept(acc.clone()),
        );
        assert!(!wire.windows(32).any(|w| w == frames().0));

        // A Hello whose signed content was changed is refused: its key, its time.
        let mut forged = hello.clone();
        forged.ephemeral_public[0] ^= 1;
        assert!(accept(&site, &forged, &ca, unix_now(), grant(1), &frames()).is_err());
        let mut retimed = hello.clone();
        retimed.sent_unix_ms += 60_000;
        assert!(accept(&site, &retimed, &ca, unix_now(), grant(1), &frames()).is_err());
        // A replayed Hello hashes the same (the gate refuses it by that digest) and, were it
        // let through, its session's key is one the replayer cannot know.
        let (_, replayed) = accept(&site, &hello, &ca, unix_now(), grant(78), &frames()).unwrap();
        assert_eq!(replayed.hello, at_site.hello);
        assert!(hmac::verify(&replayed.key.hmac(), b"command", tag.as_ref()).is_err());
        // An operator cannot pose as the site: its certificate names no site (it is a client's),
        // and an Accept signed with it is refused by the remote (its role is not `site`).
        let (client2, hello2) = ClientHandshake::start(&op, NOW_MS, "localhost").unwrap();
        assert!(matches!(
            accept(&op, &hello2, &ca, unix_now(), grant(2), &frames()),
            Err(CertError::OtherSite(_))
        ));
        let (mut fake, _) = accept(&site, &hello2, &ca, unix_now(), grant(2), &frames()).unwrap();
        let genuine = fake.clone();
        fake.certificate = op.cert_der().to_vec();
        assert!(client2.finish(&fake, &ca, unix_now()).is_err());
        // The run key's box is bound to its own handshake: one byte changed, or the box of
        // another session's Accept, and the console refuses the Accept.
        for moved in [
            {
                let mut a = genuine.clone();
                a.run_key[40] ^= 1;
                a
            },
            {
                let mut a = genuine.clone();
                a.run_key = acc.run_key;
                a
            },
        ] {
            let (c, h) = ClientHandshake::start(&op, NOW_MS, "localhost").unwrap();
            let (mut mine, _) = accept(&site, &h, &ca, unix_now(), grant(3), &frames()).unwrap();
            mine.run_key = moved.run_key;
            match c.finish(&mine, &ca, unix_now()) {
                Err(CertError::Handshake(why)) => {
                    assert_eq!(why, "the run key does not open")
                }
                other => panic!("{:?}", other.map(|e| e.session)),
            }
        }
    }

    #[test]
    fn a_hello_opens_only_at_the_site_it_names() {
        // Two sites of one CA. A Hello for site A, captured and replayed at site B, is refused
        // there (before issue #13 it was good at every site of the CA).
        let pki = Pki::create("CA", 5).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let a = Signer::new(&pki.issue(Role::Site, 5, &["a.example".into()]).unwrap()).unwrap();
        let b = Signer::new(&pki.issue(Role::Site, 5, &["b.example".into()]).unwrap()).unwrap();
        assert!(
            a.names().contains(&"a.example".to_string()),
            "{:?}",
            a.names()
        );
        assert!(
            a.names().contains(&"127.0.0.1".to_string()),
            "{:?}",
            a.names()
        );
        assert!(a.names().contains(&"::1".to_string()), "{:?}", a.names());
        let op = Signer::new(&pki.issue(Role::Operator, 5, &[]).unwrap()).unwrap();
        let (_, hello) = ClientHandshake::start(&op, NOW_MS, "a.example").unwrap();
        assert!(accept(&a, &hello, &ca, unix_now(), grant(1), &frames()).is_ok());
        match accept(&b, &hello, &ca, unix_now(), grant(2), &frames()) {
            Err(CertError::OtherSite(name)) => assert_eq!(name, "a.example"),
            other => panic!("{:?}", other.map(|_| ())),
        }
        // A site that answers a Hello for another site anyway (its own check skipped: a
        // compromised site B on the same router) is refused by the console: B's certificate
        // does not carry the name the console asked for.
        let (client, hello) = ClientHandshake::start(&op, NOW_MS, "a.example").unwrap();
        let mut rogue_b =
            Signer::new(&pki.issue(Role::Site, 5, &["b.example".into()]).unwrap()).unwrap();
        rogue_b.names.push("a.example".into());
        let (from_b, _) = accept(&rogue_b, &hello, &ca, unix_now(), grant(3), &frames()).unwrap();
        match client.finish(&from_b, &ca, unix_now()) {
            Err(CertError::OtherSite(name)) => assert_eq!(name, "a.example"),
            other => panic!("{:?}", other.map(|_| ())),
        }
        // The name is signed: changed to B's, the signature no longer verifies.
        let mut renamed = hello.clone();
        renamed.site = "b.example".into();
        assert!(matches!(
            accept(&b, &renamed, &ca, unix_now(), grant(3), &frames()),
            Err(CertError::Handshake("bad signature"))
        ));
    }

    #[test]
    fn an_accept_for_a_hello_re_signed_by_another_certificate_is_refused() {
        // Version 1's unknown key share: an observer (any certificate of the CA) takes the
        // operator's nonce and ephemeral key, signs them with its own certificate and sends
        // that Hello. The site's Accept now covers the observer's certificate, so the operator,
        // handed that Accept, refuses it.
        let pki = Pki::create("CA", 5).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let site = Signer::new(&pki.issue(Role::Site, 5, &[]).unwrap()).unwrap();
        let op = Signer::new(&pki.issue(Role::Operator, 5, &[]).unwrap()).unwrap();
        let observer = Signer::new(&pki.issue(Role::Observer, 5, &[]).unwrap()).unwrap();
        let (client, hello) = ClientHandshake::start(&op, NOW_MS, "localhost").unwrap();
        let h = hello_hash(
            hello.sent_unix_ms,
            &hello.client_nonce,
            &hello.ephemeral_public,
            &observer.cert_der,
            &hello.site,
        );
        let resigned = Hello {
            certificate: observer.cert_der.clone(),
            signature: observer.sign(&[&h]).unwrap(),
            ..hello.clone()
        };
        let (acc, at_site) =
            accept(&site, &resigned, &ca, unix_now(), grant(5), &frames()).unwrap();
        assert_eq!(at_site.peer.role, Role::Observer);
        let refused = client.finish(&acc, &ca, unix_now());
        assert!(matches!(
            refused,
            Err(CertError::Handshake("bad signature"))
        ));
    }
}
