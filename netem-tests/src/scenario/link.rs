//! A scenario's link and its faults: per-direction impairments, timed changes, blackouts, flaps
//! and process faults.

use std::time::Duration;

use serde::Deserialize;

use gateway_core::sim::{Jitter, LinkProfile};
use gateway_core::time::Time;

use crate::relay::Direction;

/// One direction's impairments, netem-style.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSpec {
    /// One-way delay, ms.
    pub delay_ms: f64,
    /// Jitter, ms (uniform: added in [0, jitter); normal: σ; pareto: scale).
    pub jitter_ms: f64,
    /// `uniform`, `normal` or `pareto`.
    pub distribution: String,
    /// Jitter correlation in [0, 1).
    pub correlation: f64,
    /// Random loss, fraction.
    pub loss: f64,
    /// Gilbert–Elliott burst loss: per-packet probability of entering and of leaving the bad
    /// state (everything lost while bad).
    pub burst: Option<[f64; 2]>,
    /// Duplication, fraction.
    pub duplicate: f64,
    /// Reordering, fraction of packets held back by `reorder_extra_ms`.
    pub reorder: f64,
    /// Hold-back of a reordered packet, ms.
    pub reorder_extra_ms: f64,
    /// Rate limit, kbit/s (None: unlimited).
    pub rate_kbit: Option<f64>,
    /// Queue behind the rate limit before tail drop, ms.
    pub queue_limit_ms: f64,
    /// Let jitter reorder packets (netem's behaviour without a rate or FIFO child). Default
    /// false: WAN paths keep order; reordering comes from `reorder`.
    pub jitter_reorders: bool,
}

impl Default for LinkSpec {
    fn default() -> Self {
        Self {
            delay_ms: 0.0,
            jitter_ms: 0.0,
            distribution: "uniform".into(),
            correlation: 0.0,
            loss: 0.0,
            burst: None,
            duplicate: 0.0,
            reorder: 0.0,
            reorder_extra_ms: 20.0,
            rate_kbit: None,
            queue_limit_ms: 200.0,
            jitter_reorders: false,
        }
    }
}

impl LinkSpec {
    /// The core's profile, checked.
    pub fn profile(&self, blackouts: Vec<(Time, Time)>) -> Result<LinkProfile, String> {
        let ms = |v: f64, what: &str| {
            if v.is_finite() && v >= 0.0 {
                Ok(Duration::from_secs_f64(v * 1e-3))
            } else {
                Err(format!("{what}: must be a finite number ≥ 0"))
            }
        };
        let p = |v: f64, what: &str| {
            if (0.0..=1.0).contains(&v) {
                Ok(v)
            } else {
                Err(format!("{what}: must be within [0, 1]"))
            }
        };
        let distribution = match self.distribution.as_str() {
            "uniform" => Jitter::Uniform,
            "normal" => Jitter::Normal,
            "pareto" => Jitter::Pareto,
            other => return Err(format!("distribution: unknown {other:?}")),
        };
        Ok(LinkProfile {
            delay: ms(self.delay_ms, "delay_ms")?,
            jitter: ms(self.jitter_ms, "jitter_ms")?,
            loss: p(self.loss, "loss")?,
            burst: match self.burst {
                Some([a, b]) => Some((p(a, "burst[0]")?, p(b, "burst[1]")?)),
                None => None,
            },
            duplicate: p(self.duplicate, "duplicate")?,
            reorder: p(self.reorder, "reorder")?,
            reorder_extra: ms(self.reorder_extra_ms, "reorder_extra_ms")?,
            blackouts,
            distribution,
            correlation: p(self.correlation, "correlation")?.min(0.99),
            rate_bps: match self.rate_kbit {
                Some(r) if r.is_finite() && r > 0.0 => Some(r * 1e3),
                Some(_) => return Err("rate_kbit: must be > 0".into()),
                None => None,
            },
            queue_limit: ms(self.queue_limit_ms, "queue_limit_ms")?,
            preserve_order: !self.jitter_reorders,
        })
    }
}

/// A profile change at a time.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// When, s after the relay starts.
    pub at_s: f64,
    /// Which way (default both).
    #[serde(default = "both")]
    pub direction: Direction,
    /// The new impairments for that direction.
    pub set: LinkSpec,
}

fn both() -> Direction {
    Direction::Both
}

/// A blackout: everything dropped for a while.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Blackout {
    /// Start, s.
    pub at_s: f64,
    /// Length, s.
    pub duration_s: f64,
}

/// A link that goes down periodically (flapping; also the deadman statistic's cuts).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Flap {
    /// First cut, s.
    pub start_s: f64,
    /// Period, s.
    pub period_s: f64,
    /// Down time per period, s.
    pub down_s: f64,
    /// Each cut moves by a seeded random offset in [0, this) ms, so cuts land at random phases
    /// of the command stream.
    #[serde(default)]
    pub random_phase_ms: f64,
}

/// A process-level fault.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum Fault {
    /// `kill -9` the remote.
    KillRemote {
        /// When, s.
        at_s: f64,
    },
    /// SIGSTOP the site, SIGCONT it later.
    PauseSite {
        /// When, s.
        at_s: f64,
        /// For how long, s.
        for_s: f64,
    },
    /// Step the remote's message clock.
    ClockStep {
        /// When, s.
        at_s: f64,
        /// By how much, s (±).
        step_s: f64,
    },
    /// Run the remote's message clock fast or slow from the start (a console without NTP).
    ClockDrift {
        /// Parts per million (±; at most ±10000).
        ppm: f64,
    },
    /// `kill -9` one of the topology's routers (issue #18).
    KillRouter {
        /// When, s.
        at_s: f64,
        /// Which: 0 is the site's (the one that dials the site), 1 the console's hub (in the
        /// redundant shape: 0 the console's first, 1 its backup).
        router: usize,
    },
}

impl Fault {
    /// When it happens, s.
    pub fn at_s(&self) -> f64 {
        match self {
            Fault::KillRemote { at_s }
            | Fault::PauseSite { at_s, .. }
            | Fault::ClockStep { at_s, .. }
            | Fault::KillRouter { at_s, .. } => *at_s,
            Fault::ClockDrift { .. } => 0.0,
        }
    }

    /// What the processes can do, checked before anything starts.
    pub(super) fn check(&self, duration_s: f64) -> Result<(), String> {
        let at = self.at_s();
        if !(at.is_finite() && at >= 0.0 && at < duration_s) {
            return Err(format!("{self:?}: at_s must be within the run"));
        }
        match *self {
            Fault::PauseSite { for_s, .. }
                if !(for_s.is_finite() && for_s > 0.0 && at + for_s < duration_s + 3.0) =>
            {
                Err(format!(
                    "{self:?}: for_s must be > 0 and end before the site does (duration_s + 3 s)"
                ))
            }
            Fault::ClockStep { step_s, .. }
                if !(step_s.is_finite() && step_s != 0.0 && step_s.abs() <= 3600.0) =>
            {
                Err(format!(
                    "{self:?}: step_s must be non-zero and within ±3600 s"
                ))
            }
            Fault::ClockDrift { ppm }
                if !(ppm.is_finite() && ppm != 0.0 && ppm.abs() <= 10_000.0) =>
            {
                Err(format!("{self:?}: ppm must be non-zero and within ±10000"))
            }
            _ => Ok(()),
        }
    }
}
