//! Glue every convoy process shares: logging, opening a Zenoh session the way the
//! fleet expects (explicit endpoints, no multicast scouting), stopping on a signal,
//! decoding payloads into one inbox per process, and the HTTP transport of the
//! OpenAI-compatible clients.
//!
//! # Layout
//!
//! - [`telemetry`]: the one tracing initialisation (`RUST_LOG`, EnvFilter).
//! - [`bus`]: Zenoh session configuration and opening; publishers for the step path.
//! - [`paths`]: the cache folder of fetched models and the default memory store.
//! - [`shutdown`]: a flag raised by SIGINT / SIGTERM or by the process itself.
//! - [`inbox`]: decode samples in Zenoh's callback and queue typed events, counting
//!   what does not decode.
//! - [`http`]: [`http::JsonEndpoint`], a blocking JSON-over-HTTP client with a size cap,
//!   a per-request deadline and retries (the chat model's and the embedder's transport).

pub mod bus;
pub mod http;
pub mod inbox;
pub mod paths;
pub mod shutdown;
pub mod telemetry;

pub use bus::{BusConfig, BusError};
pub use inbox::{Inbox, Malformed};
pub use shutdown::Shutdown;
