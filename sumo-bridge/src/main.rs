//! `convoy-bridge`: keeps SUMO in step with the fleet. Normally started by `convoy run`.

use anyhow::Context;
use clap::Parser;
use convoy_node::{BusConfig, Shutdown};
use convoy_proto::RunId;
use convoy_sumo_bridge::{locate::SumoBinaries, scenario::Scenario, BridgeConfig};
use std::path::PathBuf;
use std::time::Duration;

/// Keeps SUMO in lockstep with the convoy's agents over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "convoy-bridge", version)]
struct Args {
    /// Run id: scopes every key expression.
    #[arg(long, env = "CONVOY_RUN")]
    run: RunId,
    /// Scenario file (TOML); the paper's defaults when absent.
    #[arg(long, env = "CONVOY_SCENARIO")]
    scenario: Option<PathBuf>,
    /// Comma-separated seeds, one episode each (default: the scenario's seed).
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Zenoh endpoints to connect to.
    #[arg(long, env = "CONVOY_CONNECT", value_delimiter = ',')]
    connect: Vec<String>,
    /// Zenoh endpoints to listen on (default: an ephemeral loopback port).
    #[arg(long, value_delimiter = ',')]
    listen: Vec<String>,
    /// Zenoh configuration file (JSON5), handed to Zenoh as is.
    #[arg(long, env = "CONVOY_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Folder for the SUMO files and SUMO's log.
    #[arg(long, default_value = "bridge-work")]
    work_dir: PathBuf,
    /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
    #[arg(long, env = "CONVOY_SUMO")]
    sumo: Option<PathBuf>,
    /// Deadline for commands on ordinary steps, seconds.
    #[arg(long, default_value_t = 2.0)]
    step_deadline: f64,
    /// Deadline for commands on decision steps, seconds.
    #[arg(long, default_value_t = 120.0)]
    decision_deadline: f64,
    /// How long to wait for the agents before the first step, seconds.
    #[arg(long, default_value_t = 60.0)]
    ready_timeout: f64,
    /// Do not wait for a coordinator.
    #[arg(long)]
    standalone: bool,
}

fn secs(name: &str, s: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s).with_context(|| format!("--{name} {s}: not a duration"))
}

fn main() -> std::process::ExitCode {
    convoy_node::telemetry::init("convoy-bridge");
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("convoy-bridge: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn real_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let scenario = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default(),
    };
    let seeds = if args.seeds.is_empty() {
        vec![scenario.run.seed]
    } else {
        args.seeds.clone()
    };
    let config = BridgeConfig {
        run: args.run,
        bus: BusConfig {
            listen: args.listen,
            connect: args.connect,
            zenoh_config: args.zenoh_config,
        },
        sumo: SumoBinaries::locate(args.sumo.as_deref())?,
        scenario,
        seeds,
        work_dir: args.work_dir,
        step_deadline: secs("step-deadline", args.step_deadline)?,
        decision_deadline: secs("decision-deadline", args.decision_deadline)?,
        ready_timeout: secs("ready-timeout", args.ready_timeout)?,
        expect_coordinator: !args.standalone,
    };
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    let verdicts = convoy_sumo_bridge::run(config, shutdown)?;
    tracing::info!(episodes = verdicts.len(), "bridge done");
    Ok(())
}
