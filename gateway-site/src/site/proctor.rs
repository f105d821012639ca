//! The control loop's side of teleproctoring (issue #15): proctor envelopes in, relayed
//! messages out, chat and telestration into the recording.
//!
//! Envelopes that arrived on `keys::SiteKeys::proctor_up` wait in a bounded queue of their own (never
//! the commands' queue, so a drawing proctor cannot crowd out the operator's commands) and are
//! taken at most [`PER_TICK`] per tick, each through the journal (`Input::Proctor`, the gate
//! alone). A relayed message is sealed for every console and recorded: chat as `foxglove.Log`
//! on `/proctor/chat`, drawings as the plane's current `foxglove.ImageAnnotations` in its pixels,
//! stamped with the capture time of the frame they were drawn on (so a replay in Foxglove shows
//! them on that frame). A live pointer is in the journal only: it moves 20 times a second, and
//! re-recording a plane's drawings for each move would cost the control loop for nothing a
//! replay needs.

use std::collections::VecDeque;

use gateway_core::proctor::{ProctorMsg, Relayed, Shape};
use gateway_core::record::{foxglove_log, foxglove_time, topics};
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;

/// Proctor envelopes taken per tick, at most: 8 (8000 a second at 1 kHz, two hundred times
/// what four proctors drawing send); the rest wait for the next tick or are dropped by the
/// bounded queue.
pub const PER_TICK: usize = 8;

/// The proctor queue's length: 1024 envelopes.
pub const QUEUE: usize = 1024;

/// Drawings kept per plane for the recording's annotations: the last 16 (a plane's message is
/// then at most 16 × 128 points, built on the control thread when a drawing arrives).
const KEPT: usize = 16;

/// Frame capture times remembered per plane (to stamp drawings): the last 64, four seconds at
/// 15 frames/s.
const FRAMES: usize = 64;

/// What the loop keeps for the recording's annotations.
pub struct Telestration {
    pixels: f64,
    strokes: [VecDeque<Relayed>; 2],
    frames: [VecDeque<(u64, Time)>; 2],
}

impl Telestration {
    /// For planes of `pixels` × `pixels`.
    pub fn new(pixels: usize) -> Self {
        Self {
            pixels: pixels as f64,
            strokes: Default::default(),
            frames: Default::default(),
        }
    }

    /// A frame was captured.
    pub fn frame(&mut self, plane: u8, id: u64, at: Time) {
        if let Some(f) = self.frames.get_mut(usize::from(plane)) {
            if f.len() == FRAMES {
                f.pop_front();
            }
            f.push_back((id, at));
        }
    }

    /// Record a relayed message.
    pub fn record(&mut self, rec: &RecordHandle, now: Time, r: &Relayed) {
        match &r.msg {
            ProctorMsg::Chat { text } => {
                let name = format!("{} {}", r.role.common_name(), r.author);
                let value = foxglove_log(
                    rec.log_time(now),
                    2,
                    &name,
                    text,
                    Some(serde_json::json!({ "seq": r.seq, "author": r.author, "role": r.role })),
                );
                rec.record(topics::PROCTOR_CHAT, now, value);
            }
            ProctorMsg::Pointer { .. } => {}
            ProctorMsg::Stroke { plane, .. } => {
                let p = usize::from(*plane).min(1);
                let kept = &mut self.strokes[p];
                if kept.len() == KEPT {
                    kept.pop_front();
                }
                kept.push_back(r.clone());
                self.annotate(rec, now, p);
            }
            ProctorMsg::Clear { everyone } => {
                for p in 0..2 {
                    self.strokes[p].retain(|k| !*everyone && k.author != r.author);
                    self.annotate(rec, now, p);
                }
            }
        }
    }

    /// The plane's drawings now, as one `foxglove.ImageAnnotations`.
    fn annotate(&self, rec: &RecordHandle, now: Time, plane: usize) {
        let px = |p: &[f32; 2]| serde_json::json!({ "x": f64::from(p[0]) * self.pixels, "y": f64::from(p[1]) * self.pixels });
        let colour = serde_json::json!({ "r": 1.0, "g": 0.8, "b": 0.0, "a": 1.0 });
        let none = serde_json::json!({ "r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0 });
        let (mut points, mut circles, mut texts) = (Vec::new(), Vec::new(), Vec::new());
        for k in &self.strokes[plane] {
            let ProctorMsg::Stroke {
                frame,
                shape,
                points: p,
                ..
            } = &k.msg
            else {
                continue;
            };
            let frame = *frame;
            let at = self.frames[plane]
                .iter()
                .find(|(id, _)| *id == frame)
                .map_or(now, |(_, t)| *t);
            let ts = foxglove_time(rec.log_time(at));
            match shape {
                Shape::Circle => {
                    let (c, e) = (p[0], p[1]);
                    let r = f64::from((e[0] - c[0]).hypot(e[1] - c[1])) * self.pixels;
                    circles.push(serde_json::json!({ "timestamp": ts, "position": px(&c), "diameter": 2.0 * r,
                        "thickness": 3.0, "fill_color": none, "outline_color": colour }));
                }
                Shape::Freehand | Shape::Arrow => {
                    let mut line: Vec<_> = p.iter().map(px).collect();
                    if *shape == Shape::Arrow {
                        // Two barbs at the head, as a line strip back and forth.
                        let (t, h) = (p[0], p[1]);
                        let (dx, dy) = (h[0] - t[0], h[1] - t[1]);
                        let len = dx.hypot(dy).max(1e-6);
                        let (ux, uy) = (dx / len * 0.03, dy / len * 0.03);
                        let barb = |s: f32| [h[0] - ux + s * uy, h[1] - uy - s * ux];
                        let (b1, b2) = (barb(1.0), barb(-1.0));
                        line = vec![px(&t), px(&h), px(&b1), px(&h), px(&b2)];
                    }
                    points.push(
                        serde_json::json!({ "timestamp": ts, "type": 3, "points": line,
                        "outline_color": colour, "thickness": 3.0 }),
                    );
                }
            }
            if let Some(first) = p.first() {
                texts.push(serde_json::json!({ "timestamp": ts, "position": px(first),
                    "text": format!("{} {}", k.role.common_name(), k.author), "font_size": 14.0,
                    "text_color": colour, "background_color": none }));
            }
        }
        let topic = if plane == 0 {
            topics::PROCTOR_ANNOTATIONS_A
        } else {
            topics::PROCTOR_ANNOTATIONS_B
        };
        rec.record(
            topic,
            now,
            serde_json::json!({ "circles": circles, "points": points, "texts": texts }),
        );
    }
}
