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

pub use convoy_memory_client::embedder::{EmbedderArgs, EmbedderKind};

/// Loads the embedder the flags name (for `openai`, one request finds its dimension).
pub fn load(args: &EmbedderArgs) -> Result<Box<dyn Embedder>, EmbedError> {
    match args.embedder {
        EmbedderKind::Minilm => {
            let dir = args
                .embedder_dir
                .clone()
                .unwrap_or_else(|| convoy_node::paths::model_path(minilm::FOLDER));
            Ok(Box::new(minilm::MiniLm::load(&dir)?))
        }
        EmbedderKind::Openai => {
            let url = args
                .embed_url
                .clone()
                .ok_or_else(|| EmbedError::Load("--embedder openai needs --embed-url".into()))?;
            let model = args
                .embed_model
                .clone()
                .ok_or_else(|| EmbedError::Load("--embedder openai needs --embed-model".into()))?;
            let timeout = std::time::Duration::try_from_secs_f64(args.embed_timeout)
                .ok()
                .filter(|d| !d.is_zero())
                .ok_or_else(|| {
                    EmbedError::Load(format!(
                        "--embed-timeout {}: not a positive duration",
                        args.embed_timeout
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
