//! The reasoning module: how a CAV asks a language model what to do (SPEC §5;
//! REFERENCE, Prompts). Pure parts (answer parsing) beside the adapters to the models.
//!
//! # Layout
//!
//! - [`scene`]: the scene description, as a value and as text; material change.
//! - [`prompt`], [`answer`]: the prompts and the answer parser (`convoy-prompt`).
//! - [`model`]: the [`model::ChatModel`] seam, and [`model::ModelBackend`]: any chat
//!   model as a decision backend (checker re-prompt, `rules` fallback, skipping).
//! - [`local`]: SmolLM2 in-process through llama.cpp.
//! - [`openai`]: [`openai::OpenAi`], a client of an OpenAI-compatible chat-completions
//!   endpoint (Ollama, vLLM, llama.cpp server, OpenAI).
//! - [`replay`]: decisions read back from a decision log.

/// Lower-case hex of `bytes` (digests in logs).
pub use convoy_config::model::hex;

pub use convoy_prompt::answer;
pub mod local;
pub mod model;
pub mod openai;
pub use convoy_prompt::prompt;
pub mod replay;
pub mod scene;
