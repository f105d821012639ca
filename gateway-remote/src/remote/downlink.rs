//! What the site sends this console (state, probes, scene, participants list, relayed proctor
//! messages), believed only once sealed for this session under its site → remote key
//! (`wire::unseal`, issue #13) or, for an observer, signed once by the site for every observer
//! and of the stream this session's Accept names (`protocol::signed`, issue #18). Anything else
//! is refused and counted: the console shows it as a fault, never as a healthy link.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use serde::Serialize;

use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::signed::{self, Binding};
use gateway_core::protocol::site_to_remote::SiteState;
use gateway_core::protocol::wire::{self, SiteToRemote, WireError};
use zenoh::Wait;

use super::session::Current;

/// What the console refused of the site's messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct DownlinkCounts {
    /// Messages on the site's keys that were not sealed, did not verify under this session's
    /// key (or, signed, under the site's certificate key), or did not decode: forged or
    /// altered on the way.
    pub unauthenticated: u64,
    /// Sealed messages without a tag for this session (the site does not count it open, e.g.
    /// just after it closed the session on a lost link).
    pub not_for_session: u64,
}

/// Opens the site's messages for the session in use.
#[derive(Clone)]
pub(crate) struct Downlink {
    current: Arc<RwLock<Current>>,
    unauthenticated: Arc<AtomicU64>,
    not_for_session: Arc<AtomicU64>,
    /// Which signed messages to believe: the newest of each kind (of the stream the session's
    /// Accept named).
    binding: Arc<Mutex<Binding>>,
}

/// How a console takes one kind of the site's messages: sealed for its session, or (an
/// observer's) signed once by the site named `site` for every observer.
#[derive(Clone)]
pub(crate) enum Taken {
    /// Sealed for this session (`wire::seal`).
    Sealed,
    /// Signed by the site whose key name this is (`protocol::signed`).
    Signed(Arc<str>),
}

impl Taken {
    /// How a console of `role` takes the site's messages of one kind, and the key they come
    /// on: `sealed` (every console but an observer) or `signed` (an observer).
    pub(crate) fn for_role(
        role: certs::Role,
        space: &SiteKeys,
        sealed: String,
        signed: String,
    ) -> (Taken, String) {
        if role == certs::Role::Observer {
            (Taken::Signed(space.name().into()), signed)
        } else {
            (Taken::Sealed, sealed)
        }
    }
}

impl Downlink {
    pub(crate) fn new(current: Arc<RwLock<Current>>) -> Self {
        Self {
            current,
            unauthenticated: Arc::default(),
            not_for_session: Arc::default(),
            binding: Arc::default(),
        }
    }

    /// The message in `bytes` as `taken`.
    pub(crate) fn take(&self, taken: &Taken, bytes: &[u8]) -> Option<SiteToRemote> {
        match taken {
            Taken::Sealed => self.open(bytes),
            Taken::Signed(site) => self.open_signed(bytes, site),
        }
    }

    /// The message in `bytes` if the site sealed it for this session.
    pub(crate) fn open(&self, bytes: &[u8]) -> Option<SiteToRemote> {
        let Ok((session, key)) = self.current.read().map(|c| (c.session, c.down.clone())) else {
            return None;
        };
        match wire::unseal(bytes, session, &key) {
            Ok(SiteToRemote::Probe(p)) if p.session != session => {
                self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                None
            }
            Ok(msg) => Some(msg),
            Err(WireError::NotForSession) => {
                self.not_for_session.fetch_add(1, Ordering::Relaxed);
                None
            }
            Err(_) => {
                self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// A message the site signed once for every observer (`protocol::signed`), if it holds
    /// under the site's key of the session in use, is of the stream the session's Accept
    /// named, and is the newest of its kind. A signature that does not hold, or a signed body
    /// that is not such a message, is counted as unauthenticated; one of another run or
    /// overtaken by a newer one is not forged.
    pub(crate) fn open_signed(&self, bytes: &[u8], site: &str) -> Option<SiteToRemote> {
        let (accepted, key) = {
            let c = self.current.read().ok()?;
            (c.stream, c.site_key.clone())
        };
        // The signature is checked without a lock held (46 µs here).
        let admitted = signed::open(bytes, site, &key).and_then(|(stream, msg)| {
            let mut b = self.binding.lock().map_err(|_| signed::Refusal::Unbound)?;
            b.admit(accepted, stream, &msg).map(|()| msg)
        });
        match admitted {
            Ok(msg) => Some(msg),
            Err(e) => {
                if e.forged() {
                    self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                }
                None
            }
        }
    }

    /// What was refused so far.
    pub(crate) fn counts(&self) -> DownlinkCounts {
        DownlinkCounts {
            unauthenticated: self.unauthenticated.load(Ordering::Relaxed),
            not_for_session: self.not_for_session.load(Ordering::Relaxed),
        }
    }
}

/// Subscribe to one kind of the site's messages as a console of `role` takes them
/// ([`Taken::for_role`]: on `sealed` or on `signed`), each believed one handed to `on_msg`.
pub(crate) fn subscribe(
    z: &zenoh::Session,
    space: &SiteKeys,
    role: certs::Role,
    downlink: &Downlink,
    (sealed, signed): (String, String),
    on_msg: impl Fn(SiteToRemote) + Send + Sync + 'static,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let downlink = downlink.clone();
    let (taken, key) = Taken::for_role(role, space, sealed, signed);
    z.declare_subscriber(key)
        .callback(move |sample| {
            if let Some(msg) = downlink.take(&taken, &sample.payload().to_bytes()) {
                on_msg(msg);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))
}

/// Subscribe to the site's states for a console of `role` ([`subscribe`]), each believed one
/// handed to `on_state`.
pub(crate) fn subscribe_states(
    z: &zenoh::Session,
    space: &SiteKeys,
    role: certs::Role,
    downlink: &Downlink,
    on_state: impl Fn(Box<SiteState>) + Send + Sync + 'static,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let keys = (space.state(), space.signed_state());
    subscribe(z, space, role, downlink, keys, move |m| {
        if let SiteToRemote::State(s) = m {
            on_state(s);
        }
    })
}
