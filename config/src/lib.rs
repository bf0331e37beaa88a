//! The settings every convoy process shares, below the processes: `convoy run` and the
//! compose fleet parse and check them, and hand them on to the agents, without linking
//! the agents' engines.
//!
//! # Layout
//!
//! - [`reasoning`]: the reasoning flags (backend, model, memory, prompt logging), the
//!   formation law, on/off switches.
//! - [`model`]: the local model file: where it lives, the check that it is the one.
//! - [`v2v`]: what a beacon says (`--beacon-from`).
//! - [`replay`]: replay scripts (`--llm replay`), parsed and checked whole.

pub mod model;
pub mod reasoning;
pub mod replay;
pub mod v2v;

pub use reasoning::{
    FlagError, GraphTerm, Llm, LocalMode, MemorySettings, OpenAiSettings, PromptLogging,
    ReasoningArgs, Switch,
};
