//! # gateway-link
//!
//! The I/O both gateways share, so that neither gateway needs the other's crate (issue #12):
//! the site and the remote each depend on `gateway-core` (decisions), `certs` (identities,
//! roles, the handshake) and this crate (moving bytes), never on each other.
//!
//! | module | what |
//! |---|---|
//! | [`zenoh_config`] | the zenoh configuration: QUIC only, mutual TLS with this PKI, the site's access-control list |
//! | [`video`] | the fluoroscopy link's two ends (quinn, mutual TLS): the site's [`video::VideoServer`], the remote's [`video::VideoClient`]; the send policy is core's [`gateway_core::fluoro::feed`] |
//! | [`recorder`] | the recorder shell: bounded queues, a writer thread, a signed MCAP file (format in `gateway_core::record`) |
//! | [`rt`] | thread priorities: real-time loops, zenoh's threads just below, background work at nice 10 |
//! | [`igtl`] | the OpenIGTLink server (3D Slicer, PLUS): fluoroscopy, the magnet and tip poses, the supervisor's status, read-only, loopback |
//! | [`foxglove`] | the live Foxglove WebSocket: the recording's channels as the recorder writes them, loopback, read-only |
//! | [`http`] | the pages' HTTP/1.1 server with its limits (the operator's console, the staff panel) |
//! | [`clock`] | the epoch clock: the only conversion from a clock reading to core's `Time` |
//! | [`stats`] | bounded distributions (a histogram, not a growing vector) |
//! | [`shutdown`] | Ctrl-C to the shutdown flag the entry points take |
//!
//! ## Invariants
//!
//! - **No safety decision here.** Which frame goes next, who may open a session, whether a
//!   command is fresh: all in `gateway-core`, driven from here with the time and the bytes.
//! - **Nothing from the network panics or grows without bound**: frame messages are capped at
//!   [`video::MAX_FRAME_BYTES`], queues are bounded, statistics are histograms.

pub mod clock;
pub mod foxglove;
pub mod http;
pub mod igtl;
pub mod recorder;
pub mod rt;
pub mod shutdown;
pub mod stats;
pub mod video;
pub mod zenoh_config;

pub use clock::EpochClock;
