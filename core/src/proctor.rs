//! Teleproctoring (issue #15): chat and telestration between the consoles, relayed and
//! recorded by the site.
//!
//! A console (operator or observer) sends a [`ProctorMsg`] in an authenticated envelope on its
//! own key (`keys::SiteKeys::proctor_up`), never on the command key; the site's gate checks the tag, the
//! body ([`ProctorMsg::check`]), who may do what ([`ProctorMsg::allowed_for`]) and the
//! sender's rate ([`Bucket`]), and returns a [`Relayed`] message that the site seals for every
//! console and records. Nothing here reaches the supervisor: no proctor message can move
//! anything (the journal's `Input::Proctor` goes to the gate alone).
//!
//! Limits, per message: chat at most [`MAX_CHAT_CHARS`] characters; strokes at most
//! [`MAX_STROKE_POINTS`] points, each in the image's normalized coordinates `[0, 1]²`; the JSON
//! at most [`MAX_PROCTOR_MESSAGE`] bytes. Per sender: [`RATE_PER_S`] messages a second with
//! bursts of [`BURST`].

use serde::{Deserialize, Serialize};

use crate::gate::CertRole;
use crate::time::Time;

/// The largest proctor message on the wire: 3072 bytes of JSON (a stroke of 128 points is
/// about 2.5 kB), so a relayed one (with its author) fits the site's 4096-byte seal.
pub const MAX_PROCTOR_MESSAGE: usize = 3072;

/// The longest chat message: 500 characters (a few sentences; chat in teleproctoring products
/// is short remarks while the case goes on).
pub const MAX_CHAT_CHARS: usize = 500;

/// Points in one stroke, at most: 128 (the page thins a freehand line to this).
pub const MAX_STROKE_POINTS: usize = 128;

/// Messages a sender may send per second, on average: 40 (a live pointer at 20 Hz plus
/// strokes and chat), with bursts of [`BURST`]. More are refused and counted, never queued.
pub const RATE_PER_S: f64 = 40.0;

/// A sender's burst: 80 messages.
pub const BURST: f64 = 80.0;

/// What a console sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ProctorMsg {
    /// A chat line.
    Chat {
        /// The text (shown as text, never as markup).
        text: String,
    },
    /// A drawing on a plane, anchored to the frame it was drawn on.
    Stroke {
        /// Plane (0 = A, 1 = B).
        plane: u8,
        /// The frame id it was drawn on (live or frozen).
        frame: u64,
        /// Its shape.
        shape: Shape,
        /// Points in `[0, 1]²` (x right, y down): a freehand line's points, an arrow's tail and
        /// head, a circle's centre and a point on it.
        points: Vec<[f32; 2]>,
    },
    /// A live pointer on a plane.
    Pointer {
        /// Plane.
        plane: u8,
        /// The frame shown when pointed.
        frame: u64,
        /// Where, in `[0, 1]²`.
        at: [f32; 2],
    },
    /// Clear drawings: the sender's own, or everyone's (the operator only).
    Clear {
        /// Everyone's, not only the sender's.
        #[serde(default)]
        everyone: bool,
    },
}

/// A stroke's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// A freehand line.
    Freehand,
    /// An arrow from the first point to the second.
    Arrow,
    /// A circle: centre, then a point on it.
    Circle,
}

/// Why a proctor message was refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[serde(rename_all = "snake_case")]
pub enum ProctorRefusal {
    /// The envelope failed the gate (unknown session, bad tag, malformed).
    #[error("refused by the gate: {0}")]
    Gate(crate::gate::Refusal),
    /// Not a proctor message (a command or other body on the proctor key).
    #[error("only proctor messages travel on the proctor key")]
    WrongKey,
    /// The message breaks a limit.
    #[error("{0}")]
    Invalid(String),
    /// The sender's role may not do this.
    #[error("a {0:?} may not {1}")]
    NotAllowed(CertRole, String),
    /// The sender is over its rate.
    #[error("too many proctor messages from this console")]
    RateLimited,
}

impl ProctorRefusal {
    /// A stable name (reports).
    pub fn name(&self) -> &'static str {
        match self {
            ProctorRefusal::Gate(r) => r.name(),
            ProctorRefusal::WrongKey => "wrong_key",
            ProctorRefusal::Invalid(_) => "invalid",
            ProctorRefusal::NotAllowed(..) => "not_allowed",
            ProctorRefusal::RateLimited => "rate_limited",
        }
    }
}

fn point_ok(p: &[f32; 2]) -> bool {
    p.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v))
}

impl ProctorMsg {
    /// Check the limits.
    pub fn check(&self) -> Result<(), ProctorRefusal> {
        let bad = |why: String| Err(ProctorRefusal::Invalid(why));
        match self {
            ProctorMsg::Chat { text } => {
                let n = text.chars().count();
                if n == 0 || n > MAX_CHAT_CHARS {
                    return bad(format!(
                        "a chat line has 1 to {MAX_CHAT_CHARS} characters, not {n}"
                    ));
                }
                if text.chars().any(|c| c.is_control() && c != '\n') {
                    return bad("control characters in a chat line".into());
                }
            }
            ProctorMsg::Stroke {
                plane,
                shape,
                points,
                ..
            } => {
                if *plane > 1 {
                    return bad(format!("plane {plane}: the planes are 0 and 1"));
                }
                let needed = match shape {
                    Shape::Freehand => 2..=MAX_STROKE_POINTS,
                    Shape::Arrow | Shape::Circle => 2..=2,
                };
                if !needed.contains(&points.len()) {
                    return bad(format!(
                        "a {shape:?} stroke has {}..={} points, not {}",
                        needed.start(),
                        needed.end(),
                        points.len()
                    ));
                }
                if !points.iter().all(point_ok) {
                    return bad("points are in [0, 1]²".into());
                }
            }
            ProctorMsg::Pointer { plane, at, .. } => {
                if *plane > 1 || !point_ok(at) {
                    return bad("a pointer is on plane 0 or 1, in [0, 1]²".into());
                }
            }
            ProctorMsg::Clear { .. } => {}
        }
        Ok(())
    }

    /// Whether `role` may send this: everyone watching may chat, draw, point and clear their
    /// own; only the operator clears everyone's (issue #15: "cleared by their author or the
    /// operator").
    pub fn allowed_for(&self, role: CertRole) -> Result<(), ProctorRefusal> {
        match self {
            ProctorMsg::Clear { everyone: true } if role != CertRole::Operator => Err(
                ProctorRefusal::NotAllowed(role, "clear everyone's drawings".into()),
            ),
            _ if !role.may_watch() => Err(ProctorRefusal::NotAllowed(role, "proctor".into())),
            _ => Ok(()),
        }
    }
}

/// A message the site relays to every console (and records).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Relayed {
    /// The site's count of relayed messages (from 1), so a console sees what it missed.
    pub seq: u64,
    /// Site time of arrival, ns.
    pub at_ns: u64,
    /// The author's session, short (the first 8 hex digits of its id).
    pub author: String,
    /// The author's role, from its certificate.
    pub role: CertRole,
    /// The message.
    pub msg: ProctorMsg,
}

/// A sender's token bucket ([`RATE_PER_S`], [`BURST`]), in simulated time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bucket {
    tokens: f64,
    last: Option<Time>,
}

impl Default for Bucket {
    fn default() -> Self {
        Self {
            tokens: BURST,
            last: None,
        }
    }
}

impl Bucket {
    /// Take one token at `now`; false if none is left.
    pub fn take(&mut self, now: Time) -> bool {
        if let Some(last) = self.last {
            let dt = now.saturating_since(last).as_secs_f64();
            self.tokens = (self.tokens + dt * RATE_PER_S).min(BURST);
        }
        self.last = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(json: &str) -> Result<ProctorMsg, serde_json::Error> {
        serde_json::from_str(json)
    }

    #[test]
    fn messages_parse_strictly_and_are_checked() {
        let ok = [
            r#"{"kind":"chat","text":"advance 2 mm, then contrast"}"#,
            r#"{"kind":"stroke","plane":0,"frame":17,"shape":"freehand","points":[[0.1,0.2],[0.3,0.4],[0.5,0.5]]}"#,
            r#"{"kind":"stroke","plane":1,"frame":17,"shape":"arrow","points":[[0.1,0.2],[0.3,0.4]]}"#,
            r#"{"kind":"pointer","plane":1,"frame":3,"at":[1.0,0.0]}"#,
            r#"{"kind":"clear"}"#,
        ];
        for j in ok {
            let m = parse(j).unwrap_or_else(|e| panic!("{j}: {e}"));
            m.check().unwrap_or_else(|e| panic!("{j}: {e}"));
        }
        for j in [
            r#"{"kind":"chat","text":"x","html":"<b>"}"#,
            r#"{"kind":"command","twist":[1,0,0,0,0,0]}"#,
            r#"{"kind":"stroke","plane":0,"frame":1,"shape":"blob","points":[]}"#,
            r#"{"text":"no kind"}"#,
        ] {
            assert!(parse(j).is_err(), "{j} parsed");
        }
        let long = "é".repeat(MAX_CHAT_CHARS + 1);
        for m in [
            ProctorMsg::Chat { text: "".into() },
            ProctorMsg::Chat { text: long },
            ProctorMsg::Chat {
                text: "bell\u{7}".into(),
            },
            ProctorMsg::Stroke {
                plane: 2,
                frame: 1,
                shape: Shape::Freehand,
                points: vec![[0.0, 0.0]; 2],
            },
            ProctorMsg::Stroke {
                plane: 0,
                frame: 1,
                shape: Shape::Freehand,
                points: vec![[0.5, 0.5]; MAX_STROKE_POINTS + 1],
            },
            ProctorMsg::Stroke {
                plane: 0,
                frame: 1,
                shape: Shape::Circle,
                points: vec![[0.5, 0.5]; 3],
            },
            ProctorMsg::Stroke {
                plane: 0,
                frame: 1,
                shape: Shape::Arrow,
                points: vec![[0.5, 0.5], [f32::NAN, 0.1]],
            },
            ProctorMsg::Pointer {
                plane: 0,
                frame: 1,
                at: [1.5, 0.2],
            },
        ] {
            assert!(
                matches!(m.check(), Err(ProctorRefusal::Invalid(_))),
                "{m:?}"
            );
        }
        // A chat line of exactly the limit passes, with a line break.
        let at_limit = format!("{}\n", "a".repeat(MAX_CHAT_CHARS - 1));
        ProctorMsg::Chat { text: at_limit }.check().unwrap();
    }

    #[test]
    fn only_the_operator_clears_everyones_drawings() {
        let all = ProctorMsg::Clear { everyone: true };
        let own = ProctorMsg::Clear { everyone: false };
        assert!(all.allowed_for(CertRole::Operator).is_ok());
        assert!(all.allowed_for(CertRole::Observer).is_err());
        assert!(own.allowed_for(CertRole::Observer).is_ok());
        let chat = ProctorMsg::Chat { text: "hi".into() };
        assert!(chat.allowed_for(CertRole::Site).is_err());
    }

    #[test]
    fn the_bucket_allows_its_burst_then_its_rate() {
        let mut b = Bucket::default();
        let t0 = Time::from_nanos(1_000_000_000);
        let burst = (0..200).filter(|_| b.take(t0)).count();
        assert_eq!(burst, BURST as usize);
        // One second later: RATE_PER_S more.
        let t1 = Time::from_nanos(2_000_000_000);
        let more = (0..200).filter(|_| b.take(t1)).count();
        assert_eq!(more, RATE_PER_S as usize);
        // A steady 20 Hz pointer is never refused.
        let mut b = Bucket::default();
        let refused = (0..2000)
            .filter(|i| !b.take(Time::from_nanos(i * 50_000_000)))
            .count();
        assert_eq!(refused, 0);
    }
}
