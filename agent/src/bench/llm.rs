//! `convoy bench llm` (`convoy-agent bench-llm`): decision latency of the `local` model on a fixed set of scenes
//! recorded from a `rules` episode (avoid, 20 environment vehicles, seed 1), each asked
//! through the same prompt builder and model as in a run. The first request reads the
//! system message into the KV cache and is reported apart (`cold_ms`); the percentiles
//! are over the others, which reuse it as every decision in a run does.

use crate::reasoning::local::{LocalConfig, LocalMode, LocalModel, MODEL_NAME};
use crate::reasoning::model::ChatModel;
use crate::reasoning::prompt::{self, Mission};
use crate::reasoning::{answer, scene};
use anyhow::{Context, Result};
use convoy_node::stats::{percentile, round};
use convoy_proto::SceneDescription;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// The recorded scenes, one `SceneDescription` as JSON per line.
const SCENES: &str = include_str!("scenes.jsonl");

/// What `convoy bench llm --json` prints.
#[derive(Debug, Serialize)]
pub struct LlmBench {
    pub model: String,
    pub mode: String,
    pub threads: u32,
    pub scenes: usize,
    pub requests: usize,
    pub mean_prompt_tokens: f64,
    pub cold_ms: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// Answers that named a legal action id.
    pub legal_answers: usize,
}

/// The recorded scenes.
pub fn scenes() -> Result<Vec<SceneDescription>> {
    SCENES
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("scenes.jsonl:{}", i + 1)))
        .collect()
}

/// Asks the model about every scene `rounds` times over.
pub fn llm_bench(model: &Path, mode: LocalMode, threads: u32, rounds: usize) -> Result<LlmBench> {
    let scenes = scenes()?;
    anyhow::ensure!(!scenes.is_empty(), "the benchmark has no recorded scenes");
    let cfg = LocalConfig {
        mode,
        threads,
        ..LocalConfig::new(model.to_owned())
    };
    let mut llm = LocalModel::load(&cfg)?;
    let mission = Mission::avoid(8);
    let mut times = Vec::new();
    let mut tokens = 0u64;
    let mut legal = 0;
    for _ in 0..rounds.max(1) {
        for d in &scenes {
            let msgs = prompt::build(&mission, &scene::text(d), &[]);
            let t = Instant::now();
            let c = llm.complete(&msgs)?;
            times.push(t.elapsed().as_secs_f64() * 1000.0);
            tokens += u64::from(c.prompt_tokens);
            if answer::parse(&c.text).is_ok() {
                legal += 1;
            }
        }
    }
    let requests = times.len();
    let cold = times.remove(0);
    let warm = if times.is_empty() { vec![cold] } else { times };
    let r = |x: f64| round(x, 1);
    Ok(LlmBench {
        model: MODEL_NAME.to_owned(),
        mode: mode.as_str().to_owned(),
        threads,
        scenes: scenes.len(),
        requests,
        mean_prompt_tokens: r(tokens as f64 / requests as f64),
        cold_ms: r(cold),
        p50_ms: r(percentile(&warm, 0.5)),
        p95_ms: r(percentile(&warm, 0.95)),
        max_ms: r(percentile(&warm, 1.0)),
        mean_ms: r(warm.iter().sum::<f64>() / warm.len() as f64),
        legal_answers: legal,
    })
}
