//! The session handshake with the site (a Hello in a zenoh query, an Accept in the reply;
//! `certs::session`) and this session's presence token.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use zenoh::Wait;

use certs::session::{ClientHandshake, Signer};
use certs::{Role, TlsFiles};
use gateway_core::pacing::HelloPacing;
use gateway_core::protocol::keys::{self, SiteKeys};
use gateway_core::protocol::site_clock::SiteClockBound;
use gateway_core::protocol::wire::{self, RemoteToSite, SiteToRemote};
use gateway_core::protocol::SessionId;
use gateway_core::time::Time;

/// The remote never had a session with the site: it could not connect, or the handshake got
/// no answer that verified within the connect timeout. Distinct from every other failure (the
/// command line exits 3 for it), so a harness can tell a link too bad to hand-shake over from a
/// gateway that broke.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct NoSession(pub String);

/// Who this console is: its certificate files, its signing key, the CA, and the role its
/// certificate carries (as the site will read it, not from the file's name).
pub(crate) struct ConsoleIdentity {
    pub(crate) files: TlsFiles,
    pub(crate) signer: Arc<Signer>,
    pub(crate) ca_der: Vec<u8>,
    pub(crate) role: Role,
}

impl ConsoleIdentity {
    /// Load `identity`'s certificate and key and the CA from `pki_dir`; refused unless the
    /// certificate is an operator's or an observer's.
    pub(crate) fn load(pki_dir: &std::path::Path, identity: &str) -> anyhow::Result<Self> {
        let files = TlsFiles::in_dir(pki_dir, identity);
        for f in [&files.ca, &files.cert, &files.key] {
            if !std::path::Path::new(f).is_file() {
                bail!("missing certificate file {f}");
            }
        }
        let id = certs::pki::load_identity(pki_dir, identity)?;
        let signer = Arc::new(Signer::new(&id)?);
        let ca_der = certs::pki::pem_to_der(&std::fs::read_to_string(&files.ca)?, "CERTIFICATE")?;
        let role = certs::identity::role_of(&id.cert_der()?)
            .with_context(|| format!("{}: this console's certificate", files.cert))?;
        if !matches!(role, Role::Operator | Role::Observer) {
            bail!(
                "{}: the certificate carries the role {}; a remote console needs an operator or observer certificate",
                files.cert,
                role.common_name()
            );
        }
        Ok(ConsoleIdentity {
            files,
            signer,
            ca_der,
            role,
        })
    }
}

/// Open the zenoh session to the site over QUIC with mutual TLS ([`NoSession`] when it cannot).
pub(crate) fn open_zenoh(
    files: &TlsFiles,
    config: &super::RemoteSettings,
) -> anyhow::Result<zenoh::Session> {
    let endpoints = if config.datagrams {
        gateway_link::zenoh_config::with_datagrams(&config.connect)
    } else {
        config.connect.clone()
    };
    let zc = gateway_link::zenoh_config::remote(
        files,
        &endpoints,
        config.connect_timeout_ms,
        config.lease_ms,
    );
    let zc = zenoh::Config::from_json5(&zc.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
    zenoh::open(zc).wait().map_err(|e| {
        NoSession(format!(
            "could not connect to the site at {:?}: {e} (is it running, and do both use certificates from the same CA?)",
            config.connect
        ))
        .into()
    })
}

/// A console connected to its site: who it is, its zenoh session, and its first session with
/// the site (from [`connect`]).
pub(crate) struct Connected {
    pub(crate) identity: ConsoleIdentity,
    pub(crate) z: zenoh::Session,
    pub(crate) established: certs::session::Established,
    /// The site's key space, from the Accept's certificate ([`handshake`]).
    pub(crate) space: SiteKeys,
    /// How long the handshake took (after zenoh was open).
    pub(crate) handshake_time: Duration,
}

/// Load `config.identity`, open zenoh and hand-shake with the site named `site_name`
/// ([`NoSession`] when no session could be had).
pub(crate) fn connect(
    config: &super::RemoteSettings,
    site_name: &str,
) -> anyhow::Result<Connected> {
    let identity = ConsoleIdentity::load(&config.pki_dir, &config.identity)?;
    let z = open_zenoh(&identity.files, config)?;
    let asked = Instant::now();
    let (established, space) = handshake(
        &z,
        &identity.signer,
        &identity.ca_der,
        site_name,
        Duration::from_millis(config.connect_timeout_ms),
        None,
    )
    .map_err(|e| NoSession(format!("no session with the site: {e:#}")))?;
    Ok(Connected {
        identity,
        z,
        established,
        space,
        handshake_time: asked.elapsed(),
    })
}

/// The session in use (replaced after a re-handshake).
pub(crate) struct Current {
    pub(crate) session: SessionId,
    /// Remote → site: what this console sends is tagged with it.
    pub(crate) key: Arc<ring::hmac::Key>,
    /// Site → remote: what the site sends is believed only when sealed with it.
    pub(crate) down: Arc<ring::hmac::Key>,
    /// The site's public key (its certificate's, from the Accept verified): the frames it signs
    /// for the routers are checked with it.
    pub(crate) site_key: Arc<Vec<u8>>,
    /// The site's run key, from the Accept: everything the site publishes on `down/**` is
    /// encrypted under it (only the sessions the site admits have it: `gateway_core::secret`).
    pub(crate) run_key: Arc<gateway_core::secret::RunKey>,
    /// The site's key name (the space this console hand-shook in): bound into what the site
    /// encrypts, signs and seals.
    pub(crate) site: Arc<str>,
    /// The stream of what the site signs once for every observer, as its Accept named it.
    pub(crate) stream: u64,
    /// The site's clock as its Accept stamped it, from `accepted` on: how old the site's
    /// messages are at the least (`protocol::site_clock`).
    pub(crate) site_clock: SiteClockBound,
    /// When this console had the Accept (taken after it was verified: a later time only makes
    /// the messages' least age lower).
    pub(crate) accepted: Instant,
}

impl Current {
    pub(crate) fn of(est: &certs::session::Established, space: &SiteKeys) -> Self {
        Current {
            session: est.session,
            key: Arc::new(est.key.hmac()),
            down: Arc::new(est.down_key.hmac()),
            site_key: Arc::new(est.peer.public_key.clone()),
            run_key: Arc::new(est.run_key.clone()),
            site: space.name().into(),
            stream: est.stream,
            site_clock: SiteClockBound::new(est.site_time_ns, Time::ZERO),
            accepted: Instant::now(),
        }
    }

    /// The console's time on the clock of [`Current::site_clock`] (zero at `accepted`).
    pub(crate) fn since_accepted(&self) -> Time {
        let ns = self.accepted.elapsed().as_nanos();
        Time::from_nanos(u64::try_from(ns).unwrap_or(u64::MAX))
    }
}

/// The session handshake: a Hello for the site named `site` (the host the console dials) in a
/// query, an Accept in the reply.
///
/// Every reply to a query is read, not just the first: anybody the console reaches (a router,
/// a peer with any certificate of the CA) could answer on the handshake key, so the first
/// Accept that verifies as the site's wins. A Reject cannot be verified (it comes before any
/// key), so it ends nothing: the console asks again until the timeout and reports the last
/// Reject's text only then. Between Hellos it pauses as `gateway_core::pacing` says (capped
/// exponential backoff with full jitter), so a crowd of consoles spreads over the site's
/// handshake queue and a refused console does not hammer it. Through a router that reaches several sites, the other sites' Rejects
/// (the Hello names another site) often come before this site's link is up; a forger's Reject
/// must not end a handshake the site would have accepted either.
///
/// Returns the session and the site's key space (`tsg/<site>/…`), read from the certificate
/// of the Accept that verified (`certs::identity::site_key_name`), never from the router. A
/// console that asks again after the link was lost passes the space it has: an Accept from
/// another space (a second site that carries the same name) is not its site's.
pub(crate) fn handshake(
    z: &zenoh::Session,
    signer: &Signer,
    ca_der: &[u8],
    site: &str,
    timeout: Duration,
    expect: Option<&SiteKeys>,
) -> anyhow::Result<(certs::session::Established, SiteKeys)> {
    let key = keys::handshake(site)?;
    let deadline = Instant::now() + timeout;
    let mut last_error = None;
    let mut rejected = None;
    // Paced from a seed of the operating system's: consoles that started together spread out
    // (core's pacing, tested in simulated time).
    let mut seed = [0u8; 8];
    ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut seed)
        .map_err(|_| anyhow::anyhow!("the operating system's random source"))?;
    let mut pacing = HelloPacing::new(u64::from_le_bytes(seed));
    while Instant::now() < deadline {
        // A fresh Hello for every query: the site takes each Hello once (its gate refuses a
        // repeat as a replay), so one whose answer was lost is not sent again.
        let (client, hello) = ClientHandshake::start(signer, certs::identity::unix_now_ms(), site)?;
        let hello_bytes = wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None)?;
        let wait = deadline
            .saturating_duration_since(Instant::now())
            .clamp(Duration::from_millis(200), HelloPacing::ANSWER_WAIT);
        // Every queryable on the key, every reply: zenoh's defaults (best matching, replies
        // consolidated by key) could hand over only the one a forger sent.
        let replies = z
            .get(&key)
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .payload(hello_bytes)
            .timeout(wait)
            .wait()
            .map_err(|e| anyhow::anyhow!("handshake query: {e}"))?;
        let answers_until = Instant::now() + wait;
        while let Ok(Some(reply)) =
            replies.recv_timeout(answers_until.saturating_duration_since(Instant::now()))
        {
            let Ok(sample) = reply.result() else { continue };
            match wire::decode_site_to_remote(&sample.payload().to_bytes()) {
                Ok(SiteToRemote::Accept(a)) => {
                    let now = certs::identity::unix_now();
                    let verified = client.verify(&a, ca_der, now).map_err(anyhow::Error::from);
                    let space = verified.and_then(|_| {
                        let name = certs::identity::site_key_name(&a.certificate)?;
                        Ok(SiteKeys::new(&name)?)
                    });
                    match space {
                        Ok(space) if expect.is_none_or(|e| *e == space) => {
                            return Ok((client.finish(&a, ca_der, now)?, space))
                        }
                        Ok(space) => {
                            last_error = Some(anyhow::anyhow!(
                                "an Accept from the site of key space {:?}, not {:?}",
                                space.name(),
                                expect.map(SiteKeys::name)
                            ))
                        }
                        Err(e) => {
                            last_error =
                                Some(anyhow::anyhow!("an answer that is not the site's: {e:#}"))
                        }
                    }
                }
                Ok(SiteToRemote::Reject(reason)) => rejected = Some(reason),
                Ok(_) => last_error = Some(anyhow::anyhow!("unexpected handshake answer")),
                Err(e) => last_error = Some(anyhow::anyhow!("undecodable handshake answer: {e}")),
            }
        }
        // Nothing opened: pause (capped exponential backoff, full jitter), within the deadline.
        let pause = pacing.after_failure();
        std::thread::sleep(pause.min(deadline.saturating_duration_since(Instant::now())));
    }
    if let Some(reason) = rejected {
        bail!("the site refused the session: {reason}");
    }
    Err(last_error
        .unwrap_or_else(|| anyhow::anyhow!("no answer"))
        .context("the site did not answer the session handshake"))
}

pub(crate) fn alive_token(
    z: &zenoh::Session,
    space: &SiteKeys,
    session: SessionId,
) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    z.liveliness()
        .declare_token(space.alive_remote(session.0))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness: {e}"))
}

/// A publisher on the proctor key (chat, drawings, an observer's beats): below the commands'
/// priority, dropped rather than queued when the link is congested, never on the command key.
pub(crate) fn proctor_publisher(
    z: &zenoh::Session,
    space: &SiteKeys,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    z.declare_publisher(space.proctor_up())
        .priority(zenoh::qos::Priority::InteractiveLow)
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow::anyhow!("publisher: {e}"))
}
