//! The site's configuration file (TOML). Unknown fields are refused; every field has a default
//! with its source; [`SiteConfig::load`] checks it once, including that the certificate files
//! exist, and fails with the field's name.
//!
//! ```toml
//! [network]
//! listen = ["quic/127.0.0.1:7447"]
//! pki_dir = "dev-certs"
//!
//! [supervisor.timing]
//! command_ttl_ms = 100
//! ```
//!
//! `config/site.example.toml` lists every field; a test parses it.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use gateway_core::gate::{CertPolicy, Digest};
use gateway_core::kinematics::{ArmConfig, ArmModel, JointVector, DEFAULT_ARM_TOML};
use gateway_core::magnet::{CylinderMagnet, CylinderMagnetConfig};
use gateway_core::supervisor::{Settings, SupervisorConfig};

mod sections;

pub use sections::{
    DriversConfig, FluoroConfig, FluoroSourceKind, FoxgloveConfig, IgtlConfig, NetworkConfig,
    PanelConfig, PlaneConfig, RecordConfig, SimConfig, StateConfig,
};

/// The whole site configuration.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SiteConfigFile {
    /// Network.
    pub network: NetworkConfig,
    /// Optional arm description (TOML); default the bundled KUKA LBR Med 14 R820.
    pub arm_file: Option<PathBuf>,
    /// The magnet.
    pub magnet: CylinderMagnetConfig,
    /// The supervisor (limits, policies).
    pub supervisor: SupervisorConfig,
    /// The simulator.
    pub sim: SimConfig,
    /// State publication.
    pub state: StateConfig,
    /// Recording.
    pub record: RecordConfig,
    /// Drivers.
    pub drivers: DriversConfig,
    /// Fluoroscopy.
    pub fluoro: FluoroConfig,
    /// The staff panel page.
    pub panel: PanelConfig,
    /// OpenIGTLink.
    pub igtl: IgtlConfig,
    /// The live Foxglove WebSocket.
    pub foxglove: FoxgloveConfig,
}

fn check_foxglove(f: &FoxgloveConfig, recording: bool) -> Result<(), ConfigError> {
    if !f.enabled {
        return Ok(());
    }
    if !f.listen.ip().is_loopback() {
        return Err(ConfigError(format!(
            "foxglove.listen: {} is not a loopback address; the live socket has no \
             authentication and carries the patient's images, so the site serves it on loopback \
             only (reach it through a tunnel; docs/integrations.md)",
            f.listen
        )));
    }
    if !recording {
        return Err(ConfigError(
            "foxglove.enabled needs record.enabled: the live socket serves what the recorder writes"
                .into(),
        ));
    }
    if !(1..=16).contains(&f.max_clients) {
        return Err(ConfigError(
            "foxglove.max_clients: must be within 1..=16".into(),
        ));
    }
    for (i, o) in f.origins.iter().enumerate() {
        let ok = ["http://", "https://"].iter().any(|p| {
            o.strip_prefix(p)
                .is_some_and(|h| !h.is_empty() && !h.contains(['/', ' ']))
        });
        if !ok {
            return Err(ConfigError(format!(
                "foxglove.origins[{i}]: {o:?} is not an origin (scheme://host[:port], no path)"
            )));
        }
    }
    Ok(())
}

fn check_fluoro(file: &mut SiteConfigFile, base: &Path) -> Result<(), ConfigError> {
    let f = &mut file.fluoro;
    let e = |m: &str| Err(ConfigError(format!("fluoro.{m}")));
    if !(f.rate_hz.is_finite() && f.rate_hz > 0.0 && f.rate_hz <= 30.0) {
        return e("rate_hz: must be within (0, 30]");
    }
    if !(f.min_rate_hz.is_finite() && f.min_rate_hz > 0.0 && f.min_rate_hz <= f.rate_hz) {
        return e("min_rate_hz: must be within (0, rate_hz]");
    }
    if !(64..=2048).contains(&f.pixels) {
        return e("pixels: must be within 64..=2048");
    }
    if !(1..=100).contains(&f.quality) || !(1..=f.quality).contains(&f.min_quality) {
        return e("quality / min_quality: must satisfy 1 ≤ min_quality ≤ quality ≤ 100");
    }
    if f.planes.is_empty() || f.planes.len() > 2 {
        return e("planes: one or two planes (A, B)");
    }
    for (i, p) in f.planes.iter().enumerate() {
        if !(p.lao_deg.abs() <= 180.0 && p.cranial_deg.abs() <= 90.0) {
            return e(&format!(
                "planes[{i}]: lao_deg within ±180 and cranial_deg within ±90"
            ));
        }
    }
    if !f.isocentre_mm.iter().all(|v| v.is_finite()) {
        return e("isocentre_mm: must be finite");
    }
    if !(100..=600_000).contains(&f.roadmap_every_ms) {
        return e("roadmap_every_ms: must be within 100..=600000");
    }
    if f.enabled {
        f.video_addr(&file.network.listen)?;
    }
    if f.source == FluoroSourceKind::Dicom && !(1..=2).contains(&f.dicom_files.len()) {
        return e("dicom_files: one or two files (planes A, B) with source = \"dicom\"");
    }
    for d in &mut f.dicom_files {
        if !d.is_absolute() {
            *d = base.join(&*d);
        }
    }
    match (f.source, &mut f.png_dir) {
        (FluoroSourceKind::Png, None) => return e("png_dir: needed with source = \"png\""),
        (_, Some(d)) if !d.is_absolute() => *d = base.join(&*d),
        _ => {}
    }
    Ok(())
}

/// A branch of the phantom and the index of the planned pose that steers into it, or why none.
pub type BranchPlan = (String, Result<u8, String>);

/// `sim.plan_branches_field_mt`: plan every branch of the phantom from the start pose and append
/// the plans to the planned poses (deterministic, so a replay of the recorded configuration
/// lists the same poses).
fn plan_branches(
    sim: &SimConfig,
    arm: &ArmModel,
    settings: &mut Settings,
    start: &JointVector,
) -> Result<Vec<BranchPlan>, ConfigError> {
    let field_mt = sim.plan_branches_field_mt;
    if field_mt == 0.0 {
        return Ok(Vec::new());
    }
    if !(field_mt.is_finite() && field_mt > 0.0 && field_mt * 1e-3 <= settings.max_field) {
        return Err(ConfigError(format!(
            "sim.plan_branches_field_mt: must be 0 (off) or within (0, {}] mT (supervisor.field.max_field_mt), got {field_mt}",
            settings.max_field * 1e3
        )));
    }
    let plans = gateway_core::steer::plan_every_branch(
        arm,
        settings,
        start,
        &gateway_core::guidewire::Guidewire::default(),
        &gateway_core::vessel::VesselTree::left_ica_mca(),
        field_mt * 1e-3,
    );
    let mut listed = Vec::new();
    for (branch, plan) in plans {
        let index = match plan {
            Ok(p) => match u8::try_from(settings.planned_poses.len()) {
                Ok(i) if i < u8::MAX => {
                    settings
                        .planned_poses
                        .push(p.planned_pose(format!("steer into {branch}")));
                    Ok(i)
                }
                _ => Err("255 planned poses already".to_string()),
            },
            Err(e) => Err(e.to_string()),
        };
        listed.push((branch, index));
    }
    Ok(listed)
}

/// A checked configuration.
#[derive(Debug, Clone)]
pub struct SiteConfig {
    /// The file as parsed (`network.revoked_certificates` and `credentialed_operators` checked: see [`SiteConfig::policy`]).
    pub file: SiteConfigFile,
    /// The arm.
    pub arm: ArmModel,
    /// Supervisor settings.
    pub settings: Settings,
    /// Start pose, rad.
    pub start: JointVector,
    /// What `sim.plan_branches_field_mt` planned: per branch of the phantom, the planned pose's
    /// index, or why there is none.
    pub branch_plans: Vec<BranchPlan>,
    /// The configuration text as given (recorded, so a replay builds the same supervisor).
    pub source_toml: String,
    /// The arm description text in use (recorded for the same reason).
    pub arm_toml: String,
}

/// A configuration problem, with the field or file it concerns.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

impl SiteConfig {
    /// Who may open a session: the revoked certificates and the credentialed operators
    /// (fingerprints validated when the file was read).
    pub fn policy(&self) -> CertPolicy {
        let digests = |list: &[String]| list.iter().filter_map(|f| Digest::from_hex(f)).collect();
        let network = &self.file.network;
        CertPolicy {
            revoked: digests(&network.revoked_certificates),
            operators: network.credentialed_operators.as_deref().map(digests),
        }
    }

    /// Parse and check a TOML text; relative paths are resolved against `base`.
    pub fn from_toml(text: &str, base: &Path) -> Result<Self, ConfigError> {
        Self::from_toml_with_arm(text, base, None)
    }

    /// As [`from_toml`](Self::from_toml), with the arm description given as text instead of
    /// `arm_file` (a replay uses the recorded text).
    pub fn from_toml_with_arm(
        text: &str,
        base: &Path,
        arm_override: Option<&str>,
    ) -> Result<Self, ConfigError> {
        let mut file: SiteConfigFile =
            toml::from_str(text).map_err(|e| ConfigError(format!("site config: {e}")))?;
        if !file.network.pki_dir.is_absolute() {
            file.network.pki_dir = base.join(&file.network.pki_dir);
        }
        if file.network.listen.is_empty() && file.network.connect.is_empty() {
            return Err(ConfigError(
                "network.listen: at least one endpoint is needed (or a router to dial in \
                 network.connect)"
                    .into(),
            ));
        }
        for (key, endpoints) in [
            ("listen", &file.network.listen),
            ("connect", &file.network.connect),
        ] {
            for e in endpoints {
                gateway_link::zenoh_config::check_endpoint(e)
                    .map_err(|why| ConfigError(format!("network.{key}: {why}")))?;
            }
        }
        if !(100..=60_000).contains(&file.network.lease_ms) {
            return Err(ConfigError(
                "network.lease_ms: must be within 100..=60000".into(),
            ));
        }
        let lists = [
            (
                "revoked_certificates",
                Some(&file.network.revoked_certificates),
            ),
            (
                "credentialed_operators",
                file.network.credentialed_operators.as_ref(),
            ),
        ];
        for (field, list) in lists {
            for (i, f) in list.into_iter().flatten().enumerate() {
                if Digest::from_hex(f).is_none() {
                    return Err(ConfigError(format!(
                        "network.{field}[{i}]: {f:?} is not a SHA-256 fingerprint (64 hex digits)"
                    )));
                }
            }
        }
        if !file.record.dir.is_absolute() {
            file.record.dir = base.join(&file.record.dir);
        }
        if file.panel.enabled && !file.panel.https && !file.panel.listen.ip().is_loopback() {
            return Err(ConfigError(format!(
                "panel.listen: {} is not a loopback address; off loopback the staff panel is \
                 served only over HTTPS to browsers with a staff certificate: set \
                 panel.https = true and import a `certs bundle` of a staff identity into the \
                 screen's browser (docs/staff-panel.md)",
                file.panel.listen
            )));
        }
        let igtl = &file.igtl;
        if igtl.enabled && !igtl.listen.ip().is_loopback() {
            return Err(ConfigError(format!(
                "igtl.listen: {} is not a loopback address; OpenIGTLink has no authentication \
                 or encryption, so the site serves it on loopback only (reach it through a \
                 tunnel; docs/integrations.md)",
                igtl.listen
            )));
        }
        if !(igtl.rate_hz.is_finite() && igtl.rate_hz > 0.0 && igtl.rate_hz <= 100.0) {
            return Err(ConfigError("igtl.rate_hz: must be within (0, 100]".into()));
        }
        if !(1..=64).contains(&igtl.max_clients) {
            return Err(ConfigError(
                "igtl.max_clients: must be within 1..=64".into(),
            ));
        }
        check_foxglove(&file.foxglove, file.record.enabled)?;
        if !(20..=2000).contains(&file.drivers.estop_heartbeat_ms) {
            return Err(ConfigError(
                "drivers.estop_heartbeat_ms: must be within 20..=2000".into(),
            ));
        }
        if !(1..=1000).contains(&file.record.chunk_ms) {
            return Err(ConfigError(
                "record.chunk_ms: must be within 1..=1000".into(),
            ));
        }
        if !(file.record.pose_rate_hz.is_finite()
            && file.record.pose_rate_hz > 0.0
            && file.record.pose_rate_hz <= 500.0)
        {
            return Err(ConfigError(
                "record.pose_rate_hz: must be within (0, 500]".into(),
            ));
        }
        let arm_text = match (&file.arm_file, arm_override) {
            (_, Some(text)) => text.to_string(),
            (Some(p), None) => {
                let p = if p.is_absolute() {
                    p.clone()
                } else {
                    base.join(p)
                };
                std::fs::read_to_string(&p)
                    .map_err(|e| ConfigError(format!("arm_file {}: {e}", p.display())))?
            }
            (None, None) => DEFAULT_ARM_TOML.to_string(),
        };
        let arm = ArmConfig::from_toml(&arm_text)
            .and_then(|c| ArmModel::try_from(&c))
            .map_err(|e| ConfigError(e.to_string()))?;
        let magnet = CylinderMagnet::try_from(&file.magnet)
            .map_err(|e| ConfigError(format!("magnet: {e}")))?;
        let mut settings = Settings::new(&file.supervisor, &arm, magnet)
            .map_err(|e| ConfigError(e.to_string()))?;
        if !(file.sim.servo_lag_ms.is_finite() && file.sim.servo_lag_ms >= 0.0) {
            return Err(ConfigError("sim.servo_lag_ms: must be ≥ 0".into()));
        }
        check_fluoro(&mut file, base)?;
        if !file.sim.entry_offset_mm.is_finite() {
            return Err(ConfigError("sim.entry_offset_mm: must be finite".into()));
        }
        if file.sim.clot_at_mm.is_some_and(|c| !c.is_finite())
            || !(file.sim.clot_current_a.is_finite() && file.sim.clot_current_a >= 0.0)
        {
            return Err(ConfigError(
                "sim.clot_at_mm / sim.clot_current_a: must be finite (current ≥ 0)".into(),
            ));
        }
        if !(file.state.rate_hz.is_finite()
            && file.state.rate_hz > 0.0
            && file.state.rate_hz <= 1000.0)
        {
            return Err(ConfigError(
                "state.rate_hz: must be within (0, 1000]".into(),
            ));
        }
        let start = JointVector::from_fn(|i, _| file.sim.start_joints_deg[i].to_radians());
        for i in 0..7 {
            let margin = settings.joint_margin;
            // Written so that NaN fails too (it compares false both ways; issue #13).
            if !(start[i] >= arm.lower_limits()[i] + margin
                && start[i] <= arm.upper_limits()[i] - margin)
            {
                return Err(ConfigError(format!(
                    "sim.start_joints_deg[{i}]: {}° is outside the joint range minus its margin",
                    file.sim.start_joints_deg[i]
                )));
            }
        }
        let branch_plans = plan_branches(&file.sim, &arm, &mut settings, &start)?;
        Ok(SiteConfig {
            file,
            arm,
            settings,
            start,
            branch_plans,
            source_toml: text.to_string(),
            arm_toml: arm_text,
        })
    }

    /// Read and check a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("{}: {e}", path.display())))?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        Self::from_toml(&text, base)
    }

    /// Check that the site's certificate files exist (after the demo may have created them).
    pub fn check_pki(&self) -> Result<(), ConfigError> {
        for f in ["ca.pem", "site.pem", "site.key"] {
            let p = self.file.network.pki_dir.join(f);
            if !p.is_file() {
                return Err(ConfigError(format!(
                    "network.pki_dir: missing certificate file {} (create one with `certs create --out {}`)",
                    p.display(),
                    self.file.network.pki_dir.display()
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_example_file_parses_and_matches_the_defaults() {
        let text = include_str!("../../config/site.example.toml");
        let c = SiteConfig::from_toml(text, Path::new("/tmp")).unwrap();
        let d = SiteConfig::from_toml("", Path::new("/tmp")).unwrap();
        assert_eq!(c.file, d.file);
    }

    #[test]
    fn the_site_lists_its_plan_for_each_branch_after_the_configured_poses() {
        let text = "[[supervisor.planned_poses]]\nname = \"parked\"\nposition_m = [0.5, 0.0, 0.6]\nmoment_axis = [0.0, 0.0, -1.0]\n";
        let c = SiteConfig::from_toml(text, Path::new("/tmp")).unwrap();
        let names: Vec<&str> = c
            .settings
            .planned_poses
            .iter()
            .map(|p| p.name.as_str())
            .collect();
        assert_eq!(
            names,
            [
                "parked",
                "steer into M1",
                "steer into ACA",
                "steer into aneurysm",
                "steer into M2 superior",
                "steer into M2 inferior"
            ]
        );
        let listed: Vec<_> = c
            .branch_plans
            .iter()
            .map(|(b, i)| (b.as_str(), i.clone()))
            .collect();
        assert_eq!(listed[0], ("M1", Ok(1)));
        assert_eq!(listed[4], ("M2 inferior", Ok(5)));
        // The same text plans the same poses (a replay of the recorded configuration).
        let again = SiteConfig::from_toml(text, Path::new("/tmp")).unwrap();
        assert_eq!(again.settings.planned_poses, c.settings.planned_poses);
        // Off: only the configured pose.
        let off = format!("[sim]\nplan_branches_field_mt = 0.0\n{text}");
        let c = SiteConfig::from_toml(&off, Path::new("/tmp")).unwrap();
        assert_eq!(c.settings.planned_poses.len(), 1);
        assert!(c.branch_plans.is_empty());
    }

    #[test]
    fn bad_files_fail_with_the_field() {
        for (text, needle) in [
            (
                "[network]\nlisten = [\"tcp/127.0.0.1:7447\"]\n",
                "only quic",
            ),
            (
                "[network]\nlisten = [\"quic/127.0.0.1:7447#enable_mtls=false\"]\n",
                "network.listen",
            ),
            ("[network]\nlease = 5\n", "unknown field"),
            ("[network]\nlisten = []\n", "network.connect"),
            (
                "[network]\nconnect = [\"udp/10.0.0.1:7447\"]\n",
                "network.connect",
            ),
            (
                "[network]\nlisten = []\nconnect = [\"quic/127.0.0.1:7447\"]\n",
                "network.listen has no endpoint",
            ),
            (
                "[network]\nrevoked_certificates = [\"abc\"]\n",
                "network.revoked_certificates[0]",
            ),
            (
                "[network]\ncredentialed_operators = [\"0000\"]\n",
                "network.credentialed_operators[0]",
            ),
            (
                "[sim]\nstart_joints_deg = [0.0, 119.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n",
                "start_joints_deg[1]",
            ),
            (
                "[supervisor.timing]\ncommand_ttl_ms = 0\n",
                "command_ttl_ms",
            ),
            ("arm_file = \"/nonexistent.toml\"\n", "arm_file"),
            ("[magnet]\ndiameter_mm = -1.0\n", "magnet"),
            ("[record]\nchunk_ms = 5000\n", "record.chunk_ms"),
            ("[record]\npath = \"x\"\n", "unknown field"),
            (
                "[drivers]\nestop_heartbeat_ms = 5\n",
                "drivers.estop_heartbeat_ms",
            ),
            ("[fluoro]\nsource = \"dicom\"\n", "fluoro.dicom_files"),
            (
                "[fluoro]\nsource = \"dicom\"\ndicom_files = [\"a\", \"b\", \"c\"]\n",
                "fluoro.dicom_files",
            ),
            (
                "[network]\nlisten = [\"quic/localhost:7447\"]\n",
                "fluoro.video_listen",
            ),
            ("[fluoro]\nvideo_listen = \"nowhere\"\n", "video_listen"),
            ("[panel]\nlisten = \"0.0.0.0:8070\"\n", "panel.listen"),
            ("[panel]\nlisten = \"10.1.2.3:8070\"\n", "not a loopback"),
            ("[panel]\nport = 8070\n", "unknown field"),
            (
                "[igtl]\nenabled = true\nlisten = \"0.0.0.0:18944\"\n",
                "igtl.listen",
            ),
            ("[igtl]\nrate_hz = 0.0\n", "igtl.rate_hz"),
            ("[igtl]\nmax_clients = 0\n", "igtl.max_clients"),
            ("[igtl]\nport = 18944\n", "unknown field"),
            (
                "[foxglove]\nenabled = true\nlisten = \"0.0.0.0:8765\"\n",
                "foxglove.listen",
            ),
            (
                "[foxglove]\nenabled = true\n[record]\nenabled = false\n",
                "needs record.enabled",
            ),
            (
                "[foxglove]\nenabled = true\nmax_clients = 0\n",
                "foxglove.max_clients",
            ),
            (
                "[foxglove]\nenabled = true\norigins = [\"https://app.foxglove.dev/\"]\n",
                "foxglove.origins[0]",
            ),
            ("[foxglove]\nport = 8765\n", "unknown field"),
            (
                "[sim]\nplan_branches_field_mt = 90.0\n",
                "within (0, 80] mT",
            ),
            (
                "[sim]\nplan_branches_field_mt = -1.0\n",
                "plan_branches_field_mt",
            ),
        ] {
            let e = SiteConfig::from_toml(text, Path::new("/tmp"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{text}: {e}");
        }
    }

    #[test]
    fn nan_is_refused_in_the_site_file_and_its_supervisor_sections() {
        // TOML has `nan`; a bound written as `x < lo || x > hi` lets it through (issue #13:
        // `sim.start_joints_deg` did).
        for (text, needle) in [
            (
                "[sim]\nstart_joints_deg = [nan, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0]\n",
                "start_joints_deg[0]",
            ),
            ("[sim]\nservo_lag_ms = nan\n", "sim.servo_lag_ms"),
            ("[sim]\nentry_offset_mm = nan\n", "sim.entry_offset_mm"),
            ("[sim]\nclot_at_mm = nan\n", "sim.clot_at_mm"),
            ("[sim]\nclot_current_a = nan\n", "sim.clot_current_a"),
            (
                "[sim]\nplan_branches_field_mt = nan\n",
                "sim.plan_branches_field_mt",
            ),
            ("[fluoro]\nrate_hz = nan\n", "fluoro.rate_hz"),
            ("[fluoro]\nmin_rate_hz = nan\n", "fluoro.min_rate_hz"),
            (
                "[fluoro]\nisocentre_mm = [0.0, nan, 0.0]\n",
                "fluoro.isocentre_mm",
            ),
            (
                "[[fluoro.planes]]\nlao_deg = nan\ncranial_deg = 0.0\n",
                "fluoro.planes[0]",
            ),
            (
                "[[fluoro.planes]]\nlao_deg = 0.0\ncranial_deg = nan\n",
                "fluoro.planes[0]",
            ),
            ("[state]\nrate_hz = nan\n", "state.rate_hz"),
            ("[record]\npose_rate_hz = nan\n", "record.pose_rate_hz"),
            ("[magnet]\nremanence_t = nan\n", "magnet"),
            (
                "[supervisor.motion]\nmax_linear_mm_s = nan\n",
                "motion.max_linear_mm_s",
            ),
            ("[supervisor.latency]\nfloor_scale = nan\n", "floor_scale"),
            (
                "[supervisor.view]\nstale_age_ms = nan\n",
                "view.stale_age_ms",
            ),
            (
                "[supervisor.field]\nmax_field_mt = nan\n",
                "field.max_field_mt",
            ),
            (
                "[supervisor.keep_out]\nclearance_mm = nan\n",
                "keep_out.clearance_mm",
            ),
        ] {
            let e = SiteConfig::from_toml(text, Path::new("/tmp"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{text}: {e}");
        }
    }
}
