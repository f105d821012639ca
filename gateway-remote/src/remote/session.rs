//! The session handshake with the site (a Hello in a zenoh query, an Accept in the reply;
//! `certs::session`) and this session's presence token.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::bail;
use zenoh::Wait;

use certs::session::{ClientHandshake, Signer};
use gateway_core::protocol::wire::{self, RemoteToSite, SiteToRemote};
use gateway_core::protocol::{keys, SessionId};

/// The session in use (replaced after a re-handshake).
pub(crate) struct Current {
    pub(crate) session: SessionId,
    /// Remote → site: what this console sends is tagged with it.
    pub(crate) key: Arc<ring::hmac::Key>,
    /// Site → remote: what the site sends is believed only when sealed with it.
    pub(crate) down: Arc<ring::hmac::Key>,
}

impl Current {
    pub(crate) fn of(est: &certs::session::Established) -> Self {
        Current {
            session: est.session,
            key: Arc::new(est.key.hmac()),
            down: Arc::new(est.down_key.hmac()),
        }
    }
}

/// The session handshake: a Hello for the site named `site` (the host the console dials) in a
/// query, an Accept in the reply.
///
/// Every reply to a query is read, not just the first: anybody the console reaches (a router,
/// a peer with any certificate of the CA) could answer on the handshake key, so the first
/// Accept that verifies as the site's wins. A Reject cannot be verified (it comes before any
/// key), so it ends the handshake only when no Accept came with it, and it is reported as the
/// site's word only by its text.
pub(crate) fn handshake(
    z: &zenoh::Session,
    signer: &Signer,
    ca_der: &[u8],
    site: &str,
    timeout: Duration,
) -> anyhow::Result<certs::session::Established> {
    let deadline = Instant::now() + timeout;
    let mut last_error = None;
    while Instant::now() < deadline {
        // A fresh Hello for every query: the site takes each Hello once (its gate refuses a
        // repeat as a replay), so one whose answer was lost is not sent again.
        let (client, hello) = ClientHandshake::start(signer, certs::identity::unix_now_ms(), site)?;
        let hello_bytes = wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None)?;
        let wait = deadline
            .saturating_duration_since(Instant::now())
            .clamp(Duration::from_millis(200), Duration::from_secs(2));
        // Every queryable on the key, every reply: zenoh's defaults (best matching, replies
        // consolidated by key) could hand over only the one a forger sent.
        let replies = z
            .get(keys::HANDSHAKE)
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .payload(hello_bytes)
            .timeout(wait)
            .wait()
            .map_err(|e| anyhow::anyhow!("handshake query: {e}"))?;
        let mut rejected = None;
        let answers_until = Instant::now() + wait;
        while let Ok(Some(reply)) =
            replies.recv_timeout(answers_until.saturating_duration_since(Instant::now()))
        {
            let Ok(sample) = reply.result() else { continue };
            match wire::decode_site_to_remote(&sample.payload().to_bytes()) {
                Ok(SiteToRemote::Accept(a)) => {
                    let now = certs::identity::unix_now();
                    match client.verify(&a, ca_der, now) {
                        Ok(_) => return Ok(client.finish(&a, ca_der, now)?),
                        Err(e) => {
                            last_error =
                                Some(anyhow::anyhow!("an answer that is not the site's: {e}"))
                        }
                    }
                }
                Ok(SiteToRemote::Reject(reason)) => rejected = Some(reason),
                Ok(_) => last_error = Some(anyhow::anyhow!("unexpected handshake answer")),
                Err(e) => last_error = Some(anyhow::anyhow!("undecodable handshake answer: {e}")),
            }
        }
        if let Some(reason) = rejected {
            bail!("the site refused the session: {reason}");
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Err(last_error
        .unwrap_or_else(|| anyhow::anyhow!("no answer"))
        .context("the site did not answer the session handshake"))
}

pub(crate) fn alive_token(
    z: &zenoh::Session,
    session: SessionId,
) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    z.liveliness()
        .declare_token(format!("{}/{:016x}", keys::ALIVE_REMOTE_PREFIX, session.0))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness: {e}"))
}
