//! # gateway-remote
//!
//! The expert-side gateway: reads operator input, sends authenticated teleoperation commands at
//! a fixed rate carrying the deadman state, answers the site's clock probes, and shows the site's
//! state, RTT and reasons on a status line.
//!
//! | module | what |
//! |---|---|
//! | [`cli`] | the command line (also the harness's `netem-tests remote`, which the end-to-end tests spawn) |
//! | [`input`] | input sources: scripted trajectory, keyboard |
//! | `gamepad` | gamepad/joystick input through gilrs, with a configurable mapping (feature `gamepad`) |
//! | [`remote`] | the connection, the session handshake and the command loop |
//! | [`viewer`] | fluoroscopy: receive, check, latest-frame-wins, decode, age when shown; the local viewer page |
//!
//! The fluoroscopy link's console end, the recorder and the thread priorities are
//! `gateway-link`'s, shared with the site; this crate never depends on `gateway-site`.
//!
//! The remote decides nothing about safety: the site enforces every limit whatever arrives.

pub mod cli;
#[cfg(feature = "gamepad")]
pub mod gamepad;
pub mod input;
pub mod remote;
pub mod viewer;
