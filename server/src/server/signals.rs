//! SIGINT and SIGTERM stop the server within a second, whatever it is doing.
//!
//! The signals are blocked in every thread and taken by one thread of their own (`sigwait`), so
//! nothing runs in a signal handler. On a signal it raises the stop flag, which the serving loop
//! checks between requests and at least every 100 ms; if the loop has not finished 800 ms later
//! (a long request is running), the thread removes the ipc socket file and ends the process
//! itself.

use anyhow::{bail, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How long a stop waits for the loop before ending the process.
pub(crate) const GRACE: Duration = Duration::from_millis(800);

pub(crate) struct Stop {
    requested: Arc<AtomicBool>,
    finished: Arc<AtomicBool>,
}

fn blocked_set() -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset initialise and fill the set they are given.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        set
    }
}

impl Stop {
    /// Blocks SIGINT and SIGTERM in this thread (and so in every thread it starts later) and
    /// starts the thread that waits for them. `ipc_path` is removed on a forced exit.
    pub(crate) fn install(ipc_path: Option<String>) -> Result<Self> {
        let set = blocked_set();
        // SAFETY: a valid, initialised set; the old mask is not wanted.
        if unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) } != 0 {
            bail!("blocking SIGINT and SIGTERM failed");
        }
        let requested = Arc::new(AtomicBool::new(false));
        let finished = Arc::new(AtomicBool::new(false));
        let (r, f) = (requested.clone(), finished.clone());
        std::thread::Builder::new().name("signals".into()).spawn(move || {
            let mut sig: libc::c_int = 0;
            // SAFETY: `set` is initialised; sigwait writes the signal number into `sig`.
            while unsafe { libc::sigwait(&set, &mut sig) } != 0 {}
            tracing::info!(signal = sig, "stop requested");
            r.store(true, Ordering::SeqCst);
            let t0 = std::time::Instant::now();
            while t0.elapsed() < GRACE {
                if f.load(Ordering::SeqCst) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if f.load(Ordering::SeqCst) {
                return;
            }
            eprintln!("junction serve: a request was still running {GRACE:?} after the signal; stopping now");
            if let Some(p) = &ipc_path {
                let _ = std::fs::remove_file(p);
            }
            // SAFETY: ends the process at once, without running destructors another thread
            // may be using.
            unsafe { libc::_exit(0) };
        })?;
        Ok(Self { requested, finished })
    }

    pub(crate) fn requested(&self) -> bool {
        self.requested.load(Ordering::Relaxed)
    }

    /// The loop has finished: the signal thread lets the process end normally.
    pub(crate) fn finished(&self) {
        self.finished.store(true, Ordering::SeqCst);
    }
}
