//! The embedder flags: parsed by `convoy-memory` (which loads the embedder they name)
//! and by `convoy run` / `convoy memory` (which hand them on), so that neither of the
//! latter links an embedding engine.

use std::path::PathBuf;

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
    pub embedder_dir: Option<PathBuf>,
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
}
