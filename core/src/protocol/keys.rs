//! The zenoh key-expression layout (`docs/protocol.md`), shared by both gateways and by the
//! access-control rules.
//!
//! Every site has a key space of its own, `tsg/<site>/…` (issue #18), so one router carries
//! many sites and routes each site's commands, states and presence to whoever subscribes to
//! that site only: a site never hears another site's commands, a console never another site's
//! states. `<site>` is the site's *key name*, read from its certificate by the same rule at
//! both ends ([`key_name`]): the console learns it from the verified Accept, never from the
//! router or the command line.
//!
//! ```text
//! tsg/<name>/handshake         query: a Hello for the site called <name> (any of its names)
//! tsg/<site>/up                remote → site, every authenticated envelope
//! tsg/<site>/proctor/up        remote → site, chat and telestration
//! tsg/<site>/down/probe        site → remotes, clock-sync probes
//! tsg/<site>/down/state        site → remotes, state (sealed per session)
//! tsg/<site>/down/state/signed site → observers, state (signed once)
//! tsg/<site>/down/scene        site → remotes, the 3D scene
//! tsg/<site>/down/scene/signed     site → observers, the same signed once
//! tsg/<site>/down/proctor      site → remotes, relayed chat and telestration
//! tsg/<site>/down/proctor/signed   site → observers, the same signed once
//! tsg/<site>/down/roster       site → remotes, the participants list
//! tsg/<site>/down/roster/signed    site → observers, the same signed once
//! tsg/<site>/alive/site        the site's liveliness token
//! tsg/<site>/alive/remote/<h>  a console's liveliness token (its session id in hex)
//! ```

use thiserror::Error;

/// The root of every key.
pub const ROOT: &str = "tsg";

/// The names every site and router certificate carries besides its own (`certs::Pki::issue`):
/// shared by every site of a PKI, so never a site's key name when it has another.
pub const LOOPBACK_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "::1"];

/// Longest key name (a DNS name has at most 253 characters).
pub const MAX_NAME_LEN: usize = 253;

/// A name that cannot be a key chunk.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KeyError {
    #[error("a site name may not be empty")]
    Empty,
    #[error("the site name {0:?} is longer than {MAX_NAME_LEN} characters")]
    TooLong(String),
    #[error(
        "the site name {0:?} may hold only letters, digits, '-', '.', ':' and '_' (it is a zenoh key chunk)"
    )]
    BadChar(String),
}

/// Check that `name` can stand as one chunk of a key: no `/`, no wildcard (`*`, `$`), no `#`
/// or `?` (zenoh's reserved characters), no spaces. DNS names and IP addresses pass.
pub fn check_name(name: &str) -> Result<(), KeyError> {
    if name.is_empty() {
        return Err(KeyError::Empty);
    }
    if name.len() > MAX_NAME_LEN {
        return Err(KeyError::TooLong(name.chars().take(40).collect()));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | ':' | '_'))
    {
        return Err(KeyError::BadChar(name.to_string()));
    }
    Ok(())
}

/// A site's key name from the network names its certificate carries, in the certificate's
/// order: the first one that is not a loopback name, or `localhost` for a certificate with
/// only those (the development PKI's one site).
pub fn key_name(names: &[String]) -> Result<String, KeyError> {
    let name = names
        .iter()
        .find(|n| !LOOPBACK_NAMES.contains(&n.as_str()))
        .map(String::as_str)
        .unwrap_or(LOOPBACK_NAMES[0]);
    check_name(name)?;
    Ok(name.to_string())
}

/// The handshake key for a site called `name` (any name its certificate carries).
pub fn handshake(name: &str) -> Result<String, KeyError> {
    check_name(name)?;
    Ok(format!("{ROOT}/{name}/handshake"))
}

/// The keys of one site's space, or of every site's ([`SiteKeys::any`], for the routers'
/// access-control lists).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SiteKeys {
    space: String,
}

impl SiteKeys {
    /// The keys of the site whose key name is `name`.
    pub fn new(name: &str) -> Result<Self, KeyError> {
        check_name(name)?;
        Ok(SiteKeys {
            space: format!("{ROOT}/{name}"),
        })
    }

    /// Every site's keys, as patterns (`tsg/*/…`): what a router's list allows.
    pub fn any() -> Self {
        SiteKeys {
            space: format!("{ROOT}/*"),
        }
    }

    /// The key name (`*` for [`SiteKeys::any`]).
    pub fn name(&self) -> &str {
        &self.space[ROOT.len() + 1..]
    }

    /// Everything of this site, `tsg/<site>/**`.
    pub fn all(&self) -> String {
        format!("{}/**", self.space)
    }

    /// The handshake key of this key name (`tsg/*/handshake` for [`SiteKeys::any`]).
    pub fn handshake(&self) -> String {
        format!("{}/handshake", self.space)
    }

    /// Remote → site, every authenticated envelope (commands, probe replies, authority
    /// requests): priority RealTime, express, dropped under congestion.
    pub fn up(&self) -> String {
        format!("{}/up", self.space)
    }

    /// Remote → site: chat and telestration from any console, operator or observer, in
    /// authenticated envelopes (InteractiveLow, drop). Never the command key: the lists let
    /// observers put here and not on [`SiteKeys::up`], and the site refuses a command that
    /// comes here and a proctor message on the command key.
    pub fn proctor_up(&self) -> String {
        format!("{}/proctor/up", self.space)
    }

    /// Everything the site publishes.
    pub fn down_all(&self) -> String {
        format!("{}/down/**", self.space)
    }

    /// Site → remotes: clock-sync probes (RealTime, express, drop).
    pub fn probe(&self) -> String {
        format!("{}/down/probe", self.space)
    }

    /// Site → remotes: state for the consoles (InteractiveHigh, drop).
    pub fn state(&self) -> String {
        format!("{}/down/state", self.space)
    }

    /// Site → observers: the state signed once for all of them (`protocol::signed`),
    /// published only while some console subscribes.
    pub fn signed_state(&self) -> String {
        format!("{}/down/state/signed", self.space)
    }

    /// Site → observers: the 3D scene signed once for all of them (`protocol::signed`),
    /// published only while some console subscribes.
    pub fn signed_scene(&self) -> String {
        format!("{}/down/scene/signed", self.space)
    }

    /// Site → observers: the participants list signed once for all of them
    /// (`protocol::signed`), published only while some console subscribes.
    pub fn signed_roster(&self) -> String {
        format!("{}/down/roster/signed", self.space)
    }

    /// Site → observers: relayed chat and telestration signed once for all of them
    /// (`protocol::signed`), published only while some console subscribes.
    pub fn signed_proctor(&self) -> String {
        format!("{}/down/proctor/signed", self.space)
    }

    /// Site → remotes: the 3D scene for the consoles: arm, magnet, keep-out volumes, wire and
    /// predicted tip, a few times a second (InteractiveLow, drop).
    pub fn scene(&self) -> String {
        format!("{}/down/scene", self.space)
    }

    /// Site → remotes: every fluoroscopy frame, signed by the site (`fluoro::sealed`), published
    /// once for the consoles that take their video through the routers (DataLow, drop: below
    /// everything else; the direct video link is the operator's).
    pub fn fluoro(&self) -> String {
        format!("{}/down/fluoro", self.space)
    }

    /// Site → remotes: relayed chat and telestration, sealed for every console
    /// (InteractiveLow, drop; below control and state).
    pub fn proctor_down(&self) -> String {
        format!("{}/down/proctor", self.space)
    }

    /// Site → remotes: the participants list (roles, authority, link health), sealed for every
    /// console, four times a second (InteractiveLow, drop).
    pub fn roster(&self) -> String {
        format!("{}/down/roster", self.space)
    }

    /// Every liveliness token of this site.
    pub fn alive_all(&self) -> String {
        format!("{}/alive/**", self.space)
    }

    /// The site's liveliness token.
    pub fn alive_site(&self) -> String {
        format!("{}/alive/site", self.space)
    }

    /// A console's liveliness token, `…/alive/remote/<session hex>`.
    pub fn alive_remote(&self, session: u64) -> String {
        format!("{}/alive/remote/{session:016x}", self.space)
    }

    /// Every console's liveliness token.
    pub fn alive_remotes(&self) -> String {
        format!("{}/alive/remote/*", self.space)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: &[&str]) -> Vec<String> {
        n.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn the_key_name_is_the_first_name_not_every_sites() {
        assert_eq!(
            key_name(&names(&[
                "localhost",
                "127.0.0.1",
                "::1",
                "st-mary.example"
            ])),
            Ok("st-mary.example".into())
        );
        assert_eq!(
            key_name(&names(&["localhost", "127.0.0.1", "::1"])),
            Ok("localhost".into())
        );
        assert_eq!(
            key_name(&names(&["10.77.0.2", "localhost"])),
            Ok("10.77.0.2".into())
        );
        assert!(key_name(&names(&["a/b"])).is_err());
    }

    #[test]
    fn names_that_are_not_one_plain_chunk_are_refused() {
        for ok in ["site-a.example", "10.0.0.1", "fe80::1", "::1", "a_b"] {
            assert_eq!(check_name(ok), Ok(()), "{ok}");
        }
        for bad in ["", "a/b", "*", "**", "$*", "a#", "a?b", "a b", "é", "x\n"] {
            assert!(check_name(bad).is_err(), "{bad:?}");
        }
        assert!(matches!(
            check_name(&"a".repeat(254)),
            Err(KeyError::TooLong(_))
        ));
    }

    #[test]
    fn each_site_has_its_own_keys_and_the_pattern_covers_them() {
        let a = SiteKeys::new("site-a.example").unwrap();
        assert_eq!(a.up(), "tsg/site-a.example/up");
        assert_eq!(a.state(), "tsg/site-a.example/down/state");
        assert_eq!(a.fluoro(), "tsg/site-a.example/down/fluoro");
        assert_eq!(
            a.alive_remote(0xab),
            "tsg/site-a.example/alive/remote/00000000000000ab"
        );
        assert_eq!(a.name(), "site-a.example");
        assert_eq!(handshake("site-a.example").unwrap(), a.handshake());
        let any = SiteKeys::any();
        assert_eq!(any.up(), "tsg/*/up");
        assert_eq!(any.down_all(), "tsg/*/down/**");
        assert_eq!(any.name(), "*");
        assert!(SiteKeys::new("*").is_err());
        assert!(handshake("a/b").is_err());
    }
}
