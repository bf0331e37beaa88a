//! The reasoning flags, shared by `convoy-agent` (which builds its backend from them)
//! and `convoy run` (which hands them on to every agent it starts).

use crate::policy::{Backend, Rules};
use crate::reasoning::local::{LocalConfig, LocalMode, LocalModel, MODEL_FILE};
use crate::reasoning::model::{ModelBackend, SkipPolicy};
use crate::reasoning::prompt::Mission;
use crate::reasoning::replay::Replay;
use crate::PromptLogging;
use anyhow::Context as _;
use clap::ValueEnum;
use convoy_proto::VehicleId;
use std::path::PathBuf;

/// Decision backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Llm {
    /// SmolLM2-135M-Instruct in-process (llama.cpp), no server.
    Local,
    /// The avoid task's driving intentions applied as rules: instant, deterministic.
    Rules,
    /// Decisions read from a decision log (`--replay FILE`).
    Replay,
}

impl Llm {
    pub fn as_str(self) -> &'static str {
        match self {
            Llm::Local => "local",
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

/// How the local model answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LocalModeArg {
    /// Score the five action ids in one forward pass.
    Score,
    /// Generate a reasoning text and `#### <id>`.
    Generate,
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
    /// Longest generated answer, tokens.
    #[arg(long, default_value_t = 96)]
    pub llm_max_tokens: u32,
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
            "--llm-max-tokens".to_owned(),
            self.llm_max_tokens.to_string(),
            "--reask-after".to_owned(),
            self.reask_after.to_string(),
            "--log-prompts".to_owned(),
            match self.log_prompts {
                LogPrompts::Full => "full",
                LogPrompts::Hash => "hash",
            }
            .to_owned(),
        ];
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

    /// The backend of vehicle `id`.
    pub fn backend(&self, id: &VehicleId) -> anyhow::Result<Box<dyn Backend>> {
        Ok(match self.llm {
            Llm::Rules => Box::new(Rules::new()),
            Llm::Replay => {
                let path = self
                    .replay
                    .as_ref()
                    .context("--llm replay needs --replay FILE (a decisions.jsonl)")?;
                Box::new(Replay::load(path, id)?)
            }
            Llm::Local => {
                let cfg = LocalConfig {
                    threads: self.llm_threads,
                    mode: match self.local_mode {
                        LocalModeArg::Score => LocalMode::Score,
                        LocalModeArg::Generate => LocalMode::Generate,
                    },
                    max_tokens: self.llm_max_tokens,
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

/// `$CONVOY_CACHE/models/<file>`, `$CONVOY_CACHE` defaulting to `~/.cache/convoy`.
pub fn default_model_path() -> PathBuf {
    cache_dir().join("models").join(MODEL_FILE)
}

/// The setup's cache folder.
pub fn cache_dir() -> PathBuf {
    if let Some(c) = std::env::var_os("CONVOY_CACHE") {
        return PathBuf::from(c);
    }
    let home = std::env::var_os("HOME").map_or_else(|| PathBuf::from("."), PathBuf::from);
    home.join(".cache").join("convoy")
}
