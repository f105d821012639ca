//! The remote's estimate of site time, for a frame's age when shown.

use std::collections::VecDeque;
use std::time::Duration;

use crate::time::Time;

/// The remote's estimate of site time, from the state messages: each gives
/// `local_receive − site_time = offset + one-way delay`; the smallest of the recent ones, less
/// half the site-measured RTT, estimates the offset (symmetric paths assumed). Used only to show
/// a frame's age on the console; the supervisor computes its own from the site clock.
#[derive(Debug, Clone, Default)]
pub struct SiteClock {
    samples: VecDeque<i128>,
    half_rtt_ns: i128,
}

impl SiteClock {
    /// Samples kept (about 0.6 s of state at 100 Hz, so a clock step is followed quickly).
    const KEEP: usize = 64;

    /// A state stamped `site_ns` arrived at local time `local_ns`; the site measured `rtt_ns`.
    pub fn on_state(&mut self, site_ns: u64, local_ns: u64, rtt_ns: Option<u64>) {
        if self.samples.len() == Self::KEEP {
            self.samples.pop_front();
        }
        self.samples
            .push_back(i128::from(local_ns) - i128::from(site_ns));
        if let Some(r) = rtt_ns {
            self.half_rtt_ns = i128::from(r / 2);
        }
    }

    /// Local time of a site instant, ns (None before any state).
    pub fn to_local(&self, site: Time) -> Option<i128> {
        let min = self.samples.iter().min()?;
        Some(i128::from(site.as_nanos()) + min - self.half_rtt_ns)
    }

    /// Age at local time `local_ns` of something the site stamped `site` (clamped at zero).
    pub fn age(&self, site: Time, local_ns: u64) -> Option<Duration> {
        let at = self.to_local(site)?;
        let age = (i128::from(local_ns) - at).max(0);
        Some(Duration::from_nanos(age.min(i128::from(u64::MAX)) as u64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_site_clock_estimate_recovers_the_offset() {
        let mut c = SiteClock::default();
        assert_eq!(c.age(Time::from_nanos(5), 10), None);
        // Local clock = site + 7 s; one-way delay 20 ms ± 0..5 ms; RTT 40 ms.
        let offset = 7_000_000_000u64;
        let mut rng = crate::sim::SimRng::new(3);
        for k in 0..200u64 {
            let site = k * 10_000_000;
            let delay = 20_000_000 + (rng.uniform() * 5e6) as u64;
            c.on_state(site, site + offset + delay, Some(40_000_000));
        }
        let local = c.to_local(Time::from_nanos(1_000_000_000)).unwrap();
        let err = local - i128::from(1_000_000_000 + offset);
        assert!(err.abs() < 1_000_000, "{err} ns");
        // A frame captured at site 1.0 s, shown at local 1.0 s + offset + 65 ms: 65 ms old.
        let age = c
            .age(Time::from_nanos(1_000_000_000), 1_065_000_000 + offset)
            .unwrap();
        assert!((age.as_secs_f64() - 0.065).abs() < 0.001, "{age:?}");
    }
}
