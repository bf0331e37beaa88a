//! Embedders: a scene description in, a vector out. The service owns the embedder, so
//! every vector in a store comes from one model ([`crate::EmbedderInfo`] is recorded in
//! the store and checked on open).
//!
//! - [`minilm`]: all-MiniLM-L6-v2 in-process (candle), the default.
//! - [`openai`]: any OpenAI-compatible `/v1/embeddings` endpoint (Ollama, vLLM, OpenAI).

pub mod minilm;
pub mod openai;

use crate::store::EmbedderInfo;

/// Why an embedder could not load or embed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EmbedError {
    /// The model files are missing or bad, or the endpoint cannot be set up.
    #[error("cannot load the embedder: {0}")]
    Load(String),
    /// The endpoint did not answer usefully (timeout, transport, HTTP status, malformed).
    #[error("embedding endpoint: {0}")]
    Endpoint(String),
    /// The model failed on this input.
    #[error("embedding failed: {0}")]
    Engine(String),
}

/// A sentence embedder.
pub trait Embedder: Send {
    /// Its name and dimension, as recorded in the store (`minilm`, 384).
    fn info(&self) -> EmbedderInfo;
    /// One vector of [`EmbedderInfo::dim`] values per text, in order.
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, EmbedError>;
}

/// The embedder flags, shared by `convoy-memory` and `convoy memory`.
#[derive(Debug, Clone, clap::Args)]
pub struct EmbedderArgs {
    /// Sentence embedder: `minilm` (all-MiniLM-L6-v2 in-process) or `openai` (an
    /// OpenAI-compatible `/v1/embeddings` endpoint, e.g. Ollama's).
    #[arg(long, value_enum, default_value = "minilm")]
    pub embedder: EmbedderKind,
    /// The all-MiniLM-L6-v2 folder (default: $CONVOY_CACHE/models/all-MiniLM-L6-v2, where
    /// scripts/setup unpacks it).
    #[arg(long, env = "CONVOY_EMBEDDER_DIR")]
    pub embedder_dir: Option<std::path::PathBuf>,
    /// The API root of `--embedder openai`, e.g. `http://localhost:11434/v1`. The key
    /// comes from CONVOY_LLM_API_KEY or OPENAI_API_KEY.
    #[arg(long)]
    pub embed_url: Option<String>,
    /// The embedding model at `--embed-url` (e.g. `mxbai-embed-large`, the paper's).
    #[arg(long)]
    pub embed_model: Option<String>,
    /// Deadline of one embedding request, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub embed_timeout: f64,
}

/// Embedders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EmbedderKind {
    Minilm,
    Openai,
}

impl EmbedderArgs {
    /// The flags again, for a `convoy-memory` command line.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            "--embedder".to_owned(),
            match self.embedder {
                EmbedderKind::Minilm => "minilm",
                EmbedderKind::Openai => "openai",
            }
            .to_owned(),
            "--embed-timeout".to_owned(),
            self.embed_timeout.to_string(),
        ];
        if let Some(d) = &self.embedder_dir {
            a.extend(["--embedder-dir".to_owned(), d.display().to_string()]);
        }
        if let Some(u) = &self.embed_url {
            a.extend(["--embed-url".to_owned(), u.clone()]);
        }
        if let Some(m) = &self.embed_model {
            a.extend(["--embed-model".to_owned(), m.clone()]);
        }
        a
    }

    /// Loads the embedder (for `openai`, one request finds its dimension).
    pub fn load(&self) -> Result<Box<dyn Embedder>, EmbedError> {
        match self.embedder {
            EmbedderKind::Minilm => {
                let dir = self
                    .embedder_dir
                    .clone()
                    .unwrap_or_else(|| convoy_node::paths::model_path(minilm::FOLDER));
                Ok(Box::new(minilm::MiniLm::load(&dir)?))
            }
            EmbedderKind::Openai => {
                let url = self.embed_url.clone().ok_or_else(|| {
                    EmbedError::Load("--embedder openai needs --embed-url".into())
                })?;
                let model = self.embed_model.clone().ok_or_else(|| {
                    EmbedError::Load("--embedder openai needs --embed-model".into())
                })?;
                let timeout = std::time::Duration::try_from_secs_f64(self.embed_timeout)
                    .ok()
                    .filter(|d| !d.is_zero())
                    .ok_or_else(|| {
                        EmbedError::Load(format!(
                            "--embed-timeout {}: not a positive duration",
                            self.embed_timeout
                        ))
                    })?;
                let config = openai::OpenAiEmbedConfig {
                    api_key: openai::OpenAiEmbedConfig::api_key_from_env(),
                    timeout,
                    ..openai::OpenAiEmbedConfig::new(url, model)
                };
                Ok(Box::new(openai::OpenAiEmbedder::connect(config)?))
            }
        }
    }
}
