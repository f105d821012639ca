//! Scenario files (TOML, unknown fields refused; the schema is in `docs/netem.md`).

use std::path::Path;
use std::time::Duration;

use serde::Deserialize;

use gateway_core::sim::LinkProfile;
use gateway_core::time::Time;

use crate::relay::{Change, Direction};

mod link;
pub use link::{Blackout, Fault, Flap, LinkSpec, Step};

/// How the console reaches the site (issue #18): through how many stock zenoh routers.
///
/// | routers | shape |
/// |---|---|
/// | 0 | direct: console → impairment → site |
/// | 1 | one router: console → impairment → router → site |
/// | 2 | hub and spoke: console → hub router → impairment (the WAN hop) → spoke router → site |
/// | 2, `redundant` | two routers that both dial the site: console → impairment → router 0 → site, and router 1 → site, which the console also knows (a backup path, unimpaired) |
///
/// The fluoroscopy link stays direct through the impairment in every shape. With
/// `site_dials`, the site's routers do not dial the site: the site dials them (a site behind a
/// hospital firewall, `network.connect`) and listens for nothing on zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Topology {
    /// Routers in the path: 0, 1 or 2.
    pub routers: usize,
    /// With 2 routers: side by side (each dials the site, the console knows both) instead of
    /// hub and spoke.
    pub redundant: bool,
    /// With routers: the site dials the router(s) next to it instead of being dialled.
    pub site_dials: bool,
}

impl Topology {
    /// The shape in words, for reports.
    pub fn name(&self) -> String {
        let shape = match (self.routers, self.redundant) {
            (0, _) => "direct",
            (1, _) => "one zenoh router (the impairment on the console's link)",
            (_, true) => "two redundant zenoh routers: the console's link to the first through the impairment, the second a backup",
            _ => "hub and spoke: two zenoh routers, the impairment on the WAN hop between them",
        };
        if self.site_dials {
            format!("{shape}; the site dials its router(s), listening for nothing")
        } else {
            shape.to_string()
        }
    }
}

/// The scripted operator.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Operator {
    /// A `gateway-remote` script (TOML); default [`DEFAULT_SCRIPT`].
    pub script: String,
    /// Command rate, Hz.
    pub rate_hz: f64,
    /// The lease the console announces, ms (`gateway-remote --lease-ms`; default its own,
    /// 2000): how long the site's transport waits for anything from it before it takes the
    /// console as gone and closes its session.
    pub lease_ms: Option<u64>,
}

/// The default operator: released for 1 s, then a ±x sweep with the deadman held, releasing for
/// 150 ms every 2 s (as an operator re-arms after a stop).
pub const DEFAULT_SCRIPT: &str = "repeat_s = 2.0\n\
[[segments]]\nt_s = 0.0\n\
[[segments]]\nt_s = 0.15\ndeadman = true\ntwist = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\nguidewire = 0.3\n\
[[segments]]\nt_s = 1.1\ndeadman = true\ntwist = [-0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\nguidewire = -0.3\n";

impl Default for Operator {
    fn default() -> Self {
        Self {
            script: DEFAULT_SCRIPT.into(),
            rate_hz: 200.0,
            lease_ms: None,
        }
    }
}

/// Pass criteria. The safety checks (nothing stale, out of order or duplicated applied; no
/// motion without a re-arm after a stop; every stop within the TTL of the last command) always
/// apply; these add the scenario's own.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Expect {
    /// Stops not explained by a fault window (default 0).
    pub false_stops_max: u64,
    /// At least this many stops (a blackout or a kill must stop).
    pub stops_min: u64,
    /// Largest time from a fault to the stop, ms (default TTL + 100 ms: the TTL, a tick, and
    /// this VM's scheduling stalls, measured up to ~65 ms).
    pub fault_to_stop_max_ms: f64,
    /// Fraction of sent commands the site accepted, at least.
    pub accepted_min_fraction: f64,
    /// Command one-way (remote send → site receive) p99, at most, ms.
    pub command_p99_max_ms: Option<f64>,
    /// The run must reach Teleop (motion happened).
    pub teleop: bool,
    /// The remote must get a session (default true; issue #17: a handshake must succeed at
    /// 600 ms RTT and under 10 % loss, while the latency policy holds motion).
    pub session: bool,
    /// The link carries the biplane video's bitrate, so the usability goal for video applies
    /// (issue #17): frame age p50 ≤ the down link's one-way delay + 100 ms, p99 ≤ delay +
    /// 250 ms (a 2025 AJNR study of a neurovascular robot found 250 ms of image latency the most
    /// tolerable), and at least 12 frames/s shown per plane (the same study: 15 frames/s the
    /// minimum; 12 leaves room for the simulator's own pacing on this 2-core machine).
    pub video_goal: bool,
    /// Sessions the remote must have established, at least (default 1; 2 where the session
    /// must come back, e.g. through a second router).
    pub sessions_min: u64,
}

impl Default for Expect {
    fn default() -> Self {
        Self {
            false_stops_max: 0,
            stops_min: 0,
            fault_to_stop_max_ms: 200.0,
            accepted_min_fraction: 0.0,
            command_p99_max_ms: None,
            teleop: true,
            session: true,
            video_goal: false,
            sessions_min: 1,
        }
    }
}

/// A scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name.
    pub name: String,
    /// What it models, with its source.
    pub description: String,
    /// Part of `suite --quick`.
    #[serde(default)]
    pub quick: bool,
    /// Run length, s.
    pub duration_s: f64,
    /// Impairment seed.
    #[serde(default = "one")]
    pub seed: u64,
    /// Impairments for both directions.
    #[serde(default)]
    pub link: LinkSpec,
    /// Remote → site, replacing `link`.
    pub up: Option<LinkSpec>,
    /// Site → remote, replacing `link`.
    pub down: Option<LinkSpec>,
    /// Changes over time.
    #[serde(default)]
    pub schedule: Vec<Step>,
    /// Blackouts (both directions).
    #[serde(default)]
    pub blackouts: Vec<Blackout>,
    /// Periodic cuts.
    pub flap: Option<Flap>,
    /// Process faults.
    #[serde(default)]
    pub faults: Vec<Fault>,
    /// Routers between the console and the site.
    #[serde(default)]
    pub topology: Topology,
    /// The command stream in QUIC datagrams (issue #17): the site offers them
    /// (`[network] datagrams`) and the console too (`--datagrams`). Default off.
    #[serde(default)]
    pub datagrams: bool,
    /// The operator.
    #[serde(default)]
    pub operator: Operator,
    /// Extra site configuration (TOML appended to the harness's).
    #[serde(default)]
    pub site_config: String,
    /// Pass criteria.
    #[serde(default)]
    pub expect: Expect,
}

fn one() -> u64 {
    1
}

/// The impairment plan for the relay.
pub struct Plan {
    /// Remote → site.
    pub up: LinkProfile,
    /// Site → remote.
    pub down: LinkProfile,
    /// Profile changes.
    pub changes: Vec<Change>,
    /// Blackout windows, s after the relay starts.
    pub blackouts: Vec<(f64, f64)>,
}

impl Scenario {
    /// Read and check a file.
    pub fn load(path: &Path) -> Result<Scenario, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let s: Scenario = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        s.plan().map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(s)
    }

    /// One-way (or two-way) cuts from the schedule: a step that sets loss = 1 starts one, the
    /// next step for the same direction ends it. (start s, end s, direction).
    pub fn cut_windows(&self) -> Vec<(f64, f64, Direction)> {
        let mut steps: Vec<&Step> = self.schedule.iter().collect();
        steps.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let mut out = Vec::new();
        for (i, s) in steps.iter().enumerate() {
            if s.set.loss < 1.0 {
                continue;
            }
            let end = steps[i + 1..]
                .iter()
                .find(|n| n.direction == s.direction || n.direction == Direction::Both)
                .map_or(self.duration_s + 3.0, |n| n.at_s);
            out.push((s.at_s, end, s.direction));
        }
        out
    }

    /// The site's configuration as the harness writes it (the ports are the run's).
    pub fn site_config_text(&self, site_port: u16, video_port: u16) -> String {
        self.site_config_dialling(site_port, &[], video_port)
    }

    /// As [`Scenario::site_config_text`]; with `dial` not empty, the site listens for nothing
    /// on zenoh and dials the routers on those loopback ports (`topology.site_dials`).
    pub fn site_config_dialling(&self, site_port: u16, dial: &[u16], video_port: u16) -> String {
        let network = if dial.is_empty() {
            format!("listen = [\"quic/127.0.0.1:{site_port}\"]")
        } else {
            let endpoints: Vec<String> = dial
                .iter()
                .map(|p| format!("\"quic/127.0.0.1:{p}\""))
                .collect();
            format!("listen = []\nconnect = [{}]", endpoints.join(", "))
        };
        let network = if self.datagrams {
            format!("{network}\ndatagrams = true")
        } else {
            network
        };
        format!(
            "[network]\n{network}\npki_dir = \"pki\"\n[panel]\nlisten = \"127.0.0.1:0\"\n[record]\ndir = \"site-rec\"\nfsync = false\n[fluoro]\nvideo_listen = \"127.0.0.1:{video_port}\"\n{}\n",
            self.site_config
        )
    }

    /// The blackout windows (explicit and flapping), s.
    pub fn blackout_windows(&self) -> Vec<(f64, f64)> {
        let mut w: Vec<(f64, f64)> = self
            .blackouts
            .iter()
            .map(|b| (b.at_s, b.at_s + b.duration_s))
            .collect();
        if let Some(f) = &self.flap {
            let mut rng = gateway_core::sim::SimRng::new(self.seed ^ 0xF1A9);
            let mut t = f.start_s;
            while t + f.down_s < self.duration_s && f.period_s > 0.0 {
                let start = t + rng.uniform() * f.random_phase_ms * 1e-3;
                w.push((start, start + f.down_s));
                t += f.period_s;
            }
        }
        w
    }

    /// Build the relay's plan; errors name the field.
    pub fn plan(&self) -> Result<Plan, String> {
        if !(self.duration_s.is_finite() && self.duration_s > 1.0 && self.duration_s <= 3600.0) {
            return Err("duration_s: must be within (1, 3600]".into());
        }
        for (i, b) in self.blackouts.iter().enumerate() {
            if !(b.at_s.is_finite() && b.at_s >= 0.0 && b.at_s < self.duration_s) {
                return Err(format!("blackouts[{i}].at_s: must be within the run"));
            }
            if !(b.duration_s.is_finite() && b.duration_s > 0.0) {
                return Err(format!("blackouts[{i}].duration_s: must be > 0"));
            }
        }
        if let Some(f) = &self.flap {
            let finite = [f.start_s, f.period_s, f.down_s, f.random_phase_ms]
                .iter()
                .all(|v| v.is_finite() && *v >= 0.0);
            if !finite || f.period_s <= 0.0 || f.down_s <= 0.0 || f.down_s >= f.period_s {
                return Err(
                    "flap: start_s, period_s, down_s and random_phase_ms must be ≥ 0, with 0 < down_s < period_s"
                        .into(),
                );
            }
            if f.random_phase_ms * 1e-3 + f.down_s >= f.period_s {
                return Err("flap.random_phase_ms: a cut would overlap the next one (random_phase_ms + down_s must stay under period_s)".into());
            }
        }
        let windows = self.blackout_windows();
        let to_time = |s: f64| Time::from_nanos((s.max(0.0) * 1e9) as u64);
        let blackouts: Vec<(Time, Time)> = windows
            .iter()
            .map(|(a, b)| (to_time(*a), to_time(*b)))
            .collect();
        let up_spec = self.up.as_ref().unwrap_or(&self.link);
        let down_spec = self.down.as_ref().unwrap_or(&self.link);
        let up = up_spec
            .profile(blackouts.clone())
            .map_err(|e| format!("up: {e}"))?;
        let down = down_spec
            .profile(blackouts.clone())
            .map_err(|e| format!("down: {e}"))?;
        let mut changes = Vec::new();
        for (i, s) in self.schedule.iter().enumerate() {
            if !(s.at_s.is_finite() && s.at_s >= 0.0 && s.at_s < self.duration_s) {
                return Err(format!("schedule[{i}].at_s: must be within the run"));
            }
            changes.push(Change {
                at: Duration::from_secs_f64(s.at_s),
                direction: s.direction,
                profile: s
                    .set
                    .profile(blackouts.clone())
                    .map_err(|e| format!("schedule[{i}].set: {e}"))?,
                label: format!(
                    "{:?}: delay {} ms, loss {}",
                    s.direction, s.set.delay_ms, s.set.loss
                ),
            });
        }
        if !(self.operator.rate_hz.is_finite() && (10.0..=1000.0).contains(&self.operator.rate_hz))
        {
            return Err("operator.rate_hz: must be within 10..=1000".into());
        }
        if self
            .operator
            .lease_ms
            .is_some_and(|l| !(500..=60_000).contains(&l))
        {
            return Err("operator.lease_ms: must be within 500..=60000".into());
        }
        self.check_processes()?;
        Ok(Plan {
            up,
            down,
            changes,
            blackouts: windows,
        })
    }

    /// Refuse up front what the gateway processes cannot do, with the reason: a run that
    /// starts anyway ends with a process that exits early, and an empty run must never pass
    /// its safety checks (issue #17).
    fn check_processes(&self) -> Result<(), String> {
        if self.topology.routers > 2 {
            return Err("topology.routers: 0, 1 or 2".into());
        }
        if self.topology.redundant && self.topology.routers != 2 {
            return Err("topology.redundant: needs routers = 2".into());
        }
        if self.topology.site_dials && self.topology.routers == 0 {
            return Err("topology.site_dials: needs a router to dial (routers = 1 or 2)".into());
        }
        for f in &self.faults {
            if let Fault::KillRouter { router, .. } = f {
                if *router >= self.topology.routers {
                    return Err(format!(
                        "{f:?}: the topology has {} router(s)",
                        self.topology.routers
                    ));
                }
            }
            f.check(self.duration_s)
                .map_err(|e| format!("faults: {e}"))?;
        }
        let count = |k: fn(&Fault) -> bool| self.faults.iter().filter(|f| k(f)).count();
        if count(|f| matches!(f, Fault::ClockStep { .. })) > 1 {
            return Err("faults: the remote takes one clock step per run (--clock-step-at-s); split the scenario".into());
        }
        if count(|f| matches!(f, Fault::ClockDrift { .. })) > 1 {
            return Err("faults: one clock_drift per run".into());
        }
        if count(|f| matches!(f, Fault::KillRemote { .. })) > 1 {
            return Err("faults: the remote can be killed once".into());
        }
        if let Some(kill) = self
            .faults
            .iter()
            .find(|f| matches!(f, Fault::KillRemote { .. }))
        {
            if let Some(late) = self
                .faults
                .iter()
                .find(|f| matches!(f, Fault::ClockStep { .. }) && f.at_s() >= kill.at_s())
            {
                return Err(format!(
                    "faults: {late:?} comes after the remote is killed ({kill:?})"
                ));
            }
        }
        gateway_remote::input::ScriptInput::from_toml(&self.operator.script)
            .map_err(|e| format!("operator.script: {}", e.0))?;
        gateway_site::config::SiteConfig::from_toml(
            &self.site_config_text(7447, 7448),
            Path::new("."),
        )
        .map_err(|e| format!("site_config: {e}"))?;
        Ok(())
    }
}
