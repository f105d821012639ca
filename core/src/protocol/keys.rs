//! The zenoh key-expression layout (`docs/protocol.md`), shared by both gateways and by the
//! access-control rules.

/// Remote → site, every authenticated envelope (commands, probe replies, authority requests):
/// priority RealTime, express, dropped under congestion.
pub const UP: &str = "tsg/up";
/// Site → remotes: clock-sync probes (RealTime, express, drop).
pub const PROBE: &str = "tsg/down/probe";
/// Site → remotes: state for the consoles (InteractiveHigh, drop).
pub const STATE: &str = "tsg/down/state";
/// Site → remotes: the 3D scene for the consoles: arm, magnet, keep-out volumes, wire and
/// predicted tip, a few times a second (InteractiveLow, drop).
pub const SCENE: &str = "tsg/down/scene";
/// Site → remotes: fluoroscopy frames, one key per plane below this prefix (DataLow, drop).
pub const FLUORO_PREFIX: &str = "tsg/down/fluoro";
/// Site → remotes: relayed chat and telestration, sealed for every console (InteractiveLow,
/// drop; below control and state).
pub const PROCTOR_DOWN: &str = "tsg/down/proctor";
/// Remote → site: chat and telestration from any console, operator or observer, in
/// authenticated envelopes (InteractiveLow, drop). Never the command key: the ACL lets
/// observers put here and not on [`UP`], and the site refuses a command that comes here and a
/// proctor message on [`UP`].
pub const PROCTOR_UP: &str = "tsg/proctor/up";
/// Site → remotes: the participants list (roles, authority, link health), sealed for every
/// console, four times a second (InteractiveLow, drop).
pub const ROSTER: &str = "tsg/down/roster";
/// Everything the site publishes.
pub const DOWN_ALL: &str = "tsg/down/**";
/// The site's handshake queryable (a `Hello` in the query, an `Accept` or `Reject` in the reply).
pub const HANDSHAKE: &str = "tsg/site/handshake";
/// Liveliness token of the site.
pub const ALIVE_SITE: &str = "tsg/alive/site";
/// Liveliness tokens of remotes, `tsg/alive/remote/<session hex>`.
pub const ALIVE_REMOTE_PREFIX: &str = "tsg/alive/remote";
/// Every liveliness token.
pub const ALIVE_ALL: &str = "tsg/alive/**";
