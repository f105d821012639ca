//! Messages between the gateways, in modules named by direction.
//!
//! These are the decoded, typed messages. Range checks that the site must make whatever the
//! remote sends (finite values, normalized inputs) are made by the supervisor when a command is
//! accepted, so a hostile or buggy remote cannot bypass them by skipping a decoder.

pub mod keys;
pub mod remote_to_site;
pub mod signed;
pub mod site_clock;
pub mod site_to_remote;
pub mod wire;

/// Identifies one authenticated remote session (a fresh random nonce per connection, bound to the
/// peer's certificate by the transport layer). Commands carrying another session's id are refused.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub struct SessionId(pub u64);
