//! The pre-flight verdict (issue #17): what a console measured to the site, over the real
//! QUIC/mTLS path, judged against the site's policy and the video's needs before a procedure.
//!
//! `gateway-remote preflight` measures ([`Measured`]); [`judge`] decides, here, with no I/O:
//! **GO** (the site would run at full speed and the video meets its goal), **DEGRADED** (usable,
//! but slowed or with stops to expect; every reason says which), **NO-GO** (the site would hold
//! motion, or there is no session or no picture). The thresholds are the supervisor's own
//! ([`Settings`]: latency and stale-view policy, command TTL) and the video goal of issue #17.

use std::collections::VecDeque;
use std::time::Duration;

use serde::Serialize;

use crate::gate::heard::LOSSY_ABOVE;
use crate::latency::LinkHealth;
use crate::supervisor::Settings;
use crate::time::Time;

/// Frames per second per plane below which the video is degraded: 12 (issue #17's goal, ≥ 12
/// shown where the link allows the C-arm's 15; the AJNR 2025 neurovascular robot study found
/// 15 frames/s the minimum).
pub const MIN_FRAMES_PER_S: f64 = 12.0;

/// The shortest window a frame rate is judged over: 1 s, 15 frames at the C-arm's rate, enough
/// to tell it from [`MIN_FRAMES_PER_S`] at the console's 10 Hz status (a count off by one is
/// 1 frame/s). Over a shorter one (a console that has just started or re-connected) frames
/// that arrived are said to have arrived, with their rate still to measure.
pub const MIN_RATE_WINDOW_S: f64 = 1.0;

/// How much later than the fastest a message may come, at p99, on a link fit to steer over:
/// 50 ms, the IP delay variation ITU-T Y.1541 (12/2011, table 1) bounds for its interactive
/// classes 0 and 1 (IPDV: a quantile of the one-way delay minus its minimum, which is what
/// [`Measured::down_delay_spread_ms`] is). On QUIC's reliable streams a lost packet is not
/// missing but late by a retransmission, so this is where a lossy link shows: `lossy-wifi`'s
/// 5 % loss measured 61-299 ms here at p99 in sixteen runs of seventeen, the LAN 1.0-2.6 ms
/// (2026-12-25, docs/netem.md).
///
/// Judged at the 99th percentile, not the standard's 99.9th: a 5 s pre-flight has about 500
/// states, whose 99.9th percentile is the slowest one, and a scheduling stall of a loaded
/// machine can make that alone (up to ~65 ms on the 2-core test machine, docs/scale.md).
pub const MAX_DELAY_VARIATION_MS: f64 = 50.0;

/// How much later than the fastest a message is counted late: 25 ms, a quarter of the default
/// command TTL (100 ms, MISSION.md), twice the 10-15 ms that quinn takes to find a packet lost
/// and resend it on a Wi-Fi hop of a few ms (RFC 9002 §6.1: three later packets acknowledged,
/// or 9/8 of the RTT). More than [`LOSSY_ABOVE`] of the states that late is a lossy link seen
/// through QUIC's retransmissions, which no percentile of a 5 s window tells reliably:
/// `lossy-wifi`'s p99 fell to 48.5 ms in one run of seventeen, where 11-15 % of its states came
/// more than 20 ms late in the runs that counted them and none of the LAN's did (2026-12-25;
/// over 25 ms: 9.0-12.4 %, the LAN 0 %, docs/netem.md). A stall of a
/// loaded machine (up to ~65 ms, docs/scale.md) makes a handful of states late, under 1 %.
pub const LATE_AFTER_MS: f64 = 25.0;

/// What a pre-flight run measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Measured {
    /// Seconds measured (after the session and the first frame of each plane, or a timeout).
    pub window_s: f64,
    /// Hello sent → Accept verified, ms.
    pub handshake_ms: f64,
    /// Round-trip time of the QUIC/mTLS path, ms: p50, p99 (None: nothing measured it). The
    /// pre-flight times it by its beats' echo in the site's participants list, the control
    /// path's figure; QUIC's estimate on the video link where it has no echo.
    pub rtt_ms: Option<[f64; 2]>,
    /// QUIC's RTT estimate on the video link, ms: p50, p99 (None without one). Not judged: the
    /// frames' own queue on that connection can inflate it (`lossy-wifi`: ~185 ms at p50 in
    /// about 3 runs of 17, 6-13 ms in the others; 6.4-7.1 ms by the echo, 2026-12-25).
    pub video_rtt_ms: Option<[f64; 2]>,
    /// RFC 3550 interarrival jitter of the site's states on the way down, ms.
    pub down_jitter_ms: f64,
    /// How late the site's states arrived against the earliest one (one-way delay above its
    /// minimum), ms: p50, p99. A command that late on the way up outlives its TTL.
    pub down_delay_spread_ms: [f64; 2],
    /// Share of the site's states that came more than [`LATE_AFTER_MS`] later than the
    /// earliest one.
    pub down_late_share: f64,
    /// Share of the site's states lost on the way down.
    pub down_loss: f64,
    /// Share of this console's messages the site did not hear (its participants list), if it
    /// said.
    pub up_loss: Option<f64>,
    /// Live frames received whole per second, per plane (what the link delivers; decoding is
    /// the console machine's cost, not the link's).
    pub frames_per_s: [f64; 2],
    /// Live frames received in the window, per plane (the live judge, sampling at the status
    /// rate, counts at least the newest frame of each sample: a window too short for a rate
    /// still knows whether frames came).
    pub frames: [u64; 2],
    /// Capture → received whole, ms, both planes: p50, p99 (None: no frame).
    pub frame_age_ms: Option<[f64; 2]>,
    /// Video bytes received, Mbit/s (the bandwidth the frame bursts got).
    pub video_mbit_s: f64,
    /// The site's message clock minus this console's, ms, if states came: the offset the
    /// site's clock sync estimates to judge the age of commands (each gateway's clock counts
    /// from its own start; wall clocks do not enter).
    pub clock_offset_ms: Option<f64>,
    /// Its error bound, ms (half the RTT: the path's asymmetry is unknown).
    pub clock_error_ms: Option<f64>,
}

/// The verdict in a word.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Level {
    /// Full speed, video on goal.
    #[serde(rename = "GO")]
    Go,
    /// Usable, slowed or with stops to expect.
    #[serde(rename = "DEGRADED")]
    Degraded,
    /// The site would hold motion, or there is no session or no picture.
    #[serde(rename = "NO-GO")]
    NoGo,
}

impl Level {
    /// As printed.
    pub fn word(self) -> &'static str {
        match self {
            Level::Go => "GO",
            Level::Degraded => "DEGRADED",
            Level::NoGo => "NO-GO",
        }
    }
}

/// The verdict, its reasons and the speed scale the site's policy would apply.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// GO, DEGRADED or NO-GO.
    pub verdict: Level,
    /// Every reason for a verdict below GO, in words: what makes it NO-GO first, then what
    /// degrades it.
    pub reasons: Vec<String>,
    /// Latency scale × view scale at the measured RTT and frame age (p50s), as the site's
    /// policy computes them; 0 where it would hold.
    pub expected_speed_scale: f64,
}

impl Verdict {
    /// No session with the site: NO-GO, with why.
    pub fn no_session(why: impl Into<String>) -> Verdict {
        Verdict {
            verdict: Level::NoGo,
            reasons: vec![why.into()],
            expected_speed_scale: 0.0,
        }
    }
}

/// Judge a measurement against the site's policy `s`.
pub fn judge(m: &Measured, s: &Settings) -> Verdict {
    let mut no_go = Vec::new();
    let mut degraded = Vec::new();
    let ms = |secs: f64| secs * 1e3;
    // The latency policy (MISSION.md rule 4).
    let latency_scale = match m.rtt_ms {
        None => {
            no_go.push("no round-trip time measured (the path carried nothing back)".to_string());
            0.0
        }
        Some([p50, _]) if p50 > ms(s.rtt_hold) => {
            no_go.push(format!(
                "RTT p50 {p50:.0} ms is beyond the site's {:.0} ms latency hold: motion would be held",
                ms(s.rtt_hold)
            ));
            0.0
        }
        Some([p50, p99]) => {
            let scale = s.rtt_scale(p50 / 1e3);
            if scale < 1.0 {
                degraded.push(format!(
                    "RTT p50 {p50:.0} ms is over the {:.0} ms of full speed: the site scales speed to {scale:.2}",
                    ms(s.rtt_full)
                ));
            }
            if p99 > ms(s.rtt_hold) {
                degraded.push(format!(
                    "RTT p99 {p99:.0} ms passes the {:.0} ms latency hold: holds to expect, each needing a re-arm",
                    ms(s.rtt_hold)
                ));
            }
            scale
        }
    };
    // The stale-view policy (MISSION.md rule 5) and the video goal.
    for ((plane, fps), frames) in ["A", "B"].iter().zip(m.frames_per_s).zip(m.frames) {
        if frames == 0 && fps <= 0.0 {
            no_go.push(format!(
                "no live frame of plane {plane} arrived: no picture to steer by"
            ));
        } else if m.window_s < MIN_RATE_WINDOW_S {
            degraded.push(format!(
                "plane {plane}: {frames} frame(s) in the first {:.1} s, too short to tell its rate against the {MIN_FRAMES_PER_S} frames/s the video needs",
                m.window_s
            ));
        } else if fps < MIN_FRAMES_PER_S {
            degraded.push(format!(
                "plane {plane} at {fps:.1} frames/s, under the {MIN_FRAMES_PER_S} the video needs"
            ));
        }
    }
    let view_scale = match m.frame_age_ms {
        None => {
            // Frames without an age: no state of the site's came to time them by (the link
            // carries the video but not the control stream), or no frame at all (said above).
            if m.frames_per_s.iter().any(|f| *f > 0.0) {
                no_go.push(
                    "no frame could be timed: no site state arrived to tell the site's clock by"
                        .to_string(),
                );
            }
            0.0
        }
        Some([p50, _]) if s.require_fresh_view && p50 >= ms(s.view_stale) => {
            no_go.push(format!(
                "frames {p50:.0} ms old at p50, past the site's {:.0} ms stale-view limit: motion would be held",
                ms(s.view_stale)
            ));
            0.0
        }
        Some([p50, p99]) if s.require_fresh_view => {
            let scale = s.view_scale(p50 / 1e3);
            if scale < 1.0 {
                degraded.push(format!(
                    "frames {p50:.0} ms old at p50, over the {:.0} ms of full speed: the site scales speed to {scale:.2}",
                    ms(s.view_full)
                ));
            }
            if p99 >= ms(s.view_stale) {
                degraded.push(format!(
                    "frames {p99:.0} ms old at p99, past the {:.0} ms stale-view limit: stops to expect",
                    ms(s.view_stale)
                ));
            }
            scale
        }
        Some(_) => 1.0,
    };
    // What would make commands expire or go missing on the way.
    let ttl = ms(s.command_ttl.as_secs_f64());
    let spread = m.down_delay_spread_ms[1];
    if spread >= ttl {
        degraded.push(format!(
            "messages up to {spread:.0} ms later than the fastest at p99 (loss recovered by retransmission, or jitter): commands that late outlive their {ttl:.0} ms TTL, stops to expect"
        ));
    } else if spread > MAX_DELAY_VARIATION_MS {
        degraded.push(format!(
            "messages up to {spread:.0} ms later than the fastest at p99, over the {MAX_DELAY_VARIATION_MS:.0} ms ITU-T Y.1541 allows an interactive link (loss recovered by retransmission, or jitter): commands that late spend most of their {ttl:.0} ms TTL on the way, stops to expect"
        ));
    } else if m.down_late_share > LOSSY_ABOVE {
        degraded.push(format!(
            "{:.1} % of messages came more than {LATE_AFTER_MS:.0} ms later than the fastest (over {:.0} % is a lossy link: a lost packet that QUIC resends holds back what follows it, or jitter): stops to expect",
            m.down_late_share * 100.0,
            LOSSY_ABOVE * 100.0
        ));
    }
    for (dir, loss) in [("down", Some(m.down_loss)), ("up", m.up_loss)] {
        if let Some(l) = loss.filter(|l| *l > LOSSY_ABOVE) {
            degraded.push(format!(
                "{:.1} % of messages lost on the way {dir} (over {:.0} % is a lossy link)",
                l * 100.0,
                LOSSY_ABOVE * 100.0
            ));
        }
    }
    let verdict = if !no_go.is_empty() {
        Level::NoGo
    } else if !degraded.is_empty() {
        Level::Degraded
    } else {
        Level::Go
    };
    // Every reason, the ones that make it NO-GO first.
    let reasons = no_go.into_iter().chain(degraded).collect();
    Verdict {
        verdict,
        reasons,
        expected_speed_scale: if verdict == Level::NoGo {
            0.0
        } else {
            latency_scale * view_scale
        },
    }
}

/// The policy a link is judged by, and where it came from, in words.
#[derive(Debug, Clone)]
pub struct JudgedBy {
    /// The settings.
    pub settings: Settings,
    /// Where they came from ("the site's published policy", or the fallback's name, with why
    /// the published one was not taken).
    pub from: String,
}

/// Judge by the policy the site publishes (issue #17), if the site could have run it
/// ([`crate::supervisor::LinkPolicy::settings`] accepts it as the site itself would); else by
/// `fallback`, named `fallback_from` (a site file given to the pre-flight, or the defaults),
/// saying why. The pre-flight and the console's live verdict both choose this way.
pub fn judged_by(
    published: Option<&crate::supervisor::LinkPolicy>,
    fallback: impl FnOnce() -> Settings,
    fallback_from: &str,
) -> JudgedBy {
    match published.map(|p| p.settings()) {
        Some(Ok(settings)) => JudgedBy {
            settings,
            from: "the site's published policy".into(),
        },
        Some(Err(e)) => JudgedBy {
            settings: fallback(),
            from: format!("{fallback_from} (the site's published policy is not valid: {e})"),
        },
        None => JudgedBy {
            settings: fallback(),
            from: format!(
                "{fallback_from} (no policy from the site: none published, or none received yet)"
            ),
        },
    }
}

/// Where a live verdict's round-trip time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RttFrom {
    /// The site's clock probes: the RTT its supervisor scales and holds this console by, which
    /// it measures only while the console holds authority.
    #[serde(rename = "the site's probes")]
    SiteProbes,
    /// The video link's QUIC estimate, when no participants list has come for
    /// [`LiveJudge::ECHO_FRESH`] (the connection also carries the frames, so its own queue can
    /// inflate it under loss).
    #[serde(rename = "the video link")]
    VideoLink,
    /// The participants list's echo of this console's newest numbered message
    /// ([`crate::echo`]): any console not driving (the pre-flight's figure too).
    #[serde(rename = "the participants list's echo")]
    Echo,
    /// None of them has one.
    #[serde(rename = "none")]
    None,
}

/// What a console sees of its link at one moment, for [`LiveJudge`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveSample {
    /// The site's probe RTT for this console, ms, while it holds authority (None otherwise).
    pub probe_rtt_ms: Option<f64>,
    /// The video link's RTT (QUIC's estimate), ms, if there is a video link.
    pub video_rtt_ms: Option<f64>,
    /// A round trip timed by the participants list's echo, ms, if a list not timed before
    /// came since the last sample ([`crate::echo::EchoRtt`]).
    pub echo_rtt_ms: Option<f64>,
    /// The newest site state: its sequence number and its one-way delay as seen here (local
    /// arrival − the site's stamp, ns; the clocks' offset is in it, and the spread removes it).
    pub newest_state: Option<(u64, i64)>,
    /// Live frames shown so far, per plane.
    pub shown: [u64; 2],
    /// The newest live frame shown, per plane: its id and its age when shown (capture →
    /// decoded here), ms.
    pub newest_frame: [Option<(u64, f64)>; 2],
    /// Video bytes received so far, if the console knows.
    pub video_bytes: Option<u64>,
    /// Down jitter and loss over the console's link window ([`crate::latency::LinkWindow`]).
    pub health: Option<LinkHealth>,
    /// Share of this console's messages the site did not hear (its participants list).
    pub up_loss: Option<f64>,
}

/// The pre-flight's judgement kept up for as long as a console runs (issue #17: "a panel in the
/// console"): the same [`Measured`] figures over the last [`LiveJudge::WINDOW`], from what the
/// console already has, for [`judge`]. Fed a [`LiveSample`] at the console's status rate;
/// every queue is pruned to the window and capped, so it stays bounded however it is fed.
#[derive(Debug, Clone)]
pub struct LiveJudge {
    handshake_ms: f64,
    counts: VecDeque<(Time, [u64; 2], Option<u64>)>,
    rtts: VecDeque<(Time, f64)>,
    delays: VecDeque<(Time, i64)>,
    /// New frames seen: when, which plane, their age (ms).
    ages: VecDeque<(Time, usize, f64)>,
    last_state: Option<u64>,
    last_frames: [Option<u64>; 2],
    rtt_from: RttFrom,
    /// When the participants list's echo last timed a round trip.
    last_echo: Option<Time>,
}

impl LiveJudge {
    /// The window: 10 s, the console's link window ([`crate::latency::LinkWindow::WINDOW`]),
    /// so the verdict and the link figures beside it cover the same time.
    pub const WINDOW: Duration = crate::latency::LinkWindow::WINDOW;
    /// Most samples kept per queue: 4096 (the window at 10 Hz needs 100 per queue, 200 for
    /// the two planes' frames; the cap only matters if fed far faster than that).
    pub const CAP: usize = 4096;

    /// A judge for a session whose hand-shake took `handshake_ms`.
    pub fn new(handshake_ms: f64) -> Self {
        Self {
            handshake_ms,
            counts: VecDeque::new(),
            rtts: VecDeque::new(),
            delays: VecDeque::new(),
            ages: VecDeque::new(),
            last_state: None,
            last_frames: [None; 2],
            rtt_from: RttFrom::None,
            last_echo: None,
        }
    }

    /// How long an echo keeps the RTT's source on the echo when samples without one come: 1 s,
    /// four participants lists at the site's 4 Hz (`gateway-site`'s `ROSTER_RATE_HZ`). Past
    /// that the list has stopped coming and the video link's figure, if any, stands in.
    pub const ECHO_FRESH: Duration = Duration::from_secs(1);

    /// Where the RTT in the window comes from: the site's probes whenever it has them (the
    /// figure the site's supervisor acts on), else the participants list's echo (the same
    /// zenoh path as control, what the pre-flight times too), else the video link (QUIC's
    /// estimate on the connection that carries the frames, which its own queue of frames
    /// inflates under loss: about 185 ms p50 against the echo's 7 ms on `lossy-wifi` in 3 of
    /// 17 pre-flight runs, docs/netem.md). A change of source starts the RTT window over: they
    /// are not the same path's figure.
    pub fn rtt_from(&self) -> RttFrom {
        self.rtt_from
    }

    /// Take `sample` at `now` and return the figures over the window that ends there.
    pub fn observe(&mut self, now: Time, sample: &LiveSample) -> Measured {
        push(&mut self.counts, (now, sample.shown, sample.video_bytes));
        let finite = |r: &f64| r.is_finite() && *r >= 0.0;
        let echo = sample.echo_rtt_ms.filter(finite);
        if echo.is_some() {
            self.last_echo = Some(now);
        }
        let echo_fresh = self
            .last_echo
            .is_some_and(|t| now.saturating_since(t) <= Self::ECHO_FRESH);
        let (rtt, from) = match (
            sample.probe_rtt_ms.filter(finite),
            echo,
            sample.video_rtt_ms.filter(finite),
        ) {
            (Some(r), _, _) => (Some(r), RttFrom::SiteProbes),
            (None, Some(r), _) => (Some(r), RttFrom::Echo),
            // No new echo in this sample (it comes four times a second, the samples ten), but
            // one lately: the echo stays the source and nothing is added.
            (None, None, _) if echo_fresh => (None, RttFrom::Echo),
            (None, None, Some(r)) => (Some(r), RttFrom::VideoLink),
            // Nothing at all: the source stays what it was.
            (None, None, None) => (None, self.rtt_from),
        };
        if from != self.rtt_from {
            self.rtt_from = from;
            self.rtts.clear();
        }
        if let Some(rtt) = rtt {
            push(&mut self.rtts, (now, rtt));
        }
        if let Some((seq, delay)) = sample.newest_state {
            if self.last_state != Some(seq) {
                self.last_state = Some(seq);
                push(&mut self.delays, (now, delay));
            }
        }
        for (plane, (last, newest)) in self
            .last_frames
            .iter_mut()
            .zip(sample.newest_frame)
            .enumerate()
        {
            if let Some((id, age)) = newest {
                if *last != Some(id) && age.is_finite() {
                    *last = Some(id);
                    push(&mut self.ages, (now, plane, age));
                }
            }
        }
        let gone = |t: &Time| now.saturating_since(*t) > Self::WINDOW;
        while self.rtts.front().is_some_and(|(t, _)| gone(t)) {
            self.rtts.pop_front();
        }
        while self.ages.front().is_some_and(|(t, _, _)| gone(t)) {
            self.ages.pop_front();
        }
        while self.delays.front().is_some_and(|(t, _)| gone(t)) {
            self.delays.pop_front();
        }
        while self.counts.front().is_some_and(|(t, _, _)| gone(t)) {
            self.counts.pop_front();
        }
        let (since, shown0, bytes0) =
            self.counts
                .front()
                .copied()
                .unwrap_or((now, sample.shown, None));
        let window_s = now.saturating_since(since).as_secs_f64();
        let per_s = |n: u64| {
            if window_s > 0.0 {
                n as f64 / window_s
            } else {
                0.0
            }
        };
        let shown_in_window = [0, 1].map(|p| sample.shown[p].saturating_sub(shown0[p]));
        let frames_per_s = shown_in_window.map(per_s);
        let frames = [0, 1].map(|p| {
            let seen = self.ages.iter().filter(|(_, plane, _)| *plane == p).count();
            shown_in_window[p].max(seen as u64)
        });
        let video_mbit_s = match (bytes0, sample.video_bytes) {
            (Some(a), Some(b)) => per_s(b.saturating_sub(a)) * 8.0 / 1e6,
            _ => 0.0,
        };
        let rtt_ms = p50_p99(self.rtts.iter().map(|(_, r)| *r));
        let min_delay = self.delays.iter().map(|(_, d)| *d).min().unwrap_or(0);
        let late_ms = self
            .delays
            .iter()
            .map(|(_, d)| (d - min_delay) as f64 * 1e-6);
        let spread = p50_p99(late_ms.clone());
        let health = sample.health;
        Measured {
            window_s,
            handshake_ms: self.handshake_ms,
            rtt_ms,
            video_rtt_ms: None,
            down_jitter_ms: health.map_or(0.0, |h| h.down_jitter_ms),
            down_delay_spread_ms: spread.unwrap_or([0.0; 2]),
            down_late_share: late_share(late_ms),
            down_loss: health.map_or(0.0, |h| h.down_loss),
            up_loss: sample.up_loss,
            frames_per_s,
            frames,
            frame_age_ms: p50_p99(self.ages.iter().map(|(_, _, a)| *a)),
            video_mbit_s,
            // The console's clock sync is the site's business (it probes the authority
            // holder); the live panel does not estimate it again.
            clock_offset_ms: None,
            clock_error_ms: None,
        }
    }
}

/// The share of `late_ms` (each message's delay above the earliest one's) over
/// [`LATE_AFTER_MS`]; 0 for none.
pub fn late_share(late_ms: impl Iterator<Item = f64>) -> f64 {
    let (mut n, mut late) = (0usize, 0usize);
    for ms in late_ms {
        n += 1;
        late += usize::from(ms > LATE_AFTER_MS);
    }
    if n == 0 {
        0.0
    } else {
        late as f64 / n as f64
    }
}

fn push<T>(q: &mut VecDeque<T>, v: T) {
    if q.len() >= LiveJudge::CAP {
        q.pop_front();
    }
    q.push_back(v);
}

/// Nearest-rank p50 and p99 (None: no sample).
fn p50_p99(values: impl Iterator<Item = f64>) -> Option<[f64; 2]> {
    let mut v: Vec<f64> = values.collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Some([rank(0.50), rank(0.99)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::ArmModel;

    fn settings() -> Settings {
        Settings::default_for(&ArmModel::default())
    }

    /// A clean LAN as measured: 1.6 ms RTT, 15 frames/s, 89 ms old.
    fn lan() -> Measured {
        Measured {
            window_s: 5.0,
            handshake_ms: 12.0,
            rtt_ms: Some([1.6, 2.4]),
            video_rtt_ms: None,
            down_jitter_ms: 0.3,
            down_delay_spread_ms: [0.4, 3.0],
            down_late_share: 0.0,
            down_loss: 0.0,
            up_loss: Some(0.0),
            frames_per_s: [15.0, 15.0],
            frames: [75, 75],
            frame_age_ms: Some([89.0, 137.0]),
            video_mbit_s: 20.0,
            clock_offset_ms: Some(0.1),
            clock_error_ms: Some(0.8),
        }
    }

    #[test]
    fn a_clean_link_is_go_at_full_speed() {
        let v = judge(&lan(), &settings());
        assert_eq!(v.verdict, Level::Go, "{:?}", v.reasons);
        assert!(v.reasons.is_empty());
        assert_eq!(v.expected_speed_scale, 1.0);
    }

    #[test]
    fn a_slow_path_is_degraded_with_the_policys_scale() {
        // 175 ms: halfway from 100 (full) to 250 (floor 0.25) → 0.625.
        let m = Measured {
            rtt_ms: Some([175.0, 190.0]),
            ..lan()
        };
        let v = judge(&m, &settings());
        assert_eq!(v.verdict, Level::Degraded);
        assert!((v.expected_speed_scale - 0.625).abs() < 1e-9, "{v:?}");
        assert!(v.reasons[0].contains("scales speed to 0.62"), "{v:?}");
    }

    #[test]
    fn loss_late_messages_and_few_frames_each_degrade_and_say_so() {
        for (m, says) in [
            (
                Measured {
                    down_loss: 0.05,
                    ..lan()
                },
                "5.0 % of messages lost on the way down",
            ),
            (
                Measured {
                    up_loss: Some(0.03),
                    ..lan()
                },
                "on the way up",
            ),
            (
                Measured {
                    down_delay_spread_ms: [3.0, 180.0],
                    ..lan()
                },
                "outlive their 100 ms TTL",
            ),
            (
                // lossy-wifi's 5 % loss, retransmitted: late, but inside the TTL.
                Measured {
                    down_delay_spread_ms: [3.3, 64.2],
                    ..lan()
                },
                "over the 50 ms ITU-T Y.1541 allows",
            ),
            (
                // The one run in seventeen whose p99 was under the bound: its share late.
                Measured {
                    down_delay_spread_ms: [2.4, 48.5],
                    down_late_share: 0.08,
                    ..lan()
                },
                "8.0 % of messages came more than 25 ms later than the fastest",
            ),
            (
                Measured {
                    frames_per_s: [15.0, 7.9],
                    ..lan()
                },
                "plane B at 7.9 frames/s",
            ),
            (
                Measured {
                    frame_age_ms: Some([174.0, 2655.0]),
                    ..lan()
                },
                "stops to expect",
            ),
            (
                Measured {
                    rtt_ms: Some([50.0, 450.0]),
                    ..lan()
                },
                "holds to expect",
            ),
        ] {
            let v = judge(&m, &settings());
            assert_eq!(v.verdict, Level::Degraded, "{says}: {v:?}");
            assert!(v.reasons.iter().any(|r| r.contains(says)), "{says}: {v:?}");
        }
    }

    #[test]
    fn delay_variation_up_to_the_y1541_bound_is_go() {
        let m = Measured {
            down_delay_spread_ms: [2.0, MAX_DELAY_VARIATION_MS],
            ..lan()
        };
        let v = judge(&m, &settings());
        assert_eq!(v.verdict, Level::Go, "{v:?}");
        let m = Measured {
            down_delay_spread_ms: [2.0, MAX_DELAY_VARIATION_MS + 0.5],
            ..lan()
        };
        assert_eq!(judge(&m, &settings()).verdict, Level::Degraded);
        // Late messages up to the lossy share are GO too, one more is not.
        let m = Measured {
            down_late_share: LOSSY_ABOVE,
            ..lan()
        };
        assert_eq!(judge(&m, &settings()).verdict, Level::Go);
        let m = Measured {
            down_late_share: LOSSY_ABOVE + 0.001,
            ..lan()
        };
        assert_eq!(judge(&m, &settings()).verdict, Level::Degraded);
    }

    #[test]
    fn the_late_share_counts_what_is_over_the_bound() {
        assert_eq!(late_share([].into_iter()), 0.0);
        assert_eq!(late_share([0.0, 25.0, 25.1, 300.0].into_iter()), 0.5);
    }

    #[test]
    fn a_hold_no_picture_or_no_session_is_no_go() {
        let satellite = Measured {
            rtt_ms: Some([598.0, 640.0]),
            ..lan()
        };
        let stale = Measured {
            frame_age_ms: Some([320.0, 500.0]),
            ..lan()
        };
        let blind = Measured {
            frames_per_s: [0.0, 14.0],
            frames: [0, 70],
            ..lan()
        };
        let nothing_back = Measured {
            rtt_ms: None,
            ..lan()
        };
        // The video comes, the site's states do not: frames that cannot be timed.
        let untimed = Measured {
            frame_age_ms: None,
            ..lan()
        };
        for (m, says) in [
            (satellite, "latency hold"),
            (stale, "stale-view limit"),
            (blind, "no live frame of plane A"),
            (nothing_back, "no round-trip time"),
            (untimed, "no frame could be timed"),
        ] {
            let v = judge(&m, &settings());
            assert_eq!(v.verdict, Level::NoGo, "{says}: {v:?}");
            assert_eq!(v.expected_speed_scale, 0.0);
            assert!(v.reasons.iter().any(|r| r.contains(says)), "{says}: {v:?}");
        }
        let v = Verdict::no_session("could not connect");
        assert_eq!((v.verdict, v.reasons.len()), (Level::NoGo, 1));
    }

    #[test]
    fn the_policy_scales_are_the_supervisors() {
        let s = settings();
        assert_eq!(s.rtt_scale(0.05), 1.0);
        assert_eq!(s.rtt_scale(0.3), s.floor_scale);
        assert_eq!(s.view_scale(0.1), 1.0);
        assert_eq!(s.view_scale(0.25), 0.5);
        assert_eq!(s.view_scale(0.4), 0.0);
    }

    /// A console's view of a clean LAN at 10 Hz: 1.6 ms RTT, 15 frames/s a plane 90 ms old,
    /// a state every 2 ms (the newest one sampled), nothing lost.
    fn clean(i: u64) -> LiveSample {
        LiveSample {
            probe_rtt_ms: Some(1.6),
            video_rtt_ms: Some(2.5),
            echo_rtt_ms: Some(3.5),
            newest_state: Some((i * 50, 400_000 + (i % 3) as i64 * 100_000)),
            shown: [i * 3 / 2, i * 3 / 2],
            newest_frame: [Some((i * 3 / 2, 90.0)), Some((i * 3 / 2, 92.0))],
            video_bytes: Some(i * 250_000),
            health: Some(LinkHealth {
                down_jitter_ms: 0.3,
                down_loss: 0.0,
                commands_accepted: Some(1.0),
            }),
            up_loss: Some(0.0),
        }
    }

    fn at(i: u64) -> Time {
        Time::ZERO + Duration::from_millis(100 * i)
    }

    #[test]
    fn the_live_judge_finds_a_clean_link_go_over_its_window() {
        let mut live = LiveJudge::new(12.0);
        let mut m = Measured::default();
        for i in 0..300 {
            m = live.observe(at(i), &clean(i));
        }
        // The window is 10 s, not the 30 s fed.
        assert!((m.window_s - 10.0).abs() < 1e-9, "{m:?}");
        assert!((m.frames_per_s[0] - 15.0).abs() < 0.2, "{m:?}");
        assert_eq!(m.rtt_ms, Some([1.6, 1.6]));
        assert_eq!(m.frame_age_ms, Some([90.0, 92.0]));
        let [s50, s99] = m.down_delay_spread_ms;
        assert!(
            (s50 - 0.1).abs() < 1e-9 && (s99 - 0.2).abs() < 1e-9,
            "{m:?}"
        );
        assert!((m.video_mbit_s - 20.0).abs() < 0.01, "{m:?}");
        let v = judge(&m, &settings());
        assert_eq!(v.verdict, Level::Go, "{v:?}");
        // Bounded: only the window is kept.
        assert!(
            live.counts.len() <= 102 && live.ages.len() <= 202,
            "{live:?}"
        );
        // The site's probes while this console holds authority; when it hands over, the
        // participants list's echo (the control path's), and only it (the window of the other
        // path is not mixed in), though its video link has a figure too.
        assert_eq!(live.rtt_from(), RttFrom::SiteProbes);
        let handed_over = LiveSample {
            probe_rtt_ms: None,
            ..clean(300)
        };
        let m = live.observe(at(300), &handed_over);
        assert_eq!(live.rtt_from(), RttFrom::Echo);
        assert_eq!(m.rtt_ms, Some([3.5, 3.5]));
        // A console not driving on a lossy link: QUIC's estimate on the video connection
        // inflated by its queue of frames (185 ms), the echo 7 ms, one sample in three with a
        // new echo. The inflated figure never enters the window.
        let lossy = |i: u64| LiveSample {
            probe_rtt_ms: None,
            video_rtt_ms: Some(185.0),
            echo_rtt_ms: i.is_multiple_of(3).then_some(7.0),
            ..clean(i)
        };
        let mut m = live.observe(at(301), &lossy(301));
        for i in 302..=330 {
            m = live.observe(at(i), &lossy(i));
            assert_eq!(live.rtt_from(), RttFrom::Echo, "sample {i}");
        }
        assert_eq!(m.rtt_ms, Some([7.0, 7.0]));
        // The lists stop coming (a second and more without an echo): the video link stands in.
        let no_echo = |i: u64| LiveSample {
            echo_rtt_ms: None,
            ..lossy(i)
        };
        for i in 331..=340 {
            live.observe(at(i), &no_echo(i));
            assert_eq!(
                live.rtt_from(),
                RttFrom::Echo,
                "{i}: within 1 s of the last echo"
            );
        }
        let m = live.observe(at(341), &no_echo(341));
        assert_eq!(live.rtt_from(), RttFrom::VideoLink);
        assert_eq!(m.rtt_ms, Some([185.0, 185.0]));
        // An observer through routers: no probes, no video link of its own; the participants
        // list's echo, which comes less often than the samples. A sample without a new echo
        // keeps the source and adds nothing.
        let through_routers = |i: u64, echo: Option<f64>| LiveSample {
            probe_rtt_ms: None,
            video_rtt_ms: None,
            echo_rtt_ms: echo,
            ..clean(i)
        };
        let m = live.observe(at(351), &through_routers(351, Some(4.0)));
        assert_eq!(live.rtt_from(), RttFrom::Echo);
        assert_eq!(m.rtt_ms, Some([4.0, 4.0]));
        let m = live.observe(at(352), &through_routers(352, None));
        assert_eq!(live.rtt_from(), RttFrom::Echo);
        assert_eq!(m.rtt_ms, Some([4.0, 4.0]));
        let m = live.observe(at(353), &through_routers(353, Some(6.0)));
        assert_eq!(m.rtt_ms, Some([4.0, 6.0]));
    }

    #[test]
    fn the_published_policy_is_judged_by_when_the_site_could_run_it() {
        let defaults = settings;
        let strict = crate::supervisor::LinkPolicy {
            view: crate::supervisor::config::ViewConfig {
                full_speed_age_ms: 10.0,
                stale_age_ms: 20.0,
                ..settings().link_policy().view
            },
            ..settings().link_policy()
        };
        let by = judged_by(Some(&strict), defaults, "the supervisor's defaults");
        assert_eq!(by.from, "the site's published policy");
        assert!((by.settings.view_stale - 0.02).abs() < 1e-12);
        // One the site could not have run (a stale limit below its full-speed age).
        let mut broken = strict.clone();
        broken.view.stale_age_ms = 5.0;
        let by = judged_by(Some(&broken), defaults, "the supervisor's defaults");
        assert!(
            by.from
                .starts_with("the supervisor's defaults (the site's published policy is not valid"),
            "{}",
            by.from
        );
        assert_eq!(by.settings.view_stale, settings().view_stale);
        let by = judged_by(None, defaults, "the site's file (--site-config)");
        assert_eq!(
            by.from,
            "the site's file (--site-config) (no policy from the site: none published, or none received yet)"
        );
    }

    #[test]
    fn the_live_verdict_follows_the_link_as_it_gets_worse_and_recovers() {
        let mut live = LiveJudge::new(12.0);
        let s = settings();
        for i in 0..100 {
            live.observe(at(i), &clean(i));
        }
        // Plane B's frames stop: its rate falls through the window, then no frame at all.
        let frozen = |i: u64, b: u64| LiveSample {
            shown: [i * 3 / 2, b],
            newest_frame: [Some((i * 3 / 2, 90.0)), Some((b, 92.0))],
            ..clean(i)
        };
        // Half a second in, the window still holds 9.5 s of its frames: GO.
        let v = judge(&live.observe(at(105), &frozen(105, 150)), &s);
        assert_eq!(v.verdict, Level::Go, "{v:?}");
        // 2.5 s in, 11.3 frames/s over the window.
        let mut v = v;
        for i in 106..=125 {
            v = judge(&live.observe(at(i), &frozen(i, 150)), &s);
        }
        assert_eq!(v.verdict, Level::Degraded, "{v:?}");
        assert!(v.reasons[0].contains("plane B at 11.3"), "{v:?}");
        // Its last frame (id 150, first seen at 10.5 s) leaves the window after 20.5 s.
        for i in 126..=206 {
            v = judge(&live.observe(at(i), &frozen(i, 150)), &s);
        }
        assert_eq!(v.verdict, Level::NoGo, "{v:?}");
        assert!(v.reasons[0].contains("no live frame of plane B"), "{v:?}");
        // Then the RTT climbs past the latency hold, with the frames back.
        for i in 207..=320 {
            let sample = LiveSample {
                probe_rtt_ms: Some(480.0),
                ..clean(i)
            };
            v = judge(&live.observe(at(i), &sample), &s);
        }
        assert_eq!(v.verdict, Level::NoGo, "{v:?}");
        assert!(
            v.reasons.iter().any(|r| r.contains("latency hold")),
            "{v:?}"
        );
        // And recovers: 10 s of clean link later it is GO again.
        for i in 321..=430 {
            v = judge(&live.observe(at(i), &clean(i)), &s);
        }
        assert_eq!(v.verdict, Level::Go, "{v:?}");
    }

    #[test]
    fn the_first_verdict_after_a_start_says_frames_came_and_their_rate_is_still_to_measure() {
        // A console that has just (re)started: its first sample already has frames of both
        // planes, but a window of no length has no rate.
        let s = settings();
        let mut live = LiveJudge::new(12.0);
        let m = live.observe(at(0), &clean(30));
        assert_eq!(m.window_s, 0.0);
        assert_eq!(m.frames, [1, 1], "{m:?}");
        let v = judge(&m, &s);
        assert!(
            !v.reasons.iter().any(|r| r.contains("no live frame")),
            "frames came: {v:?}"
        );
        assert!(
            v.reasons[0].contains("plane A: 1 frame(s) in the first 0.0 s, too short"),
            "{v:?}"
        );
        assert_eq!(v.verdict, Level::Degraded, "{v:?}");
        // Once the window spans a second, the rate is judged as ever: GO on a clean link.
        let mut v = v;
        for i in 1..=10 {
            v = judge(&live.observe(at(i), &clean(30 + i)), &s);
        }
        assert_eq!(v.verdict, Level::Go, "{v:?}");
        // A console that starts with no frame at all still says so at once.
        let blind = LiveSample {
            shown: [0, 0],
            newest_frame: [None, None],
            ..clean(0)
        };
        let v = judge(&LiveJudge::new(12.0).observe(at(0), &blind), &s);
        assert_eq!(v.verdict, Level::NoGo, "{v:?}");
        assert!(v.reasons[0].contains("no live frame of plane A"), "{v:?}");
    }

    #[test]
    fn the_live_judge_stays_bounded_however_fast_it_is_fed() {
        let mut live = LiveJudge::new(1.0);
        for i in 0..20_000u64 {
            let t = Time::ZERO + Duration::from_micros(100 * i);
            live.observe(
                t,
                &LiveSample {
                    probe_rtt_ms: Some(f64::NAN),
                    newest_state: Some((i, 0)),
                    newest_frame: [Some((i, 1.0)), Some((i, f64::INFINITY))],
                    ..LiveSample::default()
                },
            );
        }
        assert!(live.counts.len() <= LiveJudge::CAP && live.delays.len() <= LiveJudge::CAP);
        assert!(
            live.ages.len() <= LiveJudge::CAP && live.rtts.is_empty(),
            "NaN is no RTT"
        );
    }
}
