//! # certs
//!
//! Identities for the gateways: who may do what is carried in the certificate.
//!
//! | module | what |
//! |---|---|
//! | [`pki`] | create a CA and per-role certificates (rcgen), write them with private keys 0600, load them |
//! | [`identity`] | verify a peer's certificate against the CA (signature, validity, usage) and read its [`Role`] |
//! | [`session`] | the end-to-end session handshake: ephemeral X25519 + ECDSA signatures over the transcript → an HMAC key per session |
//!
//! ## Roles
//!
//! The role is the certificate's subject common name: `site`, `operator` (the off-site expert),
//! `staff` (on-site), `observer` (proctor). Zenoh's access control matches on the same common
//! name, and the site re-verifies the certificate presented in the session handshake, so a
//! router between the gateways cannot change who a peer is. Every leaf is a client
//! (ClientAuth); only the site's and the routers' are servers too (ServerAuth and network
//! names): they listen, and dial each other (`pki::Pki::issue`).

pub mod identity;
pub mod pki;
pub mod session;

pub use identity::{verify_peer, PeerIdentity};
pub use pki::{Identity, Pki, TlsFiles};

/// What a certificate's holder may do: core's [`gateway_core::gate::CertRole`] (admission is
/// core's decision; this crate reads the role from the certificate).
pub use gateway_core::gate::CertRole as Role;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CertError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Certificate generation failed.
    #[error("certificate generation: {0}")]
    Generate(#[from] rcgen::Error),
    /// A certificate or key could not be parsed.
    #[error("{0}")]
    Parse(String),
    /// The certificate is not signed by the configured CA.
    #[error("certificate not issued by the trusted CA")]
    UnknownIssuer,
    /// The certificate is outside its validity period.
    #[error("certificate expired or not yet valid")]
    Expired,
    /// The certificate's common name is not a known role.
    #[error("certificate common name {0:?} is not a role")]
    NoRole(String),
    /// The certificate lacks the needed extended key usage.
    #[error("certificate lacks the {0} usage")]
    Usage(&'static str),
    /// A handshake signature or message did not verify.
    #[error("handshake: {0}")]
    Handshake(&'static str),
    /// A Hello names a site this one is not.
    #[error(
        "the Hello is for site {0:?}, which is not one of this site's names (its certificate's)"
    )]
    OtherSite(String),
    /// Network names were asked for on a console certificate (only the site and routers are servers).
    #[error("only site and router certificates carry network names (subject alternative names); a {0} certificate is a client's")]
    NamesForSiteOnly(&'static str),
}
