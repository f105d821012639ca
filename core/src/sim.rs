//! A deterministic simulated link, for driving the sans-IO core in simulated time.
//!
//! Like quinn-proto's test `Pair`, it has no clock of its own: the caller sends at `now`, asks
//! when the next message is due ([`SimLink::next_delivery`]) and collects it. Impairments
//! (delay with a jitter distribution and correlation, loss, burst loss, duplication, reordering,
//! a rate limit, blackouts) are drawn from a seeded
//! [`SimRng`], so a run repeats exactly from its seed. The randomness is the test's, never the
//! supervisor's.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::time::Duration;

use crate::time::Time;

/// SplitMix64 (Steele, Lea & Flood 2014): tiny, fast, and good enough for test impairments.
#[derive(Debug, Clone)]
pub struct SimRng(u64);

impl SimRng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        SimRng(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.uniform() < p
    }
}

/// How the delay varies around its base (netem's `distribution`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Jitter {
    /// Uniform in [0, jitter) added to the delay.
    #[default]
    Uniform,
    /// Normal with standard deviation `jitter` around the delay (clamped at zero).
    Normal,
    /// Pareto (α = 3) scaled by `jitter`, zero-mean around the delay: a heavy right tail, as
    /// netem's `pareto` table gives (clamped at zero).
    Pareto,
}

/// Impairments of one direction.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkProfile {
    /// Base one-way delay.
    pub delay: Duration,
    /// Uniform jitter added to the delay, in [0, jitter).
    pub jitter: Duration,
    /// Independent loss probability.
    pub loss: f64,
    /// Gilbert–Elliott burst loss: probability of entering the bad state per packet, and of
    /// leaving it; in the bad state every packet is lost.
    pub burst: Option<(f64, f64)>,
    /// Probability that a packet is duplicated (the copy gets its own delay).
    pub duplicate: f64,
    /// Probability that a packet is held back by `reorder_extra` (so later ones overtake it).
    pub reorder: f64,
    /// Extra delay of a held-back packet.
    pub reorder_extra: Duration,
    /// Intervals during which everything is dropped (at delivery time, so packets in flight
    /// when a blackout starts are lost too).
    pub blackouts: Vec<(Time, Time)>,
    /// The jitter's distribution.
    pub distribution: Jitter,
    /// Correlation of successive jitter draws in [0, 1) (netem: `delay … correlation`): each
    /// draw is `c·previous + (1 − c)·fresh`.
    pub correlation: f64,
    /// Link rate, bits/s (netem `rate`): packets leave one after another at this rate, then
    /// take the delay. None: unlimited.
    pub rate_bps: Option<f64>,
    /// Longest queue behind the rate limit before packets are tail-dropped (netem `limit`).
    pub queue_limit: Duration,
    /// Jitter never reorders: a packet not picked for `reorder` is delivered no earlier than the
    /// one sent before it (a WAN path's FIFO queues; netem reorders with jitter unless given a
    /// rate or a FIFO child). Reordering then comes only from `reorder`.
    pub preserve_order: bool,
}

impl Default for LinkProfile {
    fn default() -> Self {
        Self {
            delay: Duration::from_millis(10),
            jitter: Duration::ZERO,
            loss: 0.0,
            burst: None,
            duplicate: 0.0,
            reorder: 0.0,
            reorder_extra: Duration::from_millis(20),
            blackouts: Vec::new(),
            distribution: Jitter::Uniform,
            correlation: 0.0,
            rate_bps: None,
            queue_limit: Duration::from_millis(200),
            preserve_order: false,
        }
    }
}

/// One direction of a simulated link carrying messages of type `T`.
#[derive(Debug, Clone)]
pub struct SimLink<T> {
    profile: LinkProfile,
    rng: SimRng,
    in_bad_state: bool,
    last_jitter: f64,
    link_free_at: Time,
    last_in_order: Time,
    order: u64,
    queue: BinaryHeap<Reverse<(Time, u64, Slot<T>)>>,
    /// Messages sent.
    pub sent: u64,
    /// Messages dropped (loss, burst, blackout).
    pub dropped: u64,
}

/// Wrapper so that the heap orders by time and insertion only.
#[derive(Debug, Clone)]
struct Slot<T>(T);

impl<T> PartialEq for Slot<T> {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}
impl<T> Eq for Slot<T> {}
impl<T> PartialOrd for Slot<T> {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl<T> Ord for Slot<T> {
    fn cmp(&self, _: &Self) -> std::cmp::Ordering {
        std::cmp::Ordering::Equal
    }
}

impl<T: Clone> SimLink<T> {
    /// A link with the given impairments and seed.
    pub fn new(profile: LinkProfile, seed: u64) -> Self {
        Self {
            profile,
            rng: SimRng::new(seed),
            in_bad_state: false,
            last_jitter: 0.0,
            link_free_at: Time::ZERO,
            last_in_order: Time::ZERO,
            order: 0,
            queue: BinaryHeap::new(),
            sent: 0,
            dropped: 0,
        }
    }

    /// The impairments (mutable, so a test can change them mid-run).
    pub fn profile_mut(&mut self) -> &mut LinkProfile {
        &mut self.profile
    }

    /// One draw of the jitter distribution, in units of `jitter`.
    fn jitter_draw(&mut self) -> f64 {
        let fresh = match self.profile.distribution {
            Jitter::Uniform => self.rng.uniform(),
            Jitter::Normal => {
                // Box–Muller.
                let (u1, u2) = (self.rng.uniform().max(1e-12), self.rng.uniform());
                (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            }
            Jitter::Pareto => {
                // X ~ Pareto(α = 3, x_m = 1), E[X] = 1.5, so X − 1.5 has mean zero.
                let u = self.rng.uniform().max(1e-12);
                u.powf(-1.0 / 3.0) - 1.5
            }
        };
        if self.profile.correlation > 0.0 {
            let c = self.profile.correlation.min(0.999);
            self.last_jitter = c * self.last_jitter + (1.0 - c) * fresh;
            self.last_jitter
        } else {
            fresh
        }
    }

    /// The one-way delay, and whether the packet was picked for reordering.
    fn one_way(&mut self) -> (Duration, bool) {
        let jitter = self.profile.jitter.as_secs_f64() * self.jitter_draw();
        let base = self.profile.delay.as_secs_f64();
        let mut d = Duration::from_secs_f64((base + jitter).max(0.0));
        let reordered = self.rng.chance(self.profile.reorder);
        if reordered {
            d += self.profile.reorder_extra;
        }
        (d, reordered)
    }

    /// Send `msg` at `now`.
    pub fn send(&mut self, now: Time, msg: T) {
        self.send_sized(now, msg, 0);
    }

    /// Send `msg` of `bytes` bytes at `now` (the size matters only under a rate limit).
    pub fn send_sized(&mut self, now: Time, msg: T, bytes: usize) {
        self.sent += 1;
        if let Some((enter, leave)) = self.profile.burst {
            self.in_bad_state = if self.in_bad_state {
                !self.rng.chance(leave)
            } else {
                self.rng.chance(enter)
            };
            if self.in_bad_state {
                self.dropped += 1;
                return;
            }
        }
        if self.rng.chance(self.profile.loss) {
            self.dropped += 1;
            return;
        }
        let departs = match self.profile.rate_bps {
            Some(rate) if rate > 0.0 => {
                let start = self.link_free_at.max(now);
                let done = start + Duration::from_secs_f64(bytes as f64 * 8.0 / rate);
                if done.saturating_since(now) > self.profile.queue_limit {
                    self.dropped += 1;
                    return;
                }
                self.link_free_at = done;
                done
            }
            _ => now,
        };
        let copies = if self.rng.chance(self.profile.duplicate) {
            2
        } else {
            1
        };
        for _ in 0..copies {
            let (d, reordered) = self.one_way();
            let mut at = departs + d;
            if self.profile.preserve_order && !reordered {
                at = at.max(self.last_in_order);
                self.last_in_order = at;
            }
            self.order += 1;
            self.queue
                .push(Reverse((at, self.order, Slot(msg.clone()))));
        }
    }

    /// When the next message is due, if any is in flight.
    pub fn next_delivery(&self) -> Option<Time> {
        self.queue.peek().map(|Reverse((t, _, _))| *t)
    }

    /// The next message due at or before `now`; messages due inside a blackout are dropped.
    pub fn deliver(&mut self, now: Time) -> Option<T> {
        loop {
            let due = self.next_delivery()?;
            if due > now {
                return None;
            }
            let Reverse((at, _, Slot(msg))) = self.queue.pop()?;
            if self
                .profile
                .blackouts
                .iter()
                .any(|(a, b)| at >= *a && at < *b)
            {
                self.dropped += 1;
                continue;
            }
            return Some(msg);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_run() {
        let profile = LinkProfile {
            jitter: Duration::from_millis(5),
            loss: 0.1,
            duplicate: 0.1,
            reorder: 0.1,
            ..Default::default()
        };
        let run = |seed| {
            let mut link = SimLink::new(profile.clone(), seed);
            for i in 0..1000u64 {
                link.send(Time::from_millis(i), i);
            }
            let mut out = Vec::new();
            while let Some(m) = link.deliver(Time::from_secs_f64_for_tests(10.0)) {
                out.push(m);
            }
            out
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        let r = run(7);
        assert!(r.len() > 850 && r.len() < 1050, "{}", r.len());
        assert!(r.windows(2).any(|w| w[1] < w[0]), "some reordering");
    }

    #[test]
    fn blackouts_drop_in_flight_packets() {
        let profile = LinkProfile {
            delay: Duration::from_millis(10),
            blackouts: vec![(Time::from_millis(100), Time::from_millis(200))],
            ..Default::default()
        };
        let mut link = SimLink::new(profile, 1);
        for ms in [85, 95, 150, 195, 250] {
            link.send(Time::from_millis(ms), ms);
        }
        let mut got = Vec::new();
        while let Some(m) = link.deliver(Time::from_millis(1000)) {
            got.push(m);
        }
        assert_eq!(got, vec![85, 195, 250]);
    }

    #[test]
    fn distributions_rate_and_correlation_behave_like_netem() {
        let delays = |distribution, correlation| {
            let profile = LinkProfile {
                delay: Duration::from_millis(50),
                jitter: Duration::from_millis(10),
                distribution,
                correlation,
                ..Default::default()
            };
            let mut link = SimLink::new(profile, 3);
            (0..20_000u64)
                .map(|i| {
                    let t = Time::from_millis(i * 1000);
                    link.send(t, i);
                    let due = link.next_delivery().unwrap();
                    let _ = link.deliver(due);
                    due.saturating_since(t).as_secs_f64() * 1e3
                })
                .collect::<Vec<f64>>()
        };
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let sd = |v: &[f64]| {
            let m = mean(v);
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        let normal = delays(Jitter::Normal, 0.0);
        assert!((mean(&normal) - 50.0).abs() < 0.3, "{}", mean(&normal));
        assert!((sd(&normal) - 10.0).abs() < 0.3, "{}", sd(&normal));
        let pareto = delays(Jitter::Pareto, 0.0);
        let max = pareto.iter().cloned().fold(0.0, f64::max);
        assert!(max > 50.0 + 5.0 * 10.0, "heavy tail: max {max}");
        let lag1 = |v: &[f64]| {
            let m = mean(v);
            let num: f64 = v.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum();
            num / v.iter().map(|x| (x - m).powi(2)).sum::<f64>()
        };
        let corr = delays(Jitter::Normal, 0.8);
        assert!(lag1(&corr) > 0.7, "{}", lag1(&corr));
        assert!(lag1(&normal).abs() < 0.05);

        // 1 Mbit/s: 125-byte packets every 0.5 ms queue up (each takes 1 ms); once the queue is
        // longer than 50 ms, about every second one is tail-dropped: ~150 of 200 get through,
        // the last ~150 ms after the first.
        let profile = LinkProfile {
            delay: Duration::ZERO,
            rate_bps: Some(1e6),
            queue_limit: Duration::from_millis(50),
            ..Default::default()
        };
        let mut link = SimLink::new(profile, 1);
        for i in 0..200u64 {
            link.send_sized(Time::from_micros(i * 500), i, 125);
        }
        let mut got = Vec::new();
        let mut t = Time::ZERO;
        while let Some(next) = link.next_delivery() {
            t = next;
            got.push(link.deliver(t).unwrap());
        }
        assert!(got.len() > 140 && got.len() < 160, "{}", got.len());
        assert!(t >= Time::from_millis(140), "{t:?}");
        assert_eq!(link.dropped as usize, 200 - got.len());
    }

    impl Time {
        fn from_secs_f64_for_tests(s: f64) -> Time {
            Time::from_nanos((s * 1e9) as u64)
        }
    }
}
