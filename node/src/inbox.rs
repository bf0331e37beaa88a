//! One queue of typed events per process. Zenoh callbacks decode their payload and push
//! an event; a payload that does not decode is dropped, counted and logged once in a
//! while, never a panic. The process's loop blocks on [`Inbox::recv_deadline`].

use std::sync::{
    atomic::{AtomicU64, Ordering},
    mpsc, Arc,
};
use std::time::Instant;

/// Why a message was dropped before use ([`convoy_proto::MalformedCounts`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Why {
    TooLarge,
    Undecodable,
    WrongSender,
    BadSignature,
}

impl Why {
    fn as_str(self) -> &'static str {
        match self {
            Why::TooLarge => "too_large",
            Why::Undecodable => "undecodable",
            Why::WrongSender => "wrong_sender",
            Why::BadSignature => "bad_signature",
        }
    }
}

/// Counter of payloads dropped before use, by reason, shared by every callback of a
/// process.
#[derive(Debug, Clone, Default)]
pub struct Malformed(Arc<[AtomicU64; 4]>);

impl Malformed {
    /// Counts one payload on `key` that did not decode.
    pub fn count(&self, key: &str, error: &dyn std::fmt::Display) {
        self.refuse(Why::Undecodable, key, error);
    }

    /// Counts one payload on `key` dropped for `why`; logs the first of each reason,
    /// then every 100th.
    pub fn refuse(&self, why: Why, key: &str, detail: &dyn std::fmt::Display) {
        let n = self.0[why as usize].fetch_add(1, Ordering::Relaxed) + 1;
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!(key, reason = why.as_str(), %detail, dropped = n, "dropped a message");
        }
    }

    /// Every payload dropped so far.
    pub fn get(&self) -> u64 {
        self.counts().total()
    }

    /// Those, by reason.
    pub fn counts(&self) -> convoy_proto::MalformedCounts {
        let n = |w: Why| self.0[w as usize].load(Ordering::Relaxed);
        convoy_proto::MalformedCounts {
            too_large: n(Why::TooLarge),
            undecodable: n(Why::Undecodable),
            wrong_sender: n(Why::WrongSender),
            bad_signature: n(Why::BadSignature),
        }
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
