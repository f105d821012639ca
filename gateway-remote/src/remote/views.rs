//! The site's scene and participants list as they come: the newest of each the site sealed for
//! this session, kept by a subscriber, for the console page, the pre-flight and the fan-out.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use zenoh::Wait;

use gateway_core::protocol::wire::{Roster, SiteScene, SiteToRemote};

use super::downlink::{Downlink, Taken};

/// The newest of a site message, and when it came.
pub(crate) type Latest<T> = (Box<T>, Instant);

/// The newest message of one kind the site sent this session on `key` as `taken` (and when it
/// came), kept by a subscriber (returned: it lives as long as it is held).
#[allow(clippy::type_complexity)]
fn keep_latest<T: Send + 'static>(
    z: &zenoh::Session,
    (taken, key): (Taken, String),
    downlink: &Downlink,
    pick: fn(SiteToRemote) -> Option<Box<T>>,
) -> anyhow::Result<(Arc<Mutex<Option<Latest<T>>>>, zenoh::pubsub::Subscriber<()>)> {
    let latest: Arc<Mutex<Option<Latest<T>>>> = Arc::new(Mutex::new(None));
    let subscriber = {
        let latest = latest.clone();
        let downlink = downlink.clone();
        z.declare_subscriber(key)
            .callback(move |sample| {
                keep(
                    &latest,
                    &downlink,
                    (&taken, &sample.payload().to_bytes()),
                    pick,
                    Instant::now(),
                )
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
    };
    Ok((latest, subscriber))
}

/// Keep `bytes` in `latest` if the site sent it for the session in use (sealed for it, or
/// signed and bound to it by its scene: `Downlink::take`). Opened and stored
/// under `latest`'s lock: a message opened with the previous session's key just before a
/// re-handshake is stored before [`SiteViews::forget`] runs, which then clears it, never after
/// it (where it would stand for the new session until the next one came, up to the scene's
/// period). The session switch replaces the key before it forgets (`switch_to`), so a message
/// opened after `forget` is opened with the new session's key.
fn keep<T>(
    latest: &Mutex<Option<Latest<T>>>,
    downlink: &Downlink,
    (taken, bytes): (&Taken, &[u8]),
    pick: fn(SiteToRemote) -> Option<Box<T>>,
    now: Instant,
) {
    let Ok(mut l) = latest.lock() else { return };
    if let Some(m) = downlink.take(taken, bytes).and_then(pick) {
        *l = Some((m, now));
    }
}

/// The newest scene and participants list the site sent this console, as they come (sealed for
/// its session or, for an observer, signed once for every observer).
pub(crate) struct SiteViews {
    /// The site's 3D scene (its arm, magnet, keep-out volumes, twin, and the policy for this
    /// link, issue #17), for the console's 3D view.
    pub(crate) scene: Arc<Mutex<Option<Latest<SiteScene>>>>,
    /// Who is connected with their link health (issue #15), for the participants list.
    pub(crate) roster: Arc<Mutex<Option<Latest<Roster>>>>,
    _subscribers: [zenoh::pubsub::Subscriber<()>; 2],
}

impl SiteViews {
    /// Forget what the site sealed for the previous session: after a re-handshake the site may
    /// be another process with another configuration (its arm, keep-out volumes and link
    /// policy), so nothing of the old session's scene or participants list may stand for the
    /// new one. Call it after the downlink's key is the new session's: the subscribers then
    /// open only the new session's, and one that opened an old message first has stored it
    /// before this clears it (`keep`).
    pub(crate) fn forget(&self) {
        if let Ok(mut s) = self.scene.lock() {
            *s = None;
        }
        if let Ok(mut r) = self.roster.lock() {
            *r = None;
        }
    }
}

/// Subscribe to the site's scene and participants list ([`SiteViews`]) as a console of `role`.
pub(crate) fn site_views(
    z: &zenoh::Session,
    space: &gateway_core::protocol::keys::SiteKeys,
    role: certs::Role,
    downlink: &Downlink,
) -> anyhow::Result<SiteViews> {
    let scenes = Taken::for_role(role, space, space.scene(), space.signed_scene());
    let (scene, scenes) = keep_latest(z, scenes, downlink, |m| match m {
        SiteToRemote::Scene(s) => Some(s),
        _ => None,
    })?;
    let rosters = Taken::for_role(role, space, space.roster(), space.signed_roster());
    let (roster, rosters) = keep_latest(z, rosters, downlink, |m| match m {
        SiteToRemote::Roster(r) => Some(r),
        _ => None,
    })?;
    Ok(SiteViews {
        scene,
        roster,
        _subscribers: [scenes, rosters],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gateway_core::protocol::wire;
    use gateway_core::protocol::SessionId;
    use std::sync::RwLock;

    /// The run key and the site's key name the tests seal under, as a console has them from its
    /// Accept.
    fn run() -> gateway_core::secret::RunKey {
        gateway_core::secret::RunKey([0; 32])
    }
    const SITE: &str = "localhost";
    fn sealer() -> gateway_core::secret::Sealer {
        gateway_core::secret::Sealer::new(&run(), SITE)
    }

    fn current(session: u64, down: &[u8]) -> super::super::session::Current {
        super::super::session::Current {
            session: SessionId(session),
            key: Arc::new(ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"up")),
            down: Arc::new(ring::hmac::Key::new(ring::hmac::HMAC_SHA256, down)),
            site_key: Arc::new(Vec::new()),
            run_key: Arc::new(gateway_core::secret::RunKey([0; 32])),
            site: SITE.into(),
            stream: 0,
            site_clock: gateway_core::protocol::site_clock::SiteClockBound::new(
                0,
                gateway_core::time::Time::ZERO,
            ),
            accepted: Instant::now(),
        }
    }

    fn roster(t: u64) -> SiteToRemote {
        SiteToRemote::Roster(Box::new(Roster {
            site_time_ns: t,
            participants: Vec::new(),
        }))
    }

    fn pick(m: SiteToRemote) -> Option<Box<Roster>> {
        match m {
            SiteToRemote::Roster(r) => Some(r),
            _ => None,
        }
    }

    #[test]
    fn after_a_re_handshake_only_the_new_sessions_messages_are_kept() {
        let old_key = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"old");
        let new_key = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"new");
        let now = Instant::now();
        let shared = Arc::new(RwLock::new(current(1, b"old")));
        let downlink = Downlink::new(shared.clone());
        let latest = Mutex::new(None);
        let old = wire::seal(&roster(1), [(SessionId(1), &old_key)], &mut sealer());
        keep(&latest, &downlink, (&Taken::Sealed, &old), pick, now);
        assert_eq!(latest.lock().unwrap().as_ref().unwrap().0.site_time_ns, 1);
        // The switch: the new session's key first, then forget (`switch_to`'s order).
        *shared.write().unwrap() = current(2, b"new");
        if let Ok(mut l) = latest.lock() {
            *l = None;
        }
        // An old-session message that arrives after the switch is not kept...
        keep(&latest, &downlink, (&Taken::Sealed, &old), pick, now);
        assert!(latest.lock().unwrap().is_none());
        assert_eq!(downlink.counts().not_for_session, 1);
        // ...and the new session's is.
        let new = wire::seal(&roster(2), [(SessionId(2), &new_key)], &mut sealer());
        keep(&latest, &downlink, (&Taken::Sealed, &new), pick, now);
        assert_eq!(latest.lock().unwrap().as_ref().unwrap().0.site_time_ns, 2);
        // Something of another kind on the key is not a roster: the newest stays.
        let state_like = wire::seal(
            &SiteToRemote::Reject("x".into()),
            [(SessionId(2), &new_key)],
            &mut sealer(),
        );
        keep(&latest, &downlink, (&Taken::Sealed, &state_like), pick, now);
        assert_eq!(latest.lock().unwrap().as_ref().unwrap().0.site_time_ns, 2);
    }

    /// The race `keep` closes: an old-session message that came just before the switch, whose
    /// subscriber thread is still at work while the switch happens. The switch holds the store
    /// (as `forget` does) while it replaces the key; the subscriber waits for the store, so it
    /// opens the message with the new key, and refuses it. (Opened before taking the lock, as
    /// it was, the message was opened with the old key and stored after `forget`: this test
    /// fails then whenever the subscriber thread runs within the 100 ms pause.)
    #[test]
    fn a_message_opened_across_the_switch_does_not_outlive_forget() {
        let old_key = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"old");
        let shared = Arc::new(RwLock::new(current(1, b"old")));
        let downlink = Downlink::new(shared.clone());
        let latest = Arc::new(Mutex::new(None));
        let old = wire::seal(&roster(1), [(SessionId(1), &old_key)], &mut sealer());
        let store = latest.lock().unwrap();
        let subscriber = {
            let (latest, downlink) = (latest.clone(), downlink.clone());
            std::thread::spawn(move || {
                keep(
                    &latest,
                    &downlink,
                    (&Taken::Sealed, &old),
                    pick,
                    Instant::now(),
                )
            })
        };
        // A pause to let the subscriber thread run up to where it waits (not a measurement).
        std::thread::sleep(std::time::Duration::from_millis(100));
        *shared.write().unwrap() = current(2, b"new");
        let mut store = store;
        *store = None;
        drop(store);
        subscriber.join().unwrap();
        assert!(
            latest.lock().unwrap().is_none(),
            "the old session's roster stands"
        );
        assert_eq!(downlink.counts().not_for_session, 1);
    }
}
