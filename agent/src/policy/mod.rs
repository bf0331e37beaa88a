//! The decision-backend seam ([`Backend`], [`Scene`], [`Decision`]) and who decides
//! ([`decides`]).
//!
//! # Layout
//!
//! - [`gaps`]: gaps and time to collision per lane, shared by the rules and the shield.
//! - [`rules`]: the `rules` backend: the driving intentions applied as rules.
//! - [`shield`]: the action shield every backend's action passes before the decoder.
//! - [`adversary`]: the `adversary` backend: the action most likely to crash.

pub mod adversary;
pub mod gaps;
pub mod rules;
pub mod shield;

pub use adversary::Adversary;
pub use gaps::*;
pub use rules::*;
pub use shield::{Shield, ShieldMargins};

use crate::decoder::{decode, Decoded};
use crate::neighbours::Neighbours;
use crate::params::Params;
use crate::peers::Peer;
use convoy_proto::{
    Action, Assignment, ChatMessage, DecisionSource, Lane, MemoryLookup, RoadInfo,
    SceneDescription, ShieldVeto, TaskKind, VehicleState,
};

/// Everything a backend may look at when it decides.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub step: u64,
    /// The ego as SUMO reports it (its `speed` is SUMO's, which can differ from the
    /// planned one).
    pub ego: &'a VehicleState,
    /// The speed the ego drives at: last step's planned longitudinal speed, m/s.
    pub speed: f64,
    /// The planner's lane.
    pub lane: Lane,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub changing_lanes: bool,
    pub road: &'a RoadInfo,
    /// Perceived environment vehicles, nearest first.
    pub env: &'a [VehicleState],
    pub neighbours: &'a Neighbours,
    /// Every CAV heard this step (neighbours or not).
    pub peers: &'a [Peer],
    /// The ego's task, and what it says beyond its kind (desired lane, slot).
    pub assignment: &'a Assignment,
    pub params: &'a Params,
}

impl Scene<'_> {
    pub fn task(&self) -> TaskKind {
        self.assignment.task
    }

    /// What the decoder makes of `action` in this scene.
    pub fn decode(&self, action: Action) -> Decoded {
        decode(
            action,
            self.lane,
            self.target_lane,
            self.target_speed,
            self.ego.speed,
            self.road,
            self.params,
        )
    }
}

/// A backend's answer: the action and the text that led to it, formatted as a model's
/// answer (reasoning, then a last line `#### <action id>`).
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: Action,
    pub reasoning: String,
    /// How it was reached, for the decision log.
    pub trace: Trace,
}

impl Decision {
    /// The `rules` answer: `why`, then the line `#### <id>` of `action`.
    pub fn answer(action: Action, why: &str) -> Self {
        Self {
            action,
            reasoning: format!("{}\n#### {}", why.trim_end(), action.id()),
            trace: Trace::new(DecisionSource::Rules, "rules"),
        }
    }
}

/// How a decision was reached: what the decision log records besides the action.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    /// The model asked, or the backend's name when no model was.
    pub model: String,
    pub source: DecisionSource,
    /// The action id the model named, if it named one.
    pub raw_action: Option<u8>,
    pub fallback_reason: Option<String>,
    /// The model's raw answer(s).
    pub response: Option<String>,
    /// The messages sent (the first request's).
    pub prompt: Option<Vec<ChatMessage>>,
    pub prompt_tokens: u32,
    /// Prompt tokens the model kept from its last prompt instead of reading them.
    pub cached_tokens: u32,
    pub completion_tokens: u32,
    /// Requests to a model, checker re-prompts included.
    pub llm_calls: u32,
    /// The model's scores of the five actions, by id, when it scored them.
    pub scores: Vec<f32>,
    pub scene: Option<SceneDescription>,
    /// How the few-shot examples were found.
    pub memory: MemoryLookup,
    /// The shield's veto, when it replaced the backend's action (the brain's to set).
    pub shield: Option<ShieldVeto>,
    /// Real time: steps between the scene it was asked about and the step it landed.
    pub age_steps: u64,
    /// Real time: how long the backend took on its own thread.
    pub took: Option<std::time::Duration>,
    /// What the rules judged in the same scene, when a model was asked.
    pub rules_action: Option<Action>,
    /// The model's scores after the calibration's bias, when one was applied.
    pub calibrated: Vec<f32>,
}

impl Trace {
    pub fn new(source: DecisionSource, model: &str) -> Self {
        Self {
            model: model.to_owned(),
            source,
            raw_action: None,
            fallback_reason: None,
            response: None,
            prompt: None,
            prompt_tokens: 0,
            cached_tokens: 0,
            completion_tokens: 0,
            llm_calls: 0,
            scores: Vec::new(),
            scene: None,
            memory: MemoryLookup::NotAsked,
            shield: None,
            age_steps: 0,
            took: None,
            rules_action: None,
            calibrated: Vec::new(),
        }
    }
}

/// A decision backend. Object-safe: the agent holds a `&mut dyn Backend`.
pub trait Backend {
    fn name(&self) -> &str;
    fn decide(&mut self, scene: &Scene<'_>) -> Decision;
    /// Whether this backend has a decision of its own for its vehicle at `step`,
    /// whether or not the CAV would decide then (a replayed log, a script). Default:
    /// never.
    fn scripted(&self, _step: u64) -> bool {
        false
    }
    /// The fleet is known: `cavs` vehicles in the convoy. Default: nothing.
    fn on_fleet(&mut self, _cavs: usize) {}
    /// Few-shot examples are available from `source` (the shared memory). Default:
    /// this backend does not use them.
    fn use_examples(&mut self, _source: Box<dyn crate::reasoning::model::ExampleSource>) {}
    /// The decision to apply at `scene`'s step, if there is one: `ask` says that the CAV
    /// decides at this step. Default: decides at once when asked, nothing otherwise. A
    /// real-time backend ([`crate::realtime::Pipelined`]) hands the scene to its model
    /// and answers with the decision that landed meanwhile, if any.
    fn poll(&mut self, scene: &Scene<'_>, ask: bool) -> Option<Decision> {
        ask.then(|| self.decide(scene))
    }
    /// Whether a decision asked earlier waits to be applied. Default: never.
    fn landed(&mut self) -> bool {
        false
    }
    /// Decision steps that found the previous request still running. Default: none.
    fn overruns(&self) -> u64 {
        0
    }
}

/// Whether a CAV decides this round: lane leaders (no same-lane front neighbour) and any
/// CAV whose task is join, leave or escort; all of them with `all_decide`. The others
/// take IDLE.
pub fn decides(task: TaskKind, nb: &Neighbours, all_decide: bool) -> bool {
    all_decide
        || nb.front.is_none()
        || matches!(task, TaskKind::Join | TaskKind::Leave | TaskKind::Escort)
}

/// Whether a CAV that [`decides`] would leave on IDLE is nevertheless exposed to the
/// road ahead: it is changing lanes itself (its same-lane front is in the target lane,
/// while the hazards of the lane it is leaving are nobody's), or its same-lane front
/// neighbour is changing out of the ego's target lane (about to uncover what is ahead).
/// Not in the reference, where such a follower drives on blind: the brain lets exposed
/// CAVs decide when [`Params::guard_followers`] is on.
pub fn exposed(nb: &Neighbours, target_lane: Lane, changing_lanes: bool) -> bool {
    changing_lanes
        || nb
            .front
            .as_ref()
            .is_some_and(|f| f.target_lane != target_lane)
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::peers::fixtures::peer;

    #[test]
    fn who_decides() {
        let follower = Neighbours {
            front: Some(peer(7, 110.0, 1)),
            ..Neighbours::default()
        };
        let leader = Neighbours {
            back: Some(peer(3, 90.0, 1)),
            ..Neighbours::default()
        };
        assert!(decides(TaskKind::Avoid, &leader, false));
        assert!(!decides(TaskKind::Avoid, &follower, false));
        assert!(decides(TaskKind::Avoid, &follower, true));
        for task in [TaskKind::Join, TaskKind::Leave, TaskKind::Escort] {
            assert!(decides(task, &follower, false));
        }
        assert!(!exposed(&follower, 1, false));
        assert!(exposed(&follower, 1, true));
        assert!(exposed(&follower, 2, false), "its front stays in lane 1");
    }
}
