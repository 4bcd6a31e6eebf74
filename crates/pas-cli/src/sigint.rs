//! Ctrl-C (SIGINT) as a flag: long-running commands (`train`, `watch`, `track`, `calibrate`)
//! poll [`interrupted`] between bounded reads and finish cleanly instead of dying
//! mid-protocol.
//!
//! The handler is `signal-hook`'s flag handler: it only stores to an atomic
//! (async-signal-safe) and stays installed, so a second Ctrl-C does not kill the process
//! mid-cleanup; the cleanup paths themselves are bounded in time.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// The flag, registered with the handler on first [`install`].
static INTERRUPTED: OnceLock<Option<Arc<AtomicBool>>> = OnceLock::new();

/// Installs the SIGINT handler (idempotent). Returns false if the OS refused it.
pub fn install() -> bool {
    INTERRUPTED
        .get_or_init(|| {
            let flag = Arc::new(AtomicBool::new(false));
            signal_hook::flag::register(signal_hook::consts::SIGINT, flag.clone())
                .ok()
                .map(|_| flag)
        })
        .is_some()
}

/// Whether Ctrl-C was pressed since the handler was installed.
pub fn interrupted() -> bool {
    INTERRUPTED
        .get()
        .and_then(Option::as_ref)
        .is_some_and(|f| f.load(Ordering::SeqCst))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigint_sets_the_flag() {
        assert!(install());
        signal_hook::low_level::raise(signal_hook::consts::SIGINT).unwrap();
        assert!(interrupted());
    }
}
