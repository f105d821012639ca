//! The remote's settings, checked once ([`RemoteConfig::try_from`]).

use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Fault injection for the harness and the end-to-end tests: what a man in the middle would
/// do. Only in builds with the `fault-injection` feature (the harness enables it), never in the
/// operator's production binary.
#[cfg(feature = "fault-injection")]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Inject {
    /// Nothing.
    #[default]
    None,
    /// Re-send each command again 300 ms later (a captured command replayed).
    Replay,
    /// Flip one bit in every tenth command after it is authenticated (altered in flight).
    Tamper,
}

/// Test-only faults (feature `fault-injection`).
#[cfg(feature = "fault-injection")]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Faults {
    /// Alter or replay commands.
    pub inject: Inject,
    /// Step the clock the remote stamps its messages with by this many ns once this long has
    /// passed (the harness's "remote clock stepped" scenario).
    pub clock_step: Option<(Duration, i64)>,
    /// Run the remote's message clock fast (+) or slow (−) by this many parts per million from
    /// the start (the harness's "clock drift" scenario: a console without NTP; PC crystals are
    /// specified to ±50–100 ppm).
    pub clock_drift_ppm: f64,
}

/// The remote's settings as given (command line, a test, the demo): checked once by
/// [`RemoteConfig::try_from`] into values that cannot be wrong.
#[derive(Debug, Clone)]
pub struct RemoteSettings {
    /// Site endpoints, e.g. `quic/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Folder with `ca.pem`, `<identity>.pem`, `<identity>.key`.
    pub pki_dir: PathBuf,
    /// Certificate name in the folder. Its role (operator or observer) is read from the
    /// certificate, not from this name.
    pub identity: String,
    /// Command rate, Hz. Default 200 (MISSION.md: 100–250 Hz); 10–1000 accepted.
    pub rate_hz: f64,
    /// Lease announced to the site, ms (how soon the site's transport notices this remote is
    /// gone; the safety stop is the site's command TTL, independent of it). Default 2000: the
    /// site expires the link when nothing came for this long, and right after a link opens
    /// only keep-alives (one per quarter lease) come, one RTT late, so the lease must exceed
    /// the RTT + a quarter lease. With 500 ms a 560 ms-RTT satellite link expired 500 ms after
    /// every open and no handshake ever got through (issue #17, `satellite`); 2000 ms holds up
    /// to a 1.5 s RTT, or a lost keep-alive at 600 ms. A dead console now leaves the session
    /// table 2 s after it went; its motion still stops on the 100 ms TTL.
    pub lease_ms: u64,
    /// How long to try to connect, ms. Default 5000.
    pub connect_timeout_ms: u64,
    /// Offer QUIC datagrams for the command stream (`zenoh_config::with_datagrams`; used
    /// when the site or router offers them too). Default off, as at the site (its
    /// `[network] datagrams`; `docs/netem.md`, "Why it is not the default").
    pub datagrams: bool,
    /// Status line period (None: quiet).
    pub status_every: Option<Duration>,
    /// Stop after this long (None: until shutdown).
    pub duration: Option<Duration>,
    /// Where to write the report.
    pub report: Option<PathBuf>,
    /// The instant the remote clock counts from (default: start-up). A benchmark running site
    /// and remote in one process passes the site's epoch so one-way delays can be measured.
    pub epoch: Option<Instant>,
    /// Folder for this gateway's recording (None: do not record). Default `recordings`
    /// (issue #5: both gateways record by default).
    pub record_dir: Option<PathBuf>,
    /// Serve the fluoroscopy viewer page here (None: no viewer). Loopback only.
    pub viewer: Option<std::net::SocketAddr>,
    /// Serve OpenIGTLink here for a 3D Slicer on this machine (issue #16: a server at both
    /// gateways): the frames this console shows, the magnet and tip poses from the site's scene,
    /// the site's state. None: off (the default). Loopback only: OpenIGTLink has no
    /// authentication or encryption.
    pub igtl: Option<std::net::SocketAddr>,
    /// The name of the site this console is for, signed into its Hello; the site refuses a
    /// Hello for a name its certificate does not carry. None: the first `connect` endpoint's
    /// host (what TLS checks too). Needed when a router is dialled instead of the site.
    pub site_name: Option<String>,
    /// Ask the site for authority on start and whenever the staff hold it (an operator's
    /// console, as before issue #15). Off: only when the operator asks on the page (a proctor
    /// holding an operator certificate, whose console must not take control as soon as it is
    /// free). Default on. Observers never ask.
    pub ask_for_authority: bool,
    /// The site's video link (None: the first `connect` endpoint's host, port + 1, as the site
    /// derives its own; [`gateway_link::video::default_addr`]).
    pub video_connect: Option<std::net::SocketAddr>,
    /// Where the fluoroscopy comes from. Default [`VideoPath::Link`].
    pub video: VideoPath,
    /// Send a live pointer on plane A this often, as a proctor's moving hand would, without
    /// a page (None, the default: only what the page sends). For measuring how annotations
    /// reach the other consoles (`netem-tests fanout --annotate`, issue #18); at least
    /// [`RemoteConfig::MIN_POINT_EVERY`], the site's per-sender rate.
    pub point_every: Option<Duration>,
    /// Test-only faults.
    #[cfg(feature = "fault-injection")]
    pub faults: Faults,
}

impl Default for RemoteSettings {
    fn default() -> Self {
        Self {
            connect: vec!["quic/127.0.0.1:7447".into()],
            pki_dir: PathBuf::from("dev-certs"),
            identity: "operator".into(),
            rate_hz: 200.0,
            lease_ms: 2000,
            connect_timeout_ms: 5000,
            datagrams: false,
            status_every: Some(Duration::from_millis(250)),
            duration: None,
            report: None,
            epoch: None,
            record_dir: Some(PathBuf::from("recordings")),
            viewer: None,
            igtl: None,
            video_connect: None,
            video: VideoPath::Link,
            site_name: None,
            ask_for_authority: true,
            point_every: None,
            #[cfg(feature = "fault-injection")]
            faults: Faults::default(),
        }
    }
}

/// Where a console takes its fluoroscopy from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum VideoPath {
    /// The site's video link: a QUIC connection of its own to the site (one copy of every
    /// frame per console, paced by the console's acknowledgements; the operator's path,
    /// `docs/fluoroscopy.md`).
    #[default]
    Link,
    /// Through the routers: the frames the site publishes once on zenoh, signed, which every
    /// router copies to its consoles (issue #18: observers and proctors, so the site's uplink
    /// does not grow with them; `remote::fanout`).
    Zenoh,
}

/// Why settings were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The command rate is not a finite number within bounds.
    #[error("the command rate must be within {min}..={max} Hz, got {got}")]
    Rate {
        /// Lowest accepted.
        min: f64,
        /// Highest accepted.
        max: f64,
        /// Given.
        got: f64,
    },
    /// No site endpoint.
    #[error("no site endpoint to connect to")]
    NoEndpoint,
    /// An endpoint that is not plain QUIC ([`gateway_link::zenoh_config::check_endpoint`]).
    #[error("site endpoint {0}")]
    Endpoint(String),
    /// A zero lease or connect timeout.
    #[error("{0} must be more than 0 ms")]
    Zero(&'static str),
    /// The viewer would be reachable from the network.
    #[error("the viewer must be on a loopback address (the page is not authenticated), got {0}")]
    ViewerNotLoopback(std::net::SocketAddr),
    /// The OpenIGTLink server would be reachable from the network.
    #[error("OpenIGTLink must be on a loopback address (it has no authentication or encryption), got {0}")]
    IgtlNotLoopback(std::net::SocketAddr),
    /// No usable site name.
    #[error("site name {0:?}: give a DNS name or IP address of the site (one its certificate carries), at most 253 characters")]
    SiteName(String),
    /// A pointer period below the site's per-sender rate.
    #[error("the pointer period must be at least {min:?} (the site relays at most 40 proctor messages a second from one console), got {got:?}")]
    PointEvery {
        /// Shortest accepted.
        min: Duration,
        /// Given.
        got: Duration,
    },
    /// The video link's address cannot be derived.
    #[error("no video link address: {0:?} is not an IP address and port to derive one from (give --video-connect)")]
    NoVideoAddress(Option<String>),
}

/// Settings checked once: a period rather than a rate that may be 0, a video address that
/// exists, a loopback viewer. Built only by [`RemoteConfig::try_from`].
#[derive(Debug, Clone)]
pub struct RemoteConfig {
    pub(super) settings: RemoteSettings,
    pub(super) period: Duration,
    /// The video link's address (None: the video comes through the routers).
    pub(super) video_addr: Option<std::net::SocketAddr>,
    pub(super) site_name: String,
}

impl RemoteConfig {
    /// Lowest command rate accepted, Hz (10: a period of 100 ms, the command TTL; MISSION.md).
    pub const MIN_RATE_HZ: f64 = 10.0;
    /// Highest command rate accepted, Hz (1000: the site's loop at its fastest, MISSION.md).
    pub const MAX_RATE_HZ: f64 = 1000.0;

    /// The checked settings.
    pub fn settings(&self) -> &RemoteSettings {
        &self.settings
    }

    /// The command period.
    pub fn period(&self) -> Duration {
        self.period
    }

    /// Shortest pointer period accepted: 25 ms, the site's per-sender rate
    /// (`gateway_core::proctor::RATE_PER_S`, 40 a second).
    pub const MIN_POINT_EVERY: Duration = Duration::from_millis(25);

    /// The site's name the Hello gives.
    pub fn site_name(&self) -> &str {
        &self.site_name
    }
}

impl TryFrom<RemoteSettings> for RemoteConfig {
    type Error = ConfigError;

    fn try_from(s: RemoteSettings) -> Result<Self, ConfigError> {
        let (min, max) = (Self::MIN_RATE_HZ, Self::MAX_RATE_HZ);
        if !(s.rate_hz.is_finite() && (min..=max).contains(&s.rate_hz)) {
            return Err(ConfigError::Rate {
                min,
                max,
                got: s.rate_hz,
            });
        }
        if s.connect.is_empty() {
            return Err(ConfigError::NoEndpoint);
        }
        for e in &s.connect {
            gateway_link::zenoh_config::check_endpoint(e).map_err(ConfigError::Endpoint)?;
        }
        if s.lease_ms == 0 {
            return Err(ConfigError::Zero("the lease"));
        }
        if s.connect_timeout_ms == 0 {
            return Err(ConfigError::Zero("the connect timeout"));
        }
        if let Some(v) = s.viewer.filter(|v| !v.ip().is_loopback()) {
            return Err(ConfigError::ViewerNotLoopback(v));
        }
        if let Some(a) = s.igtl.filter(|a| !a.ip().is_loopback()) {
            return Err(ConfigError::IgtlNotLoopback(a));
        }
        if let Some(got) = s.point_every.filter(|d| *d < Self::MIN_POINT_EVERY) {
            return Err(ConfigError::PointEvery {
                min: Self::MIN_POINT_EVERY,
                got,
            });
        }
        let video_addr = match s.video {
            VideoPath::Zenoh => None,
            VideoPath::Link => Some(
                s.video_connect
                    .or_else(|| {
                        s.connect
                            .first()
                            .and_then(|e| gateway_link::video::default_addr(e))
                    })
                    .ok_or_else(|| ConfigError::NoVideoAddress(s.connect.first().cloned()))?,
            ),
        };
        let site_name = match &s.site_name {
            Some(name) => name.clone(),
            None => s
                .connect
                .first()
                .and_then(|e| gateway_link::zenoh_config::endpoint_host(e))
                .unwrap_or_default()
                .to_string(),
        };
        let usable = |n: &str| {
            !n.is_empty()
                && n.len() <= gateway_core::protocol::wire::MAX_SITE_NAME_LEN
                && n.chars().all(|c| c.is_ascii_graphic())
        };
        if !usable(&site_name) {
            return Err(ConfigError::SiteName(site_name));
        }
        Ok(RemoteConfig {
            period: Duration::from_secs_f64(1.0 / s.rate_hz),
            video_addr,
            site_name,
            settings: s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_site_name_is_the_dialled_host_unless_given_and_must_be_a_name() {
        let s = |connect: &str, name: Option<&str>| RemoteSettings {
            connect: vec![connect.into()],
            site_name: name.map(String::from),
            ..RemoteSettings::default()
        };
        let name = |c, n| RemoteConfig::try_from(s(c, n)).map(|c| c.site_name().to_string());
        assert_eq!(name("quic/127.0.0.1:7447", None), Ok("127.0.0.1".into()));
        assert_eq!(name("quic/[::1]:7447", None), Ok("::1".into()));
        assert_eq!(
            name("quic/127.0.0.2:7447", Some("site-a.example")),
            Ok("site-a.example".into())
        );
        for bad in ["", "two words", &"x".repeat(254), "tab\there"] {
            assert_eq!(
                name("quic/127.0.0.1:7447", Some(bad)),
                Err(ConfigError::SiteName(bad.into()))
            );
        }
    }

    #[test]
    fn a_rate_of_zero_or_nonsense_is_refused_not_a_panic() {
        for rate_hz in [0.0, -200.0, f64::NAN, f64::INFINITY, 5.0, 5000.0] {
            let s = RemoteSettings {
                rate_hz,
                ..Default::default()
            };
            assert!(
                matches!(RemoteConfig::try_from(s), Err(ConfigError::Rate { .. })),
                "{rate_hz}"
            );
        }
        let ok = RemoteConfig::try_from(RemoteSettings::default()).unwrap();
        assert_eq!(ok.period(), Duration::from_millis(5));
        assert_eq!(ok.video_addr, Some("127.0.0.1:7448".parse().unwrap()));
    }

    #[test]
    fn through_the_routers_no_video_link_address_is_needed() {
        // A router named by a DNS name: no address to derive a video link's from, and none
        // needed when the frames come through the routers.
        let s = |video| RemoteSettings {
            connect: vec!["quic/router.example:7447".into()],
            site_name: Some("site-a.example".into()),
            video,
            ..Default::default()
        };
        assert!(matches!(
            RemoteConfig::try_from(s(VideoPath::Link)),
            Err(ConfigError::NoVideoAddress(_))
        ));
        assert_eq!(
            RemoteConfig::try_from(s(VideoPath::Zenoh))
                .unwrap()
                .video_addr,
            None
        );
    }

    #[test]
    fn other_bad_settings_are_refused_with_what_is_wrong() {
        let bad = [
            RemoteSettings {
                connect: vec![],
                ..Default::default()
            },
            RemoteSettings {
                lease_ms: 0,
                ..Default::default()
            },
            RemoteSettings {
                connect_timeout_ms: 0,
                ..Default::default()
            },
            RemoteSettings {
                viewer: Some("0.0.0.0:8090".parse().unwrap()),
                ..Default::default()
            },
            RemoteSettings {
                connect: vec!["quic/site.example:7447".into()],
                ..Default::default()
            },
            RemoteSettings {
                connect: vec!["quic/127.0.0.1:7447#enable_mtls=false".into()],
                ..Default::default()
            },
            RemoteSettings {
                igtl: Some("192.168.1.20:18944".parse().unwrap()),
                ..Default::default()
            },
            RemoteSettings {
                point_every: Some(Duration::from_millis(24)),
                ..Default::default()
            },
        ];
        let errors: Vec<String> = bad
            .into_iter()
            .map(|s| RemoteConfig::try_from(s).unwrap_err().to_string())
            .collect();
        assert!(errors[0].contains("no site endpoint"), "{errors:?}");
        assert!(errors[1].contains("lease"), "{errors:?}");
        assert!(errors[2].contains("connect timeout"), "{errors:?}");
        assert!(errors[3].contains("loopback"), "{errors:?}");
        assert!(errors[4].contains("--video-connect"), "{errors:?}");
        assert!(errors[5].contains("enable_mtls=false"), "{errors:?}");
        assert!(
            errors[6].contains("OpenIGTLink must be on a loopback"),
            "{errors:?}"
        );
        assert!(errors[7].contains("pointer period"), "{errors:?}");
        let at_the_rate = RemoteSettings {
            point_every: Some(RemoteConfig::MIN_POINT_EVERY),
            ..Default::default()
        };
        assert!(RemoteConfig::try_from(at_the_rate).is_ok());
    }
}
