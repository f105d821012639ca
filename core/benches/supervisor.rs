//! Benchmark of one supervisor control tick in steady teleoperation (issue #3 target: p99 ≤
//! 20 µs, so a 1 kHz loop is feasible). The rig feeds a fresh command and answers probes so the
//! supervisor stays in Teleop with the arm moving through the whole limit pipeline.
//!
//! Besides criterion's mean, `percentiles` times 200 000 ticks one by one and prints p50, p99
//! and max, next to a baseline (the FK + Jacobian + DLS solve alone) timed the same way in the
//! same run.

// A benchmark measures wall time; the library itself never reads a clock.
#![allow(clippy::disallowed_methods)]

use criterion::{criterion_group, Criterion};
use gateway_core::kinematics::{ArmModel, DlsConfig, JacobianDecomposition, JointVector, Twist};
use gateway_core::latency::ProbeReply;
use gateway_core::protocol::remote_to_site::TeleopCommand;
use gateway_core::protocol::SessionId;
use gateway_core::supervisor::{
    Measured, Role, Settings, StaffAction, State, Supervisor, SupervisorConfig,
};
use gateway_core::time::{RemoteTime, Time};
use std::hint::black_box;
use std::time::{Duration, Instant};

struct Rig {
    sup: Supervisor,
    now: Time,
    seq: u64,
    session: SessionId,
    flip: u64,
    pending: Option<gateway_core::latency::Probe>,
}

impl Rig {
    fn new() -> Self {
        let arm = ArmModel::default();
        let mut config = SupervisorConfig::default();
        config.view.require_fresh_view = false;
        let settings = Settings::new(&config, &arm, Default::default()).unwrap();
        let q0 = JointVector::from_fn(|i, _| {
            f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i])
        });
        let mut sup = Supervisor::new(settings, arm, q0, (0.1, 0.05));
        let session = SessionId(1);
        sup.register_session(Time::ZERO, session, Role::Operator);
        sup.request_authority(Time::ZERO, session).unwrap();
        sup.on_staff(Time::ZERO, StaffAction::Arm).unwrap();
        let mut rig = Rig {
            sup,
            now: Time::from_millis(1),
            seq: 0,
            session,
            flip: 0,
            pending: None,
        };
        for deadman in [false, true] {
            for _ in 0..100 {
                rig.step(deadman);
            }
        }
        assert_eq!(rig.sup.state(), State::Teleop);
        rig
    }

    /// Advance one period: answer a due probe, send a command, tick.
    fn step(&mut self, deadman: bool) -> gateway_core::supervisor::TickOutput {
        self.now = self.now + Duration::from_millis(2);
        // The reply to last period's probe arrives now (remote clock = site clock, 1 ms each way).
        if let Some(p) = self.pending.take() {
            let t2 = RemoteTime(p.t1.as_nanos() as i64 + 1_000_000);
            let reply = ProbeReply {
                id: p.id,
                t2,
                t3: RemoteTime(t2.0 + 100_000),
            };
            let _ = self.sup.on_probe_reply(self.now, self.session, &reply);
        }
        self.pending = self.sup.poll_probe(self.now);
        self.seq += 1;
        // Sweep the twist direction so the arm keeps moving without reaching a bound.
        self.flip += 1;
        let phase = (self.flip / 1000).is_multiple_of(2);
        let sign = if phase { 1.0 } else { -1.0 };
        let mut c = TeleopCommand::idle(
            self.session,
            self.seq,
            RemoteTime(self.now.as_nanos() as i64 - 10_000_000),
            deadman,
        );
        c.twist = [0.5 * sign, 0.3 * sign, 0.0, 0.0, 0.0, 0.2 * sign];
        c.guidewire = 0.5 * sign;
        self.sup.on_command(self.now, &c);
        self.sup.tick(self.now, &Measured::default())
    }
}

fn tick(c: &mut Criterion) {
    let mut rig = Rig::new();
    c.bench_function("supervisor_command_and_tick", |b| {
        b.iter(|| black_box(rig.step(true)))
    });
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

fn percentiles() {
    let n = 200_000;
    let mut rig = Rig::new();
    let mut ticks = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        let out = rig.step(true);
        ticks.push(start.elapsed());
        black_box(out);
    }
    assert_eq!(
        rig.sup.state(),
        State::Teleop,
        "the rig stayed in teleoperation"
    );
    let arm = ArmModel::default();
    let q =
        JointVector::from_fn(|i, _| f64::to_radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0][i]));
    let dx = Twist::new(0.001, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut base = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        let fk = arm.forward(black_box(&q));
        black_box(JacobianDecomposition::new(fk.magnet_jacobian()).dls(&dx, &DlsConfig::default()));
        base.push(start.elapsed());
    }
    ticks.sort();
    base.sort();
    println!(
        "supervisor tick (command + tick), {n} ticks: p50 {:?}, p99 {:?}, max {:?}; baseline FK+J+DLS: p50 {:?}, p99 {:?}; ratio p99 {:.1}",
        percentile(&ticks, 0.5),
        percentile(&ticks, 0.99),
        ticks[n - 1],
        percentile(&base, 0.5),
        percentile(&base, 0.99),
        percentile(&ticks, 0.99).as_secs_f64() / percentile(&base, 0.99).as_secs_f64()
    );
}

criterion_group!(benches, tick);

fn main() {
    percentiles();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
