use std::time::Duration;

use super::*;
use crate::gate::CertRole;

fn at(ms: u64) -> Time {
    Time::from_nanos(ms * 1_000_000)
}

fn req(json: &str) -> Result<PanelCommand, PanelRefusal> {
    PanelRequest::parse(json.as_bytes())?.command()
}

#[test]
fn the_estop_is_one_tap_and_reset_and_grant_need_a_confirmation() {
    assert_eq!(
        req(r#"{"action":"e_stop"}"#),
        Ok(PanelCommand::Staff(StaffAction::EStop))
    );
    assert_eq!(
        req(r#"{"action":"hold","tapped_unix_ms":1.5}"#),
        Ok(PanelCommand::Staff(StaffAction::Hold))
    );
    for a in ["reset_e_stop", "grant"] {
        assert!(matches!(
            req(&format!(r#"{{"action":"{a}"}}"#)),
            Err(PanelRefusal::NotConfirmed(_))
        ));
        assert!(matches!(
            req(&format!(r#"{{"action":"{a}","confirmed":false}}"#)),
            Err(PanelRefusal::NotConfirmed(_))
        ));
    }
    assert_eq!(
        req(r#"{"action":"reset_e_stop","confirmed":true}"#),
        Ok(PanelCommand::Staff(StaffAction::ResetEStop))
    );
    assert_eq!(
        req(r#"{"action":"grant","confirmed":true}"#),
        Ok(PanelCommand::Staff(StaffAction::GrantRemote))
    );
    assert_eq!(
        req(r#"{"action":"x_ray_pause"}"#),
        Ok(PanelCommand::XRay(false))
    );
    assert_eq!(
        req(r#"{"action":"acknowledge","alarm":"stale_view"}"#),
        Ok(PanelCommand::Acknowledge(AlarmKind::StaleView))
    );
    assert_eq!(
        req(r#"{"action":"acknowledge"}"#),
        Err(PanelRefusal::NoAlarm)
    );
}

#[test]
fn only_a_staff_certificate_opens_the_panel() {
    assert_eq!(may_open(Ok(CertRole::Staff)), Ok(()));
    for r in [CertRole::Operator, CertRole::Observer, CertRole::Site] {
        let why = may_open(Ok(r)).unwrap_err();
        assert!(why.contains(r.common_name()), "{why}");
    }
    assert!(may_open(Err("no role".into())).is_err());
}

#[test]
fn bad_requests_are_refused_with_a_reason() {
    for bad in [
        "",
        "{}",
        "not json",
        r#"{"action":"local"}"#,
        r#"{"action":"e_stop","then":"reset"}"#,
        r#"{"action":"acknowledge","alarm":"everything"}"#,
        r#"{"action":["e_stop"]}"#,
    ] {
        assert!(
            matches!(req(bad), Err(PanelRefusal::Malformed(_))),
            "{bad:?} accepted"
        );
    }
    let long = format!(
        r#"{{"action":"e_stop","tapped_unix_ms":1{}}}"#,
        "0".repeat(MAX_PANEL_REQUEST)
    );
    let e = req(&long).unwrap_err().to_string();
    assert!(e.contains("at most 512"), "{e}");
}

fn remote_stale() -> Conditions {
    Conditions {
        authority: Some(Authority::Remote(SessionId(7))),
        reasons: Reason::STALE_VIEW,
        ..Default::default()
    }
}

#[test]
fn an_alarm_waits_out_its_hold_off_and_stays_until_acknowledged_and_gone() {
    let mut alarms = Alarms::new();
    let quiet = Conditions::default();
    assert!(alarms.update(at(0), &quiet).is_empty());
    // A stale view for less than the hold-off raises nothing.
    assert!(alarms.update(at(10), &remote_stale()).is_empty());
    assert!(alarms.update(at(900), &remote_stale()).is_empty());
    assert!(alarms.update(at(950), &quiet).is_empty());
    assert!(alarms.update(at(1500), &remote_stale()).is_empty());
    // Held for a second: raised once.
    assert_eq!(
        alarms.update(at(2500), &remote_stale()),
        vec![AlarmChange::Raised(AlarmKind::StaleView)]
    );
    assert!(alarms.update(at(2600), &remote_stale()).is_empty());
    assert_eq!(alarms.unacknowledged(), 1);
    // The condition goes; unacknowledged, the alarm stays (staff must see it happened).
    assert!(alarms.update(at(3000), &quiet).is_empty());
    assert_eq!(alarms.shown().len(), 1);
    assert!(!alarms.shown()[0].active);
    // Acknowledged while gone: cleared at once. A second acknowledgement finds nothing.
    assert_eq!(
        alarms.acknowledge(AlarmKind::StaleView),
        Some(vec![
            AlarmChange::Acknowledged(AlarmKind::StaleView),
            AlarmChange::Cleared(AlarmKind::StaleView)
        ])
    );
    assert!(alarms.shown().is_empty());
    assert_eq!(alarms.acknowledge(AlarmKind::StaleView), None);
}

#[test]
fn an_acknowledged_alarm_stays_while_its_condition_holds_and_comes_back_as_new() {
    let mut alarms = Alarms::new();
    let stopped = Conditions {
        recording_stopped: Some("disk full".into()),
        ..Default::default()
    };
    // No hold-off for a stopped recording.
    assert_eq!(
        alarms.update(at(0), &stopped),
        vec![AlarmChange::Raised(AlarmKind::RecordingStopped)]
    );
    assert_eq!(alarms.shown()[0].detail, "disk full");
    assert_eq!(
        alarms.acknowledge(AlarmKind::RecordingStopped),
        Some(vec![AlarmChange::Acknowledged(AlarmKind::RecordingStopped)])
    );
    assert!(alarms.update(at(100), &stopped).is_empty());
    assert_eq!(alarms.shown().len(), 1);
    assert_eq!(alarms.unacknowledged(), 0);
    assert_eq!(
        alarms.update(at(200), &Conditions::default()),
        vec![AlarmChange::Cleared(AlarmKind::RecordingStopped)]
    );
    assert_eq!(
        alarms.update(at(300), &stopped),
        vec![AlarmChange::Raised(AlarmKind::RecordingStopped)]
    );
    assert_eq!(alarms.unacknowledged(), 1);
}

#[test]
fn alarms_follow_their_conditions_only() {
    let mut alarms = Alarms::new();
    // Staff hold authority: no clock sync and a stale view are not alarms (no remote drives).
    let staff = Conditions {
        authority: Some(Authority::Staff),
        reasons: Reason::STALE_VIEW | Reason::NO_CLOCK_SYNC,
        certificate_left: Some(Duration::from_secs(30 * 86_400)),
        ..Default::default()
    };
    for t in 0..5 {
        assert!(alarms.update(at(t * 1000), &staff).is_empty());
    }
    let expiring = Conditions {
        certificate_left: Some(Duration::from_secs(3 * 86_400)),
        authority: Some(Authority::Remote(SessionId(1))),
        reasons: Reason::NO_CLOCK_SYNC,
        ..Default::default()
    };
    assert_eq!(
        alarms.update(at(6000), &expiring),
        vec![AlarmChange::Raised(AlarmKind::CertificateExpiring)]
    );
    assert_eq!(alarms.shown()[0].detail, "3.0 days left");
    assert_eq!(
        alarms.update(at(7000), &expiring),
        vec![AlarmChange::Raised(AlarmKind::NoClockSync)]
    );
}

#[test]
fn the_log_keeps_its_last_lines_and_the_state_is_in_words() {
    let mut log = EventLog::new();
    for i in 0..(EVENT_LOG_LINES as u64 + 5) {
        log.push(at(i), format!("line {i}"));
    }
    assert_eq!(log.lines().count(), EVENT_LOG_LINES);
    assert_eq!(log.lines().next().unwrap().text, "line 5");
    assert_eq!(log.pushed(), EVENT_LOG_LINES as u64 + 5);
    let holder = SessionId(0xaaaa_bbbb_0000_0001);
    let participant = |session: &str, role, holds| Participant {
        session: session.into(),
        role,
        holds_authority: holds,
        requests_authority: false,
        health: crate::gate::heard::Heard::default().health(at(1000)),
        rtt_ms: None,
    };
    let participants = [
        participant("aaaabbbb", CertRole::Operator, true),
        participant("ccccdddd", CertRole::Observer, false),
    ];
    let alarms = Alarms::new();
    let s = PanelState::build(PanelInputs {
        at: at(1000),
        state: State::Hold,
        reasons: Reason::COMMAND_EXPIRED | Reason::AWAITING_REARM,
        authority: Authority::Remote(holder),
        participants: &participants,
        xray_on: true,
        estop_input: false,
        alarms: &alarms,
        log: &log,
        log_lines: 3,
    });
    assert_eq!(s.state, "Hold");
    assert_eq!(s.reasons.len(), 2);
    assert!(
        s.reasons.iter().all(|r| !r.contains('_')),
        "{:?}",
        s.reasons
    );
    assert_eq!(s.authority, "remote operator (session aaaabbbb)");
    assert_eq!(s.participants, participants);
    assert_eq!(s.log.len(), 3);
    assert_eq!(s.log[2].text, format!("line {}", EVENT_LOG_LINES + 4));
    // Every reason and state has words of its own.
    for bit in 0..32 {
        for w in reason_words(Reason::from_bits_truncate(1 << bit)) {
            assert_ne!(w, "another reason (see the recording)", "bit {bit}");
        }
    }
}
