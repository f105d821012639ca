//! Operator input sources: a scripted trajectory (tests, demos), the keyboard, and (with the
//! `gamepad` feature) a gamepad through gilrs.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Deserialize;

use gateway_core::protocol::remote_to_site::{ModeRequest, ShownFrame};

use crate::viewer::Console;

/// One sample of the operator's controls.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OperatorInput {
    /// Enabling (deadman) control held.
    pub deadman: bool,
    /// Normalized twist, each in [−1, 1].
    pub twist: [f64; 6],
    /// Guidewire drive, [−1, 1].
    pub guidewire: f64,
    /// Catheter drive, [−1, 1].
    pub catheter: f64,
    /// Mode.
    pub mode: ModeRequest,
}

/// Something that yields the operator's controls at a time since start.
pub trait InputSource: Send {
    /// Sample the controls.
    fn sample(&mut self, since_start: Duration) -> OperatorInput;
    /// A short name for the status line.
    fn name(&self) -> &'static str;
    /// What the next command reports as shown, given the newest frames the remote decoded.
    /// A source with a screen of its own (the console page) reports what it painted instead.
    fn shown(&mut self, decoded: Option<ShownFrame>) -> Option<ShownFrame> {
        decoded
    }
    /// The console page behind this source, if it is one (the viewer serves its socket).
    fn console(&self) -> Option<Arc<Console>> {
        None
    }
}

/// One segment of a scripted trajectory: the controls from `t_s` until the next segment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    /// Start time, s.
    pub t_s: f64,
    /// Deadman held.
    #[serde(default)]
    pub deadman: bool,
    /// Normalized twist.
    #[serde(default)]
    pub twist: [f64; 6],
    /// Guidewire, [−1, 1].
    #[serde(default)]
    pub guidewire: f64,
    /// Catheter, [−1, 1].
    #[serde(default)]
    pub catheter: f64,
    /// `"position"` (default) or `"null-space"`.
    #[serde(default)]
    pub mode: Option<String>,
}

/// A script file: segments, and whether it repeats.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Script {
    /// Repeat with this period, s (0: hold the last segment).
    #[serde(default)]
    pub repeat_s: f64,
    /// The segments, in time order.
    pub segments: Vec<Segment>,
}

/// The demo's default: release for 1 s (the re-arm), then sweep the magnet ±x and ±y, advance
/// and retract the guidewire, with a release between moves; repeating every 16 s.
pub const DEMO_SCRIPT: &str = r#"
repeat_s = 16.0
[[segments]]
t_s = 0.0
[[segments]]
t_s = 1.0
deadman = true
twist = [0.6, 0.0, 0.0, 0.0, 0.0, 0.0]
[[segments]]
t_s = 4.0
deadman = true
twist = [-0.6, 0.0, 0.0, 0.0, 0.0, 0.0]
guidewire = 0.5
[[segments]]
t_s = 7.0
[[segments]]
t_s = 8.0
deadman = true
twist = [0.0, 0.6, 0.0, 0.0, 0.0, 0.2]
[[segments]]
t_s = 11.0
deadman = true
twist = [0.0, -0.6, 0.0, 0.0, 0.0, -0.2]
guidewire = -0.5
[[segments]]
t_s = 14.0
"#;

/// A scripted trajectory.
pub struct ScriptInput {
    script: Script,
}

/// A problem with a script.
#[derive(Debug, thiserror::Error)]
#[error("script: {0}")]
pub struct ScriptError(pub String);

impl ScriptInput {
    /// Parse and check a script.
    pub fn from_toml(text: &str) -> Result<Self, ScriptError> {
        let script: Script = toml::from_str(text).map_err(|e| ScriptError(e.to_string()))?;
        if script.segments.is_empty() {
            return Err(ScriptError("no segments".into()));
        }
        let mut last = f64::NEG_INFINITY;
        for (i, s) in script.segments.iter().enumerate() {
            if !(s.t_s.is_finite() && s.t_s >= last) {
                return Err(ScriptError(format!(
                    "segments[{i}].t_s must be finite and non-decreasing"
                )));
            }
            last = s.t_s;
            let unit = |v: f64| v.is_finite() && v.abs() <= 1.0;
            if !(s.twist.iter().all(|v| unit(*v)) && unit(s.guidewire) && unit(s.catheter)) {
                return Err(ScriptError(format!(
                    "segments[{i}]: inputs must be within [-1, 1]"
                )));
            }
            match s.mode.as_deref() {
                None | Some("position") | Some("null-space") => {}
                Some(m) => {
                    return Err(ScriptError(format!(
                        "segments[{i}].mode: unknown mode {m:?}"
                    )))
                }
            }
        }
        if !(script.repeat_s.is_finite() && script.repeat_s >= 0.0) {
            return Err(ScriptError("repeat_s must be ≥ 0".into()));
        }
        Ok(Self { script })
    }

    /// Read a script file.
    pub fn load(path: &Path) -> Result<Self, ScriptError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ScriptError(format!("{}: {e}", path.display())))?;
        Self::from_toml(&text)
    }
}

impl InputSource for ScriptInput {
    fn sample(&mut self, since_start: Duration) -> OperatorInput {
        let mut t = since_start.as_secs_f64();
        if self.script.repeat_s > 0.0 {
            t %= self.script.repeat_s;
        }
        let seg = self
            .script
            .segments
            .iter()
            .rev()
            .find(|s| s.t_s <= t)
            .unwrap_or(&self.script.segments[0]);
        OperatorInput {
            deadman: seg.deadman,
            twist: seg.twist,
            guidewire: seg.guidewire,
            catheter: seg.catheter,
            mode: match seg.mode.as_deref() {
                Some("null-space") => ModeRequest::NullSpace,
                _ => ModeRequest::Position,
            },
        }
    }

    fn name(&self) -> &'static str {
        "script"
    }
}

/// Keyboard input from line-buffered stdin: each line sets the controls until the next
/// (`w/s` ±x, `a/d` ±y, `r/f` ±z, `q/e` ±yaw, `i/k` guidewire ±, `o/l` catheter ±, a space or
/// empty line releases, `n` toggles null-space mode). The deadman is held while a motion key is
/// active; an empty line releases it. Terminal raw mode is not used, so it works over SSH and in
/// tests with a pipe.
pub struct KeyboardInput;

impl KeyboardInput {
    /// Start reading stdin on a thread.
    pub fn spawn() -> LatestInput {
        let (input, shared) = LatestInput::new("keyboard");
        std::thread::spawn(move || {
            let mut line = String::new();
            let mut null_space = false;
            loop {
                line.clear();
                if std::io::stdin().read_line(&mut line).unwrap_or(0) == 0 {
                    break;
                }
                let mut input = OperatorInput::default();
                for c in line.trim().chars() {
                    let (axis, sign) = match c {
                        'w' => (0, 1.0),
                        's' => (0, -1.0),
                        'a' => (1, 1.0),
                        'd' => (1, -1.0),
                        'r' => (2, 1.0),
                        'f' => (2, -1.0),
                        'q' => (5, 1.0),
                        'e' => (5, -1.0),
                        'i' => (6, 1.0),
                        'k' => (6, -1.0),
                        'o' => (7, 1.0),
                        'l' => (7, -1.0),
                        'n' => {
                            null_space = !null_space;
                            continue;
                        }
                        _ => continue,
                    };
                    input.deadman = true;
                    match axis {
                        0..=5 => input.twist[axis] = 0.5 * sign,
                        6 => input.guidewire = 0.5 * sign,
                        _ => input.catheter = 0.5 * sign,
                    }
                }
                if null_space {
                    input.mode = ModeRequest::NullSpace;
                }
                if let Ok(mut s) = shared.lock() {
                    *s = input;
                }
            }
        });
        input
    }
}

/// The controls as a device's reader thread last set them (keyboard, gamepad).
pub struct LatestInput {
    name: &'static str,
    state: Arc<Mutex<OperatorInput>>,
}

impl LatestInput {
    /// A source named `name`, released, and the handle its reader thread sets.
    pub(crate) fn new(name: &'static str) -> (Self, Arc<Mutex<OperatorInput>>) {
        let state = Arc::new(Mutex::new(OperatorInput::default()));
        let shared = state.clone();
        (Self { name, state }, shared)
    }
}

impl InputSource for LatestInput {
    fn sample(&mut self, _since_start: Duration) -> OperatorInput {
        // A reader thread that panicked holding the lock leaves the controls released.
        self.state.lock().map(|s| *s).unwrap_or_default()
    }

    fn name(&self) -> &'static str {
        self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_script_parses_and_starts_released() {
        let mut s = ScriptInput::from_toml(DEMO_SCRIPT).unwrap();
        assert!(!s.sample(Duration::from_millis(500)).deadman);
        let moving = s.sample(Duration::from_secs(2));
        assert!(moving.deadman && moving.twist[0] > 0.0);
        assert!(!s.sample(Duration::from_millis(16_500)).deadman, "repeats");
    }

    #[test]
    fn bad_scripts_are_refused() {
        assert!(ScriptInput::from_toml("segments = []").is_err());
        assert!(
            ScriptInput::from_toml("[[segments]]\nt_s = 0.0\ntwist = [2.0, 0, 0, 0, 0, 0]\n")
                .is_err()
        );
        assert!(
            ScriptInput::from_toml("[[segments]]\nt_s = 1.0\n[[segments]]\nt_s = 0.5\n").is_err()
        );
        assert!(ScriptInput::from_toml("[[segments]]\nt_s = 0.0\nspeed = 1\n").is_err());
    }
}
