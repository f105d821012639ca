//! # certs
//!
//! Identities for the gateways: who may do what is carried in the certificate.
//!
//! | module | what |
//! |---|---|
//! | [`pki`] | create a CA and per-role certificates (rcgen), write them with private keys 0600, load them |
//! | [`identity`] | verify a peer's certificate against the CA (signature, validity, usage) and read its [`Role`] |
//! | [`session`] | the end-to-end session handshake: ephemeral X25519 + ECDSA signatures over the transcript → an HMAC key per session |
//! | [`zenoh_config`] | the zenoh configuration for the QUIC link with mutual TLS and per-role access control |
//!
//! ## Roles
//!
//! The role is the certificate's subject common name: `site`, `operator` (the off-site expert),
//! `staff` (on-site), `observer` (proctor). Zenoh's access control matches on the same common
//! name, and the site re-verifies the certificate presented in the session handshake, so a
//! router between the gateways cannot change who a peer is. Every leaf carries both the
//! ServerAuth and ClientAuth usages (zenoh peers may listen and connect).

pub mod identity;
pub mod pki;
pub mod session;
pub mod zenoh_config;

pub use identity::{verify_peer, PeerIdentity};
pub use pki::{Identity, Pki};

/// What a certificate's holder may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The hospital-site gateway.
    Site,
    /// The off-site expert: may request authority and command motion.
    Operator,
    /// On-site staff (the override panel).
    Staff,
    /// A proctor or observer: watches, never commands.
    Observer,
}

impl Role {
    /// All roles.
    pub const ALL: [Role; 4] = [Role::Site, Role::Operator, Role::Staff, Role::Observer];

    /// The common name that carries the role.
    pub fn common_name(self) -> &'static str {
        match self {
            Role::Site => "site",
            Role::Operator => "operator",
            Role::Staff => "staff",
            Role::Observer => "observer",
        }
    }

    /// Whether the role may watch the site: its state and the fluoroscopy (docs/security.md:
    /// operator, observer and staff; the site itself never connects as a console).
    pub fn may_watch(self) -> bool {
        matches!(self, Role::Operator | Role::Observer | Role::Staff)
    }

    /// The role for a common name.
    pub fn from_common_name(cn: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.common_name() == cn)
    }
}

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
}

#[cfg(test)]
mod tests {
    use super::Role;

    #[test]
    fn every_console_role_may_watch_and_the_site_does_not() {
        let watching: Vec<Role> = Role::ALL.into_iter().filter(|r| r.may_watch()).collect();
        assert_eq!(watching, [Role::Operator, Role::Staff, Role::Observer]);
    }
}
