use super::*;
use crate::protocol::remote_to_site::TeleopCommand;
use crate::time::RemoteTime;

fn key(b: u8) -> SessionKey {
    SessionKey([b; 32])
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
        g.admit(SessionId(1), CertRole::Operator, &key(1)),
        Ok(Role::Operator)
    );
    assert_eq!(
        g.admit(SessionId(2), CertRole::Observer, &key(2)),
        Ok(Role::Observer)
    );
    for (id, role) in [(3, CertRole::Staff), (4, CertRole::Site)] {
        assert_eq!(
            g.admit(SessionId(id), role, &key(3)),
            Err(Refusal::RoleMayNotOpen(role)),
            "{role:?} is refused, not mapped to observer"
        );
    }
    assert_eq!(
        g.admit(SessionId(1), CertRole::Operator, &key(9)),
        Err(Refusal::DuplicateSession),
        "a session id in use is not re-keyed"
    );
    assert_eq!(g.len(), 2);
    assert_eq!(g.counts().admissions_refused, 3);
    assert_eq!(g.role(SessionId(2)), Some(CertRole::Observer));
}

#[test]
fn the_table_is_bounded() {
    let mut g = Gate::new();
    for i in 0..Gate::MAX_SESSIONS as u64 {
        assert!(g.admit(SessionId(i), CertRole::Observer, &key(1)).is_ok());
    }
    assert_eq!(
        g.admit(SessionId(10_000), CertRole::Operator, &key(1)),
        Err(Refusal::TableFull)
    );
    assert!(g.close(SessionId(0)));
    assert!(g
        .admit(SessionId(10_000), CertRole::Operator, &key(1))
        .is_ok());
}

#[test]
fn envelopes_are_delivered_only_with_a_known_session_and_a_valid_tag() {
    let mut g = Gate::new();
    let (s, k) = (SessionId(7), key(7));
    g.admit(s, CertRole::Operator, &k).unwrap();
    let good = envelope(s, command(s, 1), &k);
    assert!(matches!(g.open(&good), Ok(a) if a.session == s));

    // Another session's key (a forgery by a party that knows only its own key).
    let forged = envelope(s, command(s, 2), &key(8));
    assert_eq!(g.open(&forged), Err(Refusal::BadTag));
    // One flipped bit anywhere in the signed part.
    for i in 4..good.len() - wire::TAG_LEN {
        let mut altered = good.clone();
        altered[i] ^= 0x01;
        let r = g.open(&altered);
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
    assert_eq!(g.open(&stranger), Err(Refusal::UnknownSession));
    assert_eq!(g.open(b"not an envelope"), Err(Refusal::Malformed));
    assert_eq!(g.open(&[]), Err(Refusal::Malformed));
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
    g.admit(a, CertRole::Operator, &key(1)).unwrap();
    g.admit(b, CertRole::Observer, &key(2)).unwrap();
    g.open(&envelope(a, RemoteBody::Goodbye, &key(1))).unwrap();
    assert_eq!(g.role(a), None);
    assert_eq!(g.role(b), Some(CertRole::Observer));
    assert_eq!(
        g.open(&envelope(a, command(a, 5), &key(1))),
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
