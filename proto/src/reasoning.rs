//! What the reasoning module puts on the wire and in the decision log: chat messages,
//! the structured scene description a prompt is written from, and where a decision came
//! from.

use crate::ids::VehicleId;
use crate::msg::{Lane, TaskKind};
use serde::{Deserialize, Serialize};

/// Who speaks a chat message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    System,
    User,
    Assistant,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        }
    }
}

/// One message of a chat prompt.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChatMessage {
    pub role: Role,
    pub content: String,
}

impl ChatMessage {
    pub fn new(role: Role, content: impl Into<String>) -> Self {
        Self {
            role,
            content: content.into(),
        }
    }
}

/// The ego as the scene description states it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoDescription {
    pub id: VehicleId,
    /// The planner's lane.
    pub lane: Lane,
    /// Front bumper, m along the road.
    pub x: f64,
    /// The speed it drives at, m/s.
    pub speed: f64,
    pub target_speed: f64,
    pub target_lane: Lane,
    pub changing_lanes: bool,
}

/// An environment vehicle seen from the ego.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sighting {
    pub id: VehicleId,
    /// Front bumper, m along the road.
    pub x: f64,
    /// |Δx| to the ego, m.
    pub distance: f64,
    pub speed: f64,
    pub accel: f64,
}

/// The nearest environment vehicle ahead and behind in one lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneTraffic {
    pub lane: Lane,
    pub ahead: Option<Sighting>,
    pub behind: Option<Sighting>,
}

/// One filled neighbour slot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeighbourSighting {
    /// `front`, `back`, `front-left`, `back-left`, `front-right` or `back-right`.
    pub slot: String,
    pub id: VehicleId,
    pub lane: Lane,
    pub x: f64,
    /// |Δx| to the ego, m.
    pub distance: f64,
    pub speed: f64,
}

/// Everything a prompt says about the situation, as a value (SPEC §5; REFERENCE,
/// Prompts: scenario description). The text for the model is written from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneDescription {
    pub task: TaskKind,
    pub lanes: u8,
    pub ego: EgoDescription,
    /// Per lane, lowest first; empty when the task's prompt does not describe traffic.
    pub traffic: Vec<LaneTraffic>,
    /// Filled slots, in the reference's order.
    pub neighbours: Vec<NeighbourSighting>,
}

/// Where the applied action of a decision came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecisionSource {
    /// The model's first answer.
    Model,
    /// The model's answer to the checker re-prompt.
    Checker,
    /// The `rules` policy, after the model gave nothing usable.
    Fallback,
    /// The model was not asked: the scene had not changed materially; targets kept.
    Skipped,
    /// The `rules` backend.
    Rules,
    /// Read from a decision log.
    Replay,
}

impl DecisionSource {
    pub fn as_str(self) -> &'static str {
        match self {
            DecisionSource::Model => "model",
            DecisionSource::Checker => "checker",
            DecisionSource::Fallback => "fallback",
            DecisionSource::Skipped => "skipped",
            DecisionSource::Rules => "rules",
            DecisionSource::Replay => "replay",
        }
    }
}

/// The prompt of a decision as the log keeps it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum PromptLog {
    /// The messages as sent.
    Full(Vec<ChatMessage>),
    /// sha256 of the messages, hex (`--log-prompts hash`).
    Hash(String),
}
