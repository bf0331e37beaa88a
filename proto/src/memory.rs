//! The shared memory's records (SPEC §6): an experience, where it came from, and how
//! its episode ended. They cross the wire between agents, the coordinator and the
//! memory service, and are what the store keeps.

use crate::ids::VehicleId;
use crate::msg::{Action, TaskKind};
use serde::{Deserialize, Serialize};

/// How the episode of an experience ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Success,
    Collision,
    Timeout,
    Aborted,
}

/// Where an experience came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    pub run: String,
    pub episode: u32,
    pub vehicle: VehicleId,
    pub step: u64,
    pub backend: String,
}

/// One past decision worth learning from: the few-shot pair it becomes (the human
/// message and the response) and what it is found by (the scene description and its
/// embedding).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Experience {
    pub task: TaskKind,
    /// The scene description text; an experience with the same one replaces it.
    pub description: String,
    /// The description's embedding (the store's embedder and dimension).
    pub embedding: Vec<f32>,
    /// The human message of the decision.
    pub human: String,
    /// The model's (or rules') response.
    pub response: String,
    pub action: Action,
    pub outcome: Outcome,
    pub provenance: Provenance,
}
