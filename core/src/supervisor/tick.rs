//! The control tick, step by step:
//!
//! ```text
//! check_faults → policies (latency, view) → time_transitions → intent → arm_motion
//!   → drive_motion → settle_stop → limit_events → reasons → output
//! ```
//!
//! Each step is a method with one job; `tick` reads top to bottom in that order. The order is
//! the safety order: faults and the e-stop are seen before anything moves, the stop decisions
//! (TTL, authority, latency hold) before the motion intent is formed from the command.

use std::time::Duration;

use super::pipeline::{check_pose, PoseCheck};
use super::*;

/// What this tick asks of the arm and the drives, before the limits act on it.
struct Intent {
    reasons: Reason,
    twist: Twist,
    reconfigure: Option<f64>,
    avoid: bool,
    drive_u: (f64, f64),
    arm_mode: ArmMode,
    motion_scale: f64,
    drive_scale: f64,
}

impl Supervisor {
    fn latency_policy(&mut self, now: Time) -> (f64, Option<Duration>) {
        let rtt = self.clock.policy_rtt(now);
        let s = &self.settings;
        let Some(r) = rtt else {
            self.latency_hold = true;
            return (0.0, None);
        };
        let x = r.as_secs_f64();
        if x > s.rtt_hold {
            self.latency_hold = true;
        } else if x < s.rtt_resume {
            self.latency_hold = false;
        }
        let scale = if self.latency_hold {
            0.0
        } else {
            s.rtt_scale(x)
        };
        (scale, rtt)
    }

    fn view_policy(&self) -> (f64, Option<Duration>) {
        let s = &self.settings;
        let age = self.latest.and_then(|c| c.view_age);
        if !s.require_fresh_view {
            return (1.0, age);
        }
        let Some(a) = age else { return (0.0, None) };
        (s.view_scale(a.as_secs_f64()), age)
    }

    fn check_faults(&mut self, now: Time, m: &Measured) {
        let hand_guiding =
            self.state == State::LocalControl && self.local.is_some_and(|l| l.command.hand_guiding);
        let non_finite = m.q.is_some_and(|q| q.iter().any(|v| !v.is_finite()))
            || !m.guidewire_current_a.is_finite()
            || !m.catheter_current_a.is_finite();
        let tracking = !hand_guiding
            && m.q
                .is_some_and(|q| (q - self.q).amax() > self.settings.tracking_fault);
        self.fault_present = m.driver_fault || non_finite || tracking;
        if self.fault_present && self.state != State::EStop && self.state != State::Fault {
            self.release_seen = false;
            self.stop_cause = Reason::FAULT;
            self.v = JointVector::zeros();
            self.guidewire.velocity = 0.0;
            self.catheter.velocity = 0.0;
            self.set_state(now, State::Fault, Reason::FAULT);
        }
    }

    /// The desired twist for the go-to-pose mode: `ẋ = k e` toward the planned pose (position
    /// error, and the rotation that aligns the moment axis; rotation about the moment is free),
    /// limited to the go-to speeds × s. Returns the twist and whether the goal is reached.
    fn goto_twist(&self, index: u8, s: f64) -> (Twist, bool) {
        let Some(target) = self.settings.planned_poses.get(usize::from(index)) else {
            return (Twist::zeros(), false);
        };
        let fk = self.arm.forward(&self.q);
        let p = Point3::from(fk.magnet.translation.vector);
        let axis = fk.magnet.rotation * Vector3::z();
        let e = target.position - p;
        let cross = axis.cross(&target.moment_axis);
        let angle = cross.norm().atan2(axis.dot(&target.moment_axis));
        let w = if cross.norm() > 1e-12 {
            cross / cross.norm() * angle
        } else if angle > 1.0 {
            // Antiparallel: turn about the last joint's axis (the half-turn flip, thesis 4.3.4).
            fk.joint_axes[6].into_inner() * angle
        } else {
            Vector3::zeros()
        };
        let reached = e.norm() < 0.5e-3 && angle < 0.5_f64.to_radians();
        if reached {
            return (Twist::zeros(), true);
        }
        let gain = 2.0; // 1/s: the last millimetres slow down smoothly
        let v = e * gain;
        let v = v
            * (self.settings.goto_linear * s
                / v.norm().max(self.settings.goto_linear * s).max(1e-300));
        let w = w * gain;
        let w = w
            * (self.settings.goto_angular * s
                / w.norm().max(self.settings.goto_angular * s).max(1e-300));
        (Twist::new(v.x, v.y, v.z, w.x, w.y, w.z), false)
    }

    /// Stops that time decides: the holder lost authority, the newest command expired (the
    /// deadman's TTL), the latency policy holds. A Ready system whose commands expired needs a
    /// new release before it may start.
    fn time_transitions(&mut self, now: Time) {
        let ttl_expired = self
            .latest
            .is_none_or(|c| now >= c.received_at + self.settings.command_ttl);
        match self.state {
            State::Teleop => {
                let holder_ok = self
                    .latest
                    .is_some_and(|c| self.authority == Authority::Remote(c.command.session));
                if !holder_ok {
                    self.stop(now, Reason::AUTHORITY_LOST);
                } else if ttl_expired {
                    self.stop(now, Reason::COMMAND_EXPIRED);
                } else if self.latency_hold {
                    self.stop(now, Reason::LATENCY_HOLD);
                }
            }
            State::Ready if ttl_expired => self.release_seen = false,
            _ => {}
        }
    }

    /// What the state and the newest command (remote or local) ask for, scaled by the latency
    /// and view policies' `scale` (remote teleoperation only).
    fn intent(&self, now: Time, scale: f64) -> Intent {
        let mut i = Intent {
            reasons: self.stop_cause,
            twist: Twist::zeros(),
            reconfigure: None,
            avoid: false,
            drive_u: (0.0, 0.0),
            arm_mode: ArmMode::Position,
            motion_scale: 0.0,
            drive_scale: 0.0,
        };
        match self.state {
            State::Teleop => {
                i.reasons = Reason::empty();
                if let Some(c) = self.latest {
                    let cmd = c.command;
                    i.motion_scale = scale;
                    match cmd.mode {
                        ModeRequest::Position => {
                            i.twist = scale_twist(
                                &cmd.twist,
                                scale,
                                self.settings.max_linear,
                                self.settings.max_angular,
                            );
                            i.avoid = cmd.twist.iter().any(|v| *v != 0.0);
                        }
                        ModeRequest::NullSpace => {
                            i.reconfigure =
                                Some(cmd.twist[0] * self.settings.null_space_speed * scale);
                        }
                        ModeRequest::GoToPose(index) => {
                            let (t, reached) = self.goto_twist(index, scale);
                            i.twist = t;
                            if reached {
                                i.reasons |= Reason::GOAL_REACHED;
                            }
                        }
                    }
                    i.drive_u = (cmd.guidewire, cmd.catheter);
                    i.drive_scale = scale;
                }
            }
            State::LocalControl => {
                i.reasons = Reason::LOCAL_CONTROL;
                if let Some(l) = self.local {
                    let fresh = now < l.received_at + self.settings.command_ttl;
                    if l.command.hand_guiding {
                        i.arm_mode = ArmMode::HandGuiding;
                    } else if fresh && l.command.enable {
                        i.twist = scale_twist(
                            &l.command.twist,
                            1.0,
                            self.settings.max_linear,
                            self.settings.max_angular,
                        );
                        i.avoid = l.command.twist.iter().any(|v| *v != 0.0);
                        i.motion_scale = 1.0;
                    }
                    if fresh && l.command.enable {
                        i.drive_u = (l.command.guidewire, l.command.catheter);
                        i.drive_scale = 1.0;
                    }
                }
            }
            State::EStop | State::Fault => i.arm_mode = ArmMode::Brake,
            _ => {}
        }
        i
    }

    /// The arm's step through the limit pipeline (position mode), or holding (brake) or
    /// following the measured joints (hand guiding). Returns the condition number and the pose
    /// check at the new setpoint.
    fn arm_motion(
        &mut self,
        i: &Intent,
        measured: &Measured,
        limits: &mut Limit,
    ) -> (f64, PoseCheck) {
        if i.arm_mode == ArmMode::Position {
            let step = arm_step(
                &self.arm,
                &ArmStepInput {
                    q: self.q,
                    v_prev: self.v,
                    twist: i.twist,
                    reconfigure: i.reconfigure,
                    avoid_limits: i.avoid,
                    scale: i.motion_scale,
                },
                &self.settings,
                &mut self.prev_kernel,
            );
            self.q = step.q;
            self.v = step.v;
            *limits |= step.limits;
            return (step.condition, step.check);
        }
        if i.arm_mode == ArmMode::HandGuiding {
            if let Some(q) = measured.q {
                self.q = q;
            }
        }
        self.v = JointVector::zeros();
        let dec = crate::kinematics::JacobianDecomposition::new(
            self.arm.forward(&self.q).magnet_jacobian(),
        );
        (
            dec.condition_number(),
            check_pose(&self.arm, &self.q, &self.settings),
        )
    }

    /// The guidewire and catheter drives: braked, or stepped through their limits.
    fn drive_motion(&mut self, i: &Intent, measured: &Measured, limits: &mut Limit) {
        if i.arm_mode == ArmMode::Brake {
            self.guidewire.velocity = 0.0;
            self.catheter.velocity = 0.0;
            return;
        }
        drives::drives_step(
            &mut self.guidewire,
            &mut self.catheter,
            &self.settings.guidewire,
            &self.settings.catheter,
            self.settings.catheter_min_lag,
            (
                DriveInput {
                    u: i.drive_u.0,
                    current_a: measured.guidewire_current_a,
                },
                DriveInput {
                    u: i.drive_u.1,
                    current_a: measured.catheter_current_a,
                },
            ),
            i.drive_scale,
            self.settings.period.as_secs_f64(),
            limits,
        );
    }

    /// A controlled stop (category 2) becomes Hold once everything stands still.
    fn settle_stop(&mut self, now: Time) {
        if self.state == State::Stopping
            && self.v.iter().all(|v| *v == 0.0)
            && self.guidewire.velocity == 0.0
            && self.catheter.velocity == 0.0
        {
            let cause = self.stop_cause;
            self.set_state(now, State::Hold, cause);
        }
    }

    /// The onset of a limit worth an event.
    fn limit_events(&mut self, now: Time, limits: Limit) {
        for l in EVENT_LIMITS {
            if limits.contains(l) && !self.previous_limits.contains(l) {
                self.emit(now, EventKind::LimitEngaged(l));
            }
        }
        self.previous_limits = limits;
    }

    /// Every reason in force, for the operator and the staff (MISSION.md: "the operator sees
    /// why").
    fn reasons(&self, base: Reason, latency_scale: f64, view_scale: f64, limits: Limit) -> Reason {
        let mut reasons = base;
        if self.state == State::Teleop {
            if latency_scale < 1.0 {
                reasons |= Reason::LATENCY_SCALED;
            }
            if view_scale == 0.0 {
                reasons |= Reason::STALE_VIEW;
            } else if view_scale < 1.0 {
                reasons |= Reason::VIEW_AGEING;
            }
        }
        if self.latency_hold {
            reasons |= Reason::LATENCY_HOLD;
        }
        if self.clock.offset().is_none() {
            reasons |= Reason::NO_CLOCK_SYNC;
        }
        if matches!(self.state, State::Ready | State::Hold) && !self.release_seen {
            reasons |= Reason::AWAITING_REARM;
        }
        for (limit, reason) in [
            (Limit::SINGULARITY_HALT, Reason::HALT_SINGULARITY),
            (Limit::JOINT_POSITION, Reason::JOINT_BOUND),
            (Limit::KEEP_OUT, Reason::KEEP_OUT),
            (Limit::GUARD, Reason::KEEP_OUT),
            (Limit::FIELD, Reason::FIELD_LIMIT),
            (Limit::DRIVE_FORCE, Reason::DRIVE_FORCE),
        ] {
            if limits.contains(limit) {
                reasons |= reason;
            }
        }
        reasons
    }

    /// One control tick at `now` with this tick's measurements.
    pub fn tick(&mut self, now: Time, measured: &Measured) -> TickOutput {
        self.check_faults(now, measured);
        let (latency_scale, rtt) = self.latency_policy(now);
        let (view_scale, view_age) = self.view_policy();
        self.time_transitions(now);
        let scale = latency_scale * view_scale;
        let intent = self.intent(now, scale);
        let mut limits = Limit::empty();
        let (condition, check) = self.arm_motion(&intent, measured, &mut limits);
        self.drive_motion(&intent, measured, &mut limits);
        self.settle_stop(now);
        self.limit_events(now, limits);
        let reasons = self.reasons(intent.reasons, latency_scale, view_scale, limits);
        let status = Status {
            state: self.state,
            authority: self.authority,
            reasons,
            limits,
            speed_scale: if self.state == State::Teleop {
                scale
            } else {
                0.0
            },
            latency_scale,
            view_scale,
            rtt,
            view_age,
            condition_number: condition,
            clearance_m: check.clearance,
            target_field_t: check.field,
            q: self.q,
            qdot: self.v,
            guidewire: (self.guidewire.position, self.guidewire.velocity),
            catheter: (self.catheter.position, self.catheter.velocity),
            accepted: self.accepted,
            rejected: self.rejected,
        };
        TickOutput {
            setpoint: Setpoint {
                q: self.q,
                qdot: self.v,
                guidewire_velocity: self.guidewire.velocity,
                catheter_velocity: self.catheter.velocity,
                arm_mode: intent.arm_mode,
            },
            status,
        }
    }
}
