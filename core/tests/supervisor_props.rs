//! Property tests of the supervisor's safety rules, in simulated time over a simulated link.
//!
//! Each property runs `SUPERVISOR_CASES` cases (default 10 000, the floor issue #3 sets) from
//! the fixed seed `SUPERVISOR_SEED` (so CI repeats exactly; change it to explore).

mod common;

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use common::*;
use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::protocol::remote_to_site::ModeRequest;
use gateway_core::protocol::SessionId;
use gateway_core::sim::{LinkProfile, SimRng};
use gateway_core::supervisor::pipeline::check_pose;
use gateway_core::supervisor::{
    ArmMode, Decision, Limit, Role, Settings, StaffAction, State, SupervisorConfig,
};
use gateway_core::time::Time;
use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("SUPERVISOR_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000)
}

/// A fixed seed so CI runs repeat exactly; set `SUPERVISOR_SEED` to explore other cases.
fn seed() -> proptest::test_runner::RngSeed {
    let seed = std::env::var("SUPERVISOR_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x5AFE_7E1E);
    proptest::test_runner::RngSeed::Fixed(seed)
}

/// A random impaired link.
fn link(rng: &mut SimRng, harsh: bool) -> LinkProfile {
    let scale = if harsh { 3.0 } else { 1.0 };
    LinkProfile {
        delay: Duration::from_secs_f64(0.001 + rng.uniform() * 0.06 * scale),
        jitter: Duration::from_secs_f64(rng.uniform() * 0.02 * scale),
        loss: rng.uniform() * 0.1 * scale,
        burst: if rng.chance(0.3) {
            Some((0.02, 0.3))
        } else {
            None
        },
        duplicate: rng.uniform() * 0.1 * scale,
        reorder: rng.uniform() * 0.1 * scale,
        reorder_extra: Duration::from_secs_f64(rng.uniform() * 0.05 * scale),
        blackouts: Vec::new(),
        ..Default::default()
    }
}

/// A piecewise-constant random operator: segments of 50–150 ms, mostly with the deadman held.
fn random_operator(seed: u64, warmup: Duration) -> impl FnMut(Time) -> Input {
    let mut rng = SimRng::new(seed);
    let mut until = Time::ZERO;
    let mut current = Input::default();
    let start = Time::from_millis(1) + warmup;
    move |t| {
        if t < start {
            return Input::default();
        }
        if t >= until {
            until = t + Duration::from_secs_f64(0.05 + 0.1 * rng.uniform());
            let mut twist = [0.0; 6];
            for v in &mut twist {
                *v = 2.0 * rng.uniform() - 1.0;
            }
            current = Input {
                deadman: rng.chance(0.85),
                twist,
                guidewire: 2.0 * rng.uniform() - 1.0,
                catheter: 2.0 * rng.uniform() - 1.0,
                mode: if rng.chance(0.2) {
                    ModeRequest::NullSpace
                } else {
                    ModeRequest::Position
                },
            };
        }
        current
    }
}

/// A stress configuration: fast, so that random motion reaches the limits within a short run.
/// With `field_first`, the head is left out and the field target sits just below the start
/// pose, so the field bound (not the keep-out) is what random motion runs into.
fn stress_config(field_first: bool) -> SupervisorConfig {
    let mut c = no_view_config();
    c.motion.max_linear_mm_s = 150.0;
    c.motion.max_angular_deg_s = 90.0;
    c.motion.joint_velocity_fraction = 1.0;
    c.motion.joint_acceleration_deg_s2 = 180.0;
    c.motion.null_space_speed_deg_s = 60.0;
    c.drives.guidewire.max_speed_mm_s = 50.0;
    c.drives.catheter.max_speed_mm_s = 50.0;
    c.drives.guidewire.travel_mm = [0.0, 120.0];
    c.drives.catheter.travel_mm = [0.0, 120.0];
    c.field.target_m = [0.61, 0.0, 0.33];
    if field_first {
        c.keep_out.head = None;
        c.field.target_m = [0.61, 0.0, 0.37];
    }
    c
}

/// A random start pose near the default one that satisfies every bound with some room.
fn start_pose(rng: &mut SimRng, settings: &Settings) -> JointVector {
    let arm = ArmModel::default();
    for _ in 0..1000 {
        let q = JointVector::from_fn(|i, _| home()[i] + (2.0 * rng.uniform() - 1.0) * 0.5);
        let soft = (0..7).all(|i| {
            q[i] > settings.joint_lower[i] + settings.joint_margin
                && q[i] < settings.joint_upper[i] - settings.joint_margin
        });
        let c = check_pose(&arm, &q, settings);
        if soft && c.clearance > settings.stop_distance && c.field < settings.field_stop {
            return q;
        }
    }
    home()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, rng_seed: seed(), ..ProptestConfig::default() })]

    /// No setpoint ever exceeds joint position, velocity or acceleration limits, enters a
    /// keep-out volume, breaks the field bound or a drive bound — and the last-line guard never
    /// has to act, so every bound is met by the pipeline itself.
    #[test]
    fn setpoints_respect_every_limit(seed in any::<u64>(), layout in 0..3u8) {
        let mut rng = SimRng::new(seed);
        let config = match layout {
            0 => no_view_config(),
            1 => stress_config(false),
            _ => stress_config(true),
        };
        let arm = ArmModel::default();
        let settings = Settings::new(&config, &arm, Default::default()).unwrap();
        let q0 = start_pose(&mut rng, &settings);
        let up = link(&mut rng, false);
        let down = link(&mut rng, false);
        let mut w = World::with_start(config, up, down, seed, q0);
        w.input = Box::new(random_operator(seed ^ 0xABCD, Duration::from_millis(150)));
        let s = settings.clone();
        let dt = s.period.as_secs_f64();
        let mut prev_v = JointVector::zeros();
        let mut failure: Option<String> = None;
        w.run_for(Duration::from_millis(800), |w, out| {
            if failure.is_some() {
                return;
            }
            let (q, v) = (out.setpoint.q, out.setpoint.qdot);
            for i in 0..7 {
                if q[i] < s.joint_lower[i] || q[i] > s.joint_upper[i] {
                    failure = Some(format!("joint {i} position {} outside range at {:?}", q[i], w.now));
                }
                if q[i] < s.joint_lower[i] + s.joint_margin - 1e-12 || q[i] > s.joint_upper[i] - s.joint_margin + 1e-12 {
                    failure = Some(format!("joint {i} entered its margin: {} at {:?}", q[i].to_degrees(), w.now));
                }
                if v[i].abs() > s.joint_velocity[i] + 1e-12 {
                    failure = Some(format!("joint {i} velocity {} > {}", v[i], s.joint_velocity[i]));
                }
                if (v[i] - prev_v[i]).abs() > s.joint_acceleration[i] * dt + 1e-12 {
                    failure = Some(format!("joint {i} acceleration {} > {}", (v[i] - prev_v[i]) / dt, s.joint_acceleration[i]));
                }
            }
            prev_v = v;
            if out.status.clearance_m < s.clearance {
                failure = Some(format!("clearance {} < {}", out.status.clearance_m, s.clearance));
            }
            if out.status.target_field_t > s.max_field {
                failure = Some(format!("field {} T > {}", out.status.target_field_t, s.max_field));
            }
            if out.status.limits.contains(Limit::GUARD) {
                failure = Some(format!("the guard had to act at {:?}", w.now));
            }
            let (g, c) = (out.status.guidewire.0, out.status.catheter.0);
            if g < s.guidewire.travel_min - 1e-12 || g > s.guidewire.travel_max + 1e-12
                || c < s.catheter.travel_min - 1e-12 || c > s.catheter.travel_max + 1e-12 {
                failure = Some(format!("drive travel: guidewire {g}, catheter {c}"));
            }
            if let Some(lag) = s.catheter_min_lag {
                if c > g - lag + 1e-12 {
                    failure = Some(format!("catheter {c} ahead of guidewire {g} − lag"));
                }
            }
        });
        prop_assert!(failure.is_none(), "{}", failure.unwrap_or_default());
    }

    /// No command that is duplicated, out of order or older than the age limit is ever accepted,
    /// and none is applied after its time-to-live. The age check uses the clock-offset estimate,
    /// so the true age can exceed the limit by at most the estimate's error, which must stay
    /// within its own bound (half the smallest RTT).
    #[test]
    fn stale_duplicated_and_reordered_commands_are_never_applied(seed in any::<u64>()) {
        let mut rng = SimRng::new(seed);
        let config = no_view_config();
        let arm = ArmModel::default();
        let settings = Settings::new(&config, &arm, Default::default()).unwrap();
        let up = link(&mut rng, true);
        let down = link(&mut rng, true);
        let mut w = World::new(config, up, down, seed);
        w.remote_offset_ns = ((2.0 * rng.uniform() - 1.0) * 1e10) as i64;
        w.input = Box::new(random_operator(seed ^ 0x77, Duration::from_millis(150)));
        let mut failure: Option<String> = None;
        let mut seen = 0;
        let mut last_seq = 0;
        let mut last_accept: Option<Time> = None;
        let true_offset = -w.remote_offset_ns;
        w.run_for(Duration::from_millis(800), |w, out| {
            for d in &w.decisions[seen..] {
                if let Decision::Accepted { age } = d.decision {
                    if d.command.seq <= last_seq {
                        failure = Some(format!("seq {} accepted after {}", d.command.seq, last_seq));
                    }
                    last_seq = d.command.seq;
                    last_accept = Some(d.at);
                    if age > settings.command_max_age {
                        failure = Some(format!("accepted at estimated age {age:?}"));
                    }
                    let (est, bound) = w.sup.clock().offset().unwrap();
                    let error = Duration::from_nanos((est - true_offset).unsigned_abs());
                    if error > bound + Duration::from_micros(1) {
                        failure = Some(format!("offset error {error:?} beyond its bound {bound:?}"));
                    }
                    let true_age = d.at.saturating_since(d.true_sent);
                    if true_age > settings.command_max_age + error + Duration::from_micros(1) {
                        failure = Some(format!("true age {true_age:?} > limit + error {error:?}"));
                    }
                }
            }
            seen = w.decisions.len();
            let moving = out.status.state == State::Teleop && out.setpoint.qdot.norm() > 0.0;
            if moving && last_accept.is_none_or(|t| w.now >= t + settings.command_ttl) {
                failure = Some(format!("motion in Teleop past the TTL at {:?}", w.now));
            }
        });
        prop_assert!(failure.is_none(), "{}", failure.unwrap_or_default());
    }

    /// After a link cut at a random phase, the stop begins within TTL + one tick of the cut.
    #[test]
    fn a_cut_link_stops_within_ttl_plus_one_tick(seed in any::<u64>()) {
        let mut rng = SimRng::new(seed);
        let cut = Time::from_millis(600) + Duration::from_secs_f64(rng.uniform() * 0.4);
        let mut up = link(&mut rng, false);
        up.loss = 0.0;
        up.burst = None;
        up.blackouts = vec![(cut, Time::from_nanos(u64::MAX))];
        let down = LinkProfile { loss: 0.0, burst: None, ..link(&mut rng, false) };
        let mut w = World::new(no_view_config(), up, down, seed);
        w.input = Box::new(press_after(Duration::from_millis(250), [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]));
        let mut teleop_at_cut = false;
        let mut stop_at = None;
        w.run_for(Duration::from_millis(1300), |w, out| {
            if w.now <= cut {
                teleop_at_cut = out.status.state == State::Teleop;
            } else if teleop_at_cut && stop_at.is_none() && out.status.state != State::Teleop {
                stop_at = Some(w.now);
            }
        });
        if teleop_at_cut {
            let stop = stop_at.expect("a stop after the cut").saturating_since(cut);
            MAX_STOP_NS.fetch_max(stop.as_nanos() as u64, Ordering::Relaxed);
            prop_assert!(stop <= w.sup.settings().command_ttl + w.period(), "stop {:?} after the cut", stop);
        }
    }

    /// After any stop, no motion until the deadman has been released and pressed again.
    #[test]
    fn no_motion_after_a_stop_without_rearm(seed in any::<u64>()) {
        let mut rng = SimRng::new(seed);
        let mut up = link(&mut rng, false);
        let t = 0.3 + rng.uniform() * 0.3;
        up.blackouts = vec![(Time::from_nanos((t * 1e9) as u64), Time::from_nanos(((t + 0.05 + rng.uniform() * 0.3) * 1e9) as u64))];
        let mut w = World::new(no_view_config(), up, link(&mut rng, false), seed);
        w.input = Box::new(random_operator(seed ^ 0x99, Duration::from_millis(100)));
        let mut seen = 0;
        // 0: free; 1: stopped, waiting for a release; 2: released, waiting for a press.
        let mut phase = 0;
        let mut failure: Option<String> = None;
        let mut prev_state = State::Ready;
        w.run_for(Duration::from_millis(1200), |w, out| {
            let state = out.status.state;
            if prev_state == State::Teleop && state != State::Teleop {
                phase = 1;
            }
            for d in &w.decisions[seen..] {
                if matches!(d.decision, Decision::Accepted { .. }) {
                    if phase == 1 && !d.command.deadman {
                        phase = 2;
                    } else if phase == 2 && d.command.deadman {
                        phase = 0;
                    }
                }
            }
            seen = w.decisions.len();
            if state == State::Teleop && out.setpoint.qdot.norm() > 0.0 && phase != 0 {
                failure = Some(format!("motion at {:?} after a stop without re-arm", w.now));
            }
            prev_state = state;
        });
        prop_assert!(failure.is_none(), "{}", failure.unwrap_or_default());
    }

    /// Nothing the remote can send clears an on-site e-stop.
    #[test]
    fn the_remote_cannot_clear_an_estop(seed in any::<u64>()) {
        let mut rng = SimRng::new(seed);
        let mut w = World::new(no_view_config(), link(&mut rng, false), link(&mut rng, false), seed);
        w.input = Box::new(random_operator(seed ^ 0x31, Duration::from_millis(100)));
        let estop_at = Time::from_millis(200) + Duration::from_secs_f64(rng.uniform() * 0.3);
        let mut actions = SimRng::new(seed ^ 0x5EED);
        let mut failure: Option<String> = None;
        let mut done = false;
        w.run_for(Duration::from_millis(900), |w, out| {
            if !done && w.now >= estop_at {
                if actions.chance(0.5) {
                    w.sup.on_staff(w.now, StaffAction::EStop).unwrap();
                } else {
                    w.sup.on_estop_input(w.now, true);
                    w.sup.on_estop_input(w.now, false);
                }
                done = true;
                return;
            }
            if !done {
                return;
            }
            // Everything a remote (or a reconnecting one) can cause at the site.
            match actions.next_u64() % 5 {
                0 => { let _ = w.sup.request_authority(w.now, w.session); }
                1 => {
                    w.sup.close_session(w.now, w.session);
                    w.sup.register_session(w.now, w.session, Role::Operator);
                }
                2 => w.sup.register_session(w.now, SessionId(actions.next_u64()), Role::Operator),
                _ => {}
            }
            if out.status.state != State::EStop || out.setpoint.qdot.norm() > 0.0 || out.setpoint.arm_mode != ArmMode::Brake {
                failure = Some(format!("left the e-stop at {:?}: {:?}", w.now, out.status.state));
            }
        });
        prop_assert!(done);
        prop_assert!(failure.is_none(), "{}", failure.unwrap_or_default());
        prop_assert_eq!(w.sup.state(), State::EStop);
    }
}

static MAX_STOP_NS: AtomicU64 = AtomicU64::new(0);

/// The deadman statistic over many cuts at random phases of the command stream, printed for
/// the record (`cargo test --test supervisor_props -- --nocapture deadman_statistic`).
#[test]
fn deadman_statistic() {
    let trials = 2000;
    let mut worst = Duration::ZERO;
    let mut sum = Duration::ZERO;
    for k in 0..trials {
        let mut rng = SimRng::new(0xDEAD_0000 + k);
        let cut = Time::from_millis(500) + Duration::from_secs_f64(rng.uniform() * 0.05);
        let up = LinkProfile {
            delay: Duration::from_millis(25),
            jitter: Duration::from_millis(5),
            blackouts: vec![(cut, Time::from_nanos(u64::MAX))],
            ..Default::default()
        };
        let down = LinkProfile {
            delay: Duration::from_millis(25),
            jitter: Duration::from_millis(5),
            ..Default::default()
        };
        let mut w = World::new(no_view_config(), up, down, k);
        w.input = Box::new(press_after(
            Duration::from_millis(200),
            [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],
        ));
        let mut stop_at = None;
        w.run_for(Duration::from_millis(800), |w, out| {
            if w.now > cut && stop_at.is_none() && out.status.state != State::Teleop {
                stop_at = Some(w.now);
            }
        });
        let stop = stop_at.expect("stopped").saturating_since(cut);
        worst = worst.max(stop);
        sum += stop;
    }
    println!(
        "deadman statistic: {trials} cuts, stop after cut: max {:?}, mean {:?} (limit TTL 100 ms + tick 2 ms)",
        worst,
        sum / trials as u32
    );
    println!(
        "property run: max stop after cut {:?}",
        Duration::from_nanos(MAX_STOP_NS.load(Ordering::Relaxed))
    );
    assert!(worst <= Duration::from_millis(102));
}
