//! `replay`: decisions read back from a JSONL file, one `{"step": k, "vehicle": "veh3",
//! "action": 0}` per line (other fields ignored), so that a recorded `decisions.jsonl`
//! or a hand-written script replays exactly. A CAV with a line for a step decides at
//! that step; one that decides at a step without a line takes IDLE.

use crate::policy::{Backend, Decision, Scene, Trace};
use convoy_proto::{Action, DecisionSource, VehicleId};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Why a replay file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {why}")]
    Line {
        path: PathBuf,
        line: usize,
        why: String,
    },
}

/// One vehicle's replayed decisions.
#[derive(Debug, Clone)]
pub struct Replay {
    source: String,
    actions: BTreeMap<u64, Action>,
}

#[derive(serde::Deserialize)]
struct Line {
    step: u64,
    vehicle: String,
    action: u8,
}

impl Replay {
    /// The lines of `vehicle` in `path`. Every line must be a JSON object with a
    /// non-negative integer `step`, a valid vehicle id and an action id 0-4; two lines
    /// for the same vehicle and step are an error. Blank lines are skipped.
    pub fn load(path: &Path, vehicle: &VehicleId) -> Result<Self, ReplayError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path, vehicle)
    }

    /// Checks every line of `path`, for every vehicle; returns the number of decisions.
    pub fn check(path: &Path) -> Result<usize, ReplayError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Read {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self::parse_all(&text, path)?
            .values()
            .map(BTreeMap::len)
            .sum())
    }

    fn parse(text: &str, path: &Path, vehicle: &VehicleId) -> Result<Self, ReplayError> {
        let mut all = Self::parse_all(text, path)?;
        Ok(Self {
            source: path.display().to_string(),
            actions: all.remove(vehicle).unwrap_or_default(),
        })
    }

    fn parse_all(
        text: &str,
        path: &Path,
    ) -> Result<BTreeMap<VehicleId, BTreeMap<u64, Action>>, ReplayError> {
        let mut all: BTreeMap<VehicleId, BTreeMap<u64, Action>> = BTreeMap::new();
        for (i, raw) in text.lines().enumerate() {
            let err = |why: String| ReplayError::Line {
                path: path.to_owned(),
                line: i + 1,
                why,
            };
            if raw.trim().is_empty() {
                continue;
            }
            let l: Line = serde_json::from_str(raw).map_err(|e| err(e.to_string()))?;
            let id: VehicleId = l
                .vehicle
                .parse()
                .map_err(|e| err(format!("vehicle {:?}: {e}", l.vehicle)))?;
            let action = Action::from_id(l.action)
                .ok_or_else(|| err(format!("action {} is not one of 0-4", l.action)))?;
            let actions = all.entry(id.clone()).or_default();
            if actions.insert(l.step, action).is_some() {
                return Err(err(format!("a second line for {id} at step {}", l.step)));
            }
        }
        Ok(all)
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

    fn parse(text: &str) -> Result<Replay, ReplayError> {
        Replay::parse(text, Path::new("d.jsonl"), &VehicleId::cav(3))
    }

    #[test]
    fn keeps_this_vehicles_lines_and_ignores_other_fields() {
        let r = parse(
            "{\"step\": 10, \"vehicle\": \"veh3\", \"action\": 0, \"reasoning\": \"x\"}\n\
             \n\
             {\"step\": 10, \"vehicle\": \"veh4\", \"action\": 3}\n\
             {\"step\": 20, \"vehicle\": \"veh3\", \"action\": 4, \"source\": \"model\"}\n",
        )
        .unwrap();
        assert_eq!(r.len(), 2);
        assert!(r.scripted(10) && r.scripted(20) && !r.scripted(30));
        assert_eq!(r.actions[&20], Action::Decelerate);
    }

    #[test]
    fn bad_lines_are_errors_naming_the_line() {
        for (text, needle) in [
            ("{\"step\": 1, \"vehicle\": \"veh3\", \"action\": 9}", "not one of 0-4"),
            ("{\"step\": -1, \"vehicle\": \"veh3\", \"action\": 1}", "d.jsonl:1"),
            ("not json", "d.jsonl:1"),
            ("{\"step\": 1, \"vehicle\": \"car 3\", \"action\": 1}", "vehicle"),
            (
                "{\"step\": 1, \"vehicle\": \"veh3\", \"action\": 1}\n{\"step\": 1, \"vehicle\": \"veh3\", \"action\": 2}",
                "d.jsonl:2: a second line",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text}: {e}");
        }
    }
}
