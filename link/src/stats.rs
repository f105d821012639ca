//! Bounded statistics for long-running loops: a fixed-size histogram, never a growing vector.
//!
//! The gateways used to push every control period, round trip and encode time into a `Vec` and
//! sort it at exit (the site's 500 Hz period log alone was ~350 MB a day; issue #12). An
//! [`hdrhistogram::Histogram`] with 3 significant figures over 1 µs … 1 h holds the same
//! percentiles within 0.1 % in a few tens of kilobytes, however long the gateway runs.

use hdrhistogram::Histogram;

/// Highest value tracked, in the unit the caller records (values above are clamped to it).
const HIGHEST: u64 = 3_600_000_000;

/// A latency or period distribution in microseconds, reported in the caller's unit.
#[derive(Debug, Clone)]
pub struct Distribution {
    hist: Histogram<u64>,
    /// What one recorded unit is worth in the reported unit (e.g. 1e-3 for µs → ms).
    scale: f64,
}

impl Distribution {
    /// Values recorded in microseconds, reported in milliseconds.
    pub fn millis() -> Self {
        Self::with_scale(1e-3)
    }

    /// Values recorded and reported in microseconds.
    pub fn micros() -> Self {
        Self::with_scale(1.0)
    }

    fn with_scale(scale: f64) -> Self {
        // 1 ≤ value ≤ HIGHEST with 3 significant figures: constant bounds that hdrhistogram
        // accepts (low ≥ 1, high ≥ 2·low, sigfig ≤ 5), so this cannot fail at run time.
        let hist = Histogram::new_with_bounds(1, HIGHEST, 3).expect("constant, valid bounds");
        Self { hist, scale }
    }

    /// Record a value given in microseconds (non-finite or negative values count as 0 µs;
    /// values past an hour as an hour).
    pub fn record_us(&mut self, us: f64) {
        let v = if us.is_finite() && us > 0.0 {
            (us.round() as u64).clamp(1, HIGHEST)
        } else {
            1
        };
        self.hist.saturating_record(v);
    }

    /// Record a value given in milliseconds.
    pub fn record_ms(&mut self, ms: f64) {
        self.record_us(ms * 1e3);
    }

    /// How many values were recorded.
    pub fn len(&self) -> u64 {
        self.hist.len()
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.hist.is_empty()
    }

    /// The value at quantile `q` (0 … 1) in the reported unit; NaN when empty.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.hist.is_empty() {
            return f64::NAN;
        }
        self.hist.value_at_quantile(q) as f64 * self.scale
    }

    /// The largest value recorded, in the reported unit; NaN when empty.
    pub fn max(&self) -> f64 {
        if self.hist.is_empty() {
            return f64::NAN;
        }
        self.hist.max() as f64 * self.scale
    }

    /// p50, p99 and max (NaN when empty): the triple the reports carry.
    pub fn p50_p99_max(&self) -> [f64; 3] {
        [self.quantile(0.5), self.quantile(0.99), self.max()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_within_a_tenth_of_a_percent_and_memory_does_not_grow() {
        let mut d = Distribution::millis();
        assert!(d.quantile(0.5).is_nan());
        for i in 1..=100_000u64 {
            d.record_us(i as f64);
        }
        assert_eq!(d.len(), 100_000);
        let [p50, p99, max] = d.p50_p99_max();
        assert!((p50 - 50.0).abs() / 50.0 < 1e-3, "{p50}");
        assert!((p99 - 99.0).abs() / 99.0 < 1e-3, "{p99}");
        assert!((max - 100.0).abs() / 100.0 < 1e-3, "{max}");
        let before = d.hist.distinct_values();
        for _ in 0..1_000_000 {
            d.record_us(42.0);
        }
        assert_eq!(
            d.hist.distinct_values(),
            before,
            "counts grow, storage does not"
        );
    }

    #[test]
    fn nonsense_values_are_clamped_not_panicking() {
        let mut d = Distribution::micros();
        for v in [f64::NAN, f64::INFINITY, -5.0, 1e30] {
            d.record_us(v);
        }
        assert_eq!(d.len(), 4);
        // Clamped to the tracked range (the histogram reports a bucket's upper edge: within its
        // 0.1 % resolution of the bound).
        assert!(d.max() <= HIGHEST as f64 * 1.001, "{}", d.max());
        assert_eq!(
            d.quantile(0.25),
            1.0,
            "NaN and negatives count as the floor"
        );
    }
}
