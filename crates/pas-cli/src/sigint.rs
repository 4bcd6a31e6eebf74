//! Ctrl-C (SIGINT) as a flag: long-running commands (`train`, `watch`) poll
//! [`interrupted`] between bounded reads and finish cleanly instead of dying mid-protocol.
//!
//! The handler only stores to an atomic (async-signal-safe). Installed with `sigaction`
//! without `SA_RESETHAND`, so a second Ctrl-C does not kill the process mid-cleanup; the
//! cleanup paths themselves are bounded in time.

use std::sync::atomic::{AtomicBool, Ordering};

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_signal: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Installs the SIGINT handler (idempotent). Returns false if the OS refused it.
pub fn install() -> bool {
    // SAFETY: `sigaction` with a zeroed struct, an empty mask and a handler that only
    // stores to an atomic is the documented way to install an async-signal-safe handler.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_sigint as extern "C" fn(libc::c_int) as libc::sighandler_t;
        action.sa_flags = libc::SA_RESTART;
        libc::sigemptyset(&mut action.sa_mask);
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut()) == 0
    }
}

/// Whether Ctrl-C was pressed since the handler was installed.
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigint_sets_the_flag() {
        assert!(install());
        // SAFETY: raising a signal whose handler only sets an atomic.
        unsafe {
            libc::raise(libc::SIGINT);
        }
        assert!(interrupted());
    }
}
