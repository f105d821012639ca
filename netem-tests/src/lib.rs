//! # netem-tests
//!
//! The gateways' latency and fault-injection harness: real `site` and `remote` processes, an
//! impairment between them, process faults, and a verdict from what the site recorded.
//!
//! | module | what |
//! |---|---|
//! | [`relay`] | the userspace impairment backend: a UDP relay through the core's seeded `SimLink` (and the kernel-netem probe) |
//! | [`scenario`] | scenario files (TOML): impairments, schedule, blackouts, flapping, faults, operator, expectations |
//! | [`run`] | one run: spawn the gateways, apply impairments and faults, collect recordings |
//! | [`judge`] | the checks, from the recordings (wall-clock ground truth for command ages) |
//! | [`report`] | JSON and HTML reports |
//! | [`suite`] | the scenario catalog runner |
//! | [`preflight`] | `gateway-remote preflight` through a scenario's link, and against a site that is down |
//! | [`latency`] | operator input → site setpoint latency against a raw zenoh ping-pong, same run; direct against through routers |
//! | [`router`] | stock `zenohd` routers between the gateways (issue #18) |
//! | [`fanout`] | the site's uplink and CPU as observers join, direct and through a router (a network namespace) |
//! | [`network`] | a stroke network on one machine: sites × (operators + observers) through two routers, each site checked |

pub mod fanout;
pub mod judge;
pub mod latency;
pub mod network;
pub mod ports;
pub mod preflight;
pub mod relay;
pub mod report;
pub mod router;
pub mod run;
pub mod scenario;
pub mod suite;
