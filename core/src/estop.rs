//! The physical e-stop box's serial line protocol, and its fail-safe reading.
//!
//! The box sends one line at least every 50 ms: `OK` while the button is released, `ESTOP` while
//! it is pressed. The input reads as **pressed** while the last valid line was `ESTOP`, and also
//! when no valid line has arrived for the heartbeat timeout (cable cut, box unpowered, port
//! gone) or none has arrived yet. Any other text is not a heartbeat. The shell's driver
//! (`gateway_site::drivers::SerialEStop`) owns the port and the clock; this is the decision.

use std::time::Duration;

use crate::time::Time;

/// What one line says: `Some(true)` pressed, `Some(false)` released, `None` not a valid line.
pub fn parse_line(line: &str) -> Option<bool> {
    match line.trim() {
        "OK" => Some(false),
        "ESTOP" => Some(true),
        _ => None,
    }
}

/// Whether the input reads as pressed at `now`, given the time of the last valid line and what
/// it said.
pub fn reads_pressed(
    last_valid: Option<Time>,
    last_said_pressed: bool,
    now: Time,
    heartbeat_timeout: Duration,
) -> bool {
    match last_valid {
        None => true,
        Some(t) => last_said_pressed || now.saturating_since(t) > heartbeat_timeout,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_strictly() {
        assert_eq!(parse_line("OK\n"), Some(false));
        assert_eq!(parse_line(" ESTOP\r\n"), Some(true));
        for bad in ["", "ok", "O K", "ESTOP!", "OKESTOP", "\u{0}"] {
            assert_eq!(parse_line(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn the_reading_fails_safe_in_simulated_time() {
        let timeout = Duration::from_millis(200);
        let t = Time::from_millis;
        // Nothing yet: pressed.
        assert!(reads_pressed(None, false, t(0), timeout));
        // Released heartbeat: released up to the timeout, pressed one tick after it.
        assert!(!reads_pressed(Some(t(1000)), false, t(1000), timeout));
        assert!(!reads_pressed(Some(t(1000)), false, t(1200), timeout));
        assert!(reads_pressed(Some(t(1000)), false, t(1201), timeout));
        // Pressed line: pressed at once and after, whatever the time.
        assert!(reads_pressed(Some(t(1000)), true, t(1000), timeout));
        assert!(reads_pressed(Some(t(1000)), true, t(5000), timeout));
    }
}
