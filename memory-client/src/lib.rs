//! The shared memory's contracts for the processes that use it but do not hold it: the
//! agents (retrieve), the coordinator (add, count, waiting for the service). Needs only
//! `proto` and Zenoh, so that no vehicle links the store or the embedder.
//!
//! # Layout
//!
//! - [`client`]: [`MemoryClient`], one blocking, time-bounded Zenoh query per call.
//! - [`embedder`]: the embedder flags, handed on to `convoy-memory`.

pub mod client;
pub mod embedder;

pub use client::{ClientError, MemoryClient};
pub use embedder::{EmbedderArgs, EmbedderKind};
