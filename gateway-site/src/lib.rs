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
//! | [`imaging`] | fluoroscopy sources behind one trait: the digital twin's synthetic biplane C-arm, PNG folders, multi-frame X-ray DICOM runs |
//! | [`relay`] | the relay thread: pulse, encode, hand to the video link, adapt |
//! | [`drivers`] | hardware traits and the simulator behind them |
//! | [`site`] | the shell: zenoh/QUIC/mTLS, the handshake thread, the control loop (`site::control`), publishing |
//! | [`panel`] | the on-site override panel in the terminal |
//! | [`plan`] | `gateway-site plan …`: pre-procedural planning from the core models |
//! | [`record_cli`] | `gateway-site record …`: info, verify, recover, export, replay of recordings |
//!
//! Every decision is core's (the session gate and the supervisor, through the journal); this
//! crate moves bytes, time and setpoints. It never depends on `gateway-remote`: what both
//! gateways share is in `gateway-link`.

pub mod cli;
pub mod config;
pub mod drivers;
pub mod imaging;
pub mod panel;
pub mod plan;
pub mod record_cli;
pub mod relay;
pub mod site;
