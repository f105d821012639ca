//! Site → remote authenticated end to end (issue #13, defect 4): a peer with a server
//! certificate of the CA that the console also reaches (a second site on the console's stock
//! zenoh router, issue #18) publishes forged
//! states and probes on the site's keys while the operator drives. The console believes only
//! what the site sealed for its session: the forgeries are refused and counted, no forged state
//! reaches its view or its recording, no forged probe is answered, and teleop runs on. The same
//! peer answers the handshake with a forged Reject and a forged Accept; the console still opens
//! its session with the site. An observer console, which takes the state and the participants
//! list signed once for all observers (`protocol::signed`), refuses the states and lists the
//! peer signs with its own key of the CA, with the stream id of the site's run copied from the
//! genuine ones.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;

use gateway_core::protocol::wire::{self, ProbeMsg, SiteState, SiteToRemote};
use gateway_core::protocol::{keys, SessionId};

use crate::common::*;

/// The run key and the site's key name the tests seal under, as a console has them from its
/// Accept.
fn run() -> gateway_core::secret::RunKey {
    gateway_core::secret::RunKey([0; 32])
}
const SITE: &str = "localhost";
fn sealer() -> gateway_core::secret::Sealer {
    gateway_core::secret::Sealer::new(&run(), SITE)
}

/// A state that says all is well and nobody holds authority, except that it says `Fault`: a
/// state this run never reaches, so its name in the console's report would be the forgery.
fn forged_state(seq: u64) -> SiteToRemote {
    SiteToRemote::State(Box::new(SiteState {
        seq,
        site_time_ns: seq * 20_000_000,
        state: gateway_core::supervisor::State::Fault.code(),
        authority: None,
        reasons: 0,
        limits: 0,
        speed_scale: 1.0,
        latency_scale: 1.0,
        view_scale: 1.0,
        rtt_ns: Some(1_000_000),
        view_age_ns: Some(1_000_000),
        q: [0.0; 7],
        magnet_position: [0.0; 3],
        magnet_axis: [0.0, 0.0, 1.0],
        guidewire: [0.0; 2],
        catheter: [0.0; 2],
        target_field_t: 0.0,
        clearance_m: 1.0,
        condition_number: 1.0,
        last_accepted_seq: u64::MAX,
        accepted: 0,
        rejected: [0; 8],
    }))
}

/// The first console presence key (not the site's) that `tap` sees declared, once it is: what
/// a router, or any client on it, learns of who joined.
fn first_console_presence(
    tap: &zenoh::Session,
    space: &keys::SiteKeys,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Option<String>>>) {
    let seen = Arc::new(Mutex::new(None::<String>));
    let (first, site_alive) = (seen.clone(), space.alive_site());
    let subscriber = tap
        .liveliness()
        .declare_subscriber(space.alive_all())
        .callback(move |s| {
            let key = s.key_expr().as_str();
            if s.kind() == zenoh::sample::SampleKind::Put && key != site_alive {
                first.lock().unwrap().get_or_insert(key.to_string());
            }
        })
        .wait()
        .unwrap();
    (subscriber, seen)
}

/// An observer console through the router at `endpoint` for the site of `port`, running
/// `script` for `duration_s` with a connect timeout of `timeout_ms`, recording into
/// `dir/observer-recordings` (the report's path is the caller's).
fn observer_through(
    (endpoint, port): (&str, u16),
    pki: &std::path::Path,
    dir: &std::path::Path,
    script: &std::path::Path,
    (duration_s, timeout_ms): (u32, u32),
) -> Command {
    let mut c = Command::new(exe());
    c.args(["remote", "--quiet", "--identity", "observer"])
        .args(["--connect", endpoint])
        .args(["--video-connect", &format!("127.0.0.1:{}", port + 1)])
        .args(["--site-name", "localhost", "--no-viewer"])
        .arg("--pki-dir")
        .arg(pki)
        .arg("--script")
        .arg(script)
        .arg("--record-dir")
        .arg(dir.join("observer-recordings"))
        .args(["--duration-s", &duration_s.to_string()])
        .args(["--connect-timeout-ms", &timeout_ms.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

#[test]
fn forged_site_states_and_probes_are_refused_by_the_console_and_teleop_runs_on() {
    let (_serial, dir, pki, port) = setup("downlink");
    // The forger holds a router certificate of the CA: a compromised router in the path, the
    // party the end-to-end authentication is for (issue #18). The console's stock zenoh
    // router dials it as it would another router and forwards everything under `tsg/**`
    // between them, so the forger learns the operator's session id from its commands, squats
    // the handshake and forges into the site's space. (A site's certificate cannot: the
    // routers keep it to its own space, `router::two_sites_on_one_router_…`.)
    let (rogue, site, router) = site_behind_a_router_with_a_rogue(&dir, &pki, port, "", 15.0);
    // The real site's key space (the development PKI's site: `localhost`), which the forger
    // squats and forges into.
    let space = keys::SiteKeys::new("localhost").unwrap();
    let seen_session = Arc::new(Mutex::new(None::<SessionId>));
    let _up = {
        let seen = seen_session.clone();
        rogue
            .declare_subscriber(space.up())
            .callback(move |s| {
                if let Ok(id) = wire::envelope_session(&s.payload().to_bytes()) {
                    *seen.lock().unwrap() = Some(id);
                }
            })
            .wait()
            .unwrap()
    };
    // It also answers every handshake, first and faster than the site: a Reject, and an Accept
    // signed by nobody. The console must still take the site's Accept.
    let squatted = Arc::new(AtomicU64::new(0));
    let squatted_in = squatted.clone();
    let _squat = rogue
        .declare_queryable(space.handshake())
        .callback(move |q| {
            squatted_in.fetch_add(1, Ordering::Relaxed);
            let answers = [
                SiteToRemote::Reject("handshake refused: forged by the squatter".into()),
                SiteToRemote::Accept(wire::Accept {
                    session: SessionId(0xBAD),
                    stream: 0xBAD,
                    site_time_ns: 0xBAD,
                    client_nonce: [0; 32],
                    server_nonce: [1; 32],
                    ephemeral_public: [2; 32],
                    certificate: vec![3; 300],
                    signature: vec![4; 70],
                    run_key: [5; 48],
                }),
            ];
            for a in answers {
                let _ = q
                    .reply(q.key_expr().clone(), wire::encode_site_to_remote(&a))
                    .wait();
            }
        })
        .wait()
        .unwrap();
    // The stream of the site's signed states, as the genuine ones say it in clear to anyone on
    // the path. (The rogue, a peer, is not sent what the site, another peer, publishes: zenohd
    // does not relay between two peers. A client of the router with an observer's certificate
    // reads it for the rogue, as a compromised router would.)
    let tap = zenoh_client(
        &certs::pki::TlsFiles::in_dir(&pki, "observer"),
        &router.endpoint,
    );
    let signed_stream = Arc::new(Mutex::new(None::<u64>));
    let _signed = {
        let seen = signed_stream.clone();
        tap.declare_subscriber(space.signed_state())
            .callback(move |s| {
                let b = s.payload().to_bytes();
                let n = b.get(5).map_or(0, |n| usize::from(*n));
                if let Some(stream) = b.get(6 + n..14 + n) {
                    *seen.lock().unwrap() = Some(u64::from_le_bytes(stream.try_into().unwrap()));
                }
            })
            .wait()
            .unwrap()
    };
    let rogue_signer =
        certs::session::Signer::new(&certs::pki::load_identity(&pki, "rogue-router").unwrap())
            .unwrap();
    let script = script(&dir.0, 0.5);
    let observer = observer_through((&router.endpoint, port), &pki, &dir.0, &script, (12, 3000))
        .arg("--report")
        .arg(dir.0.join("observer.json"))
        .spawn()
        .unwrap();
    let _reap_observer = Reap(observer.id());
    let operator = Command::new(exe())
        .args(["remote", "--quiet", "--identity", "operator"])
        .args(["--connect", &router.endpoint])
        .args(["--video-connect", &format!("127.0.0.1:{}", port + 1)])
        .args(["--site-name", "localhost"])
        .arg("--pki-dir")
        .arg(&pki)
        .arg("--script")
        .arg(&script)
        .args([
            "--duration-s",
            "12",
            "--connect-timeout-ms",
            "3000",
            "--no-viewer",
        ])
        .arg("--report")
        .arg(dir.0.join("operator.json"))
        .arg("--record-dir")
        .arg(dir.0.join("remote-recordings"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Forge for 4 s at 100 Hz each: states unsealed, states sealed under a key the forger made
    // up, and probes for the operator's session (a console that answered them would hand the
    // forger's timestamps to the site's clock sync).
    // The console drives for 12 s; the forger waits up to 6 s for its first command (a fresh
    // CI run on two cores took more than 1.5 s to open the router's links and hand-shake).
    let seen_by = Instant::now() + Duration::from_secs(6);
    let session = loop {
        if let Some(id) = *seen_session.lock().unwrap() {
            break id;
        }
        assert!(
            Instant::now() < seen_by,
            "the forger saw none of the operator's commands in 6 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let made_up = gateway_core::gate::SessionKey([0x66; 32]).hmac();
    let forged = AtomicU64::new(0);
    let forged_signed = AtomicU64::new(0);
    for i in 0..400u64 {
        if let Some(stream) = *signed_stream.lock().unwrap() {
            use gateway_core::protocol::signed;
            let roster = SiteToRemote::Roster(Box::new(wire::Roster {
                site_time_ns: u64::MAX - 400 + i,
                participants: Vec::new(),
            }));
            for (msg, key) in [
                (forged_state(1_000_000 + i), space.signed_state()),
                (roster, space.signed_roster()),
            ] {
                let body = signed::body(stream, &msg);
                let sig = rogue_signer
                    .sign_digest(&signed::digest("localhost", &body))
                    .unwrap();
                let bytes = signed::seal(&sig, &body).unwrap();
                rogue.put(key, bytes).wait().unwrap();
                forged_signed.fetch_add(1, Ordering::Relaxed);
            }
        }
        let state = forged_state(1_000_000 + i);
        let probe = SiteToRemote::Probe(ProbeMsg {
            session,
            id: 1_000_000 + i,
            t1_ns: 0,
        });
        for bytes in [
            wire::encode_site_to_remote(&state),
            wire::seal(&state, [(session, &made_up)], &mut sealer()),
        ] {
            rogue.put(space.state(), bytes).wait().unwrap();
        }
        for bytes in [
            wire::encode_site_to_remote(&probe),
            wire::seal(&probe, [(session, &made_up)], &mut sealer()),
        ] {
            rogue.put(space.probe(), bytes).wait().unwrap();
        }
        forged.fetch_add(4, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = wait_ok(operator);
    wait_ok(observer);
    let s = site.finish(&dir.0.join("site.json"));
    drop(rogue);
    drop(router);
    let op = read(&dir.0.join("operator.json"));
    let obs = read(&dir.0.join("observer.json"));
    let forged_signed = forged_signed.load(Ordering::Relaxed) as f64;
    let obs_refused = num(&obs, &["downlink_refused", "unauthenticated"]);
    println!(
        "forged signed states and lists {forged_signed}, the observer refused {obs_refused}: {obs}"
    );
    // The observer got the site's signed states, refused every state and list the rogue signed
    // (counted beside the 400 unsealed probes it refused too, as every console does), and
    // believed none of them: a forged list believed would have become the newest, and the
    // site's genuine ones after it refused as older.
    assert!(forged_signed > 600.0, "{forged_signed}");
    assert!(obs_refused >= 0.9 * (forged_signed + 400.0), "{obs}");
    assert!(obs_refused <= forged_signed + 400.0, "{obs}");
    assert!(num(&obs, &["states_received"]) > 100.0, "{obs}");
    let obs_states = strings(&obs, "states");
    assert!(!obs_states.contains(&"Fault"), "{obs_states:?}");
    assert!(obs_states.contains(&"Teleop"), "{obs_states:?}");
    let forged = forged.load(Ordering::Relaxed) as f64;
    let refused = num(&op, &["downlink_refused", "unauthenticated"]);
    println!("forged {forged}, refused {refused}; operator {op}");
    assert!(
        squatted.load(Ordering::Relaxed) >= 1,
        "the squatter saw no handshake"
    );
    // The forgeries reached the console (the router carries them) and were all refused.
    assert!(
        refused >= 0.9 * forged,
        "refused {refused} of {forged}: {op}"
    );
    assert!(refused <= forged, "genuine messages refused too: {op}");
    let states: Vec<&str> = strings(&op, "states");
    assert!(
        !states.contains(&"Fault"),
        "a forged state was believed: {states:?}"
    );
    assert!(states.contains(&"Teleop"), "{states:?}");
    // No forged probe was answered: every reply the site got was for a probe it sent.
    assert_eq!(num(&s, &["probe_replies", "rejected"]), 0.0, "{s}");
    assert!(num(&s, &["probe_replies", "used"]) > 20.0, "{s}");
    assert!(op["site_rtt_ms"].as_f64().is_some(), "{op}");
    // Teleop ran on: the operator held authority and its commands were taken.
    assert_eq!(op["had_authority"], true, "{op}");
    let sent = num(&op, &["commands_sent"]);
    assert!(num(&s, &["accepted"]) > 0.9 * sent, "{s}");
    assert!(num(&op, &["states_received"]) > 100.0, "{op}");
    // The console's recording holds no forged state, and the fault as an error event.
    let rec = std::fs::read(recording_in(&dir.0.join("remote-recordings"))).unwrap();
    let messages = gateway_core::record::scan(&rec).messages;
    let text = |topic: &str| -> Vec<String> {
        messages
            .iter()
            .filter(|m| m.topic == topic)
            .map(|m| String::from_utf8_lossy(&m.data).into_owned())
            .collect()
    };
    let states = text(gateway_core::record::topics::REMOTE_SITE_STATE);
    assert!(states.len() > 100, "{} states recorded", states.len());
    assert!(
        states[0].contains("\"last_accepted_seq\":"),
        "{}",
        states[0]
    );
    assert!(
        states.iter().all(|s| !s.contains("18446744073709551615")),
        "a forged state (last_accepted_seq u64::MAX) was recorded"
    );
    let events = text(gateway_core::record::topics::REMOTE_EVENT);
    assert!(
        events
            .iter()
            .any(|e| e.contains("UNAUTHENTICATED site messages refused")
                && e.contains("\"level\":4")),
        "{events:?}"
    );
    let _ = out;
}

/// A compromised router replays the site's own signed states and lists, recorded earlier in the
/// same run, to an observer console (issue #18). They are genuine: the site's signature, this
/// run's stream; an observer that had nothing newer would have shown them as live (and, before
/// the site's time was in the Accept, did). The observer refuses every one as too old by the
/// site's clock as its Accept stamped it (`protocol::site_clock`), counts them apart from
/// forgeries, and still takes the site's fresh messages.
#[test]
fn the_sites_own_messages_replayed_from_earlier_in_the_run_are_refused_as_too_old() {
    let (_serial, dir, pki, port) = setup("replayed");
    let (rogue, site, router) = site_behind_a_router_with_a_rogue(&dir, &pki, port, "", 20.0);
    let space = keys::SiteKeys::new("localhost").unwrap();
    // What the router carries, as a compromised one reads it (a client with an observer's
    // certificate stands for it, as above).
    let tap = zenoh_client(
        &certs::pki::TlsFiles::in_dir(&pki, "observer"),
        &router.endpoint,
    );
    let recorded = Arc::new(Mutex::new(Vec::<(String, Vec<u8>, Instant)>::new()));
    let recording = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let _taps: Vec<_> = [space.signed_state(), space.signed_roster()]
        .into_iter()
        .map(|key| {
            let (recorded, recording) = (recorded.clone(), recording.clone());
            let key_name = key.clone();
            tap.declare_subscriber(key)
                .callback(move |s| {
                    let bytes = s.payload().to_bytes().to_vec();
                    if recording.load(Ordering::Relaxed) {
                        recorded
                            .lock()
                            .unwrap()
                            .push((key_name.clone(), bytes, Instant::now()));
                    }
                })
                .wait()
                .unwrap()
        })
        .collect();
    // The router cannot read the participants list (encrypted for admitted sessions:
    // `gateway_core::secret`); it sees the observer's presence token come, which the console
    // declares once its session is open.
    let (_presence, observer_listed) = first_console_presence(&tap, &space);
    // 1.5 s of the site's signed states (100 a second) and lists.
    let by = Instant::now() + Duration::from_secs(15);
    while recorded.lock().unwrap().len() < 150 {
        assert!(
            Instant::now() < by,
            "no signed states through the router in 15 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    recording.store(false, Ordering::Relaxed);
    let recorded = std::mem::take(&mut *recorded.lock().unwrap());
    let newest = recorded.iter().map(|r| r.2).max().unwrap();
    let script = script(&dir.0, 0.5);
    let observer = observer_through((&router.endpoint, port), &pki, &dir.0, &script, (8, 5000))
        .arg("--report")
        .arg(dir.0.join("observer.json"))
        .spawn()
        .unwrap();
    let _reap_observer = Reap(observer.id());
    // Replay once the observer's presence token is up (its session open, its subscriptions
    // declared a moment later) and every recorded message is at least 2.5 s old.
    let by = Instant::now() + Duration::from_secs(10);
    while observer_listed.lock().unwrap().is_none() {
        assert!(Instant::now() < by, "the observer was not listed in 10 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    while newest.elapsed() < Duration::from_millis(2500) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut replayed = 0u64;
    for _ in 0..3 {
        for (key, bytes, _) in &recorded {
            rogue.put(key, bytes.clone()).wait().unwrap();
            replayed += 1;
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    wait_ok(observer);
    drop(rogue);
    let _ = site.finish(&dir.0.join("site.json"));
    drop(router);
    let obs = read(&dir.0.join("observer.json"));
    let too_old = num(&obs, &["downlink_refused", "too_old"]);
    println!(
        "replayed {replayed} of the site's signed messages, the observer refused {too_old} as too old: {}",
        obs["downlink_refused"]
    );
    assert!(replayed >= 450, "{replayed}");
    // Every replay that reached it (the router carries them) was refused as too old, and
    // nothing else was.
    assert!(too_old >= 0.9 * replayed as f64, "{obs}");
    assert!(too_old <= replayed as f64, "{obs}");
    assert_eq!(
        num(&obs, &["downlink_refused", "unauthenticated"]),
        0.0,
        "{obs}"
    );
    // The site's own fresh messages were believed, none of them near the limit on loopback.
    assert!(num(&obs, &["states_received"]) > 200.0, "{obs}");
    let oldest = num(&obs, &["downlink_refused", "oldest_believed_us"]);
    assert!(
        oldest < 500_000.0,
        "a fresh message was {oldest} µs old at the least"
    );
    // The console's recording says so, as a warning, apart from forgeries.
    let rec = std::fs::read(recording_in(&dir.0.join("observer-recordings"))).unwrap();
    let events: Vec<String> = gateway_core::record::scan(&rec)
        .messages
        .iter()
        .filter(|m| m.topic == gateway_core::record::topics::REMOTE_EVENT)
        .map(|m| String::from_utf8_lossy(&m.data).into_owned())
        .collect();
    assert!(
        events
            .iter()
            .any(|e| e.contains("refused as TOO OLD") && e.contains("\"level\":3")),
        "{events:?}"
    );
    assert!(
        !events.iter().any(|e| e.contains("UNAUTHENTICATED")),
        "{events:?}"
    );
}

/// Issue #13, defect 3, with real processes: zenoh reports a presence key gone only when its
/// last token goes, and the ACL lets any participant declare tokens under any session's key. A
/// client with an observer's certificate on the router declares a token under a real observer
/// console's presence key; the console is then killed (SIGKILL, no goodbye). Its own token goes
/// with its transport, the other stays, so no presence loss ever reaches the site: before
/// `Gate::SILENT_CLOSE` the dead session stayed open to the end of the run. Now it is closed
/// 10 s after its last beat, counted as `silent_closed`.
#[test]
fn a_token_held_under_a_dead_consoles_presence_key_keeps_its_session_open_no_longer_than_10_s() {
    let (_serial, dir, pki, port) = setup("ghost");
    let (_rogue, site, router) = site_behind_a_router_with_a_rogue(&dir, &pki, port, "", 24.0);
    let space = keys::SiteKeys::new("localhost").unwrap();
    let tap = zenoh_client(
        &certs::pki::TlsFiles::in_dir(&pki, "observer"),
        &router.endpoint,
    );
    let (_presence, presence) = first_console_presence(&tap, &space);
    let script = script(&dir.0, 0.5);
    let mut observer =
        observer_through((&router.endpoint, port), &pki, &dir.0, &script, (60, 5000))
            .spawn()
            .unwrap();
    let reap = Reap(observer.id());
    let by = Instant::now() + Duration::from_secs(10);
    let key = loop {
        if let Some(k) = presence.lock().unwrap().clone() {
            break k;
        }
        assert!(Instant::now() < by, "the observer's presence never came");
        std::thread::sleep(Duration::from_millis(20));
    };
    let held = tap.liveliness().declare_token(key.clone()).wait().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let killed_at = Instant::now();
    observer.kill().unwrap();
    observer.wait().unwrap();
    reap.done();
    let s = site.finish(&dir.0.join("site.json"));
    println!(
        "token held under {key}; the observer killed {:.1} s before the site's end: silent_closed {}, presence_kept {}, open at end {}",
        killed_at.elapsed().as_secs_f64(),
        s["silent_closed"],
        s["presence_kept"],
        s["sessions_open_at_end"]
    );
    drop(held);
    drop(router);
    // The site ran on for more than 10 s after the kill (24 s in all; the observer was up by
    // about 4 s and killed 2 s later).
    assert!(killed_at.elapsed() > Duration::from_secs(11), "{s}");
    assert_eq!(num(&s, &["sessions", "observer"]), 1.0, "{s}");
    assert_eq!(num(&s, &["silent_closed"]), 1.0, "{s}");
    assert_eq!(num(&s, &["sessions_open_at_end"]), 0.0, "{s}");
}
