//! `convoy-memory`: the shared memory service of one run, and the tools that open its
//! store (`stats`, `export`, `import`, `bench`; `convoy memory …` and `convoy bench
//! memory` hand on to them). Normally started by `convoy run`; start it yourself (same
//! `--run` and `--connect` as the run's other processes) for a fleet you launch by hand
//! or in containers.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use convoy_memory::embed::{self, EmbedderArgs};
use convoy_memory::service::{self, Exit};
use convoy_memory::{Store, StoreError};
use convoy_memory_client::scene_format_arg;
use convoy_node::{BusArgs, Shutdown};
use convoy_proto::{RunId, SceneFormat};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The shared memory over Zenoh: retrieve, add, count.
#[derive(Debug, Parser)]
#[command(
    name = "convoy-memory",
    version,
    args_override_self = true,
    args_conflicts_with_subcommands = true
)]
struct Args {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// The store file (created if missing; default $CONVOY_CACHE/memory.redb, or
    /// memory-reference.redb for `--scene-format reference`).
    #[arg(long, env = "CONVOY_MEMORY")]
    store: Option<PathBuf>,
    /// The scene text the store's experiences are written in: `ours` or `reference`
    /// (what `--profile reference` writes). A store of the other is refused, and so is
    /// every request in the other.
    #[arg(long, default_value = "ours", value_parser = scene_format_arg)]
    scene_format: SceneFormat,
    /// A store to start from when `--store` does not exist yet: copied to it once (the
    /// compose fleet's volume, seeded from the host's `convoy memory seed`).
    #[arg(long)]
    seed: Option<PathBuf>,
    /// Run id: scopes the key expressions.
    #[arg(long, env = "CONVOY_RUN")]
    run: Option<RunId>,
    #[command(flatten)]
    bus: BusArgs,
    /// Exit when the run's coordinator is gone (set by `convoy run`).
    #[arg(long)]
    follow_coordinator: bool,
    #[command(flatten)]
    embedder: EmbedderArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Experiences per pool, and the store's embedder.
    Stats {
        /// The memory store (default: the default store of `--scene-format`).
        #[arg(long, env = "CONVOY_MEMORY")]
        memory: Option<PathBuf>,
        /// Whose default store, when `--memory` is not given: `ours` or `reference`.
        #[arg(long, default_value = "ours", value_parser = scene_format_arg)]
        scene_format: SceneFormat,
        /// Print the counts as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Every experience as JSON lines (a header line, then one per line).
    Export {
        #[arg(long, env = "CONVOY_MEMORY")]
        memory: Option<PathBuf>,
        /// Whose default store, when `--memory` is not given: `ours` or `reference`.
        #[arg(long, default_value = "ours", value_parser = scene_format_arg)]
        scene_format: SceneFormat,
        /// Output file (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Adds the experiences of a JSONL file; bad lines are reported and skipped.
    Import {
        /// The JSONL file (`-`: standard input).
        file: PathBuf,
        #[arg(long, env = "CONVOY_MEMORY")]
        memory: Option<PathBuf>,
        /// The scene text of a new store (and whose default path, when `--memory` is not
        /// given); an existing store keeps its own. Without it, the one the file's
        /// header names (`ours` for standard input or a file without one). The file's
        /// lines under a header of another format than the store's are refused.
        #[arg(long, value_parser = scene_format_arg)]
        scene_format: Option<SceneFormat>,
        #[command(flatten)]
        embedder: EmbedderArgs,
    },
    /// Retrieval latency and add throughput of the service, over Zenoh.
    Bench {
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
        embedder: EmbedderArgs,
    },
}

fn main() -> std::process::ExitCode {
    convoy_node::bus::size_runtime();
    convoy_node::telemetry::init("convoy-memory");
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("convoy-memory: error: {e:#}");
            // A store of another version says so by its exit status too, for `convoy
            // run`, which re-seeds its default store then.
            if e.downcast_ref::<StoreError>()
                .is_some_and(StoreError::other_version)
            {
                std::process::ExitCode::from(convoy_proto::OTHER_VERSION_EXIT)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

fn real_main() -> Result<std::process::ExitCode> {
    let args: Args = convoy_node::args::parse();
    let shutdown = Shutdown::on_signals().context("cannot install signal handlers")?;
    if let Some(cmd) = args.cmd {
        return tool(cmd, &shutdown);
    }
    let run = args.run.context("--run (or CONVOY_RUN) is required")?;
    let embedder = embed::load(&args.embedder)?;
    let path = args
        .store
        .unwrap_or_else(|| convoy_node::paths::memory_store(args.scene_format));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    if let Some(seed) = &args.seed {
        seed_once(seed, &path)?;
    }
    let store = Store::open(&path, &embedder.info(), args.scene_format)?;
    let (exit, stats) = service::serve(
        store,
        embedder,
        &args.bus.config("memory")?,
        &run,
        args.follow_coordinator,
        &shutdown,
    )?;
    if exit == Exit::CoordinatorGone {
        tracing::warn!("the coordinator is gone: exiting");
    }
    tracing::info!(?stats, "bye");
    Ok(std::process::ExitCode::SUCCESS)
}

/// Copies `seed` to `store` when `store` does not exist yet (through a temporary file
/// renamed into place, so that a crash leaves no half store).
fn seed_once(seed: &Path, store: &Path) -> Result<()> {
    if store.exists() {
        return Ok(());
    }
    if !seed.is_file() {
        tracing::warn!(seed = %seed.display(), "no seed store: starting empty");
        return Ok(());
    }
    let part = store.with_extension("redb.part");
    std::fs::copy(seed, &part)
        .with_context(|| format!("cannot copy {} to {}", seed.display(), part.display()))?;
    std::fs::File::open(&part)?.sync_all()?;
    std::fs::rename(&part, store).with_context(|| format!("cannot create {}", store.display()))?;
    tracing::info!(seed = %seed.display(), store = %store.display(), "seeded the store");
    Ok(())
}

/// Opens the store at `path` with the embedder it was built with (for stats and export:
/// no embedder is loaded). A store in use by a running service is refused clearly.
fn open_existing(path: &Path) -> Result<Store> {
    if !path.is_file() {
        anyhow::bail!(
            "no memory store at {} (a run with the memory, or `convoy memory seed`, creates it)",
            path.display()
        );
    }
    let (info, format) = Store::identity_of(path)?;
    Store::open(path, &info, format).context("cannot open the memory store")
}

fn tool(cmd: Cmd, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    let store_path = |m: Option<PathBuf>, f: SceneFormat| {
        m.unwrap_or_else(|| convoy_node::paths::memory_store(f))
    };
    match cmd {
        Cmd::Stats {
            memory,
            scene_format,
            json,
        } => {
            let path = store_path(memory, scene_format);
            let store = open_existing(&path)?;
            let c = service::counts(&store);
            if json {
                println!("{}", serde_json::to_string(&c)?);
            } else {
                println!(
                    "memory {} ({} embeddings, dimension {}; {} scene text)",
                    path.display(),
                    c.embedder,
                    c.dim,
                    c.format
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
        Cmd::Export {
            memory,
            scene_format,
            out,
        } => {
            let path = store_path(memory, scene_format);
            let store = open_existing(&path)?;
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
        Cmd::Import {
            file,
            memory,
            scene_format,
            embedder,
        } => {
            let scene_format = match scene_format {
                Some(f) => f,
                None => file_format(&file)?,
            };
            return import(
                &file,
                &store_path(memory, scene_format),
                scene_format,
                &embedder,
            );
        }
        Cmd::Bench {
            json,
            sizes,
            queries,
            out,
            embedder,
        } => {
            let out = out.unwrap_or_else(|| {
                std::env::temp_dir().join(format!("convoy-bench-memory-{}", std::process::id()))
            });
            let figures =
                convoy_memory::bench::memory_bench(&out, &embedder, &sizes, queries, shutdown)?;
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            }
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// The scene format an import without `--scene-format` takes: the file's header's.
fn file_format(file: &Path) -> Result<SceneFormat> {
    if file.as_os_str() == "-" {
        return Ok(SceneFormat::Ours);
    }
    let f = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
    let found = convoy_memory::jsonl::header_format(&mut std::io::BufReader::new(f))
        .with_context(|| format!("cannot read {}", file.display()))?;
    Ok(match found {
        Some(format) => {
            eprintln!(
                "{}: the header names the {format} scene text",
                file.display()
            );
            format
        }
        None => SceneFormat::Ours,
    })
}

fn import(
    file: &Path,
    path: &Path,
    format: SceneFormat,
    flags: &EmbedderArgs,
) -> Result<std::process::ExitCode> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    // The store's own embedder if it exists, else the flags'.
    let mut embedder = embed::load(flags);
    // An existing store keeps its own format.
    let (info, format) = if path.is_file() {
        Store::identity_of(path)?
    } else {
        match &embedder {
            Ok(e) => (e.info(), format),
            Err(e) => anyhow::bail!("cannot create {}: {e}", path.display()),
        }
    };
    let mut store = Store::open(path, &info, format)?;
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
        let f =
            std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
        convoy_memory::jsonl::import(&mut store, embedder_ref, &mut std::io::BufReader::new(f))?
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
    Ok(if report.bad.is_empty() {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    })
}
