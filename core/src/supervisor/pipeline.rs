//! The limit pipeline: from the operator's normalized input to a joint setpoint that respects
//! every limit. Each stage is a small function whose doc comment carries its formula; the
//! pipeline ([`arm_step`]) reads top to bottom:
//!
//! 1. [`scale_twist`] — normalized input → twist at the magnet centre, speed-limited and scaled
//!    by the latency and view policies.
//! 2. [`keep_out`] — the component approaching the head, table or a C-arm is slowed in the
//!    slow-down zone and removed inside the stop distance.
//! 3. [`field_bound`] — the component raising |B| at the target is slowed near and removed at
//!    the field limit.
//! 4. [`differential_ik`] — δq̇ = J†_DLS(q) ẋ (thesis eq. 4.2), with the singularity slow-down
//!    and halt of MoveIt Servo applied only to motion toward the singularity.
//! 5. [`null_space_term`] — joint-limit avoidance (or the operator's reconfiguration in
//!    null-space mode) projected so the magnet does not move.
//! 6. [`joint_filter`] — joint velocity, acceleration and position limits with margins.
//! 7. [`guard`] — a final check of the candidate setpoint against the hard clearance and field
//!    bounds.
//!
//! Stages 2–4 act on the Cartesian twist, where "the approaching component" is defined; the
//! joint filter comes last because it is the only stage that depends on the previous setpoint,
//! and only as the last stage can it guarantee the acceleration bound for every setpoint. Every
//! stage only slows or removes motion: none adds a motion the operator did not ask for, except
//! the null-space term, which by construction does not move the magnet.

use nalgebra::{Point3, Vector3};

use crate::kinematics::{ArmModel, DlsConfig, JacobianDecomposition, JointVector, Twist, DOF};

use super::config::Settings;
use super::keepout::nearest_clearance;
use super::status::Limit;

/// `ẋ = [v_max s u_lin / max(1, |u_lin|); ω_max s u_ang / max(1, |u_ang|)]`: the normalized
/// input scaled to the configured speeds and by `s` (latency × view scale); the norm division
/// makes the limit a Cartesian speed limit, not a per-axis one.
pub fn scale_twist(u: &[f64; 6], s: f64, max_linear: f64, max_angular: f64) -> Twist {
    let lin = Vector3::new(u[0], u[1], u[2]);
    let ang = Vector3::new(u[3], u[4], u[5]);
    let lin = lin * (max_linear * s / lin.norm().max(1.0));
    let ang = ang * (max_angular * s / ang.norm().max(1.0));
    Twist::new(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z)
}

/// The magnet's bounding-sphere radius `√(R² + (H/2)²)`.
pub fn magnet_bounding_radius(settings: &Settings) -> f64 {
    settings
        .magnet
        .radius_m()
        .hypot(settings.magnet.half_height_m())
}

/// Keep-out: with clearance `d` to the nearest obstacle and outward normal `n`, the approach
/// speed `a = −n·v` is limited to
///
/// ```text
/// a_max = 0                                                     for d ≤ d_stop
/// a_max = min(v_max · max(0.1, (d − d_stop)/w), (d − d_stop)/(2 dt))   for d_stop < d < d_stop + w
/// a_max = ∞                                                     beyond
/// ```
///
/// by removing the excess along n: `v ← v + (a − a_max) n` when `a > a_max`. The 10 % floor
/// lets the magnet reach the stop distance in finite time; the `(d − d_stop)/(2 dt)` term lands
/// it there without crossing. Rotation about the magnet centre does not move the bounding sphere
/// and is left alone. Every obstacle is checked; if removing one approach creates another (a
/// corner), the linear motion holds.
pub fn keep_out(
    twist: &mut Twist,
    center: &Point3<f64>,
    settings: &Settings,
    dt: f64,
    flags: &mut Limit,
) {
    let r = magnet_bounding_radius(settings);
    let mut v = Vector3::new(twist[0], twist[1], twist[2]);
    let allowed = |d: f64| {
        let gap = d - settings.stop_distance;
        if gap <= 0.0 {
            0.0
        } else if gap < settings.slow_zone {
            (settings.max_linear * (gap / settings.slow_zone).max(0.1)).min(gap / (2.0 * dt))
        } else {
            f64::INFINITY
        }
    };
    let mut touched = false;
    for o in &settings.obstacles {
        let mut sd = o.distance(center);
        sd.distance -= r;
        let approach = -sd.normal.dot(&v);
        let limit = allowed(sd.distance);
        if limit.is_finite() && approach > 0.0 {
            *flags |= Limit::KEEP_OUT_SLOW;
        }
        if approach > limit {
            v += (approach - limit) * sd.normal;
            touched = true;
        }
    }
    if touched {
        *flags |= Limit::KEEP_OUT;
        // Re-check all obstacles: a corner can turn one removal into another approach.
        for o in &settings.obstacles {
            let mut sd = o.distance(center);
            sd.distance -= r;
            if -sd.normal.dot(&v) > allowed(sd.distance) + 1e-12 {
                v = Vector3::zeros();
                break;
            }
        }
    }
    twist[0] = v.x;
    twist[1] = v.y;
    twist[2] = v.z;
}

/// Field bound at the target point p, for the magnet centre c: with field B, gradient G at p
/// and r = p − c, a twist [v; ω] of the magnet changes |B| at the rate
/// `d|B|/dt = gᵀ [v; ω]`, `g = −[G B̂; r × G B̂]` (moving the magnet by v moves p by −v
/// relative to it; rotating it by ω about c moves p by −ω × r and turns B, which does not change
/// |B|). When `g·ẋ > 0` and |B| is above `B_slow`, the rate is limited to
///
/// ```text
/// min(rate · max(0.1, (B_stop − |B|)/(B_stop − B_slow)), (B_stop − |B|)/(2 dt)),  0 at B_stop
/// ```
///
/// (`B_stop` = the bound minus a small buffer) by removing the excess along g.
pub fn field_bound(
    twist: &mut Twist,
    magnet_pose: &nalgebra::Isometry3<f64>,
    settings: &Settings,
    dt: f64,
    flags: &mut Limit,
) {
    let Ok(sample) = settings
        .magnet
        .field_and_gradient(magnet_pose, &settings.field_target)
    else {
        // The target inside the magnet cannot happen with a valid keep-out layout; hold.
        *twist = Twist::zeros();
        *flags |= Limit::FIELD;
        return;
    };
    let b = sample.b_t.norm();
    if b < settings.field_slow_from || b == 0.0 {
        return;
    }
    let gb = sample.gradient_t_per_m * (sample.b_t / b);
    let r = settings.field_target - Point3::from(magnet_pose.translation.vector);
    let c = r.cross(&gb);
    let g = Twist::new(-gb.x, -gb.y, -gb.z, -c.x, -c.y, -c.z);
    let rate = g.dot(twist);
    if rate <= 0.0 {
        return;
    }
    *flags |= Limit::FIELD_SLOW;
    let gap = settings.field_stop - b;
    let allowed = if gap <= 0.0 {
        0.0
    } else {
        let fraction = (gap / (settings.field_stop - settings.field_slow_from)).clamp(0.1, 1.0);
        (rate * fraction).min(gap / (2.0 * dt))
    };
    if rate > allowed {
        let g2 = g.norm_squared();
        if g2 > 0.0 {
            *twist -= g * ((rate - allowed) / g2);
        }
        *flags |= Limit::FIELD;
    }
}

/// The result of the inverse-kinematics stage.
#[derive(Debug, Clone, Copy)]
pub struct IkResult {
    /// Desired joint velocity.
    pub qdot: JointVector,
    /// Condition number at q.
    pub condition: f64,
}

/// `q̇ = J†_DLS(q) ẋ` (thesis eq. 4.2 with damped least squares), then, if the motion raises
/// the condition number κ (`κ(q + q̇ dt) > κ(q)`), the MoveIt Servo scale
/// `1` for κ < κ_slow, `(κ_halt − κ)/(κ_halt − κ_slow)` between, `0` at or above κ_halt.
/// Motion that lowers κ (out of the singularity) is never slowed.
pub fn differential_ik(
    arm: &ArmModel,
    q: &JointVector,
    dec: &JacobianDecomposition,
    twist: &Twist,
    dt: f64,
    settings: &Settings,
    flags: &mut Limit,
) -> IkResult {
    let condition = dec.condition_number();
    let qdot = dec.dls(twist, &DlsConfig::default()).dq;
    if qdot.norm() == 0.0 || condition < settings.singularity_slow {
        return IkResult { qdot, condition };
    }
    let next = JacobianDecomposition::new(arm.forward(&(q + qdot * dt)).magnet_jacobian());
    let next_condition = next.condition_number();
    let approaching =
        !condition.is_finite() || next_condition.is_nan() || next_condition >= condition;
    if !approaching {
        return IkResult { qdot, condition };
    }
    let scale = if condition >= settings.singularity_halt || !condition.is_finite() {
        *flags |= Limit::SINGULARITY_HALT;
        0.0
    } else {
        *flags |= Limit::SINGULARITY_SLOW;
        (settings.singularity_halt - condition)
            / (settings.singularity_halt - settings.singularity_slow)
    };
    IkResult {
        qdot: qdot * scale,
        condition,
    }
}

/// Null-space term `q̇ += N z`, with N the null-space projector of the magnet Jacobian, so the
/// magnet pose does not change to first order.
///
/// - Joint-limit avoidance (position mode, only while the operator commands motion):
///   `zᵢ = −v_avoid · pᵢ / zone`, `pᵢ` the signed penetration of joint i into the zone
///   `[lo + margin, lo + margin + zone] ∪ [hi − margin − zone, hi − margin]`, scaled by `s`.
/// - Null-space mode: `z = k̂ · u₀ · v_null · s`, k̂ the unit kernel vector of J with its sign kept
///   continuous from tick to tick (`prev_kernel`).
pub fn null_space_term(
    dec: &JacobianDecomposition,
    q: &JointVector,
    settings: &Settings,
    reconfigure: Option<f64>,
    prev_kernel: &mut Option<JointVector>,
) -> JointVector {
    let n = dec.null_space_projector();
    match reconfigure {
        Some(speed) => {
            // N applied to the previous kernel direction keeps its sign continuous.
            let seed = prev_kernel.unwrap_or_else(|| JointVector::from_element(1.0));
            let mut k = n * seed;
            if k.norm() < 1e-9 {
                k = n * JointVector::from_element(1.0);
            }
            let norm = k.norm();
            if norm < 1e-9 {
                return JointVector::zeros();
            }
            let k = k / norm;
            *prev_kernel = Some(k);
            k * speed
        }
        None => {
            let mut z = JointVector::zeros();
            for i in 0..DOF {
                let lo = settings.joint_lower[i] + settings.joint_margin;
                let hi = settings.joint_upper[i] - settings.joint_margin;
                let zone = settings.avoidance_zone;
                let pen = if q[i] > hi - zone {
                    (q[i] - (hi - zone)).min(zone)
                } else if q[i] < lo + zone {
                    (q[i] - (lo + zone)).max(-zone)
                } else {
                    0.0
                };
                z[i] = -settings.avoidance_speed * pen / zone;
            }
            n * z
        }
    }
}

/// Where the whole-vector proportional braking of `v` from `q` ends, per joint: every joint
/// decelerates together so the vector keeps its direction, over `T = maxⱼ |vⱼ|/aⱼ`, covering
/// `vᵢ (T + dt)/2` (the `dt/2` bounds the discrete overshoot).
fn braking_end(q: &JointVector, v: &JointVector, settings: &Settings, dt: f64) -> JointVector {
    let t = (0..DOF)
        .map(|i| v[i].abs() / settings.joint_acceleration[i])
        .fold(0.0, f64::max);
    q + v * ((t + dt) / 2.0)
}

fn within_position_limits(
    q_now: &JointVector,
    end: &JointVector,
    v: &JointVector,
    settings: &Settings,
) -> bool {
    (0..DOF).all(|i| {
        let hi = (settings.joint_upper[i] - settings.joint_margin).max(q_now[i]);
        let lo = (settings.joint_lower[i] + settings.joint_margin).min(q_now[i]);
        (v[i] <= 0.0 || end[i] <= hi) && (v[i] >= 0.0 || end[i] >= lo)
    })
}

/// The Cartesian bounds at a braking end pose: clearance at least the clearance plus half the
/// stop buffer and the target field at most the bound minus half its buffer, or no worse than
/// now. Half the buffers go to the twist stages (which stop approach at the full buffer), half
/// to acceleration-limited transients, which the twist stages cannot see.
fn within_cartesian_bounds(
    arm: &ArmModel,
    end: &JointVector,
    now: &PoseCheck,
    settings: &Settings,
) -> bool {
    let c = check_pose(arm, end, settings);
    let min_clearance = settings.clearance + (settings.stop_distance - settings.clearance) / 2.0;
    let max_field = settings.max_field - (settings.max_field - settings.field_stop) / 2.0;
    (c.clearance >= min_clearance || c.clearance >= now.clearance)
        && (c.field <= max_field || c.field <= now.field)
}

/// The joint filter: the setpoint velocity `v` satisfies, for every joint,
///
/// - velocity: `|vᵢ| ≤ V̄ᵢ` — the desired vector is first scaled by `min(1, minᵢ V̄ᵢ/|vᵢ|)`,
///   keeping its direction;
/// - acceleration: `|vᵢ − v_prevᵢ| ≤ Āᵢ dt` — `v = v_prev + k (v_des − v_prev)` with the largest
///   `k ∈ [0, 1]` allowed, so the change keeps its direction and a stop decelerates along the
///   previous direction;
/// - position: the proportional braking from the next setpoint ends inside
///   `[lo + margin, hi − margin]`, or no deeper than now for a joint already in its margin, so
///   motion out of a margin is always allowed and motion deeper never is;
/// - Cartesian: the magnet at that braking end keeps the clearance and field bounds
///   (`within_cartesian_bounds`), so acceleration-limited transients cannot carry the magnet
///   across a bound that the twist stages respected.
///
/// If no `k` meets the position and Cartesian rules (halving from the largest allowed), the
/// previous velocity is braked proportionally, which meets all rules by construction: its
/// braking end is the one checked on the previous tick (see docs/supervisor.md).
#[allow(clippy::too_many_arguments)]
pub fn joint_filter(
    arm: &ArmModel,
    q: &JointVector,
    v_prev: &JointVector,
    v_des: &JointVector,
    dt: f64,
    settings: &Settings,
    now: &PoseCheck,
    flags: &mut Limit,
) -> JointVector {
    let mut v_des = *v_des;
    let over = (0..DOF)
        .map(|i| v_des[i].abs() / settings.joint_velocity[i])
        .fold(0.0, f64::max);
    if over > 1.0 {
        v_des /= over;
        *flags |= Limit::JOINT_VELOCITY;
    }
    let delta = v_des - v_prev;
    let k_acc = (0..DOF)
        .map(|i| {
            let d = delta[i].abs();
            if d > 0.0 {
                settings.joint_acceleration[i] * dt / d
            } else {
                f64::INFINITY
            }
        })
        .fold(1.0, f64::min);
    if k_acc < 1.0 {
        *flags |= Limit::JOINT_ACCELERATION;
    }
    let feasible = |v: &JointVector, flags: &mut Limit| {
        let end = braking_end(&(q + v * dt), v, settings, dt);
        if !within_position_limits(q, &end, v, settings) {
            *flags |= Limit::JOINT_POSITION;
            return false;
        }
        if v.iter().all(|x| *x == 0.0) {
            return true;
        }
        if !within_cartesian_bounds(arm, &end, now, settings) {
            *flags |= Limit::CARTESIAN_BRAKE;
            return false;
        }
        true
    };
    let mut k = k_acc;
    let mut probe_flags = Limit::empty();
    for _ in 0..12 {
        let v = v_prev + delta * k;
        if feasible(&v, &mut probe_flags) {
            *flags |= probe_flags;
            return v;
        }
        k *= 0.5;
    }
    *flags |= probe_flags;
    if feasible(v_prev, &mut Limit::empty()) {
        return *v_prev;
    }
    brake(v_prev, dt, settings)
}

/// Proportional braking step: `v ← v (1 − dt/T)`, `T = maxⱼ |vⱼ|/Āⱼ` (zero when `T ≤ dt`).
/// Keeps the direction and decelerates no joint faster than its limit.
pub fn brake(v: &JointVector, dt: f64, settings: &Settings) -> JointVector {
    let t = (0..DOF)
        .map(|i| v[i].abs() / settings.joint_acceleration[i])
        .fold(0.0, f64::max);
    if t <= dt {
        JointVector::zeros()
    } else {
        v * (1.0 - dt / t)
    }
}

/// Hard bounds a setpoint is checked against by [`guard`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseCheck {
    /// Clearance of the magnet's bounding sphere to the nearest obstacle, m (∞ without any).
    pub clearance: f64,
    /// |B| at the field target, T.
    pub field: f64,
}

/// Evaluate a joint configuration's clearance and target field.
pub fn check_pose(arm: &ArmModel, q: &JointVector, settings: &Settings) -> PoseCheck {
    let fk = arm.forward(q);
    check_magnet(&fk.magnet, settings)
}

/// Clearance and target field for a magnet pose.
pub fn check_magnet(magnet: &nalgebra::Isometry3<f64>, settings: &Settings) -> PoseCheck {
    let center = Point3::from(magnet.translation.vector);
    let clearance = nearest_clearance(
        &settings.obstacles,
        &center,
        magnet_bounding_radius(settings),
    )
    .map(|(_, d)| d.distance)
    .unwrap_or(f64::INFINITY);
    let field = settings
        .magnet
        .field(magnet, &settings.field_target)
        .map(|b| b.norm())
        .unwrap_or(f64::INFINITY);
    PoseCheck { clearance, field }
}

/// The last line: a candidate whose magnet would be inside the clearance or above the field
/// bound, and worse than now, is refused. Returns whether the candidate passes.
pub fn guard(now: &PoseCheck, next: &PoseCheck, settings: &Settings) -> bool {
    let clearance_ok = next.clearance >= settings.clearance || next.clearance >= now.clearance;
    let field_ok = next.field <= settings.max_field || next.field <= now.field;
    clearance_ok && field_ok
}

/// Everything [`arm_step`] needs besides the settings.
#[derive(Debug, Clone, Copy)]
pub struct ArmStepInput {
    /// Current joint setpoint.
    pub q: JointVector,
    /// Previous setpoint velocity.
    pub v_prev: JointVector,
    /// Desired Cartesian twist after scaling (stage 1), or zero for a stop.
    pub twist: Twist,
    /// Null-space reconfiguration speed (mode), if any.
    pub reconfigure: Option<f64>,
    /// Whether joint-limit avoidance may act (the operator is commanding motion).
    pub avoid_limits: bool,
    /// Speed scale s (for the avoidance term).
    pub scale: f64,
}

/// The outcome of one arm step.
#[derive(Debug, Clone, Copy)]
pub struct ArmStep {
    /// Next joint setpoint.
    pub q: JointVector,
    /// Its velocity.
    pub v: JointVector,
    /// Limits that acted.
    pub limits: Limit,
    /// Condition number at the current setpoint.
    pub condition: f64,
    /// Clearance and field at the next setpoint.
    pub check: PoseCheck,
}

/// Stages 2–7 for the arm (stage 1 is done by the caller, which knows the mode).
pub fn arm_step(
    arm: &ArmModel,
    input: &ArmStepInput,
    settings: &Settings,
    prev_kernel: &mut Option<JointVector>,
) -> ArmStep {
    let dt = settings.period.as_secs_f64();
    let mut limits = Limit::empty();
    let fk = arm.forward(&input.q);
    let dec = JacobianDecomposition::new(fk.magnet_jacobian());
    let center = Point3::from(fk.magnet.translation.vector);
    let mut twist = input.twist;
    keep_out(&mut twist, &center, settings, dt, &mut limits);
    field_bound(&mut twist, &fk.magnet, settings, dt, &mut limits);
    let ik = differential_ik(arm, &input.q, &dec, &twist, dt, settings, &mut limits);
    let mut v_des = ik.qdot;
    if input.reconfigure.is_some() || input.avoid_limits {
        let scale = if input.reconfigure.is_some() {
            1.0
        } else {
            input.scale
        };
        v_des += null_space_term(&dec, &input.q, settings, input.reconfigure, prev_kernel) * scale;
    }
    let now_check = check_magnet(&fk.magnet, settings);
    let v = joint_filter(
        arm,
        &input.q,
        &input.v_prev,
        &v_des,
        dt,
        settings,
        &now_check,
        &mut limits,
    );
    let candidate = input.q + v * dt;
    let next_check = check_pose(arm, &candidate, settings);
    if guard(&now_check, &next_check, settings) {
        return ArmStep {
            q: candidate,
            v,
            limits,
            condition: ik.condition,
            check: next_check,
        };
    }
    limits |= Limit::GUARD;
    let braked = brake(&input.v_prev, dt, settings);
    let braked_q = input.q + braked * dt;
    let braked_check = check_pose(arm, &braked_q, settings);
    if guard(&now_check, &braked_check, settings) {
        return ArmStep {
            q: braked_q,
            v: braked,
            limits,
            condition: ik.condition,
            check: braked_check,
        };
    }
    ArmStep {
        q: input.q,
        v: JointVector::zeros(),
        limits,
        condition: ik.condition,
        check: now_check,
    }
}
