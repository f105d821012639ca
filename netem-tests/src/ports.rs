//! Loopback ports for the gateways, routers and relays a run starts.
//!
//! A port found by binding port 0 and releasing it is in the kernel's ephemeral range, so any
//! socket bound to port 0 in between (a zenoh client dialling out, a QUIC endpoint, the relay's
//! own sockets) may be given it: the site then failed to listen, "Address already in use" (the
//! quick suite's `router-redundant-site-dials` broke so on 2026-12-24, 1.7 s into the run). The
//! ports here come from below that range, which the kernel never hands out by itself, and each
//! is handed out once per process (until the range's 12 000-odd ports wrap); one is taken only if
//! UDP and TCP both bind to it now.

use std::net::{Ipv4Addr, TcpListener, UdpSocket};
use std::sync::atomic::{AtomicU32, Ordering};

/// The lowest port used (the range ends where the kernel's ephemeral range starts).
const FIRST: u16 = 20_000;

/// The kernel's ephemeral range starts here when `/proc` does not say (Linux's default).
const EPHEMERAL_DEFAULT: u16 = 32_768;

fn ephemeral_low() -> u16 {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(EPHEMERAL_DEFAULT)
}

/// How many ports from [`FIRST`] are below the ephemeral range.
fn span() -> u32 {
    u32::from(ephemeral_low().saturating_sub(FIRST))
}

/// The next candidate's offset in the span: a start that differs between processes (test
/// binaries and harness runs side by side), then one after another.
static NEXT: AtomicU32 = AtomicU32::new(u32::MAX);

fn free_now(port: u16) -> bool {
    UdpSocket::bind((Ipv4Addr::LOCALHOST, port)).is_ok()
        && TcpListener::bind((Ipv4Addr::LOCALHOST, port)).is_ok()
}

/// `n` consecutive ports on loopback, free for UDP and TCP now, below the ephemeral range and
/// not handed out before by this process; the first is returned.
pub fn free_ports(n: u16) -> anyhow::Result<u16> {
    let span = span();
    if span <= u32::from(n) {
        // The ephemeral range reaches down to FIRST: fall back to the kernel's choice.
        return Ok(UdpSocket::bind((Ipv4Addr::LOCALHOST, 0))?
            .local_addr()?
            .port());
    }
    let _ = NEXT.compare_exchange(
        u32::MAX,
        std::process::id().wrapping_mul(7_919) % span,
        Ordering::Relaxed,
        Ordering::Relaxed,
    );
    for _ in 0..span {
        let offset = NEXT.fetch_add(u32::from(n), Ordering::Relaxed) % (span - u32::from(n));
        let first = FIRST + offset as u16;
        if (first..first + n).all(free_now) {
            return Ok(first);
        }
    }
    anyhow::bail!(
        "no {n} free consecutive loopback ports in {FIRST}..{}",
        FIRST as u32 + span
    )
}

/// One free port on loopback ([`free_ports`]).
pub fn free_port() -> anyhow::Result<u16> {
    free_ports(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ports_are_below_the_ephemeral_range_free_and_never_handed_out_twice() {
        let low = ephemeral_low();
        let mut seen = std::collections::HashSet::new();
        for _ in 0..200 {
            let p = free_ports(2).unwrap();
            assert!(p >= FIRST && p + 1 < low, "{p}");
            assert!(seen.insert(p) && seen.insert(p + 1), "{p} handed out twice");
        }
        // A port bound by someone else is skipped.
        let next = NEXT.load(Ordering::Relaxed) % (span() - 1);
        let taken = UdpSocket::bind((Ipv4Addr::LOCALHOST, FIRST + next as u16)).unwrap();
        let p = free_port().unwrap();
        assert_ne!(p, taken.local_addr().unwrap().port());
    }
}
