//! The shutdown signal the entry points take: an `AtomicBool` set on Ctrl-C (mini-redis hands
//! its server a shutdown future the same way; the loops here are threads, so a flag).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Set `shutdown` when Ctrl-C arrives (both gateways' binaries and the demo use this).
pub fn stop_on_ctrl_c(shutdown: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            rt.block_on(async {
                let _ = tokio::signal::ctrl_c().await;
            });
            shutdown.store(true, Ordering::Relaxed);
        }
    });
}
