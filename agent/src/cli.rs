//! The reasoning flags, shared by `convoy-agent` (which builds its backend from them)
//! and `convoy run` (which hands them on to every agent it starts).

use crate::params::GraphTerm;
use crate::policy::{Backend, Rules};
use crate::reasoning::local::{LocalConfig, LocalMode, LocalModel, MODEL_FILE};
use crate::reasoning::model::{ModelBackend, SkipPolicy};
use crate::reasoning::openai::{OpenAi, OpenAiConfig};
use crate::reasoning::prompt::Mission;
use crate::reasoning::replay::Replay;
use crate::{MemorySettings, PromptLogging};
use clap::ValueEnum;
use convoy_proto::VehicleId;
use std::path::PathBuf;

/// Decision backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Llm {
    /// SmolLM2-135M-Instruct in-process (llama.cpp), no server.
    Local,
    /// Any OpenAI-compatible chat-completions endpoint (`--llm-url`, `--llm-model`).
    Openai,
    /// The avoid task's driving intentions applied as rules: instant, deterministic.
    Rules,
    /// Decisions read from a decision log (`--replay FILE`).
    Replay,
}

impl Llm {
    pub fn as_str(self) -> &'static str {
        match self {
            Llm::Local => "local",
            Llm::Openai => "openai",
            Llm::Rules => "rules",
            Llm::Replay => "replay",
        }
    }
}

/// An on/off flag value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

/// How the planner's graph term combines its slot errors ([`GraphTerm`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GraphTermArg {
    /// The mean over the used slots, as the authors' code (the paper's numbers).
    Mean,
    /// The sum, as the paper's equation: settles formations sooner.
    Sum,
    /// Ours: the weighted mean error, driven with a speed offset that can be taken back
    /// without overshoot: settles formations soonest.
    Shaped,
}

impl From<GraphTermArg> for GraphTerm {
    fn from(a: GraphTermArg) -> Self {
        match a {
            GraphTermArg::Mean => GraphTerm::Mean,
            GraphTermArg::Sum => GraphTerm::Sum,
            GraphTermArg::Shaped => GraphTerm::Shaped,
        }
    }
}

/// How the local model answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LocalModeArg {
    /// Score the five action ids in one forward pass.
    Score,
    /// Generate a reasoning text and `#### <id>`.
    Generate,
}

impl From<LocalModeArg> for LocalMode {
    fn from(m: LocalModeArg) -> Self {
        match m {
            LocalModeArg::Score => LocalMode::Score,
            LocalModeArg::Generate => LocalMode::Generate,
        }
    }
}

/// How decision logs keep prompts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogPrompts {
    Full,
    Hash,
}

/// Everything about how a CAV decides.
#[derive(Debug, Clone, clap::Args)]
pub struct ReasoningArgs {
    /// Decision backend.
    #[arg(long, value_enum, default_value = "local")]
    pub llm: Llm,
    /// The local model file (default: $CONVOY_CACHE/models/SmolLM2-135M-Instruct.Q4_1.gguf,
    /// $CONVOY_CACHE defaulting to ~/.cache/convoy; scripts/setup fetches it there).
    #[arg(long, env = "CONVOY_LOCAL_MODEL")]
    pub model: Option<PathBuf>,
    /// CPU threads of each agent's local model.
    #[arg(long, default_value_t = 1)]
    pub llm_threads: u32,
    /// How the local model answers.
    #[arg(long, value_enum, default_value = "score")]
    pub local_mode: LocalModeArg,
    /// Longest generated answer, tokens (local: 96 when unset; openai: 256).
    #[arg(long)]
    pub llm_max_tokens: Option<u32>,
    /// The API root of an OpenAI-compatible endpoint (`--llm openai`), e.g. Ollama's
    /// `http://localhost:11434/v1`. The key comes from CONVOY_LLM_API_KEY or
    /// OPENAI_API_KEY.
    #[arg(long)]
    pub llm_url: Option<String>,
    /// The model to ask at `--llm-url` (e.g. `llama3.3`).
    #[arg(long)]
    pub llm_model: Option<String>,
    /// Sampling temperature of `--llm openai`.
    #[arg(long, default_value_t = 0.0)]
    pub llm_temperature: f32,
    /// Deadline of one request to the endpoint, seconds. With the retries and one
    /// checker re-prompt, a decision's worst case stays under the decision deadline.
    #[arg(long, default_value_t = 20.0)]
    pub llm_timeout: f64,
    /// Further requests after a transport error, HTTP 429 or 5xx (not after a timeout).
    #[arg(long, default_value_t = 1)]
    pub llm_retries: u32,
    /// Do not ask the model again while the scene has not changed materially (the
    /// decision keeps the targets and is logged as `skipped`). Default: on for `local`,
    /// off otherwise.
    #[arg(long, value_enum)]
    pub skip_unchanged: Option<Switch>,
    /// With --skip-unchanged, ask again anyway after this many steps.
    #[arg(long, default_value_t = 40)]
    pub reask_after: u64,
    /// The decision log to replay (`--llm replay`).
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// Whether decision logs keep whole prompts or their sha256.
    #[arg(long, value_enum, default_value = "full")]
    pub log_prompts: LogPrompts,
    /// Few-shot examples per model decision, retrieved from the shared memory (the
    /// paper's k = 3); 0 decides zero-shot and does not use the memory.
    #[arg(long, default_value_t = 3)]
    pub few_shot: u32,
    /// Longest wait for the memory's examples, seconds; past it, or with the memory
    /// down, the decision goes zero-shot (counted as a memory miss).
    #[arg(long, default_value_t = 2.0)]
    pub memory_timeout: f64,
}

impl ReasoningArgs {
    /// The flags again, for an agent's command line.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            "--llm".to_owned(),
            self.llm.as_str().to_owned(),
            "--llm-threads".to_owned(),
            self.llm_threads.to_string(),
            "--local-mode".to_owned(),
            match self.local_mode {
                LocalModeArg::Score => "score",
                LocalModeArg::Generate => "generate",
            }
            .to_owned(),
            "--llm-temperature".to_owned(),
            self.llm_temperature.to_string(),
            "--llm-timeout".to_owned(),
            self.llm_timeout.to_string(),
            "--llm-retries".to_owned(),
            self.llm_retries.to_string(),
            "--reask-after".to_owned(),
            self.reask_after.to_string(),
            "--few-shot".to_owned(),
            self.few_shot.to_string(),
            "--memory-timeout".to_owned(),
            self.memory_timeout.to_string(),
            "--log-prompts".to_owned(),
            match self.log_prompts {
                LogPrompts::Full => "full",
                LogPrompts::Hash => "hash",
            }
            .to_owned(),
        ];
        if let Some(n) = self.llm_max_tokens {
            a.extend(["--llm-max-tokens".to_owned(), n.to_string()]);
        }
        if let Some(u) = &self.llm_url {
            a.extend(["--llm-url".to_owned(), u.clone()]);
        }
        if let Some(m) = &self.llm_model {
            a.extend(["--llm-model".to_owned(), m.clone()]);
        }
        if let Some(m) = &self.model {
            a.extend(["--model".to_owned(), m.display().to_string()]);
        }
        if let Some(s) = self.skip_unchanged {
            a.extend([
                "--skip-unchanged".to_owned(),
                if s == Switch::On { "on" } else { "off" }.to_owned(),
            ]);
        }
        if let Some(r) = &self.replay {
            a.extend(["--replay".to_owned(), r.display().to_string()]);
        }
        a
    }

    /// The local model's path: `--model`, else the setup's cache folder.
    pub fn model_path(&self) -> PathBuf {
        self.model.clone().unwrap_or_else(default_model_path)
    }

    pub fn prompt_logging(&self) -> PromptLogging {
        match self.log_prompts {
            LogPrompts::Full => PromptLogging::Full,
            LogPrompts::Hash => PromptLogging::Hash,
        }
    }

    fn skip(&self, default_on: bool) -> SkipPolicy {
        let on = self.skip_unchanged.map_or(default_on, |s| s == Switch::On);
        SkipPolicy {
            unchanged: on,
            reask_after: self.reask_after,
        }
    }

    /// Whether the backend asks a language model (and so can use few-shot examples).
    pub fn uses_model(&self) -> bool {
        matches!(self.llm, Llm::Local | Llm::Openai)
    }

    /// How agents ask the memory: `None` with `--few-shot 0` or a backend that asks no
    /// model.
    pub fn memory(&self) -> Result<Option<MemorySettings>, CliError> {
        if self.few_shot == 0 || !self.uses_model() {
            return Ok(None);
        }
        if self.few_shot > convoy_memory::service::MAX_K {
            return Err(CliError::Flag(format!(
                "--few-shot {}: at most {}",
                self.few_shot,
                convoy_memory::service::MAX_K
            )));
        }
        let timeout = std::time::Duration::try_from_secs_f64(self.memory_timeout)
            .ok()
            .filter(|d| !d.is_zero())
            .ok_or_else(|| {
                CliError::Flag(format!(
                    "--memory-timeout {}: not a positive duration",
                    self.memory_timeout
                ))
            })?;
        Ok(Some(MemorySettings {
            few_shot: self.few_shot,
            timeout,
        }))
    }

    /// The endpoint settings of `--llm openai`.
    pub fn openai_config(&self) -> Result<OpenAiConfig, CliError> {
        let bad = |s: String| CliError::Flag(s);
        let url = self.llm_url.clone().ok_or_else(|| {
            bad("--llm openai needs --llm-url (e.g. http://localhost:11434/v1)".into())
        })?;
        let model = self
            .llm_model
            .clone()
            .ok_or_else(|| bad("--llm openai needs --llm-model (e.g. llama3.3)".into()))?;
        let timeout = std::time::Duration::try_from_secs_f64(self.llm_timeout)
            .ok()
            .filter(|d| !d.is_zero())
            .ok_or_else(|| {
                bad(format!(
                    "--llm-timeout {}: not a positive duration",
                    self.llm_timeout
                ))
            })?;
        if !(self.llm_temperature.is_finite() && (0.0..=2.0).contains(&self.llm_temperature)) {
            return Err(bad(format!(
                "--llm-temperature {}: must be in 0-2",
                self.llm_temperature
            )));
        }
        if self.llm_max_tokens == Some(0) {
            return Err(bad("--llm-max-tokens 0: the model could not answer".into()));
        }
        Ok(OpenAiConfig {
            api_key: OpenAiConfig::api_key_from_env(),
            temperature: self.llm_temperature,
            max_tokens: self.llm_max_tokens.unwrap_or(256),
            timeout,
            retries: self.llm_retries,
            ..OpenAiConfig::new(url, model)
        })
    }

    /// The backend of vehicle `id`.
    pub fn backend(&self, id: &VehicleId) -> Result<Box<dyn Backend>, CliError> {
        Ok(match self.llm {
            Llm::Rules => Box::new(Rules::new()),
            Llm::Replay => {
                let path = self.replay.as_ref().ok_or_else(|| {
                    CliError::Flag("--llm replay needs --replay FILE (a decisions.jsonl)".into())
                })?;
                Box::new(Replay::load(path, id)?)
            }
            Llm::Openai => {
                let config = self.openai_config()?;
                let model = OpenAi::new(config).map_err(CliError::Endpoint)?;
                Box::new(ModelBackend::new(
                    "openai",
                    model,
                    Mission::avoid(8),
                    self.skip(false),
                ))
            }
            Llm::Local => {
                if self.llm_max_tokens == Some(0) {
                    return Err(CliError::Flag(
                        "--llm-max-tokens 0: the model could not answer".into(),
                    ));
                }
                let cfg = LocalConfig {
                    threads: self.llm_threads,
                    mode: self.local_mode.into(),
                    max_tokens: self.llm_max_tokens.unwrap_or(96),
                    ..LocalConfig::new(self.model_path())
                };
                let model = LocalModel::load(&cfg)?;
                Box::new(ModelBackend::new(
                    "local",
                    model,
                    Mission::avoid(8),
                    self.skip(true),
                ))
            }
        })
    }
}

/// Why a backend cannot be built from the flags.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("{0}")]
    Flag(String),
    #[error(transparent)]
    Local(#[from] crate::reasoning::local::LocalError),
    #[error(transparent)]
    Replay(#[from] crate::reasoning::replay::ReplayError),
    #[error("--llm openai: {0}")]
    Endpoint(crate::reasoning::model::ModelError),
}

/// `$CONVOY_CACHE/models/<file>`, `$CONVOY_CACHE` defaulting to `~/.cache/convoy`.
pub fn default_model_path() -> PathBuf {
    cache_dir().join("models").join(MODEL_FILE)
}

pub use convoy_node::paths::cache_dir;
