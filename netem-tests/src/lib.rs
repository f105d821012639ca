//! # netem-tests
//!
//! The gateways' latency and fault-injection harness. Issue #6 builds it out (impairment
//! backends, scenario catalog, reports); today it holds the control-path latency benchmark of
//! issue #4.
//!
//! | module | what |
//! |---|---|
//! | [`latency`] | operator input → site setpoint latency against a raw zenoh ping-pong, same run |

pub mod latency;
