//! Sessions, authority and the staff's actions.

use super::*;

impl Supervisor {
    // ----- sessions and authority -------------------------------------------------------------

    /// Register an authenticated remote session with its role (from its certificate).
    pub fn register_session(&mut self, at: Time, session: SessionId, role: Role) {
        self.sessions.insert(
            session,
            SessionInfo {
                role,
                last_seq: None,
            },
        );
        self.emit(
            at,
            EventKind::Session {
                session,
                open: true,
            },
        );
    }

    /// A remote session ended: an authenticated goodbye, or the session gate closed it (its
    /// presence gone while it was silent, or silent too long: `Gate::keep_on_presence_loss`).
    pub fn close_session(&mut self, at: Time, session: SessionId) {
        if self.sessions.remove(&session).is_none() {
            return;
        }
        self.emit(
            at,
            EventKind::Session {
                session,
                open: false,
            },
        );
        if self.pending == Some(session) {
            self.pending = None;
        }
        if self.authority == Authority::Remote(session) {
            self.set_authority(at, Authority::Staff);
            self.stop(at, Reason::AUTHORITY_LOST);
        }
    }

    /// The remote asks for authority; the answer follows the site's policy. A request never
    /// displaces another console's that is already waiting (first asked, first served): a
    /// console that released to hand over and asks again at once cannot jump the queue.
    pub fn request_authority(&mut self, at: Time, session: SessionId) -> Result<(), ActionError> {
        self.operator(session)?;
        match self.authority {
            Authority::Remote(s) if s == session => return Ok(()),
            Authority::Remote(_) => return Err(ActionError::HeldByOther),
            Authority::Staff => {}
        }
        if self.other_pending(session) {
            return Err(ActionError::OtherPending);
        }
        if self.staff_busy()
            || self.settings.authority_policy == config::AuthorityPolicy::StaffGrant
        {
            self.pending = Some(session);
            return Err(ActionError::Pending);
        }
        self.set_authority(at, Authority::Remote(session));
        Ok(())
    }

    /// An operator console asks for authority on purpose, also while another console holds it
    /// (issue #15, "a proctor who holds an operator certificate can request control"). While
    /// staff hold authority this is [`request_authority`](Self::request_authority); while
    /// another console does, the request waits, shown to everyone, for that console's
    /// [`release_authority`](Self::release_authority) or a staff grant. Nothing moves or stops
    /// because of a request.
    pub fn request_handover(&mut self, at: Time, session: SessionId) -> Result<(), ActionError> {
        self.operator(session)?;
        match self.authority {
            Authority::Remote(s) if s == session => Ok(()),
            Authority::Staff => self.request_authority(at, session),
            Authority::Remote(_) => {
                if self.other_pending(session) {
                    return Err(ActionError::OtherPending);
                }
                if self.pending != Some(session) {
                    self.pending = Some(session);
                    self.emit(at, EventKind::HandoverRequested { session });
                }
                Err(ActionError::Pending)
            }
        }
    }

    /// The holder gives authority up (a handover): motion stops as for any loss of authority,
    /// and authority goes to the console waiting for it if the site's policy grants by itself
    /// and the staff are not busy, else to the staff (who grant it from the panel). Whoever
    /// holds it next re-arms from Hold: nothing resumes from the old holder's deadman.
    pub fn release_authority(&mut self, at: Time, session: SessionId) -> Result<(), ActionError> {
        if self.authority != Authority::Remote(session) {
            return Err(ActionError::NotHolder);
        }
        self.emit(at, EventKind::Released { session });
        self.set_authority(at, Authority::Staff);
        self.stop(at, Reason::AUTHORITY_RELEASED);
        let next = self
            .pending
            .filter(|p| *p != session && self.sessions.contains_key(p));
        if let Some(next) = next {
            if !self.staff_busy()
                && self.settings.authority_policy == config::AuthorityPolicy::AutoGrant
            {
                self.pending = None;
                self.set_authority(at, Authority::Remote(next));
            }
        }
        Ok(())
    }

    /// `session` is open with an operator certificate.
    fn operator(&self, session: SessionId) -> Result<(), ActionError> {
        let info = self
            .sessions
            .get(&session)
            .ok_or(ActionError::UnknownSession)?;
        if info.role != Role::Operator {
            return Err(ActionError::Observer);
        }
        Ok(())
    }

    /// Another open session's request is waiting.
    fn other_pending(&self, session: SessionId) -> bool {
        self.pending
            .is_some_and(|p| p != session && self.sessions.contains_key(&p))
    }

    /// The staff reserved authority (revoke, local control) or a latched stop needs them.
    fn staff_busy(&self) -> bool {
        self.staff_reserved
            || matches!(
                self.state,
                State::LocalControl | State::EStop | State::Fault
            )
    }

    // ----- staff ------------------------------------------------------------------------------

    /// The physical e-stop input (pressed or released).
    pub fn on_estop_input(&mut self, at: Time, pressed: bool) {
        if pressed != self.estop_input {
            self.estop_input = pressed;
            self.emit(at, EventKind::EStopInput(pressed));
        }
        if pressed {
            self.enter_estop(at);
        }
    }

    fn enter_estop(&mut self, at: Time) {
        self.release_seen = false;
        self.stop_cause = Reason::ESTOP;
        self.v = JointVector::zeros();
        self.guidewire.velocity = 0.0;
        self.catheter.velocity = 0.0;
        self.set_state(at, State::EStop, Reason::ESTOP);
    }

    /// A staff action from the on-site panel.
    pub fn on_staff(&mut self, at: Time, action: StaffAction) -> Result<(), ActionError> {
        let result = self.apply_staff(at, action);
        if !matches!(action, StaffAction::Local(_)) {
            self.emit(at, EventKind::Staff { action, result });
        }
        result
    }

    /// A latched stop cleared by staff: disarmed, waiting for their arm.
    fn await_arm(&mut self, at: Time) {
        self.stop_cause = Reason::AWAITING_ARM;
        self.set_state(at, State::Disarmed, Reason::AWAITING_ARM);
    }

    fn apply_staff(&mut self, at: Time, action: StaffAction) -> Result<(), ActionError> {
        use State::*;
        match action {
            StaffAction::EStop => {
                self.enter_estop(at);
                Ok(())
            }
            StaffAction::ResetEStop => match self.state {
                EStop if self.estop_input => Err(ActionError::EStopInputActive),
                EStop => {
                    self.await_arm(at);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Arm => match self.state {
                Disarmed if self.estop_input => Err(ActionError::EStopInputActive),
                Disarmed => {
                    self.release_seen = false;
                    self.stop_cause = Reason::empty();
                    self.set_state(at, Ready, Reason::empty());
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Hold => match self.state {
                Teleop | LocalControl | Ready => {
                    self.stop(at, Reason::STAFF_HOLD);
                    Ok(())
                }
                Stopping | Hold => {
                    self.stop_cause |= Reason::STAFF_HOLD;
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::TakeLocal => match self.state {
                Ready | Teleop | Stopping | Hold => {
                    self.set_authority(at, Authority::Staff);
                    self.staff_reserved = true;
                    self.local = None;
                    self.release_seen = false;
                    self.set_state(at, LocalControl, Reason::LOCAL_CONTROL);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::GrantRemote => {
                let operators: Vec<SessionId> = self
                    .sessions
                    .iter()
                    .filter(|(_, i)| i.role == Role::Operator)
                    .map(|(s, _)| *s)
                    .collect();
                let target = match self.pending {
                    Some(p) if self.sessions.contains_key(&p) => p,
                    _ if operators.len() == 1 => operators[0],
                    _ => return Err(ActionError::NoOperator),
                };
                if matches!(self.state, EStop | Fault) {
                    return Err(ActionError::WrongState(self.state));
                }
                self.pending = None;
                self.staff_reserved = false;
                let from_other = matches!(self.authority, Authority::Remote(s) if s != target);
                self.set_authority(at, Authority::Remote(target));
                if from_other {
                    // Granted away from another console: its motion stops now, not a tick
                    // later, and the new holder re-arms.
                    self.stop(at, Reason::AUTHORITY_LOST);
                }
                if self.state == LocalControl {
                    // Hand back: stop local motion; the remote re-arms from Hold.
                    self.stop(at, Reason::AWAITING_REARM);
                }
                Ok(())
            }
            StaffAction::RevokeRemote => {
                if let Authority::Remote(_) = self.authority {
                    self.set_authority(at, Authority::Staff);
                    self.stop(at, Reason::AUTHORITY_LOST);
                }
                self.pending = None;
                self.staff_reserved = true;
                Ok(())
            }
            StaffAction::ClearFault => match self.state {
                Fault if self.fault_present => Err(ActionError::FaultPresent),
                Fault => {
                    self.await_arm(at);
                    Ok(())
                }
                s => Err(ActionError::WrongState(s)),
            },
            StaffAction::Local(command) => {
                let finite = command
                    .twist
                    .iter()
                    .all(|v| v.is_finite() && v.abs() <= 1.0)
                    && command.guidewire.is_finite()
                    && command.guidewire.abs() <= 1.0
                    && command.catheter.is_finite()
                    && command.catheter.abs() <= 1.0;
                if !finite {
                    return Err(ActionError::InvalidValue);
                }
                if self.state != LocalControl {
                    return Err(ActionError::WrongState(self.state));
                }
                self.local = Some(LocalInput {
                    command,
                    received_at: at,
                });
                Ok(())
            }
        }
    }
}
