//! Hardware behind small traits, with the simulator as the default implementation.
//!
//! The supervisor never talks to hardware: the control loop reads the drivers into a
//! `Measured`, ticks the supervisor, and writes its `Setpoint` back. Issue #7 deepens the
//! simulator (vessel phantom, guidewire along centerlines, fluoroscopy images) and adds the
//! real e-stop line; these traits are the seam.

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
    /// Extra resistance (A) added while advancing past `resistance_at` (a clot); issue #7 makes
    /// this a scenario parameter.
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
}

impl Drivers {
    /// The full simulator at `q0`.
    pub fn simulated(q0: JointVector, lag_s: f64) -> Self {
        Drivers {
            arm: Box::new(SimArm::new(q0, lag_s)),
            guidewire: Box::new(SimDrive::new(0.1)),
            catheter: Box::new(SimDrive::new(0.05)),
            estop: Box::new(NoEStop),
        }
    }
}
