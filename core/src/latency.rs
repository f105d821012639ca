//! Latency estimation, sans-IO: round-trip time, clock offset, jitter, loss and reordering.
//!
//! ## Clock offset and RTT ([`ClockSync`])
//!
//! The site probes the remote with a four-timestamp exchange (as NTP, RFC 5905 §8): the site sends
//! at `t1` (site clock), the remote receives at `t2` and replies at `t3` (remote clock), the site
//! receives at `t4`:
//!
//! ```text
//! RTT    δ = (t4 − t1) − (t3 − t2)
//! offset θ = ((t1 − t2) + (t4 − t3)) / 2        (site clock − remote clock)
//! ```
//!
//! θ is exact when the two paths are equally long and otherwise off by at most δ/2, so the
//! estimate is the θ of the sample with the **smallest δ** in a sliding window (NTP's clock
//! filter, RFC 5905 §10). A **clock step** on either side shows as samples whose θ disagrees with
//! the estimate by more than `step_threshold`. One such sample is treated as an outlier and
//! ignored; `step_confirmations` consecutive ones that agree with each other re-seed the filter.
//! Until then the old estimate stays, so commands stamped by a stepped clock look too old or from
//! the future and are refused: a step fails safe, it never makes a stale command look fresh.
//!
//! The site uses its own record of `t1` (the reply's echo is not trusted) and rejects replies
//! whose remote processing time `t3 − t2` is negative or longer than `max_remote_hold`.
//!
//! ## Whose clock ([`ClockSync::set_peer`])
//!
//! The offset is a property of one remote's clock and the RTT of one remote's path, so a
//! synchronizer measures exactly one peer session: the supervisor sets it to the session that
//! holds authority, and to none while the staff hold it. Probes go only to the peer, a reply
//! counts only if it came (authenticated) from the peer, and a change of peer forgets every
//! sample and outstanding probe. Issue #13 measured what happens otherwise: a second operator
//! console that merely started took the probes, the active operator's RTT stopped updating and
//! its commands were judged against the other console's clock (the end-to-end test
//! `a_second_operator_console_…` measured 806 of 1998 accepted before this, 1974 after).
//!
//! ## Per-channel statistics ([`ChannelStats`])
//!
//! Sequence-numbered streams (commands, state, frames) are counted for loss (gaps), reordering
//! and duplicates, and for interarrival jitter as in RFC 3550 §6.4.1 (`J += (|D| − J)/16`, with
//! D the change in transit time between consecutive packets).

use std::collections::VecDeque;
use std::time::Duration;

use crate::protocol::SessionId;
use crate::time::{duration_nanos, RemoteTime, Time};

/// A probe the site sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Probe {
    /// Probe identifier, echoed in the reply.
    pub id: u64,
    /// Site send time t1.
    pub t1: Time,
}

/// The remote's answer to a [`Probe`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ProbeReply {
    /// The probe's identifier.
    pub id: u64,
    /// Remote receive time t2.
    pub t2: RemoteTime,
    /// Remote send time t3.
    pub t3: RemoteTime,
}

/// One accepted round-trip sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LinkSample {
    /// Site receive time t4.
    pub at: Time,
    /// Round-trip time δ.
    pub rtt: Duration,
    /// Offset θ, site clock minus remote clock, nanoseconds.
    pub offset_ns: i64,
}

/// Why a probe reply was not used.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, thiserror::Error, serde::Serialize, serde::Deserialize,
)]
#[non_exhaustive]
pub enum ReplyError {
    /// No outstanding probe has this id (late, duplicated or forged).
    #[error("no outstanding probe with this id")]
    UnknownProbe,
    /// `t3 < t2` or `t3 − t2` longer than allowed.
    #[error("remote hold time out of range")]
    BadHoldTime,
    /// The computed round trip is negative (inconsistent timestamps).
    #[error("negative round-trip time")]
    NegativeRtt,
    /// The reply came from a session other than the one being measured (another console, or
    /// none is being measured).
    #[error("reply from a session that is not the measured peer")]
    WrongPeer,
}

/// Settings of [`ClockSync`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockSyncSettings {
    /// Interval between probes. Default 50 ms (20 Hz): several samples inside every 1 s policy
    /// window, negligible load.
    pub probe_interval: Duration,
    /// Samples considered by the min-RTT filter. Default 64 (3.2 s at 20 Hz), long enough to
    /// contain a low-queueing sample on a jittery link.
    pub filter_window: usize,
    /// Offset disagreement that counts as a possible clock step. Default 50 ms.
    pub step_threshold: Duration,
    /// Consecutive consistent disagreeing samples that confirm a step. Default 3.
    pub step_confirmations: usize,
    /// Longest remote processing time accepted in a reply. Default 100 ms.
    pub max_remote_hold: Duration,
    /// Window over which the RTT used by the latency policy is the maximum sample. Default 1 s.
    pub rtt_window: Duration,
    /// Outstanding probes remembered; older ones count as lost. Default 32.
    pub max_outstanding: usize,
}

impl Default for ClockSyncSettings {
    fn default() -> Self {
        Self {
            probe_interval: Duration::from_millis(50),
            filter_window: 64,
            step_threshold: Duration::from_millis(50),
            step_confirmations: 3,
            max_remote_hold: Duration::from_millis(100),
            rtt_window: Duration::from_secs(1),
            max_outstanding: 32,
        }
    }
}

/// Four-timestamp clock synchronization and RTT tracking (see the module docs).
#[derive(Debug, Clone)]
pub struct ClockSync {
    settings: ClockSyncSettings,
    peer: Option<SessionId>,
    next_id: u64,
    next_probe_at: Time,
    outstanding: VecDeque<Probe>,
    filter: VecDeque<LinkSample>,
    estimate: Option<LinkSample>,
    suspects: Vec<LinkSample>,
    recent: VecDeque<LinkSample>,
    /// Probes that never got a usable reply.
    pub probes_lost: u64,
    /// Replies refused (unknown id, bad hold time, negative RTT).
    pub replies_rejected: u64,
    /// Clock steps detected and re-seeded.
    pub steps_detected: u64,
    /// Replies refused because they came from another session than the peer.
    pub replies_wrong_peer: u64,
}

impl ClockSync {
    /// A synchronizer with no samples; the first probe is due at once.
    pub fn new(settings: ClockSyncSettings) -> Self {
        Self {
            settings,
            peer: None,
            next_id: 1,
            next_probe_at: Time::ZERO,
            outstanding: VecDeque::new(),
            filter: VecDeque::new(),
            estimate: None,
            suspects: Vec::new(),
            recent: VecDeque::new(),
            probes_lost: 0,
            replies_rejected: 0,
            steps_detected: 0,
            replies_wrong_peer: 0,
        }
    }

    /// The session being measured, if any.
    pub fn peer(&self) -> Option<SessionId> {
        self.peer
    }

    /// Measure `peer` from now on (none: stop probing). A change forgets every sample, the
    /// estimate and the outstanding probes (their ids are not reused, so a late reply to one is
    /// refused as unknown), and makes the first probe due at once. Returns whether it changed.
    pub fn set_peer(&mut self, peer: Option<SessionId>) -> bool {
        if self.peer == peer {
            return false;
        }
        self.peer = peer;
        self.probes_lost += self.outstanding.len() as u64;
        self.outstanding.clear();
        self.filter.clear();
        self.estimate = None;
        self.suspects.clear();
        self.recent.clear();
        self.next_probe_at = Time::ZERO;
        true
    }

    /// When the next probe is due, if there is a peer to probe.
    pub fn next_probe_at(&self) -> Option<Time> {
        self.peer.map(|_| self.next_probe_at)
    }

    /// A probe to send to [`ClockSync::peer`], if there is one and a probe is due at `now`.
    pub fn poll_probe(&mut self, now: Time) -> Option<Probe> {
        if self.peer.is_none() || now < self.next_probe_at {
            return None;
        }
        self.next_probe_at = now + self.settings.probe_interval;
        let probe = Probe {
            id: self.next_id,
            t1: now,
        };
        self.next_id += 1;
        self.outstanding.push_back(probe);
        while self.outstanding.len() > self.settings.max_outstanding {
            self.outstanding.pop_front();
            self.probes_lost += 1;
        }
        Some(probe)
    }

    /// Take a reply received at `t4` from session `from` (as its authenticated envelope said).
    pub fn on_reply(
        &mut self,
        t4: Time,
        from: SessionId,
        reply: &ProbeReply,
    ) -> Result<LinkSample, ReplyError> {
        if self.peer != Some(from) {
            self.replies_wrong_peer += 1;
            return Err(ReplyError::WrongPeer);
        }
        let result = self.sample_from(t4, reply);
        match result {
            Ok(sample) => self.accept(sample),
            Err(_) => self.replies_rejected += 1,
        }
        result
    }

    fn sample_from(&mut self, t4: Time, reply: &ProbeReply) -> Result<LinkSample, ReplyError> {
        let index = self
            .outstanding
            .iter()
            .position(|p| p.id == reply.id)
            .ok_or(ReplyError::UnknownProbe)?;
        let probe = self
            .outstanding
            .remove(index)
            .ok_or(ReplyError::UnknownProbe)?;
        // Probes sent before this one and still unanswered are lost (replies are not reordered
        // by more than this in practice; a late one is then refused as unknown).
        let lost = self
            .outstanding
            .iter()
            .take_while(|p| p.id < probe.id)
            .count();
        self.outstanding.drain(..lost);
        self.probes_lost += lost as u64;
        let hold = reply
            .t3
            .0
            .checked_sub(reply.t2.0)
            .ok_or(ReplyError::BadHoldTime)?;
        if hold < 0 || hold > duration_nanos(self.settings.max_remote_hold) {
            return Err(ReplyError::BadHoldTime);
        }
        let rtt = t4.signed_since(probe.t1).saturating_sub(hold);
        if rtt < 0 {
            return Err(ReplyError::NegativeRtt);
        }
        let t1 = probe.t1.as_nanos() as i128;
        let t4n = t4.as_nanos() as i128;
        let offset = ((t1 - reply.t2.0 as i128) + (t4n - reply.t3.0 as i128)) / 2;
        Ok(LinkSample {
            at: t4,
            rtt: Duration::from_nanos(rtt as u64),
            offset_ns: offset.clamp(i64::MIN as i128, i64::MAX as i128) as i64,
        })
    }

    fn accept(&mut self, sample: LinkSample) {
        // RTT tracking does not depend on the offset: every valid sample counts.
        self.recent.push_back(sample);
        while let Some(first) = self.recent.front() {
            if sample.at.saturating_since(first.at) > self.settings.rtt_window {
                self.recent.pop_front();
            } else {
                break;
            }
        }
        let threshold = duration_nanos(self.settings.step_threshold);
        match self.estimate {
            Some(est) if is_step(&sample, &est, threshold) => {
                // Possible step: wait for confirmation by consistent samples.
                if let Some(first) = self.suspects.first() {
                    if (sample.offset_ns - first.offset_ns).abs() > threshold {
                        self.suspects.clear();
                    }
                }
                self.suspects.push(sample);
                if self.suspects.len() >= self.settings.step_confirmations {
                    self.steps_detected += 1;
                    self.filter.clear();
                    self.filter.extend(self.suspects.drain(..));
                    self.refresh_estimate();
                }
            }
            _ => {
                self.suspects.clear();
                self.filter.push_back(sample);
                while self.filter.len() > self.settings.filter_window {
                    self.filter.pop_front();
                }
                self.refresh_estimate();
            }
        }
    }

    fn refresh_estimate(&mut self) {
        self.estimate = self.filter.iter().copied().min_by_key(|s| s.rtt);
    }

    /// The current offset estimate (site − remote, ns) and its error bound (half the RTT of the
    /// sample it came from), if any sample has been accepted.
    pub fn offset(&self) -> Option<(i64, Duration)> {
        self.estimate.map(|s| (s.offset_ns, s.rtt / 2))
    }

    /// Convert a remote timestamp to the site clock with the current estimate.
    pub fn to_site(&self, t: RemoteTime) -> Option<i128> {
        self.estimate.map(|s| t.0 as i128 + s.offset_ns as i128)
    }

    /// The RTT the latency policy uses: the largest sample received within `rtt_window` before
    /// `now`, or `None` when there is none (the link is silent or not yet measured).
    pub fn policy_rtt(&self, now: Time) -> Option<Duration> {
        self.recent
            .iter()
            .filter(|s| now.saturating_since(s.at) <= self.settings.rtt_window)
            .map(|s| s.rtt)
            .max()
    }

    /// The most recent sample.
    pub fn last_sample(&self) -> Option<LinkSample> {
        self.recent.back().copied()
    }
}

/// Loss, reordering, duplication and jitter of one sequence-numbered stream.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChannelStats {
    highest_seq: Option<u64>,
    last_transit_ns: Option<i64>,
    /// Packets received (including duplicates and late ones).
    pub received: u64,
    /// Packets that arrived with a sequence number below the highest seen.
    pub reordered: u64,
    /// Packets whose sequence number equals the highest seen.
    pub duplicates: u64,
    /// Sequence numbers skipped (not yet seen; late arrivals reduce it).
    pub lost: u64,
    /// RFC 3550 interarrival jitter, nanoseconds.
    pub jitter_ns: f64,
}

impl ChannelStats {
    /// Record a packet with sequence number `seq`, sent at `sent` (sender's clock, any epoch) and
    /// received at `received` (receiver's clock).
    pub fn on_packet(&mut self, seq: u64, sent: i64, received: i64) {
        self.received += 1;
        match self.highest_seq {
            None => self.highest_seq = Some(seq),
            Some(h) if seq > h => {
                self.lost += seq - h - 1;
                self.highest_seq = Some(seq);
            }
            Some(h) if seq == h => self.duplicates += 1,
            Some(_) => {
                self.reordered += 1;
                self.lost = self.lost.saturating_sub(1);
            }
        }
        let transit = received.saturating_sub(sent);
        if let Some(prev) = self.last_transit_ns {
            let d = transit.saturating_sub(prev).unsigned_abs() as f64;
            self.jitter_ns += (d - self.jitter_ns) / 16.0;
        }
        self.last_transit_ns = Some(transit);
    }

    /// Fraction of the packets expected since `earlier` (a copy of these statistics taken
    /// then) that are lost now: the recent loss a console shows, where
    /// [`loss_fraction`](Self::loss_fraction) is since the start. 0 when nothing was expected.
    pub fn loss_since(&self, earlier: &ChannelStats) -> f64 {
        let expected = |c: &ChannelStats| c.received - c.duplicates + c.lost;
        let (e, l) = (
            expected(self).saturating_sub(expected(earlier)),
            self.lost.saturating_sub(earlier.lost),
        );
        if e == 0 {
            0.0
        } else {
            l as f64 / e as f64
        }
    }

    /// Fraction of expected packets lost so far.
    pub fn loss_fraction(&self) -> f64 {
        let expected = self.received - self.duplicates + self.lost;
        if expected == 0 {
            0.0
        } else {
            self.lost as f64 / expected as f64
        }
    }
}

/// The link's recent health as a console shows it ([`LinkWindow`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkHealth {
    /// RFC 3550 interarrival jitter of the site's states, ms.
    pub down_jitter_ms: f64,
    /// States lost in the window, fraction.
    pub down_loss: f64,
    /// This console's commands the site accepted in the window, fraction: only while it holds
    /// authority (only the holder's are ever accepted), counted from when it gained it.
    pub commands_accepted: Option<f64>,
}

/// Snapshots of a console's view of the link, one a second over [`LinkWindow::WINDOW`]: the
/// site's states as a [`ChannelStats`] stream, and the commands sent against those the site
/// says it accepted. The command counts start over whenever the console gains authority:
/// before, the site refuses its commands as it must, and that is not the link's loss.
#[derive(Debug, Clone, Default)]
pub struct LinkWindow {
    states: VecDeque<(Time, ChannelStats)>,
    commands: VecDeque<(Time, (u64, u64))>,
}

impl LinkWindow {
    /// The window the figures cover: 10 s (long enough for a loss of a few states in 500 to
    /// show, short enough to show a link that just got worse).
    pub const WINDOW: Duration = Duration::from_secs(10);

    /// The health at `now`, given the state stream so far, whether this console holds
    /// authority, and the commands it sent and the site's accepted count so far.
    pub fn update(
        &mut self,
        now: Time,
        stream: &ChannelStats,
        holder: bool,
        sent: u64,
        accepted: u64,
    ) -> LinkHealth {
        let old = Self::oldest(&mut self.states, now, stream.clone());
        let commands_accepted = if holder {
            let (old_sent, old_accepted) = Self::oldest(&mut self.commands, now, (sent, accepted));
            let sent = sent.saturating_sub(old_sent);
            (sent > 0)
                .then(|| (accepted.saturating_sub(old_accepted) as f64 / sent as f64).min(1.0))
        } else {
            self.commands.clear();
            None
        };
        LinkHealth {
            down_jitter_ms: stream.jitter_ns * 1e-6,
            down_loss: stream.loss_since(&old),
            commands_accepted,
        }
    }

    /// Keep a snapshot a second, drop those older than the window; the oldest left.
    fn oldest<T: Clone>(q: &mut VecDeque<(Time, T)>, now: Time, v: T) -> T {
        if q.back()
            .is_none_or(|(t, _)| now.saturating_since(*t) >= Duration::from_secs(1))
        {
            q.push_back((now, v.clone()));
        }
        while q
            .front()
            .is_some_and(|(t, _)| now.saturating_since(*t) > Self::WINDOW)
        {
            q.pop_front();
        }
        q.front().map_or(v, |(_, old)| old.clone())
    }
}

/// Whether `sample` disagrees with the estimate by more than a path can explain.
///
/// A four-timestamp sample with round trip `r` only bounds the offset to within ±r/2 (the
/// split of the round trip between the two directions is unknown). If the two samples'
/// intervals overlap, no clock step is needed to explain them: a delay change in one
/// direction, or a probe whose legs straddle a delay change, shifts a sample's offset by up to
/// half its round trip. The harness's `delay-steps` scenario showed that: three probes
/// straddling a 125 → 225 ms step were "consistent" 50 ms off, re-seeded the estimate, and the
/// site judged commands 50 ms younger than they were. A real step (seconds, not tens of ms)
/// leaves the intervals disjoint.
fn is_step(sample: &LinkSample, est: &LinkSample, threshold: i64) -> bool {
    let d = (i128::from(sample.offset_ns) - i128::from(est.offset_ns)).abs();
    let explainable = (sample.rtt.as_nanos() + est.rtt.as_nanos()) as i128 / 2;
    d > i128::from(threshold) && d > explainable
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The measured session.
    const PEER: SessionId = SessionId(7);

    fn measuring(peer: SessionId) -> ClockSync {
        let mut sync = ClockSync::new(ClockSyncSettings::default());
        sync.set_peer(Some(peer));
        sync
    }

    /// A remote whose clock reads `site + skew_ns`, over paths of the given one-way delays.
    fn exchange(
        sync: &mut ClockSync,
        now: &mut Time,
        skew_ns: i64,
        up_ms: u64,
        down_ms: u64,
    ) -> LinkSample {
        let probe = sync.poll_probe(*now).expect("probe due");
        let t2 = RemoteTime(probe.t1.as_nanos() as i64 + (up_ms * 1_000_000) as i64 + skew_ns);
        let t3 = RemoteTime(t2.0 + 1_000_000);
        let t4 = probe.t1 + Duration::from_millis(up_ms + 1 + down_ms);
        let s = sync
            .on_reply(
                t4,
                PEER,
                &ProbeReply {
                    id: probe.id,
                    t2,
                    t3,
                },
            )
            .unwrap();
        *now = probe.t1 + Duration::from_millis(50);
        s
    }

    #[test]
    fn symmetric_paths_give_the_exact_offset_and_rtt() {
        let mut sync = measuring(PEER);
        let mut now = Time::from_millis(1000);
        let s = exchange(&mut sync, &mut now, 7_000_000_000, 20, 20);
        assert_eq!(s.rtt, Duration::from_millis(40));
        assert_eq!(sync.offset().unwrap().0, -7_000_000_000);
        assert_eq!(sync.to_site(RemoteTime(7_000_000_000)).unwrap(), 0);
    }

    #[test]
    fn min_filter_picks_the_least_queued_sample() {
        let mut sync = measuring(PEER);
        let mut now = Time::from_millis(1000);
        // Asymmetric queueing on most samples; one clean sample.
        exchange(&mut sync, &mut now, 0, 60, 10);
        exchange(&mut sync, &mut now, 0, 10, 10);
        exchange(&mut sync, &mut now, 0, 80, 10);
        let (offset, bound) = sync.offset().unwrap();
        assert_eq!(offset, 0);
        assert_eq!(bound, Duration::from_millis(10) + Duration::from_micros(0));
        assert_eq!(sync.policy_rtt(now), Some(Duration::from_millis(90)));
    }

    #[test]
    fn a_clock_step_needs_confirmation_then_reseeds() {
        let mut sync = measuring(PEER);
        let mut now = Time::from_millis(1000);
        for _ in 0..5 {
            exchange(&mut sync, &mut now, 0, 10, 10);
        }
        // The remote's clock jumps +5 s: one outlier changes nothing …
        exchange(&mut sync, &mut now, 5_000_000_000, 10, 10);
        assert_eq!(sync.offset().unwrap().0, 0);
        exchange(&mut sync, &mut now, 5_000_000_000, 10, 10);
        assert_eq!(sync.offset().unwrap().0, 0);
        // … the third consistent sample re-seeds.
        exchange(&mut sync, &mut now, 5_000_000_000, 10, 10);
        assert_eq!(sync.offset().unwrap().0, -5_000_000_000);
        assert_eq!(sync.steps_detected, 1);
    }

    #[test]
    fn probes_straddling_a_delay_step_do_not_reseed_the_offset() {
        // The harness's delay-steps scenario: 25 ms each way, then probes whose site → remote
        // leg took 125 ms and whose remote → site leg took 245 ms (a step mid-flight). Their
        // offsets agree with each other, 60 ms off (past the 50 ms threshold), but a path explains
        // them: no clock step.
        let mut sync = measuring(PEER);
        let mut now = Time::from_millis(1000);
        for _ in 0..5 {
            exchange(&mut sync, &mut now, 0, 25, 25);
        }
        for _ in 0..5 {
            exchange(&mut sync, &mut now, 0, 125, 245);
        }
        assert_eq!(sync.steps_detected, 0);
        assert_eq!(sync.offset().unwrap().0, 0);
        // A real step of seconds under the same long round trips is still found.
        for _ in 0..3 {
            exchange(&mut sync, &mut now, 5_000_000_000, 225, 225);
        }
        assert_eq!(sync.steps_detected, 1);
        assert!((sync.offset().unwrap().0 + 5_000_000_000).abs() < 1_000_000);
    }

    #[test]
    fn forged_and_inconsistent_replies_are_refused() {
        let mut sync = measuring(PEER);
        let probe = sync.poll_probe(Time::from_millis(10)).unwrap();
        let bad_id = ProbeReply {
            id: 999,
            t2: RemoteTime(0),
            t3: RemoteTime(0),
        };
        assert_eq!(
            sync.on_reply(Time::from_millis(20), PEER, &bad_id),
            Err(ReplyError::UnknownProbe)
        );
        let bad_hold = ProbeReply {
            id: probe.id,
            t2: RemoteTime(10),
            t3: RemoteTime(5),
        };
        assert_eq!(
            sync.on_reply(Time::from_millis(20), PEER, &bad_hold),
            Err(ReplyError::BadHoldTime)
        );
        // The probe was consumed by the refused reply: a replay is unknown.
        let ok = ProbeReply {
            id: probe.id,
            t2: RemoteTime(5),
            t3: RemoteTime(6),
        };
        assert_eq!(
            sync.on_reply(Time::from_millis(20), PEER, &ok),
            Err(ReplyError::UnknownProbe)
        );
        assert_eq!(sync.replies_rejected, 3);
        assert!(sync.offset().is_none());
    }

    #[test]
    fn only_the_peer_is_probed_and_only_its_replies_count() {
        let mut sync = ClockSync::new(ClockSyncSettings::default());
        assert_eq!(
            sync.poll_probe(Time::from_millis(10)),
            None,
            "no peer, no probe"
        );
        assert_eq!(sync.next_probe_at(), None);
        sync.set_peer(Some(PEER));
        let mut now = Time::from_millis(1000);
        for _ in 0..5 {
            exchange(&mut sync, &mut now, 3_000_000, 10, 10);
        }
        let before = (sync.offset(), sync.policy_rtt(now), sync.replies_rejected);
        // Another console answers the outstanding probe, with timestamps that would re-seed
        // the offset by 5 s and halve the RTT: refused, and nothing changes.
        let other = SessionId(8);
        let probe = sync.poll_probe(now).unwrap();
        for _ in 0..3 {
            let forged = ProbeReply {
                id: probe.id,
                t2: RemoteTime(probe.t1.as_nanos() as i64 + 5_000_000_000),
                t3: RemoteTime(probe.t1.as_nanos() as i64 + 5_000_000_000),
            };
            assert_eq!(
                sync.on_reply(probe.t1 + Duration::from_millis(1), other, &forged),
                Err(ReplyError::WrongPeer)
            );
        }
        assert_eq!(sync.replies_wrong_peer, 3);
        assert_eq!(
            (sync.offset(), sync.policy_rtt(now), sync.replies_rejected),
            before
        );
        // The peer's own reply to the same probe still counts.
        let ok = ProbeReply {
            id: probe.id,
            t2: RemoteTime(probe.t1.as_nanos() as i64 + 10_000_000 + 3_000_000),
            t3: RemoteTime(probe.t1.as_nanos() as i64 + 11_000_000 + 3_000_000),
        };
        let sample = sync
            .on_reply(probe.t1 + Duration::from_millis(21), PEER, &ok)
            .unwrap();
        assert_eq!(sample.rtt, Duration::from_millis(20));
        // A new peer starts from nothing: no offset, no RTT, the old probe unknown, a probe due.
        assert!(sync.set_peer(Some(other)));
        assert!(
            !sync.set_peer(Some(other)),
            "the same peer again changes nothing"
        );
        assert_eq!(sync.offset(), None);
        assert_eq!(sync.policy_rtt(now), None);
        assert_eq!(
            sync.on_reply(now, other, &ok),
            Err(ReplyError::UnknownProbe)
        );
        assert!(sync.poll_probe(now).is_some());
        sync.set_peer(None);
        assert_eq!(sync.poll_probe(now + Duration::from_secs(1)), None);
    }

    #[test]
    fn policy_rtt_forgets_old_samples() {
        let mut sync = measuring(PEER);
        let mut now = Time::from_millis(1000);
        exchange(&mut sync, &mut now, 0, 100, 100);
        assert_eq!(sync.policy_rtt(now), Some(Duration::from_millis(200)));
        assert_eq!(sync.policy_rtt(now + Duration::from_secs(2)), None);
    }

    #[test]
    fn channel_stats_count_loss_reorder_duplicates_and_jitter() {
        let mut c = ChannelStats::default();
        for (seq, sent, recv) in [
            (1, 0, 10),
            (2, 5, 15),
            (4, 15, 40),
            (3, 10, 41),
            (4, 15, 42),
        ] {
            c.on_packet(seq, sent, recv);
        }
        assert_eq!(
            (c.received, c.lost, c.reordered, c.duplicates),
            (5, 0, 1, 1)
        );
        assert!(c.jitter_ns > 0.0);
        let mut gap = ChannelStats::default();
        gap.on_packet(1, 0, 0);
        gap.on_packet(10, 0, 0);
        assert_eq!(gap.lost, 8);
        assert!((gap.loss_fraction() - 0.8).abs() < 1e-12);
    }

    #[test]
    fn recent_loss_counts_only_what_was_expected_since_the_snapshot() {
        // 105 packets, every 10th lost (a loss is known once a later packet arrives); then a
        // snapshot; then 50 with none lost, then 50 with every other one lost.
        let mut c = ChannelStats::default();
        let mut seq = 0;
        let mut send = |c: &mut ChannelStats, n: u64, lose_every: u64| {
            for _ in 0..n {
                seq += 1;
                if lose_every == 0 || seq % lose_every != 0 {
                    c.on_packet(seq, seq as i64 * 20, seq as i64 * 20 + 5);
                }
            }
        };
        send(&mut c, 105, 10);
        assert!(
            (c.loss_fraction() - 10.0 / 105.0).abs() < 1e-9,
            "{}",
            c.loss_fraction()
        );
        let snapshot = c.clone();
        assert_eq!(c.loss_since(&snapshot), 0.0);
        send(&mut c, 50, 0);
        assert_eq!(c.loss_since(&snapshot), 0.0);
        send(&mut c, 50, 2);
        assert!(
            (c.loss_since(&snapshot) - 0.25).abs() < 0.02,
            "{}",
            c.loss_since(&snapshot)
        );
        // A constant transit time has no jitter.
        assert!(c.jitter_ns < 1e-9);
    }

    #[test]
    fn the_consoles_link_window_covers_ten_seconds_and_counts_commands_only_while_holding() {
        let mut w = LinkWindow::default();
        let mut c = ChannelStats::default();
        let at = |ms: u64| Time::from_millis(ms);
        // 50 states/s, every 10th lost for the first 10 s, then none; 200 commands/s sent.
        // Not holding authority for the first 3 s (nothing accepted), then every one accepted
        // but one in 100.
        let (mut sent, mut accepted) = (0u64, 0u64);
        let mut health = None;
        for ms in (0..=25_000u64).step_by(20) {
            let seq = ms / 20 + 1;
            if ms >= 10_000 || seq % 10 != 0 {
                c.on_packet(
                    seq,
                    ms as i64 * 1_000_000,
                    ms as i64 * 1_000_000 + 3_000_000,
                );
            }
            sent += 4;
            let holder = ms >= 3_000;
            if holder {
                accepted += 4;
                if ms % 500 == 0 {
                    accepted -= 1;
                }
            }
            if ms % 100 == 0 {
                let h = w.update(at(ms), &c, holder, sent, accepted);
                if ms == 2_000 {
                    assert_eq!(h.commands_accepted, None, "not the holder: no share");
                }
                if ms == 9_000 {
                    // Counted from when authority came (3 s), not from the start.
                    let share = h.commands_accepted.unwrap();
                    assert!((share - 0.99).abs() < 0.005, "{share}");
                    assert!((h.down_loss - 0.1).abs() < 0.02, "{}", h.down_loss);
                }
                health = Some(h);
            }
        }
        // 15 s after the last loss, the window has none of it.
        let h = health.unwrap();
        assert_eq!(h.down_loss, 0.0);
        assert!((h.commands_accepted.unwrap() - 0.99).abs() < 0.005);
        assert!(h.down_jitter_ms < 1e-9, "constant transit");
    }
}
