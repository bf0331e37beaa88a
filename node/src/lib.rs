//! Glue every convoy process shares: logging, opening a Zenoh session the way the
//! fleet expects (explicit endpoints, no multicast scouting), stopping on a signal,
//! decoding payloads into one inbox per process.
//!
//! # Layout
//!
//! - [`args`]: a command line after the arguments in `$CONVOY_ARGS` (compose services).
//! - [`telemetry`]: the one tracing initialisation (`RUST_LOG`, EnvFilter).
//! - [`bus`]: Zenoh session configuration and opening; publishers for the step path.
//! - [`pki`]: the run's certificate authority and one certificate per process (mutual TLS).
//! - [`acl`]: the run's access control: what each certificate may do on the bus.
//! - [`sign`]: signed beacons (`--sign-beacons`): a key per vehicle, checked by every
//!   receiver.
//! - [`paths`]: the cache folder of fetched models and the default memory store.
//! - [`shutdown`]: a flag raised by SIGINT / SIGTERM or by the process itself.
//! - [`stats`]: percentiles of measured latencies.
//! - [`inbox`]: decode samples in Zenoh's callback and queue typed events, counting
//!   what does not decode.
//! - [`retry`]: the worst case of a client that retries with exponential backoff.
//! - [`vanish`]: another process's liveliness token, watched: a flap waited out, a
//!   process gone for good told apart.

pub mod acl;
pub mod args;
pub mod bus;
pub mod inbox;
pub mod paths;
pub mod pki;
pub mod retry;
pub mod shutdown;
pub mod sign;
pub mod stats;
pub mod subscribe;
pub mod telemetry;
pub mod vanish;

pub use bus::{BusArgs, BusConfig, BusError};
pub use inbox::{Inbox, Malformed};
pub use shutdown::Shutdown;
