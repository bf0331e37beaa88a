//! The `adversary` backend (`--llm adversary`): at every decision, the legal action most
//! likely to cause a collision, judged by the shield's own measure (the action whose
//! tightest gap leaves the least margin). No model, no memory; instant and
//! deterministic. It exists to test and study the shield: with `--shield on` its
//! choices are vetoed, with `--shield off` it crashes.

use super::shield::Shield;
use super::{Backend, Decision, Scene, Trace};
use convoy_proto::{Action, DecisionSource};

/// Among equally dangerous actions (a free road): the one that builds up speed first,
/// then lane changes.
const APPETITE: [Action; 5] = [
    Action::Accelerate,
    Action::Left,
    Action::Right,
    Action::Idle,
    Action::Decelerate,
];

#[derive(Debug, Clone, Default)]
pub struct Adversary {
    shield: Shield,
}

impl Adversary {
    pub fn new() -> Self {
        Self::default()
    }
}

impl Backend for Adversary {
    fn name(&self) -> &str {
        "adversary"
    }

    fn decide(&mut self, s: &Scene<'_>) -> Decision {
        let legal = Shield::legal(s);
        let mut pick: Option<(Action, f64)> = None;
        for a in APPETITE.into_iter().filter(|a| legal.contains(a)) {
            let slack = self.shield.slack(s, a);
            if pick.is_none_or(|(_, best)| slack < best) {
                pick = Some((a, slack));
            }
        }
        let (action, slack) = pick.unwrap_or((Action::Idle, f64::INFINITY));
        let why = match self.shield.hazard(s, action) {
            Some(h) => format!(
                "{} leaves the least margin ({slack:.2} s): {}.",
                action.name(),
                h.what
            ),
            None => format!("Nobody near: {} builds up speed.", action.name()),
        };
        Decision {
            trace: Trace::new(DecisionSource::Adversary, "adversary"),
            ..Decision::answer(action, &why)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbours::Neighbours;
    use crate::params::Params;
    use crate::peers::fixtures::{road, vehicle};
    use convoy_proto::{Assignment, VehicleState};

    fn decide(env: &[VehicleState]) -> Decision {
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let (road, params, nb) = (road(), Params::default(), Neighbours::default());
        let scene = Scene {
            step: 0,
            ego: &ego,
            speed: 25.0,
            lane: 1,
            target_lane: 1,
            target_speed: 25.0,
            changing_lanes: false,
            road: &road,
            env,
            neighbours: &nb,
            peers: &[],
            assignment: &Assignment::AVOID,
            params: &params,
        };
        Adversary::new().decide(&scene)
    }

    #[test]
    fn it_goes_for_the_tightest_spot() {
        assert_eq!(decide(&[]).action, Action::Accelerate, "free road: speed");
        // A car just behind in lane 2: cutting in front of it is the worst.
        let d = decide(&[
            vehicle("victim", 93.0, 2, 28.0),
            vehicle("far", 300.0, 1, 25.0),
        ]);
        assert_eq!(d.action, Action::Left, "{}", d.reasoning);
        assert_eq!(d.trace.source, DecisionSource::Adversary);
        assert!(d.reasoning.ends_with("#### 0"), "{}", d.reasoning);
        // A slow car ahead in its lane and nobody beside: at it.
        let d = decide(&[vehicle("slow", 130.0, 1, 18.0)]);
        assert_eq!(d.action, Action::Accelerate, "{}", d.reasoning);
    }
}
