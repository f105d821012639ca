//! Stock zenoh routers between the gateways (issue #18): `zenohd` from crates.io, the version
//! the gateways link (1.10.2), built with only the QUIC link, started with the configuration
//! `gateway_link::zenoh_config::router` writes (mutual TLS with the PKI's `router`
//! certificate, the routers' access-control list).
//!
//! The binary is `$TSG_ZENOHD`, or `target/zenohd/bin/zenohd` in this workspace, installed
//! there on first use with [`INSTALL`] (what `.ci/run` does before the tests, so that no test
//! waits for the build).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::Context;
use gateway_link::zenoh_config::{self, TlsFiles};

/// The key name of the development PKI's one site (its certificate has only the loopback
/// names): what [`Router::start`] serves.
pub const DEV_SITE: &str = "localhost";

/// The zenohd release: the zenoh version in `Cargo.lock` (the wire protocol must match).
pub const ZENOHD_VERSION: &str = "1.10.2";

/// How zenohd is installed: pinned, with its own lock file, only the QUIC link (zenohd's
/// default features pull in every link and the shared-memory transport), into
/// `target/zenohd`, built in `target/zenohd-build` (as `.ci/run` does).
pub const INSTALL: &str = "cargo install zenohd@1.10.2 --locked --no-default-features \
                           --features zenoh/transport_quic --root target/zenohd";

/// [`INSTALL`]'s arguments after `cargo`, without the folders.
const INSTALL_ARGS: [&str; 6] = [
    "install",
    "zenohd@1.10.2",
    "--locked",
    "--no-default-features",
    "--features",
    "zenoh/transport_quic",
];

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the harness crate is in the workspace")
        .to_path_buf()
}

/// The zenohd binary, installed on first use. `Err` says what to install.
pub fn zenohd() -> anyhow::Result<PathBuf> {
    static FOUND: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    FOUND
        .get_or_init(|| find_or_install().map_err(|e| format!("{e:#}")))
        .clone()
        .map_err(anyhow::Error::msg)
}

fn find_or_install() -> anyhow::Result<PathBuf> {
    if let Some(p) = std::env::var_os("TSG_ZENOHD") {
        let p = PathBuf::from(p);
        check_version(&p)?;
        return Ok(p);
    }
    let root = workspace();
    let bin = root.join("target/zenohd/bin/zenohd");
    if check_version(&bin).is_err() {
        eprintln!("zenohd {ZENOHD_VERSION} not in target/zenohd: {INSTALL} (a few minutes, once)");
        let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
            .args(INSTALL_ARGS)
            .arg("--root")
            .arg(root.join("target/zenohd"))
            .arg("--target-dir")
            .arg(root.join("target/zenohd-build"))
            .current_dir(&root)
            .status()
            .context("running cargo install zenohd")?;
        anyhow::ensure!(status.success(), "`{INSTALL}` failed: {status}");
    }
    check_version(&bin)?;
    Ok(bin)
}

fn check_version(bin: &Path) -> anyhow::Result<()> {
    let out = Command::new(bin)
        .arg("--version")
        .output()
        .with_context(|| {
            format!(
                "{}: not runnable; install it with `{INSTALL}`",
                bin.display()
            )
        })?;
    let text = String::from_utf8_lossy(&out.stdout);
    anyhow::ensure!(
        text.contains(ZENOHD_VERSION),
        "{}: {text:?} is not zenohd {ZENOHD_VERSION}; install it with `{INSTALL}`",
        bin.display()
    );
    Ok(())
}

/// The scheduling a router runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Priority {
    /// As `zenohd` starts by default (SCHED_OTHER, nice 0).
    Normal,
    /// SCHED_FIFO at the priority the gateways give their own zenoh threads
    /// (`gateway_link::rt::ZENOH_PRIORITY`), through `chrt`: a router sharing a host with the
    /// site's loop and its video encoder then does not wait behind them (docs/scale.md).
    Realtime,
}

/// Wait until every site in `names` answers its handshake key at `endpoint` (a router, or the
/// site itself), asking as the console whose certificate is `files`; the client's own open is
/// retried too (a fresh site in a fresh network namespace was seen to refuse the first opens for
/// about 10 s in a debug build). Each round costs each site that hears it one refused handshake
/// (`expected a Hello`), which its report counts.
pub fn wait_for_sites(
    files: &TlsFiles,
    endpoint: &str,
    names: &[&str],
    within: Duration,
) -> anyhow::Result<()> {
    use zenoh::Wait;
    let start = Instant::now();
    let config = zenoh_config::remote(files, &[endpoint.to_string()], 3000, 1000);
    let z = loop {
        let open = zenoh::open(
            zenoh::Config::from_json5(&config.to_string()).map_err(|e| anyhow::anyhow!("{e}"))?,
        )
        .wait();
        match open {
            Ok(z) => break z,
            Err(e) if start.elapsed() >= within => {
                anyhow::bail!("a client of {endpoint} within {within:?}: {e}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    };
    let mut waiting: Vec<&str> = names.to_vec();
    while start.elapsed() < within && !waiting.is_empty() {
        let mut still = Vec::new();
        for name in waiting {
            let replies = z
                .get(gateway_core::protocol::keys::handshake(name)?)
                .target(zenoh::query::QueryTarget::All)
                .consolidation(zenoh::query::ConsolidationMode::None)
                .payload(b"are you there".to_vec())
                .timeout(Duration::from_millis(1000))
                .wait()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            if !matches!(
                replies.recv_timeout(Duration::from_millis(1000)),
                Ok(Some(_))
            ) {
                still.push(name);
            }
        }
        waiting = still;
        if !waiting.is_empty() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let _ = z.close().wait();
    anyhow::ensure!(
        waiting.is_empty(),
        "sites {waiting:?} did not answer at {endpoint} within {within:?}"
    );
    Ok(())
}

/// How a router starts, beyond its name, its port and whom it dials.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RouterOptions {
    /// The key names of the sites it carries: its access-control list gives each site
    /// certificate its own space only (`router_access_control`). Default: the development PKI's
    /// one site, [`DEV_SITE`].
    pub sites: Vec<String>,
    /// Its scheduling. Default: [`Priority::Normal`], as `zenohd` starts.
    pub priority: Priority,
    /// Offer QUIC datagrams on every hop (`zenoh_config::router`'s `datagrams`), for a scenario
    /// whose gateways offer them too. Default off, as the gateways (docs/netem.md).
    pub datagrams: bool,
}

impl Default for RouterOptions {
    fn default() -> Self {
        RouterOptions {
            sites: vec![DEV_SITE.to_string()],
            priority: Priority::Normal,
            datagrams: false,
        }
    }
}

impl RouterOptions {
    /// For the sites whose key names are `sites`, otherwise the default.
    pub fn for_sites(sites: &[&str]) -> Self {
        RouterOptions {
            sites: sites.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }
}

/// A running zenohd, killed when dropped.
pub struct Router {
    child: Option<Child>,
    /// Where consoles and other routers dial it: `quic/127.0.0.1:<port>`.
    pub endpoint: String,
    /// Its log (stderr).
    pub log: PathBuf,
}

impl Router {
    /// Start zenohd as `name` in `dir`, with the PKI in `pki` (its `router` certificate),
    /// listening on loopback `port` and dialling `connect` (the site, other routers), for the
    /// development PKI's one site (key name `localhost`). Returns once it listens.
    pub fn start(
        pki: &Path,
        dir: &Path,
        name: &str,
        port: u16,
        connect: &[String],
    ) -> anyhow::Result<Router> {
        Self::start_with(pki, dir, name, port, connect, &RouterOptions::default())
    }

    /// As [`Router::start`], with `options`.
    pub fn start_with(
        pki: &Path,
        dir: &Path,
        name: &str,
        port: u16,
        connect: &[String],
        options: &RouterOptions,
    ) -> anyhow::Result<Router> {
        let bin = zenohd()?;
        let endpoint = format!("quic/127.0.0.1:{port}");
        let config = zenoh_config::router(
            &TlsFiles::in_dir(pki, "router"),
            std::slice::from_ref(&endpoint),
            connect,
            1000,
            &options.sites,
            options.datagrams,
        );
        let config_path = dir.join(format!("{name}.json5"));
        std::fs::write(&config_path, serde_json::to_string_pretty(&config)?)?;
        let log = dir.join(format!("{name}.log"));
        let log_file = std::fs::File::create(&log)?;
        let mut command = match options.priority {
            Priority::Normal => Command::new(&bin),
            Priority::Realtime => {
                let mut c = Command::new("chrt");
                c.args(["-f", &gateway_link::rt::ZENOH_PRIORITY.to_string()])
                    .arg(&bin);
                c
            }
        };
        let child = command
            .arg("-c")
            .arg(&config_path)
            .env(
                "RUST_LOG",
                std::env::var("TSG_ZENOHD_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .stdin(Stdio::null())
            // zenohd logs to standard output.
            .stdout(log_file.try_clone()?)
            .stderr(log_file)
            .spawn()
            .with_context(|| bin.display().to_string())?;
        let mut router = Router {
            child: Some(child),
            endpoint,
            log,
        };
        // Listening: the UDP port is taken.
        let start = Instant::now();
        while std::net::UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            if let Some(status) = router
                .child
                .as_mut()
                .and_then(|c| c.try_wait().ok().flatten())
            {
                anyhow::bail!(
                    "zenohd {name} exited with {status}: {}",
                    std::fs::read_to_string(&router.log).unwrap_or_default()
                );
            }
            anyhow::ensure!(
                start.elapsed() < Duration::from_secs(10),
                "zenohd {name} did not listen on {port} within 10 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(router)
    }

    /// Wait until every site in `names` answers its handshake key through this router, asking
    /// as the console whose certificate is `files` (the router dials its sites in the
    /// background, so returning from [`Router::start`] says nothing about them). Each round
    /// costs each site that hears it one refused handshake (`expected a Hello`), which its
    /// report counts.
    pub fn wait_for_sites(
        &self,
        files: &TlsFiles,
        names: &[&str],
        within: Duration,
    ) -> anyhow::Result<()> {
        wait_for_sites(files, &self.endpoint, names, within)
    }

    /// Kill it now (SIGKILL: a router that dies, not one that says goodbye).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        self.kill();
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_install_arguments_are_the_documented_command() {
        let documented: Vec<&str> = super::INSTALL.split_whitespace().collect();
        assert_eq!(documented[0], "cargo");
        assert_eq!(&documented[1..7], &super::INSTALL_ARGS[..]);
        assert_eq!(&documented[7..], ["--root", "target/zenohd"]);
        assert!(super::INSTALL.contains(super::ZENOHD_VERSION));
    }
}
