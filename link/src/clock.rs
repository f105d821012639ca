//! The epoch clock: the one place where a gateway turns a clock reading into core's [`Time`].
//!
//! Core never reads a clock (its `clippy.toml` forbids it); the shells hand it `Time` values.
//! Every shell used to write its own `Time::from_nanos(epoch.elapsed().as_nanos() as u64)`
//! (about fifteen copies, issue #12); they now all hold an [`EpochClock`], so the conversion
//! (saturating before the epoch, saturating past `u64` nanoseconds ≈ 584 years) is one function.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use gateway_core::time::Time;

/// A monotonic clock counting from an epoch instant, in core's [`Time`].
#[derive(Debug, Clone, Copy)]
pub struct EpochClock {
    epoch: Instant,
}

impl EpochClock {
    /// A clock whose zero is `epoch`.
    pub fn new(epoch: Instant) -> Self {
        Self { epoch }
    }

    /// A clock whose zero is now.
    pub fn starting_now() -> Self {
        Self::new(Instant::now())
    }

    /// The instant time counts from.
    pub fn epoch(&self) -> Instant {
        self.epoch
    }

    /// Now.
    pub fn now(&self) -> Time {
        self.at(Instant::now())
    }

    /// The time of `instant` (zero before the epoch).
    pub fn at(&self, instant: Instant) -> Time {
        Time::from_nanos(nanos(
            instant.saturating_duration_since(self.epoch).as_nanos(),
        ))
    }

    /// The instant of time `t` (for timers in the shells: a deadline core returned).
    pub fn instant(&self, t: Time) -> Instant {
        self.epoch + Duration::from_nanos(t.as_nanos())
    }

    /// Nanoseconds since the epoch, as the wire's signed remote-clock value.
    pub fn signed_nanos(&self, instant: Instant) -> i64 {
        i64::try_from(instant.saturating_duration_since(self.epoch).as_nanos()).unwrap_or(i64::MAX)
    }
}

fn nanos(n: u128) -> u64 {
    u64::try_from(n).unwrap_or(u64::MAX)
}

/// Wall-clock nanoseconds since the Unix epoch (0 if the clock is before it): for recordings'
/// log times and file names, never for a safety decision.
pub fn unix_nanos() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| nanos(d.as_nanos()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_counts_from_the_epoch_and_saturates_before_it() {
        let epoch = Instant::now();
        let clock = EpochClock::new(epoch + Duration::from_secs(1));
        assert_eq!(clock.at(epoch), Time::ZERO);
        assert_eq!(
            clock.at(epoch + Duration::from_millis(1500)),
            Time::from_millis(500)
        );
        assert_eq!(
            clock.signed_nanos(epoch + Duration::from_secs(3)),
            2_000_000_000
        );
    }
}
