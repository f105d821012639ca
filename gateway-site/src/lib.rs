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
//! | [`cli`] | `gateway-site run`'s arguments and entry point (the harness spawns it too) |
//! | [`config`] | the TOML configuration, unknown fields refused, checked once |
//! | [`fluoro`] | synthetic fluoroscopy: C-arm projection of the vessel phantom, guidewire, marker and magnet into 12-bit frames |
//! | [`twin`] | the simulated biplane source (the digital twin) |
//! | [`replay`], [`dicom`] | recorded runs as sources: PNG folders, multi-frame X-ray DICOM files |
//! | [`relay`] | the relay thread: pulse, encode, hand to the video link, adapt |
//! | [`drivers`] | hardware traits and the simulator behind them |
//! | [`site`] | the shell: zenoh/QUIC/mTLS, handshake, the fixed-rate control loop |
//! | [`panel`] | the on-site override panel in the terminal |
//! | [`plan`] | `gateway-site plan …`: pre-procedural planning from the core models |
//! | [`record_cli`] | `gateway-site record …`: info, verify, recover, export, replay of recordings |
//!
//! Every decision is the supervisor's; this crate moves bytes, time and setpoints.

pub mod cli;
pub mod config;
pub mod dicom;
pub mod drivers;
pub mod fluoro;
pub mod panel;
pub mod plan;
pub mod record_cli;
pub mod relay;
pub mod replay;
pub mod site;
pub mod twin;
