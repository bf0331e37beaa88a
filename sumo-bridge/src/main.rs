//! `convoy-bridge`: keeps SUMO in step with the fleet. Normally started by `convoy run`.

use anyhow::Context;
use convoy_node::{BusArgs, Shutdown};
use convoy_proto::RunId;
use convoy_scenario::Scenario;
use convoy_sumo_bridge::{locate::SumoBinaries, BridgeConfig};
use std::path::PathBuf;
use std::time::Duration;

/// Keeps SUMO in lockstep with the convoy's agents over Zenoh.
#[derive(Debug, clap::Parser)]
#[command(name = "convoy-bridge", version, args_override_self = true)]
struct Args {
    /// Run id: scopes every key expression.
    #[arg(long, env = "CONVOY_RUN")]
    run: RunId,
    /// Scenario file (TOML); the paper's defaults when absent.
    #[arg(long, env = "CONVOY_SCENARIO", conflicts_with = "scenario_toml")]
    scenario: Option<PathBuf>,
    /// The scenario itself, as TOML text (the compose fleet hands it over this way).
    #[arg(long)]
    scenario_toml: Option<String>,
    /// Comma-separated seeds, one episode each (default: the scenario's seed).
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    #[command(flatten)]
    bus: BusArgs,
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
    /// Pace the steps to FACTOR × the wall clock (each step's commands are waited for
    /// until its slot ends); default: lockstep.
    #[arg(long, value_name = "FACTOR")]
    realtime: Option<f64>,
    /// Do not wait for a coordinator.
    #[arg(long)]
    standalone: bool,
    /// Enrol the fleet's replicas: answer each claim granted with the vehicle's
    /// certificate and key, from --tls-dir (which then holds every CAV's; a secure
    /// compose fleet's bridge).
    #[arg(long, requires = "tls_dir")]
    enrol: bool,
}

fn secs(name: &str, s: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s).with_context(|| format!("--{name} {s}: not a duration"))
}

fn main() -> std::process::ExitCode {
    convoy_node::bus::size_runtime();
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
    let args: Args = convoy_node::args::parse();
    let scenario = match (&args.scenario, &args.scenario_toml) {
        (Some(path), _) => Scenario::from_file(path)?,
        (None, Some(text)) => Scenario::from_toml(text)?,
        (None, None) => Scenario::default(),
    };
    let seeds = if args.seeds.is_empty() {
        vec![scenario.run.seed]
    } else {
        args.seeds.clone()
    };
    let config = BridgeConfig {
        run: args.run,
        bus: args.bus.config("bridge")?,
        sumo: SumoBinaries::locate(args.sumo.as_deref())?,
        scenario,
        seeds,
        work_dir: args.work_dir,
        step_deadline: secs("step-deadline", args.step_deadline)?,
        decision_deadline: secs("decision-deadline", args.decision_deadline)?,
        ready_timeout: secs("ready-timeout", args.ready_timeout)?,
        realtime: match args.realtime {
            Some(f) if !(f.is_finite() && (0.01..=100.0).contains(&f)) => {
                anyhow::bail!("--realtime {f}: use a finite factor of real time from 0.01 to 100")
            }
            f => f,
        },
        expect_coordinator: !args.standalone,
        enrol: args.enrol.then(|| args.bus.tls_dir.clone()).flatten(),
    };
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    let verdicts = convoy_sumo_bridge::run(config, shutdown)?;
    tracing::info!(episodes = verdicts.len(), "bridge done");
    Ok(())
}
