//! The remote gateway's shell: operator input → authenticated commands at a fixed rate over
//! zenoh/QUIC with mutual TLS; probe replies; the status line.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | the settings, checked once into a [`RemoteConfig`] |
//! | [`session`] | the session handshake with the site and the presence token |
//! | [`downlink`] | the site's state and probes, believed only when sealed for this session |
//! | [`fanout`] | fluoroscopy through the routers, believed only when signed by the site |
//! | [`run`](mod@run) | the connection and the fixed-rate command loop, step by named step |
//! | `views` | the site's newest scene and participants list, as they come |
//! | `status` | what the console page and the status line are told, with the live verdict |
//! | `igtl` | this console's OpenIGTLink server's frames and poses |
//! | [`preflight`] | `gateway-remote preflight`: the link measured to the site, for core's GO / DEGRADED / NO-GO |

pub mod config;
pub mod downlink;
pub mod fanout;
mod igtl;
pub mod preflight;
pub mod run;
pub mod session;
mod status;
mod views;

use serde::Serialize;

use gateway_link::recorder::RecorderStats;

pub use config::{ConfigError, RemoteConfig, RemoteSettings, VideoPath};
#[cfg(feature = "fault-injection")]
pub use config::{Faults, Inject};
pub use run::run;
pub use session::NoSession;

/// The share of `session`'s messages the site did not hear, as its participants list says
/// (None: it is not listed, or the site has not counted yet).
pub(crate) fn up_loss(
    roster: &gateway_core::protocol::wire::Roster,
    session: gateway_core::protocol::SessionId,
) -> Option<f64> {
    let me = gateway_core::panel::short(session);
    let p = roster.participants.iter().find(|p| p.session == me)?;
    p.health.loss_pct.map(|l| f64::from(l) / 100.0)
}

/// What the remote saw, written as JSON at exit.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RemoteReport {
    /// The session id the site assigned.
    pub session: String,
    /// Commands sent.
    pub commands_sent: u64,
    /// State messages received.
    pub states_received: u64,
    /// Probes answered.
    pub probes_answered: u64,
    /// Distinct newest frames the command loop reported (a frame is reported until a newer one
    /// is shown).
    pub frames_seen: u64,
    /// The fluoroscopy viewer's counters: received, shown, dropped by reason, age when shown.
    pub fluoro: crate::viewer::ViewStats,
    /// Where the viewer was served.
    pub viewer: Option<String>,
    /// Where OpenIGTLink was served (`--igtl`).
    pub igtl_url: Option<String>,
    /// What the OpenIGTLink server did.
    pub igtl: Option<gateway_link::igtl::IgtlStats>,
    /// The video link's counters.
    pub video_link: gateway_link::video::ClientStats,
    /// The frames that came through the routers instead (`--video zenoh`; None on the link).
    pub video_routers: Option<fanout::RouterVideoStats>,
    /// zenoh runtime threads running at real-time priority at the end ([`gateway_link::rt::ZenohPriority`]).
    pub zenoh_threads_realtime: usize,
    /// Sessions opened (1 + re-handshakes after the site closed the session on a lost link).
    pub sessions_established: u64,
    /// Whether this session ever held authority.
    pub had_authority: bool,
    /// Site states seen, in order.
    pub states: Vec<&'static str>,
    /// Control-path round trip (command sent → site state acknowledging it), ms: p50, p99, max.
    pub control_rtt_ms: [f64; 3],
    /// The recording (None: not recording).
    pub recording: Option<RecorderStats>,
    /// The site's last measured RTT, ms.
    pub site_rtt_ms: Option<f64>,
    /// Commands the site reported accepted (all sessions).
    pub site_accepted: u64,
    /// Commands the site reported refused by reason (all sessions).
    pub site_rejected: [u64; 8],
    /// The site's messages this console refused (forged, altered, or not for this session).
    pub downlink_refused: downlink::DownlinkCounts,
    /// The console page's counters (`--input console`).
    pub console: Option<gateway_core::console::PageCounts>,
    /// Beats sent (an observer console's heartbeat for the site's participants list).
    pub beats_sent: u64,
    /// Times the operator asked for control on the page (issue #15).
    pub authority_asked: u64,
    /// Times the operator handed control over on the page.
    pub authority_released: u64,
    /// The participants list as last received from the site.
    pub participants: Vec<gateway_core::gate::Participant>,
    /// The last [`ARRIVALS_KEPT`] authenticated site states: `[seq, wall-clock Unix ns
    /// when this console opened it]`, oldest first. Consoles on one machine share its wall
    /// clock, so the harness compares when each got the same state (`netem-tests fanout`:
    /// the 32nd observer against the first, issue #18); never used for a decision.
    pub state_arrivals: Vec<[u64; 2]>,
    /// The last [`ARRIVALS_KEPT`] relayed chat and telestration messages the site sent this
    /// console: `[the site's relay seq, wall-clock Unix ns when this console opened it]`, oldest
    /// first (as `state_arrivals`: for the harness's annotation lag, never for a decision).
    pub relayed_arrivals: Vec<[u64; 2]>,
    /// The last [`ARRIVALS_KEPT`] pointers this console sent by itself
    /// (`RemoteSettings::point_every`) that the site relayed back: `[the site's relay seq,
    /// wall-clock Unix ns when this console sent it]`.
    pub pointers_sent: Vec<[u64; 2]>,
}

/// Arrivals a report keeps of each kind: 2000, 20 s of states at the site's 100 Hz, about
/// 50 kB of JSON; older ones are dropped as new ones come, so a long session stays bounded.
pub const ARRIVALS_KEPT: usize = 2000;

/// The arrivals a report keeps: the newest [`ARRIVALS_KEPT`].
#[derive(Debug, Default)]
pub struct Arrivals(std::collections::VecDeque<[u64; 2]>);

impl Arrivals {
    /// Message `seq` came (or went) at wall-clock `unix_ns`.
    pub fn push(&mut self, seq: u64, unix_ns: u64) {
        if self.0.len() == ARRIVALS_KEPT {
            self.0.pop_front();
        }
        self.0.push_back([seq, unix_ns]);
    }

    /// Oldest first.
    pub fn to_vec(&self) -> Vec<[u64; 2]> {
        self.0.iter().copied().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_arrivals_keep_the_newest_and_stay_bounded() {
        let mut a = Arrivals::default();
        for seq in 0..(3 * ARRIVALS_KEPT as u64) {
            a.push(seq, 1_000 + seq);
        }
        let kept = a.to_vec();
        assert_eq!(kept.len(), ARRIVALS_KEPT);
        assert_eq!(
            kept[0],
            [2 * ARRIVALS_KEPT as u64, 1_000 + 2 * ARRIVALS_KEPT as u64]
        );
        assert_eq!(kept.last().unwrap()[0], 3 * ARRIVALS_KEPT as u64 - 1);
    }
}
