//! Our own blocking TraCI client for SUMO (no tokio, std::net only).
//!
//! The wire format is described in `shared/docs/TRACI.md`, checked byte for byte against
//! SUMO 1.28 (TraCI API 22). Every length and count from the peer is bounds-checked: a
//! malformed or hostile reply is an error value carrying the offending detail, never a
//! panic, and every socket read has a timeout, so a silent peer cannot hang the caller.
//!
//! # Layout
//!
//! - [`constants`]: command, domain, variable and type ids, `INVALID_DOUBLE` / `INVALID_INT`.
//! - [`value`]: [`Value`], the typed values TraCI exchanges, with typed accessors.
//! - [`codec`]: the pure byte layer. [`Writer`] appends big-endian values and commands
//!   (short or extended header) into a reusable buffer; [`Reader`] reads them back from a
//!   `&[u8]` with every read bounds-checked; message framing and status parsing.
//! - [`subscription`]: [`SubscriptionResult`], the variable and context blocks of
//!   subscribe and step replies, and their parsing.
//! - [`client`]: [`Client`], one TCP connection to SUMO: version, stepping (including
//!   [`Client::step_with`], which batches moveToXY commands and the step into one
//!   message), getters, setters, subscriptions, `load`, `close`.
//! - [`process`]: [`SumoProcess`], which spawns the SUMO binary, captures its stderr,
//!   poll-connects and kills it on drop.

pub mod client;
pub mod codec;
pub mod constants;
pub mod process;
pub mod subscription;
pub mod value;

pub use client::{Client, MoveToXY, DEFAULT_TIMEOUT};
pub use codec::{encode_message, read_message, Reader, Status, Writer, MAX_MESSAGE_LEN};
pub use process::{free_port, SumoProcess};
pub use subscription::{
    parse_step_results, ContextObject, ContextResult, SubscriptionResult, VarResult,
};
pub use value::{Color, Value};

/// Everything that can go wrong talking to SUMO.
#[derive(Debug, thiserror::Error)]
pub enum TraciError {
    /// An I/O error, with what we were doing when it happened.
    #[error("{context}: {source}")]
    Io {
        /// What we were doing, e.g. "connecting to 127.0.0.1:4001".
        context: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The input ended before a value or message was complete.
    #[error("truncated TraCI data: needed {needed} bytes, {available} available")]
    Truncated {
        /// Bytes the value or message needed.
        needed: usize,
        /// Bytes that were there.
        available: usize,
    },
    /// A length or count that is negative or larger than allowed or available.
    #[error("TraCI length {len} out of range (maximum {max})")]
    Oversized {
        /// The length or count as received.
        len: i64,
        /// The largest acceptable value at that point.
        max: usize,
    },
    /// Bytes that do not follow the protocol (unknown type id, wrong response id, ...).
    #[error("malformed TraCI data: {0}")]
    Malformed(String),
    /// SUMO answered a command with a non-OK status (0x01 not implemented, 0xFF error).
    #[error("SUMO rejected command 0x{command:02x}{}: status 0x{code:02x}: {description}",
        if object.is_empty() { String::new() } else { format!(" for {object:?}") })]
    Status {
        /// The command id the status answers.
        command: u8,
        /// 0x01 not implemented, 0xFF error.
        code: u8,
        /// SUMO's description.
        description: String,
        /// The object id the command was about ("" when none).
        object: String,
    },
    /// The peer closed (or reset) the connection.
    #[error("SUMO closed the TraCI connection")]
    Closed,
    /// A read or write did not complete within the socket timeout.
    #[error("timed out waiting for SUMO")]
    Timeout,
    /// The connection is out of sync after an earlier transport error and must be dropped.
    #[error("TraCI connection unusable after an earlier error: {cause}")]
    Unusable {
        /// The earlier error.
        cause: String,
    },
    /// The SUMO process exited (while we waited for it to listen, or later).
    #[error("SUMO exited ({status}); stderr tail:\n{stderr_tail}")]
    SumoExited {
        /// The exit status as printed by std.
        status: String,
        /// The last lines SUMO wrote to stderr.
        stderr_tail: String,
    },
}

impl TraciError {
    /// An [`TraciError::Io`] with context.
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        TraciError::Io {
            context: context.into(),
            source,
        }
    }

    /// True for errors after which the byte stream can no longer be trusted
    /// (everything except a non-OK [`TraciError::Status`]).
    pub fn is_fatal(&self) -> bool {
        !matches!(self, TraciError::Status { .. })
    }
}

/// Result alias for this module.
pub type Result<T> = std::result::Result<T, TraciError>;
