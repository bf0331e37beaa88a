//! The seam between the decision logic and a language model: [`ChatModel`] (one request,
//! one answer), and [`ModelBackend`], which turns any chat model into a decision
//! [`Backend`]: scene description, prompt, answer parsing, one checker re-prompt, and
//! the `rules` fallback when the model gives nothing usable (SPEC §5).

use convoy_proto::ChatMessage;
use std::time::Duration;

/// One answer of a chat model.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Completion {
    /// The answer text as the model gave it.
    pub text: String,
    pub prompt_tokens: u32,
    pub completion_tokens: u32,
    /// When the model scored the five actions instead of writing: the scores by action
    /// id (log-probabilities). Empty otherwise.
    pub scores: Vec<f32>,
}

/// Why a chat model gave no answer. Every one of them makes the decision fall back.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    #[error("cannot reach the model: {0}")]
    Transport(String),
    #[error("HTTP {status}: {body}")]
    Http { status: u16, body: String },
    #[error("malformed response: {0}")]
    Malformed(String),
    #[error("model failed: {0}")]
    Engine(String),
}

impl ModelError {
    /// A short reason for the decision log's `fallback_reason`.
    pub fn reason(&self) -> String {
        match self {
            ModelError::Timeout(d) => format!("timeout after {:.1} s", d.as_secs_f64()),
            ModelError::Transport(_) => "transport error".to_owned(),
            ModelError::Http { status, .. } => format!("HTTP {status}"),
            ModelError::Malformed(_) => "malformed response".to_owned(),
            ModelError::Engine(_) => "model error".to_owned(),
        }
    }
}

/// A chat model: an in-process LLM, or a client of a remote endpoint.
pub trait ChatModel {
    /// The model's name, for the decision log (`SmolLM2-135M-Instruct`, `llama3.3`).
    fn model(&self) -> &str;
    /// One request. Bounded in time: a model that cannot answer returns an error.
    fn complete(&mut self, messages: &[ChatMessage]) -> Result<Completion, ModelError>;
}
