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
    key: &'static str,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    use zenoh::qos::{CongestionControl, Priority};
    use zenoh::Wait;
    z.declare_publisher(key)
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow::anyhow!("publisher on {key}: {e}"))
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

/// The access-control list enforced at the site.
///
/// | subject (CN) | may |
/// |---|---|
/// | operator | query the handshake, put on `tsg/up` and `tsg/proctor/up`, subscribe to `tsg/down/**`, hold a liveliness token |
/// | observer | query the handshake, put on `tsg/proctor/up` (chat, telestration), subscribe to `tsg/down/**`, hold a liveliness token — never put on `tsg/up` |
/// | staff | subscribe to `tsg/down/**` (the on-site panel is local to the site process) |
///
/// Nobody but the site publishes on `tsg/down/**`: no ingress put there is allowed.
pub fn site_access_control() -> Value {
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": [
            { "id": "handshake", "messages": ["query", "reply", "declare_queryable"], "flows": ["ingress", "egress"],
              "permission": "allow", "key_exprs": [keys::HANDSHAKE] },
            { "id": "commands", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [keys::UP] },
            // The site's subscriber on tsg/up must be declared to the operator, or its
            // publisher has no route and sends nothing.
            { "id": "commands-route", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow", "key_exprs": [keys::UP] },
            // Chat and telestration, from operator and observer consoles: a key of their own,
            // never the command key (issue #15).
            { "id": "proctoring", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [keys::PROCTOR_UP] },
            { "id": "proctoring-route", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow", "key_exprs": [keys::PROCTOR_UP] },
            { "id": "watch", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": [keys::DOWN_ALL] },
            { "id": "deliver", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": [keys::DOWN_ALL] },
            { "id": "presence", "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
              "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [keys::ALIVE_ALL] },
        ],
        "subjects": [
            { "id": "operator", "cert_common_names": ["operator"] },
            { "id": "observer", "cert_common_names": ["observer"] },
            { "id": "staff", "cert_common_names": ["staff"] },
        ],
        "policies": [
            { "rules": ["handshake", "commands", "commands-route", "proctoring", "proctoring-route", "watch", "deliver", "presence"], "subjects": ["operator"] },
            { "rules": ["handshake", "proctoring", "proctoring-route", "watch", "deliver", "presence"], "subjects": ["observer"] },
            { "rules": ["watch", "deliver", "presence"], "subjects": ["staff"] },
        ],
    })
}

/// The site: listen on `endpoints` (e.g. `quic/127.0.0.1:7447`), with the access-control list.
pub fn site(files: &TlsFiles, endpoints: &[String], lease_ms: u64) -> Value {
    let mut c = base(files);
    c["listen"] = json!({ "endpoints": endpoints });
    c["access_control"] = site_access_control();
    c["transport"]["link"]["tx"] = json!({ "lease": lease_ms });
    c
}

/// A remote: connect to `endpoints`, giving up after `timeout_ms` instead of hanging.
pub fn remote(files: &TlsFiles, endpoints: &[String], timeout_ms: u64, lease_ms: u64) -> Value {
    let mut c = base(files);
    c["connect"] =
        json!({ "endpoints": endpoints, "timeout_ms": timeout_ms, "exit_on_failure": true });
    c["listen"] = json!({ "endpoints": [] });
    c["transport"]["link"]["tx"] = json!({ "lease": lease_ms });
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
