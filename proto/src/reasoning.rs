//! What the reasoning module puts on the wire and in the decision log: chat messages,
//! the structured scene description a prompt is written from, and where a decision came
//! from.

use crate::ids::VehicleId;
use crate::msg::{Action, Lane, TaskKind};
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
    /// Lateral position of the front bumper from the road's right edge, m (the
    /// reference's scene text gives it: lane 0's centre is half a lane width).
    #[serde(default)]
    pub y: f64,
    /// The speed it drives at, m/s.
    pub speed: f64,
    pub target_speed: f64,
    pub target_lane: Lane,
    pub changing_lanes: bool,
    /// The lane its task wants it in: the join's or escort's lane, else its lane in the
    /// formation (the reference's scene text sends a CAV with nobody near there).
    #[serde(default)]
    pub desired_lane: Option<Lane>,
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
    /// Its target speed as its beacon carries it, m/s (the reference's scene text gives
    /// a convoy neighbour's speed so).
    #[serde(default)]
    pub target_speed: f64,
    /// Not heard in the last beacon round: dead-reckoned from an older beacon.
    #[serde(default)]
    pub stale: bool,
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
    /// What the task asks of the ego now, in the terms our scene text (`ours/2`) states
    /// it; `None` in a description written before it, or by the reference's scene.
    #[serde(default)]
    pub task_state: Option<TaskState>,
}

/// The state of the ego's task as our scene text states it: the lanes beside and whether
/// each leaves room to change into now, and for the leave task where the convoy is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskState {
    /// The lanes beside the ego, right one first.
    pub beside: Vec<LaneRoom>,
    /// Leave: convoy vehicles within communication range in each lane or changing to
    /// it, lowest lane first (empty for the other tasks).
    pub convoy_per_lane: Vec<u32>,
    /// Leave: the lane to head for, with fewer convoy vehicles than the ego's.
    pub leave_goal: Option<Lane>,
    /// Leave, with no lane to head for and convoy vehicles in range: the sooner way out
    /// of their range.
    pub way_out: Option<WayOut>,
}

/// A lane beside the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LaneRoom {
    pub lane: Lane,
    /// Room to change into it now: the gaps to environment traffic ahead and behind that
    /// the driving intentions ask for, and no convoy vehicle alongside.
    pub free: bool,
}

/// Which way a leaving CAV gets out of the convoy's range sooner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WayOut {
    /// Ahead of the front convoy vehicle: speed up.
    Ahead,
    /// Behind the rear one: slow down.
    Behind,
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
    /// The `adversary` backend: the action most likely to cause a collision.
    Adversary,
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
            DecisionSource::Adversary => "adversary",
        }
    }
}

/// The action shield replaced a backend's action (SPEC §9): what was asked and why it
/// was unsafe. The decision's `action` is the one applied instead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShieldVeto {
    pub asked: Action,
    pub reason: String,
}

/// The prompt of a decision as the log keeps it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum PromptLog {
    /// The messages as sent.
    Full(Vec<ChatMessage>),
    /// sha256 of the messages, hex (`--log-prompts hash`).
    Hash(String),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Action, DecisionRecord};
    use crate::{decode, encode};

    #[test]
    fn variant_order_is_pinned() {
        // Protocol version 14, then the variant index: appending keeps these.
        assert_eq!(encode(&DecisionSource::Model), vec![0x0e, 0x00]);
        assert_eq!(encode(&DecisionSource::Replay), vec![0x0e, 0x05]);
        assert_eq!(encode(&DecisionSource::Adversary), vec![0x0e, 0x06]);
        assert_eq!(encode(&Role::Assistant), vec![0x0e, 0x02]);
        assert_eq!(encode(&crate::TaskKind::Escort), vec![0x0e, 0x04]);
        assert_eq!(
            encode(&crate::Assignment::plain(crate::TaskKind::Left)),
            vec![0x0e, 0x03, 0x00, 0x00, 0x00]
        );
    }

    #[test]
    fn a_full_decision_record_round_trips() {
        let scene = SceneDescription {
            task: TaskKind::Avoid,
            lanes: 3,
            ego: EgoDescription {
                id: VehicleId::cav(3),
                lane: 1,
                x: 120.0,
                y: 5.2,
                speed: 24.8,
                target_speed: 25.0,
                target_lane: 1,
                changing_lanes: false,
                desired_lane: Some(1),
            },
            traffic: vec![LaneTraffic {
                lane: 0,
                ahead: Some(Sighting {
                    id: "env5".parse().unwrap(),
                    x: 150.0,
                    distance: 30.0,
                    speed: 20.0,
                    accel: -0.5,
                }),
                behind: None,
            }],
            neighbours: vec![NeighbourSighting {
                slot: "back".into(),
                id: VehicleId::cav(1),
                lane: 1,
                x: 110.0,
                distance: 10.0,
                speed: 25.0,
                target_speed: 25.0,
                stale: false,
            }],
            task_state: Some(TaskState {
                beside: vec![
                    LaneRoom {
                        lane: 0,
                        free: false,
                    },
                    LaneRoom {
                        lane: 2,
                        free: true,
                    },
                ],
                convoy_per_lane: vec![0, 3, 1],
                leave_goal: Some(0),
                way_out: None,
            }),
        };
        let record = DecisionRecord {
            step: 40,
            vehicle: VehicleId::cav(3),
            backend: "local".into(),
            action: Action::Idle,
            reasoning: "#### 1".into(),
            latency_ms: 12.5,
            model: "m".into(),
            raw_action: Some(9),
            source: DecisionSource::Checker,
            fallback_reason: None,
            response: Some("#### 9\n--- checker ---\n#### 1".into()),
            prompt: Some(PromptLog::Full(vec![ChatMessage::new(Role::User, "s")])),
            prompt_tokens: 300,
            cached_tokens: 120,
            completion_tokens: 2,
            llm_calls: 2,
            scores: vec![-1.0, -0.5],
            scene: Some(scene),
            memory: crate::MemoryLookup::Hit {
                ids: vec![3, 1],
                similarity: vec![0.97, 0.95],
            },
            shield: Some(ShieldVeto {
                asked: Action::Left,
                reason: "lane 2: env3 2.0 m behind".into(),
            }),
            age_steps: 7,
            rules_action: Some(Action::Idle),
            calibrated: vec![-1.0, -0.2],
        };
        assert_eq!(decode::<DecisionRecord>(&encode(&record)), Ok(record));
    }
}
