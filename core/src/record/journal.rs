//! The site's journal: every call into the session gate and the supervisor as a value, with what
//! it returned.
//!
//! The site never calls the gate or the supervisor directly; it builds an [`Input`] and calls
//! [`apply`], then records the input with the [`Output`]. Envelopes are journaled as the raw bytes
//! that arrived ([`Input::Envelope`]) and admissions with the session key
//! ([`Input::Admit`]), so a replay re-checks every tag and re-derives every refusal too. A recording therefore holds everything the supervisor
//! saw, in the order it saw it, so [`replay`](crate::record::journal::Replay) can feed the same
//! inputs to a fresh supervisor and compare every output bit for bit: the supervisor is
//! deterministic (no clock, no randomness), so any difference is a divergence worth reporting
//! (a changed build, a changed configuration, or an altered recording).

use serde::{Deserialize, Serialize};

use crate::gate::{Bytes, CertRole, Gate, HelloStamp, Refusal, SessionKey};
use crate::latency::{LinkSample, Probe, ProbeReply, ReplyError};
use crate::panel::{AlarmChange, AlarmFacts, AlarmKind, Alarms};
use crate::protocol::remote_to_site::TeleopCommand;
use crate::protocol::wire::RemoteBody;
use crate::protocol::SessionId;
use crate::supervisor::TickOutput;
use crate::supervisor::{ActionError, Decision, Measured, Role, StaffAction, Supervisor};
use crate::time::Time;

/// One call into the supervisor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Input {
    /// A handshake verified a certificate and derived a session key: the gate admits or refuses
    /// the session (`Gate::admit`, then `register_session`).
    Admit {
        /// When.
        at: Time,
        /// The session id the site assigned.
        session: SessionId,
        /// The role the verified certificate carries.
        role: CertRole,
        /// The session's HMAC key (remote → site).
        key: SessionKey,
        /// The site → remote key the site seals state and probes with (absent from recordings
        /// made before it existed; a replay never seals).
        #[serde(default = "SessionKey::unrecorded")]
        down_key: SessionKey,
        /// The Hello's digest and times (freshness and replay, `gate::freshness`).
        hello: HelloStamp,
    },
    /// An envelope arrived on the command key, as raw bytes (`Gate::open`, then the call its
    /// body asks for).
    Envelope {
        /// Arrival time.
        at: Time,
        /// The bytes as they arrived.
        bytes: Bytes,
    },
    /// An envelope that arrived on the proctor key (`Gate::open_proctor`): the gate alone, never
    /// the supervisor.
    Proctor {
        /// Arrival time.
        at: Time,
        /// The bytes as they arrived.
        bytes: Bytes,
    },
    /// A remote session was established (`register_session`).
    Session {
        /// When.
        at: Time,
        /// The session.
        session: SessionId,
        /// Its role.
        role: Role,
    },
    /// A session's presence vanished (closed at once, or kept while it is still heard:
    /// `Gate::keep_on_presence_loss`).
    Close {
        /// When.
        at: Time,
        /// The session.
        session: SessionId,
    },
    /// A session asked for authority (`request_authority`).
    RequestAuthority {
        /// When.
        at: Time,
        /// The session.
        session: SessionId,
    },
    /// A teleoperation command arrived (`on_command`).
    Command {
        /// Arrival time.
        at: Time,
        /// The command as decoded.
        command: TeleopCommand,
    },
    /// A probe reply arrived (`on_probe_reply`), in the first stage's form, which did not say
    /// from whom (the shell had checked it): replayed as from the probed session.
    ProbeReply {
        /// Arrival time.
        at: Time,
        /// The reply.
        reply: ProbeReply,
    },
    /// A staff action from the panel (`on_staff`).
    Staff {
        /// When.
        at: Time,
        /// The action.
        action: StaffAction,
    },
    /// A fluoroscopy frame was captured (`on_frame_captured`).
    Frame {
        /// Capture time.
        at: Time,
        /// Plane (0 = A, 1 = B).
        plane: u8,
        /// Frame id.
        id: u64,
    },
    /// The staff panel's alarms judged after a tick, at the panel's rate (`Alarms::update`):
    /// the site's own facts (the recording, the certificate) with the tick's authority and
    /// reasons, which a replay checks against the tick it replayed (issue #15).
    Alarms {
        /// When.
        at: Time,
        /// The facts.
        facts: AlarmFacts,
    },
    /// Staff acknowledged an alarm on the panel page (`Alarms::acknowledge`).
    Acknowledge {
        /// When.
        at: Time,
        /// Which alarm.
        kind: AlarmKind,
    },
    /// Staff paused or resumed the x-ray on the panel page. Nothing in the gate or the
    /// supervisor takes it (the relay stops capturing, and the stale view follows from the
    /// frames): journaled so that the recording holds every staff input in order.
    XRay {
        /// When.
        at: Time,
        /// X-ray on.
        on: bool,
    },
    /// One control tick: the e-stop input, the tick itself and the probe poll, in that order.
    Tick {
        /// Tick time.
        at: Time,
        /// The physical e-stop input.
        estop_pressed: bool,
        /// What the drivers measured.
        measured: Measured,
    },
}

/// What the supervisor returned for an [`Input`].
// The tick variant is the large one and also the common one (every control tick): boxing it
// would add an allocation per tick to make the rare variants smaller.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Output {
    /// The gate's answer to a handshake: the session's role, or why it was refused.
    Admission(Result<Role, Refusal>),
    /// What became of an envelope: refused by the gate, or delivered and what the supervisor
    /// returned.
    Envelope(Result<Delivered, Refusal>),
    /// A proctor message to relay, or why it was refused.
    Proctor(Result<Option<crate::proctor::Relayed>, crate::proctor::ProctorRefusal>),
    /// Nothing to return (`register_session`, a session closed, `on_frame_captured`).
    Done,
    /// A presence loss was not acted on: the session is still heard
    /// (`Gate::keep_on_presence_loss`; closed once it falls silent).
    PresenceDeferred,
    /// The decision on a command.
    Decision(Decision),
    /// The outcome of a staff action or authority request.
    Action(Result<(), ActionError>),
    /// The outcome of a probe reply.
    Sample(Result<LinkSample, ReplyError>),
    /// What became of the alarms: raised, acknowledged, cleared. None: an acknowledgement of
    /// an alarm that is not shown (or already acknowledged).
    Alarms(Option<Vec<AlarmChange>>),
    /// The tick's setpoint and status, and the probe to send, if any.
    Tick {
        /// Setpoint and status.
        output: TickOutput,
        /// A probe to send now.
        probe: Option<Probe>,
        /// The session the probe goes to (the gate's routing).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        probe_to: Option<SessionId>,
    },
}

/// An envelope the gate delivered, with the supervisor's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Delivered {
    /// A teleoperation command and the decision on it.
    Command {
        /// The command as decoded.
        command: TeleopCommand,
        /// The decision.
        decision: Decision,
    },
    /// A probe reply and the link sample it gave.
    ProbeReply {
        /// The reply.
        reply: ProbeReply,
        /// The outcome.
        sample: Result<LinkSample, ReplyError>,
    },
    /// A request for authority.
    RequestAuthority {
        /// The session.
        session: SessionId,
        /// The outcome.
        result: Result<(), ActionError>,
    },
    /// A handover request (issue #15).
    RequestHandover {
        /// The session.
        session: SessionId,
        /// The outcome.
        result: Result<(), ActionError>,
    },
    /// The holder released authority.
    ReleaseAuthority {
        /// The session.
        session: SessionId,
        /// The outcome.
        result: Result<(), ActionError>,
    },
    /// The remote said goodbye; its session is closed.
    Goodbye {
        /// The session.
        session: SessionId,
    },
}

impl Input {
    /// The input's time.
    pub fn at(&self) -> Time {
        match self {
            Input::Admit { at, .. }
            | Input::Envelope { at, .. }
            | Input::Proctor { at, .. }
            | Input::Session { at, .. }
            | Input::Close { at, .. }
            | Input::RequestAuthority { at, .. }
            | Input::Command { at, .. }
            | Input::ProbeReply { at, .. }
            | Input::Staff { at, .. }
            | Input::Frame { at, .. }
            | Input::Alarms { at, .. }
            | Input::Acknowledge { at, .. }
            | Input::XRay { at, .. }
            | Input::Tick { at, .. } => *at,
        }
    }

    /// The recording channel this input goes to (see `docs/recording.md`); an envelope's
    /// depends on what became of it ([`Entry::topic`]).
    pub fn topic(&self) -> &'static str {
        use super::topics;
        match self {
            Input::Envelope { .. } => topics::SITE_GATE,
            Input::Proctor { .. } => topics::SITE_PROCTOR,
            Input::Admit { .. }
            | Input::Session { .. }
            | Input::Close { .. }
            | Input::RequestAuthority { .. } => topics::SITE_SESSION,
            Input::Command { .. } => topics::SITE_COMMAND,
            Input::ProbeReply { .. } => topics::SITE_LATENCY,
            Input::Staff { .. }
            | Input::Alarms { .. }
            | Input::Acknowledge { .. }
            | Input::XRay { .. } => topics::SITE_STAFF,
            Input::Frame { .. } => topics::SITE_FRAME,
            Input::Tick { .. } => topics::SITE_TICK,
        }
    }
}

/// One journal entry as recorded: the input and the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// The call.
    pub input: Input,
    /// What it returned.
    pub output: Output,
}

impl Entry {
    /// The recording channel of this entry: commands on `/site/command`, probe replies on
    /// `/site/latency`, authority and goodbye on `/site/session`, refused envelopes on
    /// `/site/gate`; other inputs by their kind.
    pub fn topic(&self) -> &'static str {
        use super::topics;
        match (&self.input, &self.output) {
            (Input::Envelope { .. }, Output::Envelope(Ok(d))) => match d {
                Delivered::Command { .. } => topics::SITE_COMMAND,
                Delivered::ProbeReply { .. } => topics::SITE_LATENCY,
                Delivered::RequestAuthority { .. }
                | Delivered::RequestHandover { .. }
                | Delivered::ReleaseAuthority { .. }
                | Delivered::Goodbye { .. } => topics::SITE_SESSION,
            },
            (input, _) => input.topic(),
        }
    }
}

/// Make the call `input` describes, through the gate, the supervisor and the staff panel's
/// alarms.
pub fn apply(gate: &mut Gate, sup: &mut Supervisor, alarms: &mut Alarms, input: &Input) -> Output {
    match input {
        Input::Alarms { at, facts } => {
            Output::Alarms(Some(alarms.update(*at, &facts.conditions())))
        }
        Input::Acknowledge { kind, .. } => Output::Alarms(alarms.acknowledge(*kind)),
        Input::XRay { .. } => Output::Done,
        Input::Admit {
            at,
            session,
            role,
            key,
            down_key,
            hello,
        } => {
            // The authority holder and the pending request keep their places whatever the
            // table's fair share asks (Gate::admit_protecting).
            let protect: Vec<SessionId> = match sup.authority() {
                crate::supervisor::Authority::Remote(s) => Some(s),
                _ => None,
            }
            .into_iter()
            .chain(sup.pending_request())
            .collect();
            let admitted =
                gate.admit_protecting(*at, *session, *role, (key, down_key), hello, &protect);
            if let Ok((role, evicted)) = admitted {
                if let Some(evicted) = evicted {
                    sup.close_session(*at, evicted);
                }
                sup.register_session(*at, *session, role);
            }
            Output::Admission(admitted.map(|(role, _)| role))
        }
        Input::Proctor { at, bytes } => Output::Proctor(gate.open_proctor(*at, &bytes.0)),
        Input::Envelope { at, bytes } => Output::Envelope(
            gate.open(*at, &bytes.0)
                .and_then(|a| deliver(sup, *at, a.session, a.body)),
        ),
        Input::Session { at, session, role } => {
            sup.register_session(*at, *session, *role);
            Output::Done
        }
        Input::Close { at, session } => {
            // Presence is a hint: a session the gate still hears stays open, whoever's token
            // went (`Gate::keep_on_presence_loss`), the authority holder's among them while its
            // commands come.
            if gate.keep_on_presence_loss(*at, *session) {
                Output::PresenceDeferred
            } else {
                gate.close(*session);
                sup.close_session(*at, *session);
                Output::Done
            }
        }
        Input::RequestAuthority { at, session } => {
            Output::Action(sup.request_authority(*at, *session))
        }
        Input::Command { at, command } => Output::Decision(sup.on_command(*at, command)),
        Input::ProbeReply { at, reply } => {
            let from = sup.probe_peer().unwrap_or(SessionId(0));
            Output::Sample(sup.on_probe_reply(*at, from, reply))
        }
        Input::Staff { at, action } => Output::Action(sup.on_staff(*at, *action)),
        Input::Frame { at, plane, id } => {
            sup.on_frame_captured(*plane, *id, *at);
            Output::Done
        }
        Input::Tick {
            at,
            estop_pressed,
            measured,
        } => {
            let (output, probe) = tick(gate, sup, *at, *estop_pressed, measured);
            let probe_to = probe.and(sup.probe_peer());
            Output::Tick {
                output,
                probe,
                probe_to,
            }
        }
    }
}

/// The supervisor call a delivered envelope's body asks for. A proctor message on the command
/// key is refused: it never reaches the supervisor.
fn deliver(
    sup: &mut Supervisor,
    at: Time,
    session: SessionId,
    body: RemoteBody,
) -> Result<Delivered, Refusal> {
    Ok(match body {
        RemoteBody::Command(command) => Delivered::Command {
            decision: sup.on_command(at, &command),
            command,
        },
        RemoteBody::ProbeReply { id, t2, t3 } => {
            let reply = ProbeReply { id, t2, t3 };
            Delivered::ProbeReply {
                sample: sup.on_probe_reply(at, session, &reply),
                reply,
            }
        }
        RemoteBody::RequestAuthority => Delivered::RequestAuthority {
            session,
            result: sup.request_authority(at, session),
        },
        RemoteBody::RequestHandover => Delivered::RequestHandover {
            session,
            result: sup.request_handover(at, session),
        },
        RemoteBody::ReleaseAuthority => Delivered::ReleaseAuthority {
            session,
            result: sup.release_authority(at, session),
        },
        RemoteBody::Goodbye => {
            sup.close_session(at, session);
            Delivered::Goodbye { session }
        }
        RemoteBody::Proctor(_) | RemoteBody::Beat { .. } => return Err(Refusal::WrongKey),
    })
}

/// The calls of one [`Input::Tick`], returning its parts (for the control loop, which needs them
/// typed).
pub fn tick(
    gate: &mut Gate,
    sup: &mut Supervisor,
    at: Time,
    estop_pressed: bool,
    measured: &Measured,
) -> (TickOutput, Option<Probe>) {
    sup.on_estop_input(at, estop_pressed);
    for session in gate
        .close_never_heard(at)
        .into_iter()
        .chain(gate.close_long_silent(at))
        .chain(gate.close_absent(at))
    {
        sup.close_session(at, session);
    }
    let output = sup.tick(at, measured);
    let probe = sup.poll_probe(at);
    (output, probe)
}

pub use super::replay::{event_value, Divergence, Replay, ReplayReport};
