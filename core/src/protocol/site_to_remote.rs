//! Site → remote messages: the handshake's answer, clock probes and the state for the consoles.

use super::SessionId;
use crate::kinematics::ForwardKinematics;
use crate::supervisor::{Authority, Status};

/// Server side of the session handshake.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Accept {
    /// The session id the site assigned.
    pub session: SessionId,
    /// The stream of what the site signs once for every observer in this run of the site
    /// (random per run, `protocol::signed`): covered by the Accept's signature, so an observer
    /// believes signed messages of this stream only, for this session.
    pub stream: u64,
    /// The site's time when it signed this Accept, ns: covered by the signature, so the
    /// console can tell how old the site's messages are at the least ([`super::site_clock`]).
    pub site_time_ns: u64,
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
    /// This run of the site's key for everything it publishes on `down/**`
    /// ([`crate::secret::RunKey`]), encrypted for this session: AES-256-GCM under a key only
    /// the two ends of this handshake derive, with the transcript's hash as associated data
    /// (`certs::session`), then its tag.
    pub run_key: [u8; RUN_KEY_BOX_LEN],
}

/// Bytes of [`Accept::run_key`]: the 32-byte key and AES-GCM's 16-byte tag.
pub const RUN_KEY_BOX_LEN: usize = 48;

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
    /// The 3D scene for the console.
    Scene(Box<SiteScene>),
    /// Chat or telestration relayed from a console.
    Proctor(Box<crate::proctor::Relayed>),
    /// Who is connected, with roles, authority and link health, for every console (issue #15).
    Roster(Box<Roster>),
}

impl SiteToRemote {
    /// The site's time stamped on the message, ns: when it was built (a state, scene or list),
    /// when the site relayed it (a proctor message), sent it (a probe) or signed it (an
    /// Accept). None for a Reject, which carries none.
    pub fn site_time_ns(&self) -> Option<u64> {
        match self {
            SiteToRemote::Accept(a) => Some(a.site_time_ns),
            SiteToRemote::Reject(_) => None,
            SiteToRemote::Probe(p) => Some(p.t1_ns),
            SiteToRemote::State(s) => Some(s.site_time_ns),
            SiteToRemote::Scene(s) => Some(s.site_time_ns),
            SiteToRemote::Proctor(r) => Some(r.at_ns),
            SiteToRemote::Roster(r) => Some(r.site_time_ns),
        }
    }
}

/// The participants list as the site sends it to every console, a few times a second.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Roster {
    /// Site time, ns.
    pub site_time_ns: u64,
    /// Every open session ([`crate::gate::Gate::roster`]).
    pub participants: Vec<crate::gate::Participant>,
}

impl Roster {
    /// Within the bounds a console accepts: no more entries than the site has sessions, short
    /// names, finite numbers.
    pub fn check(&self) -> Result<(), SceneError> {
        if self.participants.len() > crate::gate::Gate::MAX_SESSIONS {
            return Err(SceneError::TooMany("participants"));
        }
        for p in &self.participants {
            if p.session.len() > 16 {
                return Err(SceneError::TooMany("participant name"));
            }
            if p.rtt_ms.is_some_and(|r| !r.is_finite())
                || p.health.loss_pct.is_some_and(|l| !l.is_finite())
            {
                return Err(SceneError::TooMany("participant figures"));
            }
        }
        Ok(())
    }
}

/// Points of a polyline in a scene: at most 64.
pub const MAX_SCENE_POINTS: usize = 64;

/// Keep-out volumes in a scene: at most 8.
pub const MAX_SCENE_OBSTACLES: usize = 8;

/// Planned poses in a scene: the first 8 of the site's (a scene must fit one sealed message;
/// the console can send the arm to these only).
pub const MAX_SCENE_POSES: usize = 8;

/// A planned pose's name in a scene: at most 32 bytes (longer names are cut at a character).
pub const MAX_POSE_NAME: usize = 32;

/// A planned magnet pose as the console lists and draws it (a ghost magnet): the one the
/// operator's go-to-pose command with the same index moves to.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenePose {
    /// Name shown to the operator.
    pub name: String,
    /// Magnet centre, mm.
    pub center: [f32; 3],
    /// Moment direction (unit).
    pub axis: [f32; 3],
}

/// Where a fluoroscopy plane's image lies at full size, as the site's C-arm geometry says
/// (issue #16): a console's OpenIGTLink server places the frames it shows as the site's own
/// server does. Millimetres, the robot's base frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenePlane {
    /// The detector's width and height in pixels: a frame's full size (the site's adaptation
    /// sends smaller ones, spaced wider).
    pub detector_px: u16,
    /// Millimetres per pixel at the isocentre plane, at full size.
    pub spacing_mm: f32,
    /// Unit directions of the image's columns (i), rows (j) and the beam (k).
    pub directions: [[f32; 3]; 3],
    /// The image's centre (the plane's isocentre), mm.
    pub centre: [f32; 3],
}

impl ScenePlane {
    /// Where a `width` × `height` frame of this plane lies: the spacing scaled by how much
    /// smaller than the detector it is.
    pub fn geometry(&self, width: u16, height: u16) -> crate::igtl::ImageGeometry {
        let full = f32::from(self.detector_px.max(1));
        let scale = |n: u16| self.spacing_mm * full / f32::from(n.max(1));
        crate::igtl::ImageGeometry {
            size: [width, height],
            spacing: [scale(width), scale(height), scale(width)],
            directions: self.directions,
            centre: self.centre,
        }
    }
}

/// A keep-out volume as the console draws it (millimetres, the robot's base frame).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum SceneObstacle {
    /// Axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre, mm.
        center: [f32; 3],
        /// Semi-axes, mm.
        semi_axes: [f32; 3],
    },
    /// Axis-aligned box.
    Box {
        /// Centre, mm.
        center: [f32; 3],
        /// Half extents, mm.
        half_extents: [f32; 3],
    },
    /// Capsule around the segment a–b.
    Capsule {
        /// End, mm.
        a: [f32; 3],
        /// End, mm.
        b: [f32; 3],
        /// Radius, mm.
        radius: f32,
    },
}

/// What the console's 3D view draws, from the site's own models and configuration (its arm, its
/// keep-out volumes, its twin's wire): the console never guesses the site's layout. Millimetres
/// in the robot's base frame; sealed like the state.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteScene {
    /// Site time, ns (which tick it shows).
    pub site_time_ns: u64,
    /// Joint origins, base to wrist, then the flange and the magnet's centre.
    pub arm: Vec<[f32; 3]>,
    /// The magnet's centre, mm.
    pub magnet_center: [f32; 3],
    /// The magnet's moment direction (unit).
    pub magnet_axis: [f32; 3],
    /// The magnet's radius and half height, mm.
    pub magnet_size: [f32; 2],
    /// The field target (the phantom's origin), mm.
    pub target: [f32; 3],
    /// |B| at the target, mT, and the bound, mT.
    pub field_mt: [f32; 2],
    /// Distance from the magnet's centre to the target, mm.
    pub working_distance_mm: f32,
    /// Clearance to the nearest keep-out volume, mm.
    pub clearance_mm: f32,
    /// The keep-out volumes.
    pub obstacles: Vec<SceneObstacle>,
    /// The guidewire along its route, base to the steerable segment's base, mm (empty without a
    /// twin).
    pub wire: Vec<[f32; 3]>,
    /// The steerable segment: its base and its predicted free end under the field (torque and
    /// body force), mm; none without a twin.
    pub tip: Option<[[f32; 3]; 2]>,
    /// The site's planned poses, in its order (index = `ModeRequest::GoToPose`), at most
    /// [`MAX_SCENE_POSES`].
    #[serde(default)]
    pub poses: Vec<ScenePose>,
    /// The fluoroscopy relay's stream (random per run): the only stream whose signed frames a
    /// console shows when they come through the routers (`fluoro::sealed::Binding`); none when
    /// the site has no fluoroscopy.
    #[serde(default)]
    pub fluoro_stream: Option<u64>,
    /// The site's policy for a console's link, as in force (issue #17): a console's pre-flight
    /// judges against it. None from a site that did not publish it.
    #[serde(default)]
    pub policy: Option<crate::supervisor::LinkPolicy>,
    /// The magnet's orientation as a unit quaternion (x, y, z, w), robot base frame: with
    /// `magnet_center`, its full pose (a console's OpenIGTLink TRANSFORM). None from a site
    /// that did not publish it.
    #[serde(default)]
    pub magnet_rotation: Option<[f32; 4]>,
    /// Each fluoroscopy plane's geometry (A, then B), at most 2; empty without fluoroscopy.
    #[serde(default)]
    pub fluoro_planes: Vec<ScenePlane>,
}

/// Why a scene was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneError {
    /// Too many points or volumes.
    #[error("scene: {0} has too many entries")]
    TooMany(&'static str),
    /// A number that is not finite.
    #[error("scene: {0} is not finite")]
    NotFinite(&'static str),
}

impl SiteScene {
    /// Check the bounds and that every number is finite.
    pub fn check(&self) -> Result<(), SceneError> {
        if self.arm.len() > 16 {
            return Err(SceneError::TooMany("arm"));
        }
        if self.wire.len() > MAX_SCENE_POINTS {
            return Err(SceneError::TooMany("wire"));
        }
        if self.obstacles.len() > MAX_SCENE_OBSTACLES {
            return Err(SceneError::TooMany("obstacles"));
        }
        if self.poses.len() > MAX_SCENE_POSES {
            return Err(SceneError::TooMany("poses"));
        }
        if self.poses.iter().any(|p| p.name.len() > MAX_POSE_NAME) {
            return Err(SceneError::TooMany("pose name"));
        }
        if self.fluoro_planes.len() > 2 {
            return Err(SceneError::TooMany("fluoro planes"));
        }
        let finite = |name: &'static str, v: &[f32]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(SceneError::NotFinite(name))
            }
        };
        for p in &self.arm {
            finite("arm", p)?;
        }
        for p in &self.wire {
            finite("wire", p)?;
        }
        for t in self.tip.iter().flatten() {
            finite("tip", t)?;
        }
        for p in &self.poses {
            finite("pose", &p.center)?;
            finite("pose", &p.axis)?;
        }
        for p in &self.fluoro_planes {
            finite("fluoro plane", &[p.spacing_mm])?;
            finite("fluoro plane", &p.centre)?;
            for d in &p.directions {
                finite("fluoro plane", d)?;
            }
        }
        if let Some(q) = &self.magnet_rotation {
            finite("magnet rotation", q)?;
        }
        finite("magnet", &self.magnet_center)?;
        finite("magnet axis", &self.magnet_axis)?;
        finite("magnet size", &self.magnet_size)?;
        finite("target", &self.target)?;
        finite("field", &self.field_mt)?;
        finite("distances", &[self.working_distance_mm, self.clearance_mm])?;
        for o in &self.obstacles {
            match o {
                SceneObstacle::Ellipsoid { center, semi_axes } => {
                    finite("obstacle", center)?;
                    finite("obstacle", semi_axes)?;
                }
                SceneObstacle::Box {
                    center,
                    half_extents,
                } => {
                    finite("obstacle", center)?;
                    finite("obstacle", half_extents)?;
                }
                SceneObstacle::Capsule { a, b, radius } => {
                    finite("obstacle", a)?;
                    finite("obstacle", b)?;
                    finite("obstacle", &[*radius])?;
                }
            }
        }
        Ok(())
    }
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
