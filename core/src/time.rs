//! Time as the core sees it: values handed in by the caller, never read from a clock.
//!
//! [`Time`] is a point on the *site's* monotonic clock, in nanoseconds since an arbitrary epoch
//! (the gateway's start). [`RemoteTime`] is a reading of the *remote's* clock as it stamped a
//! message; it is only ever compared with site time through the clock-offset estimate of
//! [`crate::latency::ClockSync`], never directly.

use std::ops::{Add, Sub};

use serde::{Deserialize, Serialize};
use std::time::Duration;

/// A point on the site's monotonic clock, nanoseconds since the site's epoch.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
pub struct Time(u64);

impl Time {
    /// The epoch.
    pub const ZERO: Time = Time(0);

    /// From nanoseconds since the epoch.
    pub const fn from_nanos(ns: u64) -> Self {
        Time(ns)
    }

    /// From microseconds since the epoch.
    pub const fn from_micros(us: u64) -> Self {
        Time(us * 1_000)
    }

    /// From milliseconds since the epoch.
    pub const fn from_millis(ms: u64) -> Self {
        Time(ms * 1_000_000)
    }

    /// Nanoseconds since the epoch.
    pub const fn as_nanos(self) -> u64 {
        self.0
    }

    /// Seconds since the epoch, for reports.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self − earlier`, or zero when `earlier` is later.
    pub fn saturating_since(self, earlier: Time) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }

    /// `self − other` as signed nanoseconds.
    pub fn signed_since(self, other: Time) -> i64 {
        (self.0 as i128 - other.0 as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
    }
}

/// `d` in nanoseconds, `u64::MAX` beyond (about 584 years).
fn saturating_nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl Add<Duration> for Time {
    type Output = Time;
    fn add(self, d: Duration) -> Time {
        Time(self.0.saturating_add(saturating_nanos(d)))
    }
}

impl Sub<Duration> for Time {
    type Output = Time;
    fn sub(self, d: Duration) -> Time {
        Time(self.0.saturating_sub(saturating_nanos(d)))
    }
}

/// A reading of the remote gateway's clock (nanoseconds on its own, unsynchronized timeline).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
pub struct RemoteTime(pub i64);

/// Saturating conversion of a duration to signed nanoseconds.
pub fn duration_nanos(d: Duration) -> i64 {
    d.as_nanos().min(i64::MAX as u128) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arithmetic_saturates_instead_of_wrapping() {
        let t = Time::from_millis(5);
        assert_eq!(t - Duration::from_secs(1), Time::ZERO);
        assert_eq!(
            Time::from_nanos(u64::MAX) + Duration::from_secs(1),
            Time::from_nanos(u64::MAX)
        );
        assert_eq!(Time::from_millis(3).saturating_since(t), Duration::ZERO);
        assert_eq!(Time::from_millis(3).signed_since(t), -2_000_000);
        assert_eq!(duration_nanos(Duration::MAX), i64::MAX);
    }
}
