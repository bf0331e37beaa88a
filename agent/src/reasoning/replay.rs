//! `replay`: decisions read back from a JSONL file (the format: `convoy_config::replay`),
//! so that a recorded `decisions.jsonl` or a hand-written script replays exactly. A CAV
//! with a line for a step decides at that step; one that decides at a step without a
//! line takes IDLE.

use crate::policy::{Backend, Decision, Scene, Trace};
use convoy_proto::{Action, DecisionSource, VehicleId};
use std::collections::BTreeMap;
use std::path::Path;

pub use convoy_config::replay::{ReplayError, ReplayScript};

/// One vehicle's replayed decisions.
#[derive(Debug, Clone)]
pub struct Replay {
    source: String,
    actions: BTreeMap<u64, Action>,
}

impl Replay {
    /// The lines of `vehicle` in `path` (the whole file is checked).
    pub fn load(path: &Path, vehicle: &VehicleId) -> Result<Self, ReplayError> {
        Ok(Self::of(ReplayScript::load(path)?, path, vehicle))
    }

    /// `vehicle`'s decisions of `script`, read from `path`.
    pub fn of(script: ReplayScript, path: &Path, vehicle: &VehicleId) -> Self {
        Self {
            source: path.display().to_string(),
            actions: script.take(vehicle),
        }
    }

    /// Decisions held for this vehicle.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

impl Backend for Replay {
    fn name(&self) -> &str {
        "replay"
    }

    fn decide(&mut self, s: &Scene<'_>) -> Decision {
        let (action, why) = match self.actions.get(&s.step) {
            Some(a) => (*a, format!("Replayed from {}.", self.source)),
            None => (
                Action::Idle,
                format!("No line in {} for this step.", self.source),
            ),
        };
        let mut trace = Trace::new(DecisionSource::Replay, "replay");
        trace.raw_action = Some(action.id());
        Decision {
            action,
            reasoning: format!("{why}\n#### {}", action.id()),
            trace,
        }
    }

    fn scripted(&self, step: u64) -> bool {
        self.actions.contains_key(&step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replays_this_vehicles_lines_and_idles_elsewhere() {
        let script = ReplayScript::parse(
            "{\"step\": 10, \"vehicle\": \"veh3\", \"action\": 0}\n\
             {\"step\": 10, \"vehicle\": \"veh4\", \"action\": 3}\n\
             {\"step\": 20, \"vehicle\": \"veh3\", \"action\": 4}\n",
            Path::new("d.jsonl"),
        )
        .unwrap();
        let r = Replay::of(script, Path::new("d.jsonl"), &VehicleId::cav(3));
        assert_eq!(r.len(), 2);
        assert!(r.scripted(10) && r.scripted(20) && !r.scripted(30));
        assert_eq!(r.actions[&20], Action::Decelerate);
    }
}
