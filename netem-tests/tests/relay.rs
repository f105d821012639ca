//! The userspace impairment relay over real UDP sockets on loopback: delay, loss, and that a
//! seed repeats its decisions.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use gateway_core::sim::LinkProfile;
use netem_tests::relay::{Change, Direction, Relay};

/// Send `n` numbered datagrams through a relay into a sink; return (received ids, delays ms).
fn through(profile: LinkProfile, seed: u64, n: u32, schedule: Vec<Change>) -> (Vec<u32>, Vec<f64>) {
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sink.set_read_timeout(Some(Duration::from_millis(400)))
        .unwrap();
    let unused = UdpSocket::bind("127.0.0.1:0").unwrap();
    let relay = Relay::start(
        sink.local_addr().unwrap(),
        unused.local_addr().unwrap(),
        profile,
        LinkProfile::default(),
        seed,
        schedule,
    )
    .unwrap();
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    let start = Instant::now();
    // Receive on a thread, stamping arrivals as they happen.
    let receiver = std::thread::spawn(move || {
        let mut arrivals = Vec::new();
        let mut buf = [0u8; 16];
        while let Ok(len) = sink.recv(&mut buf) {
            if len == 4 {
                arrivals.push((
                    u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]),
                    start.elapsed(),
                ));
            }
        }
        arrivals
    });
    let mut sent_at = Vec::new();
    for i in 0..n {
        sent_at.push(start.elapsed());
        client.send_to(&i.to_le_bytes(), relay.addr).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    let arrivals = receiver.join().unwrap();
    let got: Vec<u32> = arrivals.iter().map(|(id, _)| *id).collect();
    let delays: Vec<f64> = arrivals
        .iter()
        .map(|(id, t)| (*t - sent_at[*id as usize]).as_secs_f64() * 1e3)
        .collect();
    let stats = relay.finish();
    assert_eq!(stats.up_in, u64::from(n));
    (got, delays)
}

#[test]
fn the_relay_delays_drops_and_repeats_from_its_seed() {
    let profile = LinkProfile {
        delay: Duration::from_millis(20),
        loss: 0.3,
        ..Default::default()
    };
    let (a, delays) = through(profile.clone(), 42, 300, Vec::new());
    let (b, _) = through(profile.clone(), 42, 300, Vec::new());
    let (c, _) = through(profile, 43, 300, Vec::new());
    // About 30 % lost, the same packets for the same seed, others for another seed.
    assert!(a.len() > 170 && a.len() < 250, "{}", a.len());
    assert_eq!(a, b);
    assert_ne!(a, c);
    let mut d = delays.clone();
    d.sort_by(f64::total_cmp);
    let median = d[d.len() / 2];
    assert!(d[0] >= 19.5, "min delay {}", d[0]);
    assert!(median < 26.0, "median delay {median}");
}

#[test]
fn a_scheduled_change_takes_effect() {
    // Clean for 200 ms, then everything dropped.
    let schedule = vec![Change {
        at: Duration::from_millis(200),
        direction: Direction::Up,
        profile: LinkProfile {
            delay: Duration::ZERO,
            loss: 1.0,
            ..Default::default()
        },
        label: "cut".into(),
    }];
    let (got, _) = through(
        LinkProfile {
            delay: Duration::ZERO,
            ..Default::default()
        },
        1,
        200,
        schedule,
    );
    // 2 ms apart (plus scheduling): roughly the first 60–100 arrive, none after the cut.
    assert!(got.len() > 30 && got.len() < 110, "{}", got.len());
    assert!(
        got.windows(2).all(|w| w[1] == w[0] + 1),
        "no loss before the cut"
    );
}

#[test]
fn the_video_flow_reaches_its_own_port_through_the_same_impairment() {
    let zenoh = UdpSocket::bind("127.0.0.1:0").unwrap();
    let video = UdpSocket::bind("127.0.0.1:0").unwrap();
    for s in [&zenoh, &video] {
        s.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
    }
    let delay = Duration::from_millis(30);
    let relay = Relay::start(
        zenoh.local_addr().unwrap(),
        video.local_addr().unwrap(),
        LinkProfile {
            delay,
            ..Default::default()
        },
        LinkProfile {
            delay,
            ..Default::default()
        },
        7,
        Vec::new(),
    )
    .unwrap();
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client
        .set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    let t = Instant::now();
    client.send_to(b"video", relay.video_addr).unwrap();
    let mut buf = [0u8; 16];
    let (n, from) = video.recv_from(&mut buf).unwrap();
    assert_eq!(&buf[..n], b"video");
    assert!(t.elapsed() >= delay, "the video flow is delayed too");
    assert!(zenoh.recv(&mut buf).is_err(), "nothing on the zenoh port");
    // The answer goes back to the client from the video port, delayed again.
    video.send_to(b"back", from).unwrap();
    let (n, back_from) = client.recv_from(&mut buf).unwrap();
    assert_eq!(&buf[..n], b"back");
    assert_eq!(back_from, relay.video_addr);
    assert!(t.elapsed() >= 2 * delay);
    let stats = relay.finish();
    assert_eq!((stats.up_out, stats.down_out), (1, 1));
}
