//! What the site sends this console (state, probes), believed only once sealed for this
//! session under its site → remote key (`wire::unseal`, issue #13). Anything else is refused and
//! counted: the console shows it as a fault, never as a healthy link.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use serde::Serialize;

use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::signed_state::{StateBinding, StateRefusal};
use gateway_core::protocol::site_to_remote::{SiteScene, SiteState};
use gateway_core::protocol::wire::{self, SiteToRemote, WireError};
use zenoh::Wait;

use super::session::Current;

/// What the console refused of the site's messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct DownlinkCounts {
    /// Messages on the site's keys that were not sealed, did not verify under this session's
    /// key, or did not decode: forged or altered on the way.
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
}

impl Downlink {
    pub(crate) fn new(current: Arc<RwLock<Current>>) -> Self {
        Self {
            current,
            unauthenticated: Arc::default(),
            not_for_session: Arc::default(),
        }
    }

    /// The message in `bytes` if the site sealed it for this session; a state or a probe.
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

    /// A state the site signed once for every observer (`protocol::signed_state`), if it holds
    /// under the site's key of the session in use, is of the `stream` the site's latest sealed
    /// scene names, and is newer than the newest (`binding`). A signature that does not hold
    /// is counted as unauthenticated.
    pub(crate) fn open_signed_state(
        &self,
        bytes: &[u8],
        site: &str,
        binding: &mut StateBinding,
        stream: Option<u64>,
    ) -> Option<SiteState> {
        let key = self.current.read().ok()?.site_key.clone();
        binding.on_scene(stream);
        match binding.open(bytes, site, &key) {
            Ok(s) => Some(s),
            Err(StateRefusal::Seal(_) | StateRefusal::NotAState) => {
                self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                None
            }
            // Before the first scene, or a state overtaken by a newer one: not forged.
            Err(StateRefusal::Unbound | StateRefusal::Old) => None,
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

/// Subscribe to the site's states for a console of `role`, each believed one handed to
/// `on_state`: an observer's signed once for all of them (on `state/signed`, checked against
/// the stream its latest sealed `scene` names), any other's sealed for its session.
pub(crate) fn subscribe_states(
    z: &zenoh::Session,
    space: &SiteKeys,
    role: certs::Role,
    downlink: &Downlink,
    scene: Arc<Mutex<Option<super::views::Latest<SiteScene>>>>,
    on_state: impl Fn(Box<SiteState>) + Send + Sync + 'static,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let downlink = downlink.clone();
    let subscriber = if role == certs::Role::Observer {
        let site = space.name().to_string();
        let binding = Mutex::new(StateBinding::default());
        z.declare_subscriber(space.signed_state())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                // The scene's lock is not held while the signature is checked (46 µs).
                let stream = scene
                    .lock()
                    .ok()
                    .and_then(|s| s.as_ref().and_then(|(s, _)| s.state_stream));
                let state = {
                    let Ok(mut b) = binding.lock() else { return };
                    downlink.open_signed_state(&bytes, &site, &mut b, stream)
                };
                if let Some(s) = state {
                    on_state(Box::new(s));
                }
            })
    } else {
        z.declare_subscriber(space.state()).callback(move |sample| {
            if let Some(SiteToRemote::State(s)) = downlink.open(&sample.payload().to_bytes()) {
                on_state(s);
            }
        })
    };
    subscriber
        .wait()
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))
}
