//! What the language models read and write (REFERENCE, Prompts): the text of a scene,
//! the messages of a prompt, the action id in an answer. Pure functions over `proto`
//! values, shared by the agents (which ask the models) and the coordinator (whose
//! write-back stores what a model was asked), so that the coordinator links no model.
//!
//! # Layout
//!
//! - [`scene`]: the scene description as text; when a scene has changed materially.
//! - [`prompt`]: system message, intentions, actions, few-shot turns, checker re-prompt.
//! - [`reference`]: the reference profile's scene content and prompt layout.
//! - [`answer`]: the action id after the last `####`.

pub mod answer;
pub mod prompt;
pub mod reference;
pub mod scene;
