//! Creating and loading the CA and the role certificates.
//!
//! Layout of a PKI folder (`certs create --out DIR`):
//!
//! ```text
//! DIR/ca.pem  DIR/ca.key                     the CA (the key is only needed to issue more)
//! DIR/<role>.pem  DIR/<role>.key             one leaf per role: site, operator, staff, observer
//! ```
//!
//! Private keys are PKCS#8 PEM written with mode 0600. Leaves are ECDSA P-256 (rcgen's default,
//! which rustls and zenoh accept), valid for `days` from now, with the role as common name. The
//! site's and the routers' are servers and clients (ServerAuth + ClientAuth) with the subject
//! alternative names `localhost`, `127.0.0.1` and `::1` (plus any given), so zenoh's name
//! verification works on loopback; every console role's is a client only (ClientAuth, no names).

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose,
};

use crate::{CertError, Role};

/// A certificate and its private key, PEM. Its `Debug` form shows the certificate, never the
/// key (issue #13: it derived `Debug` over the key, so any `{:?}` of a config leaked it), and
/// the key's text is wiped when it is dropped.
#[derive(Clone)]
pub struct Identity {
    /// Certificate, PEM.
    pub cert_pem: String,
    /// PKCS#8 private key, PEM.
    pub key_pem: String,
}

impl std::fmt::Debug for Identity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Identity")
            .field("cert_pem", &self.cert_pem)
            .field("key_pem", &"(private key not shown)")
            .finish()
    }
}

impl Drop for Identity {
    fn drop(&mut self) {
        zeroize::Zeroize::zeroize(&mut self.key_pem);
    }
}

impl zeroize::ZeroizeOnDrop for Identity {}

impl Identity {
    /// The certificate as DER.
    pub fn cert_der(&self) -> Result<Vec<u8>, CertError> {
        pem_to_der(&self.cert_pem, "CERTIFICATE")
    }

    /// The private key as PKCS#8 DER, wiped when dropped.
    pub fn key_der(&self) -> Result<zeroize::Zeroizing<Vec<u8>>, CertError> {
        pem_to_der(&self.key_pem, "PRIVATE KEY").map(zeroize::Zeroizing::new)
    }
}

/// Decode the first PEM block with the given label (`CERTIFICATE`, `PRIVATE KEY`, …), with the
/// PEM parser rustls loads the same files with (`rustls-pki-types`): a file the gateways accept
/// here is one their TLS accepts, and malformed base64, a missing end line or an unknown label
/// are errors, not guesses (issue #13: the hand-written parser before it skipped bad lines).
pub fn pem_to_der(pem: &str, label: &str) -> Result<Vec<u8>, CertError> {
    use rustls_pki_types::pem::{PemObject, SectionKind};
    let wanted = SectionKind::try_from(label.as_bytes())
        .map_err(|()| CertError::Parse(format!("{label}: not a PEM label this build reads")))?;
    for section in <(SectionKind, Vec<u8>)>::pem_slice_iter(pem.as_bytes()) {
        match section {
            Ok((kind, der)) if kind == wanted => return Ok(der),
            Ok(_) => continue,
            Err(e) => return Err(CertError::Parse(format!("{label} PEM: {e}"))),
        }
    }
    Err(CertError::Parse(format!("no {label} PEM block")))
}

/// A CA with which role certificates are issued.
pub struct Pki {
    ca: Identity,
    issuer: Issuer<'static, KeyPair>,
}

fn ca_params(name: &str, days: i64) -> Result<CertificateParams, CertError> {
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, name);
    dn.push(DnType::OrganizationName, "Telesurgery gateway");
    p.distinguished_name = dn;
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let now = time_now();
    p.not_before = now - rcgen_duration_days(1);
    p.not_after = now + rcgen_duration_days(days);
    Ok(p)
}

fn time_now() -> time::OffsetDateTime {
    time::OffsetDateTime::now_utc()
}

fn rcgen_duration_days(days: i64) -> time::Duration {
    time::Duration::days(days)
}

impl Pki {
    /// A new self-signed CA named `name`, valid for `days`.
    pub fn create(name: &str, days: i64) -> Result<Self, CertError> {
        let params = ca_params(name, days)?;
        let key = KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256)?;
        let cert = params.self_signed(&key)?;
        let ca = Identity {
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        };
        Ok(Pki {
            ca,
            issuer: Issuer::new(params, key),
        })
    }

    /// Load a CA (certificate and key) to issue more certificates.
    pub fn load(dir: &Path) -> Result<Self, CertError> {
        let ca = Identity {
            cert_pem: read(&dir.join("ca.pem"))?,
            key_pem: read(&dir.join("ca.key"))?,
        };
        let key = KeyPair::from_pem(&ca.key_pem)?;
        let issuer = Issuer::from_ca_cert_pem(&ca.cert_pem, key)?;
        Ok(Pki { ca, issuer })
    }

    /// The CA's certificate and key.
    pub fn ca(&self) -> &Identity {
        &self.ca
    }

    /// Issue a certificate for `role`, valid from `not_before_days` (negative: in the past) for
    /// `days`, with extra subject alternative names.
    pub fn issue(
        &self,
        role: Role,
        days: i64,
        extra_names: &[String],
    ) -> Result<Identity, CertError> {
        self.issue_with_validity(role, -1, days, extra_names)
    }

    /// As [`Pki::issue`], with an explicit start (days from now), e.g. to make an expired one.
    pub fn issue_with_validity(
        &self,
        role: Role,
        not_before_days: i64,
        days: i64,
        extra_names: &[String],
    ) -> Result<Identity, CertError> {
        // Only the site and the routers are servers: only their certificates carry network
        // names and the ServerAuth usage. Every console role is a client (ClientAuth, no
        // names), so no operator's, observer's or staff certificate can pose as the site to a
        // console's TLS (issue #13, defect 4: every leaf had both usages and the loopback
        // names). A router listens for consoles and connects to the site and to other routers
        // (issue #18), so it has both usages; it can still not pose as the site, whose role
        // the session handshake and the video link check (`certs::session`,
        // `gateway_link::video`). A site behind a hospital firewall that admits no inbound
        // connection dials its router (`network.connect`), so the site's has both usages too;
        // as a client it can open nothing: no session (the gate refuses its role), no video
        // link (it may not watch), nothing at another site (no rule of any list names it).
        let server = matches!(role, Role::Site | Role::Router);
        if !server && !extra_names.is_empty() {
            return Err(CertError::NamesForSiteOnly(role.common_name()));
        }
        let mut names = Vec::new();
        if server {
            names.extend(gateway_core::protocol::keys::LOOPBACK_NAMES.map(String::from));
            names.extend_from_slice(extra_names);
        }
        // A site's common name names its key space (`site:<key name>`, issue #18), so that a
        // router's list can keep each site to its own.
        let cn = match role {
            Role::Site => format!(
                "{}{}",
                gateway_core::gate::role::SITE_CN_PREFIX,
                gateway_core::protocol::keys::key_name(&names)
                    .map_err(|e| CertError::Parse(e.to_string()))?
            ),
            r => r.common_name().to_string(),
        };
        let mut p = CertificateParams::new(names)?;
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, cn);
        dn.push(DnType::OrganizationName, "Telesurgery gateway");
        p.distinguished_name = dn;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = server
            .then_some(ExtendedKeyUsagePurpose::ServerAuth)
            .into_iter()
            .chain([ExtendedKeyUsagePurpose::ClientAuth])
            .collect();
        p.use_authority_key_identifier_extension = true;
        let now = time_now();
        p.not_before = now + rcgen_duration_days(not_before_days);
        p.not_after = now + rcgen_duration_days(not_before_days + days);
        let key = KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256)?;
        let cert = p.signed_by(&key, &self.issuer)?;
        Ok(Identity {
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        })
    }

    /// Create a full PKI folder: the CA and one certificate per role.
    pub fn create_dir(dir: &Path, days: i64) -> Result<Self, CertError> {
        let pki = Pki::create("Telesurgery gateway CA", days)?;
        fs::create_dir_all(dir).map_err(|source| io_err(dir, source))?;
        write_identity(dir, "ca", pki.ca())?;
        for role in Role::ALL {
            write_identity(dir, role.common_name(), &pki.issue(role, days, &[])?)?;
        }
        Ok(pki)
    }
}

fn io_err(path: &Path, source: std::io::Error) -> CertError {
    CertError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn read(path: &Path) -> Result<String, CertError> {
    fs::read_to_string(path).map_err(|e| io_err(path, e))
}

/// Write `<name>.pem` and `<name>.key` (mode 0600) into `dir`. Refuses to replace either file
/// (issue #13: `certs issue --name ca` overwrote the CA's key, and every certificate with it):
/// to re-issue, remove the old pair first.
pub fn write_identity(
    dir: &Path,
    name: &str,
    id: &Identity,
) -> Result<(PathBuf, PathBuf), CertError> {
    let cert = dir.join(format!("{name}.pem"));
    let key = dir.join(format!("{name}.key"));
    for path in [&cert, &key] {
        if path.exists() {
            return Err(io_err(
                path,
                std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "already exists; not replaced (remove it first to re-issue)",
                ),
            ));
        }
    }
    write_new(&cert, id.cert_pem.as_bytes(), 0o644)?;
    write_new(&key, id.key_pem.as_bytes(), 0o600)?;
    Ok((cert, key))
}

/// Create `path` (failing if it exists) with `mode`, and write `bytes`.
fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<(), CertError> {
    let mut options = fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(mode);
    }
    #[cfg(not(unix))]
    let _ = mode;
    let mut f = options.open(path).map_err(|e| io_err(path, e))?;
    f.write_all(bytes).map_err(|e| io_err(path, e))
}

/// Load `<name>.pem` and `<name>.key` from `dir`.
pub fn load_identity(dir: &Path, name: &str) -> Result<Identity, CertError> {
    Ok(Identity {
        cert_pem: read(&dir.join(format!("{name}.pem")))?,
        key_pem: read(&dir.join(format!("{name}.key")))?,
    })
}

/// The certificate `<name>.pem` in `dir` (DER), without its key (the CA's certificate for a
/// bundle).
pub fn load_identity_cert(dir: &Path, name: &str) -> Result<Vec<u8>, CertError> {
    pem_to_der(&read(&dir.join(format!("{name}.pem")))?, "CERTIFICATE")
}

/// Shortest bundle password: 8 characters (the bundle holds a private key and travels to the
/// screen that shows the panel).
pub const MIN_BUNDLE_PASSWORD: usize = 8;

/// `identity`'s certificate and key, and the CA's certificate (`ca_der`), as a PKCS#12 bundle a
/// browser imports (issue #15: the staff's certificate for the staff panel over HTTPS). PBES2
/// with AES-256-CBC and HMAC-SHA256, p12-keystore's defaults, which current browsers (NSS) and
/// OpenSSL 3 read.
pub fn pkcs12(identity: &Identity, ca_der: &[u8], password: &str) -> Result<Vec<u8>, CertError> {
    use p12_keystore::{Certificate, KeyStore, KeyStoreEntry, PrivateKey, PrivateKeyChain};
    if password.chars().count() < MIN_BUNDLE_PASSWORD {
        return Err(CertError::Parse(format!(
            "a bundle password has at least {MIN_BUNDLE_PASSWORD} characters"
        )));
    }
    let p12 = |e: p12_keystore::error::Error| CertError::Parse(format!("PKCS#12: {e}"));
    let cert_der = identity.cert_der()?;
    let leaf = Certificate::from_der(&cert_der).map_err(p12)?;
    let ca = Certificate::from_der(ca_der).map_err(p12)?;
    let key = PrivateKey::from_der(&identity.key_der()?).map_err(p12)?;
    let key_id = crate::identity::fingerprint(&cert_der).0;
    let chain = PrivateKeyChain::new(&key_id[..20], key, [leaf, ca]);
    let mut store = KeyStore::new();
    store.add_entry(
        &crate::identity::role_of(&cert_der)
            .map(|r| r.common_name().to_string())
            .unwrap_or_else(|_| "identity".into()),
        KeyStoreEntry::PrivateKeyChain(chain),
    );
    store.writer(password).write().map_err(p12)
}

/// Write `bytes` to a new file `path` (mode 0600; refused if it exists): a bundle holds a key.
pub fn write_secret(path: &Path, bytes: &[u8]) -> Result<(), CertError> {
    write_new(path, bytes, 0o600)
}

/// Make sure a PKI folder exists: create it on first use (the demo's dev certificates).
/// Returns whether anything was created. A folder made before a role existed (the router's,
/// issue #18) gets that role's certificate from its own CA, keeping every other one.
pub fn ensure_dev_pki(dir: &Path) -> Result<bool, CertError> {
    let missing: Vec<Role> = Role::ALL
        .into_iter()
        .filter(|r| !dir.join(format!("{}.pem", r.common_name())).exists())
        .collect();
    if !dir.join("ca.pem").exists() {
        Pki::create_dir(dir, 30)?;
        return Ok(true);
    }
    if missing.is_empty() {
        return Ok(false);
    }
    let pki = Pki::load(dir)?;
    for role in missing {
        write_identity(dir, role.common_name(), &pki.issue(role, 30, &[])?)?;
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pem_round_trips_and_keys_are_private() {
        let dir = std::env::temp_dir().join(format!("certs-test-{}", std::process::id()));
        let pki = Pki::create_dir(&dir, 7).unwrap();
        let site = load_identity(&dir, "site").unwrap();
        assert!(site.cert_der().unwrap().len() > 200);
        assert!(site.key_der().unwrap().len() > 100);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = fs::metadata(dir.join("operator.key"))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        let again = Pki::load(&dir).unwrap();
        assert_eq!(again.ca().cert_pem, pki.ca().cert_pem);
        // Issuing under the CA's name (or any existing one) is refused and changes nothing.
        let ca_key = fs::read(dir.join("ca.key")).unwrap();
        let id = pki.issue(Role::Operator, 1, &[]).unwrap();
        let e = write_identity(&dir, "ca", &id).unwrap_err().to_string();
        assert!(e.contains("ca.pem") && e.contains("already exists"), "{e}");
        assert!(write_identity(&dir, "operator", &id).is_err());
        assert_eq!(fs::read(dir.join("ca.key")).unwrap(), ca_key);
        assert_eq!(Pki::load(&dir).unwrap().ca().cert_pem, pki.ca().cert_pem);
        // A key never prints.
        let shown = format!("{id:?}");
        assert!(shown.contains("BEGIN CERTIFICATE"), "{shown}");
        assert!(!shown.contains("PRIVATE KEY"), "{shown}");
        assert!(!ensure_dev_pki(&dir).unwrap(), "existing folder is reused");
        // A folder from before the router role gets the router's certificate from its own CA,
        // and nothing else changes.
        let operator = fs::read(dir.join("operator.pem")).unwrap();
        fs::remove_file(dir.join("router.pem")).unwrap();
        fs::remove_file(dir.join("router.key")).unwrap();
        assert!(ensure_dev_pki(&dir).unwrap());
        let router = load_identity(&dir, "router").unwrap().cert_der().unwrap();
        let ca_der = pem_to_der(&pki.ca().cert_pem, "CERTIFICATE").unwrap();
        let now = crate::identity::unix_now();
        for usage in [
            crate::identity::Usage::Client,
            crate::identity::Usage::Server,
        ] {
            let peer = crate::verify_peer(&router, &ca_der, now, usage).unwrap();
            assert_eq!(peer.role, Role::Router);
        }
        assert_eq!(fs::read(dir.join("operator.pem")).unwrap(), operator);
        assert_eq!(fs::read(dir.join("ca.key")).unwrap(), ca_key);
        fs::remove_dir_all(&dir).unwrap();
        assert!(pem_to_der("nothing here", "CERTIFICATE").is_err());
    }

    #[test]
    fn pem_is_read_strictly_and_keys_are_wiped_on_drop() {
        let pki = Pki::create("test-ca", 1).unwrap();
        for role in Role::ALL {
            let id = pki.issue(role, 1, &[]).unwrap();
            let der = id.cert_der().unwrap();
            // The first block of the label asked for, whatever comes before it.
            let both = format!("{}{}", id.key_pem, id.cert_pem);
            assert_eq!(pem_to_der(&both, "CERTIFICATE").unwrap(), der);
            // The hand-written parser before took the first of these, decoding whatever it made of
            // it: it stopped at the first `=`.
            let lines: Vec<&str> = id.cert_pem.lines().collect();
            let with = |line: String| {
                let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
                l[1] = line;
                l.join("\n")
            };
            let padded_early = with(format!("{}={}", &lines[1][..10], &lines[1][11..]));
            let bad_char = with(format!("{}*{}", &lines[1][..10], &lines[1][11..]));
            let cut = lines[..lines.len() - 1].join("\n");
            for (what, text, label) in [
                ("padding inside the body", padded_early, "CERTIFICATE"),
                ("bad base64", bad_char, "CERTIFICATE"),
                ("no end line", cut, "CERTIFICATE"),
                ("unknown label", id.cert_pem.clone(), "CERTIFICAT"),
                ("wrong label", id.cert_pem.clone(), "PRIVATE KEY"),
            ] {
                assert!(
                    pem_to_der(&text, label).is_err(),
                    "{role:?}: {what} accepted"
                );
            }
        }
        // Keys wipe themselves when dropped (checked by the type: `ZeroizeOnDrop`).
        fn wiped_on_drop<T: zeroize::ZeroizeOnDrop>() {}
        wiped_on_drop::<Identity>();
        wiped_on_drop::<gateway_core::gate::SessionKey>();
        wiped_on_drop::<zeroize::Zeroizing<Vec<u8>>>();
    }
}

/// Paths of the PEM files a gateway presents and trusts.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// The trusted CA.
    pub ca: String,
    /// This gateway's certificate.
    pub cert: String,
    /// This gateway's private key.
    pub key: String,
}

impl TlsFiles {
    /// `DIR/ca.pem`, `DIR/<name>.pem`, `DIR/<name>.key`.
    pub fn in_dir(dir: &Path, name: &str) -> Self {
        let p = |f: String| dir.join(f).display().to_string();
        TlsFiles {
            ca: p("ca.pem".into()),
            cert: p(format!("{name}.pem")),
            key: p(format!("{name}.key")),
        }
    }
}
