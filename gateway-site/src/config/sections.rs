//! The site configuration's sections, each with its defaults and their sources: network, the
//! simulator, fluoroscopy, state, recording, drivers, the panel, OpenIGTLink, Foxglove.

use std::path::PathBuf;

use serde::Deserialize;

use super::ConfigError;

/// Network settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Zenoh endpoints the site listens on. Only QUIC is built in. Default
    /// `quic/127.0.0.1:7447` (loopback; a hospital deployment sets its own address).
    pub listen: Vec<String>,
    /// Zenoh endpoints of routers the site dials itself (issue #18), e.g.
    /// `["quic/router.hospital.example:7447"]`: for a site behind a hospital firewall that
    /// admits no inbound connection, which then sets `listen = []`. The site re-dials a router
    /// whose link drops at once, then 250 ms after a failed attempt, doubling to a second (zenoh 1.10's
    /// connect retry; its default backs off to 4 s, which would keep a router that came back
    /// unused for seconds), and bounds each attempt by 2 s. The router's certificate must carry
    /// the address's name (zenoh verifies it); the site's certificate must be a client's too
    /// (ClientAuth: `certs` issues it so since issue #18's site dialling; an older one is
    /// refused at start with what to do). Default none: routers dial the site.
    pub connect: Vec<String>,
    /// Offer QUIC datagrams on every endpoint in `listen` and `connect` (zenoh 1.10's
    /// `mixed_rel=auto`, `gateway_link::zenoh_config::with_datagrams`): a console that offers
    /// them too (`gateway-remote --datagrams`) sends its commands as datagrams, which a lost
    /// packet before them does not hold back (issue #17); any other console, and a router,
    /// gets the plain link. Default off: it helps under loss and cuts shorter than the TTL, and
    /// under 0.5 s cuts every 3 s it lost the session twice a run (`docs/netem.md`, "Why it is
    /// not the default").
    pub datagrams: bool,
    /// Folder with `ca.pem`, `site.pem`, `site.key`. Default `dev-certs` (created by the demo).
    pub pki_dir: PathBuf,
    /// Zenoh lease the site announces, ms. Default 1000 ms: the transport notices a dead site
    /// within about a second (the safety stop does not depend on it: the command TTL does).
    pub lease_ms: u64,
    /// Certificates that may no longer open a session, by SHA-256 fingerprint of the DER
    /// certificate (64 hex digits, as `certs verify` and `certs issue` print it). Default none.
    /// One certificate per person or console (`certs issue --name`), so one can be locked out
    /// without re-issuing everybody's (issue #13). Checked at every session handshake and by
    /// the video link; a revoked holder's TLS connection to zenoh itself is not refused (zenoh
    /// 1.10 has no revocation check), but it opens no session and gets no frames.
    pub revoked_certificates: Vec<String>,
    /// The operator certificates credentialed to drive at this site, by SHA-256 fingerprint
    /// (as for `revoked_certificates`). Default: not set, any operator certificate of the CA
    /// (one hospital with its own CA). A stroke network whose CA issues every hospital's
    /// experts sets it per site: a hospital credentials the physicians who may operate on its
    /// patients (issue #18), and an operator certificate not listed opens no session and gets
    /// no frames. An empty list: nobody drives here. Observers and staff are not listed.
    pub credentialed_operators: Option<Vec<String>>,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            listen: vec!["quic/127.0.0.1:7447".into()],
            connect: Vec::new(),
            datagrams: false,
            pki_dir: PathBuf::from("dev-certs"),
            lease_ms: 1000,
            revoked_certificates: Vec::new(),
            credentialed_operators: None,
        }
    }
}

/// The simulated hardware (the default driver; issue #7 deepens it).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Start pose of the arm, degrees. Default (0, 30, 0, −60, 0, 90, 0): the magnet above the
    /// default head position, clear of every limit.
    pub start_joints_deg: [f64; 7],
    /// First-order lag of the simulated joint servos, ms. Default 20 ms.
    pub servo_lag_ms: f64,
    /// Drive position of the vessel phantom's entry, mm: a drive at position p has its tip at arc
    /// length p − entry_offset_mm along the centerline. Default 0: the guidewire drive starts at
    /// 100 mm, so the wire starts 27 mm below the ICA terminus, and the microcatheter (50 mm)
    /// 50 mm behind it.
    pub entry_offset_mm: f64,
    /// A clot: advancing the guidewire drive past this position (mm) adds `clot_current_a` to
    /// its motor current, which trips the supervisor's force limit. Default none.
    pub clot_at_mm: Option<f64>,
    /// The clot's extra current, A. Default 1.0 A: with the 0.22 A of a 3 mm/s advance it passes
    /// the default 0.8 A limit (`supervisor.drives.guidewire.current_limit_a`).
    pub clot_current_a: f64,
    /// Plan a magnet pose for every branch of the simulator's vessel phantom at start-up, with
    /// this field (mT) at the branch's entry, and list each as a planned pose after
    /// `supervisor.planned_poses` ("steer into M1", …): the console's "plan to branch" is a
    /// go-to-pose to one of them, so the site only ever moves to a pose it planned and checked
    /// itself (`core::steer::plan_every_branch`). Default 30 mT, inside the thesis' working
    /// range (section 2.4; `gateway-site plan steer`'s default). The phantom is the simulator's:
    /// a site on real hardware turns this off with `plan_branches_field_mt = 0`.
    pub plan_branches_field_mt: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            start_joints_deg: [0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0],
            servo_lag_ms: 20.0,
            entry_offset_mm: 0.0,
            clot_at_mm: None,
            clot_current_a: 1.0,
            plan_branches_field_mt: 30.0,
        }
    }
}

/// Where fluoroscopy frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FluoroSourceKind {
    /// The simulator's biplane C-arm (the digital twin).
    Sim,
    /// A folder of 8/16-bit grayscale PNG frames (`png_dir`; subfolders `A` and `B` for two
    /// planes), a recorded run relayed as if live.
    Png,
    /// One multi-frame X-ray DICOM file per plane (`dicom_files`), read with dicom-rs.
    Dicom,
}

/// One C-arm plane's angulation.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaneConfig {
    /// Rotation about the patient's long axis, degrees: + LAO, − RAO.
    pub lao_deg: f64,
    /// Rotation about the left–right axis, degrees: + cranial, − caudal.
    pub cranial_deg: f64,
}

/// Fluoroscopy: source, planes, relay (issue #7; MISSION.md "Imaging").
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FluoroConfig {
    /// Relay fluoroscopy. Default true. (Off, the remote has no view, and with
    /// `supervisor.view.require_fresh_view` the supervisor allows no motion.)
    pub enabled: bool,
    /// Source. Default `sim`.
    pub source: FluoroSourceKind,
    /// Pulses per second per plane. Default 15 (thesis 5.1, MISSION.md: 15 pulses/s; up to 30).
    pub rate_hz: f64,
    /// Lowest rate the adaptation may fall to under a slow link, Hz. Default 2.
    pub min_rate_hz: f64,
    /// Simulated image side, pixels. Default 1024 (MISSION.md: 1024×1024).
    pub pixels: usize,
    /// Codec: `jpeg` (lossy, low latency; default) or `png` (lossless 16-bit).
    pub codec: gateway_core::fluoro::Codec,
    /// JPEG quality at a healthy link. Default 80 (visually clean fluoroscopy in the codec test).
    pub quality: u8,
    /// Lowest JPEG quality the adaptation may use before it lowers the rate. Default 30.
    pub min_quality: u8,
    /// The planes: the first is A, the second B. Default A frontal at CRA 28° / RAO 12.5° (a
    /// working projection for the left MCA, the example) and B lateral (LAO 90°).
    pub planes: Vec<PlaneConfig>,
    /// Isocentre in the phantom frame (origin at the Circle of Willis), mm. Default
    /// (36, 0, −20): the middle of the ICA → M2 path, so the whole phantom is in view.
    pub isocentre_mm: [f64; 3],
    /// Send each plane's DSA roadmap this often, ms (a console that joins late gets it too).
    /// Default 5000.
    pub roadmap_every_ms: u64,
    /// Frames for `source = "png"`, relative to the configuration file's folder.
    pub png_dir: Option<PathBuf>,
    /// Start over at the end of a replay (the PNG folder or the DICOM files). Default false:
    /// the source stops, and the view goes stale on the remote.
    pub png_loop: bool,
    /// For `source = "dicom"`: one multi-frame XA/XRF file per plane (A, then B), relative to
    /// the configuration file's folder (`gateway-site/src/dicom.rs` says what is read).
    pub dicom_files: Vec<PathBuf>,
    /// Seed of the simulated quantum noise. Default 1.
    pub seed: u64,
    /// UDP address of the video link (a QUIC connection of its own beside zenoh, mutual TLS
    /// with the site's certificate; issue #7). Default: the first `network.listen` endpoint's
    /// host with its port + 1 (7448 beside zenoh's 7447). A port of 0 takes a free one.
    pub video_listen: Option<std::net::SocketAddr>,
    /// Also publish every frame once on zenoh, signed by the site (`tsg/<site>/down/fluoro`,
    /// `gateway_core::fluoro::sealed`), for the consoles that take their video through the
    /// routers (`--video zenoh`): a router copies it to each, so the site's uplink does not grow
    /// with them (issue #18). Only while some console subscribes. Default true.
    pub fanout: bool,
}

impl FluoroConfig {
    /// The video link's address: `video_listen`, or the zenoh endpoint's port + 1.
    pub fn video_addr(&self, listen: &[String]) -> Result<std::net::SocketAddr, ConfigError> {
        match self.video_listen {
            Some(a) => Ok(a),
            None => match listen.first() {
                None => Err(ConfigError(
                    "fluoro.video_listen: none given, and network.listen has no endpoint to \
                     derive one from (set it, e.g. \"127.0.0.1:7448\")"
                        .into(),
                )),
                Some(first) => gateway_link::video::default_addr(first).ok_or_else(|| {
                    ConfigError(format!(
                        "fluoro.video_listen: none given, and {first:?} is not an IP address and \
                         port to derive one from (set it, e.g. \"127.0.0.1:7448\")"
                    ))
                }),
            },
        }
    }
}

impl Default for FluoroConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            source: FluoroSourceKind::Sim,
            rate_hz: 15.0,
            min_rate_hz: 2.0,
            pixels: 1024,
            codec: gateway_core::fluoro::Codec::Jpeg,
            quality: 80,
            min_quality: 30,
            planes: vec![
                PlaneConfig {
                    lao_deg: -12.5,
                    cranial_deg: 28.0,
                },
                PlaneConfig {
                    lao_deg: 90.0,
                    cranial_deg: 0.0,
                },
            ],
            isocentre_mm: [36.0, 0.0, -20.0],
            roadmap_every_ms: 5000,
            png_dir: None,
            png_loop: false,
            dicom_files: Vec::new(),
            seed: 1,
            video_listen: None,
            fanout: true,
        }
    }
}

/// Publication of the site state.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StateConfig {
    /// State messages per second. Default 100 Hz (every tenth 1 kHz tick).
    pub rate_hz: f64,
}

impl Default for StateConfig {
    fn default() -> Self {
        Self { rate_hz: 100.0 }
    }
}

/// The black box (issue #5, MISSION.md rule 8: everything recorded, a crash leaves a readable
/// record).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Record this run. Default true: the site always records unless told not to.
    pub enabled: bool,
    /// Folder for recordings (one MCAP file per run). Default `recordings`, relative to the
    /// configuration file's folder.
    pub dir: PathBuf,
    /// Signed checkpoint and chunk period, ms. Default 500 ms; at most 1000 (issue #5: chunks of
    /// at most one second, so a crash loses at most that).
    pub chunk_ms: u64,
    /// Arm and magnet poses (`/tf`) per second. Default 50 Hz: smooth in Foxglove's 3D panel; the
    /// joint setpoints are in every tick record at the full rate anyway.
    pub pose_rate_hz: f64,
    /// fsync at every checkpoint (power-loss safety). Default true.
    pub fsync: bool,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: PathBuf::from("recordings"),
            chunk_ms: 500,
            pose_rate_hz: 50.0,
            fsync: true,
        }
    }
}

/// Which drivers to use. The simulator is the default for everything; a configured device that
/// cannot be opened stops start-up with an error naming it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriversConfig {
    /// The physical e-stop's serial line (e.g. `/dev/ttyUSB0`; protocol in
    /// `drivers::SerialEStop`). Default none: no physical e-stop (the panel's still works).
    pub estop_serial: Option<PathBuf>,
    /// The e-stop reads as pressed when no valid line arrived for this long, ms. Default 200 ms:
    /// four of the box's 50 ms heartbeats, well inside the 100 ms TTL + stop the remote gets.
    pub estop_heartbeat_ms: u64,
}

impl Default for DriversConfig {
    fn default() -> Self {
        Self {
            estop_serial: None,
            estop_heartbeat_ms: 200,
        }
    }
}

/// The staff override panel page (issue #15).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PanelConfig {
    /// Serve the page. Default true: the bedside touch screen is the staff's panel (the
    /// terminal panel and the physical e-stop stay).
    pub enabled: bool,
    /// Where. Default `127.0.0.1:8070` (next to the operator console's 8090).
    pub listen: std::net::SocketAddr,
    /// Serve over HTTPS with the site's certificate, and only to browsers presenting a
    /// certificate of the site's CA with the staff role (`certs bundle` makes one to import).
    /// Default false (loopback, HTTP); required for any address that is not loopback.
    pub https: bool,
}

impl Default for PanelConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            listen: std::net::SocketAddr::from(([127, 0, 0, 1], 8070)),
            https: false,
        }
    }
}

/// The OpenIGTLink server for 3D Slicer and PLUS (issue #16): read-only, fluoroscopy as IMAGE,
/// the magnet and the predicted tip as TRANSFORM and POSITION, the supervisor as STATUS.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IgtlConfig {
    /// Serve it. Default false (issue #16: off by default; the demo turns it on).
    pub enabled: bool,
    /// Where. Default `127.0.0.1:18944`, the port Slicer's OpenIGTLinkIF connects to. Loopback
    /// only: OpenIGTLink has no authentication or encryption, so a workstation elsewhere reaches
    /// it through a tunnel of the hospital's, never an open port of the site.
    pub listen: std::net::SocketAddr,
    /// Pose and status messages a second to each client. Default 20 (Slicer's tracking panels
    /// refresh at about that; PLUS sends tracking at 20–50 Hz).
    pub rate_hz: f64,
    /// Clients at once. Default 8; more are refused at connect.
    pub max_clients: usize,
}

impl IgtlConfig {
    /// What the server takes.
    pub fn serve_options(&self) -> gateway_link::igtl::ServeOptions {
        gateway_link::igtl::ServeOptions {
            listen: self.listen,
            rate_hz: self.rate_hz,
            max_clients: self.max_clients,
        }
    }
}

impl Default for IgtlConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: std::net::SocketAddr::from(([127, 0, 0, 1], gateway_core::igtl::DEFAULT_PORT)),
            rate_hz: 20.0,
            max_clients: 8,
        }
    }
}

/// The live Foxglove WebSocket (issue #16): the recording's channels (topics, schemas, bytes) as
/// the recorder writes them, for Foxglove's panels on the running site. Read-only.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FoxgloveConfig {
    /// Serve it. Default false (issue #16: off by default; the demo turns it on). Needs the
    /// recording on: it serves what the recorder writes.
    pub enabled: bool,
    /// Where. Default `127.0.0.1:8765`, the address Foxglove's "Foxglove WebSocket" connection
    /// offers first. Loopback only: the socket has no authentication and carries the patient's
    /// images, so a workstation elsewhere reaches it through a tunnel of the hospital's.
    pub listen: std::net::SocketAddr,
    /// Browser origins that may open the socket, besides none (Foxglove's desktop app and
    /// scripts send no `Origin`); e.g. `["https://app.foxglove.dev"]` for Foxglove in the
    /// browser. Default none: a WebSocket is not held back by the browser's same-origin rule, so
    /// any page could read the images otherwise.
    pub origins: Vec<String>,
    /// Clients at once. Default 4 (an engineer's Foxglove or two); more are refused.
    pub max_clients: usize,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: std::net::SocketAddr::from(([127, 0, 0, 1], 8765)),
            origins: Vec::new(),
            max_clients: 4,
        }
    }
}
