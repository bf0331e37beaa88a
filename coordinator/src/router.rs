//! `convoy router`: a Zenoh router session (Zenoh's own routing, no relay of ours), the
//! hub of the compose fleet: every process there is a client of a router, and routers
//! link to each other (`--connect`) to join fleets on other networks or hosts.

use anyhow::{Context, Result};
use convoy_node::{BusArgs, Shutdown};
use std::time::Duration;

/// The router's flags.
#[derive(Debug, Clone, clap::Args)]
pub struct RouterArgs {
    /// The router's bus: `--listen` (default tcp/0.0.0.0:7447), `--connect` (other
    /// routers), `--zenoh-config` (Zenoh's own file, under the flags).
    #[command(flatten)]
    pub bus: BusArgs,
}

/// Routes until a signal.
pub fn run(args: &RouterArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let mut bus = args.bus.config("router")?;
    bus.mode = Some("router".to_owned());
    if bus.listen.is_empty() && bus.zenoh_config.is_none() {
        let scheme = if bus.tls.is_some() { "tls" } else { "tcp" };
        bus.listen = vec![format!("{scheme}/0.0.0.0:7447")];
    }
    let session = bus.open().context("cannot start the router")?;
    tracing::info!(
        zid = %session.zid(),
        listen = ?bus.listen,
        connect = ?bus.connect,
        "router up"
    );
    while !shutdown.is_triggered() {
        std::thread::sleep(Duration::from_millis(100));
    }
    tracing::info!("router stopping");
    let _ = zenoh::Wait::wait(session.close());
    Ok(std::process::ExitCode::SUCCESS)
}
