//! Gamepad / joystick input through gilrs (feature `gamepad`).
//!
//! Axes map to the 6-DOF twist and buttons to the deadman, the drives and the mode, as set in a
//! [`GamepadMapping`] (TOML, unknown fields refused). The default suits a two-stick pad: left
//! stick x/y, right stick z and yaw, the left shoulder is the deadman (held), D-pad up/down
//! advance/retract the guidewire, D-pad right/left the microcatheter, North toggles null-space
//! mode. Axes inside the dead zone read zero.

use std::time::Duration;

use gilrs::{Axis, Button, Gilrs};
use serde::Deserialize;

use gateway_core::protocol::remote_to_site::ModeRequest;

use crate::input::{LatestInput, OperatorInput};

/// One axis of the twist: which stick axis drives it, and its sign.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisMap {
    /// gilrs axis name: LeftStickX, LeftStickY, RightStickX, RightStickY, LeftZ, RightZ.
    pub axis: String,
    /// −1 to invert.
    #[serde(default = "one")]
    pub scale: f64,
}

fn one() -> f64 {
    1.0
}

/// The mapping from the pad to the operator's controls.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GamepadMapping {
    /// Twist axes vx vy vz wx wy wz (`None`: not mapped).
    pub twist: [Option<AxisMap>; 6],
    /// Deadman button (held).
    pub deadman: String,
    /// Guidewire advance / retract buttons.
    pub guidewire: [String; 2],
    /// Catheter advance / retract buttons.
    pub catheter: [String; 2],
    /// Button that toggles null-space mode.
    pub null_space_toggle: String,
    /// Dead zone on the axes, 0–1. Default 0.1.
    pub dead_zone: f64,
    /// Drive speed when a drive button is held, 0–1. Default 0.5.
    pub drive_level: f64,
}

impl Default for GamepadMapping {
    fn default() -> Self {
        let axis = |a: &str, scale: f64| {
            Some(AxisMap {
                axis: a.into(),
                scale,
            })
        };
        Self {
            twist: [
                axis("LeftStickY", 1.0),
                axis("LeftStickX", -1.0),
                axis("RightStickY", 1.0),
                None,
                None,
                axis("RightStickX", -1.0),
            ],
            deadman: "LeftTrigger".into(),
            guidewire: ["DPadUp".into(), "DPadDown".into()],
            catheter: ["DPadRight".into(), "DPadLeft".into()],
            null_space_toggle: "North".into(),
            dead_zone: 0.1,
            drive_level: 0.5,
        }
    }
}

fn axis_by_name(name: &str) -> Option<Axis> {
    Some(match name {
        "LeftStickX" => Axis::LeftStickX,
        "LeftStickY" => Axis::LeftStickY,
        "RightStickX" => Axis::RightStickX,
        "RightStickY" => Axis::RightStickY,
        "LeftZ" => Axis::LeftZ,
        "RightZ" => Axis::RightZ,
        _ => return None,
    })
}

fn button_by_name(name: &str) -> Option<Button> {
    Some(match name {
        "South" => Button::South,
        "East" => Button::East,
        "North" => Button::North,
        "West" => Button::West,
        "LeftTrigger" => Button::LeftTrigger,
        "LeftTrigger2" => Button::LeftTrigger2,
        "RightTrigger" => Button::RightTrigger,
        "RightTrigger2" => Button::RightTrigger2,
        "DPadUp" => Button::DPadUp,
        "DPadDown" => Button::DPadDown,
        "DPadLeft" => Button::DPadLeft,
        "DPadRight" => Button::DPadRight,
        "Select" => Button::Select,
        "Start" => Button::Start,
        _ => return None,
    })
}

#[derive(Debug)]
struct Resolved {
    twist: [Option<(Axis, f64)>; 6],
    deadman: Button,
    guidewire: [Button; 2],
    catheter: [Button; 2],
    toggle: Button,
    dead_zone: f64,
    level: f64,
}

impl GamepadMapping {
    fn resolve(&self) -> Result<Resolved, String> {
        let button = |n: &str| {
            button_by_name(n).ok_or_else(|| format!("gamepad mapping: unknown button {n:?}"))
        };
        let mut twist = [None; 6];
        for (i, m) in self.twist.iter().enumerate() {
            if let Some(m) = m {
                let a = axis_by_name(&m.axis)
                    .ok_or_else(|| format!("gamepad mapping: unknown axis {:?}", m.axis))?;
                if !(m.scale.is_finite() && m.scale.abs() <= 1.0) {
                    return Err(format!(
                        "gamepad mapping: twist[{i}].scale must be within [-1, 1]"
                    ));
                }
                twist[i] = Some((a, m.scale));
            }
        }
        if !(0.0..1.0).contains(&self.dead_zone) || !(0.0..=1.0).contains(&self.drive_level) {
            return Err("gamepad mapping: dead_zone in [0, 1), drive_level in [0, 1]".into());
        }
        Ok(Resolved {
            twist,
            deadman: button(&self.deadman)?,
            guidewire: [button(&self.guidewire[0])?, button(&self.guidewire[1])?],
            catheter: [button(&self.catheter[0])?, button(&self.catheter[1])?],
            toggle: button(&self.null_space_toggle)?,
            dead_zone: self.dead_zone,
            level: self.drive_level,
        })
    }
}

/// Gamepad input, polled on its own thread.
pub struct GamepadInput;

impl GamepadInput {
    /// Open the first gamepad; fails if gilrs cannot start or no pad is connected.
    pub fn spawn(mapping: &GamepadMapping) -> Result<LatestInput, String> {
        let m = mapping.resolve()?;
        let (source, shared) = LatestInput::new("gamepad");
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut gilrs = match Gilrs::new() {
                Ok(g) => g,
                Err(e) => {
                    let _ = ready_tx.send(Err(format!("gamepad: {e}")));
                    return;
                }
            };
            if gilrs.gamepads().next().is_none() {
                let _ = ready_tx.send(Err("gamepad: no gamepad connected".into()));
                return;
            }
            let _ = ready_tx.send(Ok(()));
            let mut null_space = false;
            loop {
                while let Some(ev) = gilrs.next_event() {
                    if let gilrs::EventType::ButtonPressed(b, _) = ev.event {
                        if b == m.toggle {
                            null_space = !null_space;
                        }
                    }
                }
                let Some((_, pad)) = gilrs.gamepads().next() else {
                    // Unplugged: release everything (the site stops on the released deadman).
                    if let Ok(mut s) = shared.lock() {
                        *s = OperatorInput::default();
                    }
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                };
                let mut input = OperatorInput {
                    deadman: pad.is_pressed(m.deadman),
                    mode: if null_space {
                        ModeRequest::NullSpace
                    } else {
                        ModeRequest::Position
                    },
                    ..Default::default()
                };
                for (i, a) in m.twist.iter().enumerate() {
                    if let Some((axis, scale)) = a {
                        let v = pad.value(*axis) as f64;
                        input.twist[i] = if v.abs() < m.dead_zone {
                            0.0
                        } else {
                            (v * scale).clamp(-1.0, 1.0)
                        };
                    }
                }
                let drive =
                    |fwd: Button, back: Button| match (pad.is_pressed(fwd), pad.is_pressed(back)) {
                        (true, false) => m.level,
                        (false, true) => -m.level,
                        _ => 0.0,
                    };
                input.guidewire = drive(m.guidewire[0], m.guidewire[1]);
                input.catheter = drive(m.catheter[0], m.catheter[1]);
                if let Ok(mut s) = shared.lock() {
                    *s = input;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        });
        ready_rx
            .recv_timeout(Duration::from_secs(2))
            .map_err(|_| "gamepad: no answer from gilrs".to_string())??;
        Ok(source)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_mapping_resolves_and_bad_names_are_refused() {
        assert!(GamepadMapping::default().resolve().is_ok());
        let bad = GamepadMapping {
            deadman: "Trigger9".into(),
            ..Default::default()
        };
        assert!(bad.resolve().unwrap_err().contains("Trigger9"));
        let parsed: GamepadMapping = toml::from_str("dead_zone = 0.2\n").unwrap();
        assert_eq!(parsed.dead_zone, 0.2);
        assert!(toml::from_str::<GamepadMapping>("deadzone = 0.2\n").is_err());
    }
}
