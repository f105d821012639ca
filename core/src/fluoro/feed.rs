//! What the fluoroscopy link sends next, per console and per slot (plane × kind): the send
//! policy as a sans-IO state machine, driven by the link's shell with the time and the offers.
//!
//! The rules (issue #7, `docs/fluoroscopy.md`), each a test below in simulated time:
//! - **latest wins**: only the newest offered frame is ever started; every frame offered while
//!   another was in flight or waiting and then replaced is counted `superseded`;
//! - **a few in flight, as the path needs** ([`Feed::set_max_in_flight`], 1 by default): a
//!   frame is started only while fewer than that many are unfinished (acknowledged whole by the
//!   console, or abandoned), so little waits in a send buffer. With one, a slot sends one frame
//!   per round trip at best: about 6 a second at 150 ms (`intercontinental`, docs/netem.md);
//! - **the newest done makes the older worthless**: a frame still in flight when a newer one
//!   was acknowledged is reset;
//! - **reset on stall**: a frame still in flight `stall` after it started is abandoned (reset)
//!   as soon as a newer one is waiting, never before: the newest frame always arrives, however
//!   slowly (a roadmap, a replay's last frame);
//! - a console that joins gets the current frame of the slot at once.
//!
//! The shell ([`gateway-link`'s video server]) calls [`Feed::offer`] when the relay offers a
//! frame, [`Feed::poll`] whenever something happened or [`Feed::deadline`] passed, and
//! [`Feed::finished`] when a started frame was acknowledged or failed.

use std::collections::VecDeque;
use std::time::Duration;

use crate::time::Time;

/// What the shell must do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeedAction {
    /// Open a stream and send the frame with this sequence number (always the newest offered).
    Start(u64),
    /// Reset the stream of the frame in flight with this sequence number: it stalled and a newer
    /// frame waits. The next [`Feed::poll`] starts the newer one.
    Reset(u64),
}

/// Counters of one feed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FeedCounts {
    /// Frames acknowledged whole by the console.
    pub sent: u64,
    /// Frames replaced by a newer one before they started.
    pub superseded: u64,
    /// Frames abandoned: reset after a stall, or failed (the console stopped the stream).
    pub reset: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct InFlight {
    seq: u64,
    since: Time,
}

/// One console's feed of one slot.
#[derive(Debug, Clone)]
pub struct Feed {
    stall: Duration,
    /// The newest sequence number offered (None: nothing yet).
    newest: Option<u64>,
    /// The last sequence number started, or the one before the first this console may get.
    last: Option<u64>,
    /// Unfinished frames, oldest first.
    in_flight: VecDeque<InFlight>,
    max_in_flight: usize,
    /// The newest frame acknowledged whole.
    newest_done: Option<u64>,
    counts: FeedCounts,
}

impl Feed {
    /// A feed for a console that joins when `current` is the slot's newest offer (it gets that
    /// frame at once); `stall` is how long a frame may be in flight before a newer one may
    /// replace it.
    pub fn new(current: Option<u64>, stall: Duration) -> Self {
        Self {
            stall,
            newest: current,
            last: current.map(|s| s.saturating_sub(1)),
            in_flight: VecDeque::new(),
            max_in_flight: 1,
            newest_done: None,
            counts: FeedCounts::default(),
        }
    }

    /// Most frames in flight at once.
    pub const MAX_IN_FLIGHT: usize = 4;

    /// Allow up to `n` frames in flight (1 to [`Feed::MAX_IN_FLIGHT`]); those already in
    /// flight finish either way.
    pub fn set_max_in_flight(&mut self, n: usize) {
        self.max_in_flight = n.clamp(1, Self::MAX_IN_FLIGHT);
    }

    /// The relay offered frame `seq` (sequence numbers grow; an older one is ignored).
    pub fn offer(&mut self, seq: u64) {
        if self.newest.is_none_or(|n| seq > n) {
            self.newest = Some(seq);
        }
    }

    /// What to do now, if anything.
    pub fn poll(&mut self, now: Time) -> Option<FeedAction> {
        let newest = self.newest?;
        if let Some(&f) = self.in_flight.front() {
            let stalled = now.saturating_since(f.since) >= self.stall;
            let outdone = self.newest_done.is_some_and(|d| d > f.seq);
            if (stalled && newest > f.seq) || outdone {
                self.in_flight.pop_front();
                self.counts.reset += 1;
                return Some(FeedAction::Reset(f.seq));
            }
        }
        if self.in_flight.len() >= self.max_in_flight {
            return None;
        }
        if self.last.is_some_and(|l| newest <= l) {
            return None;
        }
        let skipped = newest - self.last.map_or(1, |l| l + 1);
        self.counts.superseded += skipped;
        self.last = Some(newest);
        self.in_flight.push_back(InFlight {
            seq: newest,
            since: now,
        });
        Some(FeedAction::Start(newest))
    }

    /// The frame `seq` that was started is done: acknowledged whole (`ok`) or failed.
    pub fn finished(&mut self, seq: u64, ok: bool) {
        if let Some(i) = self.in_flight.iter().position(|f| f.seq == seq) {
            self.in_flight.remove(i);
            if ok {
                self.counts.sent += 1;
                self.newest_done = self.newest_done.max(Some(seq));
            } else {
                self.counts.reset += 1;
            }
        }
    }

    /// When to poll again without news: the stall deadline of the frame in flight while a
    /// newer one waits (None: only an offer or a finished frame can change anything).
    pub fn deadline(&self) -> Option<Time> {
        let f = self.in_flight.front()?;
        (self.newest? > f.seq).then(|| f.since + self.stall)
    }

    /// The oldest sequence number in flight, if any.
    pub fn in_flight(&self) -> Option<u64> {
        self.in_flight.front().map(|f| f.seq)
    }

    /// The counters.
    pub fn counts(&self) -> FeedCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STALL: Duration = Duration::from_secs(1);

    fn ms(v: u64) -> Time {
        Time::from_millis(v)
    }

    #[test]
    fn only_the_newest_is_started_and_one_at_a_time() {
        let mut f = Feed::new(None, STALL);
        assert_eq!(f.poll(ms(0)), None, "nothing offered");
        f.offer(1);
        assert_eq!(f.poll(ms(0)), Some(FeedAction::Start(1)));
        for seq in 2..=10 {
            f.offer(seq);
            assert_eq!(f.poll(ms(seq)), None, "one in flight: nothing else starts");
        }
        f.finished(1, true);
        assert_eq!(f.poll(ms(20)), Some(FeedAction::Start(10)), "latest wins");
        f.finished(10, true);
        assert_eq!(f.poll(ms(30)), None, "nothing newer");
        assert_eq!(
            f.counts(),
            FeedCounts {
                sent: 2,
                superseded: 8,
                reset: 0
            }
        );
    }

    #[test]
    fn a_stalled_frame_is_reset_only_once_a_newer_one_waits() {
        let mut f = Feed::new(None, STALL);
        f.offer(1);
        assert_eq!(f.poll(ms(0)), Some(FeedAction::Start(1)));
        // Stalled for ten seconds, but nothing newer: it is the newest, so it keeps going.
        assert_eq!(f.deadline(), None);
        assert_eq!(f.poll(ms(10_000)), None);
        // A newer frame at 10 s: the stall is long past, reset at once.
        f.offer(2);
        assert_eq!(f.poll(ms(10_000)), Some(FeedAction::Reset(1)));
        assert_eq!(f.poll(ms(10_000)), Some(FeedAction::Start(2)));
        // The newer one gets its own full stall time.
        f.offer(3);
        assert_eq!(f.deadline(), Some(ms(11_000)));
        assert_eq!(f.poll(ms(10_999)), None, "not before the stall");
        assert_eq!(f.poll(ms(11_000)), Some(FeedAction::Reset(2)));
        assert_eq!(f.poll(ms(11_000)), Some(FeedAction::Start(3)));
        // A late acknowledgement of a reset frame changes nothing.
        f.finished(2, true);
        assert_eq!(f.in_flight(), Some(3));
        f.finished(3, true);
        assert_eq!(f.counts().reset, 2);
        assert_eq!(f.counts().sent, 1);
    }

    #[test]
    fn a_console_that_joins_gets_the_current_frame_and_not_the_old_ones() {
        let mut f = Feed::new(Some(41), STALL);
        assert_eq!(f.poll(ms(0)), Some(FeedAction::Start(41)));
        f.finished(41, false);
        assert_eq!(f.counts().reset, 1, "a failed frame counts as abandoned");
        assert_eq!(
            f.counts().superseded,
            0,
            "frames before it joined are not its own"
        );
        f.offer(40);
        assert_eq!(f.poll(ms(1)), None, "an older offer is ignored");
    }

    /// Offers at a steady rate over a link that takes `transfer` per frame: every offer is
    /// accounted for exactly once, never more than the maximum is in flight, and the newest offer
    /// is the last one started.
    #[test]
    fn every_offer_is_sent_superseded_or_reset_exactly_once() {
        for (period, transfer, stall, max) in [
            (10, 3, 1000, 1),
            (10, 35, 1000, 1),
            (66, 1500, 1000, 1),
            (66, 150, 1000, 3),
            (10, 35, 1000, 4),
            (66, 1500, 1000, 4),
        ] {
            let mut f = Feed::new(None, Duration::from_millis(stall));
            f.set_max_in_flight(max);
            let mut done_at: Vec<(u64, u64)> = Vec::new();
            let offers = 200;
            let mut t = 0;
            while t < offers * period + 10 * transfer + 2 * stall {
                if t % period == 0 && t / period < offers {
                    f.offer(t / period + 1);
                }
                for &(seq, _) in done_at.iter().filter(|(_, at)| *at <= t) {
                    f.finished(seq, true);
                }
                done_at.retain(|(_, at)| *at > t);
                while let Some(a) = f.poll(ms(t)) {
                    match a {
                        FeedAction::Start(seq) => done_at.push((seq, t + transfer)),
                        FeedAction::Reset(seq) => done_at.retain(|(s, _)| *s != seq),
                    }
                    assert!(f.in_flight.len() <= max, "never more than {max} in flight");
                }
                t += 1;
            }
            let c = f.counts();
            assert_eq!(c.sent + c.superseded + c.reset, offers, "{c:?}");
            assert_eq!(f.last, Some(offers), "the newest was started");
            assert!(c.sent >= 1);
        }
    }

    #[test]
    fn on_a_long_path_frames_go_out_a_period_apart_and_a_newer_done_resets_the_older() {
        // 150 ms per frame (a round trip), one offered every 66 ms.
        let mut one = Feed::new(None, STALL);
        let mut three = Feed::new(None, STALL);
        three.set_max_in_flight(3);
        let run = |f: &mut Feed| {
            let mut done_at: Vec<(u64, u64)> = Vec::new();
            for t in 0..6600u64 {
                if t % 66 == 0 {
                    f.offer(t / 66 + 1);
                }
                for &(seq, _) in done_at.iter().filter(|(_, at)| *at <= t) {
                    f.finished(seq, true);
                }
                done_at.retain(|(_, at)| *at > t);
                while let Some(a) = f.poll(ms(t)) {
                    if let FeedAction::Start(seq) = a {
                        done_at.push((seq, t + 150));
                    }
                }
            }
            f.counts().sent
        };
        // 6.6 s: one in flight sends one frame per 150 ms at best (about 44); three send nearly
        // every one of the 100 offered.
        let (a, b) = (run(&mut one), run(&mut three));
        assert!(a <= 45, "{a}");
        assert!(b >= 95, "{b}");

        // Frames 1 and 2 in flight; 2 is acknowledged first: 1 is worthless and reset.
        let mut f = Feed::new(None, STALL);
        f.set_max_in_flight(2);
        f.offer(1);
        assert_eq!(f.poll(ms(0)), Some(FeedAction::Start(1)));
        f.offer(2);
        assert_eq!(f.poll(ms(66)), Some(FeedAction::Start(2)));
        f.offer(3);
        assert_eq!(f.poll(ms(132)), None, "two in flight: the third waits");
        f.finished(2, true);
        assert_eq!(f.poll(ms(140)), Some(FeedAction::Reset(1)));
        assert_eq!(f.poll(ms(140)), Some(FeedAction::Start(3)));
        f.finished(1, true);
        assert_eq!(
            f.counts().sent,
            1,
            "a late acknowledgement of a reset frame is not counted"
        );
    }
}
