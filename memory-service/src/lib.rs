//! The shared memory service (SPEC §6): every vehicle learns from the successes of the
//! others. Four pools (avoid, join, leave, escort) of experiences, each found again by
//! the cosine similarity of its scene description's embedding.
//!
//! # Layout
//!
//! - [`store`]: the durable store (redb): schema version, the embedder it was built
//!   with, the pools, exact top-k search over an in-memory mirror of the embeddings.

pub mod store;

pub use store::{Added, EmbedderInfo, Hit, Pool, Store, StoreError};
