//! One queue of typed events per process. Zenoh callbacks decode their payload and push
//! an event; a payload that does not decode is dropped, counted and logged once in a
//! while, never a panic. The process's loop blocks on [`Inbox::recv_deadline`].

use std::sync::{
    atomic::{AtomicU64, Ordering},
    mpsc, Arc,
};
use std::time::Instant;

/// Counter of payloads that did not decode, shared by every callback of a process.
#[derive(Debug, Clone, Default)]
pub struct Malformed(Arc<AtomicU64>);

impl Malformed {
    /// Counts one bad payload on `key`; logs the first and then every 100th.
    pub fn count(&self, key: &str, error: &dyn std::fmt::Display) {
        let n = self.0.fetch_add(1, Ordering::Relaxed) + 1;
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!(key, %error, dropped = n, "dropped a malformed payload");
        }
    }

    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// The receiving end of a process's events.
#[derive(Debug)]
pub struct Inbox<E> {
    rx: mpsc::Receiver<E>,
    tx: mpsc::Sender<E>,
}

impl<E: Send + 'static> Inbox<E> {
    pub fn new() -> Self {
        let (tx, rx) = mpsc::channel();
        Self { rx, tx }
    }

    /// A sender for callbacks.
    pub fn sender(&self) -> mpsc::Sender<E> {
        self.tx.clone()
    }

    /// The next event, or `None` once `deadline` has passed.
    pub fn recv_deadline(&self, deadline: Instant) -> Option<E> {
        let timeout = deadline.saturating_duration_since(Instant::now());
        self.rx.recv_timeout(timeout).ok()
    }

    /// An event if one is queued.
    pub fn try_recv(&self) -> Option<E> {
        self.rx.try_recv().ok()
    }
}

impl<E: Send + 'static> Default for Inbox<E> {
    fn default() -> Self {
        Self::new()
    }
}
