//! What the console page and the status line are told: the site's state and every reason in
//! words, authority, the link's health, what this console sends, and the live pre-flight verdict.

use std::time::{Duration, Instant};

use certs::Role;
use gateway_core::latency::LinkHealth;
use gateway_core::preflight::{self, LiveJudge, LiveSample};
use gateway_core::protocol::remote_to_site::ModeRequest;
use gateway_core::protocol::wire::{Roster, SiteScene, SiteState};
use gateway_core::supervisor::{LinkPolicy, Reason, Settings, State};

pub(super) fn state_name(code: u8) -> &'static str {
    State::from_code(code).map_or("?", State::name)
}

/// Site messages refused since they were last noted: forged or altered ones, and authentic ones
/// too old to show (held back on the way or replayed from earlier in the run,
/// `protocol::site_clock`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct RefusedNow {
    pub(super) forged: bool,
    pub(super) too_old: bool,
}

/// The link as the status line shows it: up only while authenticated state keeps coming;
/// forged messages arriving are a fault of their own, never a healthy link, and so are
/// authentic ones that come too old to show.
pub(super) fn link_word(since_authentic: Duration, refused: RefusedNow) -> &'static str {
    let fresh = since_authentic <= gateway_core::console::SITE_STATE_STALE_AFTER;
    match (fresh, refused.forged, refused.too_old) {
        (true, false, false) => "up",
        (true, true, _) => "up+FORGED",
        (false, true, _) => "UNAUTHENTICATED",
        (true, false, true) => "up+TOO-OLD",
        (false, false, true) => "HELD BACK",
        (false, false, false) => "STALE",
    }
}

/// The link as the console page is told of it: core's windowed health, and whether forged,
/// altered or too old site messages are arriving now.
#[derive(Debug, Clone, Copy)]
pub(super) struct LinkNow {
    pub(super) health: LinkHealth,
    pub(super) refused: RefusedNow,
}

/// The pre-flight's verdict kept up on the console page (issue #17): [`LiveJudge`]'s figures
/// over the link window, judged by the policy the site publishes in its scene (else the
/// supervisor's defaults, and the page says so: [`preflight::judged_by`]).
pub(super) struct LiveVerdict {
    judge: LiveJudge,
    /// The policy last judged by, and what core chose for it.
    by: Option<(Option<LinkPolicy>, preflight::JudgedBy)>,
}

impl LiveVerdict {
    pub(super) fn new(handshake: Duration) -> Self {
        Self {
            judge: LiveJudge::new(handshake.as_secs_f64() * 1e3),
            by: None,
        }
    }

    pub(super) fn update(
        &mut self,
        now: gateway_core::time::Time,
        sample: &LiveSample,
        published: Option<&LinkPolicy>,
    ) -> serde_json::Value {
        let measured = self.judge.observe(now, sample);
        let by = match self.by.take() {
            Some((p, by)) if p.as_ref() == published => (p, by),
            _ => {
                let defaults =
                    || Settings::default_for(&gateway_core::kinematics::ArmModel::default());
                let by = preflight::judged_by(published, defaults, "the supervisor's defaults");
                (published.cloned(), by)
            }
        };
        let verdict = preflight::judge(&measured, &by.1.settings);
        let value = serde_json::json!({
            "verdict": verdict.verdict,
            "reasons": verdict.reasons,
            "expected_speed_scale": verdict.expected_speed_scale,
            "judged_by": by.1.from,
            "rtt_from": self.judge.rtt_from(),
            "measured": measured,
        });
        self.by = Some(by);
        value
    }
}

/// What the console has of the site's messages: the newest state (and when it came), the
/// newest scene and participants list (and their ages).
pub(super) struct FromSite<'a> {
    pub(super) latest: Option<&'a (SiteState, Instant)>,
    pub(super) scene: Option<(&'a SiteScene, Duration)>,
    pub(super) roster: Option<(&'a Roster, Duration)>,
}

/// What the console page is told every [`STATUS_EVERY`](crate::viewer::console::STATUS_EVERY):
/// the site's state and every reason in words, authority, the link, what this console sends.
pub(super) fn console_status(
    role: Role,
    session: gateway_core::protocol::SessionId,
    link: LinkNow,
    from_site: FromSite<'_>,
    sent: &crate::input::OperatorInput,
    console: &crate::viewer::Console,
    verdict: serde_json::Value,
) -> String {
    let FromSite {
        latest,
        scene,
        roster,
    } = from_site;
    let (health, refused) = (link.health, link.refused);
    let site = latest.map(|(s, received)| {
        serde_json::json!({
            "state": state_name(s.state),
            "authority": match s.authority {
                Some(a) if a == session => "this console",
                Some(_) => "another console",
                None => "none",
            },
            "reasons": Reason::from_bits_truncate(s.reasons).names(),
            "speed_scale": s.speed_scale,
            "rtt_ms": s.rtt_ns.map(|n| n as f64 * 1e-6),
            "view_age_ms": s.view_age_ns.map(|n| n as f64 * 1e-6),
            "link": link_word(received.elapsed(), refused),
            "since_state_ms": received.elapsed().as_secs_f64() * 1e3,
            "down_jitter_ms": health.down_jitter_ms,
            "down_loss": health.down_loss,
            "commands_accepted": health.commands_accepted,
        })
    });
    serde_json::json!({
        "role": role.common_name(),
        // As the site names this console to the others (chat and drawings' author).
        "session": gateway_core::panel::short(session),
        "controls": !console.read_only(),
        "site": site,
        "link": latest.map_or(
            match (refused.forged, refused.too_old) {
                (true, _) => "UNAUTHENTICATED",
                (false, true) => "HELD BACK",
                (false, false) => "waiting",
            },
            |(_, r)| link_word(r.elapsed(), refused),
        ),
        "sent": {
            "deadman": sent.deadman, "twist": sent.twist, "guidewire": sent.guidewire, "catheter": sent.catheter,
            "mode": match sent.mode {
                ModeRequest::Position => serde_json::json!("position"),
                ModeRequest::NullSpace => serde_json::json!("null space"),
                ModeRequest::GoToPose(i) => serde_json::json!({ "goto": i }),
            },
        },
        "page_fault": console.fault().map(|f| f.describe()),
        "scene": scene.map(|(s, _)| s),
        "scene_age_ms": scene.map(|(_, age)| age.as_secs_f64() * 1e3),
        "awaiting_release": console.awaiting_release(),
        "participants": roster.map(|(r, _)| &r.participants),
        "roster_age_ms": roster.map(|(_, age)| age.as_secs_f64() * 1e3),
        "verdict": verdict,
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_link_word_tells_forged_from_held_back_from_stale() {
        let (fresh, stale) = (Duration::from_millis(20), Duration::from_millis(600));
        let r = |forged, too_old| RefusedNow { forged, too_old };
        assert_eq!(link_word(fresh, r(false, false)), "up");
        assert_eq!(link_word(stale, r(false, false)), "STALE");
        // Forgeries win: they are the graver fault.
        assert_eq!(link_word(fresh, r(true, true)), "up+FORGED");
        assert_eq!(link_word(stale, r(true, true)), "UNAUTHENTICATED");
        // The site's own messages coming too old: beside fresh ones, or instead of them.
        assert_eq!(link_word(fresh, r(false, true)), "up+TOO-OLD");
        assert_eq!(link_word(stale, r(false, true)), "HELD BACK");
    }
}
