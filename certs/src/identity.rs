//! Verifying a peer's certificate and reading its role.
//!
//! Checks, in order: the certificate parses; it is signed by the trusted CA (ECDSA, verified by
//! x509-parser with ring); it is within its validity period at `now`; it carries the ClientAuth
//! or ServerAuth usage the caller needs; its common name is a [`Role`]. Revocation is handled
//! operationally (short validity and re-issuing the CA, `docs/security.md`): no CRL or OCSP is
//! consulted.

use x509_parser::prelude::*;

use crate::{CertError, Role};

/// A verified peer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerIdentity {
    /// Its role.
    pub role: Role,
    /// The subject's public key (uncompressed P-256 point), for handshake signatures.
    pub public_key: Vec<u8>,
}

/// The network names a certificate carries (subject alternative names: DNS names as they are,
/// IP addresses in their usual text form, `127.0.0.1`, `::1`).
pub fn network_names(der: &[u8]) -> Result<Vec<String>, CertError> {
    use x509_parser::extensions::GeneralName;
    let (_, cert) =
        parse_x509_certificate(der).map_err(|e| CertError::Parse(format!("certificate: {e}")))?;
    let Some(san) = cert
        .subject_alternative_name()
        .map_err(|e| CertError::Parse(e.to_string()))?
    else {
        return Ok(Vec::new());
    };
    Ok(san
        .value
        .general_names
        .iter()
        .filter_map(|n| match n {
            GeneralName::DNSName(d) => Some(d.to_string()),
            GeneralName::IPAddress(b) => match b.len() {
                4 => Some(std::net::Ipv4Addr::from(<[u8; 4]>::try_from(*b).ok()?).to_string()),
                16 => Some(std::net::Ipv6Addr::from(<[u8; 16]>::try_from(*b).ok()?).to_string()),
                _ => None,
            },
            _ => None,
        })
        .collect())
}

/// Which usage the peer must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Usage {
    /// A connecting client (the remote).
    Client,
    /// A listening server (the site).
    Server,
}

/// Verify `peer_der` against the CA certificate `ca_der` at UNIX time `now_secs`.
pub fn verify_peer(
    peer_der: &[u8],
    ca_der: &[u8],
    now_secs: i64,
    usage: Usage,
) -> Result<PeerIdentity, CertError> {
    let (_, ca) = parse_x509_certificate(ca_der)
        .map_err(|e| CertError::Parse(format!("CA certificate: {e}")))?;
    let (rest, cert) = parse_x509_certificate(peer_der)
        .map_err(|e| CertError::Parse(format!("peer certificate: {e}")))?;
    if !rest.is_empty() {
        return Err(CertError::Parse(
            "trailing bytes after the peer certificate".into(),
        ));
    }
    if cert.issuer() != ca.subject() {
        return Err(CertError::UnknownIssuer);
    }
    cert.verify_signature(Some(ca.public_key()))
        .map_err(|_| CertError::UnknownIssuer)?;
    let now = ASN1Time::from_timestamp(now_secs).map_err(|e| CertError::Parse(e.to_string()))?;
    if !cert.validity().is_valid_at(now) {
        return Err(CertError::Expired);
    }
    let eku = cert
        .extended_key_usage()
        .map_err(|e| CertError::Parse(e.to_string()))?
        .ok_or(CertError::Usage("extended key"))?;
    match usage {
        Usage::Client if !eku.value.client_auth => return Err(CertError::Usage("ClientAuth")),
        Usage::Server if !eku.value.server_auth => return Err(CertError::Usage("ServerAuth")),
        _ => {}
    }
    let role = role_of(peer_der)?;
    Ok(PeerIdentity {
        role,
        public_key: cert.public_key().subject_public_key.data.to_vec(),
    })
}

/// A site certificate's key name, the `<site>` of its key space `tsg/<site>/…` (issue #18):
/// the one its common name gives (`site:<key name>`), which must be one of its network names,
/// or, for an older certificate whose common name is the bare `site`, the first of its network
/// names that is not a loopback name (`gateway_core::protocol::keys::key_name`). The site and
/// every console read it from the same certificate, the console from the Accept it verified.
pub fn site_key_name(cert_der: &[u8]) -> Result<String, CertError> {
    let names = network_names(cert_der)?;
    let cn = common_name(cert_der)?;
    match Role::site_key_name(&cn) {
        Some(name) if names.iter().any(|n| n == name) => Ok(name.to_string()),
        Some(name) => Err(CertError::Parse(format!(
            "the site certificate's common name names the key space {name:?}, which is none of its network names {names:?}"
        ))),
        None if cn == Role::Site.common_name() => gateway_core::protocol::keys::key_name(&names)
            .map_err(|e| CertError::Parse(e.to_string())),
        None => Err(CertError::NoRole(cn)),
    }
}

/// A certificate's subject common name ("" when it has none).
fn common_name(cert_der: &[u8]) -> Result<String, CertError> {
    let (_, cert) = parse_x509_certificate(cert_der)
        .map_err(|e| CertError::Parse(format!("certificate: {e}")))?;
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|cn| cn.as_str().ok())
        .unwrap_or("")
        .to_string();
    Ok(cn)
}

/// The role a certificate's common name carries, read without judging the certificate (no
/// issuer, validity or usage check): for a console to know what it is. Whether the certificate
/// is any good is the site's decision ([`verify_peer`]), which it makes on every handshake.
pub fn role_of(cert_der: &[u8]) -> Result<Role, CertError> {
    let cn = common_name(cert_der)?;
    Role::from_common_name(&cn).ok_or(CertError::NoRole(cn))
}

/// When a certificate stops being valid (its `notAfter`), seconds since the UNIX epoch: the
/// site's staff panel warns before its own or its CA's ends (issue #15).
pub fn not_after_unix(der: &[u8]) -> Result<i64, CertError> {
    let (_, cert) =
        parse_x509_certificate(der).map_err(|e| CertError::Parse(format!("certificate: {e}")))?;
    Ok(cert.validity().not_after.timestamp())
}

/// Seconds since the UNIX epoch, for certificate validity (wall time is right here: validity is
/// defined in wall time).
pub fn unix_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0)
}

/// A certificate's SHA-256 fingerprint (of its DER), as the site's revoked list names it.
pub fn fingerprint(cert_der: &[u8]) -> gateway_core::gate::Digest {
    let mut out = [0u8; 32];
    out.copy_from_slice(ring::digest::digest(&ring::digest::SHA256, cert_der).as_ref());
    gateway_core::gate::Digest(out)
}

/// Milliseconds since the UNIX epoch: a Hello's time (the site refuses one outside its
/// freshness window, `gateway_core::gate::freshness`).
pub fn unix_now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pki::Pki;

    #[test]
    fn roles_are_read_and_foreign_or_expired_certificates_refused() {
        let pki = Pki::create("test CA", 10).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        for role in Role::ALL {
            let id = pki.issue(role, 10, &[]).unwrap();
            let usage = if role == Role::Site {
                Usage::Server
            } else {
                Usage::Client
            };
            let peer = verify_peer(&id.cert_der().unwrap(), &ca, unix_now(), usage).unwrap();
            assert_eq!(peer.role, role);
            assert_eq!(peer.public_key.len(), 65);
        }
        let foreign = Pki::create("test CA", 10).unwrap();
        let stranger = foreign.issue(Role::Operator, 10, &[]).unwrap();
        assert!(matches!(
            verify_peer(
                &stranger.cert_der().unwrap(),
                &ca,
                unix_now(),
                Usage::Client
            ),
            Err(CertError::UnknownIssuer)
        ));
        let expired = pki
            .issue_with_validity(Role::Operator, -10, 2, &[])
            .unwrap();
        assert!(matches!(
            verify_peer(&expired.cert_der().unwrap(), &ca, unix_now(), Usage::Client),
            Err(CertError::Expired)
        ));
        assert!(verify_peer(b"garbage", &ca, unix_now(), Usage::Client).is_err());
        // The end of validity, as the staff panel's certificate alarm reads it.
        let ended = not_after_unix(&expired.cert_der().unwrap()).unwrap();
        assert!(ended < unix_now(), "{ended}");
        let ten_days = not_after_unix(&stranger.cert_der().unwrap()).unwrap() - unix_now();
        assert!((9 * 86_400..=11 * 86_400).contains(&ten_days), "{ten_days}");
        assert!(not_after_unix(b"garbage").is_err());
        // The CA itself is not a role certificate.
        assert!(verify_peer(&ca, &ca, unix_now(), Usage::Client).is_err());
    }

    /// Subject alternative names of a certificate, as text.
    fn names(der: &[u8]) -> Vec<String> {
        let (_, cert) = parse_x509_certificate(der).unwrap();
        cert.subject_alternative_name()
            .unwrap()
            .map(|san| {
                san.value
                    .general_names
                    .iter()
                    .map(|n| n.to_string())
                    .collect()
            })
            .unwrap_or_default()
    }

    #[test]
    fn only_the_site_and_router_certificates_are_servers_with_network_names() {
        let pki = Pki::create("test CA", 10).unwrap();
        let ca = pki.ca().cert_der().unwrap();
        let site = pki.issue(Role::Site, 10, &["site.example".into()]).unwrap();
        let site_der = site.cert_der().unwrap();
        let site_names = names(&site_der);
        for n in [
            "DNSName(localhost)",
            "IPAddress(7f:00:00:01)",
            "DNSName(site.example)",
        ] {
            assert!(site_names.iter().any(|s| s == n), "{site_names:?}");
        }
        assert!(verify_peer(&site_der, &ca, unix_now(), Usage::Server).is_ok());
        // The site dials its router when it is behind a firewall (`network.connect`): a
        // client too, and still of the site's role.
        assert_eq!(
            verify_peer(&site_der, &ca, unix_now(), Usage::Client)
                .unwrap()
                .role,
            Role::Site
        );
        for role in [Role::Operator, Role::Observer, Role::Staff] {
            let der = pki.issue(role, 10, &[]).unwrap().cert_der().unwrap();
            // A client only: no names a console's TLS could match, no ServerAuth.
            assert_eq!(names(&der), Vec::<String>::new(), "{role:?}");
            assert!(
                matches!(
                    verify_peer(&der, &ca, unix_now(), Usage::Server),
                    Err(CertError::Usage("ServerAuth"))
                ),
                "{role:?}"
            );
            assert!(matches!(
                pki.issue(role, 10, &["evil.example".into()]),
                Err(CertError::NamesForSiteOnly(_))
            ));
        }
        // A router listens for consoles and dials the site and other routers: both usages and
        // its names; its role is its own, never the site's.
        let router = pki
            .issue(Role::Router, 10, &["hub.example".into()])
            .unwrap();
        let router_der = router.cert_der().unwrap();
        assert!(names(&router_der)
            .iter()
            .any(|n| n == "DNSName(hub.example)"));
        for usage in [Usage::Server, Usage::Client] {
            let peer = verify_peer(&router_der, &ca, unix_now(), usage).unwrap();
            assert_eq!(peer.role, Role::Router);
        }
    }
}
