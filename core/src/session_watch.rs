//! The console's side: whether the site has closed this console's session, judged from what
//! the site sends (issue #18).
//!
//! The site seals every state for each session it counts open (`protocol::wire::seal`). When
//! its states keep arriving but none is sealed for this session any more, the site has closed
//! it — after a router died and the console's presence went with it — and the console must
//! hand-shake again. Through a second router the site's own liveliness token is back at once,
//! so the token's Delete that used to mark a lost site may never come.
//!
//! Messages sealed for other sessions alone are not enough: they arrive from the start when
//! another site shares the router, and anyone can put one on the site's keys. The site's own
//! authenticated states must have stopped for [`SESSION_CLOSED_AFTER`] too.

use std::time::Duration;

use crate::time::Time;

/// How long without a state sealed for this session, while states sealed for others still
/// arrive, before the console takes its session as closed by the site: 1 s, the site's default
/// zenoh lease (`network.lease_ms`, after which the site gives up on a silent transport), a
/// hundred states at the site's default 100 Hz.
pub const SESSION_CLOSED_AFTER: Duration = Duration::from_secs(1);

/// What the console heard on its session, since it opened.
#[derive(Debug, Clone, Copy)]
pub struct SessionWatch {
    /// When the session opened, or the newest state sealed for it.
    own: Time,
    /// The newest message sealed for other sessions only.
    foreign: Option<Time>,
}

impl SessionWatch {
    /// A session that opened at `at`.
    pub fn opened(at: Time) -> Self {
        Self {
            own: at,
            foreign: None,
        }
    }

    /// A state sealed for this session arrived at `at`.
    pub fn on_own(&mut self, at: Time) {
        self.own = self.own.max(at);
    }

    /// A message sealed, but not for this session, arrived at `at`.
    pub fn on_foreign(&mut self, at: Time) {
        self.foreign = Some(self.foreign.map_or(at, |f| f.max(at)));
    }

    /// Whether, at `now`, the site has closed this session: messages sealed for others still
    /// arrive (one within the last [`SESSION_CLOSED_AFTER`], after this session's newest own
    /// state) and none for this session came for [`SESSION_CLOSED_AFTER`].
    pub fn closed_by_site(&self, now: Time) -> bool {
        let silent = now.saturating_since(self.own) >= SESSION_CLOSED_AFTER;
        let others_heard = self
            .foreign
            .is_some_and(|f| f > self.own && now.saturating_since(f) < SESSION_CLOSED_AFTER);
        silent && others_heard
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Time {
        Time::from_millis(v)
    }

    #[test]
    fn closed_only_when_others_are_sealed_for_and_this_session_is_not_for_a_second() {
        let mut w = SessionWatch::opened(ms(0));
        // Another site's states on a shared router arrive from the start: not a closure while
        // this session's own states come.
        for t in (0..3000).step_by(10) {
            w.on_foreign(ms(t));
            w.on_own(ms(t + 5));
            assert!(!w.closed_by_site(ms(t + 9)), "at {t} ms");
        }
        // The site stops sealing for this session at 3000 ms; its states for others go on.
        for t in (3000..3990).step_by(10) {
            w.on_foreign(ms(t));
            assert!(!w.closed_by_site(ms(t)), "at {t} ms: less than a second");
        }
        w.on_foreign(ms(4000));
        assert!(
            w.closed_by_site(ms(4005)),
            "a second of silence for this session"
        );
        // A new session starts the watch again.
        let w = SessionWatch::opened(ms(4010));
        assert!(!w.closed_by_site(ms(4011)));
    }

    #[test]
    fn silence_alone_or_a_foreign_message_before_it_is_not_a_closure() {
        // Nothing arrives at all (a blackout): the lost link is the lease's business.
        let w = SessionWatch::opened(ms(0));
        assert!(!w.closed_by_site(ms(10_000)));
        // Foreign messages that stopped long ago, then silence: not "still arriving".
        let mut w = SessionWatch::opened(ms(0));
        w.on_own(ms(100));
        w.on_foreign(ms(200));
        assert!(w.closed_by_site(ms(1100)));
        assert!(
            !w.closed_by_site(ms(1300)),
            "the last foreign message is over a second old"
        );
        // Foreign messages only before this session's newest state do not count.
        let mut w = SessionWatch::opened(ms(0));
        w.on_foreign(ms(50));
        w.on_own(ms(100));
        assert!(!w.closed_by_site(ms(1150)));
        // No state yet since the session opened, others' from the start: closed after a
        // second from the opening, not at once.
        let mut w = SessionWatch::opened(ms(1000));
        w.on_foreign(ms(1001));
        assert!(!w.closed_by_site(ms(1500)));
        w.on_foreign(ms(2000));
        assert!(w.closed_by_site(ms(2000)));
    }
}
