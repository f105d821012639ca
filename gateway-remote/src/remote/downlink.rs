//! What the site sends this console (state, probes), believed only once sealed for this
//! session under its site → remote key (`wire::unseal`, issue #13). Anything else is refused and
//! counted: the console shows it as a fault, never as a healthy link.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use serde::Serialize;

use gateway_core::protocol::wire::{self, SiteToRemote, WireError};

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

    /// What was refused so far.
    pub(crate) fn counts(&self) -> DownlinkCounts {
        DownlinkCounts {
            unauthenticated: self.unauthenticated.load(Ordering::Relaxed),
            not_for_session: self.not_for_session.load(Ordering::Relaxed),
        }
    }
}
