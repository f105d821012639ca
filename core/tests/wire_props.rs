//! The wire codec: random round trips of every message, and random or mutated bytes never
//! panic a decoder. (cargo-fuzz needs a nightly toolchain, which this machine cannot fetch; these
//! property tests stand in for the fuzz targets and run in CI.)

use gateway_core::protocol::remote_to_site::{ModeRequest, ShownFrame, TeleopCommand};
use gateway_core::protocol::wire::*;
use gateway_core::protocol::SessionId;
use gateway_core::time::RemoteTime;
use proptest::prelude::*;

/// The run key and the site's key name the tests seal under, as a console has them from its
/// Accept.
fn run() -> gateway_core::secret::RunKey {
    gateway_core::secret::RunKey([0; 32])
}
const SITE: &str = "localhost";
fn sealer() -> gateway_core::secret::Sealer {
    gateway_core::secret::Sealer::new(&run(), SITE)
}

fn key() -> ring::hmac::Key {
    ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"0123456789abcdef0123456789abcdef")
}

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![any::<f64>(), -1.0..1.0f64]
}

fn command() -> impl Strategy<Value = TeleopCommand> {
    (
        any::<u64>(),
        any::<u64>(),
        any::<i64>(),
        any::<bool>(),
        proptest::array::uniform6(any_f64()),
        any_f64(),
        any_f64(),
        0..3u8,
        any::<u8>(),
        proptest::option::of((any::<u8>(), any::<u64>())),
    )
        .prop_map(
            |(session, seq, sent, deadman, twist, guidewire, catheter, mode, pose, frame)| {
                TeleopCommand {
                    session: SessionId(session),
                    seq,
                    sent_at: RemoteTime(sent),
                    deadman,
                    twist,
                    guidewire,
                    catheter,
                    mode: match mode {
                        0 => ModeRequest::Position,
                        1 => ModeRequest::NullSpace,
                        _ => ModeRequest::GoToPose(pose),
                    },
                    shown_frame: frame.map(|(plane, id)| ShownFrame { plane, id }),
                }
            },
        )
}

fn remote_message() -> impl Strategy<Value = RemoteToSite> {
    prop_oneof![
        command().prop_map(|c| RemoteToSite::Authenticated(Authenticated {
            session: c.session,
            body: RemoteBody::Command(c)
        })),
        (any::<u64>(), any::<u64>(), any::<i64>(), any::<i64>()).prop_map(|(s, id, t2, t3)| {
            RemoteToSite::Authenticated(Authenticated {
                session: SessionId(s),
                body: RemoteBody::ProbeReply {
                    id,
                    t2: RemoteTime(t2),
                    t3: RemoteTime(t3),
                },
            })
        }),
        (any::<u64>(), 0..3u8).prop_map(|(s, k)| RemoteToSite::Authenticated(Authenticated {
            session: SessionId(s),
            body: match k {
                0 => RemoteBody::RequestAuthority,
                1 => RemoteBody::RequestHandover,
                _ => RemoteBody::ReleaseAuthority,
            }
        })),
        (
            any::<i64>(),
            any::<[u8; 32]>(),
            any::<[u8; 32]>(),
            proptest::collection::vec(any::<u8>(), 0..2000),
            proptest::collection::vec(any::<u8>(), 0..100),
            "[a-z0-9.:\\-]{0,60}"
        )
            .prop_map(
                |(sent_unix_ms, client_nonce, ephemeral_public, certificate, signature, site)| {
                    RemoteToSite::Hello(Hello {
                        sent_unix_ms,
                        client_nonce,
                        ephemeral_public,
                        site,
                        certificate,
                        signature,
                    })
                }
            ),
    ]
}

fn state() -> impl Strategy<Value = SiteState> {
    (
        any::<u64>(),
        any::<u64>(),
        0..8u8,
        proptest::option::of(any::<u64>()),
        any::<u32>(),
        proptest::option::of(any::<u64>()),
        proptest::array::uniform7(any_f64()),
        proptest::array::uniform8(any::<u64>()),
    )
        .prop_map(|(seq, t, st, auth, bits, rtt, q, rejected)| SiteState {
            seq,
            site_time_ns: t,
            state: st,
            authority: auth.map(SessionId),
            reasons: bits,
            limits: bits.rotate_left(7),
            speed_scale: q[0],
            latency_scale: q[1],
            view_scale: q[2],
            rtt_ns: rtt,
            view_age_ns: rtt.map(|r| r / 2),
            q,
            magnet_position: [q[3], q[4], q[5]],
            magnet_axis: [q[6], q[0], q[1]],
            guidewire: [q[2], q[3]],
            catheter: [q[4], q[5]],
            target_field_t: q[6],
            clearance_m: q[0],
            condition_number: q[1],
            last_accepted_seq: seq / 2,
            accepted: seq / 3,
            rejected,
        })
}

/// Floats compare by bits so NaN payloads round-trip too.
fn same<T: std::fmt::Debug>(a: &T, b: &T) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 5000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_2026), ..ProptestConfig::default() })]

    #[test]
    fn remote_messages_round_trip(msg in remote_message()) {
        let bytes = encode_remote_to_site(&msg, Some(&key())).unwrap();
        let back = decode_remote_to_site(&bytes).unwrap();
        prop_assert!(same(&back, &msg));
        if matches!(msg, RemoteToSite::Authenticated(_)) {
            prop_assert!(verify_tag(&key(), &bytes).is_ok());
        }
    }

    #[test]
    fn site_messages_round_trip(s in state(), session in any::<u64>(), id in any::<u64>(), reason in "[a-z ]{0,40}") {
        for msg in [
            SiteToRemote::State(Box::new(s.clone())),
            SiteToRemote::Probe(ProbeMsg { session: SessionId(session), id, t1_ns: id ^ session }),
            SiteToRemote::Reject(reason.clone()),
            SiteToRemote::Accept(Accept {
                session: SessionId(session),
                stream: id ^ 7,
                site_time_ns: id.rotate_left(7),
                client_nonce: [1; 32],
                server_nonce: [2; 32],
                ephemeral_public: [3; 32],
                certificate: vec![4; (id % 3000) as usize],
                signature: vec![5; 72],
                run_key: [6; 48],
            }),
        ] {
            let bytes = encode_site_to_remote(&msg);
            prop_assert!(same(&decode_site_to_remote(&bytes).unwrap(), &msg));
            if matches!(msg, SiteToRemote::State(_) | SiteToRemote::Probe(_)) {
                let sealed = seal(&msg, [(SessionId(session), &key())], &mut sealer());
                prop_assert!(same(&unseal(&sealed, SessionId(session), &key(), &run(), SITE).unwrap(), &msg));
                let mut flipped = sealed.clone();
                let at = (id as usize) % flipped.len();
                flipped[at] ^= 1 << (session % 8);
                prop_assert!(unseal(&flipped, SessionId(session), &key(), &run(), SITE).is_err());
            }
        }
    }

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = decode_remote_to_site(&bytes);
        let _ = decode_site_to_remote(&bytes);
        let _ = envelope_session(&bytes);
        let _ = verify_tag(&key(), &bytes);
        let _ = unseal(&bytes, SessionId(1), &key(), &run(), SITE);
    }

    #[test]
    fn mutated_messages_never_panic_and_never_verify(msg in remote_message(), at in any::<usize>(), bit in 0..8u8, cut in any::<usize>()) {
        let bytes = encode_remote_to_site(&msg, Some(&key())).unwrap();
        let mut flipped = bytes.clone();
        let i = at % flipped.len();
        flipped[i] ^= 1 << bit;
        let _ = decode_remote_to_site(&flipped);
        if matches!(msg, RemoteToSite::Authenticated(_)) {
            prop_assert!(verify_tag(&key(), &flipped).is_err());
        }
        let truncated = &bytes[..cut % bytes.len()];
        prop_assert!(decode_remote_to_site(truncated).is_err());
    }
}
