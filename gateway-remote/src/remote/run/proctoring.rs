//! Chat and telestration as a console takes part (issue #15): the page's messages and this
//! console's own pointer, sealed on the proctor key, and what the site relays back.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use zenoh::Wait;

use certs::Role;
use gateway_core::proctor::ProctorMsg;
use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::wire::{self, Authenticated, RemoteBody, RemoteToSite, SiteToRemote};

use super::open::FromSiteFeeds;
use crate::remote::downlink::Downlink;
use crate::remote::session::{proctor_publisher, Current};
use crate::viewer::Console;

/// Chat and telestration (issue #15): the page's messages (and, with `point_every`, a pointer
/// of this console's own, `RemoteSettings::point_every`) sealed with this session's key on
/// the proctor key (never the command key), and what the site relays to the page, as a console
/// of `role` takes it. What is returned lives as long as it is held, and the threads with it.
pub(super) fn relay_proctoring(
    z: &zenoh::Session,
    space: &SiteKeys,
    role: Role,
    downlink: &Downlink,
    current: &Arc<RwLock<Current>>,
    console: Option<&Arc<Console>>,
    (site, point_every): (&FromSiteFeeds, Option<Duration>),
) -> anyhow::Result<(zenoh::pubsub::Subscriber<()>, Option<Pointing>)> {
    let proctor_up = Arc::new(proctor_publisher(z, space)?);
    let send = {
        let current = current.clone();
        move |msg: ProctorMsg| -> bool {
            let Ok((session, key)) = current.read().map(|c| (c.session, c.key.clone())) else {
                return false;
            };
            let envelope = RemoteToSite::Authenticated(Authenticated {
                session,
                body: RemoteBody::Proctor(msg),
            });
            if let Ok(bytes) = wire::encode_remote_to_site(&envelope, Some(&key)) {
                let _ = proctor_up.put(bytes).wait();
            }
            true
        }
    };
    if let Some(messages) = console.and_then(|c| c.take_proctor_messages()) {
        let send = send.clone();
        std::thread::Builder::new()
            .name("proctor".into())
            .spawn(move || {
                while let Ok(msg) = messages.recv() {
                    if !send(msg) {
                        break;
                    }
                }
            })?;
    }
    let pointed = PointsInFlight {
        pending: Arc::default(),
        sent: site.pointed.clone(),
    };
    let pointing = match point_every {
        Some(every) => Some(Pointing::start(every, pointed.clone(), send)?),
        None => None,
    };
    let relayed = site.relayed.clone();
    let console = console.cloned();
    let keys = (space.proctor_down(), space.signed_proctor());
    let current = current.clone();
    let subscriber =
        crate::remote::downlink::subscribe(z, space, role, downlink, keys, move |m| {
            let SiteToRemote::Proctor(r) = m else { return };
            if let Ok(mut a) = relayed.lock() {
                a.push(r.seq, gateway_link::clock::unix_nanos());
            }
            if let Ok(c) = current.read() {
                pointed.on_relayed(&r, &gateway_core::panel::short(c.session));
            }
            if let Some(c) = &console {
                c.on_relayed(*r);
            }
        })?;
    Ok((subscriber, pointing))
}

/// The pointers this console sent by itself and the site has not yet relayed back: each one's
/// position and wall-clock send time, the newest [`PointsInFlight::KEPT`]. When the site relays
/// one back (by this console's session, at the same position), its relay number and send time
/// go to `sent` (the report's `pointers_sent`): the harness then times it to every observer by
/// the relay number, whatever the site refused or the network lost.
#[derive(Clone)]
struct PointsInFlight {
    /// Position and wall-clock Unix ns sent, oldest first.
    pending: Arc<Mutex<VecDeque<Sent>>>,
    sent: Arc<Mutex<crate::remote::Arrivals>>,
}

/// A pointer's position and when it was sent (wall-clock Unix ns).
type Sent = ([f32; 2], u64);

impl PointsInFlight {
    /// 64 pointers: 3.2 s at 20 a second, beyond which one is lost, not late.
    const KEPT: usize = 64;

    fn on_sent(&self, at: [f32; 2], unix_ns: u64) {
        if let Ok(mut p) = self.pending.lock() {
            if p.len() == Self::KEPT {
                p.pop_front();
            }
            p.push_back((at, unix_ns));
        }
    }

    fn on_relayed(&self, r: &gateway_core::proctor::Relayed, me: &str) {
        let ProctorMsg::Pointer { at, .. } = r.msg else {
            return;
        };
        if r.author != me {
            return;
        }
        let Ok(mut p) = self.pending.lock() else {
            return;
        };
        if let Some(i) = p.iter().position(|(a, _)| *a == at) {
            let (_, sent_ns) = p.remove(i).unwrap_or_default();
            if let Ok(mut s) = self.sent.lock() {
                s.push(r.seq, sent_ns);
            }
        }
    }
}

/// A live pointer on plane A every `every`, circling the image's centre as a proctor's hand
/// would move, sent by a thread of its own until stopped ([`PointsInFlight`] keeps when each
/// went).
pub(super) struct Pointing {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Pointing {
    fn start(
        every: Duration,
        sent: PointsInFlight,
        send: impl Fn(ProctorMsg) -> bool + Send + 'static,
    ) -> anyhow::Result<Pointing> {
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = stop.clone();
        let thread = std::thread::Builder::new()
            .name("pointer".into())
            .spawn(move || {
                let mut next = Instant::now();
                for n in 1u64.. {
                    if stopped.load(Ordering::Relaxed) {
                        break;
                    }
                    let angle = n as f32 * 0.1;
                    let at = [0.5 + 0.2 * angle.cos(), 0.5 + 0.2 * angle.sin()];
                    let at_ns = gateway_link::clock::unix_nanos();
                    sent.on_sent(at, at_ns);
                    if !send(ProctorMsg::Pointer {
                        plane: 0,
                        frame: 0,
                        at,
                    }) {
                        break;
                    }
                    next += every;
                    std::thread::sleep(next.saturating_duration_since(Instant::now()));
                }
            })?;
        Ok(Pointing {
            stop,
            thread: Some(thread),
        })
    }

    /// Stop pointing and wait for the last pointer to have gone (before the Goodbye, after
    /// which the site would refuse one as of an unknown session).
    pub(super) fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Pointing {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gateway_core::gate::CertRole;
    use gateway_core::proctor::Relayed;

    fn relayed(seq: u64, author: &str, msg: ProctorMsg) -> Relayed {
        Relayed {
            seq,
            at_ns: 0,
            author: author.into(),
            role: CertRole::Observer,
            msg,
        }
    }

    fn pointer(at: [f32; 2]) -> ProctorMsg {
        ProctorMsg::Pointer {
            plane: 0,
            frame: 0,
            at,
        }
    }

    #[test]
    fn a_pointer_relayed_back_is_timed_from_its_send_by_the_sites_relay_number() {
        let p = PointsInFlight {
            pending: Arc::default(),
            sent: Arc::default(),
        };
        p.on_sent([0.1, 0.2], 100);
        p.on_sent([0.3, 0.4], 150);
        // Another console's pointer at the same place, a chat line of this console's, and one
        // of its pointers that never went: none is one of the sent pointers.
        p.on_relayed(&relayed(7, "bbbbbbbb", pointer([0.1, 0.2])), "aaaaaaaa");
        let chat = ProctorMsg::Chat { text: "x".into() };
        p.on_relayed(&relayed(8, "aaaaaaaa", chat), "aaaaaaaa");
        p.on_relayed(&relayed(9, "aaaaaaaa", pointer([0.9, 0.9])), "aaaaaaaa");
        // The second came back first (the first was lost), then the first, then it again.
        p.on_relayed(&relayed(10, "aaaaaaaa", pointer([0.3, 0.4])), "aaaaaaaa");
        p.on_relayed(&relayed(11, "aaaaaaaa", pointer([0.1, 0.2])), "aaaaaaaa");
        p.on_relayed(&relayed(12, "aaaaaaaa", pointer([0.1, 0.2])), "aaaaaaaa");
        assert_eq!(p.sent.lock().unwrap().to_vec(), vec![[10, 150], [11, 100]]);
        // Bounded: only the newest KEPT wait for their relay.
        for i in 0..(3 * PointsInFlight::KEPT) {
            p.on_sent([i as f32, 0.0], i as u64);
        }
        assert_eq!(p.pending.lock().unwrap().len(), PointsInFlight::KEPT);
    }
}
