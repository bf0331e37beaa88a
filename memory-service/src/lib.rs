//! The shared memory service (SPEC §6): every vehicle learns from the successes of the
//! others. Four pools (avoid, join, leave, escort) of experiences, each found again by
//! the cosine similarity of its scene description's embedding.
//!
//! # Layout
//!
//! - [`store`]: the durable store (redb): schema version, the embedder it was built
//!   with, the pools, exact top-k search over an in-memory mirror of the embeddings.
//! - [`embed`]: the embedders (all-MiniLM-L6-v2 in-process, an OpenAI-compatible
//!   endpoint).
//! - [`service`]: the `convoy-memory` process's loop: queryables for retrieve, add and
//!   count, a liveliness token.
//! - the client the agents and the coordinator use is its own crate,
//!   `convoy-memory-client`, so that they link neither the store nor the embedder.
//! - [`bench`]: `convoy-memory bench` (`convoy bench memory`).
//! - [`jsonl`]: export and import of a store as JSON lines, every line validated.

pub mod bench;
pub mod embed;
pub mod jsonl;
pub mod service;
pub mod store;

pub use embed::{EmbedError, Embedder};
pub use store::{Added, EmbedderInfo, Hit, Store, StoreError};
