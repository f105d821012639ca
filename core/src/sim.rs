//! A deterministic simulated link, for driving the sans-IO core in simulated time.
//!
//! Like quinn-proto's test `Pair`, it has no clock of its own: the caller sends at `now`, asks
//! when the next message is due ([`SimLink::next_delivery`]) and collects it. Impairments
//! (delay, jitter, loss, burst loss, duplication, reordering, blackouts) are drawn from a seeded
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
        }
    }
}

/// One direction of a simulated link carrying messages of type `T`.
#[derive(Debug, Clone)]
pub struct SimLink<T> {
    profile: LinkProfile,
    rng: SimRng,
    in_bad_state: bool,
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

    fn one_way(&mut self) -> Duration {
        let jitter = self.profile.jitter.as_secs_f64() * self.rng.uniform();
        let mut d = self.profile.delay + Duration::from_secs_f64(jitter);
        if self.rng.chance(self.profile.reorder) {
            d += self.profile.reorder_extra;
        }
        d
    }

    /// Send `msg` at `now`.
    pub fn send(&mut self, now: Time, msg: T) {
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
        let copies = if self.rng.chance(self.profile.duplicate) {
            2
        } else {
            1
        };
        for _ in 0..copies {
            let at = now + self.one_way();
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

    impl Time {
        fn from_secs_f64_for_tests(s: f64) -> Time {
            Time::from_nanos((s * 1e9) as u64)
        }
    }
}
