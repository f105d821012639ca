//! `gateway-site record verify` as an auditor runs it, on recordings signed with a real PKI's
//! site key: the memory it takes whatever the file's size, and when it trusts the signer.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use gateway_core::record::{self, schema, topics, Header, RecordWriter};

const DAY_NS: u64 = 86_400 * 1_000_000_000;

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// A fresh directory with a development PKI whose certificates are valid from a day ago for
/// two days.
fn pki(name: &str) -> (PathBuf, certs::session::Signer) {
    let dir = std::env::temp_dir().join(format!("tsg-record-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    certs::Pki::create_dir(&dir.join("pki"), 2).unwrap();
    let id = certs::pki::load_identity(&dir.join("pki"), "site").unwrap();
    (dir, certs::session::Signer::new(&id).unwrap())
}

/// A closed site recording at `path`: `mib` incompressible 1 MiB images from `start_ns`, a
/// signed checkpoint every four, and the final one at `end_ns`.
fn write(path: &Path, signer: &certs::session::Signer, start_ns: u64, end_ns: u64, mib: u64) {
    let header = Header {
        format: record::FORMAT.into(),
        file_id: record::hex(&[3; 16]),
        gateway: "site".into(),
        epoch_unix_ns: start_ns,
        public_key: record::hex(signer.public_key()),
        certificate: record::hex(signer.cert_der()),
        extra: serde_json::json!({}),
    };
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w =
        RecordWriter::create(file, [3; 16], &schema::SITE_CHANNELS, &header, start_ns).unwrap();
    let sign = |m: &[u8]| signer.sign_record(m).unwrap();
    let rng = ring::rand::SystemRandom::new();
    let mut image = vec![0u8; 1 << 20];
    for i in 0..mib {
        ring::rand::SecureRandom::fill(&rng, &mut image).unwrap();
        let t = start_ns + i * 66_000_000;
        w.write(topics::SITE_FLUORO_A, t, &image).unwrap();
        if (i + 1) % 4 == 0 {
            w.checkpoint(t, &sign).unwrap();
        }
    }
    w.finish(end_ns, &sign).unwrap().flush().unwrap();
}

/// A finished run of the binary: exit code, stdout, stderr, and its peak resident memory.
struct Run {
    code: i32,
    stdout: String,
    stderr: String,
    max_rss_kib: i64,
}

/// `gateway-site record ARGS`, waited for with `wait4` to read the child's own peak memory.
#[allow(clippy::zombie_processes)] // reaped by `wait4` below, which `Child::wait` cannot replace
fn record_cmd(args: &[&str]) -> Run {
    use std::io::Read as _;
    let mut child = Command::new(env!("CARGO_BIN_EXE_gateway-site"))
        .arg("record")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run gateway-site");
    // The JSON report and any message fit in the pipes' buffers: read them after the exit.
    let mut status = 0;
    // SAFETY: a plain out-parameter for wait4.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for this test's own child, once; `status` and `usage` outlive the call.
    let pid = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as libc::pid_t, "wait4");
    let mut stdout = String::new();
    let mut stderr = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    Run {
        code: if libc::WIFEXITED(status) {
            libc::WEXITSTATUS(status)
        } else {
            -1
        },
        stdout,
        stderr,
        max_rss_kib: usage.ru_maxrss,
    }
}

fn report(run: &Run) -> serde_json::Value {
    serde_json::from_str(&run.stdout)
        .unwrap_or_else(|e| panic!("{e}: {} / {}", run.stdout, run.stderr))
}

/// Before issue #13's defect 6 was fixed, `record` read the whole file into memory (and verify
/// then copied every message): a day's recording of tens of GB could not be checked. Measured as
/// a ratio in the same run: the peak resident memory of verify on a 320 MiB recording against a
/// 16 MiB one.
#[test]
fn verify_and_info_of_a_recording_twenty_times_larger_take_the_same_memory() {
    let (dir, signer) = pki("memory");
    let ca = dir.join("pki/ca.pem");
    let now = now_ns();
    let (small, big) = (dir.join("small.mcap"), dir.join("big.mcap"));
    write(&small, &signer, now, now + 2_000_000_000, 16);
    write(&big, &signer, now, now + 30_000_000_000, 320);
    let size = |p: &Path| std::fs::metadata(p).unwrap().len() as f64 / f64::from(1 << 20);
    let verify = |p: &Path| {
        let run = record_cmd(&["verify", p.to_str().unwrap(), "--ca", ca.to_str().unwrap()]);
        let v = report(&run);
        assert_eq!(run.code, 0, "{v}");
        assert_eq!(v["integrity"], "intact", "{v}");
        assert_eq!(v["signer_trusted"], true, "{v}");
        run.max_rss_kib
    };
    let (rss_small, rss_big) = (verify(&small), verify(&big));
    let info = record_cmd(&["info", big.to_str().unwrap()]);
    assert_eq!(info.code, 0, "{}", info.stderr);
    assert_eq!(
        report(&info)["topics"][topics::SITE_FLUORO_A]["messages"],
        320
    );
    eprintln!(
        "peak RSS: verify {} KiB for {:.0} MiB, {} KiB for {:.0} MiB (x{:.2}); info {} KiB",
        rss_small,
        size(&small),
        rss_big,
        size(&big),
        rss_big as f64 / rss_small as f64,
        info.max_rss_kib
    );
    assert!(size(&big) > 300.0);
    assert!(
        (rss_big as f64) <= 1.25 * rss_small as f64,
        "verify: {rss_big} KiB for the large file, {rss_small} KiB for the small one"
    );
    // And well below the file: reading it whole would take at least its size.
    assert!(
        (rss_big as f64) < 0.25 * size(&big) * 1024.0,
        "{rss_big} KiB"
    );
    assert!((info.max_rss_kib as f64) < 0.25 * size(&big) * 1024.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The signer's certificate must have been valid over everything its key signed, and not be
/// revoked in the site's configuration when one is given.
#[test]
fn verify_trusts_a_signer_only_valid_over_the_whole_recording_and_not_revoked() {
    let (dir, signer) = pki("validity");
    let ca = dir.join("pki/ca.pem");
    let now = now_ns();
    let verify = |name: &str, start: u64, end: u64, extra: &[&str]| {
        let path = dir.join(name);
        write(&path, &signer, start, end, 8);
        let mut args = vec![
            "verify",
            path.to_str().unwrap(),
            "--ca",
            ca.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let run = record_cmd(&args);
        (run.code, report(&run))
    };
    let (code, v) = verify("fine.mcap", now, now + 1_000_000_000, &[]);
    assert_eq!(
        (code, &v["signer_trusted"]),
        (0, &serde_json::json!(true)),
        "{v}"
    );
    let at = v["signer_checked_at_unix_s"].as_array().unwrap();
    assert_eq!(at[0].as_u64().unwrap(), now / 1_000_000_000);

    // Said to have started before the certificate was issued.
    let (code, v) = verify("early.mcap", now - 30 * DAY_NS, now - 30 * DAY_NS + 1, &[]);
    assert_eq!(code, 1, "{v}");
    let why = v["signer"].as_str().unwrap();
    assert!(
        why.starts_with("NOT TRUSTED") && why.contains("says it started"),
        "{why}"
    );
    assert_eq!(v["integrity"], "intact", "the chain itself is sound: {v}");

    // Started while it was valid, went on signing after it expired (valid for two days): the
    // start alone was checked before.
    let (code, v) = verify("late.mcap", now, now + 5 * DAY_NS, &[]);
    assert_eq!(code, 1, "{v}");
    let why = v["signer"].as_str().unwrap();
    assert!(why.contains("last signed a checkpoint"), "{why}");

    // Revoked in the site's configuration.
    let fingerprint = certs::identity::fingerprint(signer.cert_der()).to_string();
    let config = dir.join("site.toml");
    let mut f = std::fs::File::create(&config).unwrap();
    writeln!(f, "[network]\nrevoked_certificates = [\"{fingerprint}\"]").unwrap();
    drop(f);
    let (code, v) = verify(
        "revoked.mcap",
        now,
        now + 1,
        &["--config", config.to_str().unwrap()],
    );
    assert_eq!(code, 1, "{v}");
    assert!(v["signer"].as_str().unwrap().contains("revoked"), "{v}");
    // A configuration that revokes another certificate changes nothing.
    std::fs::write(
        &config,
        format!(
            "[network]\nrevoked_certificates = [\"{}\"]\n",
            "ab".repeat(32)
        ),
    )
    .unwrap();
    let (code, v) = verify(
        "other.mcap",
        now,
        now + 1,
        &["--config", config.to_str().unwrap()],
    );
    assert_eq!(
        (code, &v["signer_trusted"]),
        (0, &serde_json::json!(true)),
        "{v}"
    );

    // --config without --ca is a usage error, not a silent pass.
    let path = dir.join("fine.mcap");
    let run = record_cmd(&["verify", path.to_str().unwrap(), "--config", "x.toml"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("--ca"), "{}", run.stderr);
    std::fs::remove_dir_all(&dir).unwrap();
}
