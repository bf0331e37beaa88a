//! `convoy`: run convoy episodes and benchmarks.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use convoy_agent::cli::{Llm, LocalModeArg, ReasoningArgs, Switch};
use convoy_agent::reasoning::local::check_model_file;
use convoy_coordinator::{bench, episode, new_run_id};
use convoy_node::Shutdown;
use convoy_proto::Verdict;
use convoy_sumo_bridge::scenario::Scenario;
use std::path::PathBuf;

/// Dynamic multi-lane convoy control with language models, over SUMO and Zenoh.
#[derive(Debug, Parser)]
#[command(name = "convoy", version)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run one episode and write its results.
    Run(Box<RunArgs>),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCmd {
    /// Closed-loop throughput against bare SUMO.
    Loop {
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// Where the benchmark's runs go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
        #[arg(long, env = "CONVOY_SUMO")]
        sumo: Option<PathBuf>,
    },
    /// Decision latency of the local model on recorded scenes.
    Llm {
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// The local model file (default: the setup's).
        #[arg(long, env = "CONVOY_LOCAL_MODEL")]
        model: Option<PathBuf>,
        /// How the model answers.
        #[arg(long, value_enum, default_value = "score")]
        local_mode: LocalModeArg,
        /// llama.cpp threads.
        #[arg(long, default_value_t = 1)]
        llm_threads: u32,
        /// Passes over the recorded scenes.
        #[arg(long, default_value_t = 2)]
        rounds: usize,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Task {
    /// Avoid obstacles among environment vehicles.
    Avoid,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Scenario file (TOML); flags below override it.
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "avoid")]
    task: Task,
    /// Number of environment vehicles.
    #[arg(long)]
    env_vehicles: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    reasoning: ReasoningArgs,
    /// Results folder (default: results/<task>-s<seed>-<time>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Beacons every N steps (1: every step, the paper's perfect knowledge; 4: 10 Hz).
    #[arg(long)]
    beacon_every: Option<u32>,
    /// Every CAV decides on decision steps, not only lane leaders.
    #[arg(long)]
    all_decide: bool,
    /// Safety additions beyond the paper (the per-step longitudinal guard, exposed
    /// followers deciding); `off` reproduces the paper's setting.
    #[arg(long, value_enum, default_value = "on")]
    shield: Switch,
    /// Deadline for commands on ordinary steps, seconds.
    #[arg(long, default_value_t = 2.0)]
    step_deadline: f64,
    /// Deadline for commands on decision steps, seconds.
    #[arg(long, default_value_t = 120.0)]
    decision_deadline: f64,
    /// How long to wait for the fleet to come up, seconds.
    #[arg(long, default_value_t = 60.0)]
    ready_timeout: f64,
    /// Step limit of the episode.
    #[arg(long)]
    max_steps: Option<u64>,
    /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
    #[arg(long, env = "CONVOY_SUMO")]
    sumo: Option<PathBuf>,
    /// No progress line.
    #[arg(long, short)]
    quiet: bool,
}

fn main() -> std::process::ExitCode {
    convoy_node::telemetry::init("convoy");
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("convoy: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn real_main() -> Result<std::process::ExitCode> {
    let cli = Cli::parse();
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    match cli.command {
        Cmd::Run(args) => run(*args, &shutdown),
        Cmd::Bench {
            which: BenchCmd::Loop { json, out, sumo },
        } => {
            let out = match out {
                Some(o) => o,
                None => std::env::temp_dir().join(format!("convoy-bench-{}", std::process::id())),
            };
            let figures = bench::loop_bench(&out, sumo, &shutdown)?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            }
            Ok(std::process::ExitCode::SUCCESS)
        }
        Cmd::Bench {
            which:
                BenchCmd::Llm {
                    json,
                    model,
                    local_mode,
                    llm_threads,
                    rounds,
                },
        } => {
            let model = model.unwrap_or_else(convoy_agent::cli::default_model_path);
            check_model_file(&model, true)?;
            let figures = bench::llm::llm_bench(&model, local_mode.into(), llm_threads, rounds)?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            }
            Ok(std::process::ExitCode::SUCCESS)
        }
    }
}

fn run(args: RunArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let mut sc = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default(),
    };
    if let Some(n) = args.env_vehicles {
        sc.traffic.env_vehicles = n;
    }
    if let Some(s) = args.seed {
        sc.run.seed = s;
    }
    if let Some(b) = args.beacon_every {
        sc.run.beacon_every = b;
    }
    if let Some(m) = args.max_steps {
        sc.run.max_steps = m;
    }
    sc.validate()?;
    let task = match args.task {
        Task::Avoid => "avoid",
    };
    let mut reasoning = args.reasoning.clone();
    match reasoning.llm {
        Llm::Local => {
            let path = reasoning.model_path();
            check_model_file(&path, true)?;
            reasoning.model = Some(std::path::absolute(&path)?);
        }
        Llm::Replay => {
            let path = reasoning
                .replay
                .as_ref()
                .context("--llm replay needs --replay FILE (a decisions.jsonl)")?;
            if !path.is_file() {
                anyhow::bail!("--replay {}: no such file", path.display());
            }
            convoy_agent::reasoning::replay::Replay::check(path)?;
            reasoning.replay = Some(std::path::absolute(path)?);
        }
        Llm::Openai => {
            // Refuse bad flags here, once, rather than in every agent.
            let cfg = reasoning.openai_config()?;
            // A decision is at most two calls (the answer and one checker re-prompt).
            let worst = 2.0 * cfg.worst_case().as_secs_f64();
            if worst >= args.decision_deadline {
                anyhow::bail!(
                    "--llm-timeout {} s with --llm-retries {} can take {worst:.1} s per decision, over --decision-deadline {} s: lower the timeout or the retries, or raise the deadline",
                    reasoning.llm_timeout,
                    reasoning.llm_retries,
                    args.decision_deadline
                );
            }
        }
        Llm::Rules => {}
    }
    let backend = reasoning.llm.as_str();
    let out = args.out.unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from("results").join(format!("{task}-s{}-{secs}", sc.run.seed))
    });
    let opts = episode::EpisodeOptions {
        scenario: sc,
        task: task.to_owned(),
        backend: backend.to_owned(),
        agent_args: reasoning.to_args(),
        out,
        run_id: new_run_id(),
        step_deadline: args.step_deadline,
        decision_deadline: args.decision_deadline,
        ready_timeout: args.ready_timeout,
        all_decide: args.all_decide,
        shield: args.shield == Switch::On,
        sumo: args.sumo,
        progress: !args.quiet,
    };
    let outcome = episode::run_episode(&opts, shutdown)?;
    let s = &outcome.summary;
    let verdict = match &outcome.verdict {
        Verdict::Success => "success".to_owned(),
        Verdict::Collision { step, vehicles } => format!(
            "collision at step {step}: {}",
            vehicles
                .iter()
                .map(|v| v.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        Verdict::Timeout { reason } => format!("timeout: {reason}"),
        Verdict::Aborted { reason } => format!("aborted: {reason}"),
    };
    println!(
        "verdict: {verdict}{}",
        if s.degraded { " (degraded)" } else { "" }
    );
    println!(
        "steps {}  sim {:.2} s  wall {:.2} s  mean convoy speed {:.2} m/s  mean position error {:.3} m",
        s.steps, s.sim_time_s, s.wall_time_s, s.mean_speed_mps, s.mean_position_error_m
    );
    if s.missed_commands > 0 {
        let by: Vec<String> = s
            .missed_commands_by_vehicle
            .iter()
            .map(|(v, n)| format!("{v} {n}"))
            .collect();
        println!("missed commands: {} ({})", s.missed_commands, by.join(", "));
    }
    println!("results: {}", outcome.dir.display());
    // A collision or a timeout is a result, not a failure of the program.
    Ok(match outcome.verdict {
        Verdict::Aborted { .. } => std::process::ExitCode::from(2),
        _ => std::process::ExitCode::SUCCESS,
    })
}
