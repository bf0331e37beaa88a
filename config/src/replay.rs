//! The replay file (`--llm replay --replay FILE`): decisions as JSON lines, one
//! `{"step": k, "vehicle": "veh3", "action": 0}` per line (other fields ignored), so that
//! a recorded `decisions.jsonl` or a hand-written script replays exactly. Parsed whole
//! by `convoy run` before the fleet starts, and by every agent for its own lines.

use convoy_proto::{Action, VehicleId};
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

/// Every vehicle's replayed decisions, by step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayScript {
    pub actions: BTreeMap<VehicleId, BTreeMap<u64, Action>>,
}

#[derive(serde::Deserialize)]
struct Line {
    step: u64,
    vehicle: String,
    action: u8,
}

impl ReplayScript {
    /// Reads and checks `path`. Every line must be a JSON object with a non-negative
    /// integer `step`, a valid vehicle id and an action id 0-4; two lines for the same
    /// vehicle and step are an error. Blank lines are skipped.
    pub fn load(path: &Path) -> Result<Self, ReplayError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// [`ReplayScript::load`] of `text`, errors naming `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ReplayError> {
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
        Ok(Self { actions: all })
    }

    /// Decisions in the file, every vehicle's.
    pub fn decisions(&self) -> usize {
        self.actions.values().map(BTreeMap::len).sum()
    }

    /// `vehicle`'s decisions, by step.
    pub fn take(mut self, vehicle: &VehicleId) -> BTreeMap<u64, Action> {
        self.actions.remove(vehicle).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ReplayScript, ReplayError> {
        ReplayScript::parse(text, Path::new("d.jsonl"))
    }

    #[test]
    fn keeps_every_vehicles_lines_and_ignores_other_fields() {
        let r = parse(
            "{\"step\": 10, \"vehicle\": \"veh3\", \"action\": 0, \"reasoning\": \"x\"}\n\
             \n\
             {\"step\": 10, \"vehicle\": \"veh4\", \"action\": 3}\n\
             {\"step\": 20, \"vehicle\": \"veh3\", \"action\": 4, \"source\": \"model\"}\n",
        )
        .unwrap();
        assert_eq!(r.decisions(), 3);
        let veh3 = r.take(&VehicleId::cav(3));
        assert_eq!(veh3.len(), 2);
        assert_eq!(veh3[&20], Action::Decelerate);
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
