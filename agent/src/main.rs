//! `convoy-agent --id vehN`: one CAV. Normally started by `convoy run`.

use anyhow::Context;
use clap::Parser;
use convoy_agent::cli::{GraphTermArg, ReasoningArgs, Switch};
use convoy_agent::{params::Params, AgentConfig};
use convoy_node::{BusConfig, Shutdown};
use convoy_proto::{RunId, VehicleId};
use std::path::PathBuf;
use std::time::Duration;

/// One convoy vehicle over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "convoy-agent", version)]
struct Args {
    /// This vehicle's id, as in the scenario (`veh3`).
    #[arg(long)]
    id: VehicleId,
    /// Run id: scopes every key expression.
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
    #[command(flatten)]
    reasoning: ReasoningArgs,
    /// Publish a beacon every N steps (must match the bridge; default: the bridge's).
    #[arg(long)]
    beacon_every: Option<u32>,
    /// Longest wait for the roster's beacons in a step, seconds.
    #[arg(long, default_value_t = 1.5)]
    beacon_timeout: f64,
    /// Longest wait for the bridge at start, seconds.
    #[arg(long, default_value_t = 60.0)]
    fleet_timeout: f64,
    /// Every CAV decides on decision steps, not only lane leaders.
    #[arg(long)]
    all_decide: bool,
    /// Safety additions beyond the paper: the per-step longitudinal guard and exposed
    /// followers deciding. `off` reproduces the paper's setting.
    #[arg(long, value_enum, default_value = "on")]
    shield: Switch,
    /// How the graph term combines the neighbour errors: `mean` as the authors' code,
    /// `sum` as the paper's equation, `shaped` ours (no overshoot, settles soonest).
    #[arg(long, value_enum, default_value = "mean")]
    graph_term: GraphTermArg,
}

fn main() -> std::process::ExitCode {
    convoy_node::telemetry::init("convoy-agent");
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("convoy-agent: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn real_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let secs = |name: &str, s: f64| {
        Duration::try_from_secs_f64(s).with_context(|| format!("--{name} {s}: not a duration"))
    };
    let mut backend = args.reasoning.backend(&args.id)?;
    let config = AgentConfig {
        id: args.id,
        run: args.run,
        bus: BusConfig {
            listen: args.listen,
            connect: args.connect,
            zenoh_config: args.zenoh_config,
        },
        beacon_every: args.beacon_every,
        beacon_timeout: secs("beacon-timeout", args.beacon_timeout)?,
        fleet_timeout: secs("fleet-timeout", args.fleet_timeout)?,
        all_decide: args.all_decide,
        params: Params {
            longitudinal_guard: args.shield == Switch::On,
            guard_followers: args.shield == Switch::On,
            graph_term: args.graph_term.into(),
            ..Params::default()
        },
        log_prompts: args.reasoning.prompt_logging(),
        memory: args.reasoning.memory()?,
    };
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    let exit = convoy_agent::run(config, backend.as_mut(), shutdown)?;
    tracing::info!(?exit, "agent done");
    Ok(())
}
