//! How old a message from the site is at the least, as a console can tell without a clock sync
//! (issue #18: a router may hold the site's messages back, or replay older messages of the same
//! run to a console that has nothing newer; both would otherwise be shown as live).
//!
//! The site's Accept carries the site's time when it signed it ([`Accept::site_time_ns`],
//! under its signature). It answers the console's fresh Hello, so the site signed it no later
//! than the console received it. From then on the site's clock has run at least as long as the
//! console's, less the two clocks' drift ([`DRIFT_PPM`]). So at the console's `now` the site's
//! time is at least
//!
//! ```text
//! accept + (now − received) · (1 − drift)
//! ```
//!
//! and a message the site stamped `t` is at least that less `t` old, whatever the path did to
//! it. The bound never exceeds the true age (the path's delay only makes the true age larger),
//! so a fresh message is never refused; one at least [`MAX_AGE`] old is.
//!
//! Not `fluoro::clock::SiteClock`, the console's estimate of the site's clock from the states
//! themselves, which shows a frame's age: an estimate taken from the messages cannot tell that
//! all of them were held back; a bound from the Accept can.
//!
//! [`Accept::site_time_ns`]: super::site_to_remote::Accept::site_time_ns

use std::time::Duration;

use crate::time::Time;

/// A message from the site at least this old is refused: 2 s. Four times the console's own
/// stale limit (`console::SITE_STATE_STALE_AFTER`, 500 ms), so a slow path shows as a stale
/// site before anything is refused; the transport's lease (2 s), after which the site takes a
/// silent console as gone. On the harness's worst path, `satellite-lossy` (300 ms one way,
/// 10 % loss), QUIC's recovery delivers a few messages later than this: in one run 16 were
/// refused, and the oldest believed was 1.87 s old at the least; nothing a console should
/// show as live.
pub const MAX_AGE: Duration = Duration::from_secs(2);

/// How much faster the console's clock may run than the site's, ppm: 500, the frequency
/// tolerance NTP's clock discipline allows a computer clock (RFC 5905, appendix A.1.1,
/// `MAXFREQ`). After an hour without a new handshake, 1.8 s more age is let through.
pub const DRIFT_PPM: u64 = 500;

/// What a console knows of the site's clock from the Accept of its session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SiteClockBound {
    accept_ns: u64,
    received: Time,
}

/// A message refused as too old: at least `least_age` old at the console.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TooOld {
    /// Its age at the least.
    pub least_age: Duration,
}

impl SiteClockBound {
    /// The site signed an Accept at its time `accept_site_time_ns`, which the console had by
    /// its time `received` (a later time only makes the bound lower).
    pub fn new(accept_site_time_ns: u64, received: Time) -> Self {
        Self {
            accept_ns: accept_site_time_ns,
            received,
        }
    }

    /// The least age at the console's `now` of a message the site stamped `site_time_ns`.
    pub fn least_age(&self, now: Time, site_time_ns: u64) -> Duration {
        let since = now.saturating_since(self.received).as_nanos();
        let ran = since - since * u128::from(DRIFT_PPM) / 1_000_000;
        let site_now = self
            .accept_ns
            .saturating_add(u64::try_from(ran).unwrap_or(u64::MAX));
        Duration::from_nanos(site_now.saturating_sub(site_time_ns))
    }

    /// The message's least age at `now`, or [`TooOld`] if it is [`MAX_AGE`] or more.
    pub fn check(&self, now: Time, site_time_ns: u64) -> Result<Duration, TooOld> {
        let least_age = self.least_age(now, site_time_ns);
        if least_age >= MAX_AGE {
            Err(TooOld { least_age })
        } else {
            Ok(least_age)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn ms(n: u64) -> Time {
        Time::from_millis(n)
    }

    #[test]
    fn a_message_sent_after_the_accept_and_carried_quickly_is_young() {
        // The site signed the Accept at its 100 s; the console had it at its 5 s.
        let c = SiteClockBound::new(100 * S, ms(5_000));
        // 1 s later a state the site stamped 100.98 s: at least 20 ms old (less the drift).
        let age = c.least_age(ms(6_000), 100 * S + 980_000_000);
        assert!(
            age <= Duration::from_millis(20) && age >= Duration::from_micros(19_400),
            "{age:?}"
        );
        assert_eq!(c.check(ms(6_000), 100 * S + 980_000_000), Ok(age));
        // Stamped after what the bound says the site's clock reads (the path was quick, the
        // bound is low): no age at all, never negative.
        assert_eq!(c.least_age(ms(6_000), 101 * S), Duration::ZERO);
    }

    #[test]
    fn a_message_from_before_the_accept_replayed_is_refused() {
        let c = SiteClockBound::new(100 * S, ms(5_000));
        // A state of 3 s before the Accept, replayed to a console that has nothing newer.
        let refused = c.check(ms(5_010), 97 * S).unwrap_err();
        assert!(refused.least_age >= Duration::from_secs(3), "{refused:?}");
        // Just inside the limit passes.
        assert!(c.check(ms(5_000), 98 * S + 1).is_ok());
        assert!(c.check(ms(5_000), 98 * S).is_err());
    }

    #[test]
    fn a_message_held_back_on_the_way_is_refused_once_held_long_enough() {
        let c = SiteClockBound::new(100 * S, ms(5_000));
        // Stamped 10 s into the session, held back by a path: 1.9 s passes, 2.1 s does not.
        assert!(c.check(ms(16_900), 110 * S).is_ok());
        let refused = c.check(ms(17_100), 110 * S).unwrap_err();
        assert!(refused.least_age > Duration::from_secs(2), "{refused:?}");
    }

    #[test]
    fn the_drift_allowance_grows_with_the_time_since_the_accept() {
        let c = SiteClockBound::new(0, ms(0));
        // An hour later the bound is 1.8 s below the console's own elapsed time.
        let hour = 3_600 * S;
        let age = c.least_age(Time::from_nanos(hour), 0);
        assert_eq!(
            age,
            Duration::from_nanos(hour - hour / 1_000_000 * DRIFT_PPM)
        );
        assert_eq!(
            Duration::from_secs(3_600) - age,
            Duration::from_millis(1_800)
        );
    }

    #[test]
    fn the_bound_is_never_above_the_true_age() {
        // A site clock 400 ppm slower than the console's (within the allowance), the Accept
        // on a 0–300 ms path, messages on paths of 0–1.5 s: the bound stays at or below the
        // true age, and a true age under the limit (less the drift allowed) always passes.
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = |n: u64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed % n
        };
        for _ in 0..10_000 {
            // Console time c ↔ site time s: s = 50 s + (c − 0) · (1 − 400 ppm).
            let site_at = |c: u64| 50 * S + c - c / 1_000_000 * 400;
            let signed_at = next(60 * S);
            let received = signed_at + next(300_000_000);
            let clock = SiteClockBound::new(site_at(signed_at), Time::from_nanos(received));
            let stamped = received + next(3_600 * S);
            let arrived = stamped + next(1_500_000_000);
            let true_age = Duration::from_nanos(site_at(arrived) - site_at(stamped));
            let bound = clock.least_age(Time::from_nanos(arrived), site_at(stamped));
            assert!(bound <= true_age, "{bound:?} > {true_age:?}");
            assert!(clock
                .check(Time::from_nanos(arrived), site_at(stamped))
                .is_ok());
        }
    }
}
