//! `convoy-memory`: the shared memory service of one run. Normally started by `convoy
//! run`; start it yourself (same `--run` and `--connect` as the run's other processes)
//! for a fleet you launch by hand or in containers.

use anyhow::Context;
use clap::Parser;
use convoy_memory::embed::EmbedderArgs;
use convoy_memory::service::{self, Exit};
use convoy_memory::Store;
use convoy_node::{BusConfig, Shutdown};
use convoy_proto::RunId;
use std::path::PathBuf;

/// The shared memory over Zenoh: retrieve, add, count.
#[derive(Debug, Parser)]
#[command(name = "convoy-memory", version)]
struct Args {
    /// The store file (created if missing; default $CONVOY_CACHE/memory.redb).
    #[arg(long, env = "CONVOY_MEMORY")]
    store: Option<PathBuf>,
    /// Run id: scopes the key expressions.
    #[arg(long, env = "CONVOY_RUN")]
    run: RunId,
    /// Zenoh endpoints to connect to.
    #[arg(long, env = "CONVOY_CONNECT", value_delimiter = ',')]
    connect: Vec<String>,
    /// Zenoh endpoints to listen on (default: an ephemeral loopback port).
    #[arg(long, value_delimiter = ',')]
    listen: Vec<String>,
    /// Zenoh configuration file (JSON5), handed to Zenoh as is.
    #[arg(long, env = "CONVOY_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Exit when the run's coordinator is gone (set by `convoy run`).
    #[arg(long)]
    follow_coordinator: bool,
    #[command(flatten)]
    embedder: EmbedderArgs,
}

fn main() -> std::process::ExitCode {
    convoy_node::telemetry::init("convoy-memory");
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("convoy-memory: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn real_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    let embedder = args.embedder.load()?;
    let path = args.store.unwrap_or_else(convoy_node::paths::memory_store);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let store = Store::open(&path, &embedder.info())?;
    let bus = BusConfig {
        listen: args.listen,
        connect: args.connect,
        zenoh_config: args.zenoh_config,
    };
    let (exit, stats) = service::serve(
        store,
        embedder,
        &bus,
        &args.run,
        args.follow_coordinator,
        &shutdown,
    )?;
    if exit == Exit::CoordinatorGone {
        tracing::warn!("the coordinator is gone: exiting");
    }
    tracing::info!(?stats, "bye");
    Ok(())
}
