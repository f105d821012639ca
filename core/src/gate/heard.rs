//! How well the site hears each console: the link health in the participants list (issue #15,
//! "a participants list with roles and link health").
//!
//! Every console sends a heartbeat the site can judge: the authority holder its commands at
//! its fixed rate, another operator console a command every 50 ms (refused as `NoAuthority`,
//! and counted), an observer a numbered beat every [`OBSERVER_BEAT_EVERY`]. Each is judged at
//! its role's [`Pace`]. The site judges them without trusting
//! anything the console says about itself: how
//! long since the last authenticated message, how many arrived in the last whole second, and,
//! from the gaps in their sequence numbers, how many were lost on the way. Only authenticated
//! envelopes count (the gate has checked their tag), so nobody can make another console look
//! healthy or sick.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::CertRole;
use crate::time::Time;

/// The window a rate and a loss are counted over: 1 s.
pub const WINDOW: Duration = Duration::from_secs(1);

/// Silent this long, a console is `late`: 100 ms, the command time-to-live (the holder's motion
/// stops after it; MISSION.md, MoveIt Servo's 0.1 s).
pub const LATE_AFTER: Duration = Duration::from_millis(100);

/// Silent this long, a console is `silent`: 500 ms, five command TTLs: staff see a console
/// silent well before its transport's lease (2 s by default) lets the site take it as gone.
pub const SILENT_AFTER: Duration = Duration::from_millis(500);

/// An observer console's beat period: 200 ms, five a second. An observer commands nothing, so
/// the site need not hear it at the command TTL: its beats only show its link in the
/// participants list and time its round trip ([`Echo`]). Through a router every beat the site
/// receives costs its uplink a transport acknowledgement: at twenty a second, 32 observers
/// grew the site's uplink by about 21 kB/s (248 packets/s, docs/scale.md), against the
/// issue's goal that it stay flat as observers join (issue #18).
pub const OBSERVER_BEAT_EVERY: Duration = Duration::from_millis(200);

/// More than this share of a window's commands lost, the link is `lossy`: 2 % (at 200 Hz, four
/// commands a second; the harness's `lossy-wifi` loses more).
pub const LOSSY_ABOVE: f64 = 0.02;

/// When a console of a role is `late` and when `silent`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pace {
    /// Silent this long, the console is `late`.
    pub late_after: Duration,
    /// Silent this long, the console is `silent`.
    pub silent_after: Duration,
}

impl Pace {
    /// A console that commands or may be granted command (operator, staff): [`LATE_AFTER`] and
    /// [`SILENT_AFTER`].
    pub const COMMANDING: Pace = Pace {
        late_after: LATE_AFTER,
        silent_after: SILENT_AFTER,
    };

    /// An observer: `late` after two beats missed (400 ms; a console beating on time from its
    /// 200 Hz loop is 200–205 ms apart, and this machine stalls a sleeping thread by up to
    /// ~65 ms now and then), `silent` after five (1 s), still before the transport's lease
    /// (2 s).
    pub const WATCHING: Pace = Pace {
        late_after: Duration::from_millis(2 * OBSERVER_BEAT_EVERY.as_millis() as u64),
        silent_after: Duration::from_millis(5 * OBSERVER_BEAT_EVERY.as_millis() as u64),
    };

    /// The pace a session of `role` is judged at.
    pub fn of(role: CertRole) -> Pace {
        match role {
            CertRole::Observer => Pace::WATCHING,
            _ => Pace::COMMANDING,
        }
    }
}

impl Default for Pace {
    fn default() -> Self {
        Pace::COMMANDING
    }
}

/// One console as heard.
#[derive(Debug, Clone, Default)]
pub struct Heard {
    pace: Pace,
    last: Option<Time>,
    /// The highest sequence number heard, and when it first came.
    newest: Option<(u64, Time)>,
    window: Option<Window>,
    done: Option<Counted>,
}

#[derive(Debug, Clone, Copy)]
struct Window {
    start: Time,
    received: u32,
    /// The highest sequence number before this window (the last window's highest), if any.
    before: Option<u64>,
    first: Option<u64>,
    highest: Option<u64>,
}

#[derive(Debug, Clone, Copy)]
struct Counted {
    end: Time,
    received: u32,
    sent: Option<u64>,
    highest: Option<u64>,
}

/// A console's link health as the participants list shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkHealth {
    /// Time since its last authenticated message, ms (none heard yet: none).
    pub heard_ms_ago: Option<u32>,
    /// Messages heard in the last whole window, per second.
    pub per_s: u32,
    /// Commands lost in the last whole window, percent (from the sequence numbers; none
    /// before a whole window with commands).
    pub loss_pct: Option<f32>,
    /// In a word.
    pub word: Health,
    /// The newest numbered message heard, for the console to time its round trip by.
    pub echo: Option<Echo>,
}

/// The highest sequence number a console sent that the site has heard (a command's or an
/// observer's beat), and how long before the list was built it arrived. The console knows when
/// it sent that number: the round trip is the list's arrival less that send time less
/// `held_us` (`crate::echo::EchoRtt`). Through routers it is the only round trip an observer
/// has (no probes, no video link of its own; issue #18). It counts from when the site's loop
/// took the message, up to one tick after it arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Echo {
    /// The sequence number.
    pub seq: u64,
    /// Time from its arrival to the list, µs (saturating at `u32::MAX`, 71 minutes).
    pub held_us: u32,
}

/// A console's link health in a word.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Health {
    /// Heard within its [`Pace::late_after`], at most 2 % lost.
    Good,
    /// More than [`LOSSY_ABOVE`] of the last second's commands lost.
    Lossy,
    /// Nothing for its [`Pace::late_after`] ([`LATE_AFTER`] for a commanding console).
    Late,
    /// Nothing for its [`Pace::silent_after`], or never heard.
    Silent,
}

impl Health {
    /// Every word, in code order (the wire's `u8`).
    pub const ALL: [Health; 4] = [Health::Good, Health::Lossy, Health::Late, Health::Silent];
}

impl Heard {
    /// A console not heard yet, judged at `pace`.
    pub fn new(pace: Pace) -> Self {
        Heard {
            pace,
            ..Heard::default()
        }
    }

    /// Whether any authenticated message of this console has arrived.
    pub fn ever(&self) -> bool {
        self.last.is_some()
    }

    /// When the newest authenticated message came, if any did.
    pub fn last(&self) -> Option<Time> {
        self.last
    }

    /// Whether nothing authenticated came for its pace's `silent_after` before `now` (or ever):
    /// the participants list's `silent`.
    pub fn silent(&self, now: Time) -> bool {
        self.last
            .is_none_or(|l| now.saturating_since(l) >= self.pace.silent_after)
    }

    /// An authenticated message arrived at `at`; `seq` is a command's sequence number.
    pub fn on_message(&mut self, at: Time, seq: Option<u64>) {
        self.roll(at);
        self.last = Some(self.last.map_or(at, |l| l.max(at)));
        let before = self.done.and_then(|d| d.highest);
        let w = self.window.get_or_insert(Window {
            start: at,
            received: 0,
            before,
            first: None,
            highest: None,
        });
        w.received = w.received.saturating_add(1);
        if let Some(seq) = seq {
            w.first.get_or_insert(seq);
            w.highest = Some(w.highest.map_or(seq, |h| h.max(seq)));
            if self.newest.is_none_or(|(n, _)| seq > n) {
                self.newest = Some((seq, at));
            }
        }
    }

    /// Close the windows that ended by `now`.
    fn roll(&mut self, now: Time) {
        let Some(w) = self.window else {
            return;
        };
        if now < w.start + WINDOW {
            return;
        }
        // Sent in the window: from the highest before it (or its first, less one) to its highest.
        let sent = w.highest.map(|h| {
            let from = w
                .before
                .or(w.first.map(|f| f.saturating_sub(1)))
                .unwrap_or(h);
            h.saturating_sub(from)
        });
        self.done = Some(Counted {
            end: w.start + WINDOW,
            received: w.received,
            sent,
            highest: w.highest.or(w.before),
        });
        self.window = None;
    }

    /// The health at `now` (closing windows that ended by then).
    pub fn health(&mut self, now: Time) -> LinkHealth {
        self.roll(now);
        let ago = self.last.map(|l| now.saturating_since(l));
        let (per_s, loss) = match self.done {
            // A whole window has passed since the counted one: nothing was heard in it.
            Some(d) if now >= d.end + WINDOW => (0, None),
            Some(d) => (
                d.received,
                d.sent.filter(|s| *s > 0).map(|s| {
                    let commands = u64::from(d.received).min(s);
                    1.0 - commands as f64 / s as f64
                }),
            ),
            None => (0, None),
        };
        let word = match ago {
            None => Health::Silent,
            Some(a) if a >= self.pace.silent_after => Health::Silent,
            Some(a) if a >= self.pace.late_after => Health::Late,
            _ if loss.is_some_and(|l| l > LOSSY_ABOVE) => Health::Lossy,
            _ => Health::Good,
        };
        LinkHealth {
            heard_ms_ago: ago.map(|a| u32::try_from(a.as_millis()).unwrap_or(u32::MAX)),
            per_s,
            loss_pct: loss.map(|l| (l * 100.0) as f32),
            word,
            echo: self.newest.map(|(seq, at)| Echo {
                seq,
                held_us: u32::try_from(now.saturating_since(at).as_micros()).unwrap_or(u32::MAX),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Time {
        Time::from_nanos(n * 1_000_000)
    }

    #[test]
    fn a_steady_console_is_good_and_counted_per_second() {
        let mut h = Heard::default();
        for i in 0..400u64 {
            h.on_message(ms(i * 5), Some(i + 1));
        }
        let now = ms(2000);
        let health = h.health(now);
        assert_eq!(health.per_s, 200);
        assert_eq!(health.loss_pct, Some(0.0));
        assert_eq!(health.heard_ms_ago, Some(5));
        assert_eq!(health.word, Health::Good);
    }

    #[test]
    fn gaps_in_the_sequence_are_loss() {
        let mut h = Heard::default();
        // 200 Hz for 2 s, every tenth command lost on the way.
        for i in 0..400u64 {
            if i % 10 != 9 {
                h.on_message(ms(i * 5), Some(i + 1));
            }
        }
        let health = h.health(ms(1999));
        assert_eq!(health.per_s, 180);
        let loss = health.loss_pct.unwrap();
        assert!((loss - 10.0).abs() < 0.6, "{loss}");
        assert_eq!(health.word, Health::Lossy);
    }

    #[test]
    fn silence_is_late_then_silent_and_a_dead_window_counts_nothing() {
        let mut h = Heard::default();
        for i in 0..200u64 {
            h.on_message(ms(i * 5), Some(i + 1));
        }
        assert_eq!(h.health(ms(995 + 99)).word, Health::Good);
        assert_eq!(h.health(ms(995 + 100)).word, Health::Late);
        assert_eq!(h.health(ms(995 + 500)).word, Health::Silent);
        let later = h.health(ms(5000));
        assert_eq!(later.word, Health::Silent);
        assert_eq!(later.per_s, 0);
        assert_eq!(later.heard_ms_ago, Some(4005));
    }

    #[test]
    fn the_echo_is_the_highest_number_heard_and_how_long_ago_it_came() {
        let mut h = Heard::default();
        h.on_message(ms(10), Some(7));
        // Reordered: an older number after a newer one does not move the echo back.
        h.on_message(ms(12), Some(5));
        h.on_message(ms(14), None);
        assert_eq!(
            h.health(ms(40)).echo,
            Some(Echo {
                seq: 7,
                held_us: 30_000
            })
        );
        h.on_message(ms(50), Some(8));
        assert_eq!(h.health(ms(50)).echo, Some(Echo { seq: 8, held_us: 0 }));
        assert_eq!(Heard::default().health(ms(1)).echo, None);
    }

    #[test]
    fn an_observer_is_judged_at_its_beats_pace() {
        let mut h = Heard::new(Pace::of(CertRole::Observer));
        for i in 0..10u64 {
            h.on_message(ms(i * 200), Some(i + 1));
        }
        // Last beat at 1800 ms.
        assert_eq!(h.health(ms(1800 + 399)).word, Health::Good);
        assert_eq!(h.health(ms(1800 + 400)).word, Health::Late);
        assert_eq!(h.health(ms(1800 + 999)).word, Health::Late);
        assert_eq!(h.health(ms(1800 + 1000)).word, Health::Silent);
        for role in [CertRole::Operator, CertRole::Staff] {
            assert_eq!(Pace::of(role), Pace::COMMANDING);
        }
        assert!(Pace::WATCHING.late_after >= 2 * OBSERVER_BEAT_EVERY);
        assert!(Pace::WATCHING.silent_after < Duration::from_secs(2));
    }

    #[test]
    fn never_heard_is_silent() {
        let mut h = Heard::default();
        let health = h.health(ms(10));
        assert_eq!(health.word, Health::Silent);
        assert_eq!(health.heard_ms_ago, None);
        assert_eq!(health.loss_pct, None);
    }

    #[test]
    fn messages_without_a_sequence_number_count_but_say_nothing_about_loss() {
        let mut h = Heard::default();
        for i in 0..20u64 {
            h.on_message(ms(i * 50), None);
        }
        let health = h.health(ms(1000));
        assert_eq!(health.per_s, 20);
        assert_eq!(health.loss_pct, None);
        assert_eq!(health.word, Health::Good);
    }
}
