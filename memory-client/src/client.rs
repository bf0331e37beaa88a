//! The memory's client: one blocking Zenoh query per call, bounded in time. Used by the
//! agents (retrieve), the coordinator (add, count, waiting for the service) and the
//! benchmark. Whatever the service answers is decoded and checked; an answer that does
//! not decode is an error, never a panic.

use convoy_proto::{
    caps, decode_within, encode, keys, AddReply, AddRequest, MemoryCounts, MemoryReply,
    RetrieveRequest, Retrieved, RunId,
};
use serde::de::DeserializeOwned;
use std::time::{Duration, Instant};
use zenoh::{Session, Wait};

/// Why a call got no usable answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClientError {
    /// Nothing answers on the memory's keys.
    #[error("no memory service answered")]
    Down,
    #[error("no answer from the memory within {0:?}")]
    Timeout(Duration),
    /// The service answered with an error.
    #[error("the memory refused: {0}")]
    Refused(String),
    #[error("malformed answer from the memory: {0}")]
    Malformed(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl ClientError {
    /// A short reason for decision logs.
    pub fn reason(&self) -> String {
        match self {
            ClientError::Down => "memory down".to_owned(),
            ClientError::Timeout(d) => format!("memory timeout after {} ms", d.as_millis()),
            ClientError::Refused(why) => format!("memory refused: {why}"),
            ClientError::Malformed(_) => "malformed memory answer".to_owned(),
            ClientError::Zenoh(_) => "zenoh error".to_owned(),
        }
    }
}

/// A client of one run's memory service.
#[derive(Debug, Clone)]
pub struct MemoryClient {
    session: Session,
    run: RunId,
    timeout: Duration,
}

impl MemoryClient {
    /// Queries through `session`, each bounded by `timeout`.
    pub fn new(session: Session, run: RunId, timeout: Duration) -> Self {
        Self {
            session,
            run,
            timeout,
        }
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The `k` nearest experiences of the request's task. The request's `wait_ms` is
    /// set to this client's timeout.
    pub fn retrieve(&self, r: &RetrieveRequest) -> Result<Retrieved, ClientError> {
        let r = RetrieveRequest {
            wait_ms: u32::try_from(self.timeout.as_millis()).unwrap_or(u32::MAX),
            ..r.clone()
        };
        self.query(keys::memory_retrieve(&self.run), encode(&r), self.timeout)
    }

    /// Adds a batch; answered once it is on disk. Bounded by `timeout` (embedding a
    /// large batch takes a while: give it time).
    pub fn add(&self, r: &AddRequest, timeout: Duration) -> Result<AddReply, ClientError> {
        self.query(keys::memory_add(&self.run), encode(r), timeout)
    }

    /// Experiences per pool.
    pub fn count(&self) -> Result<MemoryCounts, ClientError> {
        self.query(keys::memory_count(&self.run), encode(&()), self.timeout)
    }

    /// Whether the service's liveliness token is there, asked for up to `timeout`.
    pub fn alive(&self, timeout: Duration) -> bool {
        let Ok(replies) = self
            .session
            .liveliness()
            .get(keys::memory_alive(&self.run))
            .timeout(timeout)
            .wait()
        else {
            return false;
        };
        while let Ok(reply) = replies.recv() {
            if reply.result().is_ok() {
                return true;
            }
        }
        false
    }

    /// Waits up to `timeout` for the service to answer a count.
    pub fn wait_ready(&self, timeout: Duration) -> Result<MemoryCounts, ClientError> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.count() {
                Ok(c) => return Ok(c),
                Err(e @ (ClientError::Refused(_) | ClientError::Malformed(_))) => return Err(e),
                Err(e) if Instant::now() >= deadline => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(100)),
            }
        }
    }

    fn query<T: DeserializeOwned>(
        &self,
        key: String,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<T, ClientError> {
        let started = Instant::now();
        let replies = self
            .session
            .get(key)
            .payload(payload)
            .timeout(timeout)
            .wait()
            .map_err(|e| ClientError::Zenoh(e.to_string()))?;
        let Ok(reply) = replies.recv() else {
            return Err(if started.elapsed() >= timeout {
                ClientError::Timeout(timeout)
            } else {
                ClientError::Down
            });
        };
        let sample = reply
            .result()
            .map_err(|e| reply_error(&e.payload().to_bytes(), timeout))?;
        let answer: MemoryReply<T> = decode_within(&sample.payload().to_bytes(), caps::MEMORY)
            .map_err(|e| ClientError::Malformed(e.to_string()))?;
        answer.map_err(ClientError::Refused)
    }
}

/// What an error reply means. Zenoh answers a query that outlasted its timeout (the
/// querier's own, or a router's on the way) with the error "Timeout": that is a
/// timeout, which a wait for the service retries, not a refusal. The service itself
/// never replies with an error (its refusals are answers, [`MemoryReply`]).
fn reply_error(payload: &[u8], timeout: Duration) -> ClientError {
    let text = String::from_utf8_lossy(payload);
    if text == "Timeout" {
        ClientError::Timeout(timeout)
    } else {
        ClientError::Refused(text.into_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenohs_timeout_reply_is_a_timeout_not_a_refusal() {
        let t = Duration::from_secs(2);
        assert_eq!(reply_error(b"Timeout", t), ClientError::Timeout(t));
        assert_eq!(
            reply_error(b"Timeout", t).reason(),
            "memory timeout after 2000 ms"
        );
        assert_eq!(
            reply_error(b"no such pool", t),
            ClientError::Refused("no such pool".into())
        );
    }
}
