//! # gateway-core
//!
//! The sans-IO heart of the telesurgery gateway for magnetic stroke intervention: everything both
//! gateways share and everything the site decides, with no I/O of any kind.
//!
//! ## Invariants
//!
//! - **No I/O, no clock, no randomness.** Nothing in this crate reads a clock, a socket, a file or
//!   a random source. Time enters as an argument; decisions leave as return values. `clippy.toml`
//!   forbids `Instant::now` and `SystemTime::now` here. [`record`] writes into a `Write + Seek`
//!   sink the caller opened and signs through a callback.
//! - **No async runtime, no transport.** The gateways are thin shells that feed this crate.
//! - **Nothing panics on bad input.** Models return typed errors for non-finite or out-of-domain
//!   values; configuration is parsed with unknown fields rejected and then validated into types
//!   that cannot hold an invalid value.
//! - **SI units inside** (metres, radians, tesla, seconds); units appear in field names at the
//!   boundaries (`_mm`, `_deg`, `_mt`).
//!
//! ## Module map
//!
//! | module | what |
//! |---|---|
//! | [`kinematics`] | the 7-DOF arm: forward kinematics, geometric Jacobian, damped least squares, null-space projector (thesis 4.2.2) |
//! | [`magnet`] | exact field and gradient of the axially magnetized cylinder magnet (thesis 4.3.2, eq. 4.3–4.4) |
//! | [`guidewire`] | the hard-magnetic elastica tip model (thesis 2.4.3, eq. 2.70–2.82) and the full tip prediction |
//! | [`vessel`] | the vessel phantom (centerline tree, left ICA → MCA) and the guidewire's route through it, steered by the tip model at bifurcations |
//! | [`fluoro`] | the fluoroscopy frame message, latest-frame-wins, the link's send policy ([`fluoro::feed`]), the stalest-plane rule, rate/quality adaptation, the remote's site-clock estimate for frame age |
//! | [`foxglove`] | the live Foxglove WebSocket's protocol (ws-protocol v1), read-only: what the server says, what a client may ask, the binary framing |
//! | [`console`] | the operator's console page: painted (not decoded) frames as the view, the page's liveness and deadman re-arm, one page at a time |
//! | [`panel`] | the on-site staff panel: what a tap may do (reset and grant confirmed), the alarms staff acknowledge, the event log, the state in words |
//! | [`proctor`] | teleproctoring: chat and telestration messages, their limits and who may send what, the per-sender rate |
//! | [`estop`] | the physical e-stop line protocol and its fail-safe reading |
//! | [`elliptic`] | the elliptic integrals those models are built on |
//! | [`gate`] | the session gate: admission by the certificate's role, the session-key table, the envelope check, the security-record budget |
//! | [`supervisor`] | the site supervisor: states, command acceptance, deadman, latency and view policies, authority, the limit pipeline |
//! | [`latency`] | four-timestamp RTT and clock-offset estimation, per-channel loss/jitter statistics |
//! | [`pacing`] | the console's side of the handshake: when to ask the site again (capped exponential backoff, full jitter, seeded) |
//! | [`session_watch`] | the console's side: whether the site closed its session, from what the site seals for it |
//! | [`preflight`] | the pre-flight verdict: GO / DEGRADED / NO-GO from what a console measured, against the site's policy |
//! | [`protocol`] | the messages between the gateways, by direction |
//! | [`record`] | the recording format: channels, hash chain and signatures, verify, recover, the supervisor journal and replay |
//! | [`time`] | site time and remote time as values, never clock reads |
//! | [`steer`] | planning the magnet for a chosen branch, closed loop through the tip model |
//! | [`sim`] | a seeded, deterministic simulated link for driving the core in simulated time (tests, replay) |

pub mod console;
pub mod echo;
pub mod elliptic;
pub mod estop;
pub mod fluoro;
pub mod foxglove;
pub mod gate;
pub mod guidewire;
pub mod igtl;
pub mod kinematics;
pub mod latency;
pub mod magnet;
pub mod pacing;
pub mod panel;
pub mod preflight;
pub mod proctor;
pub mod protocol;
pub mod record;
pub mod secret;
pub mod session_watch;
pub mod sim;
pub mod steer;
pub mod supervisor;
pub mod time;
pub mod vessel;

mod serde_util;
