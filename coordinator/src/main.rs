//! `convoy`: run convoy episodes, evaluations, benchmarks, fleets.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use convoy_config::{Llm, Profile};
use convoy_coordinator::cli::{results_dir, RunArgs};
use convoy_coordinator::compose::{self, FleetDownArgs, FleetUpArgs};
use convoy_coordinator::episode::EpisodeOptions;
use convoy_coordinator::fleet::hand_on;
use convoy_coordinator::memory::{MemoryArgs, MemoryPlan};
use convoy_coordinator::{bench, episode, memory, router};
use convoy_node::Shutdown;
use convoy_proto::TaskKind;
use convoy_proto::Verdict;
use convoy_scenario::Scenario;
use std::path::PathBuf;

/// Dynamic multi-lane convoy control with language models, over SUMO and Zenoh.
#[derive(Debug, Parser)]
#[command(name = "convoy", version, args_override_self = true)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run one episode and write its results.
    Run(Box<RunArgs>),
    /// Run many episodes (tasks × densities × seeds) in parallel and tabulate them.
    Eval(Box<EvalCmd>),
    /// Draw a run's plots again from its results folder.
    Plot {
        /// The results folder of a `convoy run`.
        dir: PathBuf,
        /// Also draw the road from above (`plots/road.gif` and its stills).
        #[arg(long)]
        animate: bool,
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
    /// An episode as a docker compose fleet: a container per CAV (`deploy/fleet up`).
    Fleet {
        #[command(subcommand)]
        which: FleetCmd,
    },
    /// A Zenoh router (the compose fleet's): routes the run's messages between clients
    /// and other routers until stopped.
    Router(router::RouterArgs),
    /// Fit the local model's calibration (`--calibration FILE`) on the decisions of
    /// finished runs or evaluations: per task, the bias on the five action scores that
    /// best matches what the rules judged in the same scenes. Fit on other seeds than
    /// the ones you evaluate: `convoy eval` refuses the seeds a calibration was fitted on.
    Calibrate {
        /// The calibration file to write.
        #[arg(long)]
        out: PathBuf,
        /// The scoring mode the runs used (`--local-mode`).
        #[arg(long, value_enum, default_value = "score")]
        local_mode: convoy_config::LocalMode,
        /// The profile the runs used (its scene format is the calibration's).
        #[arg(long, value_enum, default_value = "default")]
        profile: Profile,
        /// Results folders of runs or evaluations.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum FleetCmd {
    /// Starts the fleet, waits for the verdict, collects the results, stops the fleet.
    Up(Box<FleetUpArgs>),
    /// Stops and removes a fleet's containers and networks (not the memory volume).
    Down(FleetDownArgs),
}

#[derive(Debug, Subcommand)]
enum MemoryCmd {
    /// Experiences per pool, and the store's embedder (`convoy-memory stats`).
    #[command(disable_help_flag = true)]
    Stats {
        /// `[--memory FILE] [--json]`; `--help` for all.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Every experience as JSON lines (`convoy-memory export`).
    #[command(disable_help_flag = true)]
    Export {
        /// `[--memory FILE] [--out FILE]`; `--help` for all.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Adds the experiences of a JSONL file; bad lines are reported and skipped
    /// (`convoy-memory import`).
    #[command(disable_help_flag = true)]
    Import {
        /// `FILE [--memory FILE] [embedder flags]`; `--help` for all.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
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
        /// The profile the seeding episodes run under; its scene text is the store's
        /// (`reference` fills the reference's own store, default
        /// $CONVOY_CACHE/memory-reference.redb).
        #[arg(long, value_enum, default_value = "default")]
        profile: Profile,
        /// The seeding episodes' safety additions (`convoy run --shield`). A vetoed
        /// decision is never an example, but what the shield chose stays: under the
        /// reference, whose speed coordination never acts in escort, one veto's
        /// acceleration keeps an escort from settling, so `--profile reference --shield
        /// off` (the paper's setting) is what gives its store escort experiences.
        #[arg(long, value_enum, default_value = "on")]
        shield: convoy_config::Switch,
        /// Where the seeding episodes' results go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
        #[arg(long, env = "CONVOY_SUMO")]
        sumo: Option<PathBuf>,
        /// Run the seeding episodes on the plain TCP bus, without certificates (a local
        /// run's default is mutual TLS with access control).
        #[arg(long)]
        insecure: bool,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCmd {
    /// Closed-loop throughput against bare SUMO.
    Loop {
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// A plain TCP bus, as `convoy run --insecure` (default: mutual TLS and access
        /// control, as `convoy run`).
        #[arg(long)]
        insecure: bool,
        /// The default (mutual TLS); accepted so that older commands still run.
        #[arg(long, hide = true, conflicts_with = "insecure")]
        secure: bool,
        /// Signed beacons, as `convoy run --sign-beacons`.
        #[arg(long, conflicts_with = "insecure")]
        sign_beacons: bool,
        /// Where the benchmark's runs go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
        #[arg(long, env = "CONVOY_SUMO")]
        sumo: Option<PathBuf>,
    },
    /// How a run's cost grows with its CAVs (convoys of 8, one process each).
    Scale {
        /// The numbers of CAVs to run.
        #[arg(long, value_delimiter = ',', default_value = "8,16,32,64,128,256")]
        cavs: Vec<u32>,
        /// Beacons every N steps (4: 10 Hz).
        #[arg(long, default_value_t = 4)]
        beacon_every: u32,
        /// Step limit of each episode (default: the scenario's, to the verdict).
        #[arg(long)]
        max_steps: Option<u64>,
        /// How the processes reach each other.
        #[arg(long, value_enum, default_value = "router")]
        topology: convoy_coordinator::episode::Topology,
        /// Print only JSON on standard output.
        #[arg(long)]
        json: bool,
        /// A plain TCP bus, as `convoy run --insecure` (default: mutual TLS and access
        /// control, as `convoy run`).
        #[arg(long)]
        insecure: bool,
        /// The default (mutual TLS); accepted so that older commands still run.
        #[arg(long, hide = true, conflicts_with = "insecure")]
        secure: bool,
        /// Where the runs and the plot go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
        #[arg(long, env = "CONVOY_SUMO")]
        sumo: Option<PathBuf>,
    },
    /// Decision latency, prompt and cached tokens of the local model on recorded scenes,
    /// zero-shot and with the memory's examples (`convoy-agent bench-llm`).
    #[command(disable_help_flag = true)]
    Llm {
        /// `[--json] [--model FILE] [--local-mode M] [--llm-threads N] [--rounds N]
        /// [--few-shot K] [--memory STORE]`;
        /// `--help` for all.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Retrieval latency and add throughput of the memory service, over Zenoh
    /// (`convoy-memory bench`).
    #[command(disable_help_flag = true)]
    Memory {
        /// `[--json] [--sizes N,N] [--queries N] [--out DIR] [embedder flags]`; `--help`
        /// for all.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
struct EvalCmd {
    #[command(subcommand)]
    sub: Option<EvalSub>,
    #[command(flatten)]
    args: EvalArgs,
}

#[derive(Debug, Subcommand)]
enum EvalSub {
    /// Tabulates the parts of one evaluation (`--shard I/N` runs, each in its folder).
    Merge {
        /// Where the merged table and plots go.
        #[arg(long)]
        out: PathBuf,
        /// The parts' folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
    },
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// Tasks: avoid, join, leave, escort, a comma-separated list, or all.
    #[arg(long, default_value = "avoid")]
    task: String,
    /// Environment vehicles, one evaluation row per value per task.
    #[arg(long, value_delimiter = ',', default_value = "20,30,40")]
    env_vehicles: Vec<u32>,
    /// Every episode's profile (`convoy run --profile`): `reference` for the paper's
    /// experiment as the authors' code runs it.
    #[arg(long, value_enum, default_value = "default")]
    profile: Profile,
    /// Every episode's safety additions (`convoy run --shield`); the paper's setting is
    /// `--profile reference --shield off`.
    #[arg(long, value_enum, default_value = "on")]
    shield: convoy_config::Switch,
    /// Seeds: `1-50`, `1,3,7`, `1-10,20-25`.
    #[arg(long, default_value = "1-50")]
    seeds: String,
    #[command(flatten)]
    reasoning: convoy_config::ReasoningArgs,
    /// The channel grid: every episode runs under each combination.
    #[command(flatten)]
    grid: convoy_coordinator::grid::GridArgs,
    /// Episodes at once (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Only the I-th of N disjoint parts of the episodes (a batch system's array
    /// index); `convoy eval merge` tabulates the parts.
    #[arg(long, value_name = "I/N")]
    shard: Option<convoy_coordinator::eval::Shard>,
    /// The memory every episode starts from (each parallel slot gets its own copy, and
    /// nothing is written back); default: $CONVOY_CACHE/memory.redb for model backends,
    /// memory-reference.redb under the reference's scene text.
    #[arg(long, env = "CONVOY_MEMORY")]
    memory: Option<PathBuf>,
    /// Results folder (default: results/eval-<time>). Episodes that already have a
    /// summary there are not run again.
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// More flags for every `convoy run` (after `--`), e.g. `-- --graph-term shaped`.
    #[arg(last = true)]
    run_args: Vec<String>,
}

fn main() -> std::process::ExitCode {
    // A router multiplexes many links: Zenoh's own runtime, not a fleet process's one
    // thread.
    if std::env::args().nth(1).as_deref() != Some("router") {
        convoy_node::bus::size_runtime();
    }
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
    let cli: Cli = convoy_node::args::parse();
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    match cli.command {
        Cmd::Run(args) => run(&args, &shutdown),
        Cmd::Eval(cmd) => match cmd.sub {
            Some(EvalSub::Merge { out, dirs }) => {
                let report = convoy_coordinator::eval::merge(&dirs, &out)?;
                print!("{}", convoy_coordinator::eval::markdown(&report));
                println!("merged {} parts into {}", dirs.len(), out.display());
                Ok(std::process::ExitCode::SUCCESS)
            }
            None => eval_cmd(cmd.args, &shutdown),
        },
        Cmd::Plot { dir, animate } => {
            let summary: convoy_coordinator::results::Summary = serde_json::from_str(
                &std::fs::read_to_string(dir.join("summary.json")).with_context(|| {
                    format!("cannot read {}", dir.join("summary.json").display())
                })?,
            )
            .with_context(|| format!("malformed {}", dir.join("summary.json").display()))?;
            let sc = Scenario::from_file(&dir.join("scenario.toml"))?;
            let info = episode::plot_info(&sc, &summary);
            let mut files = convoy_coordinator::plots::run_plots(&dir, &info)?;
            if animate {
                eprintln!("drawing the road from above (plots/road.gif) …");
                files.extend(convoy_coordinator::animation::animate(&dir, &info)?);
            }
            println!(
                "plots: {} files in {}",
                files.len(),
                dir.join("plots").display()
            );
            Ok(std::process::ExitCode::SUCCESS)
        }
        Cmd::Bench {
            which:
                BenchCmd::Loop {
                    json,
                    insecure,
                    secure: _,
                    sign_beacons,
                    out,
                    sumo,
                },
        } => {
            let out = match out {
                Some(o) => o,
                None => std::env::temp_dir().join(format!("convoy-bench-{}", std::process::id())),
            };
            let figures = bench::loop_bench(&out, sumo, !insecure, sign_beacons, &shutdown)?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            }
            Ok(std::process::ExitCode::SUCCESS)
        }
        Cmd::Bench {
            which:
                BenchCmd::Scale {
                    cavs,
                    beacon_every,
                    max_steps,
                    topology,
                    json,
                    insecure,
                    secure: _,
                    out,
                    sumo,
                },
        } => {
            let out = out.unwrap_or_else(|| {
                std::env::temp_dir().join(format!("convoy-bench-scale-{}", std::process::id()))
            });
            let figures = bench::scale::scale_bench(
                &cavs,
                beacon_every,
                max_steps,
                bench::scale::Network {
                    topology,
                    secure: !insecure,
                },
                &out,
                sumo,
                &shutdown,
            )?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
                println!("plot: {}", out.join("scale.png").display());
            }
            Ok(std::process::ExitCode::SUCCESS)
        }
        Cmd::Bench {
            which: BenchCmd::Llm { args },
        } => hand_on("convoy-agent", "bench-llm", &args),
        Cmd::Bench {
            which: BenchCmd::Memory { args },
        } => hand_on("convoy-memory", "bench", &args),
        Cmd::Memory {
            which: MemoryCmd::Stats { args },
        } => hand_on("convoy-memory", "stats", &args),
        Cmd::Memory {
            which: MemoryCmd::Export { args },
        } => hand_on("convoy-memory", "export", &args),
        Cmd::Memory {
            which: MemoryCmd::Import { args },
        } => hand_on("convoy-memory", "import", &args),
        Cmd::Memory {
            which:
                MemoryCmd::Seed {
                    memory,
                    episodes,
                    env_vehicles,
                    if_empty,
                    profile,
                    shield,
                    out,
                    sumo,
                    insecure,
                },
        } => seed(
            &memory,
            Seeding {
                episodes,
                env_vehicles,
                if_empty,
                profile,
                shield: shield == convoy_config::Switch::On,
                out,
                sumo,
                secure: !insecure,
            },
            &shutdown,
        ),
        Cmd::Fleet {
            which: FleetCmd::Up(args),
        } => compose::up(&args, &shutdown),
        Cmd::Fleet {
            which: FleetCmd::Down(args),
        } => compose::down_cmd(&args),
        Cmd::Router(args) => router::run(&args, &shutdown),
        Cmd::Calibrate {
            out,
            local_mode,
            profile,
            dirs,
        } => {
            let o = convoy_coordinator::calibrate::CalibrateOptions {
                dirs,
                out,
                local_mode,
                profile,
            };
            let report = convoy_coordinator::calibrate::calibrate(&o)?;
            print!("{}", convoy_coordinator::calibrate::markdown(&report));
            println!("calibration: {}", o.out.display());
            Ok(std::process::ExitCode::SUCCESS)
        }
    }
}

/// The flags of `convoy memory seed` beside the memory's.
struct Seeding {
    episodes: u32,
    env_vehicles: u32,
    if_empty: bool,
    profile: Profile,
    shield: bool,
    out: Option<PathBuf>,
    sumo: Option<PathBuf>,
    secure: bool,
}

/// `convoy memory seed`.
fn seed(margs: &MemoryArgs, s: Seeding, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let Seeding {
        episodes,
        env_vehicles,
        if_empty,
        profile,
        shield,
        out,
        sumo,
        secure,
    } = s;
    let format = profile.switches().scene_format();
    let path = margs.store(format);
    match memory::SeedNeed::of(&memory::store_state(&path)?, format) {
        memory::SeedNeed::Ready(n) if if_empty => {
            println!(
                "memory {} holds {n} experiences: not seeding",
                path.display()
            );
            return Ok(std::process::ExitCode::SUCCESS);
        }
        // The default store of an earlier build (or the other format's file in its
        // place), as `convoy run` treats it: kept aside, and a new one seeded.
        memory::SeedNeed::Replace(why) if margs.memory.is_none() => {
            let aside = memory::move_aside(&path)?;
            println!(
                "memory {} could not be used ({why}); it is kept as {}: seeding a new one",
                path.display(),
                aside.display()
            );
        }
        memory::SeedNeed::Replace(why) => anyhow::bail!(
            "memory {}: {why}; give `--memory` a new file to seed a store of this build's",
            path.display()
        ),
        memory::SeedNeed::Ready(_) | memory::SeedNeed::Empty => {}
    }
    let out = out.unwrap_or_else(|| {
        std::env::temp_dir().join(format!("convoy-seed-{}", std::process::id()))
    });
    let plan = MemoryPlan {
        writeback: margs.memory_writeback.unwrap_or(memory::Writeback::Success),
        ..MemoryPlan::of(margs, true, format).context("no memory plan")?
    };
    let mut added = 0;
    for task in TaskKind::TASKS {
        for seed in 1..=episodes {
            if shutdown.is_triggered() {
                anyhow::bail!("interrupted");
            }
            let mut sc = convoy_coordinator::cli::preset(profile, &[]);
            sc.task.kind = task;
            sc.traffic.env_vehicles = if task == TaskKind::Avoid {
                env_vehicles
            } else {
                0
            };
            sc.traffic.env_vehicles_given = true;
            sc.run.seed = u64::from(seed);
            sc.validate()?;
            let task = task.as_str();
            let opts = EpisodeOptions {
                sumo: sumo.clone(),
                memory: Some(plan.clone()),
                episode: seed,
                secure,
                shield,
                profile,
                graph_term: profile.graph_term(),
                ..EpisodeOptions::local(
                    sc,
                    "rules",
                    vec!["--llm".to_owned(), "rules".to_owned()],
                    out.join(format!("{task}-s{seed}")),
                )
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
    println!(
        "seeded {} with {added} experiences ({} scene text)",
        path.display(),
        format
    );
    Ok(std::process::ExitCode::SUCCESS)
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
        convoy_config::model::check_model_file(&reasoning.model_path(), true)?;
    }
    // Whether the memory is asked does not depend on the mode (only its timeout does).
    let uses_memory = reasoning.memory(false)?.is_some();
    // The flags eval sets for every episode itself.
    let mut own = vec![
        "--task",
        "--task-vehicle",
        "--env-vehicles",
        "--seed",
        "--out",
        "--quiet",
        "--profile",
        "--shield",
    ];
    let channels = args.grid.variants()?;
    // Every density must fit the road (the default one; a scenario given after `--`
    // is checked by its episodes).
    for &d in &args.env_vehicles {
        let mut sc = convoy_coordinator::cli::preset(args.profile, &[]);
        sc.traffic.env_vehicles = d;
        sc.traffic.env_vehicles_given = true;
        sc.validate()
            .with_context(|| format!("--env-vehicles {d}"))?;
    }
    // The runs' scene text (the profile's, or ours with `--ours` after `--`) picks the
    // memory store: one per scene format.
    let format = {
        use clap::ValueEnum as _;
        let mut ours = Vec::new();
        let mut it = args.run_args.iter();
        while let Some(a) = it.next() {
            let list = match a.strip_prefix("--ours=") {
                Some(list) => Some(list.to_owned()),
                None if a == "--ours" => it.next().cloned(),
                None => None,
            };
            for name in list.iter().flat_map(|l| l.split(',')) {
                ours.push(
                    convoy_config::PlannerSwitch::from_str(name, false)
                        .map_err(|e| anyhow::anyhow!("--ours {name} after `--`: {e}"))?,
                );
            }
        }
        args.profile.switches_with(&ours).scene_format()
    };
    let mut reasoning = reasoning;
    if let Some(c) = reasoning.calibration(format)? {
        let fitted: Vec<String> = tasks
            .iter()
            .flat_map(|t| seeds.iter().map(move |s| (*t, *s)))
            .filter(|(t, s)| c.fitted_on(*t, *s))
            .map(|(t, s)| convoy_config::calibration::episode_name(t, s))
            .collect();
        anyhow::ensure!(
            fitted.is_empty(),
            "--calibration was fitted on episodes this evaluation would run ({}): evaluate other seeds",
            fitted.join(", ")
        );
        // Every episode's run reads it, from wherever it starts.
        reasoning.calibration = reasoning
            .calibration
            .as_deref()
            .map(std::path::absolute)
            .transpose()?;
    }
    let memory = uses_memory.then(|| {
        args.memory
            .clone()
            .unwrap_or_else(|| convoy_node::paths::memory_store(format))
    });
    if channels[0].label.is_empty() {
        // No grid: the runs' own channel flags may go after `--`.
    } else {
        own.extend(["--loss", "--burst", "--delay"]);
    }
    if uses_memory {
        own.extend(["--memory", "--memory-writeback"]);
    }
    if let Some(f) = args.run_args.iter().find(|a| {
        own.iter()
            .any(|o| a.as_str() == *o || a.starts_with(&format!("{o}=")))
    }) {
        anyhow::bail!(
            "{f} after `--`: convoy eval sets it for every episode itself (give it to convoy eval)"
        );
    }
    let out = args.out.unwrap_or_else(|| results_dir("eval"));
    let mut run_args = reasoning.to_args();
    // Only what differs from `convoy run`'s defaults: a default evaluation's flag line
    // names no profile and no shield.
    if args.profile != Profile::Default {
        run_args.extend(["--profile".to_owned(), args.profile.as_str().to_owned()]);
    }
    if args.shield != convoy_config::Switch::On {
        run_args.extend(["--shield".to_owned(), args.shield.as_str().to_owned()]);
    }
    run_args.extend(args.run_args);
    let manifest_args = {
        let mut a = run_args.clone();
        a.extend(args.grid.to_args());
        a
    };
    let opts = convoy_coordinator::eval::EvalOptions {
        tasks,
        densities: args.env_vehicles,
        seeds,
        // A model episode keeps the cores busy by itself (and its deadlines are wall
        // time); rules episodes are light.
        jobs: args.jobs.unwrap_or_else(|| {
            if reasoning.llm.is_plain() {
                std::thread::available_parallelism().map_or(2, |n| n.get())
            } else {
                1
            }
        }),
        out: std::path::absolute(&out)?,
        backend: reasoning.llm.as_str().to_owned(),
        run_args,
        manifest_args,
        channels,
        shard: args.shard,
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

fn run(args: &RunArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let opts = args.episode()?;
    // A run that asks the default store for examples gets a store to ask: seeded when
    // it is missing or empty, seeded anew (the old one kept beside it) when it is of
    // another version. A store named with --memory is used as it is. SUMO is looked
    // for first: a run that cannot start says so before minutes of seeding.
    if let Some(plan) = &opts.memory {
        if opts.retrieves && args.memory.memory.is_none() && !args.deployed {
            convoy_sumo_bridge::locate::SumoBinaries::locate(opts.sumo.as_deref())?;
            memory::ensure_seeded(plan, true, "convoy", &opts)?;
        }
    }
    let outcome = episode::run_episode(&opts, shutdown)?;
    print!("{}", episode::outcome_text(&opts, &outcome));
    // A collision or a timeout is a result, not a failure of the program.
    Ok(match outcome.verdict {
        Verdict::Aborted { .. } => std::process::ExitCode::from(2),
        _ => std::process::ExitCode::SUCCESS,
    })
}
