//! Thread priorities: the real-time loops (site control, harness relay, remote command loop) at
//! SCHED_FIFO, zenoh's runtime threads just below them, the heavy background work (rendering,
//! coding, recording) at nice 10.
//!
//! Why each level, measured on the 2-core VM (docs/fluoroscopy.md): a normal-priority site loop
//! started the TTL stop up to 30 ms late; a relay thread that inherited SCHED_FIFO from a
//! real-time parent rendered above zenoh and took the control path's p99 from 4 to 20 ms.

use std::time::{Duration, Instant};

/// Lower the calling thread to the normal policy at nice 10: the fluoroscopy threads (render,
/// encode, decode) and the recorders use what CPU is left, and on a loaded 2-core machine
/// normal threads come first (zenoh's runtime threads are above them all: [`ZenohPriority`]). Seen without it: command gaps
/// past the 100 ms TTL with biplane 1024² video running. The policy is set explicitly because a
/// nice value means nothing to a thread that inherited SCHED_FIFO (that happened: a relay
/// thread spawned by a real-time thread rendered at FIFO 40 and took the control path's p99 from
/// 4 to 20 ms). Returns whether it worked.
pub fn set_background_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscalls on the calling thread with a valid parameter struct (on Linux
        // the nice value is per thread).
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0
                && libc::setpriority(libc::PRIO_PROCESS, tid, 10) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Give zenoh's runtime threads (`rx-*`, `tx-*`, `net-*`, `acc-*`, `app-*`: they carry control,
/// state and probes, and nothing else since frames have a link of their own) SCHED_FIFO at
/// `priority`, so that on a loaded machine the fluoroscopy and recording threads never delay a
/// command on its way in or out. Zenoh starts workers lazily: call it again after the session
/// is up. Returns how many threads were raised. Needs CAP_SYS_NICE.
pub fn raise_zenoh_threads(priority: i32) -> usize {
    #[cfg(target_os = "linux")]
    {
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return 0;
        };
        let mut raised = 0;
        for task in tasks.flatten() {
            let Ok(name) = std::fs::read_to_string(task.path().join("comm")) else {
                continue;
            };
            let is_zenoh = name.trim().split_once('-').is_some_and(|(pool, n)| {
                matches!(pool, "rx" | "tx" | "net" | "acc" | "app")
                    && !n.is_empty()
                    && n.bytes().all(|b| b.is_ascii_digit())
            });
            let Some(tid) = task
                .file_name()
                .to_str()
                .and_then(|t| t.parse::<i32>().ok())
            else {
                continue;
            };
            if !is_zenoh {
                continue;
            }
            let param = libc::sched_param {
                sched_priority: priority,
            };
            // SAFETY: plain syscall on a thread of this process, with a valid parameter struct.
            let ok = unsafe {
                libc::sched_setscheduler(tid, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param)
                    == 0
            };
            raised += usize::from(ok);
        }
        raised
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        0
    }
}

/// SCHED_FIFO priority for zenoh's runtime threads: below the site's loop (50), the harness
/// relay (45) and the remote's command loop (40), above every normal thread.
pub const ZENOH_PRIORITY: i32 = 30;

/// Keeps zenoh's runtime threads real-time ([`raise_zenoh_threads`]), looking again every
/// second for workers zenoh started since.
pub struct ZenohPriority {
    priority: i32,
    enabled: bool,
    next: Instant,
    /// zenoh threads at real-time priority at the last look.
    pub raised: usize,
}

impl ZenohPriority {
    /// `enabled`: only when the calling loop got real-time priority itself (the same
    /// capability).
    pub fn new(priority: i32, enabled: bool) -> Self {
        Self {
            priority,
            enabled,
            next: Instant::now(),
            raised: 0,
        }
    }

    /// Look again if a second has passed.
    pub fn poll(&mut self, now: Instant) {
        if self.enabled && now >= self.next {
            self.raised = raise_zenoh_threads(self.priority);
            self.next = now + Duration::from_secs(1);
        }
    }
}

/// Restores the normal policy on drop if real-time was obtained.
pub struct RealtimeGuard(pub bool);

impl Drop for RealtimeGuard {
    fn drop(&mut self) {
        if self.0 {
            set_normal_priority();
        }
    }
}

/// Put the calling thread back to the normal policy (after [`set_realtime_priority`]), so a
/// caller that ran a gateway on its own thread is not left real-time.
pub fn set_normal_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscall on the current thread with a valid parameter struct.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Ask for SCHED_FIFO at `priority` for the calling thread, so a loaded machine does not delay
/// it behind normal threads (the site's loop uses 50, the harness relay 45, the remote's command
/// loop 40; a 103 ms gap in the command stream was seen on this 2-core VM, cause not
/// established). With `SCHED_RESET_ON_FORK`: a thread this one creates afterwards (zenoh starts
/// runtime workers lazily, from whichever thread first needs one) starts at the normal policy
/// instead of inheriting real-time. Needs CAP_SYS_NICE; returns whether it worked.
pub fn set_realtime_priority(priority: i32) -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: plain syscall on the current thread with a valid parameter struct.
        unsafe {
            libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        false
    }
}
