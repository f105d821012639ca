//! A console's round trip from the site's participants list (issue #18): the list says, for each
//! console, the highest sequence number the site heard from it and how long before the list it
//! arrived ([`Echo`]); the console knows when it sent that number. An observer through routers
//! has no other round trip: the site's clock probes go to the authority holder only, and its
//! fluoroscopy comes through the routers, not on a QUIC connection of its own whose estimate it
//! could read.
//!
//! `rtt = list arrival − send time of echo.seq − echo.held_us`. The list is built at the site's
//! tick and the held time counts from when the site's loop took the message, so a sample is
//! high by at most one of the site's ticks (2 ms at 500 Hz) plus the list's publishing.

use std::collections::VecDeque;
use std::time::Duration;

use crate::gate::heard::Echo;
use crate::time::Time;

/// Send times kept: 512, 102 s of observer beats (every 200 ms) or 2.5 s of commands at 200 Hz;
/// an echo of a number older than that is not timed.
pub const KEPT: usize = 512;

/// Send times of a console's numbered messages, and the round trips their echoes give.
#[derive(Debug, Clone, Default)]
pub struct EchoRtt {
    sent: VecDeque<(u64, Time)>,
    last_timed: Option<u64>,
}

impl EchoRtt {
    /// No message sent yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Message `seq` went out at `at` (sequence numbers rise; a lower or repeated one is not
    /// kept).
    pub fn on_sent(&mut self, seq: u64, at: Time) {
        if self.sent.back().is_some_and(|(s, _)| *s >= seq) {
            return;
        }
        if self.sent.len() == KEPT {
            self.sent.pop_front();
        }
        self.sent.push_back((seq, at));
    }

    /// A participants list arrived at `at` with `echo` for this console: the round trip, if
    /// that number was sent here, is still kept, and was not timed before (the list goes out
    /// several times a second; one number is timed once). None for an echo that would make
    /// the round trip negative: the site's figures are not trusted past what they can be.
    pub fn on_echo(&mut self, at: Time, echo: &Echo) -> Option<Duration> {
        if self.last_timed.is_some_and(|s| echo.seq <= s) {
            return None;
        }
        let i = self
            .sent
            .binary_search_by_key(&echo.seq, |(s, _)| *s)
            .ok()?;
        let sent = self.sent[i].1;
        let held = Duration::from_micros(u64::from(echo.held_us));
        if at < sent {
            return None;
        }
        let rtt = at.saturating_since(sent).checked_sub(held)?;
        self.last_timed = Some(echo.seq);
        Some(rtt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Time {
        Time::from_nanos(n * 1_000_000)
    }

    #[test]
    fn the_round_trip_is_the_lists_arrival_less_the_send_time_less_the_sites_hold() {
        let mut e = EchoRtt::new();
        for i in 1..=10 {
            e.on_sent(i, ms(50 * i));
        }
        // Beat 4 went out at 200 ms, the site held it 30 ms before the list, the list came at
        // 270 ms: 40 ms of path.
        let echo = Echo {
            seq: 4,
            held_us: 30_000,
        };
        assert_eq!(e.on_echo(ms(270), &echo), Some(Duration::from_millis(40)));
        // The next list says the same number: not timed again; an older one neither.
        assert_eq!(e.on_echo(ms(520), &echo), None);
        let older = Echo { seq: 3, ..echo };
        assert_eq!(e.on_echo(ms(530), &older), None);
        let newer = Echo {
            seq: 9,
            held_us: 1_500,
        };
        assert_eq!(
            e.on_echo(ms(460), &newer),
            Some(Duration::from_micros(8_500))
        );
    }

    #[test]
    fn an_echo_that_cannot_be_timed_gives_nothing() {
        let mut e = EchoRtt::new();
        e.on_sent(5, ms(100));
        // A number never sent here, one held longer than the time since it was sent, and one
        // "arriving" before it was sent.
        assert_eq!(e.on_echo(ms(200), &Echo { seq: 6, held_us: 0 }), None);
        let too_long = Echo {
            seq: 5,
            held_us: 200_000,
        };
        assert_eq!(e.on_echo(ms(200), &too_long), None);
        assert_eq!(e.on_echo(ms(50), &Echo { seq: 5, held_us: 0 }), None);
        // It stays bounded however many are sent, and forgets the oldest.
        for i in 6..6 + 2 * KEPT as u64 {
            e.on_sent(i, ms(100 + i));
        }
        assert_eq!(e.sent.len(), KEPT);
        assert_eq!(e.on_echo(ms(10_000), &Echo { seq: 6, held_us: 0 }), None);
        // A repeated or lower number is not kept over the one before it.
        let last = e.sent.back().copied();
        e.on_sent(7, ms(20_000));
        assert_eq!(e.sent.back().copied(), last);
    }
}
