//! The userspace impairment backend: a UDP relay between the remote and the site.
//!
//! The remote connects to the relay's two ports (zenoh's, and the video link's: two flows, as
//! on a real path); the relay forwards each datagram to the site's matching port and the site's
//! answers back, each direction through one [`SimLink`] for both flows (so they share its
//! delay, loss and rate limit) — the same seeded impairment model
//! the core's deterministic tests use (delay with a distribution and correlation, random and
//! Gilbert–Elliott loss, duplication, reordering, a rate limit, blackouts). QUIC runs over UDP,
//! so this impairs exactly what zenoh sends, in both directions, without kernel support (this
//! machine's kernel has no `sch_netem`). The decision sequence repeats exactly from the seed;
//! packet timing depends on the real processes.
//!
//! A schedule changes a direction's profile at given times (delay steps, blackouts, flapping);
//! the relay logs when each change took effect on its own clock, which the judge uses as the
//! fault time.

use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use gateway_core::sim::{LinkProfile, SimLink};
use gateway_core::time::Time;

/// Which way a change applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// Remote → site (commands).
    Up,
    /// Site → remote (state, probes, frames).
    Down,
    /// Both.
    Both,
}

/// A scheduled change.
#[derive(Debug, Clone)]
pub struct Change {
    /// When, after the relay starts.
    pub at: Duration,
    /// Which way.
    pub direction: Direction,
    /// The new profile for that direction (blackouts are expressed as loss = 1 for a while:
    /// two changes).
    pub profile: LinkProfile,
    /// A label for the log ("blackout", "delay 150 ms", ...).
    pub label: String,
}

/// Counters and the change log.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RelayStats {
    /// Datagrams received from the remote.
    pub up_in: u64,
    /// Datagrams forwarded to the site.
    pub up_out: u64,
    /// Datagrams received from the site.
    pub down_in: u64,
    /// Datagrams forwarded to the remote.
    pub down_out: u64,
    /// Dropped by the impairment, up.
    pub up_dropped: u64,
    /// Dropped by the impairment, down.
    pub down_dropped: u64,
    /// Changes applied: (wall-clock ns since the Unix epoch, label).
    pub changes: Vec<(u64, String)>,
}

/// A running relay.
pub struct Relay {
    /// The address the remote should connect zenoh to.
    pub addr: SocketAddr,
    /// The address the remote should connect the video link to.
    pub video_addr: SocketAddr,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<RelayStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Relay {
    /// Listen on two free loopback ports and forward to `target` (zenoh) and `video` through
    /// the impairments.
    pub fn start(
        target: SocketAddr,
        video: SocketAddr,
        up: LinkProfile,
        down: LinkProfile,
        seed: u64,
        mut schedule: Vec<Change>,
    ) -> std::io::Result<Relay> {
        let flow = |to: SocketAddr| -> std::io::Result<Flow> {
            let front = UdpSocket::bind("127.0.0.1:0")?;
            let back = UdpSocket::bind("127.0.0.1:0")?;
            back.connect(to)?;
            front.set_nonblocking(true)?;
            back.set_nonblocking(true)?;
            Ok(Flow {
                front,
                back,
                client: None,
            })
        };
        let flows = [flow(target)?, flow(video)?];
        let addr = flows[0].front.local_addr()?;
        let video_addr = flows[1].front.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(RelayStats::default()));
        schedule.sort_by_key(|c| c.at);
        let thread = {
            let stop = stop.clone();
            let stats = stats.clone();
            std::thread::Builder::new()
                .name("relay".into())
                .spawn(move || {
                    // Between the remote's loop (40) and the site's (50), so that the impairment,
                    // not the machine's scheduling, decides when a packet goes; best effort.
                    gateway_link::rt::set_realtime_priority(45);
                    let mut r = Forwarder {
                        flows,
                        up: SimLink::new(up, seed),
                        down: SimLink::new(down, seed ^ 0xD0D0_D0D0),
                        clock: gateway_link::EpochClock::starting_now(),
                        schedule: schedule.into(),
                        stats: RelayStats::default(),
                    };
                    r.run(&stop);
                    r.stats.up_dropped = r.up.dropped;
                    r.stats.down_dropped = r.down.dropped;
                    if let Ok(mut s) = stats.lock() {
                        *s = r.stats;
                    }
                })?
        };
        Ok(Relay {
            addr,
            video_addr,
            stop,
            stats,
            thread: Some(thread),
        })
    }

    /// Stop and return the counters.
    pub fn finish(mut self) -> RelayStats {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One forwarded flow: the socket the remote reaches, the one facing the site, and the remote's
/// address once it has sent.
struct Flow {
    front: UdpSocket,
    back: UdpSocket,
    client: Option<SocketAddr>,
}

struct Forwarder {
    flows: [Flow; 2],
    up: SimLink<(usize, Vec<u8>)>,
    down: SimLink<(usize, Vec<u8>)>,
    clock: gateway_link::EpochClock,
    schedule: std::collections::VecDeque<Change>,
    stats: RelayStats,
}

impl Forwarder {
    fn now(&self) -> Time {
        self.clock.now()
    }

    fn run(&mut self, stop: &AtomicBool) {
        let mut buf = vec![0u8; 65_536];
        while !stop.load(Ordering::Relaxed) {
            // Scheduled changes.
            while self
                .schedule
                .front()
                .is_some_and(|c| self.clock.epoch().elapsed() >= c.at)
            {
                let Some(c) = self.schedule.pop_front() else {
                    break;
                };
                if matches!(c.direction, Direction::Up | Direction::Both) {
                    *self.up.profile_mut() = c.profile.clone();
                }
                if matches!(c.direction, Direction::Down | Direction::Both) {
                    *self.down.profile_mut() = c.profile.clone();
                }
                self.stats.changes.push((wall_ns(), c.label));
            }
            // Wait for a datagram or the next delivery, whichever first (≤ 5 ms, so schedule
            // changes and the stop flag are seen promptly).
            let now = self.now();
            let next = [self.up.next_delivery(), self.down.next_delivery()]
                .into_iter()
                .flatten()
                .min();
            let mut wait = Duration::from_millis(5);
            if let Some(n) = next {
                wait = wait.min(n.saturating_since(now));
            }
            if let Some(c) = self.schedule.front() {
                wait = wait.min(c.at.saturating_sub(self.clock.epoch().elapsed()));
            }
            poll_all(&self.flows, wait);
            let now = self.now();
            for (i, f) in self.flows.iter_mut().enumerate() {
                while let Ok((n, from)) = f.front.recv_from(&mut buf) {
                    f.client = Some(from);
                    self.stats.up_in += 1;
                    self.up.send_sized(now, (i, buf[..n].to_vec()), n);
                }
                while let Ok(n) = f.back.recv(&mut buf) {
                    self.stats.down_in += 1;
                    self.down.send_sized(now, (i, buf[..n].to_vec()), n);
                }
            }
            let now = self.now();
            while let Some((i, p)) = self.up.deliver(now) {
                if self.flows[i].back.send(&p).is_ok() {
                    self.stats.up_out += 1;
                }
            }
            while let Some((i, p)) = self.down.deliver(now) {
                let f = &self.flows[i];
                if let Some(c) = f.client {
                    if f.front.send_to(&p, c).is_ok() {
                        self.stats.down_out += 1;
                    }
                }
            }
        }
    }
}

/// Wait until any socket is readable or `timeout` passes (µs resolution via ppoll).
fn poll_all(flows: &[Flow; 2], timeout: Duration) {
    let fd = |s: &UdpSocket| libc::pollfd {
        fd: s.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let mut fds = [
        fd(&flows[0].front),
        fd(&flows[0].back),
        fd(&flows[1].front),
        fd(&flows[1].back),
    ];
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: four valid pollfd structs owned by this frame; a valid timespec; no signal mask.
    unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        );
    }
}

/// Whether this kernel can run netem (the kernel backend): `tc qdisc add … netem` on a dummy
/// device inside a throwaway network namespace. Returns why not, if not.
pub fn kernel_netem_available() -> Result<(), String> {
    let ns = format!("tsg-netem-probe-{}", std::process::id());
    let run = |args: &[&str]| {
        std::process::Command::new(args[0])
            .args(&args[1..])
            .output()
            .map_err(|e| format!("{}: {e}", args[0]))
            .and_then(|o| {
                if o.status.success() {
                    Ok(())
                } else {
                    Err(String::from_utf8_lossy(&o.stderr).trim().to_string())
                }
            })
    };
    run(&["ip", "netns", "add", &ns])?;
    let result = run(&[
        "ip", "netns", "exec", &ns, "tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay",
        "1ms",
    ]);
    let _ = run(&["ip", "netns", "del", &ns]);
    result.map_err(|e| format!("tc netem: {e}"))
}
