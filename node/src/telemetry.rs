//! One tracing initialisation for every binary.

use tracing_subscriber::{fmt, EnvFilter};

/// Logs to standard error, filtered by `RUST_LOG` (default: `info` for convoy crates,
/// `warn` for the rest), in colour only on a terminal (log files and container logs are
/// plain text). Safe to call more than once.
pub fn init(process: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        EnvFilter::new("warn,convoy=info,convoy_agent=info,convoy_sumo_bridge=info,convoy_coordinator=info,convoy_node=info")
    });
    let _ = fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
    tracing::debug!(process, "tracing initialised");
}
