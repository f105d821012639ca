//! The connection and the fixed-rate command loop: operator input → authenticated commands over
//! zenoh/QUIC with mutual TLS; probe replies; the status line.
//!
//! [`run`] opens a [`CommandLoop`] (the session, its subscribers and threads, the video, the
//! pages), steps it once per period until shutdown, and finishes it into the report. Each step
//! is the same named sequence: keep the session, take the operator's input and send, learn from
//! the site's newest state, the page's asks and the observer's beat, then what the page, the
//! OpenIGTLink clients and the status line are told.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use zenoh::Wait;

use certs::session::Established;
use certs::Role;
use gateway_core::console::AuthorityIntent;
use gateway_core::echo::EchoRtt;
use gateway_core::gate::heard::OBSERVER_BEAT_EVERY;
use gateway_core::latency::LinkWindow;
use gateway_core::protocol::keys::SiteKeys;
use gateway_core::protocol::remote_to_site::{ShownFrame, TeleopCommand};
use gateway_core::protocol::wire::{self, Authenticated, RemoteBody, RemoteToSite, SiteState};
use gateway_core::protocol::SessionId;
use gateway_core::record::{self, topics};
use gateway_core::session_watch::SessionWatch;
use gateway_link::recorder::{RecordHandle, Recorder};
use gateway_link::rt::{RealtimeGuard, ZenohPriority};
use gateway_link::stats::Distribution;
use gateway_link::video::VideoClient;

use super::downlink::Downlink;
use super::fanout::RouterVideo;
use super::session::{alive_token, handshake, ConsoleIdentity, Current};
use super::status::{state_name, LiveVerdict};
use super::{RemoteConfig, RemoteReport, RemoteSettings};
use crate::input::{InputSource, OperatorInput};
use crate::viewer::{Console, FrameSink};

mod open;
mod proctoring;
mod tell;

use open::{Clocks, FromSiteFeeds};

/// An operator console's heartbeat while it does not hold authority: a command every 50 ms,
/// half the site's `late` threshold for it (`gateway_core::gate::heard::LATE_AFTER`, 100 ms),
/// so that `late` means a command missed. At 100 ms, the threshold itself, a console on time
/// (taken from a 200 Hz loop, so 100–105 ms apart) showed `late` at the end of every period:
/// seen in CI in the participants list of an otherwise quiet run. An observer beats at its own
/// pace (`gateway_core::gate::heard::OBSERVER_BEAT_EVERY`).
const BEAT_EVERY: Duration = Duration::from_millis(50);

/// Connect, hand-shake, and send commands until `shutdown` (or the configured duration).
pub fn run(
    config: RemoteConfig,
    input: Box<dyn InputSource>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<RemoteReport> {
    let mut console = CommandLoop::open(config, input, shutdown)?;
    while console.running() {
        console.step()?;
    }
    console.finish()
}

/// A re-handshake running on its helper thread.
type Reconnecting = Receiver<anyhow::Result<(Established, SiteKeys)>>;

/// The console at its fixed rate: what it opened, and what its loop keeps from step to step.
struct CommandLoop {
    config: RemoteSettings,
    period: Duration,
    site_name: String,
    shutdown: Arc<AtomicBool>,
    input: Box<dyn InputSource>,
    report: RemoteReport,

    // The session.
    z: zenoh::Session,
    space: SiteKeys,
    identity: ConsoleIdentity,
    handshake_time: Duration,
    session: SessionId,
    current: Arc<RwLock<Current>>,
    downlink: Downlink,
    token: Option<zenoh::liveliness::LivelinessToken>,
    up: Arc<zenoh::pubsub::Publisher<'static>>,
    /// The commands, on the same key as `up` but best effort: as QUIC datagrams where the link
    /// offers them (`zenoh_config::command_publisher`).
    commands: zenoh::pubsub::Publisher<'static>,
    /// An observer's beats (it may not put on the command key, whose commands are every other
    /// console's heartbeat): the site's participants list tells how well it hears each console.
    beat_up: zenoh::pubsub::Publisher<'static>,
    watch: SessionWatch,
    not_for_session_seen: u64,
    reconnect: Option<Reconnecting>,
    next_reconnect: Instant,

    // Time.
    start: Instant,
    clocks: Clocks,
    next: Instant,
    realtime: RealtimeGuard,
    zenoh_priority: ZenohPriority,

    // What comes from the site, and what is made of it.
    site: FromSiteFeeds,
    sink: FrameSink,
    video: Option<VideoClient>,
    video_routers: Option<RouterVideo>,
    decoder_stop: Arc<AtomicBool>,
    decoder: JoinHandle<()>,
    igtl: Option<(Arc<gateway_link::igtl::Feed>, gateway_link::igtl::Server)>,
    next_igtl_pose: Instant,
    console: Option<Arc<Console>>,
    /// The relay subscriber and, with `point_every`, the pointer thread.
    relayed: (zenoh::pubsub::Subscriber<()>, Option<proctoring::Pointing>),
    link_window: LinkWindow,
    live_verdict: LiveVerdict,
    next_console_status: Instant,
    next_status: Instant,
    /// Forged or altered site messages, and authentic ones too old to show, as last noted.
    forgeries: tell::RefusalNote,
    held_back: tell::RefusalNote,
    recorder: Option<Recorder>,
    rec: Option<RecordHandle>,

    // What this console sends.
    /// Whether this console asks for authority by itself (on start, and whenever the staff
    /// hold it); after the operator hands over on the page, only when asked again.
    asking: bool,
    next_authority_request: Instant,
    seq: u64,
    next_idle_command: Instant,
    sent_at: VecDeque<(u64, Instant)>,
    last_acked: u64,
    rtts: Distribution,
    frames_seen: u64,
    last_frame: Option<ShownFrame>,
    beat_seq: u64,
    next_beat: Instant,
    /// When the numbered messages went out, for the round trip the participants list's echo
    /// gives (an observer through routers has no other: `core::echo`).
    echo: EchoRtt,
    /// The arrival of the participants list last timed by it.
    roster_timed: Option<Instant>,
    #[cfg(feature = "fault-injection")]
    replay: VecDeque<(Instant, Vec<u8>)>,
}

impl CommandLoop {
    /// Until shutdown, or the configured duration.
    fn running(&self) -> bool {
        !self.shutdown.load(Ordering::Relaxed)
            && self
                .config
                .duration
                .is_none_or(|d| self.start.elapsed() < d)
    }

    /// One period of the loop.
    fn step(&mut self) -> anyhow::Result<()> {
        self.zenoh_priority.poll(Instant::now());
        self.wait_for_period();
        self.keep_session()?;
        let sample = self.input.sample(self.start.elapsed());
        let shown_frame = self.input.shown(self.sink.newest_shown());
        if shown_frame != self.last_frame {
            self.frames_seen += 1;
            self.last_frame = shown_frame;
        }
        let latest = self.site.latest.lock().ok().and_then(|l| l.clone());
        self.send_command(&sample, shown_frame, latest.as_ref())?;
        if let Some(latest) = &latest {
            self.learn_from_state(latest)?;
        }
        self.take_page_intent()?;
        self.beat()?;
        self.tell_igtl(latest.as_ref());
        self.tell_page(&sample, latest.as_ref());
        let refused = self.note_refusals();
        self.print_status(&sample, latest.as_ref(), refused);
        Ok(())
    }

    fn wait_for_period(&mut self) {
        let now = Instant::now();
        if now < self.next {
            std::thread::sleep(self.next - now);
        }
        self.next += self.period;
    }

    /// The session kept: noticed closed by the site (its states no longer sealed for it, or its
    /// liveliness gone), re-opened by a handshake on a helper thread (a handshake can take
    /// seconds on a bad link, and the command stream must not wait for it), then switched to.
    /// The operator re-arms anyway.
    fn keep_session(&mut self) -> anyhow::Result<()> {
        // The site's states still arrive but are no longer sealed for this session: the site
        // closed it (core's `session_watch`; issue #18, a router that died took the console's
        // presence with it, and the site's liveliness Delete may never come through the next).
        let now_t = self.clocks.clock.at(Instant::now());
        let not_for_session = self.downlink.counts().not_for_session;
        if not_for_session > self.not_for_session_seen {
            self.not_for_session_seen = not_for_session;
            self.watch.on_foreign(now_t);
        }
        if let Some(at) = self
            .site
            .latest
            .lock()
            .ok()
            .and_then(|l| l.as_ref().map(|(_, at)| *at))
        {
            self.watch.on_own(self.clocks.clock.at(at));
        }
        let site_lost = &self.site.site_lost;
        if self.watch.closed_by_site(now_t) && !site_lost.load(Ordering::Relaxed) {
            site_lost.store(true, Ordering::Relaxed);
            self.log(
                3,
                format!(
                    "the site no longer seals its states for session {:016x}: a new handshake",
                    self.session.0
                ),
            );
        }
        if self.site.site_lost.load(Ordering::Relaxed)
            && self.reconnect.is_none()
            && Instant::now() >= self.next_reconnect
        {
            let (tx, rx) = sync_channel(1);
            let (z, signer, ca) = (
                self.z.clone(),
                self.identity.signer.clone(),
                self.identity.ca_der.clone(),
            );
            let (site, space) = (self.site_name.clone(), self.space.clone());
            std::thread::spawn(move || {
                let _ = tx.send(handshake(
                    &z,
                    &signer,
                    &ca,
                    &site,
                    Duration::from_millis(3000),
                    Some(&space),
                ));
            });
            self.reconnect = Some(rx);
        }
        let finished = self.reconnect.as_ref().and_then(|rx| rx.try_recv().ok());
        let Some(result) = finished else {
            return Ok(());
        };
        self.reconnect = None;
        self.next_reconnect = Instant::now() + Duration::from_millis(500);
        match result {
            Ok((est, _)) => self.switch_to(&est)?,
            Err(e) => self.log(3, format!("re-handshake failed: {e:#}")),
        }
        Ok(())
    }

    /// The new session of a finished re-handshake.
    fn switch_to(&mut self, est: &Established) -> anyhow::Result<()> {
        self.site.site_lost.store(false, Ordering::Relaxed);
        self.token = None;
        match alive_token(&self.z, &self.space, est.session) {
            Ok(t) => self.token = Some(t),
            Err(e) => self.log(3, format!("liveliness token: {e}")),
        }
        self.session = est.session;
        self.watch = SessionWatch::opened(self.clocks.clock.at(Instant::now()));
        // A new session's verdict starts over: the site may have restarted (its states'
        // numbering and clock with it), and the old window is another session's.
        self.live_verdict = LiveVerdict::new(self.handshake_time);
        self.echo = EchoRtt::new();
        self.roster_timed = None;
        if let Ok(mut c) = self.current.write() {
            *c = Current::of(est, &self.space);
        }
        // Nor may the old session's scene judge the new verdict or draw the new site: a
        // restarted site may publish another policy, arm and keep-out volumes.
        self.site.views.forget();
        self.last_acked = 0;
        self.report.sessions_established += 1;
        self.log(
            2,
            format!(
                "session {:016x} re-established after the link was lost",
                self.session.0
            ),
        );
        if self.config.status_every.is_some() {
            eprintln!(
                "remote: link lost and back: new session {:016x}",
                self.session.0
            );
        }
        if self.asking {
            self.put(RemoteBody::RequestAuthority)?;
        }
        Ok(())
    }

    /// Commands at the full rate only from the authority holder. An operator console that does
    /// not hold it sends one every [`BEAT_EVERY`]: its heartbeat at the site, and the site's
    /// grant (in the next state) turns it into control. An observer sends none: its beats are
    /// its heartbeat and the access-control list refuses its puts on the command key. Idle
    /// consoles at 200 a second were load through every router (docs/scale.md).
    fn send_command(
        &mut self,
        sample: &OperatorInput,
        shown_frame: Option<ShownFrame>,
        latest: Option<&(SiteState, Instant)>,
    ) -> anyhow::Result<()> {
        let holding = latest.is_some_and(|(s, _)| s.authority == Some(self.session));
        let is_operator = self.identity.role == Role::Operator;
        if !(is_operator && (holding || Instant::now() >= self.next_idle_command)) {
            return Ok(());
        }
        if !holding {
            self.next_idle_command = Instant::now() + BEAT_EVERY;
        }
        self.seq += 1;
        let command = TeleopCommand {
            session: self.session,
            seq: self.seq,
            sent_at: self.clocks.remote_now(),
            deadman: sample.deadman,
            twist: sample.twist,
            guidewire: sample.guidewire,
            catheter: sample.catheter,
            mode: sample.mode,
            shown_frame,
        };
        #[allow(unused_mut)]
        let mut bytes = self.seal(RemoteBody::Command(command))?;
        #[cfg(feature = "fault-injection")]
        {
            use super::Inject;
            if self.config.faults.inject == Inject::Tamper && self.seq.is_multiple_of(10) {
                let i = bytes.len() / 2;
                bytes[i] ^= 0x04;
            }
            if self.config.faults.inject == Inject::Replay {
                self.replay
                    .push_back((Instant::now() + Duration::from_millis(300), bytes.clone()));
            }
        }
        let _ = self.commands.put(bytes).wait();
        #[cfg(feature = "fault-injection")]
        while self
            .replay
            .front()
            .is_some_and(|(t, _)| *t <= Instant::now())
        {
            if let Some((_, b)) = self.replay.pop_front() {
                let _ = self.up.put(b).wait();
            }
        }
        self.report.commands_sent += 1;
        if let Some(rec) = &self.rec {
            let value = serde_json::json!({ "command": command });
            rec.record(topics::REMOTE_COMMAND, self.clocks.local(), value);
        }
        self.echo
            .on_sent(self.seq, self.clocks.clock.at(Instant::now()));
        self.sent_at.push_back((self.seq, Instant::now()));
        while self.sent_at.len() > 4000 {
            self.sent_at.pop_front();
        }
        Ok(())
    }

    /// The site's newest state: authority, the control round trip of the command it last
    /// accepted, and asking again for authority while nobody holds it.
    fn learn_from_state(&mut self, (s, received): &(SiteState, Instant)) -> anyhow::Result<()> {
        let mine = s.authority == Some(self.session);
        self.report.had_authority |= mine;
        let name = state_name(s.state);
        if self.report.states.last() != Some(&name) {
            self.report.states.push(name);
        }
        // Only a sequence number this console sent counts: after another console held
        // authority the site's last accepted number is that console's (a higher one would
        // otherwise hide every one of ours).
        let ours = self
            .sent_at
            .iter()
            .find(|(q, _)| *q == s.last_accepted_seq)
            .map(|(_, t)| *t);
        if let Some(t) = ours.filter(|_| mine && s.last_accepted_seq > self.last_acked) {
            self.last_acked = s.last_accepted_seq;
            let rtt = received.saturating_duration_since(t).as_secs_f64() * 1e3;
            self.rtts.record_ms(rtt);
            if let Some(rec) = &self.rec {
                let value =
                    serde_json::json!({ "control_rtt_ms": rtt, "seq": s.last_accepted_seq });
                rec.record(topics::REMOTE_LATENCY, self.clocks.local(), value);
            }
        }
        if self.asking
            && !mine
            && s.authority.is_none()
            && Instant::now() >= self.next_authority_request
        {
            self.next_authority_request = Instant::now() + Duration::from_secs(1);
            self.put(RemoteBody::RequestAuthority)?;
        }
        self.report.site_rtt_ms = s.rtt_ns.map(|n| n as f64 * 1e-6);
        self.report.site_accepted = s.accepted;
        self.report.site_rejected = s.rejected;
        Ok(())
    }

    /// The operator's ask on the page: for control (also from another console, a handover
    /// request), or to hand it over. The site decides; the state and the roster show it.
    fn take_page_intent(&mut self) -> anyhow::Result<()> {
        let Some(intent) = self
            .console
            .as_ref()
            .and_then(|c| c.take_authority_intent())
        else {
            return Ok(());
        };
        let (body, what) = match intent {
            AuthorityIntent::Request => {
                self.asking = true;
                self.report.authority_asked += 1;
                (RemoteBody::RequestHandover, "asked for control")
            }
            AuthorityIntent::Release => {
                self.asking = false;
                self.report.authority_released += 1;
                (RemoteBody::ReleaseAuthority, "handed control over")
            }
        };
        self.put(body)?;
        self.log(2, format!("the operator {what} on the console page"));
        Ok(())
    }

    /// An observer's heartbeat, every [`OBSERVER_BEAT_EVERY`].
    fn beat(&mut self) -> anyhow::Result<()> {
        if self.identity.role != Role::Observer || Instant::now() < self.next_beat {
            return Ok(());
        }
        self.next_beat = Instant::now() + OBSERVER_BEAT_EVERY;
        self.beat_seq += 1;
        let beat = self.seal(RemoteBody::Beat { seq: self.beat_seq })?;
        let _ = self.beat_up.put(beat).wait();
        self.echo
            .on_sent(self.beat_seq, self.clocks.clock.at(Instant::now()));
        Ok(())
    }

    /// Say goodbye, stop the helpers, and write the report.
    fn finish(mut self) -> anyhow::Result<RemoteReport> {
        if let Some(p) = self.relayed.1.as_mut() {
            p.stop();
        }
        self.put(RemoteBody::Goodbye)?;
        self.token = None;
        self.log(2, "goodbye sent; session ends".into());
        let mut report = std::mem::take(&mut self.report);
        if let Some(v) = self.video.take() {
            report.video_link = v.finish();
        }
        report.video_routers = self.video_routers.take().map(RouterVideo::finish);
        report.zenoh_threads_realtime = self.zenoh_priority.raised;
        self.decoder_stop.store(true, Ordering::Relaxed);
        if let Some((_, server)) = self.igtl.take() {
            report.igtl = Some(server.finish());
        }
        let Self {
            decoder,
            recorder,
            site,
            sink,
            downlink,
            console,
            rtts,
            config,
            z,
            realtime,
            ..
        } = self;
        let _ = decoder.join();
        report.recording = recorder.map(Recorder::finish);
        report.states_received = site.received.load(Ordering::Relaxed);
        report.state_arrivals = site.arrivals.lock().map(|a| a.to_vec()).unwrap_or_default();
        report.relayed_arrivals = site.relayed.lock().map(|a| a.to_vec()).unwrap_or_default();
        report.pointers_sent = site.pointed.lock().map(|a| a.to_vec()).unwrap_or_default();
        report.probes_answered = site.probes_answered.load(Ordering::Relaxed);
        report.frames_seen = self.frames_seen;
        report.fluoro = sink.stats();
        report.downlink_refused = downlink.counts();
        report.console = console.as_ref().map(|c| c.counts());
        report.beats_sent = self.beat_seq;
        if !rtts.is_empty() {
            report.control_rtt_ms = rtts.p50_p99_max();
        }
        if let Some(path) = &config.report {
            std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
        }
        let _ = z.close().wait();
        drop(site);
        // Back to normal priority only now, however the loop ended.
        drop(realtime);
        Ok(report)
    }

    /// `body` sealed for the current session with its key.
    fn seal(&self, body: RemoteBody) -> anyhow::Result<Vec<u8>> {
        let (session, key) = self
            .current
            .read()
            .map(|c| (c.session, c.key.clone()))
            .map_err(|_| anyhow::anyhow!("session lock poisoned"))?;
        Ok(wire::encode_remote_to_site(
            &RemoteToSite::Authenticated(Authenticated { session, body }),
            Some(&key),
        )?)
    }

    /// `body` sealed and put on the command key.
    fn put(&self, body: RemoteBody) -> anyhow::Result<()> {
        let _ = self.up.put(self.seal(body)?).wait();
        Ok(())
    }

    /// An event in this console's recording.
    fn log(&self, level: u8, text: String) {
        if let Some(rec) = &self.rec {
            let at = self.clocks.local();
            rec.record(
                topics::REMOTE_EVENT,
                at,
                record::foxglove_log(rec.log_time(at), level, "remote", &text, None),
            );
        }
    }
}
