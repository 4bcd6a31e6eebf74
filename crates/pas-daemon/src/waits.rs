//! How a waiting command ends early: the daemon's shutdown, the end of its connection, or a
//! `stop` / `servo off` applied after it (from any connection).
//!
//! Stops are ordered by when the control thread applied them, not by when the server heard
//! back: the server publishes the order of application ([`Applied::seq`]) of the last stop
//! applied, and a wait ends only for a stop whose `seq` is larger than its own command's. A
//! move applied just after a stop from another connection is therefore not ended by that
//! stop, however the two replies race back to their sessions.

use crate::bridge::Applied;
use tokio::sync::watch;

/// Why a waiting command ended early.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Interrupt {
    /// The daemon is shutting down.
    Shutdown,
    /// The command's own connection closed.
    Closed,
    /// A `stop` or `servo off` was accepted (from any connection).
    Stopped,
}

/// What can end a waiting command early: the daemon's shutdown, the connection's end, and
/// every accepted `stop` / `servo off`.
#[derive(Clone)]
pub(crate) struct Waits {
    /// True once the daemon shuts down.
    pub shutdown: watch::Receiver<bool>,
    /// True once the connection's input ended.
    pub closed: watch::Receiver<bool>,
}

impl Waits {
    /// The guards of one command; arm before sending the command to the stage.
    pub(crate) fn arm(&self, stops: &watch::Sender<u64>) -> Armed {
        Armed {
            waits: self.clone(),
            stops: stops.subscribe(),
            after_seq: u64::MAX,
        }
    }
}

/// The guards of one waiting command, with its place in the order of application.
pub(crate) struct Armed {
    waits: Waits,
    /// The `seq` of the last stop applied.
    stops: watch::Receiver<u64>,
    /// The waiting command's `seq` (until it is accepted: none, nothing interrupts).
    after_seq: u64,
}

impl Armed {
    /// The command was accepted (as `applied`): only a `stop` applied after it interrupts it.
    pub(crate) fn accepted(&mut self, applied: &Applied) {
        self.after_seq = applied.seq;
    }

    /// Resolves when the wait must end.
    pub(crate) async fn interrupted(&mut self) -> Interrupt {
        let Armed {
            waits: Waits { shutdown, closed },
            stops,
            after_seq,
        } = self;
        let after = *after_seq;
        // A dropped sender never fires (the guard is released before any await).
        async fn became_true(rx: &mut watch::Receiver<bool>) {
            if rx.wait_for(|v| *v).await.is_err() {
                std::future::pending::<()>().await;
            }
        }
        async fn stopped_after(rx: &mut watch::Receiver<u64>, seq: u64) {
            if rx.wait_for(|last| *last > seq).await.is_err() {
                std::future::pending::<()>().await;
            }
        }
        tokio::select! {
            biased;
            _ = became_true(shutdown) => Interrupt::Shutdown,
            _ = became_true(closed) => Interrupt::Closed,
            _ = stopped_after(stops, after) => Interrupt::Stopped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn guards() -> (Waits, watch::Sender<bool>, watch::Sender<bool>) {
        let (shutdown_tx, shutdown) = watch::channel(false);
        let (closed_tx, closed) = watch::channel(false);
        (Waits { shutdown, closed }, shutdown_tx, closed_tx)
    }

    fn applied(seq: u64) -> Applied {
        Applied {
            t_s: 0.0,
            seq,
            accepted: crate::bridge::Accepted::Done,
        }
    }

    async fn ends_within(armed: &mut Armed, t: Duration) -> Option<Interrupt> {
        tokio::time::timeout(t, armed.interrupted()).await.ok()
    }

    #[tokio::test]
    async fn only_a_stop_applied_after_the_command_ends_its_wait() {
        let (waits, _s, _c) = guards();
        let stops = watch::Sender::new(0u64);
        let mut armed = waits.arm(&stops);
        armed.accepted(&applied(10));
        // A stop applied before the command (seq 9) whose news arrives late ends nothing.
        stops.send_modify(|l| *l = 9);
        assert_eq!(
            ends_within(&mut armed, Duration::from_millis(50)).await,
            None
        );
        // One applied after it does, even if it was published before the wait began.
        stops.send_modify(|l| *l = 11);
        assert_eq!(
            ends_within(&mut armed, Duration::from_secs(5)).await,
            Some(Interrupt::Stopped)
        );
        let mut late = waits.arm(&stops);
        late.accepted(&applied(10));
        assert_eq!(
            ends_within(&mut late, Duration::from_secs(5)).await,
            Some(Interrupt::Stopped)
        );
    }

    #[tokio::test]
    async fn shutdown_and_disconnect_end_a_wait() {
        let (waits, shutdown, closed) = guards();
        let stops = watch::Sender::new(0u64);
        let mut armed = waits.arm(&stops);
        armed.accepted(&applied(1));
        closed.send_replace(true);
        assert_eq!(
            ends_within(&mut armed, Duration::from_secs(5)).await,
            Some(Interrupt::Closed)
        );
        shutdown.send_replace(true);
        assert_eq!(
            ends_within(&mut armed, Duration::from_secs(5)).await,
            Some(Interrupt::Shutdown)
        );
    }
}
