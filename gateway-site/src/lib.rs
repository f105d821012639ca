//! # gateway-site
//!
//! The hospital-site gateway: the only authority over motion. It validates every command, runs
//! the safety-limited kinematics and the supervisor (from `gateway-core`), drives the hardware
//! through driver interfaces, relays fluoroscopy and records everything.
//!
//! ## Module map
//!
//! | module | what |
//! |---|---|
//! | [`plan`] | `gateway-site plan …`: pre-procedural planning from the core models, JSON on stdout |
//!
//! The control loop, transport and drivers arrive with issues #3, #4 and #7; until then the binary
//! offers the planning commands only.

pub mod plan;
