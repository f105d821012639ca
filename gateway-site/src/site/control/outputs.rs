//! The control loop's outward steps after the tick: what is observed (state changes, stops,
//! events), recorded, published to the consoles, fed to OpenIGTLink and shown on the panel.

use std::sync::atomic::Ordering;
use std::time::Instant;

use gateway_core::protocol::wire::{Roster, SiteState, SiteToRemote};
use gateway_core::record::journal::{Input, Output};
use gateway_core::record::topics;
use gateway_core::supervisor::{EventKind, State, TickOutput};
use gateway_core::time::Time;

use crate::site::publish::Outbound;
use crate::site::records;
use crate::site::StopRecord;

use super::ControlLoop;

impl ControlLoop {
    /// State changes, stops and the supervisor's events: into the report, the log and the
    /// recording.
    pub(super) fn observe(&mut self, now: Time, out: &TickOutput) {
        let prev_tick_time = std::mem::replace(&mut self.last_tick_time, now);
        let state = out.status.state;
        if state != self.prev_state {
            if self.report.states.last() != Some(&state.name()) {
                self.report.states.push(state.name());
            }
            if self.prev_state == State::Teleop && matches!(state, State::Stopping | State::Hold) {
                let since = self
                    .last_accept
                    .map_or(f64::NAN, |t| now.saturating_since(t).as_secs_f64() * 1e3);
                let tick_ms = now.saturating_since(prev_tick_time).as_secs_f64() * 1e3;
                self.wiring.publisher.log(format!(
                    "site: stop after last command {since:.2} ms (this tick came {tick_ms:.2} ms after the previous)"
                ));
                self.report.stops.push(StopRecord {
                    at_s: now.as_secs_f64(),
                    cause: out.status.reasons.names(),
                    since_last_command_ms: since,
                });
            }
            self.prev_state = state;
        }
        while let Some(ev) = self.sup.poll_event() {
            if let Some(rec) = &self.wiring.recorder {
                records::event(rec, &ev);
            }
            if let Some(panel) = &mut self.panel {
                panel.event(&ev);
            }
            if let EventKind::StateChanged { from, to, reason } = ev.kind {
                self.wiring.publisher.log(format!(
                    "site: {} → {} ({})",
                    from.name(),
                    to.name(),
                    reason.names().join(",")
                ));
            }
        }
    }

    /// Poses at their rate; the recorder's health (a stopped recording is told at once).
    pub(super) fn record_extras(&mut self, now: Time, q: &gateway_core::kinematics::JointVector) {
        let Some(rec) = &self.wiring.recorder else {
            return;
        };
        if Instant::now() >= self.next_pose {
            self.next_pose += self.pose_every;
            rec.record_bulk(
                topics::TF,
                now,
                records::poses(rec.log_time(now), &self.arm, q),
            );
        }
        if !self.recorder_failed && rec.health().failed.load(Ordering::Relaxed) {
            self.recorder_failed = true;
            let why: String = rec
                .health()
                .error
                .lock()
                .ok()
                .and_then(|e| e.clone())
                .unwrap_or_default();
            self.wiring.publisher.log(format!(
                "site: RECORDING STOPPED ({why}); control continues, tell staff"
            ));
            self.recorder_error = Some(why);
        }
    }

    /// `msg` for every console: signed once for every observer (the signing is the publishing
    /// thread's) as `signed`, and sealed for every other open session as `sealed`: each console
    /// checks it came from this site (`protocol::signed`, `wire::seal`).
    pub(super) fn publish_to_all(&mut self, msg: SiteToRemote, sealed: Outbound, signed: Outbound) {
        let body = gateway_core::protocol::signed::body(self.signed_stream, &msg);
        self.wiring.publisher.send(signed, body);
        let bytes = self
            .gate
            .seal_for_all_but_observers(&msg, &mut self.wiring.sealer);
        self.wiring.publisher.send(sealed, bytes);
    }

    /// The state for the consoles at its rate; the status line at its.
    pub(super) fn publish(
        &mut self,
        now: Time,
        out: &TickOutput,
        fk: &gateway_core::kinematics::ForwardKinematics,
    ) {
        if self.report.ticks.is_multiple_of(self.state_every) {
            self.state_seq += 1;
            let state = SiteState::from_status(
                self.state_seq,
                now.as_nanos(),
                &out.status,
                fk,
                self.last_accepted_seq,
            );
            self.publish_to_all(
                SiteToRemote::State(Box::new(state)),
                Outbound::State,
                Outbound::SignedState,
            );
        }
        if self.report.ticks.is_multiple_of(self.scene_every) {
            let wire = self.relay.wire.try_lock().ok().and_then(|w| w.clone());
            let field = (out.status.target_field_t, out.status.clearance_m);
            let scene = crate::site::scene::build(
                now,
                field,
                fk,
                self.sup.settings(),
                wire,
                (self.relay.stream, &self.relay.planes),
            );
            self.publish_to_all(
                SiteToRemote::Scene(Box::new(scene)),
                Outbound::Scene,
                Outbound::SignedScene,
            );
        }
        if self.roster_cadence.due(
            self.report.ticks,
            out.status.authority,
            self.sup.pending_request(),
            self.gate.len(),
        ) {
            self.roster = self.gate.roster(
                now,
                out.status.authority,
                self.sup.pending_request(),
                out.status.rtt,
            );
            let roster = Roster {
                site_time_ns: now.as_nanos(),
                participants: self.roster.clone(),
            };
            self.publish_to_all(
                SiteToRemote::Roster(Box::new(roster)),
                Outbound::Roster,
                Outbound::SignedRoster,
            );
        }
        let Some(every) = self.status_every else {
            return;
        };
        if Instant::now() < self.next_status {
            return;
        }
        self.next_status += every;
        self.wiring
            .publisher
            .log(crate::site::report::status_line(&out.status));
    }

    /// The magnet's pose, the predicted tip and the state for the OpenIGTLink server, at its
    /// rate (millimetres, robot base frame).
    pub(super) fn feed_igtl(
        &mut self,
        out: &TickOutput,
        fk: &gateway_core::kinematics::ForwardKinematics,
    ) {
        let Some(feed) = &self.wiring.igtl else {
            return;
        };
        if !self.report.ticks.is_multiple_of(self.igtl_every) {
            return;
        }
        let q = fk.magnet.rotation.coords;
        let tip = self
            .relay
            .wire
            .try_lock()
            .ok()
            .and_then(|w| w.as_ref().and_then(|w| w.tip))
            .map(|[base, end]| gateway_core::igtl::tip_rows(base.coords * 1e3, end.coords * 1e3));
        let (status, state) = gateway_core::igtl::status_of(out.status.state, out.status.reasons);
        feed.on_pose(gateway_link::igtl::Pose {
            unix_ns: certs::identity::unix_now_ms().max(0) as u64 * 1_000_000,
            magnet: gateway_core::igtl::pose_rows(
                &fk.magnet.rotation,
                fk.magnet.translation.vector * 1e3,
            ),
            magnet_quaternion: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
            tip,
            status,
            state,
            reasons: gateway_core::panel::reason_words(out.status.reasons).join("; "),
        });
    }

    /// The panel page's alarms and state, after the tick.
    /// At the panel page's rate: the alarms judged through the journal from this tick, then
    /// the page's state.
    pub(super) fn update_panel(&mut self, now: Time, out: &TickOutput) {
        let Some(panel) = &self.panel else {
            return;
        };
        if !panel.due(self.report.ticks) {
            return;
        }
        let stopped = self
            .recorder_failed
            .then(|| self.recorder_error.clone().unwrap_or_default());
        let facts = panel.facts(&out.status, stopped);
        let changes = match self.call(Input::Alarms { at: now, facts }) {
            Output::Alarms(Some(changes)) => changes,
            _ => Vec::new(),
        };
        let rec = self.wiring.recorder.as_ref();
        if let Some(panel) = &mut self.panel {
            panel.alarm_changes(now, &changes, rec);
            panel.publish(
                now,
                &out.status,
                &self.roster,
                self.estop_input,
                &self.alarms,
                rec,
            );
        }
    }
}
