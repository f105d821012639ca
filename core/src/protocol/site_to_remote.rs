//! Site → remote messages: the handshake's answer, clock probes and the state for the consoles.

use super::SessionId;
use crate::kinematics::ForwardKinematics;
use crate::supervisor::{Authority, Status};

/// Server side of the session handshake.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Accept {
    /// The session id the site assigned.
    pub session: SessionId,
    /// The client's nonce, echoed.
    pub client_nonce: [u8; 32],
    /// Fresh random nonce.
    pub server_nonce: [u8; 32],
    /// Ephemeral X25519 public key.
    pub ephemeral_public: [u8; 32],
    /// The site's certificate (DER).
    pub certificate: Vec<u8>,
    /// ECDSA P-256 signature over the handshake transcript.
    pub signature: Vec<u8>,
}

/// A probe the site sends for the four-timestamp exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProbeMsg {
    /// Session the probe is for.
    pub session: SessionId,
    /// Probe id.
    pub id: u64,
    /// Site send time, ns.
    pub t1_ns: u64,
}

/// The site's state as published for the console (a summary of the supervisor's `Status`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SiteState {
    /// Publication counter.
    pub seq: u64,
    /// Site time, ns.
    pub site_time_ns: u64,
    /// Supervisor state: its code ([`crate::supervisor::State::code`], the one table).
    pub state: u8,
    /// Authority holder: `None` for staff.
    pub authority: Option<SessionId>,
    /// Reason bits.
    pub reasons: u32,
    /// Limit bits.
    pub limits: u32,
    /// Speed scale applied.
    pub speed_scale: f64,
    /// Latency scale.
    pub latency_scale: f64,
    /// View scale.
    pub view_scale: f64,
    /// Site-measured RTT, ns.
    pub rtt_ns: Option<u64>,
    /// View age at the newest command, ns.
    pub view_age_ns: Option<u64>,
    /// Joint setpoints, rad.
    pub q: [f64; 7],
    /// Magnet centre, m.
    pub magnet_position: [f64; 3],
    /// Magnet moment axis (unit).
    pub magnet_axis: [f64; 3],
    /// Guidewire position and velocity (m, m/s).
    pub guidewire: [f64; 2],
    /// Catheter position and velocity.
    pub catheter: [f64; 2],
    /// |B| at the target, T.
    pub target_field_t: f64,
    /// Clearance, m.
    pub clearance_m: f64,
    /// Condition number.
    pub condition_number: f64,
    /// Highest sequence number the site accepted from the receiving operator.
    pub last_accepted_seq: u64,
    /// Commands accepted.
    pub accepted: u64,
    /// Commands refused by reason (supervisor `Rejection` order).
    pub rejected: [u64; 8],
}

/// Site → remote messages.
#[derive(Debug, Clone, PartialEq)]
pub enum SiteToRemote {
    /// Handshake answer.
    Accept(Accept),
    /// Handshake refused, with a reason for the operator.
    Reject(String),
    /// Clock-sync probe.
    Probe(ProbeMsg),
    /// State for the console.
    State(Box<SiteState>),
}

impl SiteState {
    /// The state message for a tick's [`Status`]: the one mapping from the supervisor's status
    /// to what the consoles see. `fk` is the forward kinematics of the setpoint.
    pub fn from_status(
        seq: u64,
        site_time_ns: u64,
        s: &Status,
        fk: &ForwardKinematics,
        last_accepted_seq: u64,
    ) -> SiteState {
        let axis = fk.magnet.rotation * nalgebra::Vector3::z();
        let p = fk.magnet.translation.vector;
        SiteState {
            seq,
            site_time_ns,
            state: s.state.code(),
            authority: match s.authority {
                Authority::Remote(id) => Some(id),
                Authority::Staff => None,
            },
            reasons: s.reasons.bits(),
            limits: s.limits.bits(),
            speed_scale: s.speed_scale,
            latency_scale: s.latency_scale,
            view_scale: s.view_scale,
            rtt_ns: s
                .rtt
                .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
            view_age_ns: s
                .view_age
                .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
            q: std::array::from_fn(|i| s.q[i]),
            magnet_position: [p.x, p.y, p.z],
            magnet_axis: [axis.x, axis.y, axis.z],
            guidewire: [s.guidewire.0, s.guidewire.1],
            catheter: [s.catheter.0, s.catheter.1],
            target_field_t: s.target_field_t,
            clearance_m: s.clearance_m,
            condition_number: s.condition_number,
            last_accepted_seq,
            accepted: s.accepted,
            rejected: s.rejected.0,
        }
    }
}
