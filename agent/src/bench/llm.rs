//! `convoy bench llm` (`convoy-agent bench-llm`): decision latency of the `local` model on
//! a fixed set of scenes recorded from a `rules` episode (avoid, 20 environment vehicles,
//! seed 1), each asked through the same prompt builder and model as in a run, zero-shot
//! and with `--few-shot` examples (three by default, as a run) from the shared memory.
//!
//! The scenes are asked one vehicle at a time, in step order, as each agent asks its own
//! model in a run. For the few-shot setting the benchmark starts the run's memory service
//! (`convoy-memory`, beside this binary) on the store on a loopback Zenoh endpoint and
//! takes the examples through the same [`MemoryExamples`] as an agent, so the prompts and
//! what the model's KV cache keeps of them are a run's. The first request of a setting
//! reads the system message into the cache and is reported apart (`cold_ms`); the
//! percentiles are over the others.

use crate::memory::MemoryExamples;
use crate::reasoning::local::{LocalConfig, LocalMode, LocalModel, MODEL_NAME};
use crate::reasoning::model::{ChatModel, ExampleSource};
use crate::reasoning::prompt::{self, Mission};
use crate::reasoning::{answer, scene};
use anyhow::{Context, Result};
use convoy_memory_client::MemoryClient;
use convoy_node::bus::{free_port, BusConfig};
use convoy_node::stats::{percentile, round};
use convoy_proto::{keys, RunId, SceneDescription, TaskKind};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The recorded scenes, one `SceneDescription` as JSON per line.
const SCENES: &str = include_str!("scenes.jsonl");

/// What `convoy bench llm --json` prints.
#[derive(Debug, Serialize)]
pub struct LlmBench {
    pub model: String,
    pub mode: String,
    pub threads: u32,
    pub scenes: usize,
    pub rounds: usize,
    pub zero_shot: Setting,
    /// With the memory's examples (`null` with `--few-shot 0`).
    pub few_shot: Option<Setting>,
}

/// The figures of one prompt setting.
#[derive(Debug, Serialize)]
pub struct Setting {
    /// Examples asked for per prompt.
    pub examples: u32,
    pub requests: usize,
    pub mean_prompt_tokens: f64,
    /// Prompt tokens the model kept from its previous prompt (KV cache), on average.
    pub mean_cached_tokens: f64,
    /// Prompt tokens it read, on average: what costs.
    pub mean_read_tokens: f64,
    pub cold_ms: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// The memory's answer time per request, ms (0 zero-shot).
    pub mean_retrieval_ms: f64,
    /// Answers that named a legal action id.
    pub legal_answers: usize,
}

/// The recorded scenes, one vehicle's after another's, each vehicle's in step order.
pub fn scenes() -> Result<Vec<SceneDescription>> {
    let mut scenes: Vec<SceneDescription> = SCENES
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("scenes.jsonl:{}", i + 1)))
        .collect::<Result<_>>()?;
    // Stable: a vehicle's scenes keep their recorded order.
    scenes.sort_by(|a, b| a.ego.id.cmp(&b.ego.id));
    Ok(scenes)
}

/// What the benchmark measures with.
#[derive(Debug, Clone)]
pub struct LlmBenchConfig {
    pub model: PathBuf,
    pub mode: LocalMode,
    pub threads: u32,
    pub rounds: usize,
    /// Examples per prompt in the few-shot setting; 0: zero-shot only.
    pub few_shot: u32,
    /// The memory store the examples come from.
    pub store: PathBuf,
}

/// Asks the model about every scene `rounds` times over, zero-shot and few-shot.
pub fn llm_bench(cfg: &LlmBenchConfig) -> Result<LlmBench> {
    let scenes = scenes()?;
    anyhow::ensure!(!scenes.is_empty(), "the benchmark has no recorded scenes");
    let local = LocalConfig {
        mode: cfg.mode,
        threads: cfg.threads,
        ..LocalConfig::new(cfg.model.clone())
    };
    // The store is checked first, so that a missing one is said before minutes of
    // zero-shot requests; the service idles meanwhile.
    let memory = match cfg.few_shot {
        0 => None,
        _ => Some(BenchMemory::start(&cfg.store)?),
    };
    let zero_shot = setting(&mut LocalModel::load(&local)?, &scenes, cfg.rounds, None)?;
    let few_shot = match &memory {
        None => None,
        Some(memory) => {
            let mut examples = MemoryExamples::new(
                memory.client.clone(),
                cfg.few_shot,
                convoy_proto::SceneFormat::Ours,
            );
            // A fresh cache, as a new agent's.
            Some(setting(
                &mut LocalModel::load(&local)?,
                &scenes,
                cfg.rounds,
                Some((cfg.few_shot, &mut examples)),
            )?)
        }
    };
    Ok(LlmBench {
        model: MODEL_NAME.to_owned(),
        mode: cfg.mode.as_str().to_owned(),
        threads: cfg.threads,
        scenes: scenes.len(),
        rounds: cfg.rounds.max(1),
        zero_shot,
        few_shot,
    })
}

fn setting(
    llm: &mut LocalModel,
    scenes: &[SceneDescription],
    rounds: usize,
    mut examples: Option<(u32, &mut MemoryExamples)>,
) -> Result<Setting> {
    let mission = Mission::avoid(8);
    let (mut times, mut retrieval) = (Vec::new(), Vec::new());
    let (mut tokens, mut cached) = (0u64, 0u64);
    let mut legal = 0;
    for _ in 0..rounds.max(1) {
        for d in scenes {
            let text = scene::text(d);
            let shown = match examples.as_mut() {
                None => Vec::new(),
                Some((_, source)) => {
                    let t = Instant::now();
                    let got = source
                        .examples(TaskKind::Avoid, &text)
                        .map_err(|e| anyhow::anyhow!("the memory gave no examples: {e}"))?;
                    retrieval.push(t.elapsed().as_secs_f64() * 1000.0);
                    got
                }
            };
            let msgs = prompt::build(&mission, &text, &shown);
            let t = Instant::now();
            let c = llm.complete(&msgs)?;
            times.push(t.elapsed().as_secs_f64() * 1000.0);
            tokens += u64::from(c.prompt_tokens);
            cached += u64::from(c.cached_tokens);
            if answer::parse(&c.text).is_ok() {
                legal += 1;
            }
        }
    }
    let requests = times.len();
    let cold = times.remove(0);
    let warm = if times.is_empty() { vec![cold] } else { times };
    let r = |x: f64| round(x, 1);
    let per = |n: u64| r(n as f64 / requests as f64);
    Ok(Setting {
        examples: examples.map_or(0, |(k, _)| k),
        requests,
        mean_prompt_tokens: per(tokens),
        mean_cached_tokens: per(cached),
        mean_read_tokens: per(tokens - cached.min(tokens)),
        cold_ms: r(cold),
        p50_ms: r(percentile(&warm, 0.5)),
        p95_ms: r(percentile(&warm, 0.95)),
        max_ms: r(percentile(&warm, 1.0)),
        mean_ms: r(warm.iter().sum::<f64>() / warm.len() as f64),
        mean_retrieval_ms: if retrieval.is_empty() {
            0.0
        } else {
            r(retrieval.iter().sum::<f64>() / retrieval.len() as f64)
        },
        legal_answers: legal,
    })
}

/// The memory service the few-shot setting asks, on a loopback endpoint of its own;
/// stopped when dropped, and following this process as a run's memory follows its
/// coordinator (it exits when this process's liveliness token goes, also on a kill).
struct BenchMemory {
    child: Child,
    client: MemoryClient,
    _token: zenoh::liveliness::LivelinessToken,
    _session: zenoh::Session,
}

impl BenchMemory {
    fn start(store: &Path) -> Result<Self> {
        anyhow::ensure!(
            store.is_file(),
            "no memory store at {}: run `convoy memory seed` (or `convoy bench llm --few-shot 0`)",
            store.display()
        );
        let port = free_port().context("no free loopback port for the benchmark's bus")?;
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let session = BusConfig {
            listen: vec![endpoint.clone()],
            ..BusConfig::default()
        }
        .open()?;
        let run: RunId = format!("bench-llm-{}", std::process::id())
            .parse()
            .map_err(|e| anyhow::anyhow!("run id: {e}"))?;
        let token = session
            .liveliness()
            .declare_token(keys::coordinator_alive(&run))
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let exe = std::env::current_exe().context("cannot find the running executable")?;
        let bin = exe.with_file_name("convoy-memory");
        let child = Command::new(&bin)
            .args(["--run", run.as_str(), "--connect", &endpoint, "--store"])
            .arg(store)
            .arg("--follow-coordinator")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("cannot start {}", bin.display()))?;
        let mut memory = Self {
            child,
            client: MemoryClient::new(session.clone(), run, Duration::from_secs(10)),
            _token: token,
            _session: session,
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        let counts = loop {
            if let Ok(Some(status)) = memory.child.try_wait() {
                anyhow::bail!("the memory service exited ({status})");
            }
            match memory.client.count() {
                Ok(c) => break c,
                Err(e) if Instant::now() >= deadline => {
                    anyhow::bail!(
                        "the memory service did not answer within 60 s: {}",
                        e.reason()
                    )
                }
                Err(_) => std::thread::sleep(Duration::from_millis(100)),
            }
        };
        anyhow::ensure!(
            counts.avoid > 0,
            "the memory store {} holds no avoid experiences: run `convoy memory seed`",
            store.display()
        );
        Ok(memory)
    }
}

impl Drop for BenchMemory {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
