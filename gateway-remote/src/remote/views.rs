//! The site's scene and participants list as they come: the newest of each the site sealed for
//! this session, kept by a subscriber, for the console page, the pre-flight and the fan-out.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use zenoh::Wait;

use gateway_core::protocol::wire::{Roster, SiteScene, SiteToRemote};

use super::downlink::Downlink;

/// The newest of a site message, and when it came.
pub(crate) type Latest<T> = (Box<T>, Instant);

/// The newest message of one kind the site sealed for this session on `key` (and when it came),
/// kept by a subscriber (returned: it lives as long as it is held).
#[allow(clippy::type_complexity)]
fn keep_latest<T: Send + 'static>(
    z: &zenoh::Session,
    key: String,
    downlink: &Downlink,
    pick: fn(SiteToRemote) -> Option<Box<T>>,
) -> anyhow::Result<(Arc<Mutex<Option<Latest<T>>>>, zenoh::pubsub::Subscriber<()>)> {
    let latest: Arc<Mutex<Option<Latest<T>>>> = Arc::new(Mutex::new(None));
    let subscriber = {
        let latest = latest.clone();
        let downlink = downlink.clone();
        z.declare_subscriber(key)
            .callback(move |sample| {
                if let Some(m) = downlink.open(&sample.payload().to_bytes()).and_then(pick) {
                    if let Ok(mut l) = latest.lock() {
                        *l = Some((m, Instant::now()));
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?
    };
    Ok((latest, subscriber))
}

/// The newest scene and participants list the site sealed for this console, as they come.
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
    /// new one. The subscribers open only the new session's from here on, since the downlink
    /// follows the session in use.
    pub(crate) fn forget(&self) {
        if let Ok(mut s) = self.scene.lock() {
            *s = None;
        }
        if let Ok(mut r) = self.roster.lock() {
            *r = None;
        }
    }
}

/// Subscribe to the site's scene and participants list ([`SiteViews`]).
pub(crate) fn site_views(
    z: &zenoh::Session,
    space: &gateway_core::protocol::keys::SiteKeys,
    downlink: &Downlink,
) -> anyhow::Result<SiteViews> {
    let (scene, scenes) = keep_latest(z, space.scene(), downlink, |m| match m {
        SiteToRemote::Scene(s) => Some(s),
        _ => None,
    })?;
    let (roster, rosters) = keep_latest(z, space.roster(), downlink, |m| match m {
        SiteToRemote::Roster(r) => Some(r),
        _ => None,
    })?;
    Ok(SiteViews {
        scene,
        roster,
        _subscribers: [scenes, rosters],
    })
}
