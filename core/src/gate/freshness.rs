//! A Hello is fresh and seen once (issue #13, defect 4): the remote signs its wall-clock time
//! into the Hello (`certs::session`), the site refuses one sent more than
//! [`Freshness::WINDOW`] from its own clock, and remembers the digest of every Hello it let
//! through for twice that long, so a captured Hello replayed within the window is refused too.
//! This is the anti-replay scheme TLS 1.3 describes for its early data (RFC 8446 §8: record
//! unique ClientHellos within a window, and refuse ones outside it by their time).
//!
//! The digest is of what the remote signed (time, nonce, ephemeral key, certificate), not of the
//! signature: an ECDSA signature can be altered into another valid one, and that must not make
//! a replay look new.
//!
//! What is remembered is bounded ([`Freshness::MAX_REMEMBERED`]): only Hellos that passed the
//! signature check get here, so only a holder of a client key can fill it. One certificate holds
//! at most [`Freshness::PER_CERTIFICATE`] of it ([`Refusal::CertificateFlood`] beyond): one
//! stolen or runaway key, credentialed or not, cannot fill it (issue #18). When several keys
//! fill it together, it is shared fairly: a certificate with fewer Hellos remembered takes the
//! place of the oldest Hello of the one with the most (if that one still has more after), so
//! any number of flooding keys hold off no other console's next session, and a flooder gets
//! no place back from a console with fewer ([`Refusal::HandshakeFlood`] then, until the window
//! passes). A Hello forgotten that way raises its certificate's floor: a Hello of that
//! certificate signed no later is refused ([`Refusal::SupersededHello`]), so the forgotten one
//! cannot be replayed. The cost falls on the flooding certificate alone (and on a console
//! sharing it whose clock is behind the flooder's, until its next Hello is signed later).
//!
//! Residual: a site whose wall clock steps back by more than the window after a Hello was
//! remembered and forgotten would take its replay again; the site's clock is NTP-disciplined
//! (MISSION.md) and a step is a fault in its own right.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::Refusal;
use crate::time::Time;

/// What the site knows of a verified Hello when it asks the gate to admit it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct HelloStamp {
    /// SHA-256 of what the remote signed (`certs::session`), hex in recordings.
    pub digest: Digest,
    /// The remote's wall clock when it sent the Hello, Unix ms (signed by the remote).
    pub sent_unix_ms: i64,
    /// The site's wall clock when the Hello arrived, Unix ms.
    pub received_unix_ms: i64,
    /// SHA-256 of the certificate that signed it (DER), checked against the revoked list.
    pub certificate: Digest,
}

/// A SHA-256 digest: of a Hello's signed content, or of a certificate (its fingerprint).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Digest(pub [u8; 32]);

impl Digest {
    /// From 64 hex digits (either case), as `certs verify` prints a fingerprint.
    pub fn from_hex(text: &str) -> Option<Digest> {
        let b = text.as_bytes();
        if b.len() != 64 {
            return None;
        }
        let mut out = [0u8; 32];
        for (i, pair) in b.chunks(2).enumerate() {
            let hi = (pair[0] as char).to_digit(16)?;
            let lo = (pair[1] as char).to_digit(16)?;
            out[i] = (hi * 16 + lo) as u8;
        }
        Some(Digest(out))
    }
}

impl std::fmt::Display for Digest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&crate::record::hex(&self.0))
    }
}

super::types::hex32_serde!(Digest, "a SHA-256 digest");

/// The Hellos seen within the window.
#[derive(Debug, Default)]
pub struct Freshness {
    seen: BTreeMap<Digest, Time>,
    /// When each was seen, its digest, its certificate and its signed time, oldest first.
    order: VecDeque<(Time, Digest, Digest, i64)>,
    /// How many of `seen` each certificate signed (no entry: none).
    per_certificate: BTreeMap<Digest, usize>,
    /// Per certificate whose Hellos were forgotten early to make room (fair share): the newest
    /// signed time forgotten, and when. A Hello of that certificate signed at or before it may
    /// be a replay of a forgotten one and is refused ([`Refusal::SupersededHello`]); kept for
    /// `2 × WINDOW`, like what it stands for.
    floors: BTreeMap<Digest, (i64, Time)>,
    /// Hellos forgotten early to make room.
    evicted: u64,
}

impl Freshness {
    /// How far a Hello's time may be from the site's, either way: 30 s. Far above the offset of
    /// two NTP-disciplined clocks (milliseconds) and a handshake's transit (the remote waits at
    /// most 2 s for an answer), short enough that a captured Hello is soon worthless.
    pub const WINDOW: Duration = Duration::from_secs(30);

    /// Hellos remembered at once, at most: 1024 in twice the window is a handshake every 60 ms,
    /// against a procedure's handful of consoles reconnecting now and then.
    pub const MAX_REMEMBERED: usize = 1024;

    /// Hellos of one certificate remembered at once, at most: a quarter of
    /// [`Self::MAX_REMEMBERED`] (beyond it, several keys flooding together are shared out
    /// fairly: [`Freshness::check`]). A console asks again at most every [`crate::pacing::HelloPacing::CAP`] (mean
    /// 2 s) once its first Hellos opened nothing, about 35 Hellos in the 60 s a Hello is
    /// remembered; the shared development certificates (one per role, `certs create`) let 32
    /// observers of one certificate all reconnect at once and ask again with room to spare.
    /// A site with one certificate per person (MISSION.md) could go lower.
    pub const PER_CERTIFICATE: usize = Self::MAX_REMEMBERED / 4;

    /// Let a Hello through, or say why not. `at` is site time (monotonic): what was remembered
    /// is forgotten `2 × WINDOW` after it was seen, when its time is stale anyway.
    pub fn check(&mut self, at: Time, stamp: &HelloStamp) -> Result<(), Refusal> {
        while let Some(&(when, _, _, _)) = self.order.front() {
            if at.saturating_since(when) < 2 * Self::WINDOW {
                break;
            }
            self.forget(0);
        }
        self.floors
            .retain(|_, (_, when)| at.saturating_since(*when) < 2 * Self::WINDOW);
        let skew = stamp.sent_unix_ms.abs_diff(stamp.received_unix_ms);
        if u128::from(skew) > Self::WINDOW.as_millis() {
            return Err(Refusal::StaleHello);
        }
        if self.seen.contains_key(&stamp.digest) {
            return Err(Refusal::ReplayedHello);
        }
        if self
            .floors
            .get(&stamp.certificate)
            .is_some_and(|(floor, _)| stamp.sent_unix_ms <= *floor)
        {
            return Err(Refusal::SupersededHello);
        }
        let mine = self.remembered_of(&stamp.certificate);
        if mine >= Self::PER_CERTIFICATE {
            return Err(Refusal::CertificateFlood);
        }
        if self.seen.len() >= Self::MAX_REMEMBERED && !self.make_room(mine) {
            return Err(Refusal::HandshakeFlood);
        }
        *self.per_certificate.entry(stamp.certificate).or_default() += 1;
        self.seen.insert(stamp.digest, at);
        self.order
            .push_back((at, stamp.digest, stamp.certificate, stamp.sent_unix_ms));
        Ok(())
    }

    /// The memory is full and a certificate with `newcomer` Hellos remembered asks: forget the
    /// oldest Hello of the certificate with the most remembered (the lowest fingerprint among
    /// equals), if that one has at least `newcomer + 2`, and raise its floor so the forgotten
    /// Hello cannot be replayed. Several flooding keys then hold off nobody else: each new
    /// certificate takes its place from the biggest, and the biggest cannot take it back.
    /// Whether room was made.
    fn make_room(&mut self, newcomer: usize) -> bool {
        let Some((&certificate, &most)) = self
            .per_certificate
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
        else {
            return false;
        };
        // A floor per certificate, at most as many as Hellos remembered: past that, the old
        // answer (wait for the window).
        if most < newcomer + 2
            || (self.floors.len() >= Self::MAX_REMEMBERED
                && !self.floors.contains_key(&certificate))
        {
            return false;
        }
        let Some(i) = self.order.iter().position(|(_, _, c, _)| *c == certificate) else {
            return false;
        };
        let (when, sent) = (self.order[i].0, self.order[i].3);
        self.forget(i);
        let floor = self.floors.entry(certificate).or_insert((sent, when));
        *floor = (floor.0.max(sent), floor.1.max(when));
        self.evicted += 1;
        true
    }

    /// Forget the `i`-th remembered Hello (oldest first).
    fn forget(&mut self, i: usize) {
        let Some((_, digest, certificate, _)) = self.order.remove(i) else {
            return;
        };
        self.seen.remove(&digest);
        if let Some(n) = self.per_certificate.get_mut(&certificate) {
            *n -= 1;
            if *n == 0 {
                self.per_certificate.remove(&certificate);
            }
        }
    }

    /// Hellos forgotten early to make room for a certificate with fewer remembered.
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    /// Hellos remembered now.
    pub fn remembered(&self) -> usize {
        self.seen.len()
    }

    /// Hellos of `certificate` remembered now.
    pub fn remembered_of(&self, certificate: &Digest) -> usize {
        self.per_certificate.get(certificate).copied().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamp(n: u8, sent: i64, received: i64) -> HelloStamp {
        HelloStamp {
            digest: Digest([n; 32]),
            sent_unix_ms: sent,
            received_unix_ms: received,
            certificate: Digest([0xCE; 32]),
        }
    }

    const NOW: i64 = 1_800_000_000_000;

    #[test]
    fn a_hello_is_taken_once_and_only_while_fresh() {
        let mut f = Freshness::default();
        let t = Time::from_millis(100_000);
        assert_eq!(f.check(t, &stamp(1, NOW - 200, NOW)), Ok(()));
        // The same Hello again, a second later: a replay.
        assert_eq!(
            f.check(t + Duration::from_secs(1), &stamp(1, NOW - 200, NOW + 1000)),
            Err(Refusal::ReplayedHello)
        );
        // Sent 31 s before or after the site's clock: stale either way.
        assert_eq!(
            f.check(t, &stamp(2, NOW - 31_000, NOW)),
            Err(Refusal::StaleHello)
        );
        assert_eq!(
            f.check(t, &stamp(3, NOW + 31_000, NOW)),
            Err(Refusal::StaleHello)
        );
        // At the edge of the window it is still fresh.
        assert_eq!(f.check(t, &stamp(4, NOW - 30_000, NOW)), Ok(()));
    }

    #[test]
    fn a_replay_is_refused_until_its_time_is_stale_then_forgotten() {
        let mut f = Freshness::default();
        let t0 = Time::from_millis(10_000);
        assert_eq!(f.check(t0, &stamp(7, NOW, NOW)), Ok(()));
        // Replayed every second for 59 s: refused as a replay while its time is fresh, as
        // stale after; the digest is remembered throughout.
        for s in 1..60u64 {
            let at = t0 + Duration::from_secs(s);
            let got = f.check(at, &stamp(7, NOW, NOW + 1000 * s as i64));
            let want = if s <= 30 {
                Refusal::ReplayedHello
            } else {
                Refusal::StaleHello
            };
            assert_eq!(got, Err(want), "{s} s after");
            assert_eq!(f.remembered(), 1);
        }
        // After 2 × WINDOW it is forgotten (and stale, so still refused).
        let later = t0 + Duration::from_secs(61);
        assert_eq!(
            f.check(later, &stamp(7, NOW, NOW + 61_000)),
            Err(Refusal::StaleHello)
        );
        assert_eq!(f.remembered(), 0);
    }

    /// Hello `i` of certificate `cert`.
    fn nth(i: usize, cert: u8) -> HelloStamp {
        let mut s = stamp(0, NOW, NOW);
        s.digest.0[..8].copy_from_slice(&(i as u64).to_le_bytes());
        s.digest.0[8] = cert;
        s.certificate = Digest([cert; 32]);
        s
    }

    #[test]
    fn what_is_remembered_is_bounded_and_frees_up() {
        let mut f = Freshness::default();
        let t = Time::from_millis(5_000);
        // Eight certificates, each within its share, fill the memory.
        for i in 0..Freshness::MAX_REMEMBERED {
            assert_eq!(f.check(t, &nth(i, (i % 8) as u8)), Ok(()), "hello {i}");
        }
        // Full, and a ninth certificate asks: it takes the place of the oldest Hello of one
        // with the most (the lowest fingerprint of the eight), which then asks in vain.
        assert_eq!(f.check(t, &nth(0, 0xEE)), Ok(()));
        assert_eq!(f.remembered(), Freshness::MAX_REMEMBERED);
        assert_eq!(f.remembered_of(&Digest([0; 32])), 127);
        assert_eq!(f.evicted(), 1);
        let mut later_zero = nth(5_000, 0);
        later_zero.sent_unix_ms += 1;
        assert_eq!(f.check(t, &later_zero), Err(Refusal::HandshakeFlood));
        // Once the window has passed twice, everything is forgotten and new Hellos are taken.
        let later = t + 2 * Freshness::WINDOW;
        let mut fresh = nth(1, 0xEE);
        fresh.sent_unix_ms += 60_000;
        fresh.received_unix_ms += 60_000;
        assert_eq!(f.check(later, &fresh), Ok(()));
        assert_eq!(f.remembered(), 1);
        assert_eq!(f.remembered_of(&Digest([0; 32])), 0);
        assert!(f.floors.is_empty(), "floors go with what they stand for");
    }

    /// Issue #13/#18: four keys flooding together used to fill the memory (a quarter each) and
    /// hold off every other console's next session for a minute. By fair share every other
    /// certificate still gets in, the flooders get nothing back, and a forgotten Hello cannot
    /// be replayed (its certificate's floor).
    #[test]
    fn four_flooding_keys_hold_off_nobody_and_what_they_lose_cannot_be_replayed() {
        let mut f = Freshness::default();
        let t = Time::from_millis(5_000);
        let signed = |i: usize, cert: u8, ms: i64| {
            let mut s = nth(i, cert);
            s.sent_unix_ms = NOW + ms;
            s.received_unix_ms = NOW + ms;
            s
        };
        // Four keys, a Hello a millisecond each, until they fill the memory.
        let mut first_of: [Option<HelloStamp>; 4] = Default::default();
        for i in 0..Freshness::MAX_REMEMBERED {
            let k = i % 4;
            let s = signed(i, 0xF0 + k as u8, i as i64);
            first_of[k].get_or_insert(s.clone());
            assert_eq!(
                f.check(t + Duration::from_millis(i as u64), &s),
                Ok(()),
                "{i}"
            );
        }
        // They keep flooding: refused, for their share (or the whole memory) is full.
        for i in 1024..4096 {
            let s = signed(i, 0xF0 + (i % 4) as u8, i as i64);
            let got = f.check(t + Duration::from_millis(i as u64), &s);
            assert!(
                matches!(
                    got,
                    Err(Refusal::CertificateFlood | Refusal::HandshakeFlood)
                ),
                "{i}: {got:?}"
            );
        }
        // 200 consoles of their own certificates, a Hello each, all taken.
        let at = t + Duration::from_secs(5);
        for c in 0..200usize {
            let mut s = signed(100_000 + c, 0, 5_000);
            s.certificate.0[..8].copy_from_slice(&(c as u64).to_le_bytes());
            assert_eq!(f.check(at, &s), Ok(()), "console {c}");
        }
        assert_eq!(f.remembered(), Freshness::MAX_REMEMBERED);
        assert_eq!(f.evicted(), 200);
        let flooders: usize = (0..4)
            .map(|k| f.remembered_of(&Digest([0xF0 + k; 32])))
            .sum();
        assert_eq!(flooders, Freshness::MAX_REMEMBERED - 200);
        // A flooder's first Hello, forgotten to make room, replayed while still fresh: refused.
        let replay = first_of[0].clone().unwrap();
        assert_eq!(f.check(at, &replay), Err(Refusal::SupersededHello));
        // A flooder's new Hello, signed later: the memory is full and it has the most, so it
        // waits; it takes no place back from a console with one.
        assert_eq!(
            f.check(at, &signed(9_999, 0xF0, 6_000)),
            Err(Refusal::HandshakeFlood)
        );
        assert_eq!(f.remembered(), Freshness::MAX_REMEMBERED);
    }

    #[test]
    fn one_certificate_fills_only_its_share_and_every_other_console_still_opens() {
        let mut f = Freshness::default();
        let t = Time::from_millis(5_000);
        // One key asks with new Hellos, a millisecond apart, four times what the memory holds.
        let mut refused = 0;
        for i in 0..4 * Freshness::MAX_REMEMBERED {
            match f.check(t + Duration::from_millis(i as u64), &nth(i, 0xBA)) {
                Ok(()) => {}
                Err(Refusal::CertificateFlood) => refused += 1,
                other => panic!("hello {i}: {other:?}"),
            }
        }
        let share = Freshness::PER_CERTIFICATE;
        assert!(
            refused >= 3 * Freshness::MAX_REMEMBERED,
            "{refused} refused"
        );
        assert_eq!(f.remembered_of(&Digest([0xBA; 32])), share);
        // The other consoles' Hellos all open: three quarters of the memory, 48 certificates
        // asking 16 times each.
        for c in 0..48 {
            for n in 0..16 {
                let at = t + Duration::from_secs(5);
                assert_eq!(
                    f.check(at, &nth(n, c as u8)),
                    Ok(()),
                    "certificate {c}, hello {n}"
                );
            }
        }
        assert_eq!(f.remembered(), Freshness::MAX_REMEMBERED);
        // The flooding key's share frees up one Hello at a time as its Hellos are forgotten,
        // in the order seen: at 2 × WINDOW its first (seen at `t`) goes, one new one is taken.
        let again = |i: usize| {
            let mut s = nth(i, 0xBA);
            s.sent_unix_ms += 60_000;
            s.received_unix_ms += 60_000;
            s
        };
        let first_forgotten = t + 2 * Freshness::WINDOW;
        assert_eq!(f.check(first_forgotten, &again(10_000)), Ok(()));
        assert_eq!(
            f.check(first_forgotten, &again(10_001)),
            Err(Refusal::CertificateFlood)
        );
        assert_eq!(f.remembered_of(&Digest([0xBA; 32])), share);
        // Once all it sent in the flood is forgotten, only the one taken since is held.
        let all_forgotten = first_forgotten + Duration::from_millis(share as u64);
        assert_eq!(f.check(all_forgotten, &again(10_002)), Ok(()));
        assert_eq!(f.remembered_of(&Digest([0xBA; 32])), 2);
    }
}
