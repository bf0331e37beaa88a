//! The reasoning module: how a CAV asks a language model what to do (SPEC §5;
//! REFERENCE, Prompts). Pure parts (answer parsing) beside the adapters to the models.
//!
//! # Layout
//!
//! - [`answer`]: the action id after the last `####`.
//! - [`model`]: the [`model::ChatModel`] seam and what a model answers or fails with.
//! - [`openai`]: [`openai::OpenAi`], a client of an OpenAI-compatible chat-completions
//!   endpoint (Ollama, vLLM, llama.cpp server, OpenAI).

pub mod answer;
pub mod model;
pub mod openai;
