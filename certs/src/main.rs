//! `certs`: create and inspect the gateways' PKI.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Create the CA and per-role certificates for the telesurgery gateways.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Create a CA and one certificate per role (site, operator, staff, observer, router) in DIR.
    Create {
        /// Output folder (created; keys are written with mode 0600).
        #[arg(long)]
        out: PathBuf,
        /// Validity in days.
        #[arg(long, default_value_t = 30)]
        days: i64,
    },
    /// Issue one more certificate from an existing CA folder.
    Issue {
        /// The CA folder (ca.pem, ca.key).
        #[arg(long)]
        ca_dir: PathBuf,
        /// Role: site, operator, staff, observer or router.
        #[arg(long)]
        role: String,
        /// Output name (writes NAME.pem and NAME.key into the CA folder).
        #[arg(long)]
        name: String,
        /// Validity in days.
        #[arg(long, default_value_t = 30)]
        days: i64,
        /// Extra subject alternative names (DNS names or IP addresses); site certificates only.
        #[arg(long)]
        san: Vec<String>,
    },
    /// Bundle an identity (NAME.pem, NAME.key) with the CA as PKCS#12 for a browser to import:
    /// the staff's certificate for the staff panel over HTTPS (docs/staff-panel.md).
    Bundle {
        /// The folder with ca.pem, NAME.pem and NAME.key.
        #[arg(long)]
        ca_dir: PathBuf,
        /// The identity's name (e.g. staff).
        #[arg(long)]
        name: String,
        /// A file whose first line is the bundle's password (not on the command line, where
        /// other users of the machine could read it).
        #[arg(long)]
        password_file: PathBuf,
        /// Where to write the bundle (refused if it exists).
        #[arg(long)]
        out: PathBuf,
    },
    /// Verify a certificate against a CA and print its role.
    Verify {
        /// The CA certificate (PEM).
        #[arg(long)]
        ca: PathBuf,
        /// The certificate to check (PEM).
        cert: PathBuf,
    },
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Create { out, days } => {
            certs::Pki::create_dir(&out, days)?;
            println!(
                "created CA and site/operator/staff/observer/router certificates in {}",
                out.display()
            );
        }
        Command::Issue {
            ca_dir,
            role,
            name,
            days,
            san,
        } => {
            let role = certs::Role::from_common_name(&role).ok_or_else(|| {
                anyhow::anyhow!("unknown role {role:?}: site, operator, staff, observer or router")
            })?;
            let pki = certs::Pki::load(&ca_dir)?;
            let id = pki.issue(role, days, &san)?;
            let (cert, key) = certs::pki::write_identity(&ca_dir, &name, &id)?;
            println!(
                "wrote {} and {}; fingerprint (for network.revoked_certificates) {}",
                cert.display(),
                key.display(),
                certs::identity::fingerprint(&id.cert_der()?)
            );
        }
        Command::Bundle {
            ca_dir,
            name,
            password_file,
            out,
        } => {
            let password = std::fs::read_to_string(&password_file)
                .map_err(|e| anyhow::anyhow!("{}: {e}", password_file.display()))?;
            let password = password.lines().next().unwrap_or("");
            let id = certs::pki::load_identity(&ca_dir, &name)?;
            let ca = certs::pki::load_identity_cert(&ca_dir, "ca")?;
            let bundle = certs::pki::pkcs12(&id, &ca, password)?;
            certs::pki::write_secret(&out, &bundle)?;
            println!(
                "wrote {} ({} bytes, PKCS#12: {name}'s certificate and key, and the CA); import it into the browser of the screen that shows the panel",
                out.display(),
                bundle.len()
            );
        }
        Command::Verify { ca, cert } => {
            let read = |p: &PathBuf| {
                std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
            };
            let ca_der = certs::pki::pem_to_der(&read(&ca)?, "CERTIFICATE")?;
            let der = certs::pki::pem_to_der(&read(&cert)?, "CERTIFICATE")?;
            // The site is the server; every other role a client (`Pki::issue`).
            let usage = match certs::identity::role_of(&der) {
                Ok(certs::Role::Site) => certs::identity::Usage::Server,
                _ => certs::identity::Usage::Client,
            };
            let peer = certs::verify_peer(&der, &ca_der, certs::identity::unix_now(), usage)?;
            println!(
                "valid; role {}; fingerprint {}",
                peer.role.common_name(),
                certs::identity::fingerprint(&der)
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
