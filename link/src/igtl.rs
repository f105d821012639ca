//! The OpenIGTLink server both gateways run (issue #16: "a server at both gateways"): 3D Slicer
//! (OpenIGTLinkIF) or PLUS connect to it and receive, read-only:
//!
//! | device | message | what |
//! |---|---|---|
//! | `FluoroA`, `FluoroB` | IMAGE | each live frame of the plane, placed at the C-arm's isocentre plane (spacing = detector pitch / magnification) with the plane's axes, in the robot base frame (the patient frame's origin is the field target): at the site the detector's 16-bit counts, at the remote the 8-bit frame it shows |
//! | `MagnetToRobotBase` | TRANSFORM and POSITION | the magnet's pose (the setpoint's forward kinematics), mm, robot base frame |
//! | `TipToRobotBase` | TRANSFORM | the twin's predicted wire tip: at the free end, z along the tip |
//! | `Supervisor` | STATUS | the state (`gateway_core::igtl::status_of`), on change and every second |
//!
//! The codec and every decision about what a client sent are core's (`gateway_core::igtl`);
//! this is the sockets (moved here from the site when the remote got its own server): an accept thread, a writer and a reader per client. Nothing a client
//! sends is used: its messages are framed, checked and dropped, and a bad or oversized one
//! closes that client only. A client that cannot keep up loses frames (the newest is sent),
//! and one whose socket stops taking bytes for 2 s is closed.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use gateway_core::igtl::{self, ImageGeometry, Incoming, Pixels, StatusCode};

/// Where and how fast a server serves.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    /// Where it listens (loopback: the gateways' configurations refuse anything else, for
    /// OpenIGTLink has no authentication or encryption).
    pub listen: SocketAddr,
    /// Pose and status messages a second to each client.
    pub rate_hz: f64,
    /// Clients at once; more are refused at connect.
    pub max_clients: usize,
}

/// A client whose socket takes no bytes for this long is closed: 2 s (a frame of 1024² 16-bit
/// pixels is 2 MiB; loopback takes it in milliseconds).
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

/// One plane's newest frame.
pub struct PlaneFrame {
    /// Frame id (the video link's).
    pub id: u64,
    /// Capture, ns since the Unix epoch.
    pub unix_ns: u64,
    /// Where it lies.
    pub geometry: ImageGeometry,
    /// Row by row.
    pub pixels: FramePixels,
}

/// A frame's grey pixels.
#[derive(Debug, Clone)]
pub enum FramePixels {
    /// The detector's counts (the site).
    U16(Vec<u16>),
    /// Display levels (the remote's decoded frame, shared with its viewer).
    U8(Arc<Vec<u8>>),
}

impl FramePixels {
    fn as_pixels(&self) -> Pixels<'_> {
        match self {
            FramePixels::U16(p) => Pixels::U16(p),
            FramePixels::U8(p) => Pixels::U8(p),
        }
    }
}

/// The poses and the state, as the control loop last set them.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// When, ns since the Unix epoch.
    pub unix_ns: u64,
    /// The magnet's pose: the upper 3×4 of its transform, mm.
    pub magnet: [[f32; 4]; 3],
    /// The magnet's orientation (x, y, z, w).
    pub magnet_quaternion: [f32; 4],
    /// The predicted tip's pose, if the twin predicts one.
    pub tip: Option<[[f32; 4]; 3]>,
    /// The supervisor's status.
    pub status: StatusCode,
    /// The state's name.
    pub state: &'static str,
    /// The reasons in words.
    pub reasons: String,
}

/// What the site hands the server: the newest frame of each plane and the newest pose.
#[derive(Default)]
pub struct Feed {
    frames: [Mutex<Option<Arc<PlaneFrame>>>; 2],
    pose: Mutex<Option<Pose>>,
    /// Clients connected now: with none, the relay does not copy its frames here (a 1024²
    /// 16-bit frame is 2 MiB, 30 of them a second).
    clients: AtomicUsize,
}

impl Feed {
    /// Whether any client is connected (frames are worth handing over).
    pub fn wanted(&self) -> bool {
        self.clients.load(Ordering::Relaxed) > 0
    }

    /// A live frame of `plane` (0 or 1).
    pub fn on_frame(&self, plane: u8, frame: PlaneFrame) {
        if let Some(slot) = self.frames.get(usize::from(plane)) {
            if let Ok(mut s) = slot.lock() {
                *s = Some(Arc::new(frame));
            }
        }
    }

    /// The newest pose and state.
    pub fn on_pose(&self, pose: Pose) {
        if let Ok(mut p) = self.pose.lock() {
            *p = Some(pose);
        }
    }

    fn frame(&self, plane: usize) -> Option<Arc<PlaneFrame>> {
        self.frames[plane].lock().ok()?.clone()
    }

    fn pose(&self) -> Option<Pose> {
        self.pose.lock().ok()?.clone()
    }
}

/// What the server did (part of the site's report).
#[derive(Debug, Clone, Default, Serialize)]
pub struct IgtlStats {
    /// Clients that connected and were served.
    pub clients: u64,
    /// Clients refused because `max_clients` were connected.
    pub refused_full: u64,
    /// Clients closed for what they sent (bad header, CRC, size), by reason.
    pub closed_bad: u64,
    /// The last such reason.
    pub last_bad: Option<String>,
    /// Clients closed because their socket stopped taking bytes.
    pub closed_slow: u64,
    /// Messages clients sent (read and ignored).
    pub messages_in: u64,
    /// IMAGE messages sent.
    pub images_sent: u64,
    /// TRANSFORM and POSITION messages sent.
    pub poses_sent: u64,
    /// STATUS messages sent.
    pub status_sent: u64,
}

#[derive(Default)]
struct Counters {
    clients: AtomicU64,
    refused_full: AtomicU64,
    closed_bad: AtomicU64,
    last_bad: Mutex<Option<String>>,
    closed_slow: AtomicU64,
    messages_in: AtomicU64,
    images_sent: AtomicU64,
    poses_sent: AtomicU64,
    status_sent: AtomicU64,
}

/// A running server.
pub struct Server {
    /// Where it listens.
    pub addr: SocketAddr,
    thread: JoinHandle<()>,
    counters: Arc<Counters>,
}

impl Server {
    /// Wait for it to stop (after `shutdown`) and say what it did.
    pub fn finish(self) -> IgtlStats {
        let _ = self.thread.join();
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        IgtlStats {
            clients: n(&c.clients),
            refused_full: n(&c.refused_full),
            closed_bad: n(&c.closed_bad),
            last_bad: c.last_bad.lock().ok().and_then(|l| l.clone()),
            closed_slow: n(&c.closed_slow),
            messages_in: n(&c.messages_in),
            images_sent: n(&c.images_sent),
            poses_sent: n(&c.poses_sent),
            status_sent: n(&c.status_sent),
        }
    }
}

/// Listen on `config.listen` and serve `feed` until `shutdown`.
pub fn serve(
    config: &ServeOptions,
    feed: Arc<Feed>,
    shutdown: Arc<AtomicBool>,
) -> std::io::Result<Server> {
    let listener = TcpListener::bind(config.listen)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let counters = Arc::new(Counters::default());
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let max = config.max_clients;
    let thread = {
        let counters = counters.clone();
        std::thread::Builder::new()
            .name("igtl-accept".into())
            .spawn(move || {
                while !shutdown.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, _)) if feed.clients.load(Ordering::Relaxed) >= max => {
                            counters.refused_full.fetch_add(1, Ordering::Relaxed);
                            let _ = stream.shutdown(Shutdown::Both);
                        }
                        Ok((stream, _)) => {
                            counters.clients.fetch_add(1, Ordering::Relaxed);
                            feed.clients.fetch_add(1, Ordering::Relaxed);
                            let (mine, counters, shutdown) =
                                (feed.clone(), counters.clone(), shutdown.clone());
                            let spawned = std::thread::Builder::new()
                                .name("igtl-client".into())
                                .spawn(move || {
                                    client(stream, &mine, &counters, &shutdown, period);
                                    mine.clients.fetch_sub(1, Ordering::Relaxed);
                                });
                            if spawned.is_err() {
                                feed.clients.fetch_sub(1, Ordering::Relaxed);
                            }
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(20)),
                    }
                }
            })?
    };
    Ok(Server {
        addr,
        thread,
        counters,
    })
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Serve one client until it goes, misbehaves, stalls, or `shutdown`.
fn client(
    stream: TcpStream,
    feed: &Feed,
    counters: &Counters,
    shutdown: &AtomicBool,
    period: Duration,
) {
    let _ = stream.set_nodelay(true);
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let closed = Arc::new(AtomicBool::new(false));
    let reader = stream.try_clone().ok().map(|mut rx| {
        let closed = closed.clone();
        std::thread::spawn(move || read_client(&mut rx, &closed))
    });
    let mut out = stream;
    let mut sent_ids = [0u64; 2];
    let mut last_status: Option<(StatusCode, &'static str)> = None;
    let mut next_status = Instant::now();
    let mut writing = || -> std::io::Result<()> {
        while !shutdown.load(Ordering::Relaxed) && !closed.load(Ordering::Relaxed) {
            for (plane, (name, sent)) in
                ["FluoroA", "FluoroB"].iter().zip(&mut sent_ids).enumerate()
            {
                let Some(f) = feed.frame(plane) else { continue };
                if f.id == *sent {
                    continue;
                }
                *sent = f.id;
                let ts = igtl::timestamp(f.unix_ns);
                if let Some(msg) = igtl::image(name, ts, &f.geometry, f.pixels.as_pixels()) {
                    out.write_all(&msg)?;
                    counters.images_sent.fetch_add(1, Ordering::Relaxed);
                }
            }
            if let Some(p) = feed.pose() {
                let ts = igtl::timestamp(p.unix_ns);
                let position = [p.magnet[0][3], p.magnet[1][3], p.magnet[2][3]];
                // POSITION before TRANSFORM: a client that keeps the newest message per device
                // (pyigtl does) then holds the full transform.
                let mut msgs = vec![
                    igtl::position("MagnetToRobotBase", ts, position, p.magnet_quaternion),
                    igtl::transform("MagnetToRobotBase", ts, &p.magnet),
                ];
                if let Some(tip) = &p.tip {
                    msgs.push(igtl::transform("TipToRobotBase", ts, tip));
                }
                for m in &msgs {
                    out.write_all(m)?;
                }
                counters
                    .poses_sent
                    .fetch_add(msgs.len() as u64, Ordering::Relaxed);
                let now = (p.status, p.state);
                if last_status != Some(now) || Instant::now() >= next_status {
                    last_status = Some(now);
                    next_status = Instant::now() + Duration::from_secs(1);
                    let msg = igtl::status(
                        "Supervisor",
                        igtl::timestamp(unix_ns()),
                        p.status as u16,
                        0,
                        p.state,
                        &p.reasons,
                    );
                    out.write_all(&msg)?;
                    counters.status_sent.fetch_add(1, Ordering::Relaxed);
                }
            }
            std::thread::sleep(period);
        }
        Ok(())
    };
    if let Err(e) = writing() {
        if matches!(
            e.kind(),
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
        ) {
            counters.closed_slow.fetch_add(1, Ordering::Relaxed);
        }
    }
    closed.store(true, Ordering::Relaxed);
    let _ = out.shutdown(Shutdown::Both);
    match reader.map(|r| r.join()) {
        Some(Ok(Ok(n))) => {
            counters.messages_in.fetch_add(n, Ordering::Relaxed);
        }
        Some(Ok(Err(e))) => {
            counters.closed_bad.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut l) = counters.last_bad.lock() {
                *l = Some(e.to_string());
            }
        }
        _ => {}
    }
}

/// Read what the client sends, framed and dropped; an error (the client misbehaved) closes the
/// connection. Returns the messages read, or why the client was closed.
fn read_client(rx: &mut TcpStream, closed: &AtomicBool) -> Result<u64, igtl::IgtlError> {
    let mut incoming = Incoming::default();
    let mut buf = [0u8; 4096];
    while !closed.load(Ordering::Relaxed) {
        match rx.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                if let Err(e) = incoming.push(&buf[..n]) {
                    closed.store(true, Ordering::Relaxed);
                    let _ = rx.shutdown(Shutdown::Both);
                    return Err(e);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => break,
        }
    }
    closed.store(true, Ordering::Relaxed);
    Ok(incoming.messages)
}
