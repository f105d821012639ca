//! What the command loop tells: the console page (with the live verdict), this console's
//! OpenIGTLink clients, the recording (forgeries refused) and the terminal's status line.

use std::time::{Duration, Instant};

use gateway_core::preflight::LiveSample;
use gateway_core::protocol::wire::SiteState;
use gateway_core::supervisor::Reason;

use super::CommandLoop;
use crate::input::OperatorInput;
use crate::remote::igtl::{igtl_pose, IGTL_RATE_HZ};
use crate::remote::status::{console_status, link_word, state_name, FromSite, LinkNow, RefusedNow};

impl CommandLoop {
    /// The poses and state for this console's OpenIGTLink clients, at their rate.
    pub(super) fn tell_igtl(&mut self, latest: Option<&(SiteState, Instant)>) {
        let (Some((feed, _)), Some((state, received))) = (&self.igtl, latest) else {
            return;
        };
        if !feed.wanted() || Instant::now() < self.next_igtl_pose {
            return;
        }
        self.next_igtl_pose = Instant::now() + Duration::from_secs_f64(1.0 / IGTL_RATE_HZ);
        let scene = self.site.views.scene.lock().ok().and_then(|s| s.clone());
        let since = received.elapsed();
        if let Some(pose) = scene.and_then(|(scene, _)| igtl_pose(&scene, state, since)) {
            feed.on_pose(pose);
        }
    }

    /// What the console page is told every
    /// [`STATUS_EVERY`](crate::viewer::console::STATUS_EVERY), with the live verdict.
    pub(super) fn tell_page(
        &mut self,
        sample: &OperatorInput,
        latest: Option<&(SiteState, Instant)>,
    ) {
        let Some(c) = self.console.clone() else {
            return;
        };
        if Instant::now() < self.next_console_status {
            return;
        }
        self.next_console_status = Instant::now() + crate::viewer::console::STATUS_EVERY;
        let session = self.session;
        let scene = self.site.views.scene.lock().ok().and_then(|s| s.clone());
        let roster = self.site.views.roster.lock().ok().and_then(|r| r.clone());
        if let Some((r, _)) = &roster {
            self.report.participants = r.participants.clone();
        }
        let holding = latest.is_some_and(|(s, _)| s.authority == Some(session));
        let stream = self
            .site
            .stream
            .lock()
            .map(|c| c.clone())
            .unwrap_or_default();
        let health = self.link_window.update(
            self.clocks.local(),
            &stream,
            holding,
            self.report.commands_sent,
            latest.map_or(0, |(s, _)| s.accepted),
        );
        let counts = self.downlink.counts();
        let link = LinkNow {
            health,
            refused: RefusedNow {
                forged: self.forgeries.growing(counts.unauthenticated),
                too_old: self.held_back.growing(counts.too_old),
            },
        };
        let clock = self.clocks.clock;
        // A participants list not timed before: this console's round trip by its echo.
        let echo_rtt_ms = roster.as_ref().and_then(|(r, came)| {
            if self.roster_timed == Some(*came) {
                return None;
            }
            self.roster_timed = Some(*came);
            let me = gateway_core::panel::short(session);
            let echo = r
                .participants
                .iter()
                .find(|p| p.session == me)?
                .health
                .echo?;
            let rtt = self.echo.on_echo(clock.at(*came), &echo)?;
            Some(rtt.as_secs_f64() * 1e3)
        });
        let seen = LiveSample {
            // The site measures it only for the holder (its clock probes).
            probe_rtt_ms: latest
                .filter(|_| holding)
                .and_then(|(s, _)| s.rtt_ns)
                .map(|ns| ns as f64 * 1e-6),
            video_rtt_ms: self
                .video
                .as_ref()
                .and_then(|v| v.rtt())
                .map(|d| d.as_secs_f64() * 1e3),
            echo_rtt_ms,
            newest_state: latest.map(|(s, received)| {
                let here = clock.at(*received).as_nanos() as i64;
                (s.seq, here - s.site_time_ns as i64)
            }),
            shown: self.sink.stats().shown,
            newest_frame: [0, 1].map(|p| {
                let f = self.sink.live(p)?;
                Some((f.header.id, f.age_ms?))
            }),
            video_bytes: self
                .video
                .as_ref()
                .map(|v| v.bytes())
                .or_else(|| self.video_routers.as_ref().map(|r| r.stats().bytes)),
            health: Some(health),
            up_loss: roster
                .as_ref()
                .and_then(|(r, _)| crate::remote::up_loss(r, session)),
        };
        let published = scene.as_ref().and_then(|(s, _)| s.policy.as_ref());
        let verdict = self
            .live_verdict
            .update(self.clocks.local(), &seen, published);
        c.set_status(console_status(
            self.identity.role,
            session,
            link,
            FromSite {
                latest,
                scene: scene.as_ref().map(|(s, at)| (&**s, at.elapsed())),
                roster: roster.as_ref().map(|(r, at)| (&**r, at.elapsed())),
            },
            sample,
            &c,
            verdict,
        ));
    }

    /// Refused site messages are a fault the operator must see, and recorded: forged or
    /// altered ones, and authentic ones too old to show. Which kinds arrived since last noted.
    pub(super) fn note_refusals(&mut self) -> RefusedNow {
        let counts = self.downlink.counts();
        let (forged, note) = self.forgeries.check(counts.unauthenticated);
        if let Some(n) = note {
            self.tell_refusal(4, format!(
                "UNAUTHENTICATED site messages refused: {n} so far (not sealed for this session by the site: forged or altered on the way; not shown)"
            ));
        }
        let (too_old, note) = self.held_back.check(counts.too_old);
        if let Some(n) = note {
            self.tell_refusal(3, format!(
                "site messages refused as TOO OLD: {n} so far (the site's own, but at least {} s old by its clock as its Accept stamped it: held back on the way or replayed from earlier in the run; not shown)",
                gateway_core::protocol::site_clock::MAX_AGE.as_secs()
            ));
        }
        RefusedNow { forged, too_old }
    }

    fn tell_refusal(&self, level: u8, text: String) {
        self.log(level, text.clone());
        if self.config.status_every.is_some() {
            eprintln!("remote: {text}");
        }
    }

    /// The terminal's status line, every `status_every`.
    pub(super) fn print_status(
        &mut self,
        sample: &OperatorInput,
        latest: Option<&(SiteState, Instant)>,
        refused: RefusedNow,
    ) {
        let Some(every) = self.config.status_every else {
            return;
        };
        if Instant::now() < self.next_status {
            return;
        }
        self.next_status += every;
        let name = self.input.name();
        match latest {
            Some((s, received)) => eprintln!(
                "remote[{}]: site {:<12} scale {:.2} rtt {} one-way ~{} view {} link {} deadman {} [{}]",
                name,
                state_name(s.state),
                s.speed_scale,
                s.rtt_ns.map_or("-".into(), |n| format!("{:.1}ms", n as f64 * 1e-6)),
                s.rtt_ns.map_or("-".into(), |n| format!("{:.1}ms", n as f64 * 0.5e-6)),
                s.view_age_ns.map_or("-".into(), |n| format!("{:.0}ms", n as f64 * 1e-6)),
                link_word(received.elapsed(), refused),
                if sample.deadman { "held" } else { "released" },
                Reason::from_bits_truncate(s.reasons).names().join(",")
            ),
            None if refused.forged => eprintln!(
                "remote[{}]: NO AUTHENTICATED SITE STATE (unauthenticated messages refused)",
                name
            ),
            None if refused.too_old => eprintln!(
                "remote[{}]: NO FRESH SITE STATE (the site's messages arrive too old: held back)",
                name
            ),
            None => eprintln!("remote[{}]: waiting for site state", name),
        }
    }
}

/// A count of refused site messages, noted (logged and recorded) at most once a second while
/// it grows.
pub(super) struct RefusalNote {
    seen: u64,
    next: Instant,
}

impl RefusalNote {
    pub(super) fn new(now: Instant) -> Self {
        Self { seen: 0, next: now }
    }

    /// Whether `count` grew since it was last noted.
    pub(super) fn growing(&self, count: u64) -> bool {
        count > self.seen
    }

    /// Whether `count` grew, and the count to note now if a second has passed since the last.
    pub(super) fn check(&mut self, count: u64) -> (bool, Option<u64>) {
        let growing = self.growing(count);
        if growing && Instant::now() >= self.next {
            self.next = Instant::now() + Duration::from_secs(1);
            self.seen = count;
            return (true, Some(count));
        }
        (growing, None)
    }
}
