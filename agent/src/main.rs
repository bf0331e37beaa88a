//! `convoy-agent --id vehN` (or `--claim`): one CAV. Normally started by `convoy run`
//! or as a replica of the compose fleet's `agent` service.

use anyhow::Context;
use clap::{Parser, Subcommand};
use convoy_agent::bus::{self, ClaimOutcome};
use convoy_agent::{params::Params, AgentConfig};
use convoy_config::{GraphTerm, LocalMode, PlannerSwitch, Profile, ReasoningArgs, Switch};
use convoy_node::{BusArgs, Shutdown};
use convoy_proto::{RunId, VehicleId};
use std::path::PathBuf;
use std::time::Duration;

/// One convoy vehicle over Zenoh.
#[derive(Debug, Parser)]
#[command(
    name = "convoy-agent",
    version,
    args_override_self = true,
    args_conflicts_with_subcommands = true
)]
struct Args {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// This vehicle's id, as in the scenario (`veh3`).
    #[arg(long, required_unless_present_any = ["claim"], conflicts_with = "claim")]
    id: Option<VehicleId>,
    /// Ask the bridge for a free CAV id of the run instead of `--id` (identical
    /// replicas of a fleet; a restarted replica gets its predecessor's id back).
    #[arg(long)]
    claim: bool,
    /// Run id: scopes every key expression.
    #[arg(long, env = "CONVOY_RUN")]
    run: Option<RunId>,
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    reasoning: ReasoningArgs,
    /// Publish a beacon every N steps (must match the bridge; default: the bridge's).
    #[arg(long)]
    beacon_every: Option<u32>,
    /// Longest wait for the roster's beacons in a step, seconds.
    #[arg(long, default_value_t = 1.5)]
    beacon_timeout: f64,
    /// How long a peer that is not heard any more (lost beacons, a cut link) is
    /// dead-reckoned from its last beacon before it leaves the graph, seconds.
    #[arg(long, default_value_t = 0.5)]
    peer_max_age: f64,
    /// What a beacon says: the commanded pose, sent with the command (the two-hop step),
    /// or SUMO's state, sent after the perception (three hops).
    #[arg(long, value_enum, default_value = "plan")]
    beacon_from: convoy_agent::BeaconFrom,
    /// Longest wait for the bridge at start (its claim and fleet queries), seconds.
    #[arg(long, default_value_t = 60.0)]
    fleet_timeout: f64,
    /// Every CAV decides on decision steps, not only lane leaders.
    #[arg(long)]
    all_decide: bool,
    /// Real time: the backend answers on a thread of its own while the CAV plans on;
    /// an answer is applied at the step it lands (the bridge paces the steps).
    #[arg(long)]
    realtime: bool,
    /// Sign every beacon with this vehicle's Ed25519 key and check every beacon heard
    /// against its sender's (the keys are in the run's certificate folder, --tls-dir).
    #[arg(long)]
    sign_beacons: bool,
    /// Safety additions beyond the paper: the action shield over every backend, the
    /// per-step longitudinal guard and exposed followers deciding. `off` reproduces the
    /// paper's setting.
    #[arg(long, value_enum, default_value = "on")]
    shield: Switch,
    /// How the graph term combines the neighbour errors: `mean` as the authors' code,
    /// `sum` as the paper's equation, `shaped` ours (no overshoot, settles soonest).
    /// Default: the profile's (`shaped`; `mean` for `--profile reference`).
    #[arg(long, value_enum)]
    graph_term: Option<GraphTerm>,
    /// `reference`: the planner behaves as the authors' code where ours differs (the
    /// lane-change hold counts convoy vehicles only; speed coordination follows an
    /// avoiding front only).
    #[arg(long, value_enum, default_value = "default")]
    profile: Profile,
    /// With `--profile reference`: keep ours for these planner switches (ablations).
    #[arg(long, value_enum, value_delimiter = ',')]
    ours: Vec<PlannerSwitch>,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Decision latency of the local model on recorded scenes (`convoy bench llm`).
    BenchLlm {
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// The local model file (default: the setup's).
        #[arg(long, env = "CONVOY_LOCAL_MODEL")]
        model: Option<PathBuf>,
        /// How the model answers.
        #[arg(long, value_enum, default_value = "score")]
        local_mode: LocalMode,
        /// llama.cpp threads.
        #[arg(long, default_value_t = 1)]
        llm_threads: u32,
        /// Passes over the recorded scenes.
        #[arg(long, default_value_t = 2)]
        rounds: usize,
        /// Examples per prompt in the few-shot setting, from the memory (0: zero-shot only).
        #[arg(long, default_value_t = 3)]
        few_shot: u32,
        /// The memory store of the few-shot examples (default: $CONVOY_CACHE/memory.redb,
        /// which `convoy memory seed` fills).
        #[arg(long)]
        memory: Option<PathBuf>,
    },
}

fn main() -> std::process::ExitCode {
    convoy_node::bus::size_runtime();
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
    let args: Args = convoy_node::args::parse();
    if let Some(Cmd::BenchLlm {
        json,
        model,
        local_mode,
        llm_threads,
        rounds,
        few_shot,
        memory,
    }) = args.cmd
    {
        let model = model.unwrap_or_else(convoy_config::model::default_model_path);
        convoy_config::model::check_model_file(&model, true)?;
        anyhow::ensure!(
            few_shot <= convoy_proto::RetrieveRequest::MAX_K,
            "--few-shot {few_shot}: at most {}",
            convoy_proto::RetrieveRequest::MAX_K
        );
        let figures =
            convoy_agent::bench::llm::llm_bench(&convoy_agent::bench::llm::LlmBenchConfig {
                model,
                mode: local_mode,
                threads: llm_threads,
                rounds,
                few_shot,
                store: memory.unwrap_or_else(|| {
                    convoy_node::paths::memory_store(convoy_proto::SceneFormat::Ours)
                }),
            })?;
        if json {
            println!("{}", serde_json::to_string(&figures)?);
        } else {
            println!("{}", serde_json::to_string_pretty(&figures)?);
        }
        return Ok(());
    }
    let secs = |name: &str, s: f64| {
        Duration::try_from_secs_f64(s).with_context(|| format!("--{name} {s}: not a duration"))
    };
    let run = args.run.context("--run (or CONVOY_RUN) is required")?;
    let fleet_timeout = secs("fleet-timeout", args.fleet_timeout)?;
    let memory = args.reasoning.memory(args.realtime)?;
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    // Where this agent joined the bus (the endpoints given as flags).
    let joined_through = convoy_node::vanish::joined_through(&args.bus.connect);
    // A replica claiming its id over a secure bus starts with the run's enrolment
    // certificate, which may only claim (a vehicle's certificate may not).
    anyhow::ensure!(
        args.id.is_some() || args.bus.tls_name.is_none(),
        "--tls-name goes with --id: a replica that claims its id (--claim) starts with the run's enrolment certificate ({}) and is handed its vehicle's",
        convoy_node::acl::ENROL
    );
    let bus_config = args.bus.config(
        args.id
            .as_ref()
            .map_or(convoy_node::acl::ENROL, VehicleId::as_str),
    )?;
    let mut session = bus::connect(&bus_config)?;
    // An enrolled replica's signing key (hex), from its claim's answer.
    let mut enrolled_sign_key: Option<String> = None;
    let id = match args.id {
        Some(id) => id,
        None => {
            let claimant = bus::claimant();
            match bus::claim(&session, &run, &claimant, fleet_timeout)? {
                ClaimOutcome::Granted(id, Some(credentials)) => {
                    let dir = args
                        .bus
                        .tls_dir
                        .as_deref()
                        .context("the bridge enrolled this replica, but it has no --tls-dir to trust the run's CA from")?;
                    tracing::info!(vehicle = %id, %claimant, "claimed and enrolled: reconnecting with the vehicle's certificate");
                    let _ = zenoh::Wait::wait(session.close());
                    let enrolled = convoy_node::BusConfig {
                        tls: Some(convoy_node::pki::Identity::enrolled(dir, &credentials)),
                        ..bus_config
                    };
                    session = bus::connect(&enrolled)?;
                    enrolled_sign_key = credentials.sign_key;
                    id
                }
                ClaimOutcome::Granted(id, None) => {
                    tracing::info!(vehicle = %id, %claimant, "claimed");
                    anyhow::ensure!(
                        args.bus.tls_dir.is_none(),
                        "claimed {id} without its certificate (the bridge does not enrol: --enrol): with the enrolment certificate the bus would refuse every message this replica sends as {id}"
                    );
                    id
                }
                ClaimOutcome::NoneLeft(cavs) => anyhow::bail!(
                    "no CAV id left to claim: run {run}'s CAVs ({}) are all held by other agents",
                    cavs.iter()
                        .map(VehicleId::as_str)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
                ClaimOutcome::NoBridge => anyhow::bail!(
                    "no bridge of run {run} answered a claim within {fleet_timeout:?}"
                ),
            }
        }
    };
    args.profile.check_ours(&args.ours)?;
    let switches = args.profile.switches_with(&args.ours);
    let scene_format = switches.scene_format();
    let mut backend: Box<dyn convoy_agent::policy::Backend> = if args.realtime {
        let (reasoning, profile, id) = (args.reasoning.clone(), args.profile, id.clone());
        Box::new(convoy_agent::realtime::Pipelined::spawn(move || {
            convoy_agent::cli::backend(&reasoning, profile, scene_format, &id)
        })?)
    } else {
        convoy_agent::cli::backend(&args.reasoning, args.profile, scene_format, &id)?
    };
    let signing = match (&args.bus.tls_dir, args.sign_beacons) {
        (_, false) => None,
        (Some(dir), true) => Some(match &enrolled_sign_key {
            // The key from the enrolment (held in memory), the public keys from the share.
            Some(hex) => {
                let pkcs8 = convoy_node::sign::unhex(hex)
                    .context("the enrolment's signing key is not hex")?;
                let origin = std::path::Path::new("the enrolment answer");
                convoy_node::sign::Signing::with_key(&pkcs8, origin, dir)?
            }
            None => convoy_node::sign::Signing::load(dir, &id)?,
        }),
        (None, true) => anyhow::bail!(
            "--sign-beacons needs --tls-dir: the signing keys are in the run's certificate folder"
        ),
    };
    let config = AgentConfig {
        id,
        run,
        beacon_every: args.beacon_every,
        beacon_timeout: secs("beacon-timeout", args.beacon_timeout)?,
        peer_max_age: secs("peer-max-age", args.peer_max_age)?,
        beacon_from: args.beacon_from,
        fleet_timeout,
        all_decide: args.all_decide,
        params: Params {
            shield: args.shield == Switch::On,
            longitudinal_guard: args.shield == Switch::On,
            guard_followers: args.shield == Switch::On,
            graph_term: args.graph_term.unwrap_or(args.profile.graph_term()),
            switches,
            ..Params::default()
        },
        log_prompts: args.reasoning.log_prompts,
        memory,
        joined_through,
        flap_grace: convoy_node::vanish::flap_grace(args.bus.lease_ms),
        signing,
    };
    let exit = convoy_agent::run(session, config, backend.as_mut(), shutdown)?;
    tracing::info!(?exit, "agent done");
    Ok(())
}
