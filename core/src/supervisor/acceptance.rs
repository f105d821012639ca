//! Clock probes, captured frames and the acceptance of teleoperation commands.

use super::*;

impl Supervisor {
    // ----- clock and frames -------------------------------------------------------------------

    /// A probe to send to [`Supervisor::probe_peer`], when one is due. Only the session that
    /// holds authority is probed (its clock is the one its commands are judged by); while the
    /// staff hold authority nobody is.
    pub fn poll_probe(&mut self, now: Time) -> Option<Probe> {
        self.clock.poll_probe(now)
    }

    /// The session the clock probes go to: the authority holder, or none.
    pub fn probe_peer(&self) -> Option<SessionId> {
        self.clock.peer()
    }

    /// Session `from`'s (authenticated) reply to a probe. Only the probed session's replies
    /// count ([`ReplyError::WrongPeer`] otherwise, which changes nothing).
    pub fn on_probe_reply(
        &mut self,
        now: Time,
        from: SessionId,
        reply: &ProbeReply,
    ) -> Result<LinkSample, ReplyError> {
        let steps = self.clock.steps_detected;
        let result = self.clock.on_reply(now, from, reply);
        if self.clock.steps_detected != steps {
            self.emit(now, EventKind::ClockStep);
        }
        result
    }

    /// The site captured (and will relay) a fluoroscopy frame.
    pub fn on_frame_captured(&mut self, plane: u8, id: u64, captured_at: Time) {
        if self.frames.len() >= FRAME_LOG {
            self.frames.pop_front();
        }
        self.frames.push_back((plane, id, captured_at));
    }

    // ----- commands ---------------------------------------------------------------------------

    fn reject(&mut self, r: Rejection) -> Decision {
        self.rejected.0[r.index()] += 1;
        Decision::Rejected(r)
    }

    fn valid_values(&self, c: &TeleopCommand) -> bool {
        let unit = |v: f64| v.is_finite() && v.abs() <= 1.0;
        let mode_ok = match c.mode {
            ModeRequest::GoToPose(i) => usize::from(i) < self.settings.planned_poses.len(),
            _ => true,
        };
        c.twist.iter().all(|v| unit(*v)) && unit(c.guidewire) && unit(c.catheter) && mode_ok
    }

    /// A teleoperation command arrived at `now`. Returns the decision, which the caller records.
    pub fn on_command(&mut self, now: Time, c: &TeleopCommand) -> Decision {
        let Some(info) = self.sessions.get(&c.session).copied() else {
            return self.reject(Rejection::WrongSession);
        };
        if !self.valid_values(c) {
            return self.reject(Rejection::InvalidValue);
        }
        match info.last_seq {
            Some(last) if c.seq == last => return self.reject(Rejection::Duplicate),
            Some(last) if c.seq < last => return self.reject(Rejection::OutOfOrder),
            _ => {}
        }
        if self.authority != Authority::Remote(c.session) {
            // Refused for authority before any clock check: the clock is the holder's, and a
            // command from anyone else is not judged by it. The sequence number is consumed, so
            // the command cannot be replayed after a grant.
            if let Some(s) = self.sessions.get_mut(&c.session) {
                s.last_seq = Some(c.seq);
            }
            return self.reject(Rejection::NoAuthority);
        }
        let Some((_, error_bound)) = self.clock.offset() else {
            return self.reject(Rejection::NoClockSync);
        };
        let Some(sent_site) = self.clock.to_site(c.sent_at) else {
            return self.reject(Rejection::NoClockSync);
        };
        let age_ns = now.as_nanos() as i128 - sent_site;
        if age_ns > duration_nanos(self.settings.command_max_age) as i128 {
            return self.reject(Rejection::TooOld);
        }
        let tolerance = duration_nanos(self.settings.future_tolerance + error_bound) as i128;
        if age_ns < -tolerance {
            return self.reject(Rejection::FromFuture);
        }
        // From here the sequence number is consumed.
        if let Some(s) = self.sessions.get_mut(&c.session) {
            s.last_seq = Some(c.seq);
        }
        let age = Duration::from_nanos(age_ns.max(0) as u64);
        let view_age = c.shown_frame.and_then(|f| {
            self.frames
                .iter()
                .rev()
                .find(|(plane, id, _)| *plane == f.plane && *id == f.id)
                .map(|(_, _, captured)| {
                    let sent = sent_site.clamp(0, u64::MAX as i128) as u64;
                    Time::from_nanos(sent).saturating_since(*captured)
                })
        });
        self.accepted += 1;
        self.latest = Some(Accepted {
            command: *c,
            received_at: now,
            view_age,
        });
        self.on_accepted(now, c);
        Decision::Accepted { age }
    }

    fn link_ok(&self, now: Time) -> bool {
        !self.latency_hold && self.clock.policy_rtt(now).is_some()
    }

    fn on_accepted(&mut self, now: Time, c: &TeleopCommand) {
        if !c.deadman {
            self.release_seen = true;
        }
        match self.state {
            State::Hold if !c.deadman && self.link_ok(now) => {
                self.stop_cause = Reason::empty();
                self.set_state(now, State::Ready, Reason::empty());
            }
            State::Ready if c.deadman && self.release_seen && self.link_ok(now) => {
                self.set_state(now, State::Teleop, Reason::empty());
            }
            State::Teleop if !c.deadman => self.stop(now, Reason::DEADMAN_RELEASED),
            _ => {}
        }
    }
}
