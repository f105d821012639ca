//! The session handshake with the site (a Hello in a zenoh query, an Accept in the reply;
//! `certs::session`) and this session's presence token.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use zenoh::Wait;

use certs::session::{ClientHandshake, Signer};
use gateway_core::protocol::wire::{self, RemoteToSite, SiteToRemote};
use gateway_core::protocol::{keys, SessionId};

/// The session in use (replaced after a re-handshake).
pub(crate) struct Current {
    pub(crate) session: SessionId,
    pub(crate) key: Arc<ring::hmac::Key>,
}

/// The session handshake: a Hello in a query, an Accept in the reply.
pub(crate) fn handshake(
    z: &zenoh::Session,
    signer: &Signer,
    ca_der: &[u8],
    timeout: Duration,
) -> anyhow::Result<certs::session::Established> {
    let deadline = Instant::now() + timeout;
    let mut answer = None;
    while answer.is_none() && Instant::now() < deadline {
        // A fresh Hello for every query: the site takes each Hello once (its gate refuses a
        // repeat as a replay), so one whose answer was lost is not sent again.
        let (client, hello) = ClientHandshake::start(signer, certs::identity::unix_now_ms())?;
        let hello_bytes = wire::encode_remote_to_site(&RemoteToSite::Hello(hello), None)?;
        let wait = deadline
            .saturating_duration_since(Instant::now())
            .clamp(Duration::from_millis(200), Duration::from_secs(2));
        let replies = z
            .get(keys::HANDSHAKE)
            .payload(hello_bytes)
            .timeout(wait)
            .wait()
            .map_err(|e| anyhow::anyhow!("handshake query: {e}"))?;
        if let Ok(Some(reply)) = replies.recv_timeout(wait) {
            if let Ok(sample) = reply.result() {
                answer = Some((client, sample.payload().to_bytes().into_owned()));
            }
        }
        if answer.is_none() {
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let (client, bytes) = answer.context("the site did not answer the session handshake")?;
    match wire::decode_site_to_remote(&bytes)? {
        SiteToRemote::Accept(a) => Ok(client.finish(&a, ca_der, certs::identity::unix_now())?),
        SiteToRemote::Reject(reason) => bail!("the site refused the session: {reason}"),
        _ => bail!("unexpected handshake answer"),
    }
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
