//! What the site did, written as JSON at exit (`--report`), and the tracing layer that counts
//! the TLS handshakes zenoh refused.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use serde::Serialize;

use gateway_link::recorder::RecorderStats;

/// One stop as the site saw it.
#[derive(Debug, Clone, Serialize)]
pub struct StopRecord {
    /// Site time of the stop, s.
    pub at_s: f64,
    /// The reason flags' names.
    pub cause: Vec<&'static str>,
    /// Time since the last accepted command, ms.
    pub since_last_command_ms: f64,
}

/// Staff actions kept in the report, at most: 1024 (a procedure has tens).
pub const MAX_STAFF_RECORDS: usize = 1024;

/// One staff action as the control loop took it.
#[derive(Debug, Clone, Serialize)]
pub struct StaffRecord {
    /// The action in words.
    pub action: &'static str,
    /// `terminal` (the terminal panel, or an action given at start) or `panel` (the page).
    pub source: &'static str,
    /// The supervisor took it (false: refused in this state).
    pub taken: bool,
    /// When the tick applied it, Unix ms.
    pub applied_unix_ms: f64,
    /// When the page saw the tap, Unix ms (the page's own time stamp; the page only).
    pub tapped_unix_ms: Option<f64>,
}

/// What the site did, written as JSON at exit (`--report`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct SiteReport {
    /// Control ticks run.
    pub ticks: u64,
    /// Commands accepted.
    pub accepted: u64,
    /// Commands refused, by reason.
    pub rejected: HashMap<&'static str, u64>,
    /// Clock probes: replies used, refused (unknown probe, bad timestamps), and refused because
    /// they came from a session other than the authority holder being measured.
    pub probe_replies: ProbeReplies,
    /// Envelopes whose HMAC tag failed (altered or forged).
    pub bad_tags: u64,
    /// Envelopes for sessions the site does not know.
    pub unknown_sessions: u64,
    /// Envelopes that did not decode.
    pub malformed: u64,
    /// Hellos refused (bad certificate, role or signature; stale, replayed, table full).
    pub handshakes_refused: u64,
    /// Of those, replayed Hellos (`gateway_core::gate::freshness`).
    pub replayed_hellos: u64,
    /// Sessions closed because nothing authenticated ever came from them
    /// (`gateway_core::gate::Gate::NEVER_HEARD_CLOSE`).
    pub never_heard_closed: u64,
    /// Sessions heard before and then silent for 10 s, closed whatever their presence
    /// (`gateway_core::gate::Gate::SILENT_CLOSE`).
    pub silent_closed: u64,
    /// Presence losses not acted on because the session was still heard (a spoofed token, or
    /// a token lost while the console's messages still came).
    pub presence_kept: u64,
    /// Of those sessions, the ones closed once they fell silent.
    pub absent_closed: u64,
    /// Sessions closed to make room in a full table for a certificate with fewer sessions
    /// open (`gateway_core::gate::Gate::admit_protecting`).
    pub sessions_evicted: u64,
    /// Hellos forgotten early to make room for a certificate with fewer remembered
    /// (`gateway_core::gate::freshness`).
    pub hellos_forgotten: u64,
    /// Hellos not verified because the handshake queue (64) was full, answered that the site is
    /// busy: a flood, or more consoles asking at once than the thread verifies (each pauses and
    /// asks again until its connect timeout, `gateway_core::pacing`).
    pub handshakes_dropped: u64,
    /// Sessions open in the gate when the site stopped.
    pub sessions_open_at_end: usize,
    /// TLS handshakes zenoh refused, observed from its WARN log lines.
    pub tls_refused: u64,
    /// Sessions established, by role.
    pub sessions: HashMap<&'static str, u64>,
    /// Inbound messages dropped because the loop's queue was full.
    pub inbound_dropped: u64,
    /// Outbound messages dropped because the publisher's queue was full.
    pub outbound_dropped: u64,
    /// The observers' signed messages not sent because no nonce could be drawn or signing
    /// failed (expected 0: ring's system generator and key do not fail on a sound machine).
    pub outbound_unsigned: u64,
    /// Whether the control loop ran with real-time priority.
    pub realtime: bool,
    /// zenoh runtime threads at real-time priority at the end (they carry control and state;
    /// `gateway_link::rt::ZenohPriority`).
    pub zenoh_threads_realtime: usize,
    /// Stops (entries into Stopping or Hold from Teleop).
    pub stops: Vec<StopRecord>,
    /// Chat and telestration through the site.
    pub proctor: ProctorStats,
    /// Staff actions, in order (the first [`MAX_STAFF_RECORDS`]).
    pub staff_actions: Vec<StaffRecord>,
    /// The staff panel page's address, if it was served.
    pub panel_url: Option<String>,
    /// States visited, in order (consecutive duplicates collapsed).
    pub states: Vec<&'static str>,
    /// Control period statistics, µs.
    pub period_us: PeriodStats,
    /// Each tick's work (inbound, supervisor, drivers, publication), µs: p50, p99, max. The
    /// tick's budget is the period.
    pub tick_work_us: [f64; 3],
    /// Largest magnet displacement from the start pose, m.
    pub max_magnet_travel_m: f64,
    /// The recording (None: recording disabled).
    pub recording: Option<RecorderStats>,
    /// The fluoroscopy relay (None: no imaging).
    pub fluoro: Option<crate::relay::RelayStats>,
    /// The OpenIGTLink server's address, if it was on.
    pub igtl_url: Option<String>,
    /// What it did.
    pub igtl: Option<gateway_link::igtl::IgtlStats>,
    /// The live Foxglove socket's address, if it was on.
    pub foxglove_url: Option<String>,
    /// What it did.
    pub foxglove: Option<gateway_link::foxglove::LiveReport>,
}

/// Proctor messages through the site (issue #15).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ProctorStats {
    /// Relayed to every console.
    pub relayed: u64,
    /// Observer consoles' beats counted for the participants' link health (not relayed).
    pub beats: u64,
    /// Refused, by reason.
    pub refused: HashMap<&'static str, u64>,
    /// Dropped because their queue (in, or out to the consoles) was full.
    pub dropped: u64,
}

/// What became of the probe replies ([`gateway_core::latency::ClockSync`]).
#[derive(Debug, Default, Clone, Copy, Serialize)]
pub struct ProbeReplies {
    /// Replies that gave a sample.
    pub used: u64,
    /// Refused: unknown or late probe, bad hold time, negative RTT.
    pub rejected: u64,
    /// Refused: not from the measured (authority) session.
    pub wrong_peer: u64,
}

/// Period statistics of the control loop.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PeriodStats {
    /// Nominal period.
    pub nominal: f64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// A tracing layer that counts zenoh's WARN lines about refused TLS handshakes: zenoh does not
/// surface them to the application (zenoh #2712, #2720), only to its log.
pub struct TlsFailureLayer {
    counter: Arc<AtomicU64>,
}

impl TlsFailureLayer {
    /// A layer counting into `counter`.
    pub fn new(counter: Arc<AtomicU64>) -> Self {
        Self { counter }
    }
}

struct MessageVisitor(String);

impl tracing::field::Visit for MessageVisitor {
    fn record_debug(&mut self, _field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        use std::fmt::Write;
        let _ = write!(self.0, "{value:?} ");
    }
}

/// Fragments of zenoh/rustls messages that mean a peer's TLS handshake was refused.
const TLS_FAILURE_MARKERS: [&str; 6] = [
    "UnknownIssuer",
    "peer sent no certificates",
    "Expired",
    "BadCertificate",
    "certificate",
    "handshake",
];

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for TlsFailureLayer {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let meta = event.metadata();
        if *meta.level() > tracing::Level::WARN || !meta.target().starts_with("zenoh") {
            return;
        }
        let mut v = MessageVisitor(String::new());
        event.record(&mut v);
        if TLS_FAILURE_MARKERS.iter().any(|m| v.0.contains(m)) {
            self.counter.fetch_add(1, Ordering::Relaxed);
            eprintln!("site: refused a peer's TLS handshake: {}", v.0.trim());
        }
    }
}

/// The status line the site prints (`--quiet` turns it off): state, speed scale, RTT, view age,
/// clearance, field, counts and every reason in force.
pub fn status_line(s: &gateway_core::supervisor::Status) -> String {
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    format!(
        "site: {:<12} scale {:.2} rtt {:>6} view {:>6} clearance {:5.1} mm field {:5.1} mT accepted {} refused {} [{}]",
        s.state.name(),
        s.speed_scale,
        s.rtt.map_or("-".into(), |d| format!("{:.1}ms", ms(d))),
        s.view_age.map_or("-".into(), |d| format!("{:.0}ms", ms(d))),
        s.clearance_m * 1e3,
        s.target_field_t * 1e3,
        s.accepted,
        s.rejected.total(),
        s.reasons.names().join(",")
    )
}
