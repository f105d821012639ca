//! Hardware behind small traits, with the simulator as the default implementation.
//!
//! The supervisor never talks to hardware: the control loop reads the drivers into a
//! `Measured`, ticks the supervisor, and writes its `Setpoint` back. The physical e-stop has a
//! real implementation ([`SerialEStop`]); fluoroscopy comes from a [`FluoroSource`] (the
//! simulator's biplane C-arm in `twin`, or a replayed run in `replay`), read by the relay
//! thread, never by the control loop.

use crate::imaging::FluoroSource;
use gateway_core::kinematics::JointVector;
use gateway_core::supervisor::{ArmMode, Setpoint};

/// The robot arm.
pub trait ArmDriver: Send {
    /// Stream one setpoint (called every control tick).
    fn command(&mut self, setpoint: &Setpoint, dt: f64);
    /// The measured joint positions.
    fn joints(&self) -> JointVector;
    /// Whether the controller reports a fault.
    fn fault(&self) -> bool;
}

/// One linear drive (guidewire or microcatheter).
pub trait LinearDrive: Send {
    /// Velocity command, m/s.
    fn command_velocity(&mut self, v: f64, dt: f64);
    /// Position readback, m.
    fn position(&self) -> f64;
    /// Motor current, A.
    fn current(&self) -> f64;
}

/// A physical e-stop input.
pub trait EStopInput: Send {
    /// Whether the button is pressed (or the line is broken: fail-safe).
    fn pressed(&mut self) -> bool;
}

/// Simulated joint servos: first-order lag toward the setpoint, so tracking error is real.
pub struct SimArm {
    q: JointVector,
    lag_s: f64,
}

impl SimArm {
    /// At `q0` with time constant `lag_s`.
    pub fn new(q0: JointVector, lag_s: f64) -> Self {
        Self { q: q0, lag_s }
    }
}

impl ArmDriver for SimArm {
    fn command(&mut self, setpoint: &Setpoint, dt: f64) {
        if setpoint.arm_mode == ArmMode::Brake {
            return; // brakes hold the current position
        }
        let alpha = if self.lag_s > 0.0 {
            (dt / self.lag_s).min(1.0)
        } else {
            1.0
        };
        self.q += (setpoint.q - self.q) * alpha;
    }
    fn joints(&self) -> JointVector {
        self.q
    }
    fn fault(&self) -> bool {
        false
    }
}

/// A simulated worm drive with viscous friction: current ∝ speed plus a resistance term.
pub struct SimDrive {
    position: f64,
    velocity: f64,
    /// A clot: extra current (A, the second value) while advancing past a position (m, the
    /// first), from `[sim] clot_at_mm` and `clot_current_a`.
    pub resistance: Option<(f64, f64)>,
}

impl SimDrive {
    /// At `position` (m).
    pub fn new(position: f64) -> Self {
        Self {
            position,
            velocity: 0.0,
            resistance: None,
        }
    }
}

impl LinearDrive for SimDrive {
    fn command_velocity(&mut self, v: f64, dt: f64) {
        self.velocity = v;
        self.position += v * dt;
    }
    fn position(&self) -> f64 {
        self.position
    }
    fn current(&self) -> f64 {
        let base = 0.1 + 40.0 * self.velocity.abs();
        match self.resistance {
            Some((at, extra)) if self.position >= at && self.velocity > 0.0 => base + extra,
            _ => base,
        }
    }
}

/// No physical e-stop wired (the simulator); the panel's e-stop still works.
pub struct NoEStop;

impl EStopInput for NoEStop {
    fn pressed(&mut self) -> bool {
        false
    }
}

/// The simulated guidewire drive's start position, m (its travel is 0–300 mm, the supervisor's
/// default `drives.guidewire.travel_mm`).
pub const SIM_GUIDEWIRE_START_M: f64 = 0.1;
/// The simulated microcatheter drive's start position, m.
pub const SIM_CATHETER_START_M: f64 = 0.05;

/// The drivers the control loop uses.
pub struct Drivers {
    /// The arm.
    pub arm: Box<dyn ArmDriver>,
    /// Guidewire drive.
    pub guidewire: Box<dyn LinearDrive>,
    /// Microcatheter drive.
    pub catheter: Box<dyn LinearDrive>,
    /// Physical e-stop.
    pub estop: Box<dyn EStopInput>,
    /// Fluoroscopy (None: no imaging relayed).
    pub fluoro: Option<Box<dyn FluoroSource>>,
}

impl Drivers {
    /// The drivers `config` asks for: the simulator for the arm and drives, and the physical
    /// e-stop if one is configured (an error names a device that cannot be opened).
    pub fn from_config(config: &crate::config::SiteConfig) -> Result<Self, DriverError> {
        let sim = &config.file.sim;
        let mut d = Self::simulated(config.start, sim.servo_lag_ms * 1e-3);
        if let Some(at) = sim.clot_at_mm {
            let mut drive = SimDrive::new(SIM_GUIDEWIRE_START_M);
            drive.resistance = Some((at * 1e-3, sim.clot_current_a));
            d.guidewire = Box::new(drive);
        }
        let f = &config.file.fluoro;
        if f.enabled {
            d.fluoro = Some(crate::imaging::open(config)?);
        }
        if let Some(path) = &config.file.drivers.estop_serial {
            let timeout = std::time::Duration::from_millis(config.file.drivers.estop_heartbeat_ms);
            d.estop = Box::new(SerialEStop::open(path, timeout)?);
        }
        Ok(d)
    }

    /// The simulated arm, drives and e-stop at `q0`, without imaging.
    pub fn simulated(q0: JointVector, lag_s: f64) -> Self {
        Drivers {
            arm: Box::new(SimArm::new(q0, lag_s)),
            guidewire: Box::new(SimDrive::new(SIM_GUIDEWIRE_START_M)),
            catheter: Box::new(SimDrive::new(SIM_CATHETER_START_M)),
            estop: Box::new(NoEStop),
            fluoro: None,
        }
    }
}

impl From<crate::imaging::SourceError> for DriverError {
    fn from(e: crate::imaging::SourceError) -> Self {
        DriverError {
            what: e.what,
            why: e.why,
        }
    }
}

/// A driver that could not be opened (start-up stops with this).
#[derive(Debug, thiserror::Error)]
#[error("{what}: {why}")]
pub struct DriverError {
    /// Which driver and device.
    pub what: String,
    /// Why.
    pub why: String,
}

/// The physical e-stop on a serial line (protocol and fail-safe reading in
/// [`gateway_core::estop`]: `OK`/`ESTOP` lines at least every 50 ms, 115200 8N1; pressed on
/// `ESTOP`, and whenever no valid line arrived for `heartbeat_timeout`).
///
/// A reader thread owns the port and stamps each valid line; the control loop only reads two
/// atomics and asks the core's rule.
pub struct SerialEStop {
    shared: std::sync::Arc<SerialShared>,
    clock: gateway_link::EpochClock,
    heartbeat_timeout: std::time::Duration,
}

#[derive(Default)]
struct SerialShared {
    /// Site-clock ns (the driver's own clock) of the last valid line, plus one (0: none yet).
    last_line: std::sync::atomic::AtomicU64,
    /// The last valid line said pressed.
    pressed: std::sync::atomic::AtomicBool,
    /// Lines that were neither `OK` nor `ESTOP`.
    garbage: std::sync::atomic::AtomicU64,
}

impl SerialEStop {
    /// Open `path` (a tty) and start reading it.
    pub fn open(
        path: &std::path::Path,
        heartbeat_timeout: std::time::Duration,
    ) -> Result<Self, DriverError> {
        use std::io::BufRead;
        use std::sync::atomic::Ordering;
        let err = |why: String| DriverError {
            what: format!("drivers.estop_serial = {}", path.display()),
            why,
        };
        let file = std::fs::OpenOptions::new()
            .read(true)
            .open(path)
            .map_err(|e| err(e.to_string()))?;
        set_raw_115200(&file).map_err(err)?;
        let shared = std::sync::Arc::new(SerialShared::default());
        let clock = gateway_link::EpochClock::starting_now();
        let reader_shared = shared.clone();
        std::thread::Builder::new()
            .name("estop-serial".into())
            .spawn(move || {
                let mut lines = std::io::BufReader::new(file);
                let mut line = Vec::new();
                loop {
                    line.clear();
                    // A read error or end of file ends the thread; the heartbeat then times
                    // out and the input reads as pressed.
                    match lines.read_until(b'\n', &mut line) {
                        Ok(0) | Err(_) => break,
                        Ok(_) => {}
                    }
                    match gateway_core::estop::parse_line(&String::from_utf8_lossy(&line)) {
                        Some(pressed) => {
                            reader_shared.pressed.store(pressed, Ordering::Relaxed);
                            let ns = clock.now().as_nanos() + 1;
                            reader_shared.last_line.store(ns, Ordering::Relaxed);
                        }
                        None => {
                            reader_shared.garbage.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
            })
            .map_err(|e| err(e.to_string()))?;
        Ok(Self {
            shared,
            clock,
            heartbeat_timeout,
        })
    }

    /// Lines that were neither `OK` nor `ESTOP`.
    pub fn garbage_lines(&self) -> u64 {
        self.shared
            .garbage
            .load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl EStopInput for SerialEStop {
    fn pressed(&mut self) -> bool {
        use gateway_core::time::Time;
        use std::sync::atomic::Ordering;
        let last = self.shared.last_line.load(Ordering::Relaxed);
        let last_valid = (last > 0).then(|| Time::from_nanos(last - 1));
        let now = self.clock.now();
        gateway_core::estop::reads_pressed(
            last_valid,
            self.shared.pressed.load(Ordering::Relaxed),
            now,
            self.heartbeat_timeout,
        )
    }
}

/// Raw mode at 115200 baud (a pseudo-terminal accepts and ignores the speed).
fn set_raw_115200(file: &std::fs::File) -> Result<(), String> {
    use std::os::fd::AsRawFd;
    let fd = file.as_raw_fd();
    // SAFETY: termios is plain data; tcgetattr fills it for a valid fd, which `file` owns.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(fd, &mut t) != 0 {
            return Err(format!(
                "not a serial line: {}",
                std::io::Error::last_os_error()
            ));
        }
        libc::cfmakeraw(&mut t);
        libc::cfsetispeed(&mut t, libc::B115200);
        libc::cfsetospeed(&mut t, libc::B115200);
        if libc::tcsetattr(fd, libc::TCSANOW, &t) != 0 {
            return Err(format!("configuring: {}", std::io::Error::last_os_error()));
        }
    }
    Ok(())
}

/// A pseudo-terminal standing in for the e-stop box's serial line: the box's end to write
/// heartbeats to, and the device path to give [`SerialEStop::open`]. For bench tests of the
/// e-stop wiring without the box (the end-to-end tests use it too). The device end stays open
/// for the life of the process, so the line never hangs up under the driver.
pub fn pseudo_terminal() -> std::io::Result<(std::fs::File, std::path::PathBuf)> {
    use std::os::fd::FromRawFd;
    let (mut master, mut slave) = (0, 0);
    // SAFETY: openpty fills two fds; the name, termios and winsize arguments may be null.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let path = std::fs::read_link(format!("/proc/self/fd/{slave}"));
    // SAFETY: both fds are fresh and owned here.
    let (master, slave) = unsafe {
        (
            std::fs::File::from_raw_fd(master),
            std::fs::File::from_raw_fd(slave),
        )
    };
    let path = path?;
    std::mem::forget(slave);
    Ok((master, path))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::time::{Duration, Instant};

    fn wait_for(e: &mut SerialEStop, want: bool, within: Duration) -> Duration {
        let t = Instant::now();
        while e.pressed() != want {
            assert!(t.elapsed() < within, "not {want} within {within:?}");
            std::thread::sleep(Duration::from_millis(1));
        }
        t.elapsed()
    }

    #[test]
    fn the_serial_estop_follows_the_line_and_fails_safe() {
        let (mut box_end, path) = pseudo_terminal().unwrap();
        let mut e = SerialEStop::open(&path, Duration::from_millis(200)).unwrap();
        // Nothing received yet: pressed (fail-safe).
        assert!(e.pressed());
        writeln!(box_end, "OK").unwrap();
        wait_for(&mut e, false, Duration::from_millis(100));
        // The button: pressed within a few ms of the line.
        writeln!(box_end, "ESTOP").unwrap();
        let t = wait_for(&mut e, true, Duration::from_millis(100));
        assert!(t < Duration::from_millis(50), "{t:?}");
        writeln!(box_end, "OK").unwrap();
        wait_for(&mut e, false, Duration::from_millis(100));
        // Garbage is not a heartbeat: after the timeout the input reads pressed.
        let t = Instant::now();
        for _ in 0..30 {
            writeln!(box_end, "O K?").unwrap();
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(e.pressed(), "garbage kept it released");
        assert!(t.elapsed() >= Duration::from_millis(200));
        assert!(e.garbage_lines() >= 30);
        // Heartbeats again, then silence (cable cut): pressed after the timeout, not before.
        writeln!(box_end, "OK").unwrap();
        wait_for(&mut e, false, Duration::from_millis(100));
        let t = wait_for(&mut e, true, Duration::from_millis(400));
        assert!(t >= Duration::from_millis(150), "{t:?}");
    }

    #[test]
    fn a_missing_or_wrong_device_is_a_clear_error() {
        let e = SerialEStop::open(Path::new("/dev/does-not-exist"), Duration::from_millis(200))
            .err()
            .unwrap();
        assert!(e.to_string().contains("/dev/does-not-exist"), "{e}");
        let e = SerialEStop::open(Path::new("/dev/null"), Duration::from_millis(200))
            .err()
            .unwrap();
        assert!(e.to_string().contains("not a serial line"), "{e}");
    }

    use std::path::Path;
}
