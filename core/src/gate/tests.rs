use super::*;
use crate::protocol::remote_to_site::TeleopCommand;
use crate::time::RemoteTime;

/// The run key and the site's key name the tests seal under, as a console has them from its
/// Accept.
fn run() -> crate::secret::RunKey {
    crate::secret::RunKey([0; 32])
}
const SITE: &str = "localhost";
fn sealer() -> crate::secret::Sealer {
    crate::secret::Sealer::new(&run(), SITE)
}

fn key(b: u8) -> SessionKey {
    SessionKey([b; 32])
}

/// A site → remote key other than `k`.
fn down(k: &SessionKey) -> SessionKey {
    SessionKey([!k.0[0]; 32])
}

/// Admit through a Hello of its own (fresh, never seen): each call's digest is the session id
/// and the key, so only a repeated (session, key) pair looks like a replay.
fn admit(
    g: &mut Gate,
    session: SessionId,
    role: CertRole,
    k: &SessionKey,
) -> Result<Role, Refusal> {
    let mut digest = [0u8; 32];
    digest[..8].copy_from_slice(&session.0.to_le_bytes());
    digest[8] = k.0[0];
    digest[9] = role as u8;
    // A certificate of its own for each session: one person each.
    let mut certificate = [0xC0; 32];
    certificate[..8].copy_from_slice(&session.0.to_le_bytes());
    g.admit(
        Time::from_millis(1),
        session,
        role,
        (k, &down(k)),
        &HelloStamp {
            certificate: Digest(certificate),
            ..stamp(digest)
        },
    )
}

const NOW_MS: i64 = 1_800_000_000_000;

fn stamp(digest: [u8; 32]) -> HelloStamp {
    HelloStamp {
        digest: Digest(digest),
        sent_unix_ms: NOW_MS - 40,
        received_unix_ms: NOW_MS,
        certificate: Digest([0xC0; 32]),
    }
}

fn envelope(session: SessionId, body: RemoteBody, k: &SessionKey) -> Vec<u8> {
    wire::encode_remote_to_site(
        &RemoteToSite::Authenticated(Authenticated { session, body }),
        Some(&k.hmac()),
    )
    .unwrap()
}

fn command(session: SessionId, seq: u64) -> RemoteBody {
    RemoteBody::Command(TeleopCommand {
        session,
        seq,
        sent_at: RemoteTime(seq as i64),
        deadman: true,
        twist: [0.0; 6],
        guidewire: 0.0,
        catheter: 0.0,
        mode: crate::protocol::remote_to_site::ModeRequest::Position,
        shown_frame: None,
    })
}

#[test]
fn only_operator_and_observer_certificates_open_a_session() {
    let mut g = Gate::new();
    assert_eq!(
        admit(&mut g, SessionId(1), CertRole::Operator, &key(1)),
        Ok(Role::Operator)
    );
    assert_eq!(
        admit(&mut g, SessionId(2), CertRole::Observer, &key(2)),
        Ok(Role::Observer)
    );
    for (id, role) in [
        (3, CertRole::Staff),
        (4, CertRole::Site),
        (5, CertRole::Router),
    ] {
        assert_eq!(
            admit(&mut g, SessionId(id), role, &key(3)),
            Err(Refusal::RoleMayNotOpen(role)),
            "{role:?} is refused, not mapped to observer"
        );
    }
    assert_eq!(
        admit(&mut g, SessionId(1), CertRole::Operator, &key(9)),
        Err(Refusal::DuplicateSession),
        "a session id in use is not re-keyed"
    );
    assert_eq!(g.len(), 2);
    assert_eq!(g.counts().admissions_refused, 4);
    assert_eq!(g.role(SessionId(2)), Some(CertRole::Observer));
}

#[test]
fn the_table_is_bounded() {
    let mut g = Gate::new();
    for i in 0..Gate::MAX_SESSIONS as u64 {
        assert!(admit(&mut g, SessionId(i), CertRole::Observer, &key(1)).is_ok());
    }
    assert_eq!(
        admit(&mut g, SessionId(10_000), CertRole::Operator, &key(1)),
        Err(Refusal::TableFull)
    );
    assert!(g.close(SessionId(0)));
    // Room again, for a new Hello (the refused one is not taken twice).
    assert_eq!(
        admit(&mut g, SessionId(10_000), CertRole::Operator, &key(1)),
        Err(Refusal::ReplayedHello)
    );
    assert!(admit(&mut g, SessionId(10_000), CertRole::Operator, &key(2)).is_ok());
}

#[test]
fn one_certificate_holds_at_most_half_the_table_and_others_still_open() {
    let mut g = Gate::new();
    let hello = |n: u64, cert: u8| {
        let mut digest = [cert; 32];
        digest[..8].copy_from_slice(&n.to_le_bytes());
        HelloStamp {
            certificate: Digest([cert; 32]),
            ..stamp(digest)
        }
    };
    let open = |g: &mut Gate, n: u64, cert: u8| {
        let k = key(n as u8);
        g.admit(
            Time::from_millis(n),
            SessionId(n),
            CertRole::Observer,
            (&k, &down(&k)),
            &hello(n, cert),
        )
    };
    // One key opens sessions as fast as it can: 32 open, then every further one is refused.
    for n in 0..32 {
        assert_eq!(open(&mut g, n, 0xF1), Ok(Role::Observer), "session {n}");
    }
    for n in 32..200 {
        assert_eq!(
            open(&mut g, n, 0xF1),
            Err(Refusal::CertificateSessions),
            "session {n}"
        );
    }
    assert_eq!(g.len(), 32);
    // The other half of the table stays for everybody else, and then it is full.
    for n in 200..232 {
        assert_eq!(
            open(&mut g, n, (n % 7) as u8),
            Ok(Role::Observer),
            "session {n}"
        );
    }
    // Full: a certificate with none open still gets in, taking the flooding key's newest
    // session (its fair share), and the flooder cannot take it back.
    assert_eq!(open(&mut g, 232, 0x07), Ok(Role::Observer));
    assert_eq!(g.len(), Gate::MAX_SESSIONS);
    assert_eq!(
        g.role(SessionId(31)),
        None,
        "the flooder's newest session made room"
    );
    assert_eq!(g.counts().evicted, 1);
    assert_eq!(open(&mut g, 233, 0xF1), Err(Refusal::TableFull));
    // When one of the key's sessions closes, it may open one more, and only one.
    assert!(g.close(SessionId(0)));
    assert_eq!(open(&mut g, 234, 0xF1), Ok(Role::Observer));
    assert_eq!(open(&mut g, 235, 0xF1), Err(Refusal::TableFull));
}

/// Issue #13/#18: two keys whose sessions keep sending used to hold the whole table (32 each,
/// heard from, so never closed as silent) against every other console. By fair share, each
/// new certificate takes a place from the key with the most, the flooders cannot take them
/// back, and the authority holder's session is never the one taken.
#[test]
fn two_flooding_keys_cannot_hold_the_table_against_a_third_and_the_holder_keeps_its_place() {
    let mut g = Gate::new();
    let open = |g: &mut Gate, n: u64, cert: u8, protect: &[SessionId]| {
        let k = key(n as u8);
        let mut digest = [cert; 32];
        digest[..8].copy_from_slice(&n.to_le_bytes());
        let hello = HelloStamp {
            certificate: Digest([cert; 32]),
            ..stamp(digest)
        };
        g.admit_protecting(
            Time::from_millis(n),
            SessionId(n),
            CertRole::Operator,
            (&k, &down(&k)),
            &hello,
            protect,
        )
    };
    // Key A's first session holds authority; A and B fill the table, 32 each.
    let holder = SessionId(0);
    for n in 0..64 {
        let cert = if n < 32 { 0xA1 } else { 0xB1 };
        assert_eq!(
            open(&mut g, n, cert, &[holder]),
            Ok((Role::Operator, None)),
            "session {n}"
        );
    }
    // Both keep asking: refused, the table is theirs already.
    for n in 64..200 {
        let cert = if n % 2 == 0 { 0xA1 } else { 0xB1 };
        assert_eq!(
            open(&mut g, n, cert, &[holder]),
            Err(Refusal::CertificateSessions),
            "session {n}"
        );
    }
    // Sixteen other consoles, each its own certificate, all get in; each takes the newest
    // session of whichever flooder has the most at the time.
    for (i, n) in (1000..1016u64).enumerate() {
        let got = open(&mut g, n, 0x10 + i as u8, &[holder]);
        let (role, evicted) = got.unwrap_or_else(|e| panic!("console {i}: {e:?}"));
        assert_eq!(role, Role::Operator);
        let evicted = evicted.expect("room was made");
        assert_ne!(evicted, holder);
        assert!(evicted.0 < 64, "a flooder's session, not {evicted:?}");
    }
    assert_eq!(g.len(), Gate::MAX_SESSIONS);
    assert_eq!(g.counts().evicted, 16);
    let of = |g: &Gate, c: u8| {
        g.sessions
            .values()
            .filter(|e| e.certificate == Digest([c; 32]))
            .count()
    };
    assert_eq!((of(&g, 0xA1), of(&g, 0xB1)), (24, 24));
    assert!(g.role(holder).is_some(), "the holder keeps its place");
    // A flooder asking again cannot take a place back from a console with fewer.
    for n in 2000..2100 {
        let cert = if n % 2 == 0 { 0xA1 } else { 0xB1 };
        assert_eq!(
            open(&mut g, n, cert, &[holder]),
            Err(Refusal::TableFull),
            "{n}"
        );
    }
    // The holder's own key with two sessions in a table of one-session keys: a newcomer takes
    // the key's other session, never the holder's; the next newcomer finds nothing to take.
    let mut g = Gate::new();
    let holder = SessionId(1);
    assert!(open(&mut g, 1, 0xC1, &[]).is_ok());
    assert!(open(&mut g, 2, 0xC1, &[holder]).is_ok());
    for n in 3..65u64 {
        let k = key(n as u8);
        let mut cert = [0x77; 32];
        cert[..8].copy_from_slice(&n.to_le_bytes());
        let mut digest = [0x78; 32];
        digest[..8].copy_from_slice(&n.to_le_bytes());
        let hello = HelloStamp {
            certificate: Digest(cert),
            ..stamp(digest)
        };
        let got = g.admit(
            Time::from_millis(n),
            SessionId(n),
            CertRole::Observer,
            (&k, &down(&k)),
            &hello,
        );
        assert!(got.is_ok(), "{n}: {got:?}");
    }
    assert_eq!(g.len(), Gate::MAX_SESSIONS);
    assert_eq!(
        open(&mut g, 100, 0xD1, &[holder]),
        Ok((Role::Operator, Some(SessionId(2))))
    );
    assert_eq!(open(&mut g, 101, 0xD2, &[holder]), Err(Refusal::TableFull));
    assert!(g.role(holder).is_some());
}

#[test]
fn a_session_never_heard_from_is_closed_and_its_place_freed_one_heard_stays() {
    let mut g = Gate::new();
    // A burst of one key's Hellos fills its half of the table at 1 ms; nothing follows them.
    for n in 0..32u64 {
        let k = key(n as u8);
        let mut digest = [0xF1; 32];
        digest[..8].copy_from_slice(&n.to_le_bytes());
        let hello = HelloStamp {
            certificate: Digest([0xF1; 32]),
            ..stamp(digest)
        };
        let got = g.admit(
            Time::from_millis(1),
            SessionId(n),
            CertRole::Observer,
            (&k, &down(&k)),
            &hello,
        );
        assert_eq!(got, Ok(Role::Observer));
    }
    // A real console, heard from at once and then once more at 9 s.
    let (real, k) = (SessionId(1000), key(0xEE));
    admit(&mut g, real, CertRole::Operator, &k).unwrap();
    let beat = |at: u64| (Time::from_millis(at), envelope(real, command(real, at), &k));
    for at in [5, 9_000] {
        let (t, bytes) = beat(at);
        assert!(g.open(t, &bytes).is_ok());
    }
    assert_eq!(g.close_never_heard(Time::from_millis(10_000)), vec![]);
    assert_eq!(g.len(), 33);
    let closed = g.close_never_heard(Time::from_millis(10_001));
    assert_eq!(closed, (0..32).map(SessionId).collect::<Vec<_>>());
    assert_eq!(g.len(), 1);
    assert_eq!(g.role(real), Some(CertRole::Operator));
    assert_eq!(g.counts().never_heard_closed, 32);
    // Silent since 9 s, but heard once: not this rule's.
    assert_eq!(g.close_never_heard(Time::from_millis(60_000)), vec![]);
    // Silent for `SILENT_CLOSE` since it was last heard, at 9 s: closed whatever its presence.
    assert_eq!(g.close_long_silent(Time::from_millis(18_999)), vec![]);
    assert_eq!(g.close_long_silent(Time::from_millis(19_000)), vec![real]);
    assert_eq!((g.len(), g.counts().silent_closed), (0, 1));
}

#[test]
fn envelopes_are_delivered_only_with_a_known_session_and_a_valid_tag() {
    let mut g = Gate::new();
    let (s, k) = (SessionId(7), key(7));
    admit(&mut g, s, CertRole::Operator, &k).unwrap();
    let good = envelope(s, command(s, 1), &k);
    assert!(matches!(g.open(Time::from_millis(0), &good), Ok(a) if a.session == s));

    // Another session's key (a forgery by a party that knows only its own key).
    let forged = envelope(s, command(s, 2), &key(8));
    assert_eq!(g.open(Time::from_millis(0), &forged), Err(Refusal::BadTag));
    // One flipped bit anywhere in the signed part.
    for i in 4..good.len() - wire::TAG_LEN {
        let mut altered = good.clone();
        altered[i] ^= 0x01;
        let r = g.open(Time::from_millis(0), &altered);
        assert!(
            matches!(
                r,
                Err(Refusal::BadTag | Refusal::UnknownSession | Refusal::Malformed)
            ),
            "byte {i}: {r:?}"
        );
    }
    // An unknown session, garbage, an empty message.
    let stranger = envelope(SessionId(99), command(SessionId(99), 1), &key(99));
    assert_eq!(
        g.open(Time::from_millis(0), &stranger),
        Err(Refusal::UnknownSession)
    );
    assert_eq!(
        g.open(Time::from_millis(0), b"not an envelope"),
        Err(Refusal::Malformed)
    );
    assert_eq!(g.open(Time::from_millis(0), &[]), Err(Refusal::Malformed));
    let c = g.counts();
    assert!(
        c.bad_tags >= 1 && c.unknown_sessions >= 1 && c.malformed >= 2,
        "{c:?}"
    );
}

#[test]
fn goodbye_closes_the_session() {
    let mut g = Gate::new();
    let (a, b) = (SessionId(1), SessionId(2));
    admit(&mut g, a, CertRole::Operator, &key(1)).unwrap();
    admit(&mut g, b, CertRole::Observer, &key(2)).unwrap();
    g.open(
        Time::from_millis(0),
        &envelope(a, RemoteBody::Goodbye, &key(1)),
    )
    .unwrap();
    assert_eq!(g.role(a), None);
    assert_eq!(g.role(b), Some(CertRole::Observer));
    assert_eq!(
        g.open(Time::from_millis(0), &envelope(a, command(a, 5), &key(1))),
        Err(Refusal::UnknownSession),
        "nothing after goodbye"
    );
}

#[test]
fn keys_and_bytes_round_trip_through_the_journal_form_and_never_print() {
    let k = SessionKey(std::array::from_fn(|i| i as u8));
    let json = serde_json::to_string(&k).unwrap();
    assert_eq!(serde_json::from_str::<SessionKey>(&json).unwrap(), k);
    assert_eq!(format!("{k:?}"), "SessionKey(..)");
    let b = Bytes(vec![0, 1, 0xab, 0xff]);
    let json = serde_json::to_string(&b).unwrap();
    assert_eq!(json, "\"0001abff\"");
    assert_eq!(serde_json::from_str::<Bytes>(&json).unwrap(), b);
    assert!(serde_json::from_str::<Bytes>("\"abc\"").is_err());
    assert!(serde_json::from_str::<Bytes>("\"zz\"").is_err());
    assert!(serde_json::from_str::<SessionKey>("\"00\"").is_err());
}

#[test]
fn a_replayed_hello_opens_nothing_and_cannot_fill_the_table() {
    let mut g = Gate::new();
    let hello = stamp([0x42; 32]);
    let at = Time::from_millis(5);
    assert_eq!(
        g.admit(
            at,
            SessionId(1),
            CertRole::Operator,
            (&key(1), &down(&key(1))),
            &hello
        ),
        Ok(Role::Operator)
    );
    // The same Hello, replayed 10 000 times: each gets a fresh session id and key at the site
    // (the handshake answers it anew), and each is refused before the table is looked at.
    for i in 0..10_000u64 {
        assert_eq!(
            g.admit(
                at,
                SessionId(100 + i),
                CertRole::Operator,
                (&key(2), &down(&key(2))),
                &hello
            ),
            Err(Refusal::ReplayedHello)
        );
    }
    assert_eq!(g.len(), 1);
    assert_eq!(g.counts().replayed_hellos, 10_000);
    // A stale Hello is refused too, and a fresh one still opens.
    let mut stale = stamp([0x43; 32]);
    stale.sent_unix_ms = NOW_MS - 45_000;
    assert_eq!(
        g.admit(
            at,
            SessionId(2),
            CertRole::Operator,
            (&key(3), &down(&key(3))),
            &stale
        ),
        Err(Refusal::StaleHello)
    );
    assert_eq!(
        g.admit(
            at,
            SessionId(3),
            CertRole::Observer,
            (&key(4), &down(&key(4))),
            &stamp([0x44; 32])
        ),
        Ok(Role::Observer)
    );
}

#[test]
fn a_revoked_certificate_opens_nothing_and_others_still_do() {
    let bob = Digest([0xB0; 32]);
    let mut g = Gate::with_revoked([bob]);
    let mut hello = stamp([1; 32]);
    hello.certificate = bob;
    assert_eq!(
        g.admit(
            Time::from_millis(1),
            SessionId(1),
            CertRole::Operator,
            (&key(1), &down(&key(1))),
            &hello
        ),
        Err(Refusal::Revoked)
    );
    // Alice, same role, another certificate.
    let mut hello = stamp([2; 32]);
    hello.certificate = Digest([0xA1; 32]);
    assert_eq!(
        g.admit(
            Time::from_millis(1),
            SessionId(2),
            CertRole::Operator,
            (&key(2), &down(&key(2))),
            &hello
        ),
        Ok(Role::Operator)
    );
    assert_eq!(g.len(), 1);
    assert_eq!(
        Digest::from_hex(&"b0".repeat(32)),
        Some(bob),
        "the fingerprint as `certs verify` prints it"
    );
    assert_eq!(Digest::from_hex(&"B0".repeat(32)), Some(bob));
    assert_eq!(Digest::from_hex("b0b0"), None);
    assert_eq!(Digest::from_hex(&"zz".repeat(32)), None);
}

#[test]
fn only_the_sites_credentialed_operators_open_and_observers_are_not_listed() {
    let (alice, bob, carol) = (Digest([0xA1; 32]), Digest([0xB0; 32]), Digest([0xC0; 32]));
    let mut g = Gate::with_policy(CertPolicy {
        revoked: [carol].into(),
        operators: Some([alice, carol].into()),
    });
    let mut admit_as = |id: u8, role: CertRole, cert: Digest| {
        let mut hello = stamp([id; 32]);
        hello.certificate = cert;
        g.admit(
            Time::from_millis(1),
            SessionId(id.into()),
            role,
            (&key(id), &down(&key(id))),
            &hello,
        )
    };
    // Bob's certificate is of the same CA, but another hospital credentialed him.
    assert_eq!(
        admit_as(1, CertRole::Operator, bob),
        Err(Refusal::NotCredentialed)
    );
    assert_eq!(admit_as(2, CertRole::Operator, alice), Ok(Role::Operator));
    // Revocation wins over the list.
    assert_eq!(
        admit_as(3, CertRole::Operator, carol),
        Err(Refusal::Revoked)
    );
    // The list is of operators: an observer's certificate is not looked up in it.
    assert_eq!(admit_as(4, CertRole::Observer, bob), Ok(Role::Observer));
    assert_eq!(g.len(), 2);
    assert_eq!(g.counts().admissions_refused, 2);
    assert_eq!(Refusal::NotCredentialed.name(), "not_credentialed");
    // An empty list: nobody drives here (a watch-only site); no list: any operator of the CA.
    let empty = CertPolicy {
        revoked: Default::default(),
        operators: Some(Default::default()),
    };
    assert_eq!(
        empty.check(CertRole::Operator, &alice),
        Err(Refusal::NotCredentialed)
    );
    assert_eq!(
        CertPolicy::default().check(CertRole::Operator, &bob),
        Ok(())
    );
}

#[test]
fn the_site_seals_for_open_sessions_only_each_under_its_own_key() {
    let mut g = Gate::new();
    let (a, b) = (SessionId(1), SessionId(2));
    admit(&mut g, a, CertRole::Operator, &key(1)).unwrap();
    admit(&mut g, b, CertRole::Observer, &key(2)).unwrap();
    let state = SiteToRemote::Probe(wire::ProbeMsg {
        session: a,
        id: 3,
        t1_ns: 4,
    });
    let sealed = g.seal_for_all(&state, &mut sealer());
    let (down_a, down_b) = (down(&key(1)).hmac(), down(&key(2)).hmac());
    assert_eq!(
        wire::unseal(&sealed, a, &down_a, &run(), SITE),
        Ok(state.clone())
    );
    assert_eq!(
        wire::unseal(&sealed, b, &down_b, &run(), SITE),
        Ok(state.clone())
    );
    // Sealed with the site → remote key, not the remote → site one.
    assert_eq!(
        wire::unseal(&sealed, a, &key(1).hmac(), &run(), SITE),
        Err(WireError::BadTag)
    );
    // A probe goes to its session alone; a closed session gets nothing.
    let probe = g.seal_for(a, &state, &mut sealer()).unwrap();
    assert_eq!(
        wire::unseal(&probe, b, &down_b, &run(), SITE),
        Err(WireError::NotForSession)
    );
    g.close(b);
    assert_eq!(g.seal_for(b, &state, &mut sealer()), None);
    assert_eq!(
        wire::unseal(
            &g.seal_for_all(&state, &mut sealer()),
            b,
            &down_b,
            &run(),
            SITE
        ),
        Err(WireError::NotForSession)
    );
}

#[test]
fn proctor_messages_travel_on_their_own_key_within_limits_and_never_reach_the_supervisor() {
    use crate::proctor::{ProctorMsg, ProctorRefusal, BURST};
    use crate::record::journal::{apply, Input, Output};
    let mut g = Gate::new();
    let (op, obs) = (SessionId(0xA1), SessionId(0xB2));
    admit(&mut g, op, CertRole::Operator, &key(1)).unwrap();
    admit(&mut g, obs, CertRole::Observer, &key(2)).unwrap();
    let chat = |text: &str| {
        RemoteBody::Proctor(ProctorMsg::Chat {
            text: text.to_string(),
        })
    };
    let t = Time::from_millis(10);
    // Relayed with the author's role from its certificate, numbered.
    let r = g.open_proctor(t, &envelope(obs, chat("look at M1"), &key(2)));
    let r = r.unwrap().unwrap();
    assert_eq!((r.seq, r.role), (1, CertRole::Observer));
    assert_eq!(r.author, crate::panel::short(obs));
    // A command on the proctor key, a proctor message with another's key, a forged tag.
    assert_eq!(
        g.open_proctor(t, &envelope(op, command(op, 1), &key(1))),
        Err(ProctorRefusal::WrongKey)
    );
    assert_eq!(
        g.open_proctor(t, &envelope(obs, chat("x"), &key(1))),
        Err(ProctorRefusal::Gate(Refusal::BadTag))
    );
    // Only the operator clears everyone's drawings.
    let clear_all = RemoteBody::Proctor(ProctorMsg::Clear { everyone: true });
    assert!(matches!(
        g.open_proctor(t, &envelope(obs, clear_all.clone(), &key(2))),
        Err(ProctorRefusal::NotAllowed(..))
    ));
    assert!(g.open_proctor(t, &envelope(op, clear_all, &key(1))).is_ok());
    // A flood from one observer is cut at its burst; the operator's still pass.
    let relayed = (0..200)
        .filter(|_| {
            g.open_proctor(t, &envelope(obs, chat("spam"), &key(2)))
                .is_ok()
        })
        .count();
    // An observer's beat is heard, never relayed nor counted as proctoring; on the command
    // key it is refused like any proctor message.
    assert_eq!(
        g.open_proctor(t, &envelope(obs, RemoteBody::Beat { seq: 1 }, &key(2))),
        Ok(None)
    );
    assert_eq!(relayed, BURST as usize - 1);
    assert!(g
        .open_proctor(t, &envelope(op, chat("ok"), &key(1)))
        .is_ok());
    // On the command key a proctor message is refused before the supervisor (which would
    // count it as a command of some kind otherwise).
    let arm = crate::kinematics::ArmModel::default();
    let settings =
        crate::supervisor::Settings::new(&Default::default(), &arm, Default::default()).unwrap();
    let q0 =
        crate::kinematics::JointVector::from_fn(|i, _| [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0][i]);
    let mut sup = crate::supervisor::Supervisor::new(settings, arm, q0, (0.1, 0.05));
    let out = apply(
        &mut g,
        &mut sup,
        &mut crate::panel::Alarms::new(),
        &Input::Envelope {
            at: t,
            bytes: Bytes(envelope(op, chat("on the command key"), &key(1))),
        },
    );
    assert_eq!(out, Output::Envelope(Err(Refusal::WrongKey)));
    assert_eq!(sup.accepted(), 0);
    let counts = g.counts();
    assert_eq!(counts.proctor_relayed, 1 + 1 + (BURST as u64 - 1) + 1);
    assert!(counts.proctor_refused >= 4, "{counts:?}");
}

#[test]
fn the_roster_says_who_is_connected_how_well_they_are_heard_and_who_asks_for_control() {
    use crate::supervisor::Authority;
    let mut g = Gate::new();
    let (op, other, obs) = (
        SessionId(0xA1 << 32),
        SessionId(0xA2 << 32),
        SessionId(0xB3 << 32),
    );
    admit(&mut g, op, CertRole::Operator, &key(1)).unwrap();
    admit(&mut g, other, CertRole::Operator, &key(3)).unwrap();
    admit(&mut g, obs, CertRole::Observer, &key(2)).unwrap();
    // One second: the holder at 200 Hz, the other operator console losing a tenth of its
    // commands, the observer beating at its 5 Hz; then the observer falls silent.
    for i in 0..200u64 {
        let at = Time::from_millis(i * 5);
        g.open(at, &envelope(op, command(op, i + 1), &key(1)))
            .unwrap();
        if i % 10 != 3 {
            g.open(at, &envelope(other, command(other, i + 1), &key(3)))
                .unwrap();
        }
        if i % 40 == 0 {
            let beat = RemoteBody::Beat { seq: i / 40 + 1 };
            assert_eq!(g.open_proctor(at, &envelope(obs, beat, &key(2))), Ok(None));
        }
    }
    // A forged beat for the observer counts for nothing.
    let forged = envelope(obs, RemoteBody::Beat { seq: 99 }, &key(1));
    assert!(g.open_proctor(Time::from_millis(999), &forged).is_err());
    let rtt = Some(std::time::Duration::from_millis(42));
    let roster = g.roster(
        Time::from_millis(1000),
        Authority::Remote(op),
        Some(other),
        rtt,
    );
    let by = |s: SessionId| {
        roster
            .iter()
            .find(|p| p.session == crate::panel::short(s))
            .unwrap()
    };
    assert_eq!(roster.len(), 3);
    let (h, o, w) = (by(op), by(other), by(obs));
    assert!(h.holds_authority && !h.requests_authority);
    assert_eq!(h.rtt_ms, Some(42.0));
    use crate::gate::heard::Health;
    assert_eq!((h.health.word, h.health.per_s), (Health::Good, 200));
    assert!(!o.holds_authority && o.requests_authority && o.rtt_ms.is_none());
    assert_eq!(o.health.word, Health::Lossy);
    assert!(
        (o.health.loss_pct.unwrap() - 10.0).abs() < 0.6,
        "{:?}",
        o.health
    );
    assert_eq!(w.role, CertRole::Observer);
    assert_eq!(w.health.per_s, 5);
    // The observer's last beat was at 800 ms: 200 ms is one beat, not late for an observer,
    // though it is for the operator consoles, judged at the command TTL.
    assert_eq!(w.health.word, Health::Good);
    assert_eq!(w.health.heard_ms_ago, Some(200));
    let mut at = |ms| {
        let roster = g.roster(Time::from_millis(ms), Authority::Remote(op), None, rtt);
        let word = |s| {
            roster
                .iter()
                .find(|p| p.session == crate::panel::short(s))
                .unwrap()
                .health
                .word
        };
        (word(op), word(obs))
    };
    assert_eq!(at(1150), (Health::Late, Health::Good));
    // Two beats missed: late; five: silent.
    assert_eq!(at(1200), (Health::Late, Health::Late));
    assert_eq!(at(1799), (Health::Silent, Health::Late));
    assert_eq!(at(1800), (Health::Silent, Health::Silent));
}

#[test]
fn the_participants_list_goes_out_on_its_cadence_and_at_once_on_a_handover() {
    use crate::supervisor::Authority;
    let (a, b) = (SessionId(1), SessionId(2));
    let mut c = RosterCadence::new(125);
    let mut due = |tick, auth, pending, n| c.due(tick, auth, pending, n);
    // The first tick sends (nothing was sent yet), then only the cadence.
    assert!(due(1, Authority::Remote(a), None, 2));
    assert!(!(2..125).any(|t| due(t, Authority::Remote(a), None, 2)));
    assert!(due(125, Authority::Remote(a), None, 2));
    // A request, the release, the new holder, a console that joins: each at once, once.
    assert!(due(130, Authority::Remote(a), Some(b), 2));
    assert!(!due(131, Authority::Remote(a), Some(b), 2));
    assert!(due(140, Authority::Remote(b), None, 2));
    assert!(!due(141, Authority::Remote(b), None, 2));
    assert!(due(150, Authority::Remote(b), None, 3));
    assert!(due(151, Authority::Staff, None, 3));
    assert!(!(152..250).any(|t| due(t, Authority::Staff, None, 3)));
    assert!(due(250, Authority::Staff, None, 3));
}

#[test]
fn a_refused_certificate_asking_again_and_again_does_not_hold_off_the_next_operator() {
    let (revoked, stranger, alice) = (Digest([0xDE; 32]), Digest([0x5A; 32]), Digest([0xA1; 32]));
    let mut g = Gate::with_policy(CertPolicy {
        revoked: [revoked].into(),
        operators: Some([alice].into()),
    });
    let hello = |n: u32, cert: Digest| {
        let mut digest = [0u8; 32];
        digest[..4].copy_from_slice(&n.to_le_bytes());
        digest[4] = cert.0[0];
        HelloStamp {
            certificate: cert,
            ..stamp(digest)
        }
    };
    // Twice what the freshness memory holds, each a new Hello, within one freshness window,
    // from a revoked operator, an operator another hospital credentialed, and a staff card.
    let asks = 2 * freshness::Freshness::MAX_REMEMBERED as u32;
    for n in 0..asks {
        let at = Time::from_millis(u64::from(n));
        let (role, cert, refusal) = match n % 3 {
            0 => (CertRole::Operator, revoked, Refusal::Revoked),
            1 => (CertRole::Operator, stranger, Refusal::NotCredentialed),
            _ => (
                CertRole::Staff,
                alice,
                Refusal::RoleMayNotOpen(CertRole::Staff),
            ),
        };
        let k = key((n % 200) as u8);
        let got = g.admit(
            at,
            SessionId(n.into()),
            role,
            (&k, &down(&k)),
            &hello(n, cert),
        );
        assert_eq!(got, Err(refusal), "ask {n}");
    }
    assert_eq!(g.counts().admissions_refused, u64::from(asks));
    // Alice's console opens at once: nothing the refused ones sent was remembered.
    let k = key(0xAA);
    assert_eq!(
        g.admit(
            Time::from_millis(u64::from(asks)),
            SessionId(1 << 40),
            CertRole::Operator,
            (&k, &down(&k)),
            &hello(asks, alice),
        ),
        Ok(Role::Operator)
    );
    // What she sent is remembered: her Hello again is a replay.
    let k = key(0xAB);
    assert_eq!(
        g.admit(
            Time::from_millis(u64::from(asks) + 1),
            SessionId((1 << 40) + 1),
            CertRole::Operator,
            (&k, &down(&k)),
            &hello(asks, alice),
        ),
        Err(Refusal::ReplayedHello)
    );
}
