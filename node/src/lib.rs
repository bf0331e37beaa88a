//! Glue every convoy process shares: logging, opening a Zenoh session the way the
//! fleet expects (explicit endpoints, no multicast scouting), stopping on a signal,
//! and decoding payloads into one inbox per process.
//!
//! # Layout
//!
//! - [`telemetry`]: the one tracing initialisation (`RUST_LOG`, EnvFilter).
//! - [`bus`]: Zenoh session configuration and opening; publishers for the step path.
//! - [`shutdown`]: a flag raised by SIGINT / SIGTERM or by the process itself.
//! - [`inbox`]: decode samples in Zenoh's callback and queue typed events, counting
//!   what does not decode.

pub mod bus;
pub mod inbox;
pub mod shutdown;
pub mod telemetry;

pub use bus::{BusConfig, BusError};
pub use inbox::{Inbox, Malformed};
pub use shutdown::Shutdown;
