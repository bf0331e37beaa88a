//! `convoy`: run convoy episodes and benchmarks.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use convoy_agent::cli::{GraphTermArg, Llm, LocalModeArg, ReasoningArgs, Switch};
use convoy_agent::params::GraphTerm;
use convoy_agent::reasoning::local::check_model_file;
use convoy_coordinator::memory::{MemoryArgs, MemoryPlan};
use convoy_coordinator::{bench, episode, memory, new_run_id};
use convoy_node::Shutdown;
use convoy_proto::Verdict;
use convoy_sumo_bridge::scenario::{Scenario, TaskName};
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
    /// Run many episodes (tasks × densities × seeds) in parallel and tabulate them.
    Eval(Box<EvalArgs>),
    /// Draw a run's plots again from its results folder.
    Plot {
        /// The results folder of a `convoy run`.
        dir: PathBuf,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
    /// The shared memory: counts, export, import, seeding.
    Memory {
        #[command(subcommand)]
        which: MemoryCmd,
    },
}

#[derive(Debug, Subcommand)]
enum MemoryCmd {
    /// Experiences per pool, and the store's embedder.
    Stats {
        /// The memory store (default: $CONVOY_CACHE/memory.redb).
        #[arg(long, env = "CONVOY_MEMORY")]
        memory: Option<PathBuf>,
        /// Print the counts as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Every experience as JSON lines (a header line, then one per line).
    Export {
        #[arg(long, env = "CONVOY_MEMORY")]
        memory: Option<PathBuf>,
        /// Output file (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Adds the experiences of a JSONL file; bad lines are reported and skipped.
    Import {
        /// The JSONL file (`-`: standard input).
        file: PathBuf,
        #[command(flatten)]
        memory: MemoryArgs,
    },
    /// Runs `rules` episodes of every task and stores their decisions, so that a fresh
    /// install starts with useful examples.
    Seed {
        #[command(flatten)]
        memory: MemoryArgs,
        /// Episodes per task (seeds 1..N).
        #[arg(long, default_value_t = 3)]
        episodes: u32,
        /// Environment vehicles of the avoid episodes (join, leave and escort run without).
        #[arg(long, default_value_t = 20)]
        env_vehicles: u32,
        /// Do nothing when the memory already holds experiences.
        #[arg(long)]
        if_empty: bool,
        /// Where the seeding episodes' results go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
        #[arg(long, env = "CONVOY_SUMO")]
        sumo: Option<PathBuf>,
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
    /// Retrieval latency and add throughput of the memory service, over Zenoh.
    Memory {
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// Store sizes to measure at.
        #[arg(long, value_delimiter = ',', default_value = "1000,10000")]
        sizes: Vec<usize>,
        /// Retrievals measured per size and kind (an end-to-end one embeds a scene:
        /// about 0.1 s each with minilm here).
        #[arg(long, default_value_t = 300)]
        queries: usize,
        /// Where the benchmark's store goes (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        embedder: convoy_memory::embed::EmbedderArgs,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Task {
    /// Avoid obstacles among environment vehicles.
    Avoid,
    /// veh1 starts behind the convoy in another lane and joins it.
    Join,
    /// One CAV leaves the convoy's communication range.
    Leave,
    /// The convoy takes the escort formation around veh4.
    Escort,
}

impl Task {
    fn name(self) -> TaskName {
        match self {
            Task::Avoid => TaskName::Avoid,
            Task::Join => TaskName::Join,
            Task::Leave => TaskName::Leave,
            Task::Escort => TaskName::Escort,
        }
    }
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Scenario file (TOML); flags below override it.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// The task (default: the scenario's, else avoid).
    #[arg(long, value_enum)]
    task: Option<Task>,
    /// join: the joining CAV (default veh1); leave: the leaving CAV (default drawn from
    /// the seed).
    #[arg(long)]
    task_vehicle: Option<convoy_proto::VehicleId>,
    /// Number of environment vehicles (default: the scenario's, else 20 for avoid; join,
    /// leave and escort run without, as in the paper).
    #[arg(long)]
    env_vehicles: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    reasoning: ReasoningArgs,
    #[command(flatten)]
    memory: MemoryArgs,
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
    /// How the planner's graph term combines the neighbour errors: `mean` as the
    /// authors' code (the paper's numbers), `sum` as the paper's equation, `shaped` ours
    /// (a speed offset that can be taken back without overshoot; formations settle in
    /// about a third of the steps).
    #[arg(long, value_enum, default_value = "mean")]
    graph_term: GraphTermArg,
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

#[derive(Debug, Args)]
struct EvalArgs {
    /// Tasks: avoid, join, leave, escort, a comma-separated list, or all.
    #[arg(long, default_value = "avoid")]
    task: String,
    /// Environment vehicles, one evaluation row per value per task.
    #[arg(long, value_delimiter = ',', default_value = "20,30,40")]
    env_vehicles: Vec<u32>,
    /// Seeds: `1-50`, `1,3,7`, `1-10,20-25`.
    #[arg(long, default_value = "1-50")]
    seeds: String,
    #[command(flatten)]
    reasoning: ReasoningArgs,
    /// Episodes at once (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// The memory every episode starts from (each parallel slot gets its own copy, and
    /// nothing is written back); default: $CONVOY_CACHE/memory.redb for model backends.
    #[arg(long, env = "CONVOY_MEMORY")]
    memory: Option<PathBuf>,
    /// Results folder (default: results/eval-<time>). Episodes that already have a
    /// summary there are not run again.
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// More flags for every `convoy run` (after `--`), e.g. `-- --shield off`.
    #[arg(last = true)]
    run_args: Vec<String>,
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
        Cmd::Eval(args) => eval_cmd(*args, &shutdown),
        Cmd::Plot { dir } => {
            let summary: convoy_coordinator::results::Summary = serde_json::from_str(
                &std::fs::read_to_string(dir.join("summary.json")).with_context(|| {
                    format!("cannot read {}", dir.join("summary.json").display())
                })?,
            )
            .with_context(|| format!("malformed {}", dir.join("summary.json").display()))?;
            let sc = Scenario::from_file(&dir.join("scenario.toml"))?;
            let files =
                convoy_coordinator::plots::run_plots(&dir, &episode::plot_info(&sc, &summary))?;
            println!(
                "plots: {} files in {}",
                files.len(),
                dir.join("plots").display()
            );
            Ok(std::process::ExitCode::SUCCESS)
        }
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
        Cmd::Bench {
            which:
                BenchCmd::Memory {
                    json,
                    sizes,
                    queries,
                    out,
                    embedder,
                },
        } => {
            let out = match out {
                Some(o) => o,
                None => {
                    std::env::temp_dir().join(format!("convoy-bench-memory-{}", std::process::id()))
                }
            };
            let figures = bench::memory::memory_bench(&out, &embedder, &sizes, queries, &shutdown)?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            }
            Ok(std::process::ExitCode::SUCCESS)
        }
        Cmd::Memory { which } => memory_cmd(which, &shutdown),
    }
}

fn memory_cmd(which: MemoryCmd, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    use std::io::Write;
    match which {
        MemoryCmd::Stats { memory, json } => {
            let path = memory.unwrap_or_else(convoy_node::paths::memory_store);
            let store = memory::open_existing(&path)?;
            let c = convoy_memory::service::counts(&store);
            if json {
                println!("{}", serde_json::to_string(&c)?);
            } else {
                println!(
                    "memory {} ({} embeddings, dimension {})",
                    path.display(),
                    c.embedder,
                    c.dim
                );
                for (pool, n) in [
                    ("avoid", c.avoid),
                    ("join", c.join),
                    ("leave", c.leave),
                    ("escort", c.escort),
                ] {
                    println!("  {pool:<7}{n:>8}");
                }
                println!("  {:<7}{:>8}", "total", c.total());
            }
        }
        MemoryCmd::Export { memory, out } => {
            let path = memory.unwrap_or_else(convoy_node::paths::memory_store);
            let store = memory::open_existing(&path)?;
            let n = match &out {
                Some(file) => {
                    let tmp = file.with_extension("jsonl.part");
                    let mut w = std::io::BufWriter::new(
                        std::fs::File::create(&tmp)
                            .with_context(|| format!("cannot create {}", tmp.display()))?,
                    );
                    let n = convoy_memory::jsonl::export(&store, &mut w)?;
                    w.into_inner()
                        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", tmp.display()))?
                        .sync_all()?;
                    std::fs::rename(&tmp, file)
                        .with_context(|| format!("cannot write {}", file.display()))?;
                    n
                }
                None => {
                    let stdout = std::io::stdout();
                    let mut lock = stdout.lock();
                    let n = convoy_memory::jsonl::export(&store, &mut lock)?;
                    lock.flush()?;
                    n
                }
            };
            eprintln!("exported {n} experiences from {}", path.display());
        }
        MemoryCmd::Import { file, memory } => {
            let path = memory.store();
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)?;
            }
            // The store's own embedder if it exists, else the flags'.
            let mut embedder = memory.embedder.load();
            let info = if path.is_file() {
                convoy_memory::Store::embedder_of(&path)?
            } else {
                match &embedder {
                    Ok(e) => e.info(),
                    Err(e) => anyhow::bail!("cannot create {}: {e}", path.display()),
                }
            };
            let mut store = convoy_memory::Store::open(&path, &info)?;
            let embedder_ref: Option<&mut dyn convoy_memory::Embedder> = match &mut embedder {
                Ok(e) if e.info() == info => Some(e.as_mut()),
                Ok(e) => {
                    eprintln!(
                        "warning: the store holds {} embeddings, the flags load {}: lines that need embedding are refused",
                        info.name,
                        e.info().name
                    );
                    None
                }
                Err(e) => {
                    eprintln!("warning: no embedder ({e}): lines that need embedding are refused");
                    None
                }
            };
            let report = if file.as_os_str() == "-" {
                let stdin = std::io::stdin();
                convoy_memory::jsonl::import(&mut store, embedder_ref, &mut stdin.lock())?
            } else {
                let f = std::fs::File::open(&file)
                    .with_context(|| format!("cannot open {}", file.display()))?;
                convoy_memory::jsonl::import(
                    &mut store,
                    embedder_ref,
                    &mut std::io::BufReader::new(f),
                )?
            };
            for (line, why) in report.bad.iter().take(20) {
                eprintln!("{}:{line}: {why}", file.display());
            }
            if report.bad.len() > 20 {
                eprintln!("… and {} more bad lines", report.bad.len() - 20);
            }
            println!(
                "imported into {}: {} added, {} replaced, {} embedded again, {} bad lines",
                path.display(),
                report.added,
                report.replaced,
                report.embedded,
                report.bad.len()
            );
            if !report.bad.is_empty() {
                return Ok(std::process::ExitCode::from(1));
            }
        }
        MemoryCmd::Seed {
            memory: margs,
            episodes,
            env_vehicles,
            if_empty,
            out,
            sumo,
        } => {
            let path = margs.store();
            if if_empty && path.is_file() {
                let store = memory::open_existing(&path)?;
                let n = convoy_memory::service::counts(&store).total();
                if n > 0 {
                    println!(
                        "memory {} holds {n} experiences: not seeding",
                        path.display()
                    );
                    return Ok(std::process::ExitCode::SUCCESS);
                }
            }
            let out = out.unwrap_or_else(|| {
                std::env::temp_dir().join(format!("convoy-seed-{}", std::process::id()))
            });
            let plan = MemoryPlan {
                writeback: margs.memory_writeback.unwrap_or(memory::Writeback::Success),
                ..MemoryPlan::of(&margs, true).context("no memory plan")?
            };
            let mut added = 0;
            for task in TaskName::ALL {
                for seed in 1..=episodes {
                    if shutdown.is_triggered() {
                        anyhow::bail!("interrupted");
                    }
                    let mut sc = Scenario::default();
                    sc.task.kind = task;
                    sc.traffic.env_vehicles = if task == TaskName::Avoid {
                        env_vehicles
                    } else {
                        0
                    };
                    sc.run.seed = u64::from(seed);
                    sc.validate()?;
                    let task = task.as_str();
                    let opts = episode::EpisodeOptions {
                        scenario: sc,
                        backend: "rules".to_owned(),
                        agent_args: vec!["--llm".to_owned(), "rules".to_owned()],
                        out: out.join(format!("{task}-s{seed}")),
                        run_id: new_run_id(),
                        step_deadline: 2.0,
                        decision_deadline: 120.0,
                        ready_timeout: 60.0,
                        all_decide: false,
                        shield: true,
                        graph_term: GraphTerm::Mean,
                        sumo: sumo.clone(),
                        progress: false,
                        memory: Some(plan.clone()),
                        episode: seed,
                    };
                    let o = episode::run_episode(&opts, shutdown)?;
                    let w = o.summary.memory_writeback.clone().unwrap_or_default();
                    if let Some(e) = &w.error {
                        anyhow::bail!("seeding {task} seed {seed}: the write-back failed: {e}");
                    }
                    added += w.added;
                    println!(
                        "seed {task} s{seed}: {}, {} experiences added, {} replaced",
                        o.summary.verdict, w.added, w.replaced
                    );
                }
            }
            println!("seeded {} with {added} experiences", path.display());
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// `results/<name>-<unix time>`.
fn results_dir(name: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("results").join(format!("{name}-{secs}"))
}

fn eval_cmd(args: EvalArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let tasks = convoy_coordinator::eval::parse_tasks(&args.task)?;
    let seeds = convoy_coordinator::eval::parse_seeds(&args.seeds)?;
    anyhow::ensure!(
        !args.env_vehicles.is_empty(),
        "--env-vehicles names no density"
    );
    let reasoning = args.reasoning;
    if reasoning.llm == Llm::Local {
        check_model_file(&reasoning.model_path(), true)?;
    }
    let uses_memory = reasoning.memory()?.is_some();
    let memory = uses_memory.then(|| {
        args.memory
            .clone()
            .unwrap_or_else(convoy_node::paths::memory_store)
    });
    // The flags eval sets for every episode itself.
    let mut own = vec![
        "--task",
        "--task-vehicle",
        "--env-vehicles",
        "--seed",
        "--out",
        "--quiet",
    ];
    if uses_memory {
        own.extend(["--memory", "--memory-writeback"]);
    }
    if let Some(f) = args.run_args.iter().find(|a| {
        own.iter()
            .any(|o| a.as_str() == *o || a.starts_with(&format!("{o}=")))
    }) {
        anyhow::bail!("{f} after `--`: convoy eval sets it for every episode itself");
    }
    let out = args.out.unwrap_or_else(|| results_dir("eval"));
    let mut run_args = reasoning.to_args();
    run_args.extend(args.run_args);
    let opts = convoy_coordinator::eval::EvalOptions {
        tasks,
        densities: args.env_vehicles,
        seeds,
        // A model episode keeps the cores busy by itself (and its deadlines are wall
        // time); rules episodes are light.
        jobs: args.jobs.unwrap_or_else(|| {
            if reasoning.llm == Llm::Rules {
                std::thread::available_parallelism().map_or(2, |n| n.get())
            } else {
                1
            }
        }),
        out: std::path::absolute(&out)?,
        backend: reasoning.llm.as_str().to_owned(),
        run_args,
        exe: std::env::current_exe().context("cannot find the running executable")?,
        memory,
        progress: !args.quiet,
    };
    let report = convoy_coordinator::eval::eval(&opts, shutdown)?;
    print!("{}", convoy_coordinator::eval::markdown(&report));
    println!("results: {}", opts.out.display());
    println!(
        "  table: {} and {}",
        opts.out.join("eval.md").display(),
        opts.out.join("eval.json").display()
    );
    println!("  plots: {}", opts.out.join("plots").display());
    if shutdown.is_triggered() || !report.complete {
        eprintln!(
            "interrupted: run it again with --out {} to finish the evaluation",
            opts.out.display()
        );
        return Ok(std::process::ExitCode::from(130));
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn run(args: RunArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let mut sc = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default(),
    };
    if let Some(t) = args.task {
        sc.task.kind = t.name();
    }
    if let Some(v) = &args.task_vehicle {
        sc.task.vehicle = Some(v.clone());
    }
    match args.env_vehicles {
        Some(n) => sc.traffic.env_vehicles = n,
        None if !sc.traffic.env_vehicles_given && sc.task.kind != TaskName::Avoid => {
            sc.traffic.env_vehicles = 0;
        }
        None => {}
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
    let task = sc.task.kind.as_str();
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
            // Plus the wait for the memory's examples.
            let memory = reasoning.memory()?.map_or(0.0, |m| m.timeout.as_secs_f64());
            let worst = 2.0 * cfg.worst_case().as_secs_f64() + memory;
            if worst >= args.decision_deadline {
                anyhow::bail!(
                    "--llm-timeout {} s with --llm-retries {} (and --memory-timeout {memory} s) can take {worst:.1} s per decision, over --decision-deadline {} s: lower the timeout or the retries, or raise the deadline",
                    reasoning.llm_timeout,
                    reasoning.llm_retries,
                    args.decision_deadline
                );
            }
        }
        Llm::Rules => {}
    }
    let backend = reasoning.llm.as_str();
    let dt = sc.run.dt;
    let out = args
        .out
        .unwrap_or_else(|| results_dir(&format!("{task}-s{}", sc.run.seed)));
    let opts = episode::EpisodeOptions {
        scenario: sc,
        backend: backend.to_owned(),
        agent_args: reasoning.to_args(),
        out,
        run_id: new_run_id(),
        step_deadline: args.step_deadline,
        decision_deadline: args.decision_deadline,
        ready_timeout: args.ready_timeout,
        all_decide: args.all_decide,
        shield: args.shield == Switch::On,
        graph_term: args.graph_term.into(),
        sumo: args.sumo,
        progress: !args.quiet,
        memory: MemoryPlan::of(&args.memory, reasoning.memory()?.is_some()),
        episode: 0,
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
    if reasoning.memory()?.is_some() {
        println!(
            "memory: {} decisions answered by the memory, {} zero-shot (memory away)",
            s.memory_hits, s.memory_misses
        );
    }
    if let Some(w) = &s.memory_writeback {
        match &w.error {
            Some(e) => println!("memory write-back ({}): failed: {e}", w.policy),
            None => println!(
                "memory write-back ({}): {} added, {} replaced, {} refused",
                w.policy, w.added, w.replaced, w.rejected
            ),
        }
    }
    if let Some(c) = s.completion_step {
        println!("{task} criterion held at step {c} ({:.2} s)", c as f64 * dt);
    }
    println!("results: {}", outcome.dir.display());
    if !outcome.plots.is_empty() {
        println!("plots: {}", outcome.dir.join("plots").display());
    }
    // A collision or a timeout is a result, not a failure of the program.
    Ok(match outcome.verdict {
        Verdict::Aborted { .. } => std::process::ExitCode::from(2),
        _ => std::process::ExitCode::SUCCESS,
    })
}
