//! The zenoh configuration for the gateways: only the QUIC link, mutual TLS with this PKI,
//! multicast and gossip scouting off, a bounded connect timeout, and at the site an access
//! control list that limits each role (by certificate common name) to its key expressions.
//!
//! Keys and pitfalls (zenoh 1.10, `shared/TRANSPORT-NOTES.md`): `enable_mtls` must be true on
//! both sides; `verify_name_on_connect` checks the site's certificate name against the connect
//! address (`localhost`, `127.0.0.1` and `::1` are in every certificate); `connect.timeout_ms`
//! must be set or `zenoh::open()` can hang after a refused handshake; a put denied by access
//! control fails silently, so the tests check that denied traffic does not arrive.

use serde_json::{json, Value};

pub use certs::pki::TlsFiles;
use gateway_core::protocol::keys;

/// A publisher for the control plane (commands, probes and their replies): real-time priority,
/// express (sent at once, not batched) and dropped rather than queued when the link is congested,
/// because a command that waits is a stale command the site refuses anyway (its age check,
/// MISSION.md). The one place the control plane's QoS is chosen; zenoh 1.10's `qos` options.
pub fn control_publisher(
    z: &zenoh::Session,
    key: String,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    publisher(z, key, zenoh::qos::Reliability::Reliable)
}

/// The command stream's publisher (issue #17): [`control_publisher`]'s QoS, and best effort.
/// Commands are latest-wins, each superseded one command period later, so one that is lost is
/// worth less than the next one on time. On a link that offers QUIC datagrams
/// ([`with_datagrams`]) zenoh sends best-effort messages as datagrams, which a lost packet
/// before them does not hold back; on any other link it sends them on its reliable stream, as
/// before. Only commands: a request for authority, a handover or a goodbye goes reliably.
pub fn command_publisher(
    z: &zenoh::Session,
    key: String,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    publisher(z, key, zenoh::qos::Reliability::BestEffort)
}

fn publisher(
    z: &zenoh::Session,
    key: String,
    reliability: zenoh::qos::Reliability,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    use zenoh::qos::{CongestionControl, Priority};
    use zenoh::Wait;
    z.declare_publisher(key.clone())
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .reliability(reliability)
        .wait()
        .map_err(|e| anyhow::anyhow!("publisher on {key}: {e}"))
}

/// `endpoints` (checked by [`check_endpoint`]) offering QUIC datagrams beside the streams:
/// zenoh 1.10's `mixed_rel=auto` endpoint metadata (zenoh PR #2476), which puts best-effort
/// messages ([`command_publisher`]) in QUIC datagrams on the same connection. `auto` offers
/// the mixed protocol first and the plain one after (QUIC's ALPN), so either end may have it
/// off: the link then carries everything on its streams, as without it.
pub fn with_datagrams(endpoints: &[String]) -> Vec<String> {
    endpoints
        .iter()
        .map(|e| format!("{e}?mixed_rel=auto"))
        .collect()
}

/// Check an endpoint given by configuration: QUIC only, and nothing that zenoh would read as
/// link configuration of its own. Zenoh takes `?key=value` metadata and `#key=value` config
/// after the address (zenoh 1.x `EndPoint`), and the `#` part overrides the TLS section, so
/// `quic/host:7447#enable_mtls=false` would connect without the client certificate check
/// (issue #13, defect 6). Such endpoints are refused, never cleaned up.
pub fn check_endpoint(endpoint: &str) -> Result<(), String> {
    let Some(address) = endpoint.strip_prefix("quic/") else {
        return Err(format!(
            "{endpoint:?}: only quic/ endpoints are supported (mutual TLS on QUIC)"
        ));
    };
    if let Some(c) = address.chars().find(|c| matches!(c, '#' | '?')) {
        return Err(format!(
            "{endpoint:?}: {c:?} would pass link settings to zenoh over this gateway's TLS \
             configuration; give only quic/<host>:<port>"
        ));
    }
    if address.is_empty() || address.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(format!("{endpoint:?}: expected quic/<host>:<port>"));
    }
    Ok(())
}

/// The host of a checked `quic/<host>:<port>` endpoint, as a certificate names it (`[::1]`
/// gives `::1`): the site a console's Hello is for.
pub fn endpoint_host(endpoint: &str) -> Option<&str> {
    let address = endpoint.strip_prefix("quic/")?;
    let (host, port) = address.rsplit_once(':')?;
    port.parse::<u16>().ok()?;
    let host = host
        .strip_prefix('[')
        .and_then(|h| h.strip_suffix(']'))
        .unwrap_or(host);
    (!host.is_empty()).then_some(host)
}

fn tls(files: &TlsFiles) -> Value {
    json!({
        "root_ca_certificate": files.ca,
        "listen_private_key": files.key,
        "listen_certificate": files.cert,
        "connect_private_key": files.key,
        "connect_certificate": files.cert,
        "enable_mtls": true,
        "verify_name_on_connect": true,
    })
}

fn base(files: &TlsFiles) -> Value {
    json!({
        "mode": "peer",
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": { "tls": tls(files) } },
    })
}

/// The rules for what a console does, seen from whoever it is connected to (the site, or a
/// router between): what the console sends is ingress, what it is sent is egress. The same
/// rules hold at the site (for its own key space, `space`) and at a router (for every site's,
/// [`keys::SiteKeys::any`]), because both see the console's traffic from the same side. The
/// handshake is by any name (a site answers under each of its certificate's names).
fn console_rules(space: &keys::SiteKeys) -> Vec<Value> {
    let handshake = keys::SiteKeys::any().handshake();
    vec![
        json!({ "id": "handshake", "messages": ["query", "reply", "declare_queryable"], "flows": ["ingress", "egress"],
                "permission": "allow", "key_exprs": [handshake] }),
        json!({ "id": "commands", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [space.up()] }),
        // The site's subscriber on the command key must be declared to the operator, or its
        // publisher has no route and sends nothing.
        json!({ "id": "commands-route", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow", "key_exprs": [space.up()] }),
        // Chat and telestration, from operator and observer consoles: a key of their own,
        // never the command key (issue #15).
        json!({ "id": "proctoring", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [space.proctor_up()] }),
        json!({ "id": "proctoring-route", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow", "key_exprs": [space.proctor_up()] }),
        json!({ "id": "watch", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": [space.down_all()] }),
        json!({ "id": "deliver", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": [space.down_all()] }),
        json!({ "id": "presence", "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [space.alive_all()] }),
    ]
}

const OPERATOR_RULES: [&str; 8] = [
    "handshake",
    "commands",
    "commands-route",
    "proctoring",
    "proctoring-route",
    "watch",
    "deliver",
    "presence",
];
const OBSERVER_RULES: [&str; 6] = [
    "handshake",
    "proctoring",
    "proctoring-route",
    "watch",
    "deliver",
    "presence",
];
const STAFF_RULES: [&str; 3] = ["watch", "deliver", "presence"];

fn subjects() -> Value {
    json!([
        { "id": "operator", "cert_common_names": ["operator"] },
        { "id": "observer", "cert_common_names": ["observer"] },
        { "id": "staff", "cert_common_names": ["staff"] },
        { "id": "router", "cert_common_names": ["router"] },
    ])
}

/// The access-control list enforced at the site, for its own key space `space`
/// (`tsg/<site>/…`, [`keys::SiteKeys`]); the handshake by any name.
///
/// | subject (CN) | may |
/// |---|---|
/// | operator | query the handshake, put on `…/up` and `…/proctor/up`, subscribe to `…/down/**`, hold a liveliness token under `…/alive/**` |
/// | observer | query the handshake, put on `…/proctor/up` (chat, telestration), subscribe to `…/down/**`, hold a liveliness token — never put on `…/up` |
/// | staff | subscribe to `…/down/**` (the on-site panel is local to the site process) |
/// | router | what an operator may: it carries every console's traffic (issue #18). A router is trusted with nothing: each command it forwards is checked by the session it claims (HMAC with that session's key, `gateway_core::gate`), and the routers' own lists ([`router_access_control`]) keep observers off the command key one hop earlier |
///
/// Nobody but the site publishes on `…/down/**`: no ingress put there is allowed. Nothing
/// of another site's space is allowed at all.
pub fn site_access_control(space: &keys::SiteKeys) -> Value {
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": console_rules(space),
        "subjects": subjects(),
        "policies": [
            { "rules": OPERATOR_RULES, "subjects": ["operator", "router"] },
            { "rules": OBSERVER_RULES, "subjects": ["observer"] },
            { "rules": STAFF_RULES, "subjects": ["staff"] },
        ],
    })
}

/// The access-control list a zenoh router between the gateways enforces (issue #18), for the
/// sites whose key names are `sites`: the consoles' rules as at a site, for every site's space
/// (`tsg/*/…`: which site a console may use is that site's decision); for each site, the
/// mirror of them in its own space only, for the certificate whose common name names that
/// space (`site:<key name>`, `certs::Pki::issue`); between routers everything under `tsg/**`
/// (each router checks the parties connected to it; a router of this PKI is trusted to do so,
/// not to judge motion).
///
/// | subject (CN) | may, at the router |
/// |---|---|
/// | operator, observer, staff | as at a site ([`site_access_control`]), in every site's space |
/// | `site:<name>` | answer the handshake under `tsg/<name>/handshake`, subscribe to `tsg/<name>/up` and `tsg/<name>/proctor/up`, put on `tsg/<name>/down/**`, hold liveliness tokens under `tsg/<name>/alive/**` — nothing in another site's space, no put on a command key |
/// | `site` (a certificate from before key spaces) | as `site:localhost`, if `localhost` is in `sites` |
/// | router | forward anything under `tsg/**` both ways |
///
/// A site not in `sites` gets nothing through this router. What a site could still forge in
/// its own space the consoles refuse anyway: every state and probe is sealed for the console's
/// session by the site it hand-shook with (`wire::seal`).
pub fn router_access_control(sites: &[String]) -> Value {
    let any = keys::SiteKeys::any();
    let mut rules = console_rules(&any);
    rules.push(
        json!({ "id": "relay", "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                                              "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": ["tsg/**"] }),
    );
    let mut subjects = vec![
        json!({ "id": "operator", "cert_common_names": ["operator"] }),
        json!({ "id": "observer", "cert_common_names": ["observer"] }),
        json!({ "id": "staff", "cert_common_names": ["staff"] }),
        json!({ "id": "router", "cert_common_names": ["router"] }),
    ];
    let mut policies = vec![
        json!({ "rules": OPERATOR_RULES, "subjects": ["operator"] }),
        json!({ "rules": OBSERVER_RULES, "subjects": ["observer"] }),
        json!({ "rules": STAFF_RULES, "subjects": ["staff"] }),
        json!({ "rules": ["relay"], "subjects": ["router"] }),
    ];
    for (i, name) in sites.iter().enumerate() {
        let Ok(space) = keys::SiteKeys::new(name) else {
            // Not a key name: no site can hold it, so it gets nothing (the caller checks).
            continue;
        };
        let rule = |what: &str| format!("site-{i}-{what}");
        rules.extend([
            json!({ "id": rule("handshake"), "messages": ["query", "reply", "declare_queryable"], "flows": ["ingress", "egress"],
                    "permission": "allow", "key_exprs": [space.handshake()] }),
            json!({ "id": rule("commands"), "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": [space.up(), space.proctor_up()] }),
            json!({ "id": rule("subscribes"), "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": [space.up(), space.proctor_up()] }),
            json!({ "id": rule("publishes"), "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [space.down_all()] }),
            json!({ "id": rule("watched"), "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow", "key_exprs": [space.down_all()] }),
            json!({ "id": rule("presence"), "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                    "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [space.alive_all()] }),
        ]);
        let mut names = vec![format!(
            "{}{name}",
            gateway_core::gate::role::SITE_CN_PREFIX
        )];
        if name == keys::LOOPBACK_NAMES[0] {
            names.push(certs::Role::Site.common_name().to_string());
        }
        subjects.push(json!({ "id": format!("site-{i}"), "cert_common_names": names }));
        let site_rules = [
            "handshake",
            "commands",
            "subscribes",
            "publishes",
            "watched",
            "presence",
        ]
        .map(rule);
        policies.push(json!({
            "rules": site_rules,
            "subjects": [format!("site-{i}")],
        }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// A stock zenoh router (`zenohd -c FILE`, issue #18) of this PKI: router mode, only QUIC with
/// mutual TLS (its certificate of the `router` role), listening for consoles and other routers
/// on `listen`, dialling the site and other routers on `connect` (retried for ever, and again
/// when a link drops: zenoh 1.10's defaults for a router's `connect`), scouting off, and
/// [`router_access_control`]. A site that dials out (`site`'s `connect`) is not in its `connect`.
///
/// With `datagrams`, QUIC datagrams are offered on every endpoint, listening and dialling
/// ([`with_datagrams`]): a console or a site that offers them too gets its commands carried as
/// datagrams through this router, and two such routers carry them as datagrams between each
/// other (commands are best effort whatever their sender's link: [`command_publisher`]). Off
/// by default, as at the gateways (`docs/netem.md`, "Why it is not the default"): offered on a
/// dialled hop it would put every console's commands in datagrams there.
pub fn router(
    files: &TlsFiles,
    listen: &[String],
    connect: &[String],
    lease_ms: u64,
    sites: &[String],
    datagrams: bool,
) -> Value {
    let mut c = base(files);
    c["mode"] = json!("router");
    let (listen, connect) = if datagrams {
        (with_datagrams(listen), with_datagrams(connect))
    } else {
        (listen.to_vec(), connect.to_vec())
    };
    c["listen"] = json!({ "endpoints": listen });
    c["connect"] = json!({ "endpoints": connect });
    c["access_control"] = router_access_control(sites);
    c["transport"]["link"]["tx"] = json!({ "lease": lease_ms });
    c
}

/// How long the site waits after a failed dial of a router (`network.connect`) before the next,
/// ms: 250, doubling up to 1000 (the first dial after a link drops is at once; zenoh's log
/// showed the waits 250, 500, 1000 ms). Zenoh 1.10's default (1000 doubling to 4000) would leave a router
/// that came back unused by the site for up to 4 s, and so every console behind it; an attempt
/// a second costs a dead router's address one QUIC Initial a second.
pub const SITE_REDIAL_MS: (u64, u64) = (250, 1000);

/// How long one of the site's dials may take (QUIC, TLS and zenoh's open), ms: 2 s, twice the
/// site's default lease; zenoh's default of 10 s would keep a half-open attempt from being
/// retried for that long.
pub const SITE_DIAL_TIMEOUT_MS: u64 = 2000;

/// The site: listen on `listen` (e.g. `quic/127.0.0.1:7447`) and dial the routers in `connect`
/// (issue #18: a site behind a firewall that admits no inbound connection), with the
/// access-control list. A dial that fails or a link that drops is retried in the background
/// for ever ([`SITE_REDIAL_MS`]): opening the session waits for a router at most zenoh's
/// scouting delay (500 ms by default), and the site runs (safely still) while none is
/// reachable.
pub fn site(
    files: &TlsFiles,
    listen: &[String],
    connect: &[String],
    lease_ms: u64,
    space: &keys::SiteKeys,
) -> Value {
    let mut c = base(files);
    c["listen"] = json!({ "endpoints": listen });
    if !connect.is_empty() {
        let (init, max) = SITE_REDIAL_MS;
        c["connect"] = json!({
            "endpoints": connect,
            "exit_on_failure": false,
            "retry": { "period_init_ms": init, "period_max_ms": max, "period_increase_factor": 2.0 },
        });
        c["transport"]["unicast"] = json!({ "open_timeout": SITE_DIAL_TIMEOUT_MS });
    }
    c["access_control"] = site_access_control(space);
    c["transport"]["link"]["tx"] = json!({ "lease": lease_ms });
    c
}

/// A remote: connect to `endpoints`, giving up after `timeout_ms` instead of hanging.
///
/// A console is a zenoh *client*: it dials the site or a router and is routed by it, never
/// routing anything itself. Not a peer, because zenoh 1.10 routers do not route between two
/// peers of the same region (the peers are expected to mesh by gossip, which is off here): a
/// peer console and a peer site both connected to one router never hear each other. A
/// router brokers for its clients, and a peer (the site) for the clients that dial it directly
/// (issue #18).
pub fn remote(files: &TlsFiles, endpoints: &[String], timeout_ms: u64, lease_ms: u64) -> Value {
    let mut c = base(files);
    c["mode"] = json!("client");
    c["connect"] =
        json!({ "endpoints": endpoints, "timeout_ms": timeout_ms, "exit_on_failure": true });
    c["listen"] = json!({ "endpoints": [] });
    c["transport"]["link"]["tx"] = json!({ "lease": lease_ms });
    // One endpoint's attempt (QUIC, TLS and zenoh's open) is bounded by the same timeout,
    // not zenoh's 10 s default: a console whose router died tries the next one it knows after
    // `timeout_ms`, not after 10 s spent on the dead one (measured: teleop back 11.5 s after a
    // router was killed, the console's connection to the second router 10.8 s after the kill).
    c["transport"]["unicast"] = json!({ "open_timeout": timeout_ms });
    c
}

#[cfg(test)]
mod endpoint_tests {
    use super::{check_endpoint, endpoint_host};

    #[test]
    fn the_host_of_an_endpoint_is_the_name_a_hello_gives() {
        assert_eq!(endpoint_host("quic/127.0.0.1:7447"), Some("127.0.0.1"));
        assert_eq!(endpoint_host("quic/[::1]:7447"), Some("::1"));
        assert_eq!(
            endpoint_host("quic/site.example:7447"),
            Some("site.example")
        );
        assert_eq!(endpoint_host("quic/:7447"), None);
        assert_eq!(endpoint_host("quic/site.example"), None);
        assert_eq!(endpoint_host("tcp/127.0.0.1:7447"), None);
    }

    #[test]
    fn only_plain_quic_endpoints_pass() {
        for ok in [
            "quic/127.0.0.1:7447",
            "quic/[::1]:7447",
            "quic/site.example:7447",
        ] {
            assert_eq!(check_endpoint(ok), Ok(()), "{ok}");
        }
        for bad in [
            "tcp/127.0.0.1:7447",
            "quic/127.0.0.1:7447#enable_mtls=false",
            "quic/127.0.0.1:7447#root_ca_certificate=/tmp/evil.pem",
            "quic/127.0.0.1:7447?iface=lo",
            "quic/",
            "quic/127.0.0.1 :7447",
            "127.0.0.1:7447",
        ] {
            let e = check_endpoint(bad).expect_err(bad);
            assert!(e.contains(bad), "the error names the endpoint: {e}");
        }
    }
}

#[cfg(test)]
mod config_tests {
    use super::*;

    fn files() -> TlsFiles {
        TlsFiles::in_dir(std::path::Path::new("/nonexistent"), "router")
    }

    /// Every rule a policy names exists, and every rule is used by some policy: a typo would
    /// otherwise deny (or, for a missing subject, silently skip) a whole role at the router.
    fn check_acl(acl: &Value) {
        let rules: Vec<&str> = acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["id"].as_str().unwrap())
            .collect();
        let subjects: Vec<&str> = acl["subjects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_str().unwrap())
            .collect();
        let mut used = std::collections::BTreeSet::new();
        for p in acl["policies"].as_array().unwrap() {
            for r in p["rules"].as_array().unwrap() {
                let r = r.as_str().unwrap();
                assert!(rules.contains(&r), "policy names unknown rule {r}");
                used.insert(r);
            }
            for s in p["subjects"].as_array().unwrap() {
                assert!(subjects.contains(&s.as_str().unwrap()), "{s}");
            }
        }
        for r in rules {
            assert!(used.contains(r), "rule {r} is in no policy");
        }
    }

    #[test]
    fn the_router_and_site_configurations_are_zenoh_configurations() {
        let endpoints = ["quic/127.0.0.1:7447".to_string()];
        let router = router(
            &files(),
            &endpoints,
            &endpoints,
            1000,
            &["localhost".into(), "st-mary.example".into()],
            true,
        );
        let parsed = zenoh::Config::from_json5(&router.to_string()).unwrap();
        assert_eq!(parsed.get_json("mode").unwrap(), "\"router\"");
        assert_eq!(
            router["connect"]["endpoints"][0],
            "quic/127.0.0.1:7447?mixed_rel=auto"
        );
        // Without datagrams (the default everywhere) no endpoint offers them.
        let plain = super::router(&files(), &endpoints, &endpoints, 1000, &[], false);
        assert_eq!(plain["listen"]["endpoints"][0], endpoints[0].as_str());
        assert_eq!(plain["connect"]["endpoints"][0], endpoints[0].as_str());
        check_acl(&router["access_control"]);
        let space = keys::SiteKeys::new("localhost").unwrap();
        let site_only_listening = site(&files(), &endpoints, &[], 1000, &space);
        zenoh::Config::from_json5(&site_only_listening.to_string()).unwrap();
        check_acl(&site_only_listening["access_control"]);
        // A site that dials its router: retried for ever, its retry and dial bounds as said.
        let dialling = site(&files(), &[], &endpoints, 1000, &space);
        let parsed = zenoh::Config::from_json5(&dialling.to_string()).unwrap();
        assert_eq!(parsed.get_json("connect/exit_on_failure").unwrap(), "false");
        let retry = parsed.get_json("connect/retry").unwrap();
        assert!(
            retry.contains("\"period_init_ms\":250") && retry.contains("\"period_max_ms\":1000"),
            "{retry}"
        );
        assert_eq!(
            parsed.get_json("transport/unicast/open_timeout").unwrap(),
            "2000"
        );
        check_acl(&dialling["access_control"]);
    }

    #[test]
    fn a_sites_list_covers_its_own_key_space_and_the_handshake_only() {
        let acl = site_access_control(&keys::SiteKeys::new("st-mary.example").unwrap());
        let exprs: Vec<&str> = acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r["key_exprs"].as_array().unwrap())
            .map(|k| k.as_str().unwrap())
            .collect();
        assert!(exprs.contains(&"tsg/st-mary.example/up"), "{exprs:?}");
        for k in exprs {
            assert!(
                k.starts_with("tsg/st-mary.example/") || k == "tsg/*/handshake",
                "{k} is outside the site's space"
            );
        }
    }

    /// The key expressions a subject may use at `acl` with `message` in `flow`.
    fn exprs_of(acl: &Value, subject: &str, message: &str, flow: &str) -> Vec<String> {
        acl["policies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| {
                p["subjects"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|s| s == subject)
            })
            .flat_map(|p| p["rules"].as_array().unwrap().iter())
            .filter_map(|id| {
                acl["rules"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|r| r["id"] == *id)
            })
            .filter(|r| {
                r["flows"].as_array().unwrap().iter().any(|f| f == flow)
                    && r["messages"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|m| m == message)
            })
            .flat_map(|r| r["key_exprs"].as_array().unwrap().iter())
            .map(|k| k.as_str().unwrap().to_string())
            .collect()
    }

    #[test]
    fn at_a_router_only_operators_and_other_routers_may_put_commands() {
        let acl = router_access_control(&["site-a.example".into(), "site-b.example".into()]);
        let may_put_up = |subject: &str| {
            exprs_of(&acl, subject, "put", "ingress").iter().any(|k| {
                // A command key (`tsg/<site>/up`, any site) or all of `tsg/`.
                let chunks: Vec<&str> = k.split('/').collect();
                k == "tsg/**" || (chunks.len() == 3 && chunks[2] == "up")
            })
        };
        assert!(may_put_up("operator"));
        assert!(may_put_up("router"));
        for s in ["observer", "staff", "site-0", "site-1"] {
            assert!(!may_put_up(s), "{s} may put on a command key");
        }
    }

    #[test]
    fn at_a_router_each_site_certificate_keeps_to_its_own_space() {
        let acl = router_access_control(&["site-a.example".into(), "localhost".into()]);
        let subject = |id: &str| -> Vec<String> {
            acl["subjects"]
                .as_array()
                .unwrap()
                .iter()
                .find(|s| s["id"] == id)
                .unwrap()["cert_common_names"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c.as_str().unwrap().to_string())
                .collect()
        };
        // Matched by the common name that names the space; the bare `site` of an older PKI
        // only for the development site, `localhost`.
        assert_eq!(subject("site-0"), ["site:site-a.example"]);
        assert_eq!(subject("site-1"), ["site:localhost", "site"]);
        for (i, name) in ["site-a.example", "localhost"].iter().enumerate() {
            let id = format!("site-{i}");
            let mut all = Vec::new();
            for message in [
                "put",
                "declare_subscriber",
                "declare_queryable",
                "reply",
                "liveliness_token",
            ] {
                for flow in ["ingress", "egress"] {
                    all.extend(exprs_of(&acl, &id, message, flow));
                }
            }
            assert!(all.contains(&format!("tsg/{name}/down/**")), "{all:?}");
            for k in all {
                assert!(k.starts_with(&format!("tsg/{name}/")), "{id} may use {k}");
            }
        }
    }
}
