//! Who a certificate's holder is: the role its subject common name carries.
//!
//! Defined here, in the sans-IO core, because admission is core's decision (the gate reads the
//! role the handshake verified); `certs` re-exports it as `certs::Role` and is what reads it
//! from an X.509 certificate.

use serde::{Deserialize, Serialize};

/// What a certificate's holder may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CertRole {
    /// The hospital-site gateway.
    Site,
    /// The off-site expert: may request authority and command motion.
    Operator,
    /// On-site staff (the override panel).
    Staff,
    /// A proctor or observer: watches, never commands.
    Observer,
    /// A zenoh router between the gateways (issue #18): a transport hop, trusted with nothing.
    /// It may carry the consoles' traffic to the site, but it never opens a session, never
    /// watches the video link and never opens the staff panel; what it forwards is
    /// authenticated end to end by the session handshake (`certs::session`).
    Router,
}

impl CertRole {
    /// All roles.
    pub const ALL: [CertRole; 5] = [
        CertRole::Site,
        CertRole::Operator,
        CertRole::Staff,
        CertRole::Observer,
        CertRole::Router,
    ];

    /// The common name that carries the role.
    pub fn common_name(self) -> &'static str {
        match self {
            CertRole::Site => "site",
            CertRole::Operator => "operator",
            CertRole::Staff => "staff",
            CertRole::Observer => "observer",
            CertRole::Router => "router",
        }
    }

    /// Whether the role may watch the site: its state and the fluoroscopy (docs/security.md:
    /// operator, observer and staff; the site itself never connects as a console, and a router
    /// carries the consoles' traffic but is none of them).
    pub fn may_watch(self) -> bool {
        matches!(
            self,
            CertRole::Operator | CertRole::Observer | CertRole::Staff
        )
    }

    /// Observers (proctors) watching the site's video link at once, at most: 16. Each gets every
    /// frame of both planes (about 60 Mbit/s at 15 pulses/s in JPEG, docs/fluoroscopy.md), so 16
    /// is about a gigabit of the site's uplink; more proctors ("any number", MISSION.md) are for
    /// a fan-out relay between. The operator and staff are never turned away by it: a flood of
    /// observer consoles must not take the operator's view (and so the motion) away.
    pub const MAX_WATCHING_OBSERVERS: usize = 16;

    /// Whether a console of this role, whose certificate is verified, may start watching with
    /// `observers` observers already watching.
    pub fn may_join_watch(self, observers: usize) -> bool {
        match self {
            CertRole::Observer => observers < Self::MAX_WATCHING_OBSERVERS,
            r => r.may_watch(),
        }
    }

    /// The role for a common name: a role's name, or `site:<key name>` for a site certificate
    /// that names its key space (issue #18: the routers' lists match certificates by common
    /// name only, so a site's own name in it is what keeps one site out of another's space).
    pub fn from_common_name(cn: &str) -> Option<CertRole> {
        if let Some(name) = cn.strip_prefix(SITE_CN_PREFIX) {
            return crate::protocol::keys::check_name(name)
                .ok()
                .map(|_| CertRole::Site);
        }
        CertRole::ALL.into_iter().find(|r| r.common_name() == cn)
    }

    /// The key name a site certificate's common name gives (`site:<key name>`), if it gives
    /// one: `None` for any other common name, including the bare `site` of older PKIs.
    pub fn site_key_name(cn: &str) -> Option<&str> {
        cn.strip_prefix(SITE_CN_PREFIX)
            .filter(|n| crate::protocol::keys::check_name(n).is_ok())
    }
}

/// What a site certificate's common name starts with when it names its key space.
pub const SITE_CN_PREFIX: &str = "site:";

#[cfg(test)]
mod tests {
    use super::CertRole;

    #[test]
    fn every_console_role_may_watch_and_the_site_does_not() {
        let watching: Vec<CertRole> = CertRole::ALL
            .into_iter()
            .filter(|r| r.may_watch())
            .collect();
        assert_eq!(
            watching,
            [CertRole::Operator, CertRole::Staff, CertRole::Observer]
        );
        for r in CertRole::ALL {
            assert_eq!(CertRole::from_common_name(r.common_name()), Some(r));
        }
        assert_eq!(CertRole::from_common_name("admin"), None);
        assert_eq!(
            CertRole::from_common_name("site:st-mary.example"),
            Some(CertRole::Site)
        );
        assert_eq!(
            CertRole::site_key_name("site:st-mary.example"),
            Some("st-mary.example")
        );
        assert_eq!(CertRole::site_key_name("site"), None);
        for bad in ["site:", "site:a/b", "site:*", "operator:x"] {
            assert_eq!(CertRole::from_common_name(bad), None, "{bad}");
        }
    }

    #[test]
    fn only_observers_are_capped_and_the_site_never_watches() {
        let full = CertRole::MAX_WATCHING_OBSERVERS;
        assert!(CertRole::Observer.may_join_watch(full - 1));
        assert!(!CertRole::Observer.may_join_watch(full));
        assert!(CertRole::Operator.may_join_watch(full));
        assert!(CertRole::Staff.may_join_watch(full * 10));
        assert!(!CertRole::Site.may_join_watch(0));
        assert!(!CertRole::Router.may_join_watch(0));
    }
}
