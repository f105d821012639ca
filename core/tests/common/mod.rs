//! A simulated world for the supervisor: a scripted remote, the site supervisor, and two
//! simulated links, advanced from deadline to deadline in simulated time.

#![allow(dead_code)]

use std::time::Duration;

use gateway_core::kinematics::{ArmModel, JointVector};
use gateway_core::latency::{Probe, ProbeReply};
use gateway_core::protocol::remote_to_site::{ModeRequest, ShownFrame, TeleopCommand};
use gateway_core::protocol::SessionId;
use gateway_core::sim::{LinkProfile, SimLink};
use gateway_core::supervisor::{
    Decision, Measured, Role, Settings, StaffAction, Supervisor, SupervisorConfig, TickOutput,
};
use gateway_core::time::{RemoteTime, Time};

/// The default start pose: magnet above the head, clear of every limit.
pub fn home() -> JointVector {
    JointVector::from_fn(|i, _| f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i]))
}

/// What the operator does at a given time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Input {
    pub deadman: bool,
    pub twist: [f64; 6],
    pub guidewire: f64,
    pub catheter: f64,
    pub mode: ModeRequest,
}

#[derive(Debug, Clone)]
pub enum Up {
    /// A command and the true (site-clock) time it was sent, for checking.
    Command(TeleopCommand, Time),
    Reply(ProbeReply),
}

#[derive(Debug, Clone)]
pub enum Down {
    Probe(Probe),
    Frame { plane: u8, id: u64 },
}

/// One accepted or refused command, with the truth the supervisor cannot see.
#[derive(Debug, Clone, Copy)]
pub struct DecisionRecord {
    pub at: Time,
    pub command: TeleopCommand,
    pub true_sent: Time,
    pub decision: Decision,
}

pub struct World {
    pub now: Time,
    pub sup: Supervisor,
    pub up: SimLink<Up>,
    pub down: SimLink<Down>,
    pub session: SessionId,
    pub seq: u64,
    pub command_period: Duration,
    pub frame_period: Duration,
    /// Remote clock = site clock + this (ns), before `clock_step`.
    pub remote_offset_ns: i64,
    /// A step of the remote clock: at this site time, by this many ns.
    pub clock_step: Option<(Time, i64)>,
    pub input: Box<dyn FnMut(Time) -> Input>,
    /// Motor currents as a function of time and the drive positions (guidewire, catheter).
    pub currents: Box<dyn FnMut(Time) -> (f64, f64)>,
    /// Whether the remote keeps sending (false: the remote process is dead).
    pub remote_alive: bool,
    /// Whether fluoroscopy frames are captured and relayed.
    pub frames_on: bool,
    pub shown: Option<ShownFrame>,
    pub decisions: Vec<DecisionRecord>,
    next_tick: Time,
    next_command: Time,
    next_frame: Time,
    frame_id: u64,
}

impl World {
    /// A world with the given supervisor config, links and seed; the remote registered, granted
    /// authority and the system armed by staff.
    pub fn new(config: SupervisorConfig, up: LinkProfile, down: LinkProfile, seed: u64) -> Self {
        Self::with_start(config, up, down, seed, home())
    }

    pub fn with_start(
        config: SupervisorConfig,
        up: LinkProfile,
        down: LinkProfile,
        seed: u64,
        q0: JointVector,
    ) -> Self {
        let arm = ArmModel::default();
        let settings = Settings::new(&config, &arm, Default::default()).expect("valid config");
        let mut sup = Supervisor::new(settings, arm, q0, (0.1, 0.05));
        let session = SessionId(0xC0FFEE);
        let t0 = Time::from_millis(1);
        sup.register_session(t0, session, Role::Operator);
        sup.request_authority(t0, session).expect("auto-grant");
        sup.on_staff(t0, StaffAction::Arm).expect("arm");
        World {
            now: t0,
            sup,
            up: SimLink::new(up, seed),
            down: SimLink::new(down, seed ^ 0x5555_5555),
            session,
            seq: 0,
            command_period: Duration::from_millis(5),
            frame_period: Duration::from_micros(66_667),
            remote_offset_ns: 3_700_000_000,
            clock_step: None,
            input: Box::new(|_| Input::default()),
            currents: Box::new(|_| (0.1, 0.1)),
            remote_alive: true,
            frames_on: true,
            shown: None,
            decisions: Vec::new(),
            next_tick: t0,
            next_command: t0,
            next_frame: t0,
            frame_id: 0,
        }
    }

    pub fn remote_clock(&self, t: Time) -> RemoteTime {
        let mut r = t.as_nanos() as i64 + self.remote_offset_ns;
        if let Some((at, step)) = self.clock_step {
            if t >= at {
                r += step;
            }
        }
        RemoteTime(r)
    }

    pub fn period(&self) -> Duration {
        self.sup.settings().period
    }

    /// Run until `end`, calling `on_tick` after every control tick.
    pub fn run_until(&mut self, end: Time, mut on_tick: impl FnMut(&mut World, &TickOutput)) {
        loop {
            let mut t = self.next_tick.min(self.next_frame);
            if let Some(probe) = self.sup.clock().next_probe_at() {
                t = t.min(probe);
            }
            if self.remote_alive {
                t = t.min(self.next_command);
            }
            if let Some(d) = self.up.next_delivery() {
                t = t.min(d);
            }
            if let Some(d) = self.down.next_delivery() {
                t = t.min(d);
            }
            if t > end {
                self.now = end;
                return;
            }
            self.now = t;
            let now = t;
            while let Some(m) = self.down.deliver(now) {
                match m {
                    Down::Probe(p) if self.remote_alive => {
                        let t2 = self.remote_clock(now);
                        let t3 = RemoteTime(t2.0 + 200_000);
                        self.up
                            .send(now, Up::Reply(ProbeReply { id: p.id, t2, t3 }));
                    }
                    Down::Frame { plane, id } => self.shown = Some(ShownFrame { plane, id }),
                    _ => {}
                }
            }
            while let Some(m) = self.up.deliver(now) {
                match m {
                    Up::Command(c, true_sent) => {
                        let decision = self.sup.on_command(now, &c);
                        self.decisions.push(DecisionRecord {
                            at: now,
                            command: c,
                            true_sent,
                            decision,
                        });
                    }
                    Up::Reply(r) => {
                        let _ = self.sup.on_probe_reply(now, self.session, &r);
                    }
                }
            }
            if let Some(p) = self.sup.poll_probe(now) {
                self.down.send(now, Down::Probe(p));
            }
            if now >= self.next_frame {
                if self.frames_on {
                    self.frame_id += 1;
                    self.sup.on_frame_captured(0, self.frame_id, now);
                    self.down.send(
                        now,
                        Down::Frame {
                            plane: 0,
                            id: self.frame_id,
                        },
                    );
                }
                self.next_frame = self.next_frame + self.frame_period;
            }
            if self.remote_alive && now >= self.next_command {
                let input = (self.input)(now);
                self.seq += 1;
                let c = TeleopCommand {
                    session: self.session,
                    seq: self.seq,
                    sent_at: self.remote_clock(now),
                    deadman: input.deadman,
                    twist: input.twist,
                    guidewire: input.guidewire,
                    catheter: input.catheter,
                    mode: input.mode,
                    shown_frame: self.shown,
                };
                self.up.send(now, Up::Command(c, now));
                self.next_command = self.next_command + self.command_period;
            }
            if now >= self.next_tick {
                let (g, c) = (self.currents)(now);
                let measured = Measured {
                    q: None,
                    guidewire_current_a: g,
                    catheter_current_a: c,
                    driver_fault: false,
                };
                let out = self.sup.tick(now, &measured);
                on_tick(self, &out);
                self.next_tick = self.next_tick + self.period();
            }
        }
    }

    /// Run for a duration.
    pub fn run_for(&mut self, d: Duration, on_tick: impl FnMut(&mut World, &TickOutput)) {
        let end = self.now + d;
        self.run_until(end, on_tick);
    }
}

/// Operator input that holds the deadman after a release of `release` and moves with `twist`.
pub fn press_after(release: Duration, twist: [f64; 6]) -> impl FnMut(Time) -> Input {
    let start = Time::from_millis(1) + release;
    move |t| Input {
        deadman: t >= start,
        twist: if t >= start { twist } else { [0.0; 6] },
        ..Default::default()
    }
}

/// The deadman held from `start` on, with `twist` throughout.
pub fn hold_from(start: Time, twist: [f64; 6]) -> impl FnMut(Time) -> Input {
    move |t| Input {
        deadman: t >= start,
        twist,
        ..Default::default()
    }
}

/// A bench-test config: no imaging needed.
pub fn no_view_config() -> SupervisorConfig {
    let mut c = SupervisorConfig::default();
    c.view.require_fresh_view = false;
    c
}

pub fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}
