//! The staff's PKCS#12 bundle (`certs bundle`, issue #15), read back by OpenSSL, an independent
//! PKCS#12 reader (Debian's `openssl`, which `.ci/run` installs): the certificate, the key that
//! matches it, and the CA, under the password and only under it.

use std::process::Command;

fn openssl(args: &[&str]) -> std::process::Output {
    Command::new("openssl")
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!("this test reads the bundle with OpenSSL ({e}): apt-get install openssl")
        })
}

#[test]
fn the_bundle_holds_the_certificate_its_key_and_the_ca_under_its_password() {
    let dir = std::env::temp_dir().join(format!("certs-bundle-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    certs::Pki::create_dir(&dir, 3).unwrap();
    let id = certs::pki::load_identity(&dir, "staff").unwrap();
    let ca = certs::pki::load_identity_cert(&dir, "ca").unwrap();
    assert!(certs::pki::pkcs12(&id, &ca, "short").is_err());
    let password = "correct horse battery";
    let bundle = certs::pki::pkcs12(&id, &ca, password).unwrap();
    let path = dir.join("staff.p12");
    certs::pki::write_secret(&path, &bundle).unwrap();
    assert!(
        certs::pki::write_secret(&path, &bundle).is_err(),
        "replaced"
    );
    let p = path.to_str().unwrap();
    let pass = format!("pass:{password}");
    // The certificates: the staff's and the CA's, PEM, as in the PKI folder.
    let out = openssl(&["pkcs12", "-in", p, "-passin", &pass, "-nokeys"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let body = |pem: &str| -> String {
        pem.lines()
            .filter(|l| !l.starts_with("-----"))
            .collect::<String>()
    };
    assert!(body(&text).contains(&body(&id.cert_pem)), "{text}");
    let ca_pem = std::fs::read_to_string(dir.join("ca.pem")).unwrap();
    assert!(body(&text).contains(&body(&ca_pem)), "{text}");
    // The key: the one that matches the certificate.
    let out = openssl(&["pkcs12", "-in", p, "-passin", &pass, "-nocerts", "-nodes"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let key = dir.join("from-bundle.key");
    std::fs::write(&key, &out.stdout).unwrap();
    let from_bundle = openssl(&["pkey", "-in", key.to_str().unwrap(), "-pubout"]);
    let from_cert = openssl(&[
        "x509",
        "-in",
        dir.join("staff.pem").to_str().unwrap(),
        "-pubkey",
        "-noout",
    ]);
    assert!(from_bundle.status.success() && from_cert.status.success());
    assert!(!from_bundle.stdout.is_empty());
    assert_eq!(from_bundle.stdout, from_cert.stdout);
    // A wrong password opens nothing.
    let out = openssl(&[
        "pkcs12",
        "-in",
        p,
        "-passin",
        "pass:wrong password",
        "-nokeys",
    ]);
    assert!(!out.status.success());
    let _ = std::fs::remove_dir_all(&dir);
}
