//! Fluoroscopy through a stock router (issue #18): the site publishes every frame once,
//! encrypted for the sessions it admitted and signed, and the router copies it to the observers
//! that take their video that way (`--video zenoh`), while the operator keeps the direct video
//! link. A router (here a rogue one the router relays everything to) can drop frames but not
//! paint its own, and a certificate the site revoked, which the router lets subscribe (zenoh
//! checks no revocation list), reads no frame (issue #13).

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gateway_core::fluoro::{sealed, FrameHeader};
use gateway_core::protocol::keys;
use gateway_core::protocol::wire::SiteToRemote;
use gateway_core::secret;
use gateway_link::zenoh_config::TlsFiles;
use zenoh::Wait;

use crate::common::*;

#[test]
fn observers_take_signed_fluoroscopy_through_the_router_and_a_routers_forgeries_are_refused() {
    let (_serial, dir, pki, port) = setup("fanout");
    // Carol's observer certificate is revoked at the site; the router, which knows nothing of
    // that, lets her subscribe. Small planes: this test is about who may paint and read them,
    // not about their size.
    let carol = issue_as(&pki, certs::Role::Observer, "carol");
    let carol_fp = certs::identity::fingerprint(&carol.cert_der().unwrap());
    let (rogue, site, router) = site_behind_a_router_with_a_rogue(
        &dir,
        &pki,
        port,
        &format!("revoked_certificates = [\"{carol_fp}\"]\n[fluoro]\npixels = 256\n"),
        14.0,
    );
    router
        .wait_for_sites(
            &TlsFiles::in_dir(&pki, "observer"),
            &["localhost"],
            Duration::from_secs(15),
        )
        .unwrap_or_else(|e| panic!("{e:#}"));
    let space = keys::SiteKeys::new("localhost").unwrap();
    // Carol's client on the router, which the forger also takes the newest genuine frame from
    // (a router peer of the same region does not hear the site, a peer too, through zenohd:
    // the routing note in docs/scale.md; any console could hand it the frames anyway).
    let tap = zenoh_client(&TlsFiles::in_dir(&pki, "carol"), &router.endpoint);
    let genuine = Arc::new(Mutex::new(None::<Vec<u8>>));
    // What reached Carol signed by the site, and how much of it she could read as a frame.
    let (signed_seen, readable) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    // (The site's own frames only: the tap hears the forgeries too.)
    let site_key = site_public_key(&pki);
    let _frames = {
        let (genuine, key) = (genuine.clone(), site_key.clone());
        let (signed_seen, readable) = (signed_seen.clone(), readable.clone());
        tap.declare_subscriber(space.fluoro())
            .callback(move |s| {
                let b = s.payload().to_bytes().to_vec();
                if let Ok(inside) = sealed::open(&b, "localhost", &key) {
                    signed_seen.fetch_add(1, Ordering::Relaxed);
                    // A frame message where the header would be, or anywhere inside.
                    let plain = FrameHeader::decode(inside).is_ok()
                        || inside.windows(4).any(|w| w == b"TSGF");
                    readable.fetch_add(u64::from(plain), Ordering::Relaxed);
                    *genuine.lock().unwrap() = Some(b);
                }
            })
            .wait()
            .unwrap()
    };
    // Everything else the site publishes for the consoles (state, scene, participants list,
    // probes, relayed chat: sealed per session, or signed once for the observers), as Carol
    // receives it: how many, and how many with a site message inside in the clear.
    let (down_seen, down_plain) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let _down = {
        let (seen, plain) = (down_seen.clone(), down_plain.clone());
        tap.declare_subscriber(space.down_all())
            .callback(move |s| {
                if s.key_expr().as_str().ends_with("/fluoro") {
                    return;
                }
                let b = s.payload().to_bytes();
                seen.fetch_add(1, Ordering::Relaxed);
                plain.fetch_add(u64::from(site_message_inside(&b)), Ordering::Relaxed);
            })
            .wait()
            .unwrap()
    };
    let script = script(&dir.0, 1.0);
    let operator = remote(
        port,
        &pki,
        "operator",
        &script,
        10.0,
        &dir.0.join("operator.json"),
        &[],
    );
    let observer = Command::new(exe())
        .args(["remote", "--quiet", "--no-viewer", "--identity", "observer"])
        .args(["--connect", &router.endpoint, "--site-name", "localhost"])
        .args(["--video", "zenoh", "--connect-timeout-ms", "5000"])
        .arg("--pki-dir")
        .arg(&pki)
        .arg("--script")
        .arg(&script)
        .args(["--duration-s", "10"])
        .arg("--report")
        .arg(dir.0.join("observer.json"))
        .arg("--record-dir")
        .arg(dir.0.join("observer-recordings"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let _reap = Reap(observer.id());

    // Forge once a genuine frame has been seen: for 4 s at 20 Hz, (1) garbage, (2) a frame
    // message unsealed, (3) a genuine sealed frame with one byte of its ciphertext changed,
    // (4) the genuine envelope re-signed with the rogue's own certificate key (of the CA, but
    // not the site's), (5) a frame the rogue encrypted under a key of its own and signed.
    let seen_by = Instant::now() + Duration::from_secs(8);
    while genuine.lock().unwrap().is_none() {
        if Instant::now() > seen_by {
            interrupt(&site.child);
            let s = site.finish(&dir.0.join("site.json"));
            panic!(
                "no signed frame reached a client of the router in 8 s: site {}",
                s["fluoro"]
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let rogue_signer =
        certs::session::Signer::new(&certs::pki::load_identity(&pki, "rogue-router").unwrap())
            .unwrap();
    let forged = AtomicU64::new(0);
    let until = Instant::now() + Duration::from_secs(4);
    while Instant::now() < until {
        let real = genuine.lock().unwrap().clone().unwrap();
        let envelope = sealed::open(&real, "localhost", &site_key)
            .unwrap()
            .to_vec();
        let mut flipped = real.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x55;
        let resign = |body: &[u8]| {
            sealed::seal(
                &rogue_signer
                    .sign_digest(&sealed::digest("localhost", body))
                    .unwrap(),
                body,
            )
            .unwrap()
        };
        let resigned = resign(&envelope);
        let own = resign(&secret::encrypt(
            &secret::RunKey([0x42; 32]),
            secret::Purpose::Frame,
            "localhost",
            [0; 12],
            &frame_message(),
        ));
        for bytes in [vec![0xAB; 300], frame_message(), flipped, resigned, own] {
            rogue.put(space.fluoro(), bytes).wait().unwrap();
        }
        forged.fetch_add(5, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(50));
    }
    let op_out = wait_ok(operator);
    let ob_out = wait_ok(observer);
    let s = site.finish(&dir.0.join("site.json"));
    drop(rogue);
    drop(tap);
    drop(router);
    let op = read(&dir.0.join("operator.json"));
    let ob = read(&dir.0.join("observer.json"));
    let routed = &ob["video_routers"];
    let (signed_seen, readable) = (
        signed_seen.load(Ordering::Relaxed),
        readable.load(Ordering::Relaxed),
    );
    let (down_seen, down_plain) = (
        down_seen.load(Ordering::Relaxed),
        down_plain.load(Ordering::Relaxed),
    );
    println!(
        "forged {}; revoked Carol on the router: {signed_seen} frames signed by the site, {readable} readable; \
         {down_seen} other messages of the site, {down_plain} with a message in the clear; \
         observer through the router: {routed}, shown {}; operator (direct link) shown {}; site fan-out {}",
        forged.load(Ordering::Relaxed),
        ob["fluoro"]["shown"],
        op["fluoro"]["shown"],
        s["fluoro"]["fanout"]
    );
    let _ = (op_out, ob_out);
    // The observer saw the site's frames through the router, both planes…
    for plane in [0, 1] {
        assert!(
            ob["fluoro"]["shown"][plane].as_f64().unwrap() >= 30.0,
            "plane {plane}: {ob}"
        );
    }
    assert!(num(routed, &["passed"]) >= 60.0, "{routed}");
    // … and none of the forgeries: each kind reached it and was refused for what it is.
    let refused = |why: &str| routed["refused"][why].as_f64().unwrap_or(0.0);
    assert!(
        refused("seal") >= 10.0,
        "garbage and unsealed frames: {routed}"
    );
    assert!(
        refused("signature") >= 15.0,
        "altered, re-signed and the rogue's own frames: {routed}"
    );
    // Carol, revoked, had every frame the site published (as many as the admitted observer
    // was shown), each signed by the site, and could read none of them.
    assert!(signed_seen >= 60, "{signed_seen}");
    assert_eq!(readable, 0, "of {signed_seen}");
    // Nor the state, the participants list or anything else the site published: the
    // operator's sealed states alone are 100 a second for 10 s. (The check finds a message
    // in the clear behind a prefix, as the seals carried them before.)
    let clear = gateway_core::protocol::wire::encode_site_to_remote(&SiteToRemote::Roster(
        Box::new(gateway_core::protocol::wire::Roster {
            site_time_ns: 1,
            participants: Vec::new(),
        }),
    ));
    assert!(site_message_inside(&[&[0x14u8; 9][..], &clear].concat()));
    assert!(down_seen >= 500, "{down_seen}");
    assert_eq!(down_plain, 0, "of {down_seen}");
    // Before the site's first scene names its stream (5 a second), nothing is shown.
    assert!(refused("unbound_stream") <= 6.0, "{routed}");
    // The operator kept the direct link (nothing of it through the routers) and drove.
    assert!(op["video_routers"].is_null(), "{op}");
    assert!(op["fluoro"]["shown"][0].as_f64().unwrap() >= 30.0, "{op}");
    assert!(num(&s, &["accepted"]) > 500.0, "{s}");
    // The site signed and published frames once for the routers while someone subscribed.
    assert!(num(&s, &["fluoro", "fanout", "frames"]) >= 60.0, "{s}");
    assert_eq!(num(&s, &["fluoro", "fanout", "sign_errors"]), 0.0, "{s}");
    // And every signed state, scene and list it meant for the observers went out: none lost to a
    // failed nonce or signature (the field is there: `num` fails on a missing one).
    assert_eq!(num(&s, &["outbound_unsigned"]), 0.0, "{s}");
}

/// Whether `bytes` carry a site → remote message (a probe, state, scene, proctor message or
/// participants list) in the clear anywhere inside: its wire header, magic `TS`, the version,
/// the type. Before the site encrypted them, every sealed and signed message did, after its
/// seal's or signature's prefix. (A chance match in 4 random bytes: about one in 10⁹.)
fn site_message_inside(bytes: &[u8]) -> bool {
    use gateway_core::protocol::wire::{MAGIC, VERSION};
    bytes
        .windows(4)
        .skip(1)
        .any(|w| w[..2] == MAGIC && w[2] == VERSION && (18..=23).contains(&w[3]) && w[3] != 20)
}

/// A frame message for plane A of stream 1 (what the rogue would have a console paint).
fn frame_message() -> Vec<u8> {
    FrameHeader {
        plane: 0,
        planes: 2,
        kind: gateway_core::fluoro::Kind::Live,
        codec: gateway_core::fluoro::Codec::Jpeg,
        bits: 8,
        quality: 50,
        width: 2,
        height: 2,
        window_lo: 0,
        window_hi: 255,
        stream: 1,
        id: 1_000_000,
        captured: gateway_core::time::Time::ZERO,
        encoded: gateway_core::time::Time::ZERO,
    }
    .encode(&[0, 255, 0, 255])
}

/// The site's certificate's public key, as the console takes it from the verified Accept.
fn site_public_key(pki: &std::path::Path) -> Vec<u8> {
    let id = certs::pki::load_identity(pki, "site").unwrap();
    certs::session::Signer::new(&id)
        .unwrap()
        .public_key()
        .to_vec()
}
