//! Scenario tests of the supervisor in simulated time: every transition and policy, with the
//! numbers they must meet.

mod common;

use common::*;
use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::latency::ProbeReply;
use gateway_core::protocol::remote_to_site::{ModeRequest, TeleopCommand};
use gateway_core::protocol::SessionId;
use gateway_core::sim::LinkProfile;
use gateway_core::supervisor::config::PlannedPoseConfig;
use gateway_core::supervisor::{
    ActionError, ArmMode, Authority, Decision, LocalCommand, Measured, Reason, Rejection, Role,
    Settings, StaffAction, State, Supervisor, SupervisorConfig,
};
use gateway_core::time::{RemoteTime, Time};
use nalgebra::Vector3;
use std::time::Duration;

fn link(one_way_ms: u64) -> LinkProfile {
    LinkProfile {
        delay: ms(one_way_ms),
        ..Default::default()
    }
}

fn magnet_position(q: &JointVector) -> Vector3<f64> {
    ArmModel::default().forward(q).magnet.translation.vector
}

#[test]
fn teleop_moves_the_magnet_at_the_commanded_speed_and_direction() {
    let mut w = World::new(SupervisorConfig::default(), link(10), link(10), 1);
    w.input = Box::new(press_after(ms(300), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
    let mut states = Vec::new();
    w.run_for(ms(1500), |_, out| states.push(out.status.state));
    assert_eq!(w.sup.state(), State::Teleop);
    assert!(states.contains(&State::Ready));
    let start = magnet_position(&home());
    let q1 = w.sup.tick(w.now, &Measured::default()).setpoint.q;
    let moved = magnet_position(&q1) - start;
    // 0.5 × 20 mm/s for ~1.2 s (minus ramp-up) along +x only.
    assert!(moved.x > 0.010 && moved.x < 0.0125, "{moved}");
    assert!(moved.y.abs() < 1e-4 && moved.z.abs() < 1e-4, "{moved}");
}

#[test]
fn deadman_release_stops_within_limits_and_holds() {
    let mut w = World::new(SupervisorConfig::default(), link(10), link(10), 2);
    let release_at = Time::from_millis(1200);
    w.input = Box::new(move |t| Input {
        deadman: t >= Time::from_millis(300) && t < release_at,
        twist: [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ..Default::default()
    });
    let mut prev = JointVector::zeros();
    let mut stop_started = None;
    let mut held_at = None;
    let accel = w.sup.settings().joint_acceleration[0];
    let dt = w.period().as_secs_f64();
    w.run_for(ms(2500), |w, out| {
        let v = out.setpoint.qdot;
        for i in 0..7 {
            assert!((v[i] - prev[i]).abs() <= accel * dt + 1e-12);
        }
        prev = v;
        match out.status.state {
            State::Stopping if stop_started.is_none() => stop_started = Some(w.now),
            State::Hold if held_at.is_none() => held_at = Some(w.now),
            _ => {}
        }
    });
    let stop = stop_started.expect("a stop");
    // The release travels 10 ms plus up to one command period.
    assert!(
        stop.saturating_since(release_at) <= ms(10) + ms(5) + w.period(),
        "{stop:?}"
    );
    assert!(held_at.is_some());
    // The deadman stays released, which is the first half of a re-arm: Hold → Ready.
    assert_eq!(w.sup.state(), State::Ready);
    assert_eq!(prev, JointVector::zeros());
}

#[test]
fn after_a_blackout_motion_needs_a_rearm() {
    let mut up = link(10);
    up.blackouts = vec![(Time::from_millis(1000), Time::from_millis(1300))];
    let mut w = World::new(SupervisorConfig::default(), up, link(10), 3);
    // Deadman held throughout the blackout and after it.
    w.input = Box::new(press_after(ms(300), [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]));
    let mut saw_hold = false;
    let mut moved_after_hold = false;
    w.run_for(ms(2500), |_, out| {
        if out.status.state == State::Hold {
            saw_hold = true;
        }
        if saw_hold && out.setpoint.qdot.norm() > 0.0 {
            moved_after_hold = true;
        }
    });
    assert!(saw_hold);
    assert!(
        !moved_after_hold,
        "moved again by itself when packets flowed"
    );
    assert_eq!(w.sup.state(), State::Hold);
    let status = w.sup.tick(w.now, &Measured::default()).status;
    assert!(status.reasons.contains(Reason::AWAITING_REARM));
    // Release and press again: motion resumes.
    let t_release = w.now;
    w.input = Box::new(hold_from(
        t_release + ms(100),
        [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],
    ));
    let mut teleop = false;
    w.run_for(ms(500), |_, out| {
        teleop |= out.status.state == State::Teleop && out.setpoint.qdot.norm() > 0.0
    });
    assert!(teleop);
}

/// A supervisor with a synchronized clock (offset −5 s: remote = site + 5 s) and an operator
/// session holding authority, armed.
fn synced(config: SupervisorConfig) -> (Supervisor, SessionId) {
    let arm = ArmModel::default();
    let settings = Settings::new(&config, &arm, Default::default()).unwrap();
    let mut sup = Supervisor::new(settings, arm, home(), (0.1, 0.05));
    let s = SessionId(42);
    sup.register_session(Time::ZERO, s, Role::Operator);
    sup.request_authority(Time::ZERO, s).unwrap();
    sup.on_staff(Time::ZERO, StaffAction::Arm).unwrap();
    for k in 0..5u64 {
        let t1 = Time::from_millis(10 + 50 * k);
        let p = sup.poll_probe(t1).unwrap();
        let t2 = RemoteTime(p.t1.as_nanos() as i64 + 5_000_000_000 + 10_000_000);
        let reply = ProbeReply {
            id: p.id,
            t2,
            t3: RemoteTime(t2.0 + 1_000_000),
        };
        sup.on_probe_reply(t1 + ms(21), s, &reply).unwrap();
    }
    (sup, s)
}

fn command(s: SessionId, seq: u64, sent_site: Time) -> TeleopCommand {
    TeleopCommand::idle(
        s,
        seq,
        RemoteTime(sent_site.as_nanos() as i64 + 5_000_000_000),
        false,
    )
}

#[test]
fn commands_are_refused_and_counted_by_reason() {
    let (mut sup, s) = synced(no_view_config());
    let t = Time::from_millis(1000);
    assert!(matches!(
        sup.on_command(t, &command(s, 1, t - ms(10))),
        Decision::Accepted { .. }
    ));
    let cases: Vec<(TeleopCommand, Rejection)> = vec![
        (
            command(SessionId(7), 2, t - ms(10)),
            Rejection::WrongSession,
        ),
        (command(s, 1, t - ms(10)), Rejection::Duplicate),
        (command(s, 0, t - ms(10)), Rejection::OutOfOrder),
        (command(s, 3, t - ms(300)), Rejection::TooOld),
        (command(s, 4, t + ms(200)), Rejection::FromFuture),
        (
            TeleopCommand {
                twist: [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
                ..command(s, 5, t)
            },
            Rejection::InvalidValue,
        ),
        (
            TeleopCommand {
                guidewire: 1.5,
                ..command(s, 6, t)
            },
            Rejection::InvalidValue,
        ),
        (
            TeleopCommand {
                twist: [0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0],
                ..command(s, 7, t)
            },
            Rejection::InvalidValue,
        ),
        (
            TeleopCommand {
                mode: ModeRequest::GoToPose(3),
                ..command(s, 8, t)
            },
            Rejection::InvalidValue,
        ),
    ];
    for (c, expected) in &cases {
        assert_eq!(sup.on_command(t, c), Decision::Rejected(*expected), "{c:?}");
    }
    // A command refused for age did not consume its sequence number; one refused for authority
    // does (so it cannot be replayed after a grant).
    assert!(matches!(
        sup.on_command(t, &command(s, 3, t - ms(5))),
        Decision::Accepted { .. }
    ));
    sup.on_staff(t, StaffAction::RevokeRemote).unwrap();
    assert_eq!(
        sup.on_command(t, &command(s, 10, t)),
        Decision::Rejected(Rejection::NoAuthority)
    );
    sup.on_staff(t, StaffAction::GrantRemote).unwrap();
    assert_eq!(
        sup.on_command(t, &command(s, 10, t)),
        Decision::Rejected(Rejection::Duplicate)
    );
    let r = sup.rejected();
    assert_eq!(r.get(Rejection::WrongSession), 1);
    assert_eq!(r.get(Rejection::Duplicate), 2);
    assert_eq!(r.get(Rejection::OutOfOrder), 1);
    assert_eq!(r.get(Rejection::TooOld), 1);
    assert_eq!(r.get(Rejection::FromFuture), 1);
    assert_eq!(r.get(Rejection::InvalidValue), 4);
    assert_eq!(r.get(Rejection::NoAuthority), 1);
    assert_eq!(sup.accepted(), 2);
}

#[test]
fn without_clock_sync_nothing_is_accepted() {
    let arm = ArmModel::default();
    let settings = Settings::new(&no_view_config(), &arm, Default::default()).unwrap();
    let mut sup = Supervisor::new(settings, arm, home(), (0.1, 0.05));
    let s = SessionId(1);
    sup.register_session(Time::ZERO, s, Role::Operator);
    sup.request_authority(Time::ZERO, s).unwrap();
    let c = TeleopCommand::idle(s, 1, RemoteTime(0), true);
    assert_eq!(
        sup.on_command(Time::from_millis(5), &c),
        Decision::Rejected(Rejection::NoClockSync)
    );
}

#[test]
fn observers_never_command_and_staff_grant_policy_waits() {
    let (mut sup, _) = synced(no_view_config());
    let observer = SessionId(99);
    sup.register_session(Time::ZERO, observer, Role::Observer);
    assert_eq!(
        sup.request_authority(Time::ZERO, observer),
        Err(ActionError::Observer)
    );
    let t = Time::from_millis(1000);
    assert_eq!(
        sup.on_command(t, &command(observer, 1, t)),
        Decision::Rejected(Rejection::NoAuthority)
    );

    let mut sup = staff_grant_supervisor();
    let op = SessionId(5);
    sup.register_session(Time::ZERO, op, Role::Operator);
    assert_eq!(
        sup.request_authority(Time::ZERO, op),
        Err(ActionError::Pending)
    );
    assert_eq!(sup.authority(), Authority::Staff);
    sup.on_staff(Time::ZERO, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(op));
    // A second operator cannot take it.
    let other = SessionId(6);
    sup.register_session(Time::ZERO, other, Role::Operator);
    assert_eq!(
        sup.request_authority(Time::ZERO, other),
        Err(ActionError::HeldByOther)
    );
}

#[test]
fn latency_scales_speed_then_holds_with_hysteresis() {
    let mut w = World::new(SupervisorConfig::default(), link(30), link(30), 4);
    w.input = Box::new(press_after(ms(300), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    let mut last = None;
    w.run_for(ms(1500), |_, out| last = Some(out.status.clone()));
    let s = last.take().unwrap();
    assert_eq!(s.state, State::Teleop);
    assert_eq!(s.latency_scale, 1.0, "RTT 60 ms: full speed");

    // 90 ms each way: RTT ≈ 180 ms → 1 − 0.75 × 80/150 = 0.6.
    w.up.profile_mut().delay = ms(90);
    w.down.profile_mut().delay = ms(90);
    w.run_for(ms(1500), |_, out| last = Some(out.status.clone()));
    let s = last.take().unwrap();
    assert_eq!(s.state, State::Teleop);
    let rtt = s.rtt.unwrap().as_secs_f64();
    let expected = 1.0 - 0.75 * (rtt - 0.1) / 0.15;
    assert!(
        (s.latency_scale - expected).abs() < 1e-9 && (s.latency_scale - 0.6).abs() < 0.01,
        "{}",
        s.latency_scale
    );
    assert!(s.reasons.contains(Reason::LATENCY_SCALED));

    // 150 ms each way: RTT 300 ms → the floor, 0.25.
    w.up.profile_mut().delay = ms(150);
    w.down.profile_mut().delay = ms(150);
    w.run_for(ms(1500), |_, out| last = Some(out.status.clone()));
    let s = last.take().unwrap();
    assert_eq!(s.state, State::Teleop);
    assert_eq!(s.latency_scale, 0.25);

    // 210 ms each way: RTT 420 ms → hold.
    w.up.profile_mut().delay = ms(210);
    w.down.profile_mut().delay = ms(210);
    w.run_for(ms(1500), |_, out| last = Some(out.status.clone()));
    let s = last.take().unwrap();
    assert_eq!(s.state, State::Hold);
    assert!(s.reasons.contains(Reason::LATENCY_HOLD));

    // Back to RTT ≈ 370 ms: inside the hysteresis band, the hold stays even after a re-arm.
    w.up.profile_mut().delay = ms(185);
    w.down.profile_mut().delay = ms(185);
    let t0 = w.now;
    w.input = Box::new(hold_from(t0 + ms(1200), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(2500), |_, out| last = Some(out.status.clone()));
    assert_eq!(last.take().unwrap().state, State::Hold);

    // Below the 350 ms resume threshold a re-arm works.
    w.up.profile_mut().delay = ms(150);
    w.down.profile_mut().delay = ms(150);
    let t0 = w.now;
    w.input = Box::new(hold_from(t0 + ms(1500), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(2500), |_, out| last = Some(out.status.clone()));
    assert_eq!(last.take().unwrap().state, State::Teleop);
}

#[test]
fn a_stale_view_scales_motion_to_zero_and_a_fresh_one_restores_it() {
    let mut w = World::new(SupervisorConfig::default(), link(10), link(10), 5);
    w.input = Box::new(press_after(ms(300), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    let mut last = None;
    w.run_for(ms(1000), |_, out| last = Some(out.clone()));
    let out = last.take().unwrap();
    assert_eq!(out.status.view_scale, 1.0);
    assert!(out.status.view_age.unwrap() < ms(100));
    // The fluoroscopy stops reaching the console (e.g. the frame link is cut).
    w.frames_on = false;
    w.run_for(ms(600), |_, out| last = Some(out.clone()));
    let out = last.take().unwrap();
    assert_eq!(out.status.state, State::Teleop);
    assert_eq!(out.status.view_scale, 0.0);
    assert!(out.status.reasons.contains(Reason::STALE_VIEW));
    assert_eq!(
        out.setpoint.qdot,
        JointVector::zeros(),
        "no motion on a stale image"
    );
    w.frames_on = true;
    w.run_for(ms(600), |_, out| last = Some(out.clone()));
    let out = last.take().unwrap();
    assert_eq!(out.status.view_scale, 1.0);
    assert!(out.setpoint.qdot.norm() > 0.0);
}

#[test]
fn an_estop_is_latched_and_only_a_local_reset_clears_it() {
    let mut w = World::new(no_view_config(), link(10), link(10), 6);
    w.input = Box::new(press_after(ms(300), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(800), |_, _| {});
    assert_eq!(w.sup.state(), State::Teleop);
    w.sup.on_estop_input(w.now, true);
    // The remote keeps commanding, releases, presses, asks for authority: nothing clears it.
    let t0 = w.now;
    w.input = Box::new(move |t| Input {
        deadman: ((t.as_nanos() - t0.as_nanos()) / 50_000_000).is_multiple_of(2),
        twist: [1.0; 6],
        ..Default::default()
    });
    let mut moved = false;
    w.run_for(ms(1000), |w, out| {
        let _ = w.sup.request_authority(w.now, w.session);
        moved |= out.setpoint.qdot.norm() > 0.0 || out.setpoint.arm_mode != ArmMode::Brake;
    });
    assert!(!moved);
    assert_eq!(w.sup.state(), State::EStop);
    assert_eq!(
        w.sup.on_staff(w.now, StaffAction::ResetEStop),
        Err(ActionError::EStopInputActive)
    );
    w.sup.on_estop_input(w.now, false);
    assert_eq!(
        w.sup.state(),
        State::EStop,
        "releasing the button does not clear the latch"
    );
    w.sup.on_staff(w.now, StaffAction::ResetEStop).unwrap();
    assert_eq!(w.sup.state(), State::Disarmed);
    w.run_for(ms(300), |_, out| {
        assert_eq!(out.setpoint.qdot, JointVector::zeros())
    });
    w.sup.on_staff(w.now, StaffAction::Arm).unwrap();
    assert_eq!(w.sup.state(), State::Ready);
}

#[test]
fn staff_take_local_control_and_hand_back() {
    let mut w = World::new(no_view_config(), link(10), link(10), 7);
    w.input = Box::new(press_after(ms(300), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(800), |_, _| {});
    w.sup.on_staff(w.now, StaffAction::TakeLocal).unwrap();
    assert_eq!(w.sup.state(), State::LocalControl);
    assert_eq!(w.sup.authority(), Authority::Staff);
    let before = w.decisions.len();
    // Staff jog along −y with their enabling control.
    let jog = LocalCommand {
        enable: true,
        twist: [0.0, -1.0, 0.0, 0.0, 0.0, 0.0],
        ..Default::default()
    };
    let q_start = w.sup.tick(w.now, &Measured::default()).setpoint.q;
    for _ in 0..200 {
        w.sup.on_staff(w.now, StaffAction::Local(jog)).unwrap();
        w.run_for(ms(5), |_, _| {});
    }
    let q_end = w.sup.tick(w.now, &Measured::default()).setpoint.q;
    let d = magnet_position(&q_end) - magnet_position(&q_start);
    assert!(d.y < -0.01, "local jog moved the magnet: {d}");
    let remote_refused = w.decisions[before..]
        .iter()
        .all(|r| r.decision == Decision::Rejected(Rejection::NoAuthority));
    assert!(
        remote_refused,
        "remote commands are refused while staff are in control"
    );
    // Hand back: a stop, then the remote must re-arm.
    w.sup.on_staff(w.now, StaffAction::GrantRemote).unwrap();
    w.run_for(ms(300), |_, _| {});
    assert_eq!(w.sup.state(), State::Hold);
    let t0 = w.now;
    w.input = Box::new(hold_from(t0 + ms(100), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(400), |_, _| {});
    assert_eq!(w.sup.state(), State::Teleop);
    // Revoking stops and holds.
    w.sup.on_staff(w.now, StaffAction::RevokeRemote).unwrap();
    w.run_for(ms(400), |_, _| {});
    assert_eq!(w.sup.state(), State::Hold);
}

#[test]
fn a_remote_clock_step_fails_safe_then_recovers_after_rearm() {
    for step_ns in [5_000_000_000i64, -5_000_000_000] {
        let mut w = World::new(no_view_config(), link(10), link(10), 8);
        w.clock_step = Some((Time::from_millis(1500), step_ns));
        w.input = Box::new(press_after(ms(300), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
        let mut states = Vec::new();
        w.run_for(ms(3000), |_, out| states.push(out.status.state));
        assert!(states.contains(&State::Hold), "step {step_ns}: no stop");
        let expected = if step_ns > 0 {
            Rejection::FromFuture
        } else {
            Rejection::TooOld
        };
        assert!(
            w.sup.rejected().get(expected) > 0,
            "step {step_ns}: {:?}",
            w.sup.rejected()
        );
        assert!(w.sup.clock().steps_detected >= 1);
        assert_eq!(w.sup.state(), State::Hold, "no resume without re-arm");
        let t0 = w.now;
        w.input = Box::new(hold_from(t0 + ms(100), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
        w.run_for(ms(400), |_, _| {});
        assert_eq!(
            w.sup.state(),
            State::Teleop,
            "step {step_ns}: recovers after re-arm"
        );
    }
}

#[test]
fn the_magnet_stops_short_of_the_head_and_may_back_away() {
    let mut config = no_view_config();
    config.motion.max_linear_mm_s = 50.0;
    let mut w = World::new(config, link(10), link(10), 9);
    w.input = Box::new(press_after(ms(300), [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]));
    let mut min_clearance = f64::MAX;
    let mut last = None;
    w.run_for(ms(4000), |_, out| {
        min_clearance = min_clearance.min(out.status.clearance_m);
        last = Some(out.clone());
    });
    let out = last.take().unwrap();
    assert!(min_clearance >= 0.020, "clearance {min_clearance}");
    assert!(
        min_clearance < 0.0251,
        "it came to the stop distance: {min_clearance}"
    );
    assert!(out.status.reasons.contains(Reason::KEEP_OUT));
    assert_eq!(out.status.state, State::Teleop);
    let t0 = w.now;
    w.input = Box::new(hold_from(t0, [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(500), |_, out| last = Some(out.clone()));
    assert!(
        last.unwrap().status.clearance_m > min_clearance + 0.005,
        "backing away is allowed"
    );
}

#[test]
fn the_field_at_the_target_never_exceeds_80_mt() {
    let mut config = no_view_config();
    config.keep_out.head = None;
    config.keep_out.c_arms.clear();
    config.field.target_m = [0.61, 0.0, 0.30];
    config.motion.max_linear_mm_s = 50.0;
    let mut w = World::new(config, link(10), link(10), 10);
    w.input = Box::new(press_after(ms(300), [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]));
    let mut max_field = 0.0_f64;
    let mut last = None;
    w.run_for(ms(6000), |_, out| {
        max_field = max_field.max(out.status.target_field_t);
        last = Some(out.clone());
    });
    assert!(max_field <= 0.080, "{max_field}");
    assert!(max_field > 0.0794, "approached the bound: {max_field}");
    assert!(last.unwrap().status.reasons.contains(Reason::FIELD_LIMIT));
}

#[test]
fn joint_margins_block_motion_deeper_and_allow_it_back_out() {
    // A1 near its +170° limit (margin at 165°); rotate the magnet about the base axis.
    let mut q0 = home();
    q0[0] = 160f64.to_radians();
    let mut config = no_view_config();
    config.keep_out.c_arms.clear();
    config.keep_out.head = None;
    config.motion.max_linear_mm_s = 100.0;
    let mut w = World::with_start(config, link(10), link(10), 11, q0);
    let p = magnet_position(&q0);
    let tangent = Vector3::z().cross(&p).normalize(); // +A1 direction
    let u = [tangent.x, tangent.y, 0.0, 0.0, 0.0, 0.0];
    w.input = Box::new(press_after(ms(300), u));
    let mut max_q1 = 0.0_f64;
    let mut last = None;
    w.run_for(ms(3000), |_, out| {
        max_q1 = max_q1.max(out.setpoint.q[0]);
        last = Some(out.clone());
    });
    assert!(
        max_q1 <= 165f64.to_radians() + 1e-12,
        "{}",
        max_q1.to_degrees()
    );
    assert!(max_q1 > 164f64.to_radians(), "{}", max_q1.to_degrees());
    assert!(last
        .as_ref()
        .unwrap()
        .status
        .reasons
        .contains(Reason::JOINT_BOUND));
    let t0 = w.now;
    w.input = Box::new(hold_from(t0, [-u[0], -u[1], 0.0, 0.0, 0.0, 0.0]));
    w.run_for(ms(500), |_, out| last = Some(out.clone()));
    assert!(last.unwrap().setpoint.q[0] < max_q1 - 0.01);
}

#[test]
fn high_drive_current_stops_the_guidewire_and_blocks_advance() {
    let mut w = World::new(no_view_config(), link(10), link(10), 12);
    w.input = Box::new(move |t| Input {
        deadman: t >= Time::from_millis(300),
        guidewire: 1.0,
        ..Default::default()
    });
    w.currents = Box::new(|t| {
        if t >= Time::from_millis(1000) {
            (1.5, 0.1)
        } else {
            (0.2, 0.1)
        }
    });
    let mut stopped_at = None;
    let mut last = None;
    w.run_for(ms(2000), |w, out| {
        if w.now >= Time::from_millis(1000)
            && stopped_at.is_none()
            && out.setpoint.guidewire_velocity == 0.0
        {
            stopped_at = Some(w.now);
        }
        last = Some(out.clone());
    });
    let stopped = stopped_at.unwrap();
    assert!(stopped.saturating_since(Time::from_millis(1000)) <= w.period());
    let out = last.unwrap();
    assert_eq!(out.setpoint.guidewire_velocity, 0.0);
    assert!(out.status.reasons.contains(Reason::DRIVE_FORCE));
    // Retraction is allowed.
    let t0 = w.now;
    w.input = Box::new(move |t| Input {
        deadman: t >= t0,
        guidewire: -1.0,
        ..Default::default()
    });
    w.currents = Box::new(|_| (0.2, 0.1));
    let mut v = 0.0;
    w.run_for(ms(300), |_, out| v = out.setpoint.guidewire_velocity);
    assert!(v < 0.0);
}

#[test]
fn null_space_mode_moves_the_arm_but_not_the_magnet() {
    let mut w = World::new(no_view_config(), link(10), link(10), 13);
    let mut input = press_after(ms(300), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    w.input = Box::new(move |t| Input {
        mode: ModeRequest::NullSpace,
        ..input(t)
    });
    w.run_for(ms(2000), |_, _| {});
    let q = w.sup.tick(w.now, &Measured::default()).setpoint.q;
    let fk0 = ArmModel::default().forward(&home());
    let fk1 = ArmModel::default().forward(&q);
    assert!(
        (q - home()).norm() > 0.1,
        "the arm reconfigured: {}",
        (q - home()).norm()
    );
    let dp = (fk1.magnet.translation.vector - fk0.magnet.translation.vector).norm();
    let dr =
        gateway_core::kinematics::rotation_error(&fk0.magnet.rotation, &fk1.magnet.rotation).norm();
    assert!(dp < 2e-4 && dr < 2e-3, "magnet moved {dp} m, {dr} rad");
}

#[test]
fn go_to_a_planned_pose_within_its_speed_limit() {
    let fk = ArmModel::default().forward(&home());
    let p = fk.magnet.translation.vector + Vector3::new(0.02, 0.01, 0.0);
    let axis = fk.magnet.rotation * Vector3::z();
    let mut config = no_view_config();
    config.planned_poses.push(PlannedPoseConfig {
        name: "ICA terminus".into(),
        position_m: [p.x, p.y, p.z],
        moment_axis: [axis.x, axis.y, axis.z],
    });
    let mut w = World::new(config, link(10), link(10), 14);
    let mut input = press_after(ms(300), [0.0; 6]);
    w.input = Box::new(move |t| Input {
        mode: ModeRequest::GoToPose(0),
        ..input(t)
    });
    let mut prev = magnet_position(&home());
    let mut max_speed = 0.0_f64;
    let mut last = None;
    let dt = w.period().as_secs_f64();
    w.run_for(ms(6000), |_, out| {
        let m = magnet_position(&out.setpoint.q);
        max_speed = max_speed.max((m - prev).norm() / dt);
        prev = m;
        last = Some(out.clone());
    });
    assert!((prev - p).norm() < 0.6e-3, "reached: {}", (prev - p).norm());
    assert!(max_speed <= 0.010 + 1e-6, "{max_speed}");
    assert!(last.unwrap().status.reasons.contains(Reason::GOAL_REACHED));
}

#[test]
fn killing_the_remote_brings_hold_within_ttl_plus_a_tick() {
    let mut worst = Duration::ZERO;
    for trial in 0..40u64 {
        let mut w = World::new(no_view_config(), link(10), link(10), 100 + trial);
        w.input = Box::new(press_after(ms(300), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]));
        // Kill at a different phase of the 5 ms command period each trial.
        w.run_until(
            Time::from_millis(1000) + Duration::from_micros(trial * 137),
            |_, _| {},
        );
        assert_eq!(w.sup.state(), State::Teleop);
        w.remote_alive = false;
        let last_arrival = w.decisions.last().unwrap().at.max(w.now - ms(100));
        let mut stop_at = None;
        w.run_for(ms(500), |w, out| {
            if stop_at.is_none() && out.status.state != State::Teleop {
                stop_at = Some(w.now);
            }
        });
        let last_arrival = w
            .decisions
            .iter()
            .map(|d| d.at)
            .max()
            .unwrap()
            .max(last_arrival);
        let stop = stop_at.unwrap().saturating_since(last_arrival);
        worst = worst.max(stop);
        assert!(stop <= ms(100) + w.period(), "trial {trial}: {stop:?}");
        assert_eq!(w.sup.state(), State::Hold);
    }
    println!("remote killed: worst stop after last command = {worst:?} (TTL 100 ms + 2 ms tick)");
}

#[test]
fn a_tracking_error_or_driver_fault_is_a_fault_cleared_only_when_gone() {
    let (mut sup, _) = synced(no_view_config());
    let t = Time::from_millis(1000);
    let mut off = home();
    off[3] += 10f64.to_radians();
    let out = sup.tick(
        t,
        &Measured {
            q: Some(off),
            ..Default::default()
        },
    );
    assert_eq!(out.status.state, State::Fault);
    assert_eq!(out.setpoint.arm_mode, ArmMode::Brake);
    assert_eq!(
        sup.on_staff(t, StaffAction::ClearFault),
        Err(ActionError::FaultPresent)
    );
    sup.tick(
        t + ms(2),
        &Measured {
            q: Some(home()),
            ..Default::default()
        },
    );
    sup.on_staff(t + ms(2), StaffAction::ClearFault).unwrap();
    assert_eq!(sup.state(), State::Disarmed);
    sup.tick(
        t + ms(4),
        &Measured {
            driver_fault: true,
            ..Default::default()
        },
    );
    assert_eq!(sup.state(), State::Fault);
    let nan = Measured {
        guidewire_current_a: f64::NAN,
        ..Default::default()
    };
    sup.tick(t + ms(6), &nan);
    assert_eq!(
        sup.on_staff(t + ms(6), StaffAction::ClearFault),
        Err(ActionError::FaultPresent)
    );
}

/// The reply a remote whose clock reads `site + skew_ns` sends 10 ms after the probe left,
/// holding it 1 ms.
fn reply_to(p: gateway_core::latency::Probe, skew_ns: i64) -> ProbeReply {
    let t2 = RemoteTime(p.t1.as_nanos() as i64 + skew_ns + 10_000_000);
    ProbeReply {
        id: p.id,
        t2,
        t3: RemoteTime(t2.0 + 1_000_000),
    }
}

#[test]
fn a_second_operator_console_changes_neither_the_probes_nor_the_clock() {
    // Issue #13, defect 1: console B (an operator certificate, never granted) starts while A
    // drives. Its request is refused and changes nothing; its replies to A's probes, with a
    // clock 5 s off and a shorter round trip, are refused as from the wrong peer.
    let (mut sup, a) = synced(no_view_config());
    let b = SessionId(43);
    let t = Time::from_millis(1000);
    let offset = sup.clock().offset();
    sup.register_session(t, b, Role::Operator);
    assert_eq!(sup.request_authority(t, b), Err(ActionError::HeldByOther));
    assert_eq!(sup.probe_peer(), Some(a));
    let mut accepted = 0;
    for k in 0..100u64 {
        let now = t + ms(10 * k);
        if let Some(p) = sup.poll_probe(now) {
            for _ in 0..3 {
                assert_eq!(
                    sup.on_probe_reply(now + ms(1), b, &reply_to(p, 0)),
                    Err(gateway_core::latency::ReplyError::WrongPeer)
                );
            }
            sup.on_probe_reply(now + ms(21), a, &reply_to(p, 5_000_000_000))
                .unwrap();
        }
        let _ = sup.request_authority(now, b);
        assert_eq!(
            sup.on_command(now, &command(b, k + 1, now)),
            Decision::Rejected(Rejection::NoAuthority)
        );
        if matches!(
            sup.on_command(now + ms(1), &command(a, k + 1, now - ms(5))),
            Decision::Accepted { .. }
        ) {
            accepted += 1;
        }
    }
    assert_eq!(
        accepted, 100,
        "every one of A's commands is judged by A's clock"
    );
    assert_eq!(sup.clock().offset(), offset);
    assert_eq!(sup.clock().replies_wrong_peer, 60);
    assert_eq!(sup.authority(), Authority::Remote(a));
    assert_eq!(sup.probe_peer(), Some(a));
}

#[test]
fn a_revoke_sticks_for_10_s_of_re_requests_until_the_staff_grant_again() {
    // Issue #13, defect 2: under the `auto` policy the remote re-requested and got authority
    // straight back 3 ms after a revoke.
    let (mut sup, a) = synced(no_view_config());
    let t = Time::from_millis(1000);
    sup.on_staff(t, StaffAction::RevokeRemote).unwrap();
    assert_eq!(
        sup.probe_peer(),
        None,
        "nobody is probed while the staff hold it"
    );
    for k in 0..1000u64 {
        let now = t + ms(10 * k);
        assert_eq!(sup.request_authority(now, a), Err(ActionError::Pending));
        assert_eq!(sup.authority(), Authority::Staff);
        assert_eq!(sup.poll_probe(now), None);
    }
    // The grant gives it back, and the clock measures the holder from nothing.
    let now = t + Duration::from_secs(10);
    sup.on_staff(now, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(a));
    assert_eq!(sup.clock().offset(), None);
    assert_eq!(
        sup.on_command(now, &command(a, 1, now)),
        Decision::Rejected(Rejection::NoClockSync)
    );
    let p = sup.poll_probe(now).expect("a probe is due at once");
    sup.on_probe_reply(now + ms(21), a, &reply_to(p, 5_000_000_000))
        .unwrap();
    assert!(matches!(
        sup.on_command(now + ms(22), &command(a, 2, now + ms(20))),
        Decision::Accepted { .. }
    ));
    // Taking local control reserves it the same way.
    sup.on_staff(now, StaffAction::TakeLocal).unwrap();
    sup.on_staff(now, StaffAction::Hold).unwrap();
    assert_eq!(sup.request_authority(now, a), Err(ActionError::Pending));
    assert_eq!(sup.authority(), Authority::Staff);
}

#[test]
fn a_new_authority_holder_is_measured_by_its_own_clock() {
    let (mut sup, a) = synced(no_view_config());
    let b = SessionId(43);
    let t = Time::from_millis(1000);
    sup.register_session(t, b, Role::Operator);
    sup.on_staff(t, StaffAction::RevokeRemote).unwrap();
    assert_eq!(sup.request_authority(t, b), Err(ActionError::Pending));
    sup.on_staff(t, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(b));
    assert_eq!(sup.probe_peer(), Some(b));
    // B's clock is 2 s behind the site, not A's 5 s ahead: measured afresh, A's replies
    // refused.
    let p = sup.poll_probe(t).unwrap();
    assert_eq!(
        sup.on_probe_reply(t + ms(21), a, &reply_to(p, 5_000_000_000)),
        Err(gateway_core::latency::ReplyError::WrongPeer)
    );
    sup.on_probe_reply(t + ms(21), b, &reply_to(p, -2_000_000_000))
        .unwrap();
    assert_eq!(sup.clock().offset().unwrap().0, 2_000_000_000);
}

/// One command from `s` (deadman as given, sent 5 ms before it arrives), then one tick, with the
/// due probe answered by the holder (its clock 5 s ahead, as in [`synced`]).
fn drive(sup: &mut Supervisor, s: SessionId, seq: u64, now: Time, deadman: bool) -> Decision {
    let mut c = command(s, seq, now - ms(5));
    c.deadman = deadman;
    let decision = sup.on_command(now, &c);
    sup.tick(now, &Measured::default());
    if let (Some(p), Some(peer)) = (sup.poll_probe(now), sup.probe_peer()) {
        let _ = sup.on_probe_reply(now + ms(1), peer, &reply_to(p, 5_000_000_000));
    }
    decision
}

#[test]
fn a_handover_is_asked_for_released_by_the_holder_and_re_armed_by_the_next() {
    // Issue #15: a proctor holding an operator certificate asks for control; the operator
    // releases; the site's policy hands it over; the motion stops and the new holder re-arms.
    let (mut sup, a) = synced(no_view_config());
    let (b, c, observer) = (SessionId(43), SessionId(44), SessionId(99));
    let t = Time::from_millis(1000);
    sup.register_session(t, b, Role::Operator);
    sup.register_session(t, c, Role::Operator);
    sup.register_session(t, observer, Role::Observer);
    let mut now = t;
    for seq in 1..=150 {
        now = t + ms(2 * seq);
        drive(&mut sup, a, seq, now, seq > 10);
    }
    assert_eq!(sup.state(), State::Teleop);
    while sup.poll_event().is_some() {}
    // B asks: shown to everyone, nothing else changes.
    assert_eq!(sup.request_handover(now, b), Err(ActionError::Pending));
    assert_eq!(sup.pending_request(), Some(b));
    let events: Vec<_> = std::iter::from_fn(|| sup.poll_event()).collect();
    assert!(
        events.iter().any(|e| matches!(
            e.kind,
            gateway_core::supervisor::EventKind::HandoverRequested { session } if session == b
        )),
        "{events:?}"
    );
    assert!(matches!(
        drive(&mut sup, a, 151, now + ms(2), true),
        Decision::Accepted { .. }
    ));
    assert_eq!(sup.state(), State::Teleop);
    // An observer never asks; a second request waits its turn; only the holder releases.
    assert_eq!(
        sup.request_handover(now, observer),
        Err(ActionError::Observer)
    );
    assert_eq!(sup.request_handover(now, c), Err(ActionError::OtherPending));
    assert_eq!(sup.release_authority(now, b), Err(ActionError::NotHolder));
    assert_eq!(
        sup.release_authority(now, observer),
        Err(ActionError::NotHolder)
    );
    // A releases while moving: motion stops, B holds authority and the probes.
    now = now + ms(4);
    sup.release_authority(now, a).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(b));
    assert_eq!(sup.probe_peer(), Some(b));
    assert_eq!(sup.pending_request(), None);
    assert_eq!(sup.state(), State::Stopping);
    let status = sup.tick(now, &Measured::default()).status;
    assert!(
        status.reasons.contains(Reason::AUTHORITY_RELEASED),
        "{:?}",
        status.reasons.names()
    );
    assert_eq!(
        drive(&mut sup, a, 152, now + ms(2), true),
        Decision::Rejected(Rejection::NoAuthority)
    );
    // B's held deadman moves nothing until B has released it once (the re-arm).
    let mut teleop_at = None;
    for k in 1..=600u64 {
        let at = now + ms(2 * k);
        let held = !(200..210).contains(&k);
        drive(&mut sup, b, k, at, held);
        if sup.state() == State::Teleop && teleop_at.is_none() {
            teleop_at = Some(k);
        }
        if k < 200 {
            assert_ne!(sup.state(), State::Teleop, "moved before the re-arm, k={k}");
        }
    }
    assert!(teleop_at.is_some_and(|k| k >= 210), "{teleop_at:?}");
    assert_eq!(sup.state(), State::Teleop);
    // C asked while B held? Its earlier request was refused, not queued: nothing waits.
    assert_eq!(sup.pending_request(), None);
}

#[test]
fn under_the_staff_grant_policy_a_release_goes_to_the_staff_and_the_queue_holds() {
    let mut sup = staff_grant_supervisor();
    let (a, b) = (SessionId(5), SessionId(6));
    sup.register_session(Time::ZERO, a, Role::Operator);
    sup.register_session(Time::ZERO, b, Role::Operator);
    assert_eq!(
        sup.request_authority(Time::ZERO, a),
        Err(ActionError::Pending)
    );
    sup.on_staff(Time::ZERO, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(a));
    let t = Time::from_millis(100);
    assert_eq!(sup.request_handover(t, b), Err(ActionError::Pending));
    sup.release_authority(t, a).unwrap();
    assert_eq!(sup.authority(), Authority::Staff, "the staff grant it");
    assert_eq!(sup.pending_request(), Some(b));
    // A asking straight back does not jump the queue.
    assert_eq!(sup.request_authority(t, a), Err(ActionError::OtherPending));
    assert_eq!(sup.request_handover(t, a), Err(ActionError::OtherPending));
    sup.on_staff(t, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(b));
    // The staff may also grant away from a holder: the holder's motion stops at once.
    assert_eq!(sup.request_handover(t, a), Err(ActionError::Pending));
    sup.on_staff(t, StaffAction::GrantRemote).unwrap();
    assert_eq!(sup.authority(), Authority::Remote(a));
    // A closed session's request is dropped.
    assert_eq!(sup.request_handover(t, b), Err(ActionError::Pending));
    sup.close_session(t, b);
    assert_eq!(sup.pending_request(), None);
}

/// A supervisor under the `staff_grant` authority policy, nobody registered.
fn staff_grant_supervisor() -> Supervisor {
    let mut config = no_view_config();
    config.authority.policy = gateway_core::supervisor::config::AuthorityPolicy::StaffGrant;
    let arm = ArmModel::default();
    Supervisor::new(
        Settings::new(&config, &arm, Default::default()).unwrap(),
        arm,
        home(),
        (0.1, 0.05),
    )
}
