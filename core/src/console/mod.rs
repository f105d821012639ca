//! The operator's console page: what the browser actually painted, and whether the page is
//! alive to send motion at all (issue #14).
//!
//! The remote gateway serves the console on loopback and stays the only sender of commands; the
//! page sends it a [`PageMessage`] on every animation frame (`requestAnimationFrame`): whether
//! the page is visible, the frame id it painted on each plane, and the operator's intent. This
//! module decides, from those messages and the time they came, what the next command says:
//!
//! - **Painted, not decoded.** A frame counts as shown only when the page acknowledges having
//!   painted it, and only if the remote served it to that page ([`PageView::on_served`]); the
//!   stalest painted plane is reported ([`ShownPlanes`]). Before, a frame counted once the
//!   remote had *decoded* it, so a hidden tab or a frozen page kept the site's stale-view
//!   interlock satisfied while the operator saw nothing.
//! - **A page that stops stops the motion.** No message for [`PAGE_SILENCE_LIMIT`] (a hidden
//!   tab gets no animation frames; a frozen or crashed page sends nothing), a page that says it
//!   is hidden, a closed connection or a refused message: the intent is released and nothing is
//!   reported as shown ([`PageView::fault`]).
//! - **No motion resumes by itself.** After any fault the page's deadman must be seen released
//!   once before a held deadman passes again: a page that comes back with the key still down
//!   (or a tab shown again) does not re-arm the site on its own.
//! - **One page holds the controls.** A second page is refused while one is attached: two tabs
//!   sending intents would interleave two operators' hands.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::fluoro::{FrameHeader, Kind, ShownPlanes};
use crate::protocol::remote_to_site::{ModeRequest, ShownFrame};
use crate::time::Time;

/// A page that has sent nothing for this long is taken as gone: 50 ms (issue #14: "no
/// acknowledgement for 50 ms"). A visible page sends on every animation frame, every 16.7 ms at
/// 60 Hz, so this is three frames missed; a hidden tab gets no animation frames at all.
pub const PAGE_SILENCE_LIMIT: Duration = Duration::from_millis(50);

/// The site's newest state older than this makes the console's view of the site stale: 500 ms.
/// The site sends its state at 50 Hz or more, so this is 25 states missed; it is the site's own
/// limit for a console it no longer hears (`gate::heard::SILENT_AFTER`). The status line and
/// the page then say `STALE`, and the console's OpenIGTLink server stops reporting the last
/// state as current ([`crate::igtl::console_status_of`]).
pub const SITE_STATE_STALE_AFTER: Duration = crate::gate::heard::SILENT_AFTER;

/// The largest page message read: 1 KiB (a beat is about 200 bytes of JSON).
pub const MAX_PAGE_MESSAGE: usize = 1024;

/// Frames served to the page remembered per plane, to check its acknowledgements against: 16,
/// a second of frames at 15 frames/s.
pub const SERVED_REMEMBERED: usize = 16;

/// A proctor message from the page: `{"proctor": {...}}` (chat or telestration,
/// [`crate::proctor::ProctorMsg`]). It is not a heartbeat and carries no intent: it neither
/// keeps the page alive nor moves anything.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PageProctor {
    /// The message.
    pub proctor: crate::proctor::ProctorMsg,
}

/// Whether a page message is a proctor message (`Some`, parsed and checked, or why not) rather
/// than a heartbeat (`None`). Told apart by its first key, so a malformed proctor message is
/// refused as such and does not count against the page's heartbeat.
pub fn page_proctor(bytes: &[u8]) -> Option<Result<crate::proctor::ProctorMsg, String>> {
    if !first_key_is(bytes, "proctor") {
        return None;
    }
    if bytes.len() > crate::proctor::MAX_PROCTOR_MESSAGE + 16 {
        return Some(Err(format!("a proctor message of {} bytes", bytes.len())));
    }
    Some(
        serde_json::from_slice::<PageProctor>(bytes)
            .map_err(|e| e.to_string())
            .and_then(|p| {
                p.proctor
                    .check()
                    .map(|()| p.proctor)
                    .map_err(|e| e.to_string())
            }),
    )
}

/// Whether `bytes` are a JSON object whose first key is `key`.
fn first_key_is(bytes: &[u8], key: &str) -> bool {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return false;
    };
    text.trim_start()
        .trim_start_matches('{')
        .trim_start()
        .strip_prefix('"')
        .and_then(|t| t.strip_prefix(key))
        .is_some_and(|t| t.starts_with('"'))
}

/// What an operator's page asks about authority (issue #15, the handover): ask for control, also
/// from the console holding it, or hand it over. The command loop sends it to the site, which
/// decides ([`crate::supervisor::Supervisor::request_handover`],
/// [`crate::supervisor::Supervisor::release_authority`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AuthorityIntent {
    /// Ask for control.
    Request,
    /// Hand control over (release it).
    Release,
}

/// `{"authority": "request" | "release"}` from the page.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PageAuthority {
    /// What the page asks.
    pub authority: AuthorityIntent,
}

/// Whether a page message is about authority (`Some`, parsed, or why not) rather than a
/// heartbeat (`None`); told apart by its first key, as [`page_proctor`]. Like a proctor
/// message it is no heartbeat and carries no motion.
pub fn page_authority(bytes: &[u8]) -> Option<Result<AuthorityIntent, String>> {
    if !first_key_is(bytes, "authority") {
        return None;
    }
    if bytes.len() > 64 {
        return Some(Err(format!(
            "an authority message of {} bytes",
            bytes.len()
        )));
    }
    Some(
        serde_json::from_slice::<PageAuthority>(bytes)
            .map(|p| p.authority)
            .map_err(|e| e.to_string()),
    )
}

/// What the page sends on every animation frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PageMessage {
    /// `document.visibilityState == "visible"`.
    pub visible: bool,
    /// Per plane (A, B), the id of the live frame on the canvas as of the previous animation
    /// frame (so it has been presented at least once), or none yet. A frozen review frame is
    /// reported as what it is, an old frame.
    pub painted: [Option<u64>; 2],
    /// The deadman (enabling) control as the page reads it.
    pub deadman: bool,
    /// Normalized twist, each in [−1, 1].
    #[serde(default)]
    pub twist: [f64; 6],
    /// Guidewire drive, [−1, 1].
    #[serde(default)]
    pub guidewire: f64,
    /// Microcatheter drive, [−1, 1].
    #[serde(default)]
    pub catheter: f64,
    /// Null-space reconfiguration instead of magnet position control.
    #[serde(default)]
    pub null_space: bool,
    /// Go to the site's planned pose with this index (the scene's `poses`; its "plan to branch"
    /// poses among them) instead of magnet position control: held like the deadman, the site
    /// moves toward the pose at its go-to speed while both are held.
    #[serde(default)]
    pub goto: Option<u8>,
}

/// The operator's intent as the next command carries it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PageIntent {
    /// Deadman held (and allowed).
    pub deadman: bool,
    /// Normalized twist.
    pub twist: [f64; 6],
    /// Guidewire drive.
    pub guidewire: f64,
    /// Microcatheter drive.
    pub catheter: f64,
    /// Mode.
    pub mode: ModeRequest,
}

/// Why a page message was refused (the page is told, the refusal is counted, and the intent is
/// released).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PageError {
    /// Longer than [`MAX_PAGE_MESSAGE`].
    #[error("page message of {0} bytes, more than {MAX_PAGE_MESSAGE}")]
    TooLong(usize),
    /// Not the JSON of a [`PageMessage`] (unknown fields included).
    #[error("page message not understood: {0}")]
    Malformed(String),
    /// An input outside [−1, 1] or not finite.
    #[error("page input out of range: {0}")]
    OutOfRange(&'static str),
}

/// Why the page may not move anything now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum PageFault {
    /// No page has attached yet.
    NoPage,
    /// The page's connection closed.
    Closed,
    /// The page says it is hidden.
    Hidden,
    /// Nothing from the page for longer than [`PAGE_SILENCE_LIMIT`].
    Silent,
    /// The page's last message was refused.
    Refused,
}

impl PageFault {
    /// In words, for the status line and the page.
    pub fn describe(self) -> &'static str {
        match self {
            PageFault::NoPage => "no console page attached",
            PageFault::Closed => "console page closed",
            PageFault::Hidden => "console page hidden",
            PageFault::Silent => "console page stopped painting",
            PageFault::Refused => "console page sent a refused message",
        }
    }
}

/// A second page tried to attach.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a console page is already attached; close it first")]
pub struct PageBusy;

/// What the page view counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PageCounts {
    /// Pages attached.
    pub attached: u64,
    /// Pages refused because one was attached.
    pub busy: u64,
    /// Messages taken.
    pub messages: u64,
    /// Messages refused ([`PageError`]).
    pub refused: u64,
    /// Painted ids that were not a frame served to the page (ignored).
    pub unserved: u64,
    /// Faults begun (each time the page went from able to move to not).
    pub faults: u64,
}

/// The console page as the command loop sees it.
#[derive(Debug, Clone, Default)]
pub struct PageView {
    attached: bool,
    ever_attached: bool,
    last_message: Option<Time>,
    visible: bool,
    refused_last: bool,
    intent: PageIntent,
    /// The deadman must be seen released before a held one passes (after any fault).
    rearm_needed: bool,
    /// Whether the previous [`PageView::fault`] answer was none (to count faults begun).
    was_ok: bool,
    served: [Vec<FrameHeader>; 2],
    painted: ShownPlanes,
    counts: PageCounts,
}

impl PageView {
    /// No page yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// A page asks to attach.
    pub fn attach(&mut self) -> Result<(), PageBusy> {
        if self.attached {
            self.counts.busy += 1;
            return Err(PageBusy);
        }
        self.attached = true;
        self.ever_attached = true;
        self.last_message = None;
        self.visible = false;
        self.refused_last = false;
        self.intent = PageIntent::default();
        self.rearm_needed = true;
        self.painted = ShownPlanes::default();
        self.counts.attached += 1;
        Ok(())
    }

    /// The attached page's connection closed.
    pub fn detach(&mut self) {
        self.attached = false;
        self.intent = PageIntent::default();
        self.rearm_needed = true;
    }

    /// A live frame was served to the page (it may paint it next).
    pub fn on_served(&mut self, h: &FrameHeader) {
        if h.kind != Kind::Live {
            return;
        }
        let served = &mut self.served[usize::from(h.plane.min(1))];
        if served.iter().any(|s| s.stream == h.stream && s.id == h.id) {
            return;
        }
        if served.len() == SERVED_REMEMBERED {
            served.remove(0);
        }
        served.push(*h);
    }

    /// A message from the attached page at `at`. Returns the frames it newly acknowledged as
    /// painted (for the glass-to-glass age); on a refusal the intent is released.
    pub fn on_message(&mut self, at: Time, bytes: &[u8]) -> Result<Vec<FrameHeader>, PageError> {
        if !self.attached {
            return Ok(Vec::new());
        }
        let message = match parse(bytes) {
            Ok(m) => m,
            Err(e) => {
                self.counts.refused += 1;
                self.refused_last = true;
                self.intent = PageIntent::default();
                self.rearm_needed = true;
                return Err(e);
            }
        };
        self.counts.messages += 1;
        self.refused_last = false;
        self.last_message = Some(at);
        self.visible = message.visible;
        let mut newly = Vec::new();
        for (plane, id) in message.painted.iter().enumerate() {
            let Some(id) = id else { continue };
            match self.served[plane].iter().find(|h| h.id == *id) {
                Some(h) => {
                    if self.painted.newest(plane) != Some(h.id) {
                        newly.push(*h);
                    }
                    self.painted.on_shown(h);
                }
                None => self.counts.unserved += 1,
            }
        }
        if !message.deadman {
            self.rearm_needed = false;
        }
        self.intent = PageIntent {
            deadman: message.deadman,
            twist: message.twist,
            guidewire: message.guidewire,
            catheter: message.catheter,
            mode: match (message.null_space, message.goto) {
                (true, _) => ModeRequest::NullSpace,
                (false, Some(i)) => ModeRequest::GoToPose(i),
                (false, None) => ModeRequest::Position,
            },
        };
        Ok(newly)
    }

    /// Why the page may not move anything at `now`, or none.
    pub fn fault(&self, now: Time) -> Option<PageFault> {
        if !self.ever_attached {
            return Some(PageFault::NoPage);
        }
        if !self.attached {
            return Some(PageFault::Closed);
        }
        if self.refused_last {
            return Some(PageFault::Refused);
        }
        match self.last_message {
            None => Some(PageFault::Silent),
            Some(t) if now.saturating_since(t) > PAGE_SILENCE_LIMIT => Some(PageFault::Silent),
            Some(_) if !self.visible => Some(PageFault::Hidden),
            Some(_) => None,
        }
    }

    /// What the next command carries at `now`: the page's intent, released while the page is
    /// at fault and until its deadman has been seen released after one. The caller sends
    /// exactly this; the site still applies every limit of its own.
    pub fn intent(&mut self, now: Time) -> PageIntent {
        let fault = self.fault(now);
        if fault.is_some() {
            if self.was_ok {
                self.counts.faults += 1;
            }
            self.was_ok = false;
            self.rearm_needed = true;
            return PageIntent::default();
        }
        self.was_ok = true;
        if self.rearm_needed {
            return PageIntent::default();
        }
        self.intent
    }

    /// Whether a held deadman is being withheld until the page releases it once.
    pub fn awaiting_release(&self) -> bool {
        self.rearm_needed
    }

    /// What the next command reports as shown: the stalest painted plane, nothing while the page
    /// is at fault (a hidden or frozen page shows the operator nothing new).
    pub fn shown(&self, now: Time) -> Option<ShownFrame> {
        match self.fault(now) {
            None => self.painted.report(),
            Some(_) => None,
        }
    }

    /// The counters so far.
    pub fn counts(&self) -> PageCounts {
        self.counts
    }
}

/// Parse and check one page message.
pub fn parse(bytes: &[u8]) -> Result<PageMessage, PageError> {
    if bytes.len() > MAX_PAGE_MESSAGE {
        return Err(PageError::TooLong(bytes.len()));
    }
    let m: PageMessage =
        serde_json::from_slice(bytes).map_err(|e| PageError::Malformed(e.to_string()))?;
    let unit = |v: f64| v.is_finite() && v.abs() <= 1.0;
    if !m.twist.iter().all(|v| unit(*v)) {
        return Err(PageError::OutOfRange("twist"));
    }
    if !unit(m.guidewire) {
        return Err(PageError::OutOfRange("guidewire"));
    }
    if !unit(m.catheter) {
        return Err(PageError::OutOfRange("catheter"));
    }
    if m.null_space && m.goto.is_some() {
        return Err(PageError::OutOfRange("goto together with null_space"));
    }
    Ok(m)
}

#[cfg(test)]
mod tests;
