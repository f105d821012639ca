//! The site's frame quality, size and rate adaptation (issue #7), split from the frame message.

use std::collections::VecDeque;
use std::time::Duration;

use serde::Serialize;

use crate::time::Time;

/// The site's frame quality, size and rate adaptation (additive increase, multiplicative
/// decrease), driven by two signals: how many of the pulses it sent the remote reports having
/// shown, and whether the round trip the site measures has a standing queue in it.
///
/// Frame ids are [`frame_id`]`(pulse, plane)`, so the pulse a reported frame belongs to is
/// [`pulse_of`] its id; the adapter numbers the pulses ([`Adapter::on_sent`] returns the
/// number), the control loop counts the distinct pulses the accepted commands report (at the
/// command rate, many times per pulse, so none is missed) and hands the running total and the
/// newest to [`Adapter::on_shown`]; it hands the site's RTT to [`Adapter::on_rtt`].
///
/// A window judges the pulses up to the newest one shown (those after it may still be on their
/// way): the share of them shown is what a console lost to supersession, not to the path's
/// length. Judged against every pulse sent in the window instead, a 150 ms RTT (`intercontinental`)
/// left the last 3–4 pulses of each window unreported, and the first windows stepped down
/// for a loss that was not there (docs/fluoroscopy.md).
///
/// Every `window` (1 s):
/// - **congested** when fewer than 70 % of those pulses were shown, or when even the smallest
///   RTT of the window is above the floor (the smallest per-window RTT of the last 30 windows) by
///   more than max(20 ms, half the floor): a queue that does not drain — the frames are filling a
///   bottleneck that the control stream shares (zenoh's priorities order only the sender's own
///   queue). One step down: quality ×⅔ to `min_quality`; then the frame side halved (down to a
///   quarter); then the rate halved to `min_rate`. Size before rate, because the stale-view
///   policy needs frequent frames more than sharp ones.
/// - a standing queue that two such steps down in a row did not shorten (the window's RTT is not
///   half the margin below the smallest of those windows') is not one the frames build: on
///   `duplicate-reorder-storm` the control path's own loss recovery holds its RTT at 35–48 ms on a
///   10 ms path with the video at a quarter of its side (docs/fluoroscopy.md). The floor moves up to
///   it ([`Verdict::ForeignQueue`]) and the window holds; without this the adapter stepped down
///   to the lowest rate and stayed there.
/// - **healthy** when ≥ 90 % were shown and the RTT has no standing queue: one step up, in the
///   reverse order (rate ×1.25, then the side doubled, then quality +5).
/// - a console that sends commands ([`Adapter::on_commands_total`]) and has been shown frames
///   before, but reports no pulse shown in the window, is congested twice over: two steps down.
///   (One that has never been shown a frame is still starting: its subscription may not have
///   reached the site yet.)
/// - otherwise, or without a console at all (no commands in the window), nothing changes, so a
///   console that is not connected does not degrade the stream for the next one.
#[derive(Debug, Clone)]
pub struct Adapter {
    max_quality: u8,
    min_quality: u8,
    max_rate: f64,
    min_rate: f64,
    window: Duration,
    quality: u8,
    rate: f64,
    shift: u8,
    window_start: Option<Time>,
    sent: u32,
    shown: u32,
    shown_total: u64,
    /// The last pulse sent.
    pulse: u64,
    /// The newest pulse reported shown.
    newest_shown: u64,
    /// Pulses up to this one have been judged (or came before the console).
    judged_to: u64,
    /// A first console came and has not been shown a pulse yet.
    awaiting_first: bool,
    commands: u32,
    commands_total: u64,
    window_rtt: Option<Duration>,
    rtt_history: VecDeque<Duration>,
    /// Consecutive windows stepped down for the RTT alone, and the smallest RTT among them.
    queue_steps: Option<(u8, Duration)>,
    /// Consoles on the video link, as last reported.
    consoles: usize,
    /// The downscale a first console starts at.
    console_start_shift: u8,
    last: Option<Window>,
}

/// What a window decided, and on what.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// ≥ 90 % of the pulses shown and no standing queue: one step up.
    Healthy,
    /// 70–90 % shown and no standing queue: no change.
    Steady,
    /// Fewer than 70 % shown: one step down.
    Unshown,
    /// A standing queue in the RTT: one step down.
    Queue,
    /// A standing queue that stepping down did not shorten: the floor moves up to it, no change.
    ForeignQueue,
    /// A console that commands and was shown frames before was shown none: two steps down.
    NothingShown,
    /// Nothing sent or shown (no console, or one still starting): no change.
    Idle,
}

/// The last window's figures, for the site's report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Window {
    /// What it decided.
    pub verdict: Verdict,
    /// Pulses sent in it.
    pub sent: u32,
    /// Pulses it judged: those after the last window's newest shown, up to its own.
    pub due: u64,
    /// Distinct pulses the console reported shown in it.
    pub shown: u32,
    /// Its smallest RTT, ms (none without a measurement).
    pub rtt_ms: Option<f64>,
    /// The RTT floor it was judged against, ms.
    pub floor_ms: Option<f64>,
}

/// The adapter's current choice.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Adaptation {
    /// Lossy quality to encode with.
    pub quality: u8,
    /// Frames per second per plane.
    pub rate_hz: f64,
    /// The image side is divided by 2^`downscale` (0, 1 or 2) before encoding.
    pub downscale: u8,
}

impl Adapter {
    /// Largest [`Adaptation::downscale`].
    pub const MAX_DOWNSCALE: u8 = 2;
    const RTT_WINDOWS: usize = 30;
    /// Steps down for the RTT alone before a queue that does not shorten is taken as foreign.
    const QUEUE_STEPS: u8 = 2;

    /// Start at the configured `quality` and `rate_hz`, full size.
    pub fn new(quality: u8, min_quality: u8, rate_hz: f64, min_rate_hz: f64) -> Self {
        let max_quality = quality.clamp(1, 100);
        Self {
            max_quality,
            min_quality: min_quality.clamp(1, max_quality),
            max_rate: rate_hz,
            min_rate: min_rate_hz.min(rate_hz),
            window: Duration::from_secs(1),
            quality: max_quality,
            rate: rate_hz,
            shift: 0,
            window_start: None,
            sent: 0,
            shown: 0,
            shown_total: 0,
            pulse: 0,
            newest_shown: 0,
            judged_to: 0,
            awaiting_first: false,
            commands: 0,
            commands_total: 0,
            window_rtt: None,
            rtt_history: VecDeque::with_capacity(Self::RTT_WINDOWS),
            queue_steps: None,
            consoles: 0,
            console_start_shift: 0,
            last: None,
        }
    }

    /// Start at the lowest quality instead, and probe up from there (issue #17: "start low and
    /// probe up"). A new connection's congestion window is small: on the catalog's
    /// `continental` link (25 ms one way) the first second's frames at quality 80 (about
    /// 200 kB each) were up to 450 ms old when shown, the p99 of the whole 12 s run; starting
    /// at 30 it was 170–302 ms (docs/netem.md). And when the first console connects
    /// ([`Adapter::on_consoles`]), at half the image side too: at quality 30 and full size
    /// the first half second of teleop on `continental` still showed frames up to 400 ms old
    /// (docs/fluoroscopy.md). Not before a console comes: with none, the adapter never steps
    /// up, and the site would record its fluoroscopy at half the side.
    pub fn starting_low(mut self) -> Self {
        self.quality = self.min_quality;
        self.console_start_shift = 1;
        self
    }

    /// How many consoles the video link has now. When the first one comes, the image side
    /// starts at [`Adapter::starting_low`]'s and a new window begins, so that pulses sent
    /// before it could be shown are not counted as lost.
    pub fn on_consoles(&mut self, consoles: usize) {
        if self.consoles == 0 && consoles > 0 {
            self.shift = self.shift.max(self.console_start_shift);
            self.window_start = None;
            self.sent = 0;
            self.shown = 0;
            self.commands = 0;
            self.window_rtt = None;
            self.queue_steps = None;
            self.judged_to = self.pulse;
            self.awaiting_first = true;
        }
        self.consoles = consoles;
    }

    /// The current choice.
    pub fn current(&self) -> Adaptation {
        Adaptation {
            quality: self.quality,
            rate_hz: self.rate,
            downscale: self.shift,
        }
    }

    /// A pulse (its frames on every plane) is sent at `now`: its number, from 1, for the frame
    /// ids.
    pub fn on_sent(&mut self, now: Time) -> u64 {
        self.window_start.get_or_insert(now);
        self.sent += 1;
        self.pulse += 1;
        self.pulse
    }

    /// The running count of distinct pulses the remote has reported shown, and the newest.
    pub fn on_shown(&mut self, total: u64, newest: u64) {
        if total > self.shown_total {
            self.shown += (total - self.shown_total).min(u64::from(u32::MAX)) as u32;
            self.shown_total = total;
        }
        let newest = newest.min(self.pulse);
        if self.awaiting_first && newest > self.judged_to {
            // Its first pulse shown: those between its connection and this one were sent
            // before it could take them (its streams were opening).
            self.awaiting_first = false;
            self.judged_to = newest - 1;
            self.shown = 1;
        }
        self.newest_shown = self.newest_shown.max(newest);
    }

    /// The running count of commands accepted from the operator's console.
    pub fn on_commands_total(&mut self, total: u64) {
        if total > self.commands_total {
            self.commands += (total - self.commands_total).min(u64::from(u32::MAX)) as u32;
            self.commands_total = total;
        }
    }

    /// The site's current RTT estimate.
    pub fn on_rtt(&mut self, rtt: Duration) {
        self.window_rtt = Some(self.window_rtt.map_or(rtt, |r| r.min(rtt)));
    }

    /// The window's smallest RTT, the floor it is judged against and the margin above it; the
    /// RTT joins the history.
    fn take_rtt(&mut self) -> Option<(Duration, Duration, Duration)> {
        let r = self.window_rtt.take()?;
        let floor = self.rtt_history.iter().copied().min().unwrap_or(r).min(r);
        if self.rtt_history.len() == Self::RTT_WINDOWS {
            self.rtt_history.pop_front();
        }
        self.rtt_history.push_back(r);
        let margin = (floor / 2).max(Duration::from_millis(20));
        Some((r, floor, margin))
    }

    /// Whether a standing queue that the RTT alone found is one the frames build: false once
    /// [`Self::QUEUE_STEPS`] steps down in a row have not brought the RTT half the margin below
    /// the smallest it was during them.
    fn queue_is_ours(&mut self, r: Duration, margin: Duration) -> bool {
        match self.queue_steps {
            Some((n, least)) if n >= Self::QUEUE_STEPS && r + margin / 2 > least => {
                self.rtt_history.clear();
                self.rtt_history.push_back(r);
                self.queue_steps = None;
                false
            }
            Some((n, least)) => {
                self.queue_steps = Some((n + 1, least.min(r)));
                true
            }
            None => {
                self.queue_steps = Some((1, r));
                true
            }
        }
    }

    fn step_down(&mut self) {
        if self.quality > self.min_quality {
            self.quality = (u32::from(self.quality) * 2 / 3).max(u32::from(self.min_quality)) as u8;
        } else if self.shift < Self::MAX_DOWNSCALE {
            self.shift += 1;
        } else {
            self.rate = (self.rate / 2.0).max(self.min_rate);
        }
    }

    fn step_up(&mut self) {
        if self.rate < self.max_rate {
            self.rate = (self.rate * 1.25).min(self.max_rate);
        } else if self.shift > 0 {
            self.shift -= 1;
        } else {
            self.quality = (self.quality + 5).min(self.max_quality);
        }
    }

    /// The verdict and figures of the window the last [`Adapter::tick`] closed, once.
    pub fn take_window(&mut self) -> Option<Window> {
        self.last.take()
    }

    /// Re-evaluate at `now`; returns the new choice when it changed.
    pub fn tick(&mut self, now: Time) -> Option<Adaptation> {
        let start = self.window_start?;
        if now.saturating_since(start) < self.window {
            return None;
        }
        let before = self.current();
        let rtt = self.take_rtt();
        let queue = rtt.is_some_and(|(r, floor, margin)| r > floor + margin);
        let verdict =
            if self.sent > 0 && self.shown == 0 && self.commands > 0 && self.shown_total > 0 {
                Verdict::NothingShown
            } else if self.sent > 0 && self.shown > 0 {
                let due = self.newest_shown.saturating_sub(self.judged_to).max(1);
                let ratio = (f64::from(self.shown) / due as f64).min(1.0);
                if ratio < 0.7 {
                    Verdict::Unshown
                } else if queue {
                    let (r, _, margin) = rtt.expect("a queue has an RTT");
                    if self.queue_is_ours(r, margin) {
                        Verdict::Queue
                    } else {
                        Verdict::ForeignQueue
                    }
                } else if ratio >= 0.9 {
                    Verdict::Healthy
                } else {
                    Verdict::Steady
                }
            } else {
                Verdict::Idle
            };
        if verdict != Verdict::Queue {
            self.queue_steps = None;
        }
        match verdict {
            Verdict::NothingShown => {
                self.step_down();
                self.step_down();
            }
            Verdict::Unshown | Verdict::Queue => self.step_down(),
            Verdict::Healthy => self.step_up(),
            Verdict::Steady | Verdict::ForeignQueue | Verdict::Idle => {}
        }
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        self.last = Some(Window {
            verdict,
            sent: self.sent,
            due: self.newest_shown.saturating_sub(self.judged_to),
            shown: self.shown,
            rtt_ms: rtt.map(|(r, _, _)| ms(r)),
            floor_ms: rtt.map(|(_, f, _)| ms(f)),
        });
        self.judged_to = self.judged_to.max(self.newest_shown);
        self.window_start = Some(now);
        self.sent = 0;
        self.shown = 0;
        self.commands = 0;
        let after = self.current();
        (after != before).then_some(after)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starting_low_it_probes_up_to_the_configured_quality_on_a_healthy_link() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0).starting_low();
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        assert_eq!(
            a.current(),
            Adaptation {
                quality: 30,
                rate_hz: 15.0,
                downscale: 0
            }
        );
        let mut shown = 0;
        for w in 0..12u64 {
            for i in 0..15u64 {
                a.on_sent(t(w as f64 + i as f64 / 15.0));
            }
            shown += 15;
            a.on_shown(shown, a.pulse);
            a.on_commands_total(100 * (w + 1));
            a.on_rtt(Duration::from_millis(50));
            a.tick(t(w as f64 + 1.0));
        }
        // +5 a healthy second, up to the configured 80 and no further.
        assert_eq!(a.current().quality, 80);
        assert_eq!((a.current().rate_hz, a.current().downscale), (15.0, 0));
        // Lossless (min = max): starting low is the configured quality.
        assert_eq!(
            Adapter::new(90, 90, 15.0, 2.0)
                .starting_low()
                .current()
                .quality,
            90
        );
    }

    #[test]
    fn the_adapter_backs_off_under_loss_and_recovers() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0);
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        let mut pulse = 0;
        let mut shown = 0;
        let mut second = |a: &mut Adapter, s: f64, shown_every: u64| {
            for k in 0..15 {
                pulse += 1;
                a.on_sent(t(s + f64::from(k) / 15.0));
                if pulse % shown_every == 0 {
                    shown += 1;
                    a.on_shown(shown, pulse);
                }
            }
            a.tick(t(s + 1.0))
        };
        // Everything shown: stays at the configured quality, size and rate.
        assert_eq!(second(&mut a, 0.0, 1), None);
        // Half shown: quality 80 → 53 → 35 → 30, then the side halves twice, then the rate halves
        // down to 2.
        let q: Vec<_> = (1..=8)
            .map(|s| second(&mut a, f64::from(s), 2).unwrap())
            .collect();
        let steps: Vec<_> = q
            .iter()
            .map(|x| (x.quality, x.downscale, x.rate_hz))
            .collect();
        assert_eq!(
            steps,
            [
                (53, 0, 15.0),
                (35, 0, 15.0),
                (30, 0, 15.0),
                (30, 1, 15.0),
                (30, 2, 15.0),
                (30, 2, 7.5),
                (30, 2, 3.75),
                (30, 2, 2.0)
            ]
        );
        // At every floor nothing changes any more.
        assert_eq!(second(&mut a, 9.0, 2), None);
        // Healthy again: the rate first, then the size, then the quality, back to the start.
        let mut last = a.current();
        for s in 10..40 {
            if let Some(x) = second(&mut a, f64::from(s), 1) {
                assert!(
                    x.rate_hz >= last.rate_hz
                        && x.downscale <= last.downscale
                        && x.quality >= last.quality
                );
                if x.downscale < last.downscale || x.quality > last.quality {
                    assert_eq!(x.rate_hz, 15.0, "the rate comes back first");
                }
                last = x;
            }
        }
        assert_eq!(
            a.current(),
            Adaptation {
                quality: 80,
                rate_hz: 15.0,
                downscale: 0
            }
        );
        // No console at all: no change.
        let before = a.current();
        for s in 40..45 {
            assert_eq!(second(&mut a, f64::from(s), u64::MAX), None);
        }
        assert_eq!(a.current(), before);
        // A console that commands but gets no frame through: two steps down per window.
        a.on_commands_total(200);
        let x = second(&mut a, 45.0, u64::MAX).unwrap();
        assert_eq!((x.quality, x.downscale), (35, 0));
        a.on_commands_total(400);
        let x = second(&mut a, 46.0, u64::MAX).unwrap();
        assert_eq!((x.quality, x.downscale), (30, 1));
    }

    #[test]
    fn a_console_that_has_not_seen_a_frame_yet_changes_nothing() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0);
        for k in 0..15 {
            a.on_sent(Time::from_nanos(k * 66_000_000));
        }
        a.on_commands_total(200);
        assert_eq!(a.tick(Time::from_nanos(1_000_000_000)), None);
    }

    #[test]
    fn a_standing_queue_in_the_rtt_backs_off_even_when_every_frame_arrives() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0);
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        let mut shown = 0;
        let mut window = |a: &mut Adapter, s: f64, rtt_ms: &[u64]| {
            for k in 0..15u32 {
                let p = a.on_sent(t(s + f64::from(k) / 15.0));
                shown += 1;
                a.on_shown(shown, p);
                a.on_rtt(Duration::from_millis(rtt_ms[k as usize % rtt_ms.len()]));
            }
            a.tick(t(s + 1.0))
        };
        // 40 ms path, jitter up to 70 ms but the minimum stays at the floor: no change.
        for s in 0..5 {
            assert_eq!(window(&mut a, f64::from(s), &[40, 70, 55]), None);
        }
        // A standing queue: even the smallest RTT of the window is 100 ms above the floor.
        let x = window(&mut a, 5.0, &[140, 200]).unwrap();
        assert_eq!(x.quality, 53);
        let x = window(&mut a, 6.0, &[150]).unwrap();
        assert_eq!(x.quality, 35);
        // Drained: back up (quality, the first thing that went).
        let x = window(&mut a, 7.0, &[42]).unwrap();
        assert_eq!(x.quality, 40);
        // Within the margin (floor 40 ms, margin 20 ms): not a queue.
        let x = window(&mut a, 8.0, &[59]).unwrap();
        assert_eq!(x.quality, 45);
    }

    #[test]
    fn a_queue_that_stepping_down_does_not_shorten_is_not_the_frames_own() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0).starting_low();
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        let mut shown = 0;
        let mut window = |a: &mut Adapter, s: f64, rtt_ms: u64| {
            for k in 0..15u32 {
                let p = a.on_sent(t(s + f64::from(k) / 15.0));
                shown += 1;
                a.on_shown(shown, p);
                a.on_rtt(Duration::from_millis(rtt_ms));
            }
            a.on_commands_total(100 * (s as u64 + 1));
            let changed = a.tick(t(s + 1.0));
            (changed, a.take_window().unwrap())
        };
        // The first window on a quiet path (16 ms), then the control path's own recovery holds
        // the RTT at 45-48 ms whatever the frames do (duplicate-reorder-storm, docs/netem.md).
        let (_, w) = window(&mut a, 0.0, 16);
        assert_eq!(w.verdict, Verdict::Healthy);
        let (x, w) = window(&mut a, 1.0, 47);
        assert_eq!((w.verdict, x.unwrap().downscale), (Verdict::Queue, 0));
        assert_eq!((w.rtt_ms, w.floor_ms), (Some(47.0), Some(16.0)));
        let (x, w) = window(&mut a, 2.0, 45);
        assert_eq!((w.verdict, x.unwrap().downscale), (Verdict::Queue, 1));
        // Quality down, then a quarter of the pixels, and still 48 ms (not 10 ms below 45): the
        // floor moves up.
        let (x, w) = window(&mut a, 3.0, 48);
        assert_eq!((w.verdict, x), (Verdict::ForeignQueue, None));
        // Judged against 48 ms from now on: healthy, and back up to full size, then quality.
        let (x, w) = window(&mut a, 4.0, 46);
        assert_eq!((w.verdict, w.floor_ms), (Verdict::Healthy, Some(46.0)));
        assert_eq!(x.unwrap().downscale, 0);
        let (x, _) = window(&mut a, 5.0, 47);
        assert_eq!(x.unwrap().quality, 35);
        // A queue the frames do build on top of the new floor is still seen, and one that
        // shortens as they step down keeps them stepping: 120 → 100 → 75 ms.
        for (s, rtt, verdict) in [
            (6.0, 120, Verdict::Queue),
            (7.0, 100, Verdict::Queue),
            (8.0, 75, Verdict::Queue),
        ] {
            let (x, w) = window(&mut a, s, rtt);
            assert_eq!(w.verdict, verdict, "at {s} s");
            assert!(x.is_some());
        }
        // A window without commands or frames decides nothing and breaks the run of steps.
        assert_eq!(a.tick(t(20.0)), None);
        assert_eq!(a.take_window().map(|w| w.verdict), Some(Verdict::Idle));
        assert_eq!(a.take_window(), None, "a window is taken once");
    }

    #[test]
    fn the_first_console_starts_at_half_the_side_and_no_console_keeps_full_size() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0).starting_low();
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        // No console: full size, whatever is sent (the recording keeps the whole image).
        for k in 0..45u32 {
            a.on_consoles(0);
            a.on_sent(t(f64::from(k) / 15.0));
            a.tick(t(f64::from(k) / 15.0));
        }
        assert_eq!(a.current().downscale, 0);
        // The first console: half the side, and a window that starts now. The fifteen pulses
        // sent since 2 s, before it came, are not counted: its first window is fifteen of
        // fifteen shown (healthy), not fifteen of thirty (a step down).
        a.on_consoles(1);
        assert_eq!(a.current().downscale, 1);
        let mut shown = 0;
        for w in 0..2u32 {
            for k in 0..15u32 {
                let p = a.on_sent(t(3.0 + f64::from(w) + f64::from(k) / 15.0));
                shown += 1;
                a.on_shown(shown, p);
            }
            a.on_commands_total(u64::from(w + 1) * 100);
            a.tick(t(4.0 + f64::from(w)));
        }
        assert_eq!(a.take_window().unwrap().verdict, Verdict::Healthy);
        assert_eq!((a.current().downscale, a.current().quality), (0, 35));
        // A second console, and the first leaving, change nothing; only 0 → 1 starts low.
        a.on_consoles(2);
        a.on_consoles(1);
        assert_eq!(a.current().downscale, 0);
        // Not starting low: no change of size at all.
        let mut b = Adapter::new(80, 30, 15.0, 2.0);
        b.on_consoles(1);
        assert_eq!(b.current().downscale, 0);
    }

    #[test]
    fn pulses_still_on_their_way_are_not_counted_unshown() {
        // 150 ms RTT and a frame's way: each report names the pulse sent 6 pulses (400 ms)
        // before. Judged against every pulse sent in the window that was 9 of 15 (a step down);
        // judged up to the newest shown, every pulse was shown.
        let mut a = Adapter::new(80, 30, 15.0, 2.0).starting_low();
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        a.on_consoles(1);
        let mut shown = 0;
        for w in 0..3u32 {
            for k in 0..15u32 {
                let p = a.on_sent(t(f64::from(w) + f64::from(k) / 15.0));
                if p > 6 {
                    shown += 1;
                    a.on_shown(shown, p - 6);
                }
            }
            a.on_commands_total(u64::from(w + 1) * 100);
            a.tick(t(f64::from(w) + 1.0));
            let window = a.take_window().unwrap();
            assert_eq!(window.verdict, Verdict::Healthy, "window {w}: {window:?}");
            assert_eq!(window.shown as u64, window.due);
        }
        // Superseded pulses on the same path still count: every other one shown.
        for k in 0..15u32 {
            let p = a.on_sent(t(3.0 + f64::from(k) / 15.0));
            if p.is_multiple_of(2) {
                shown += 1;
                a.on_shown(shown, p - 6);
            }
        }
        a.on_commands_total(400);
        a.tick(t(4.0));
        assert_eq!(a.take_window().unwrap().verdict, Verdict::Unshown);
    }

    #[test]
    fn pulses_sent_before_a_new_console_took_its_first_are_not_counted() {
        let mut a = Adapter::new(80, 30, 15.0, 2.0).starting_low();
        let t = |s: f64| Time::from_nanos((s * 1e9) as u64);
        a.on_consoles(1);
        // Its streams take 9 pulses to open: the first it is shown is pulse 10, then all.
        let mut shown = 0;
        for k in 1..=15u32 {
            let p = a.on_sent(t(f64::from(k) / 15.0));
            if p >= 10 {
                shown += 1;
                a.on_shown(shown, p);
            }
        }
        a.on_commands_total(100);
        a.tick(t(1.1));
        let w = a.take_window().unwrap();
        assert_eq!(
            (w.verdict, w.shown, w.due),
            (Verdict::Healthy, 6, 6),
            "{w:?}"
        );
    }
}
