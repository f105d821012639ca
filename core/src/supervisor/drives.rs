//! The linear drives (guidewire and microcatheter): speed, acceleration, travel, force and the
//! catheter-over-guidewire ordering.
//!
//! Per tick, for a drive at setpoint position `p` with previous velocity `v_p`:
//!
//! 1. `v_des = u · v_max · s` (normalized input, speed limit, policy scale);
//! 2. force: when the measured motor current exceeds the limit the drive stops at once (a worm
//!    drive has no inertia worth braking, and pushing on against high resistance is the
//!    perforation hazard) and that direction stays blocked until the opposite direction is
//!    commanded;
//! 3. acceleration: `v ∈ [v_p − a dt, v_p + a dt]`;
//! 4. position: the stop from the next setpoint, `p + v dt + v (|v|/a + dt)/2`, stays within the
//!    travel range and the ordering bound (catheter ≤ guidewire − lag), or no deeper than now if
//!    already beyond; solved exactly for the largest allowed `v`, and if even full deceleration
//!    is not enough the drive brakes at `a` (feasible by induction).

use super::config::DriveLimits;
use super::status::Limit;

/// A drive's setpoint state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveState {
    /// Setpoint position, m.
    pub position: f64,
    /// Setpoint velocity, m/s.
    pub velocity: f64,
    /// Direction blocked by a force stop: +1 (advance), −1 (retract), or 0.
    pub blocked: i8,
}

/// Largest speed toward a bound at distance `d ≥ 0` whose stop (`v dt + v(v/a + dt)/2`) fits.
fn max_speed_to(d: f64, a: f64, dt: f64) -> f64 {
    if d <= 0.0 {
        return 0.0;
    }
    // v²/(2a) + 1.5 dt v − d ≤ 0
    a * (-1.5 * dt + (2.25 * dt * dt + 2.0 * d / a).sqrt())
}

/// One drive step. `lower`/`upper` are the position bounds in force (travel and ordering).
#[allow(clippy::too_many_arguments)]
pub fn drive_step(
    state: &mut DriveState,
    limits: &DriveLimits,
    u: f64,
    scale: f64,
    current_a: f64,
    bounds: (f64, f64),
    dt: f64,
    flags: &mut Limit,
) {
    let mut v_des = u.clamp(-1.0, 1.0) * limits.max_speed * scale;
    let direction = if state.velocity > 0.0 {
        1
    } else if state.velocity < 0.0 {
        -1
    } else {
        0
    };
    if current_a.abs() > limits.current_limit && direction != 0 {
        state.blocked = direction;
        state.velocity = 0.0;
        *flags |= Limit::DRIVE_FORCE;
    }
    if state.blocked != 0 {
        if v_des * f64::from(state.blocked) < 0.0 {
            state.blocked = 0; // the opposite direction clears the block
        } else {
            v_des = 0.0;
            *flags |= Limit::DRIVE_FORCE;
        }
    }
    let a = limits.acceleration;
    let lo_v = state.velocity - a * dt;
    let hi_v = state.velocity + a * dt;
    let mut v = v_des.clamp(lo_v, hi_v);
    if v != v_des {
        *flags |= Limit::DRIVE_ACCELERATION;
    }
    let (lower, upper) = bounds;
    let p = state.position;
    let up_room = upper.max(p) - p;
    let down_room = p - lower.min(p);
    let v_up = max_speed_to(up_room, a, dt);
    let v_down = max_speed_to(down_room, a, dt);
    if v > v_up {
        v = v_up.max(lo_v);
        *flags |= Limit::DRIVE_TRAVEL;
    } else if v < -v_down {
        v = (-v_down).min(hi_v);
        *flags |= Limit::DRIVE_TRAVEL;
    }
    state.velocity = v;
    state.position = p + v * dt;
}

/// Where a drive would stop if braked at its acceleration limit from now.
pub fn stop_position(state: &DriveState, limits: &DriveLimits, dt: f64) -> f64 {
    let v = state.velocity;
    state.position + v * (v.abs() / limits.acceleration + dt) / 2.0
}

/// Inputs of one drive for [`drives_step`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveInput {
    /// Normalized velocity command in [−1, 1].
    pub u: f64,
    /// Measured motor current, A.
    pub current_a: f64,
}

/// Step both drives. The ordering rule compares *stop* positions (catheter stop ≤ guidewire
/// stop − lag), the guidewire first and then the catheter against the guidewire's new state, so
/// the rule holds after every tick even when both move toward each other.
#[allow(clippy::too_many_arguments)]
pub fn drives_step(
    guidewire: &mut DriveState,
    catheter: &mut DriveState,
    g_limits: &DriveLimits,
    c_limits: &DriveLimits,
    lag: Option<f64>,
    inputs: (DriveInput, DriveInput),
    scale: f64,
    dt: f64,
    flags: &mut Limit,
) {
    let mut order_flag = Limit::empty();
    let g_lower = match lag {
        Some(lag) => g_limits
            .travel_min
            .max(stop_position(catheter, c_limits, dt) + lag),
        None => g_limits.travel_min,
    };
    let mut g_flags = Limit::empty();
    drive_step(
        guidewire,
        g_limits,
        inputs.0.u,
        scale,
        inputs.0.current_a,
        (g_lower, g_limits.travel_max),
        dt,
        &mut g_flags,
    );
    let c_upper = match lag {
        Some(lag) => c_limits
            .travel_max
            .min(stop_position(guidewire, g_limits, dt) - lag),
        None => c_limits.travel_max,
    };
    let mut c_flags = Limit::empty();
    drive_step(
        catheter,
        c_limits,
        inputs.1.u,
        scale,
        inputs.1.current_a,
        (c_limits.travel_min, c_upper),
        dt,
        &mut c_flags,
    );
    if lag.is_some() {
        // A travel flag raised by the ordering bound rather than the range ends is reported as such.
        let g_range = guidewire.position > g_limits.travel_min + 1e-6;
        let c_range = catheter.position < c_limits.travel_max - 1e-6;
        if (g_flags.contains(Limit::DRIVE_TRAVEL) && g_range)
            || (c_flags.contains(Limit::DRIVE_TRAVEL) && c_range)
        {
            order_flag = Limit::DRIVE_ORDER;
        }
    }
    *flags |= g_flags | c_flags | order_flag;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> DriveLimits {
        DriveLimits {
            max_speed: 0.003,
            acceleration: 0.02,
            travel_min: 0.0,
            travel_max: 0.3,
            current_limit: 0.8,
        }
    }

    #[test]
    fn stops_before_the_travel_end_within_acceleration() {
        let l = limits();
        let mut s = DriveState {
            position: 0.29,
            ..Default::default()
        };
        let mut prev = 0.0;
        for _ in 0..20_000 {
            let mut f = Limit::empty();
            drive_step(&mut s, &l, 1.0, 1.0, 0.0, (0.0, 0.3), 0.002, &mut f);
            assert!(s.position <= 0.3 + 1e-15, "{}", s.position);
            assert!((s.velocity - prev).abs() <= l.acceleration * 0.002 + 1e-15);
            prev = s.velocity;
        }
        assert!(s.position > 0.2999, "reaches the end: {}", s.position);
    }

    #[test]
    fn high_current_stops_and_blocks_until_retracted() {
        let l = limits();
        let mut s = DriveState {
            position: 0.1,
            velocity: 0.003,
            blocked: 0,
        };
        let mut f = Limit::empty();
        drive_step(&mut s, &l, 1.0, 1.0, 1.2, (0.0, 0.3), 0.002, &mut f);
        assert_eq!(s.velocity, 0.0);
        assert!(f.contains(Limit::DRIVE_FORCE));
        // Advance stays blocked even with the current back to normal …
        for _ in 0..10 {
            drive_step(
                &mut s,
                &l,
                1.0,
                1.0,
                0.1,
                (0.0, 0.3),
                0.002,
                &mut Limit::empty(),
            );
            assert_eq!(s.velocity, 0.0);
        }
        // … retraction is allowed and clears the block.
        drive_step(
            &mut s,
            &l,
            -1.0,
            1.0,
            0.1,
            (0.0, 0.3),
            0.002,
            &mut Limit::empty(),
        );
        assert!(s.velocity < 0.0 && s.blocked == 0);
    }

    #[test]
    fn catheter_stays_behind_the_guidewire() {
        let l = limits();
        let g = DriveState {
            position: 0.1,
            ..Default::default()
        };
        let mut c = DriveState {
            position: 0.08,
            ..Default::default()
        };
        let mut g = g;
        for i in 0..20_000 {
            // The guidewire retracts while the catheter advances: the worst case.
            let inputs = (
                DriveInput {
                    u: if i < 5000 { -1.0 } else { 0.0 },
                    current_a: 0.0,
                },
                DriveInput {
                    u: 1.0,
                    current_a: 0.0,
                },
            );
            drives_step(
                &mut g,
                &mut c,
                &l,
                &l,
                Some(0.01),
                inputs,
                1.0,
                0.002,
                &mut Limit::empty(),
            );
            assert!(
                c.position <= g.position - 0.01 + 1e-12,
                "{} vs {}",
                c.position,
                g.position
            );
        }
        assert!(
            c.position > g.position - 0.0101,
            "the catheter closes up to the lag"
        );
    }
}
