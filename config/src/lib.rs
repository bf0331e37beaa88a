//! The settings every convoy process shares, below the processes: `convoy run` and the
//! compose fleet parse and check them, and hand them on to the agents, without linking
//! the agents' engines.
//!
//! # Layout
//!
//! - [`profile`]: `--profile default | reference` and the planner switches it sets.
//! - [`reasoning`]: the reasoning flags (backend, model, memory, prompt logging), the
//!   formation law, on/off switches.
//! - [`model`]: the local model file: where it lives, the check that it is the one.
//! - [`v2v`]: what a beacon says (`--beacon-from`).
//! - [`replay`]: replay scripts (`--llm replay`), parsed and checked whole.
//! - [`calibration`]: a bias per task on the local model's action scores, and its fit.

pub mod calibration;
pub mod model;
pub mod profile;
pub mod reasoning;
pub mod replay;
pub mod v2v;

pub use profile::{PlannerSwitch, Profile, Switches};
pub use reasoning::{
    FlagError, GraphTerm, Llm, LocalMode, MemorySettings, OpenAiSettings, PromptLogging,
    ReasoningArgs, Switch,
};
