//! The on-site override panel, in the terminal: one key per line on stdin.
//!
//! `e` e-stop · `r` reset e-stop · `a` arm · `h` hold · `l` take local control ·
//! `g` grant / hand back to the remote · `v` revoke the remote · `c` clear fault ·
//! `x` pause / resume x-ray · `q` quit
//!
//! The page for a touch screen is [`web`] (issue #15); the physical e-stop is a driver input,
//! `drivers::EStopInput`. Neither replaces the other: the page is never the only way to stop.

pub mod web;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::Arc;

use gateway_core::supervisor::StaffAction;

/// The panel's help line.
pub const HELP: &str =
    "staff panel: e e-stop | r reset | a arm | h hold | l take local | g grant/hand back | v revoke | c clear fault | x pause/resume x-ray | q quit";

/// Map one key to an action (`None` for quit or unknown keys).
pub fn action_for(key: char) -> Option<StaffAction> {
    Some(match key {
        'e' => StaffAction::EStop,
        'r' => StaffAction::ResetEStop,
        'a' => StaffAction::Arm,
        'h' => StaffAction::Hold,
        'l' => StaffAction::TakeLocal,
        'g' => StaffAction::GrantRemote,
        'v' => StaffAction::RevokeRemote,
        'c' => StaffAction::ClearFault,
        _ => return None,
    })
}

/// Read stdin on a thread; `x` toggles `xray_on`; `q` (or end of input, if `quit_on_eof`) sets
/// `shutdown`.
pub fn spawn(
    tx: SyncSender<StaffAction>,
    xray_on: Arc<AtomicBool>,
    shutdown: Arc<AtomicBool>,
    quit_on_eof: bool,
) {
    std::thread::spawn(move || {
        let mut line = String::new();
        loop {
            line.clear();
            match std::io::stdin().read_line(&mut line) {
                Ok(0) | Err(_) => {
                    if quit_on_eof {
                        shutdown.store(true, Ordering::Relaxed);
                    }
                    return;
                }
                Ok(_) => {}
            }
            for key in line.trim().chars() {
                if key == 'q' {
                    shutdown.store(true, Ordering::Relaxed);
                    return;
                }
                if key == 'x' {
                    let on = !xray_on.fetch_xor(true, Ordering::Relaxed);
                    eprintln!("site: x-ray {}", if on { "resumed" } else { "PAUSED" });
                    continue;
                }
                match action_for(key) {
                    Some(a) => {
                        let _ = tx.try_send(a);
                    }
                    None => eprintln!("{HELP}"),
                }
            }
        }
    });
}
