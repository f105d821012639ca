//! The control loop: one fixed-rate tick after another, each in named steps.
//!
//! ```text
//! wait_for_tick → drain_inbound → staff_input → tick → apply → observe → publish → record
//! ```
//!
//! Every decision is core's, through the journal ([`records::call`]): the gate admits sessions
//! and checks envelopes, the supervisor decides on commands, staff actions and the tick. The
//! loop moves bytes in (from the bounded inbound queue), setpoints out (to the drivers) and
//! state out (to the publisher), and never waits on zenoh.
//!
//! Here: the loop's wiring, the tick's order, staff input, the tick and its setpoints, the
//! report. The inbound step is in `inbound` (zenoh's samples and the proctors' messages, each
//! through the journal), the outward steps in `outputs` (observe, record, publish, OpenIGTLink,
//! the panel).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::Vector3;

use certs::TlsFiles;
use gateway_core::gate::Gate;
use gateway_core::kinematics::ArmModel;
use gateway_core::protocol::wire::{ProbeMsg, SiteToRemote};
use gateway_core::record::journal::{self, Entry, Input, Output};
use gateway_core::record::topics;
use gateway_core::supervisor::{Measured, Rejection, StaffAction, State, Supervisor, TickOutput};
use gateway_core::time::Time;
use gateway_link::recorder::RecordHandle;
use gateway_link::rt::{set_realtime_priority, ZenohPriority, ZENOH_PRIORITY};
use gateway_link::stats::Distribution;
use gateway_link::EpochClock;

use super::publish::{Outbound, Publisher};
use super::records::{self, SecurityLog};
use super::{Inbound, PeriodStats, SiteIo, SiteReport};
use crate::config::SiteConfig;
use crate::drivers::Drivers;
use crate::imaging::TwinInput;
use crate::relay::RelayStats;

mod inbound;
mod outputs;

/// Participants lists a second for the consoles and the panel: 4 (a console going silent
/// shows within 250 ms; the list is a few hundred bytes per console). A change of who holds or
/// asks for authority, or of who is connected, sends the list at once.
pub const ROSTER_RATE_HZ: f64 = 4.0;

/// SCHED_FIFO priority of the loop: on a loaded 2-core machine a normal-priority loop was seen
/// to start the TTL stop up to 30 ms late (above the harness relay's 45 and the remote's 40).
const LOOP_PRIORITY: i32 = 50;

/// The shell's plumbing the loop is handed.
pub struct Wiring {
    /// Envelopes, Hellos, presence and frame captures.
    pub inbound: Receiver<Inbound>,
    /// The same queue's sending end, for the relay's capture callback.
    pub frames: SyncSender<Inbound>,
    /// Inbound messages dropped because the queue was full.
    pub inbound_dropped: Arc<AtomicU64>,
    /// To the publishing thread.
    pub publisher: Publisher,
    /// The recording.
    pub recorder: Option<RecordHandle>,
    /// Site time.
    pub clock: EpochClock,
    /// The staff panel page's end, if it is served.
    pub panel: Option<super::staff::StaffPanel>,
    /// The OpenIGTLink server's feed, if it is on.
    pub igtl: Option<Arc<gateway_link::igtl::Feed>>,
    /// Envelopes from the proctor key, and their arrival.
    pub proctor: Receiver<(Vec<u8>, Instant)>,
    /// Of those, dropped because their queue was full.
    pub proctor_dropped: Arc<AtomicU64>,
    /// The fluoroscopy fan-out through the routers, if `fluoro.fanout` is on.
    pub fanout: Option<crate::relay::Fanout>,
    /// This run's stream of what the site signs once for every observer (random per run;
    /// every Accept names it: `protocol::signed`).
    pub signed_stream: u64,
    /// What encrypts the messages sealed per session under this run's key (every Accept
    /// carries the key: `gateway_core::secret`).
    pub sealer: gateway_core::secret::Sealer,
}

/// What the loop shares with the fluoroscopy relay's thread.
struct RelayLink {
    thread: Option<JoinHandle<RelayStats>>,
    twin: Arc<Mutex<TwinInput>>,
    shown_pulses: Arc<AtomicU64>,
    newest_shown_pulse: Arc<AtomicU64>,
    rtt_ns: Arc<AtomicU64>,
    commands_accepted: Arc<AtomicU64>,
    wire: Arc<Mutex<Option<crate::imaging::WireView>>>,
    /// The relay's stream id, named in every scene (None: no fluoroscopy).
    stream: Option<u64>,
    /// Each plane's geometry, named in every scene (empty: no fluoroscopy).
    planes: Vec<gateway_core::protocol::site_to_remote::ScenePlane>,
}

/// The site's fixed-rate loop and everything it owns.
pub struct ControlLoop {
    gate: Gate,
    sup: Supervisor,
    /// The staff panel's alarms, judged through the journal (`Input::Alarms`).
    alarms: gateway_core::panel::Alarms,
    arm: ArmModel,
    drivers: Drivers,
    staff: Receiver<StaffAction>,
    shutdown: Arc<AtomicBool>,
    tls_refused: Arc<AtomicU64>,
    status_every: Option<Duration>,
    apply_latency_ms: Option<Arc<Mutex<Vec<f64>>>>,
    wiring: Wiring,
    relay: RelayLink,
    // Timing.
    period: Duration,
    next_tick: Instant,
    last_tick: Option<Instant>,
    last_tick_time: Time,
    periods: Distribution,
    /// Each tick's work, from its start to its last publication (the tick budget is the period).
    work: Distribution,
    // Publishing and recording cadence.
    state_every: u64,
    /// This run's stream of what is signed once for every observer (random per run), which
    /// every Accept names.
    signed_stream: u64,
    /// Ticks between scenes for the consoles' 3D view ([`super::scene::SCENE_RATE_HZ`]).
    scene_every: u64,
    /// The participants list as last built (the consoles and the panel show it).
    roster: Vec<gateway_core::gate::Participant>,
    /// When the list goes out: at [`ROSTER_RATE_HZ`] and at once on a change of authority.
    roster_cadence: gateway_core::gate::RosterCadence,
    /// Ticks between poses for the OpenIGTLink server (`igtl.rate_hz`).
    igtl_every: u64,
    state_seq: u64,
    next_status: Instant,
    pose_every: Duration,
    next_pose: Instant,
    // Bookkeeping.
    security: SecurityLog,
    tls_seen: u64,
    recorder_failed: bool,
    /// Why the recording stopped (the panel's alarm shows it).
    recorder_error: Option<String>,
    /// The physical e-stop input as last read.
    estop_input: bool,
    panel: Option<super::staff::StaffPanel>,
    telestration: super::proctor::Telestration,
    start_magnet: Vector3<f64>,
    last_accept: Option<Time>,
    last_accepted_seq: u64,
    prev_state: State,
    pending_sent: Vec<i64>,
    zenoh_priority: ZenohPriority,
    report: SiteReport,
}

impl ControlLoop {
    /// Build the loop: the supervisor from the configuration, the relay (if the drivers have a
    /// fluoroscopy source) on its own thread with the video link's site end.
    pub fn new(config: &SiteConfig, io: SiteIo, mut wiring: Wiring) -> anyhow::Result<ControlLoop> {
        let panel = wiring.panel.take();
        let SiteIo {
            mut drivers,
            staff,
            shutdown,
            xray_on,
            tls_refused,
            status_every,
            apply_latency_ms,
            ..
        } = io;
        let q0 = drivers.arm.joints();
        let drives0 = (drivers.guidewire.position(), drivers.catheter.position());
        let settings = config.settings.clone();
        let period = settings.period;
        let sup = Supervisor::new(settings, config.arm.clone(), q0, drives0);
        let twin = Arc::new(Mutex::new(TwinInput {
            q: q0,
            guidewire_m: drives0.0,
            catheter_m: drives0.1,
        }));
        let mut relay = RelayLink {
            thread: None,
            twin,
            shown_pulses: Arc::new(AtomicU64::new(0)),
            newest_shown_pulse: Arc::new(AtomicU64::new(0)),
            rtt_ns: Arc::new(AtomicU64::new(0)),
            commands_accepted: Arc::new(AtomicU64::new(0)),
            wire: Arc::new(Mutex::new(None)),
            stream: None,
            planes: Vec::new(),
        };
        if let Some(source) = drivers.fluoro.take() {
            // The relay runs on its own thread; the loop only learns of captures (for the
            // supervisor's frame log) and hands it the twin's input and the operator's view.
            let pki = &config.file.network.pki_dir;
            let listen = config.file.fluoro.video_addr(&config.file.network.listen)?;
            let link = gateway_link::video::VideoServer::start(
                listen,
                &TlsFiles::in_dir(pki, "site"),
                tls_refused.clone(),
                config.policy(),
            )
            .with_context(|| format!("the fluoroscopy link on UDP {listen}"))?;
            let (frames_tx, frames_dropped) =
                (wiring.frames.clone(), wiring.inbound_dropped.clone());
            let stream = crate::relay::random_stream();
            relay.stream = Some(stream);
            relay.planes = crate::relay::scene_planes(
                &config.file.fluoro,
                config.settings.field_target.coords.map(|v| v * 1e3).into(),
            );
            relay.thread = Some(crate::relay::spawn(
                link,
                &config.file.fluoro,
                crate::relay::RelayIo {
                    source,
                    twin: relay.twin.clone(),
                    xray_on,
                    shown_pulses: relay.shown_pulses.clone(),
                    newest_shown_pulse: relay.newest_shown_pulse.clone(),
                    rtt_ns: relay.rtt_ns.clone(),
                    commands_accepted: relay.commands_accepted.clone(),
                    wire: relay.wire.clone(),
                    igtl: wiring.igtl.clone(),
                    patient_origin_mm: config.settings.field_target.coords.map(|v| v * 1e3).into(),
                    on_capture: Box::new(move |plane, id, at| {
                        if frames_tx
                            .try_send(Inbound::Frame { plane, id, at })
                            .is_err()
                        {
                            frames_dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }),
                    shutdown: shutdown.clone(),
                    recorder: wiring.recorder.clone(),
                    epoch: wiring.clock.epoch(),
                    stream,
                    fanout: wiring.fanout.take(),
                },
            )?);
        }
        let dt = period.as_secs_f64();
        let prev_state = sup.state();
        let signed_stream = wiring.signed_stream;
        let mut control = ControlLoop {
            gate: Gate::with_policy(config.policy()),
            sup,
            alarms: gateway_core::panel::Alarms::new(),
            arm: config.arm.clone(),
            drivers,
            staff,
            shutdown,
            tls_refused,
            status_every,
            apply_latency_ms,
            wiring,
            relay,
            period,
            next_tick: Instant::now(),
            last_tick: None,
            last_tick_time: Time::ZERO,
            periods: Distribution::micros(),
            work: Distribution::micros(),
            state_every: ((1.0 / config.file.state.rate_hz) / dt).round().max(1.0) as u64,
            signed_stream,
            scene_every: ((1.0 / super::scene::SCENE_RATE_HZ) / dt).round().max(1.0) as u64,
            roster: Vec::new(),
            roster_cadence: gateway_core::gate::RosterCadence::new(
                ((1.0 / ROSTER_RATE_HZ) / dt).round().max(1.0) as u64,
            ),
            igtl_every: ((1.0 / config.file.igtl.rate_hz) / dt).round().max(1.0) as u64,
            state_seq: 0,
            next_status: Instant::now(),
            pose_every: Duration::from_secs_f64(1.0 / config.file.record.pose_rate_hz),
            next_pose: Instant::now(),
            security: SecurityLog::default(),
            tls_seen: 0,
            recorder_failed: false,
            recorder_error: None,
            estop_input: false,
            panel: None,
            telestration: super::proctor::Telestration::new(config.file.fluoro.pixels),
            start_magnet: config.arm.forward(&config.start).magnet.translation.vector,
            last_accept: None,
            last_accepted_seq: 0,
            prev_state,
            pending_sent: Vec::new(),
            zenoh_priority: ZenohPriority::new(ZENOH_PRIORITY, false),
            report: SiteReport {
                period_us: PeriodStats {
                    nominal: dt * 1e6,
                    ..Default::default()
                },
                ..Default::default()
            },
        };
        control.panel = panel;
        Ok(control)
    }

    /// Run until shutdown, at real-time priority where the process may have it.
    pub fn run(&mut self) {
        let realtime = set_realtime_priority(LOOP_PRIORITY);
        self.report.realtime = realtime;
        self.zenoh_priority = ZenohPriority::new(ZENOH_PRIORITY, realtime);
        if !realtime {
            eprintln!("site: could not get real-time priority (SCHED_FIFO) for the control loop; running at normal priority");
        }
        self.next_tick = Instant::now();
        while !self.shutdown.load(Ordering::Relaxed) {
            self.wait_for_tick();
            self.drain_inbound();
            self.drain_proctor();
            let now = self.wiring.clock.now();
            self.staff_input(now);
            let out = self.tick(now);
            self.apply(&out);
            self.observe(now, &out);
            let fk = self.arm.forward(&out.setpoint.q);
            let travel = (fk.magnet.translation.vector - self.start_magnet).norm();
            self.report.max_magnet_travel_m = self.report.max_magnet_travel_m.max(travel);
            self.record_extras(now, &out.setpoint.q);
            self.publish(now, &out, &fk);
            self.feed_igtl(&out, &fk);
            self.update_panel(now, &out);
            // The tick's work, against its budget (the period).
            if let Some(start) = self.last_tick {
                self.work.record_us(start.elapsed().as_secs_f64() * 1e6);
            }
            // After the tick's work: zenoh workers started since the last look become real-time.
            self.zenoh_priority.poll(Instant::now());
        }
    }

    /// Sleep to the next period boundary; measure the period.
    fn wait_for_tick(&mut self) {
        let now = Instant::now();
        if now < self.next_tick {
            std::thread::sleep(self.next_tick - now);
        }
        self.next_tick += self.period;
        let tick_start = Instant::now();
        if let Some(prev) = self.last_tick {
            let us = (tick_start - prev).as_secs_f64() * 1e6;
            if us > 5_000.0 && std::env::var_os("SITE_DEBUG_PERIODS").is_some() {
                let ticks = self.report.ticks;
                self.wiring
                    .publisher
                    .log(format!("site: long period {us:.0} µs at tick {ticks}"));
            }
            self.periods.record_us(us);
        }
        self.last_tick = Some(tick_start);
        if tick_start > self.next_tick + self.period * 10 {
            self.next_tick = tick_start + self.period; // far behind (e.g. SIGSTOP): do not burst
        }
    }

    /// Staff actions from the terminal panel and the panel page; refused ones are told on
    /// stderr (and in the page's log). TLS refusals the transport counted since the last tick
    /// become a security record.
    fn staff_input(&mut self, now: Time) {
        let mut taps: Vec<(StaffAction, &'static str, Option<f64>)> = Vec::new();
        while let Ok(action) = self.staff.try_recv() {
            taps.push((action, "terminal", None));
        }
        let panel_taps = self.panel.as_mut().map(|p| p.drain()).unwrap_or_default();
        for tap in panel_taps {
            match tap {
                super::staff::Tap::Staff(action, tapped) => taps.push((action, "panel", tapped)),
                super::staff::Tap::XRay(on) => {
                    self.call(Input::XRay { at: now, on });
                }
                super::staff::Tap::Acknowledge(kind) => {
                    let out = self.call(Input::Acknowledge { at: now, kind });
                    let rec = self.wiring.recorder.as_ref();
                    if let Some(panel) = &mut self.panel {
                        match out {
                            Output::Alarms(Some(changes)) => {
                                panel.alarm_changes(now, &changes, rec)
                            }
                            _ => panel.nothing_to_acknowledge(now, kind),
                        }
                    }
                }
            }
        }
        for (action, source, tapped_unix_ms) in taps {
            let result = self.call(Input::Staff { at: now, action });
            if let Output::Action(Err(e)) = &result {
                self.wiring
                    .publisher
                    .log(format!("site: staff action {action:?} refused: {e}"));
            }
            if self.report.staff_actions.len() < super::report::MAX_STAFF_RECORDS {
                self.report.staff_actions.push(super::report::StaffRecord {
                    action: gateway_core::panel::staff_words(action),
                    source,
                    taken: matches!(result, Output::Action(Ok(_))),
                    applied_unix_ms: crate::panel::web::unix_ms(),
                    tapped_unix_ms,
                });
            }
        }
        let tls = self.tls_refused.load(Ordering::Relaxed);
        if tls != self.tls_seen {
            let detail = format!(
                "{} TLS handshake(s) refused by the transport",
                tls - self.tls_seen
            );
            self.security(now, "tls_refused", detail);
            self.tls_seen = tls;
        }
    }

    /// The supervisor's tick with what the drivers measure, through the journal; the probe it
    /// asks for goes to the session that holds authority.
    fn tick(&mut self, now: Time) -> TickOutput {
        let measured = Measured {
            q: Some(self.drivers.arm.joints()),
            guidewire_current_a: self.drivers.guidewire.current(),
            catheter_current_a: self.drivers.catheter.current(),
            driver_fault: self.drivers.arm.fault(),
        };
        let estop_pressed = self.drivers.estop.pressed();
        self.estop_input = estop_pressed;
        // The typed parts of `journal::apply` for a tick, recorded as the same entry.
        let (output, probe) =
            journal::tick(&mut self.gate, &mut self.sup, now, estop_pressed, &measured);
        let probe_to = probe.and(self.sup.probe_peer());
        if let Some(rec) = &self.wiring.recorder {
            let entry = Entry {
                input: Input::Tick {
                    at: now,
                    estop_pressed,
                    measured,
                },
                output: Output::Tick {
                    output: output.clone(),
                    probe,
                    probe_to,
                },
            };
            rec.record(topics::SITE_TICK, now, entry);
        }
        if let (Some(session), Some(p)) = (probe_to, probe) {
            let msg = SiteToRemote::Probe(ProbeMsg {
                session,
                id: p.id,
                t1_ns: p.t1.as_nanos(),
            });
            // Sealed for the authority holder alone: no other console can answer it.
            if let Some(sealed) = self.gate.seal_for(session, &msg, &mut self.wiring.sealer) {
                self.wiring.publisher.send(Outbound::Probe, sealed);
            }
        }
        self.report.ticks += 1;
        output
    }

    /// The setpoint to the drivers; the twin's input to the relay.
    fn apply(&mut self, out: &TickOutput) {
        let dt = self.period.as_secs_f64();
        self.drivers.arm.command(&out.setpoint, dt);
        if let Some(log) = &self.apply_latency_ms {
            let applied = self.wiring.clock.signed_nanos(Instant::now());
            if let Ok(mut log) = log.lock() {
                log.extend(
                    self.pending_sent
                        .drain(..)
                        .map(|sent| (applied - sent) as f64 * 1e-6),
                );
            }
        }
        let d = &mut self.drivers;
        d.guidewire
            .command_velocity(out.setpoint.guidewire_velocity, dt);
        d.catheter
            .command_velocity(out.setpoint.catheter_velocity, dt);
        if let Ok(mut t) = self.relay.twin.try_lock() {
            *t = TwinInput {
                q: d.arm.joints(),
                guidewire_m: d.guidewire.position(),
                catheter_m: d.catheter.position(),
            };
        }
        self.relay.rtt_ns.store(
            out.status.rtt.map_or(0, |d| d.as_nanos().max(1) as u64),
            Ordering::Relaxed,
        );
    }

    /// One call through the journal.
    fn call(&mut self, input: Input) -> Output {
        records::call(
            (&mut self.gate, &mut self.sup, &mut self.alarms),
            self.wiring.recorder.as_ref(),
            input,
        )
    }

    /// A security record (under its budget), also to the panel page's log.
    fn security(&mut self, at: Time, kind: &str, detail: String) {
        let rec = self.wiring.recorder.as_ref();
        if let (Some(line), Some(panel)) =
            (self.security.record(rec, at, kind, detail), &mut self.panel)
        {
            panel.note(at, format!("security: {line}"));
        }
    }

    /// Whether staff were told, during the run, that the recording stopped.
    pub fn recorder_failure_told(&self) -> bool {
        self.recorder_failed
    }

    /// Stop the relay and fill in the report.
    pub fn finish(mut self) -> SiteReport {
        let mut report = std::mem::take(&mut self.report);
        report.fluoro = self.relay.thread.take().and_then(|r| r.join().ok());
        report.outbound_dropped = self.wiring.publisher.dropped;
        report.outbound_unsigned = self.wiring.publisher.unsigned.load(Ordering::Relaxed);
        report.accepted = self.sup.accepted();
        for r in Rejection::ALL {
            report.rejected.insert(r.name(), self.sup.rejected().get(r));
        }
        let clock = self.sup.clock();
        report.probe_replies.rejected = clock.replies_rejected;
        report.probe_replies.wrong_peer = clock.replies_wrong_peer;
        let gate = self.gate.counts();
        report.bad_tags = gate.bad_tags;
        report.unknown_sessions = gate.unknown_sessions;
        report.malformed = gate.malformed;
        report.handshakes_refused = gate.admissions_refused;
        report.replayed_hellos = gate.replayed_hellos;
        report.never_heard_closed = gate.never_heard_closed;
        report.silent_closed = gate.silent_closed;
        report.presence_kept = gate.presence_kept;
        report.absent_closed = gate.absent_closed;
        report.sessions_evicted = gate.evicted;
        report.hellos_forgotten = gate.hellos_forgotten;
        report.sessions_open_at_end = self.gate.len();
        report.tls_refused = self.tls_refused.load(Ordering::Relaxed);
        report.zenoh_threads_realtime = self.zenoh_priority.raised;
        report.inbound_dropped = self.wiring.inbound_dropped.load(Ordering::Relaxed);
        report.proctor.dropped = self.wiring.proctor_dropped.load(Ordering::Relaxed)
            + self.wiring.publisher.proctor_dropped;
        if !self.periods.is_empty() {
            let [p50, p99, max] = self.periods.p50_p99_max();
            report.period_us.p50 = p50;
            report.period_us.p99 = p99;
            report.period_us.max = max;
        }
        if !self.work.is_empty() {
            report.tick_work_us = self.work.p50_p99_max();
        }
        report
    }
}
