//! The crate graph stays as `docs/architecture.md` draws it (issue #12), checked on the resolved
//! dependency graph that `cargo metadata` reports for this workspace:
//!
//! - neither gateway depends on the other, directly or through any other crate;
//! - `gateway-core` reaches no async runtime, transport or socket crate (it is sans-IO);
//! - `certs` and `gateway-link` depend on neither gateway.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use serde_json::Value;

/// The host's target triple (what the graph is resolved for), from `rustc -vV`.
fn host() -> String {
    let out = Command::new(std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into()))
        .arg("-vV")
        .output()
        .expect("rustc runs");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_string))
        .expect("rustc -vV names the host")
}

/// The resolved graph for this host: package name → names of its normal (non-dev)
/// dependencies. Offline: only the packages this platform builds, which a build has fetched.
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let out = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--locked", "--offline"])
        .args(["--filter-platform", &host()])
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON");
    let name_of: BTreeMap<&str, &str> = meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap_or(""),
                p["name"].as_str().unwrap_or(""),
            )
        })
        .collect();
    let mut g = BTreeMap::new();
    for node in meta["resolve"]["nodes"]
        .as_array()
        .expect("a resolved graph")
    {
        let name = name_of[node["id"].as_str().unwrap_or("")].to_string();
        let deps: BTreeSet<String> = node["deps"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|d| {
                // Normal and build dependencies; dev-dependencies do not ship.
                d["dep_kinds"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .any(|k| k["kind"].as_str() != Some("dev"))
            })
            .map(|d| name_of[d["pkg"].as_str().unwrap_or("")].to_string())
            .collect();
        g.entry(name).or_insert_with(BTreeSet::new).extend(deps);
    }
    g
}

/// Everything `from` reaches.
fn reach(g: &BTreeMap<String, BTreeSet<String>>, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![from.to_string()];
    while let Some(n) = todo.pop() {
        for d in g.get(&n).into_iter().flatten() {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

#[test]
fn neither_gateway_depends_on_the_other() {
    let g = graph();
    assert!(g.contains_key("gateway-site") && g.contains_key("gateway-remote"));
    let site = reach(&g, "gateway-site");
    let remote = reach(&g, "gateway-remote");
    assert!(
        !site.contains("gateway-remote"),
        "gateway-site reaches gateway-remote"
    );
    assert!(
        !remote.contains("gateway-site"),
        "gateway-remote reaches gateway-site"
    );
    for shared in ["certs", "gateway-link", "gateway-core"] {
        let r = reach(&g, shared);
        assert!(
            !r.contains("gateway-site") && !r.contains("gateway-remote"),
            "{shared} reaches a gateway"
        );
    }
    // Both gateways share the link crate (that is what it is for).
    assert!(site.contains("gateway-link") && remote.contains("gateway-link"));
}

#[test]
fn core_reaches_no_runtime_transport_or_socket() {
    let g = graph();
    let core = reach(&g, "gateway-core");
    let io = [
        "tokio",
        "async-std",
        "mio",
        "socket2",
        "quinn",
        "quinn-proto",
        "zenoh",
        "rustls",
        "hyper",
        "axum",
    ];
    let found: Vec<&str> = io.into_iter().filter(|c| core.contains(*c)).collect();
    assert!(
        found.is_empty(),
        "gateway-core reaches I/O crates: {found:?}"
    );
    // The check sees real dependencies: core does depend on nalgebra and ring.
    assert!(
        core.contains("nalgebra") && core.contains("ring"),
        "{core:?}"
    );
}
