//! `gateway-site record info | verify | recover | export | replay`: the black box's tools.
//!
//! Exit codes: 0 fine; 1 the recording is altered or damaged, its signer is not trusted, or a
//! replay diverged; 2 bad usage or an unreadable file; 3 (verify) truncated — authentic up to its
//! last checkpoint, nothing after it.

use std::collections::BTreeSet;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use gateway_core::gate::Digest;
use gateway_core::record::journal::{Entry, Replay, ReplayReport};
use gateway_core::record::{self, topics, Integrity};
use gateway_core::supervisor::Supervisor;

use crate::config::SiteConfig;

/// The record tools.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum RecordCommand {
    /// Channels, message counts, duration, header (JSON).
    Info {
        /// The recording.
        file: PathBuf,
    },
    /// Check the hash chain and signatures; with `--ca`, also that the signer's certificate was
    /// issued by that CA for the recording's gateway and was valid from the recording's start to
    /// its last signed checkpoint (without it, only self-consistency is checked).
    Verify {
        /// The recording.
        file: PathBuf,
        /// The CA certificate (PEM) the signer's certificate must chain to.
        #[arg(long)]
        ca: Option<PathBuf>,
        /// The site's configuration file: a signer whose certificate its
        /// `network.revoked_certificates` lists is not trusted.
        #[arg(long, requires = "ca")]
        config: Option<PathBuf>,
    },
    /// Rewrite a truncated recording (after a crash) into a valid, closed file.
    Recover {
        /// The damaged recording.
        file: PathBuf,
        /// Where to write the recovered file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Messages as JSON lines: `{"topic", "log_time_ns", "message"}`.
    Export {
        /// The recording.
        file: PathBuf,
        /// Only this topic (repeatable).
        #[arg(long)]
        topic: Vec<String>,
    },
    /// Feed a site recording's inputs through a fresh supervisor built from the recorded
    /// configuration and report every output or event that differs.
    Replay {
        /// The (site) recording.
        file: PathBuf,
    },
}

/// Run one record tool.
pub fn run(cmd: &RecordCommand) -> ExitCode {
    let path = match cmd {
        RecordCommand::Info { file }
        | RecordCommand::Verify { file, .. }
        | RecordCommand::Recover { file, .. }
        | RecordCommand::Export { file, .. }
        | RecordCommand::Replay { file } => file,
    };
    // Read as it goes, never whole: a day's recording is tens of GB of images (issue #13).
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            return ExitCode::from(2);
        }
    };
    match cmd {
        RecordCommand::Info { .. } => print_json(&record::info_from(file), ExitCode::SUCCESS),
        RecordCommand::Verify { ca, config, .. } => verify(file, ca.as_deref(), config.as_deref()),
        RecordCommand::Recover { out, .. } => recover(file, out),
        RecordCommand::Export { topic, .. } => export(file, topic),
        RecordCommand::Replay { .. } => match replay_from(file) {
            Ok(report) => {
                let code = if report.diverged == 0 {
                    ExitCode::SUCCESS
                } else {
                    ExitCode::from(1)
                };
                print_json(&report, code)
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        },
    }
}

fn print_json<T: serde::Serialize>(v: &T, code: ExitCode) -> ExitCode {
    match serde_json::to_string_pretty(v) {
        Ok(s) => {
            println!("{s}");
            code
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

#[derive(serde::Serialize)]
struct VerifyOutput {
    #[serde(flatten)]
    verification: record::Verification,
    /// What was concluded about the signer's certificate.
    signer: String,
    /// Whether the signer is trusted (issued by `--ca` for this gateway, valid over the
    /// recording, not revoked in `--config`, its key the signing key).
    signer_trusted: Option<bool>,
    /// The UNIX times (s) the certificate was checked at: the recording's start and its last
    /// signed checkpoint. They are the writer's own clock, recorded and signed but not attested
    /// by anyone else: a recording cannot prove when it was made, so one signed with a key
    /// that later leaked can claim any time (the revocation list says which keys to doubt).
    signer_checked_at_unix_s: Option<[i64; 2]>,
}

fn verify(src: impl std::io::Read, ca: Option<&Path>, config: Option<&Path>) -> ExitCode {
    let v = record::verify_from(src);
    let at = checked_at(&v);
    let (signer, trusted) = match ca {
        None => (
            "not checked (pass --ca to check the signer)".to_string(),
            None,
        ),
        Some(ca) => match revoked_in(config).and_then(|revoked| check_signer(&v, ca, &revoked)) {
            Ok(role) => (
                format!("certificate of role {role} issued by the CA, valid over the recording"),
                Some(true),
            ),
            Err(e) => (format!("NOT TRUSTED: {e}"), Some(false)),
        },
    };
    let code = match (v.integrity, trusted) {
        (_, Some(false)) | (Integrity::Altered, _) => ExitCode::from(1),
        (Integrity::Truncated, _) => ExitCode::from(3),
        (Integrity::Intact, _) => ExitCode::SUCCESS,
    };
    print_json(
        &VerifyOutput {
            verification: v,
            signer,
            signer_trusted: trusted,
            signer_checked_at_unix_s: ca.map(|_| at),
        },
        code,
    )
}

/// The certificates a site's configuration file revokes (none without one).
fn revoked_in(config: Option<&Path>) -> Result<BTreeSet<Digest>, String> {
    match config {
        None => Ok(BTreeSet::new()),
        Some(path) => SiteConfig::load(path)
            .map(|c| c.policy().revoked)
            .map_err(|e| format!("{}: {e}", path.display())),
    }
}

/// When the signer's certificate must have been valid: from the recording's start to its last
/// signed checkpoint (UNIX s; the start alone when nothing is signed).
fn checked_at(v: &record::Verification) -> [i64; 2] {
    let s = |ns: u64| (ns / 1_000_000_000) as i64;
    [
        s(v.started_unix_ns),
        s(v.verified_until_ns.max(v.started_unix_ns)),
    ]
}

fn check_signer(
    v: &record::Verification,
    ca: &Path,
    revoked: &BTreeSet<Digest>,
) -> Result<String, String> {
    let pem = std::fs::read_to_string(ca).map_err(|e| format!("{}: {e}", ca.display()))?;
    let ca_der = certs::pki::pem_to_der(&pem, "CERTIFICATE").map_err(|e| e.to_string())?;
    // Checked as what it is (the site's a server certificate, every other role's a client's),
    // then against the gateway the recording names.
    let usage = match certs::identity::role_of(&v.certificate) {
        Ok(certs::Role::Site) => certs::identity::Usage::Server,
        _ => certs::identity::Usage::Client,
    };
    // The certificate must have been valid over everything its key signed: at the start and at
    // the last checkpoint (before, only at the start: a recording that went on after its
    // certificate expired verified; issue #13, defect 6).
    let [start, until] = checked_at(v);
    let valid_at = |at: i64, when: &str| {
        certs::identity::verify_peer(&v.certificate, &ca_der, at, usage)
            .map_err(|e| format!("{e} (at {at}, when the recording says it {when})"))
    };
    let peer = valid_at(start, "started")?;
    valid_at(until, "last signed a checkpoint")?;
    if peer.public_key != v.public_key {
        return Err("the signing key is not the certificate's key".into());
    }
    if revoked.contains(&certs::identity::fingerprint(&v.certificate)) {
        return Err(
            "the signer's certificate is revoked in the site's configuration: what \
                    its key signed cannot be told from what was forged with it after it leaked"
                .into(),
        );
    }
    // The signer's role must be the gateway's the recording says it is: any certificate of the
    // CA could otherwise sign a "site" recording (issue #13, defect 6).
    let role = peer.role.common_name();
    let fits = match v.gateway.as_str() {
        "site" => peer.role == certs::Role::Site,
        "remote" => matches!(peer.role, certs::Role::Operator | certs::Role::Observer),
        _ => false,
    };
    if !fits {
        return Err(format!(
            "a {:?} recording signed by a certificate of role {role}",
            v.gateway
        ));
    }
    Ok(role.to_string())
}

fn recover(src: impl std::io::Read, out: &Path) -> ExitCode {
    let file = match std::fs::File::create(out) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {}: {e}", out.display());
            return ExitCode::from(2);
        }
    };
    match record::recover_from(src, std::io::BufWriter::new(file)) {
        Ok((mut w, r)) => {
            if let Err(e) = std::io::Write::flush(&mut w) {
                eprintln!("error: {}: {e}", out.display());
                return ExitCode::from(2);
            }
            print_json(&r, ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn export(src: impl std::io::Read, only: &[String]) -> ExitCode {
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    match export_to(src, only, &mut out) {
        Ok(None) => ExitCode::SUCCESS,
        Ok(Some(e)) => {
            eprintln!("warning: reading stopped early: {e}");
            ExitCode::SUCCESS
        }
        Err(_) => ExitCode::from(2),
    }
}

/// `record export`'s JSON lines into `out`, one message at a time; says why reading stopped
/// early, if it did.
fn export_to(
    src: impl std::io::Read,
    only: &[String],
    out: &mut impl std::io::Write,
) -> std::io::Result<Option<String>> {
    let mut failed = None;
    let end = record::read(src, |item| {
        let record::Item::Message(channel, m) = item else {
            return ControlFlow::Continue(());
        };
        if !only.is_empty() && !only.contains(&m.topic) {
            return ControlFlow::Continue(());
        }
        // The images are protobuf (`foxglove.CompressedImage`): printed in the schema's JSON
        // form.
        let image = (channel.message_encoding == "protobuf"
            && channel
                .schema
                .as_ref()
                .is_some_and(|s| s.0 == "foxglove.CompressedImage"))
        .then(|| record::proto::CompressedImage::decode(&m.data).ok())
        .flatten();
        let message: serde_json::Value = match image {
            Some(image) => image.to_json(),
            None => serde_json::from_slice(&m.data)
                .unwrap_or_else(|_| serde_json::Value::String(record::hex(&m.data))),
        };
        let line =
            serde_json::json!({ "topic": m.topic, "log_time_ns": m.log_time, "message": message });
        match writeln!(out, "{line}") {
            Ok(()) => ControlFlow::Continue(()),
            Err(e) => {
                failed = Some(e);
                ControlFlow::Break(())
            }
        }
    });
    match failed {
        Some(e) => Err(e),
        None => Ok(end.error),
    }
}

/// Replay a site recording (also used by the tests and the harness).
pub fn replay(buf: &[u8]) -> Result<ReplayReport, String> {
    replay_from(buf)
}

/// [`replay`] from one reading of `src`: every message is verified and replayed in the same
/// pass, so what is replayed is what was verified, whatever the file's size and even if it is
/// changed while being read.
pub fn replay_from(src: impl std::io::Read) -> Result<ReplayReport, String> {
    let mut verifier = record::Verifier::new();
    let mut replay: Option<Replay> = None;
    let mut events = Vec::new();
    let mut failed: Option<String> = None;
    let end = record::read(src, |item| {
        let record::Item::Message(_, m) = item else {
            return ControlFlow::Continue(());
        };
        if verifier.message(&m).is_break() {
            return ControlFlow::Break(());
        }
        // After a message that cannot be replayed, the file is still read to the end: an
        // altered recording is reported as such, as `record verify` would.
        if failed.is_none() {
            let fed = match &mut replay {
                None => start_replay(&m).map(|r| replay = Some(r)),
                Some(r) => feed(r, &mut events, &m),
            };
            failed = fed.err();
        }
        ControlFlow::Continue(())
    });
    // Only what the signatures cover is replayed: an altered file is refused, not re-derived
    // (issue #13: replay did not verify first). A truncated one replays up to its end.
    if verifier.finish(&end).integrity == Integrity::Altered {
        return Err("the recording is altered (`record verify` says where); not replayed".into());
    }
    if let Some(e) = failed {
        return Err(e);
    }
    let mut r = replay.ok_or("no recording header")?;
    for e in &events {
        r.event(e);
    }
    Ok(r.finish())
}

/// The replay a site recording's header (its first message) describes.
fn start_replay(first: &record::RecordedMessage) -> Result<Replay, String> {
    let header: record::Header = (first.topic == topics::SESSION)
        .then(|| serde_json::from_slice(&first.data).ok())
        .flatten()
        .ok_or("no recording header")?;
    if header.gateway != "site" {
        return Err(format!(
            "a {} recording has no supervisor journal to replay",
            header.gateway
        ));
    }
    let extra = &header.extra;
    let text = |k: &str| {
        extra
            .get(k)
            .and_then(|v| v.as_str())
            .ok_or(format!("the header lacks {k}"))
    };
    let config = SiteConfig::from_toml_with_arm(
        text("config_toml")?,
        Path::new("."),
        Some(text("arm_toml")?),
    )
    .map_err(|e| format!("recorded configuration: {e}"))?;
    let q0: Vec<f64> = serde_json::from_value(extra["q0"].clone()).map_err(|e| e.to_string())?;
    let drives0: [f64; 2] =
        serde_json::from_value(extra["drives0"].clone()).map_err(|e| e.to_string())?;
    if q0.len() != 7 {
        return Err("q0 must have 7 joints".into());
    }
    let q0 = gateway_core::kinematics::JointVector::from_column_slice(&q0);
    let gate = gateway_core::gate::Gate::with_policy(config.policy());
    let sup = Supervisor::new(config.settings, config.arm, q0, (drives0[0], drives0[1]));
    Ok(Replay::with_gate(gate, sup))
}

/// The topics whose messages are journal entries.
const ENTRY_TOPICS: [&str; 8] = [
    topics::SITE_COMMAND,
    topics::SITE_TICK,
    topics::SITE_SESSION,
    topics::SITE_STAFF,
    topics::SITE_LATENCY,
    topics::SITE_FRAME,
    topics::SITE_GATE,
    topics::SITE_PROCTOR,
];

/// One message after the header: a journal entry replayed now, or an event kept to compare at
/// the end.
fn feed(
    r: &mut Replay,
    events: &mut Vec<serde_json::Value>,
    m: &record::RecordedMessage,
) -> Result<(), String> {
    if ENTRY_TOPICS.contains(&m.topic.as_str()) {
        let entry: Entry = serde_json::from_slice(&m.data)
            .map_err(|e| format!("{} at {}: {e}", m.topic, m.log_time))?;
        r.entry(&entry);
    } else if m.topic == topics::SITE_EVENT {
        let v: serde_json::Value = serde_json::from_slice(&m.data).map_err(|e| e.to_string())?;
        events.push(v.get("event").cloned().unwrap_or_default());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// A closed recording that says it is `gateway`'s, signed with `identity` from `pki`.
    fn recording(dir: &Path, pki: &Path, gateway: &str, identity: &str) -> Vec<u8> {
        let id = certs::pki::load_identity(pki, identity).unwrap();
        let signer = Arc::new(certs::session::Signer::new(&id).unwrap());
        let path = dir.join(format!("{gateway}-{identity}.mcap"));
        let rec = gateway_link::recorder::Recorder::start(
            &path,
            gateway,
            &[],
            serde_json::json!({}),
            signer,
            std::time::Instant::now(),
            gateway_link::recorder::RecorderOptions::default(),
        )
        .unwrap();
        rec.finish();
        std::fs::read(&path).unwrap()
    }

    #[test]
    fn the_signer_must_have_the_role_of_the_gateway_the_recording_names() {
        let dir = std::env::temp_dir().join(format!("tsg-verify-role-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let pki = dir.join("pki");
        certs::Pki::create_dir(&pki, 2).unwrap();
        let ca = pki.join("ca.pem");
        let check = |gateway: &str, identity: &str| {
            let buf = recording(&dir, &pki, gateway, identity);
            let v = record::verify(&buf);
            assert_eq!(v.integrity, Integrity::Intact, "{gateway} by {identity}");
            check_signer(&v, &ca, &BTreeSet::new())
        };
        assert_eq!(check("site", "site").unwrap(), "site");
        assert_eq!(check("remote", "operator").unwrap(), "operator");
        let e = check("site", "operator").unwrap_err();
        assert!(e.contains("role operator"), "{e}");
        assert!(check("remote", "site").is_err());
        assert!(check("remote", "staff").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn export_prints_an_image_in_the_schemas_json_form_and_json_as_it_is() {
        use base64::Engine;
        let header = record::Header {
            format: record::FORMAT.into(),
            file_id: record::hex(&[7; 16]),
            gateway: "site".into(),
            epoch_unix_ns: 0,
            public_key: String::new(),
            certificate: String::new(),
            extra: serde_json::json!({}),
        };
        let channels = [record::schema::SITE_FLUORO_A, record::schema::SITE_EVENT];
        let mut w = record::RecordWriter::create(
            std::io::Cursor::new(Vec::new()),
            [7; 16],
            &channels,
            &header,
            0,
        )
        .unwrap();
        let jpeg = [0xff, 0xd8, 0xff, 0xe0, 1, 2, 3];
        let image =
            record::proto::CompressedImage::encode_parts(1_500_000_000, "plane_A", &jpeg, "jpeg");
        w.write(topics::SITE_FLUORO_A, 1_500_000_000, &image)
            .unwrap();
        w.write(topics::SITE_EVENT, 1_600_000_000, br#"{"message":"x"}"#)
            .unwrap();
        // A damaged image is printed as its bytes in hex, not dropped.
        w.write(topics::SITE_FLUORO_A, 1_700_000_000, &[0x0b])
            .unwrap();
        let buf = w
            .finish(2_000_000_000, &|_| vec![0; 8])
            .unwrap()
            .into_inner();
        let mut out = Vec::new();
        assert_eq!(export_to(&buf[..], &[], &mut out).unwrap(), None);
        let lines: Vec<serde_json::Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let of = |topic: &str| -> Vec<&serde_json::Value> {
            lines
                .iter()
                .filter(|l| l["topic"] == topic)
                .map(|l| &l["message"])
                .collect()
        };
        let images = of(topics::SITE_FLUORO_A);
        assert_eq!(images.len(), 2);
        assert_eq!(
            images[0],
            &serde_json::json!({
                "timestamp": {"sec": 1, "nsec": 500_000_000},
                "frame_id": "plane_A",
                "format": "jpeg",
                "data": base64::engine::general_purpose::STANDARD.encode(jpeg),
            })
        );
        assert_eq!(images[1], &serde_json::json!("0b"));
        assert_eq!(
            of(topics::SITE_EVENT),
            [&serde_json::json!({"message": "x"})]
        );
        // --topic keeps only that channel.
        let mut out = Vec::new();
        export_to(&buf[..], &[topics::SITE_EVENT.to_string()], &mut out).unwrap();
        assert_eq!(String::from_utf8(out).unwrap().lines().count(), 1);
    }

    #[test]
    fn an_altered_recording_is_not_replayed() {
        let e = replay(b"not a recording at all").unwrap_err();
        assert!(e.contains("altered"), "{e}");
    }
}
