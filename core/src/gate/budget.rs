//! A budget for security records, so that a flood of forged packets cannot fill the recorder's
//! critical queue: at most [`Budget::PER_SECOND`] individual records per second, the rest
//! counted into the next one that is written.

use std::time::Duration;

use crate::time::Time;

/// The per-second budget.
#[derive(Debug, Clone)]
pub struct Budget {
    window_start: Time,
    in_window: u32,
    suppressed: u64,
}

impl Default for Budget {
    fn default() -> Self {
        Self {
            window_start: Time::ZERO,
            in_window: 0,
            suppressed: 0,
        }
    }
}

impl Budget {
    /// Records written individually per second (20: a forged-packet flood at line rate then
    /// costs the critical queue 20 entries a second, and every refusal is still counted).
    pub const PER_SECOND: u32 = 20;

    /// A security event at `at`: `Some(n)` to record it individually, `n` being how many
    /// similar events were not recorded since the last one; `None` to count it only.
    pub fn admit(&mut self, at: Time) -> Option<u64> {
        if at.saturating_since(self.window_start) >= Duration::from_secs(1) {
            self.window_start = at;
            self.in_window = 0;
        }
        if self.in_window >= Self::PER_SECOND {
            self.suppressed += 1;
            return None;
        }
        self.in_window += 1;
        Some(std::mem::take(&mut self.suppressed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_is_counted_not_recorded_one_by_one() {
        let mut b = Budget::default();
        let mut written = 0;
        // 10 000 events in one second.
        for i in 0..10_000u64 {
            if b.admit(Time::from_nanos(i * 100_000)).is_some() {
                written += 1;
            }
        }
        assert_eq!(written, Budget::PER_SECOND);
        // The next second's first record carries the count of what was not written.
        assert_eq!(
            b.admit(Time::from_millis(1000)),
            Some(10_000 - u64::from(Budget::PER_SECOND))
        );
    }
}
