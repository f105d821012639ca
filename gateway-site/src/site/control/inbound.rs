//! The control loop's inbound step: everything that arrived since the last tick, in arrival
//! order (zenoh's samples from the bounded queue, the proctors' messages), each through the
//! journal to core's gate and supervisor.

use std::sync::atomic::Ordering;
use std::sync::mpsc::TryRecvError;

use gateway_core::gate::Bytes;
use gateway_core::protocol::wire::SiteToRemote;
use gateway_core::record::journal::{Delivered, Input, Output};
use gateway_core::supervisor::Decision;
use gateway_core::time::Time;

use crate::site::publish::Outbound;
use crate::site::Inbound;

use super::ControlLoop;

impl ControlLoop {
    /// Everything that arrived since the last tick, in arrival order, through the journal.
    pub(super) fn drain_inbound(&mut self) {
        loop {
            let item = match self.wiring.inbound.try_recv() {
                Ok(item) => item,
                Err(TryRecvError::Empty) | Err(TryRecvError::Disconnected) => return,
            };
            match item {
                Inbound::Up(bytes, at) => {
                    let at = self.wiring.clock.at(at);
                    self.envelope(at, bytes);
                }
                Inbound::Hello {
                    session,
                    role,
                    key,
                    down_key,
                    hello,
                    reply,
                } => {
                    let at = self.wiring.clock.now();
                    let input = Input::Admit {
                        at,
                        session,
                        role,
                        key,
                        down_key,
                        hello,
                    };
                    let evicted_before = self.gate.counts().evicted;
                    let out = self.call(input);
                    let answer = match out {
                        Output::Admission(Ok(_)) => {
                            *self.report.sessions.entry(role.common_name()).or_default() += 1;
                            if self.gate.counts().evicted > evicted_before {
                                let detail = format!(
                                    "the session table was full: a session of the certificate with the most open was closed for session {:016x}",
                                    session.0
                                );
                                self.security(at, "session_evicted", detail);
                            }
                            Ok(())
                        }
                        Output::Admission(Err(refusal)) => {
                            let detail = format!("{refusal} (session {:016x})", session.0);
                            self.security(at, refusal.name(), detail);
                            Err(refusal)
                        }
                        _ => Err(gateway_core::gate::Refusal::Malformed),
                    };
                    let _ = reply.try_send(answer);
                }
                Inbound::Alive(session, false) => {
                    let at = self.wiring.clock.now();
                    if let Output::PresenceDeferred = self.call(Input::Close { at, session }) {
                        // Presence is not authenticated: a console whose commands or beats
                        // keep coming is alive whatever its token says (closed once it falls
                        // silent, `Gate::keep_on_presence_loss`).
                        let detail = format!(
                            "session {:016x} lost its presence token but is still heard: kept until it falls silent",
                            session.0
                        );
                        self.security(at, "presence_lost_while_heard", detail);
                    }
                }
                Inbound::Alive(_, true) => {}
                Inbound::Frame { plane, id, at } => {
                    let at = self.wiring.clock.at(at);
                    self.telestration.frame(plane, id, at);
                    self.call(Input::Frame { at, plane, id });
                }
            }
        }
    }

    /// Proctor envelopes, at most [`crate::site::proctor::PER_TICK`] a tick, through the journal (the
    /// gate alone): relayed ones sealed for every console, recorded, and shown in the panel's
    /// log when they are chat.
    pub(super) fn drain_proctor(&mut self) {
        for _ in 0..crate::site::proctor::PER_TICK {
            let Ok((bytes, at)) = self.wiring.proctor.try_recv() else {
                return;
            };
            let at = self.wiring.clock.at(at);
            let out = self.call(Input::Proctor {
                at,
                bytes: Bytes(bytes),
            });
            let Output::Proctor(result) = out else {
                continue;
            };
            match result {
                Ok(None) => self.report.proctor.beats += 1,
                Ok(Some(relayed)) => {
                    self.report.proctor.relayed += 1;
                    if let (Some(panel), gateway_core::proctor::ProctorMsg::Chat { text }) =
                        (&mut self.panel, &relayed.msg)
                    {
                        panel.note(
                            at,
                            format!(
                                "chat from {} {}: {text}",
                                relayed.role.common_name(),
                                relayed.author
                            ),
                        );
                    }
                    if let Some(rec) = &self.wiring.recorder {
                        self.telestration.record(rec, at, &relayed);
                    }
                    self.publish_to_all(
                        SiteToRemote::Proctor(Box::new(relayed)),
                        Outbound::Proctor,
                        Outbound::SignedProctor,
                    );
                }
                Err(e) => {
                    *self.report.proctor.refused.entry(e.name()).or_default() += 1;
                }
            }
        }
    }

    /// One envelope through the gate and, if delivered, the supervisor.
    pub(super) fn envelope(&mut self, at: Time, bytes: Vec<u8>) {
        let len = bytes.len();
        let out = self.call(Input::Envelope {
            at,
            bytes: Bytes(bytes),
        });
        match out {
            Output::Envelope(Ok(Delivered::Command {
                command,
                decision: Decision::Accepted { .. },
            })) => {
                self.last_accept = Some(at);
                self.last_accepted_seq = command.seq;
                self.relay.commands_accepted.fetch_add(1, Ordering::Relaxed);
                let pulse = command
                    .shown_frame
                    .map(|f| gateway_core::fluoro::pulse_of(f.id));
                let newest = &self.relay.newest_shown_pulse;
                if let Some(p) = pulse.filter(|p| *p > newest.load(Ordering::Relaxed)) {
                    // Relaxed: the relay may see the two a pulse apart; it caps the ratio at 1.
                    newest.store(p, Ordering::Relaxed);
                    self.relay.shown_pulses.fetch_add(1, Ordering::Relaxed);
                }
                if self.apply_latency_ms.is_some() {
                    self.pending_sent.push(command.sent_at.0);
                }
            }
            Output::Envelope(Ok(Delivered::ProbeReply { sample: Ok(_), .. })) => {
                self.report.probe_replies.used += 1;
            }
            Output::Envelope(Err(refusal)) => {
                let detail = format!("{len} bytes");
                self.security(at, refusal.name(), detail);
            }
            _ => {}
        }
    }
}
