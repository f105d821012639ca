//! What the site sends this console (state, probes, scene, participants list, relayed proctor
//! messages), believed only once sealed for this session under its site → remote key
//! (`wire::unseal`, issue #13) or, for an observer, signed once by the site for every observer
//! and of the stream this session's Accept names (`protocol::signed`, issue #18); and only while
//! it is younger than `protocol::site_clock::MAX_AGE` by the site's clock as the Accept stamped
//! it, so a router that holds the site's messages back or replays older ones of the same run
//! gets a stale site shown, not an old one as live. Anything else is refused and counted: the
//! console shows it as a fault, never as a healthy link.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use serde::Serialize;

use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::signed::{self, Binding};
use gateway_core::protocol::site_clock::SiteClockBound;
use gateway_core::protocol::site_to_remote::SiteState;
use gateway_core::protocol::wire::{self, SiteToRemote, WireError};
use gateway_core::time::Time;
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
    /// Authentic messages refused as too old to show as live (`protocol::site_clock`): held
    /// back on the way, or replayed from earlier in the run.
    pub too_old: u64,
    /// The largest least age of a message believed, µs: how near the path came to the limit.
    pub oldest_believed_us: u64,
}

/// Opens the site's messages for the session in use.
#[derive(Clone)]
pub(crate) struct Downlink {
    current: Arc<RwLock<Current>>,
    unauthenticated: Arc<AtomicU64>,
    not_for_session: Arc<AtomicU64>,
    too_old: Arc<AtomicU64>,
    oldest_believed_us: Arc<AtomicU64>,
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
            too_old: Arc::default(),
            oldest_believed_us: Arc::default(),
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
        let Ok((session, key, run, site, clock)) = self.current.read().map(|c| {
            (
                c.session,
                c.down.clone(),
                c.run_key.clone(),
                c.site.clone(),
                (c.site_clock, c.since_accepted()),
            )
        }) else {
            return None;
        };
        match wire::unseal(bytes, session, &key, &run, &site) {
            Ok(SiteToRemote::Probe(p)) if p.session != session => {
                self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                None
            }
            Ok(msg) => self.young(msg, clock),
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
        let (accepted, key, run, clock) = {
            let c = self.current.read().ok()?;
            (
                c.stream,
                c.site_key.clone(),
                c.run_key.clone(),
                (c.site_clock, c.since_accepted()),
            )
        };
        // The signature is checked without a lock held (46 µs here); the age before the
        // order, so a message too old to show never becomes the newest of its kind.
        let admitted =
            signed::open(bytes, site, &key, (accepted, &run)).and_then(|(stream, msg)| {
                let Some(msg) = self.young(msg, clock) else {
                    return Ok(None);
                };
                let mut b = self.binding.lock().map_err(|_| signed::Refusal::Unbound)?;
                b.admit(accepted, stream, &msg).map(|()| Some(msg))
            });
        match admitted {
            Ok(msg) => msg,
            Err(e) => {
                if e.forged() {
                    self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                }
                None
            }
        }
    }

    /// `msg`, an authentic message of the site, if it is young enough to show as live at the
    /// console's `now` by the site's clock as the Accept stamped it; counted otherwise.
    fn young(
        &self,
        msg: SiteToRemote,
        (clock, now): (SiteClockBound, Time),
    ) -> Option<SiteToRemote> {
        let Some(stamped) = msg.site_time_ns() else {
            return Some(msg);
        };
        match clock.check(now, stamped) {
            Ok(age) => {
                let us = u64::try_from(age.as_micros()).unwrap_or(u64::MAX);
                self.oldest_believed_us.fetch_max(us, Ordering::Relaxed);
                Some(msg)
            }
            Err(_) => {
                self.too_old.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// What was refused so far.
    pub(crate) fn counts(&self) -> DownlinkCounts {
        DownlinkCounts {
            unauthenticated: self.unauthenticated.load(Ordering::Relaxed),
            not_for_session: self.not_for_session.load(Ordering::Relaxed),
            too_old: self.too_old.load(Ordering::Relaxed),
            oldest_believed_us: self.oldest_believed_us.load(Ordering::Relaxed),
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

#[cfg(test)]
mod tests {
    use super::*;
    use certs::pki::Pki;
    use certs::session::Signer;
    use gateway_core::protocol::site_to_remote::Roster;
    use gateway_core::protocol::SessionId;
    use std::time::Instant;

    /// The run key and the site's key name the tests seal under, as a console has them from its
    /// Accept.
    fn run() -> gateway_core::secret::RunKey {
        gateway_core::secret::RunKey([0; 32])
    }
    const SITE: &str = "localhost";
    fn sealer() -> gateway_core::secret::Sealer {
        gateway_core::secret::Sealer::new(&run(), SITE)
    }

    const S: u64 = 1_000_000_000;

    fn roster(site_time_ns: u64) -> SiteToRemote {
        SiteToRemote::Roster(Box::new(Roster {
            site_time_ns,
            participants: Vec::new(),
        }))
    }

    /// A session whose Accept the site signed at its 100 s, had just now.
    fn session(site_key: Vec<u8>) -> (Downlink, ring::hmac::Key) {
        let down = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"down");
        let current = Current {
            session: SessionId(7),
            key: Arc::new(ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"up")),
            down: Arc::new(down.clone()),
            site_key: Arc::new(site_key),
            run_key: Arc::new(gateway_core::secret::RunKey([0; 32])),
            site: SITE.into(),
            stream: 9,
            site_clock: SiteClockBound::new(100 * S, Time::ZERO),
            accepted: Instant::now(),
        };
        (Downlink::new(Arc::new(RwLock::new(current))), down)
    }

    #[test]
    fn a_sealed_message_from_before_the_accept_is_refused_as_too_old() {
        let (d, down) = session(Vec::new());
        let seal = |m: &SiteToRemote| wire::seal(m, [(SessionId(7), &down)], &mut sealer());
        // Sent a little before the Accept was signed: the path was quick, it is young.
        assert!(d.open(&seal(&roster(100 * S - 50_000_000))).is_some());
        // From 3 s before it, replayed by a router: authentic, of this session, and refused.
        assert!(d.open(&seal(&roster(97 * S))).is_none());
        let c = d.counts();
        assert_eq!((c.too_old, c.unauthenticated, c.not_for_session), (1, 0, 0));
        // The oldest believed was the first, 50 ms old at the least (plus this test's time).
        assert!((50_000..1_000_000).contains(&c.oldest_believed_us), "{c:?}");
    }

    #[test]
    fn a_signed_message_of_this_run_from_before_the_accept_is_refused_and_does_not_block_newer_ones(
    ) {
        let pki = Pki::create("CA", 5).unwrap();
        let site = Signer::new(&pki.issue(certs::Role::Site, 5, &[]).unwrap()).unwrap();
        let (d, _) = session(site.public_key().to_vec());
        // Encrypted under the run key, then signed, as the site publishes it.
        let sign_body = |body: &[u8]| {
            let envelope = signed::encrypt(&run(), SITE, [3; 12], body);
            let sig = site.sign_digest(&signed::digest(SITE, &envelope)).unwrap();
            signed::seal(&sig, &envelope).unwrap()
        };
        let sign = |m: &SiteToRemote| sign_body(&signed::body(9, m));
        // A router replays the list of 5 s before the Accept, to an observer that has nothing
        // newer: it was signed by the site for this run, and still it is not shown.
        assert!(d.open_signed(&sign(&roster(95 * S)), "localhost").is_none());
        assert_eq!(d.counts().too_old, 1);
        assert_eq!(d.counts().unauthenticated, 0);
        // The site's next list is taken (the old one did not become the newest of its kind).
        assert!(d
            .open_signed(&sign(&roster(100 * S)), "localhost")
            .is_some());
        // Of another run: refused as unbound, not as old, whatever its time.
        let other_run = sign_body(&signed::body(10, &roster(50 * S)));
        assert!(d.open_signed(&other_run, "localhost").is_none());
        assert_eq!(d.counts().too_old, 1);
        // Signed by the site but not encrypted, or under another run's key: not the site's
        // message for this session, counted as unauthenticated.
        let body = signed::body(9, &roster(101 * S));
        let plain = signed::seal(
            &site.sign_digest(&signed::digest(SITE, &body)).unwrap(),
            &body,
        )
        .unwrap();
        assert!(d.open_signed(&plain, "localhost").is_none());
        assert_eq!(d.counts().unauthenticated, 1);
    }
}
