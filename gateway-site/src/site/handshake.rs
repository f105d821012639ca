//! The handshake thread: takes Hellos from the site's queryable, verifies them (certificate
//! chain, validity, signature: `certs::session`), and asks the control loop — where core's
//! session gate decides and journals — whether the session may open; then answers the query.
//!
//! The thread decides nothing about admission: it hands the verified role and key over as
//! [`Inbound::Hello`] and waits for the gate's answer.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use zenoh::Wait;

use certs::session::{self, Signer};
use gateway_core::gate::{HelloStamp, Refusal};
use gateway_core::protocol::wire::{self, RemoteToSite, SiteToRemote};
use gateway_core::record::{foxglove_log, topics};
use gateway_link::recorder::RecordHandle;
use gateway_link::EpochClock;

use super::Inbound;

/// How long the handshake thread waits for the control loop's admission (a few hundred ticks;
/// the loop drains its queue every tick).
const ADMISSION_WAIT: Duration = Duration::from_secs(1);

/// What the handshake thread needs.
pub struct Handshakes {
    /// The site's signing identity.
    pub signer: Arc<Signer>,
    /// The CA (DER) every peer must chain to.
    pub ca_der: Vec<u8>,
    /// To the control loop.
    pub tx: SyncSender<Inbound>,
    /// Hellos refused here (bad certificate or signature, not a Hello).
    pub refused: Arc<AtomicU64>,
    /// Hellos not verified because [`QUEUE`] was full: answered [`BUSY`] (the console asks again).
    pub dropped: Arc<AtomicU64>,
    /// The recording, for security records.
    pub recorder: Option<RecordHandle>,
    /// Site time.
    pub clock: EpochClock,
    /// Set to stop.
    pub shutdown: Arc<AtomicBool>,
    /// This run's stream of what the site signs once for every observer, named in every
    /// Accept.
    pub signed_stream: u64,
    /// This run's key, under which the site encrypts everything it publishes on `down/**`:
    /// each Accept carries it, sealed for its session alone (`certs::session`).
    pub run_key: Arc<gateway_core::secret::RunKey>,
}

impl Handshakes {
    fn refuse(&self, detail: String) -> SiteToRemote {
        self.refused.fetch_add(1, Ordering::Relaxed);
        eprintln!("site: refused a session handshake: {detail}");
        if let Some(rec) = &self.recorder {
            let at = self.clock.now();
            let value = foxglove_log(
                rec.log_time(at),
                3,
                "security",
                &format!("handshake refused: {detail}"),
                Some(serde_json::json!({ "kind": "handshake_refused" })),
            );
            rec.record(topics::SITE_SECURITY, at, value);
        }
        SiteToRemote::Reject(format!("handshake refused: {detail}"))
    }

    /// The answer to one query's payload.
    fn answer(&self, payload: &[u8]) -> SiteToRemote {
        let hello = match wire::decode_remote_to_site(payload) {
            Ok(RemoteToSite::Hello(hello)) => hello,
            _ => return self.refuse("expected a Hello".into()),
        };
        let received_unix_ms = certs::identity::unix_now_ms();
        let accepted = session::new_session_id().and_then(|id| {
            session::accept(
                &self.signer,
                &hello,
                &self.ca_der,
                certs::identity::unix_now(),
                session::Grant {
                    session: id,
                    stream: self.signed_stream,
                    site_time_ns: self.clock.now().as_nanos(),
                },
                &self.run_key,
            )
        });
        let (accept, est) = match accepted {
            Ok(a) => a,
            Err(e) => return self.refuse(e.to_string()),
        };
        let (reply_tx, reply_rx) = sync_channel::<Result<(), Refusal>>(1);
        let asked = self.tx.try_send(Inbound::Hello {
            session: est.session,
            role: est.peer.role,
            key: est.key,
            down_key: est.down_key,
            hello: HelloStamp {
                digest: est.hello,
                sent_unix_ms: hello.sent_unix_ms,
                received_unix_ms,
                certificate: certs::identity::fingerprint(&hello.certificate),
            },
            reply: reply_tx,
        });
        if asked.is_err() {
            return self.refuse("the site is busy".into());
        }
        match reply_rx.recv_timeout(ADMISSION_WAIT) {
            Ok(Ok(())) => SiteToRemote::Accept(accept),
            // Refused by the gate: journaled and counted by the control loop.
            Ok(Err(refusal)) => SiteToRemote::Reject(refusal.to_string()),
            Err(_) => self.refuse("the control loop did not answer".into()),
        }
    }
}

/// Hellos waiting for the handshake thread, at most; more are answered [`BUSY`] unverified (and
/// their consoles ask again): each verification is an ECDSA check, and a flood must not queue
/// without bound.
const QUEUE: usize = 64;

/// The answer to a Hello that found [`QUEUE`] full.
pub const BUSY: &str = "the site is busy with other handshakes: ask again";

/// Declare the handshake queryables on `z`, one for each of the site's names (a console asks
/// under the name it knows the site by: `tsg/<name>/handshake`), and start the thread that
/// answers them. Through a router that carries many sites, a Hello reaches only the sites
/// whose certificate has the name it asks for.
pub fn spawn(z: &zenoh::Session, hs: Handshakes) -> anyhow::Result<JoinHandle<()>> {
    let (tx, rx) = sync_channel::<zenoh::query::Query>(QUEUE);
    let busy = wire::encode_site_to_remote(&SiteToRemote::Reject(BUSY.into()));
    let mut queryables = Vec::new();
    for name in hs.signer.names() {
        let key = gateway_core::protocol::keys::handshake(name)
            .map_err(|e| anyhow::anyhow!("the site certificate's name {name:?}: {e}"))?;
        let (tx, dropped, busy) = (tx.clone(), hs.dropped.clone(), busy.clone());
        queryables.push(
            z.declare_queryable(key)
                .callback(move |q| {
                    // Full: told at once (no verification, a few bytes), so the console pauses
                    // and asks again rather than waiting out an answer that will not come
                    // (`gateway_core::pacing`).
                    if let Err(TrySendError::Full(q)) = tx.try_send(q) {
                        dropped.fetch_add(1, Ordering::Relaxed);
                        let _ = q.reply(q.key_expr().clone(), busy.clone()).wait();
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("handshake queryable: {e}"))?,
        );
    }
    drop(tx);
    Ok(std::thread::Builder::new()
        .name("handshake".into())
        .spawn(move || {
            let _queryables = queryables;
            while !hs.shutdown.load(Ordering::Relaxed) {
                let Ok(query) = rx.recv_timeout(Duration::from_millis(100)) else {
                    continue;
                };
                let payload = query
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                let answer = hs.answer(&payload);
                let _ = query
                    .reply(
                        query.key_expr().clone(),
                        wire::encode_site_to_remote(&answer),
                    )
                    .wait();
            }
        })?)
}
