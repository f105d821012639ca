//! Publications leave the control thread through a bounded queue to a thread of their own: a
//! zenoh put can wait on locks shared with zenoh's own threads, and the real-time loop must
//! never wait on them. Log lines go the same way (printing can block on the stderr lock).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use gateway_core::protocol::keys;

/// What the control loop publishes.
#[derive(Debug, Clone, Copy)]
pub enum Outbound {
    /// A clock probe (RealTime, express, dropped under congestion).
    Probe,
    /// The state for the consoles (InteractiveHigh, dropped under congestion).
    State,
    /// The state's signed body for the observers ([`gateway_core::protocol::signed`]): signed
    /// here, off the control thread, and published once on the site's `state/signed` key while
    /// any console subscribes (InteractiveHigh, dropped under congestion).
    SignedState,
    /// The 3D scene for the consoles (InteractiveLow, dropped under congestion).
    Scene,
    /// The scene's signed body for the observers, published once on `scene/signed`
    /// (InteractiveLow, dropped under congestion).
    SignedScene,
    /// A relayed chat or telestration message (InteractiveLow, dropped under congestion).
    Proctor,
    /// A relayed message's signed body for the observers, signed and published once on
    /// `proctor/signed` in the proctor thread (InteractiveLow, dropped under congestion).
    SignedProctor,
    /// The participants list (InteractiveLow, dropped under congestion).
    Roster,
    /// The participants list's signed body for the observers, published once on
    /// `roster/signed` (InteractiveLow, dropped under congestion).
    SignedRoster,
    /// A log line for stderr.
    Log,
}

/// The control loop's end of the queues: never blocks, counts what it had to drop.
pub struct Publisher {
    tx: SyncSender<(Outbound, Vec<u8>)>,
    /// Relayed proctor messages: a queue and a thread of their own, so that however much the
    /// proctors draw, the state, probes and scene never wait behind it or are dropped for it.
    proctor_tx: SyncSender<(Outbound, Vec<u8>)>,
    /// Messages dropped because the queue was full.
    pub dropped: u64,
    /// Of those, relayed proctor messages.
    pub proctor_dropped: u64,
    /// Observers' messages not sent because no nonce could be drawn or the signing failed
    /// (counted by the publishing threads).
    pub unsigned: Arc<AtomicU64>,
}

impl Publisher {
    /// Queue `bytes` for publication as `kind`.
    pub fn send(&mut self, kind: Outbound, bytes: Vec<u8>) {
        if let Outbound::Proctor | Outbound::SignedProctor = kind {
            if self.proctor_tx.try_send((kind, bytes)).is_err() {
                self.proctor_dropped += 1;
            }
            return;
        }
        if self.tx.try_send((kind, bytes)).is_err() {
            self.dropped += 1;
        }
    }

    /// Queue a log line.
    pub fn log(&mut self, line: String) {
        self.send(Outbound::Log, line.into_bytes());
    }
}

/// Start the publishing thread on `z`; it runs until `shutdown`. What the observers take
/// signed is signed with `signer` (the site's certificate key).
pub fn spawn(
    z: &zenoh::Session,
    space: &keys::SiteKeys,
    signer: Arc<certs::session::Signer>,
    run_key: Arc<gateway_core::secret::RunKey>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<(Publisher, JoinHandle<()>)> {
    let (tx, rx) = sync_channel::<(Outbound, Vec<u8>)>(256);
    let probe_pub = gateway_link::zenoh_config::control_publisher(z, space.probe())?;
    // Every publication drops rather than queues under congestion (docs/protocol.md).
    let dropping = |key: String, priority: Priority| {
        z.declare_publisher(key)
            .priority(priority)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow::anyhow!("publisher: {e}"))
    };
    let state_pub = dropping(space.state(), Priority::InteractiveHigh)?;
    let signed_state_pub = dropping(space.signed_state(), Priority::InteractiveHigh)?;
    let scene_pub = dropping(space.scene(), Priority::InteractiveLow)?;
    let signed_scene_pub = dropping(space.signed_scene(), Priority::InteractiveLow)?;
    let roster_pub = dropping(space.roster(), Priority::InteractiveLow)?;
    let signed_roster_pub = dropping(space.signed_roster(), Priority::InteractiveLow)?;
    let proctor_pub = dropping(space.proctor_down(), Priority::InteractiveLow)?;
    let signed_proctor_pub = dropping(space.signed_proctor(), Priority::InteractiveLow)?;
    let signing = Signing {
        signer,
        key_name: space.name().to_string(),
        run_key,
        rng: ring::rand::SystemRandom::new(),
        unsigned: Arc::new(AtomicU64::new(0)),
    };
    let unsigned = signing.unsigned.clone();
    let (proctor_tx, proctor_rx) = sync_channel::<(Outbound, Vec<u8>)>(256);
    {
        let shutdown = shutdown.clone();
        let signing = signing.clone();
        std::thread::Builder::new()
            .name("publish-proctor".into())
            .spawn(move || {
                while !shutdown.load(Ordering::Relaxed) {
                    match proctor_rx.recv_timeout(Duration::from_millis(100)) {
                        Ok((Outbound::SignedProctor, body)) => {
                            signing.publish(&signed_proctor_pub, &body)
                        }
                        Ok((_, bytes)) => {
                            let _ = proctor_pub.put(bytes).wait();
                        }
                        Err(_) => {}
                    }
                }
            })?;
    }
    let thread = std::thread::Builder::new()
        .name("publish".into())
        .spawn(move || {
            while !shutdown.load(Ordering::Relaxed) {
                let Ok((kind, bytes)) = rx.recv_timeout(Duration::from_millis(100)) else {
                    continue;
                };
                let publisher = match kind {
                    Outbound::Probe => &probe_pub,
                    Outbound::State => &state_pub,
                    Outbound::SignedState => {
                        signing.publish(&signed_state_pub, &bytes);
                        continue;
                    }
                    Outbound::Scene => &scene_pub,
                    Outbound::SignedScene => {
                        signing.publish(&signed_scene_pub, &bytes);
                        continue;
                    }
                    Outbound::Roster => &roster_pub,
                    Outbound::SignedRoster => {
                        signing.publish(&signed_roster_pub, &bytes);
                        continue;
                    }
                    Outbound::Proctor | Outbound::SignedProctor => continue, // its own thread
                    Outbound::Log => {
                        eprintln!("{}", String::from_utf8_lossy(&bytes));
                        continue;
                    }
                };
                let _ = publisher.put(bytes).wait();
            }
        })?;
    Ok((
        Publisher {
            tx,
            proctor_tx,
            dropped: 0,
            proctor_dropped: 0,
            unsigned,
        },
        thread,
    ))
}

/// What encrypts and signs the observers' messages: the run key, the site's certificate key and
/// its key name.
#[derive(Clone)]
struct Signing {
    signer: Arc<certs::session::Signer>,
    key_name: String,
    run_key: Arc<gateway_core::secret::RunKey>,
    rng: ring::rand::SystemRandom,
    /// What could not be encrypted or signed, and so was not sent.
    unsigned: Arc<AtomicU64>,
}

impl Signing {
    /// Encrypt `body` ([`gateway_core::protocol::signed::body`]) under the run key, sign the
    /// envelope and publish it, if any console subscribes (zenoh's matching status: nothing is
    /// signed or sent otherwise). ECDSA P-256 signing is tens of µs: it happens here, never on
    /// the control thread.
    fn publish(&self, publisher: &zenoh::pubsub::Publisher<'static>, body: &[u8]) {
        use gateway_core::protocol::signed;
        use ring::rand::SecureRandom;
        if !subscribed(publisher) {
            return;
        }
        let mut nonce = [0u8; gateway_core::secret::NONCE_LEN];
        // Never a fixed nonce: without randomness nothing is sent, and that is counted.
        let sealed = self.rng.fill(&mut nonce).ok().and_then(|()| {
            let envelope = signed::encrypt(&self.run_key, &self.key_name, nonce, body);
            let digest = signed::digest(&self.key_name, &envelope);
            let sig = self.signer.sign_digest(&digest).ok()?;
            signed::seal(&sig, &envelope).ok()
        });
        match sealed {
            Some(bytes) => {
                let _ = publisher.put(bytes).wait();
            }
            None => {
                self.unsigned.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Whether any console subscribes to what `publisher` puts (zenoh's matching status; a failed
/// query counts as none: nothing is signed for nobody).
pub(crate) fn subscribed(publisher: &zenoh::pubsub::Publisher<'static>) -> bool {
    publisher
        .matching_status()
        .wait()
        .map(|m| m.matching())
        .unwrap_or(false)
}
