//! The one referee: judges every step on the positions SUMO reports.

use crate::tasks::{task_of, Answer, Assigned, TaskPlan};
use crate::world::{ByX, World, WINDOW_SLACK};
use convoy_proto::{ConvoyResult, TaskKind, VehicleId, VehicleState, Verdict};
use convoy_scenario::{CollisionTest, Scenario};
use nalgebra::{Point2, Vector2};
use std::collections::BTreeMap;

/// Centre of a vehicle's box from its front bumper and heading.
fn centre(v: &VehicleState) -> Point2<f64> {
    Point2::new(v.x, v.y) - Vector2::new(v.heading.cos(), v.heading.sin()) * (v.length / 2.0)
}

/// The reference's box test: boxes overlap when |Δx| ≤ (l1 + l2)/2 and
/// |Δy| ≤ (w1 + w2)/2, on the boxes' centres.
pub fn overlaps(a: &VehicleState, b: &VehicleState) -> bool {
    let d = (centre(a) - centre(b)).abs();
    d.x <= (a.length + b.length) / 2.0 && d.y <= (a.width + b.width) / 2.0
}

/// Every vehicle whose box overlaps a CAV's, the CAVs included, sorted; empty when no
/// CAV collides. Environment vehicles bumping each other are SUMO's business. Each CAV
/// is tested against the vehicles within reach of it along the road (found in an index
/// by x), not against every vehicle: two boxes whose fronts are further apart than
/// their lengths cannot overlap.
pub fn collisions<'a>(
    cavs: impl IntoIterator<Item = &'a VehicleState>,
    env: impl IntoIterator<Item = &'a VehicleState>,
) -> Vec<VehicleId> {
    let cav_list: Vec<&VehicleState> = cavs.into_iter().collect();
    let all = ByX::new(
        cav_list
            .iter()
            .copied()
            .chain(env)
            .map(|v| (v.x, v))
            .collect(),
    );
    let longest = all
        .window(f64::NEG_INFINITY, f64::INFINITY)
        .iter()
        .map(|(_, v)| v.length)
        .filter(|l| l.is_finite())
        .fold(0.0, f64::max);
    let mut hit = Vec::new();
    for a in cav_list {
        let reach = a.length + longest + WINDOW_SLACK;
        for (_, b) in all.window(a.x - reach, a.x + reach) {
            if b.id != a.id && (a.x - b.x).abs() <= a.length + b.length && overlaps(a, b) {
                hit.push(a.id.clone());
                hit.push(b.id.clone());
            }
        }
    }
    hit.sort();
    hit.dedup();
    hit
}

/// Their collision test (`sumo/mutilEnv.py:136-150`, [`CollisionTest::Neighbours`]):
/// each CAV against the CAVs its command names as neighbours (or that name it) and the
/// environment vehicles it perceives (`find_surround_evs`: the `max` nearest within
/// `range`), not against every vehicle near it. Sorted; empty when no CAV collides.
pub fn neighbour_collisions(
    world: &World,
    answers: &BTreeMap<VehicleId, Answer>,
    (range, max): (f64, usize),
) -> Vec<VehicleId> {
    let mut hit = Vec::new();
    let mut pair = |a: &VehicleState, b: &VehicleState| {
        if overlaps(a, b) {
            hit.push(a.id.clone());
            hit.push(b.id.clone());
        }
    };
    for a in world.cavs.values() {
        let named = answers.get(&a.id).into_iter().flat_map(Answer::named);
        for b in named.filter_map(|n| world.cavs.get(n)) {
            if b.id != a.id {
                pair(a, b);
            }
        }
        for e in world.perceived(a, range, max) {
            pair(a, &e);
        }
    }
    hit.sort();
    hit.dedup();
    hit
}

/// The referee's memory across the steps of an episode: when each convoy arrived.
#[derive(Debug, Clone)]
pub struct Judge {
    convoys: u32,
    arrived: BTreeMap<u32, u64>,
    collided: BTreeMap<u32, u64>,
}

impl Judge {
    pub fn new(sc: &Scenario) -> Self {
        Self {
            convoys: sc.convoy.convoys.max(1),
            arrived: BTreeMap::new(),
            collided: BTreeMap::new(),
        }
    }

    /// Judges the step just taken: the run's verdict, if it is over. A collision ends
    /// the run; with one convoy its task's criterion does (join, leave, escort: before
    /// the convoy reaches its goal, else a timeout); with several (the avoid task) the
    /// run succeeds when every convoy's lead has reached its goal.
    pub fn step(
        &mut self,
        step: u64,
        sc: &Scenario,
        plan: &TaskPlan,
        world: &World,
        answers: &BTreeMap<VehicleId, Answer>,
        assigned: &Assigned,
    ) -> Option<Verdict> {
        let hit = match sc.referee.collisions {
            CollisionTest::All => collisions(world.cavs.values(), world.env.values()),
            CollisionTest::Neighbours => neighbour_collisions(
                world,
                answers,
                (sc.run.perception_range, sc.run.perception_max),
            ),
        };
        // Each convoy's lead, in one pass over the CAVs: those that have left are not
        // the convoy.
        let mut lead_x: BTreeMap<u32, f64> = BTreeMap::new();
        for v in world.cavs.values() {
            if let Some(c) = sc.convoy.convoy_of(&v.id) {
                if task_of(assigned, &v.id) != TaskKind::Left {
                    let x = lead_x.entry(c).or_insert(v.x);
                    *x = x.max(v.x);
                }
            }
        }
        for (&c, &x) in &lead_x {
            if x >= sc.goal_of(c) {
                self.arrived.entry(c).or_insert(step);
            }
        }
        for c in hit.iter().filter_map(|v| sc.convoy.convoy_of(v)) {
            self.collided.entry(c).or_insert(step);
        }
        if !hit.is_empty() {
            return Some(Verdict::Collision {
                step,
                vehicles: hit,
            });
        }
        let at_goal = self.arrived.contains_key(&0);
        if self.convoys == 1 {
            let done = plan.holds(world, answers, assigned);
            if done && !at_goal {
                return Some(Verdict::Success);
            }
            if at_goal {
                return Some(if plan.kind == TaskKind::Avoid {
                    Verdict::Success
                } else {
                    Verdict::Timeout {
                        reason: format!(
                            "the convoy reached {} m before the {} criterion held",
                            sc.run.goal_x,
                            plan.kind.as_str()
                        ),
                    }
                });
            }
        } else if self.arrived.len() as u32 == self.convoys {
            return Some(Verdict::Success);
        }
        if world.cavs.is_empty() {
            return Some(Verdict::Timeout {
                reason: "every CAV left the road before the goal".to_owned(),
            });
        }
        if step + 1 >= sc.run.max_steps {
            return Some(Verdict::Timeout {
                reason: format!("step limit {} reached", sc.run.max_steps),
            });
        }
        None
    }

    /// Every convoy's verdict once the run's is `run` at `step`.
    pub fn results(&self, run: &Verdict, step: u64) -> Vec<ConvoyResult> {
        (0..self.convoys)
            .map(|c| {
                let (verdict, at) = if let Some(&s) = self.collided.get(&c) {
                    match run {
                        Verdict::Collision { vehicles, .. } => (
                            Verdict::Collision {
                                step: s,
                                vehicles: vehicles.clone(),
                            },
                            s,
                        ),
                        _ => (run.clone(), s),
                    }
                } else if self.convoys == 1 {
                    (run.clone(), step)
                } else if let Some(&s) = self.arrived.get(&c) {
                    (Verdict::Success, s)
                } else {
                    let reason = match run {
                        Verdict::Collision { .. } => "another convoy collided first".to_owned(),
                        Verdict::Timeout { reason } | Verdict::Aborted { reason } => reason.clone(),
                        Verdict::Success => "not at its goal".to_owned(),
                    };
                    (Verdict::Timeout { reason }, step)
                };
                ConvoyResult {
                    convoy: c,
                    verdict,
                    step: at,
                }
            })
            .collect()
    }
}

/// The speed of a CAV whose command is missing (its agent is dead, stopped or cut
/// off): it keeps its lane at `speed`, its last planned speed, but brakes for the
/// vehicle ahead in its lane as its own emergency braking would: at most the speed from
/// which it can still stop at 3 m/s² 2 m plus 0.5 s behind that vehicle (the agents'
/// longitudinal guard), and below the leader's speed when closer, so the gap opens.
pub fn fallback_speed<'a>(
    ego: &VehicleState,
    speed: f64,
    others: impl Iterator<Item = &'a VehicleState>,
) -> f64 {
    const BRAKE: f64 = 3.0;
    const MIN_GAP: f64 = 2.0;
    const HEADWAY: f64 = 0.5;
    let cap = others
        .filter(|v| v.id != ego.id && v.lane == ego.lane && v.x > ego.x)
        .map(|v| {
            let gap = v.x - v.length - ego.x;
            let v_lead = v.speed.max(0.0);
            let spare = gap - MIN_GAP - HEADWAY * v_lead;
            if spare >= 0.0 {
                v_lead + (2.0 * BRAKE * spare).sqrt()
            } else {
                v_lead + spare
            }
        })
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    speed.min(cap).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::tests::vehicle;

    #[test]
    fn a_silent_cav_keeps_its_speed_unless_something_is_ahead_in_its_lane() {
        let ego = vehicle("veh3", 100.0, 0.0);
        let mut far = vehicle("env1", 200.0, 0.0);
        far.speed = 20.0;
        assert_eq!(fallback_speed(&ego, 25.0, [&far].into_iter()), 25.0);
        let mut slow = vehicle("env2", 120.0, 0.0);
        slow.speed = 10.0;
        // Gap 16 m, spare 16 − 2 − 5 = 9 m: 10 + √54 ≈ 17.35 m/s.
        let v = fallback_speed(&ego, 25.0, [&far, &slow].into_iter());
        assert!((v - (10.0 + 54f64.sqrt())).abs() < 1e-9, "{v}");
        let mut other_lane = slow.clone();
        other_lane.lane = 0;
        assert_eq!(fallback_speed(&ego, 25.0, [&other_lane].into_iter()), 25.0);
        let mut stopped = vehicle("env3", 105.0, 0.0);
        stopped.speed = 0.0;
        assert_eq!(fallback_speed(&ego, 25.0, [&stopped].into_iter()), 0.0);
    }

    #[test]
    fn box_test() {
        let a = vehicle("veh1", 100.0, 0.0);
        assert!(overlaps(&a, &vehicle("env1", 104.0, 0.0)));
        assert!(!overlaps(&a, &vehicle("env1", 104.01, 0.0)));
        assert!(overlaps(&a, &vehicle("env1", 102.0, 1.8)));
        assert!(!overlaps(&a, &vehicle("env1", 102.0, 3.6)));
    }

    #[test]
    fn collisions_name_every_vehicle_involved() {
        let cavs = [vehicle("veh2", 100.0, 0.0), vehicle("veh10", 200.0, 0.0)];
        let env = [vehicle("env3", 103.0, 0.5), vehicle("env4", 150.0, 0.0)];
        let ids: Vec<String> = collisions(&cavs, &env)
            .iter()
            .map(|v| v.to_string())
            .collect();
        assert_eq!(ids, ["env3", "veh2"]);
        let env = [vehicle("env4", 150.0, 0.0)];
        assert!(collisions(&cavs, &env).is_empty());
    }

    #[test]
    fn the_indexed_collision_test_finds_what_all_pairs_find() {
        // Dense, seeded scenes of CAVs and traffic with long and short vehicles and
        // lane offsets: the index by x must name exactly the vehicles all pairs do.
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut next = || rng.next_f64();
        let mut found = 0;
        for _ in 0..200 {
            let mut make = |name: String| {
                let mut v = vehicle(&name, next() * 300.0, (next() * 3.0).floor() * 3.2);
                v.length = if next() < 0.2 { 16.5 } else { 4.0 + next() };
                v.heading = (next() - 0.5) * 0.2;
                v
            };
            let cavs: Vec<VehicleState> = (1..=12).map(|i| make(format!("veh{i}"))).collect();
            let env: Vec<VehicleState> = (0..30).map(|i| make(format!("env{i}"))).collect();
            let mut all_pairs = Vec::new();
            for (i, a) in cavs.iter().enumerate() {
                for b in cavs[i + 1..].iter().chain(env.iter()) {
                    if overlaps(a, b) {
                        all_pairs.push(a.id.clone());
                        all_pairs.push(b.id.clone());
                    }
                }
            }
            all_pairs.sort();
            all_pairs.dedup();
            found += all_pairs.len();
            assert_eq!(collisions(&cavs, &env), all_pairs);
        }
        assert!(
            found > 100,
            "the scenes must collide often enough to test: {found}"
        );
    }

    #[test]
    fn their_collision_test_compares_a_cav_with_its_neighbours_and_ten_nearest() {
        use crate::tasks::tests::world;
        let cavs: BTreeMap<_, _> = [vehicle("veh1", 100.0, 0.0), vehicle("veh2", 103.0, 0.0)]
            .into_iter()
            .map(|v| (v.id.clone(), v))
            .collect();
        let answer = |front: Option<&str>| Answer {
            neighbours: convoy_proto::NeighbourIds {
                front: front.map(|f| f.parse().unwrap()),
                ..Default::default()
            },
            target_lane: 0,
        };
        let perception = (150.0, 10);
        let road = world(&cavs, &[]);
        // Overlapping CAVs that do not name each other: ours collide, theirs not.
        let silent: BTreeMap<_, _> = [
            (VehicleId::cav(1), answer(None)),
            (VehicleId::cav(2), answer(None)),
        ]
        .into_iter()
        .collect();
        assert_eq!(collisions(road.cavs.values(), road.env.values()).len(), 2);
        assert!(neighbour_collisions(&road, &silent, perception).is_empty());
        // One naming the other is enough.
        let mut named = silent.clone();
        named.insert(VehicleId::cav(1), answer(Some("veh2")));
        assert_eq!(
            neighbour_collisions(&road, &named, perception),
            [VehicleId::cav(1), VehicleId::cav(2)]
        );
        // An environment vehicle on veh1's box: found while among its ten nearest ...
        let lone: BTreeMap<_, _> = [vehicle("veh1", 100.0, 0.0)]
            .into_iter()
            .map(|v| (v.id.clone(), v))
            .collect();
        let bump = vehicle("env0", 103.9, 0.5);
        let road = world(&lone, &[(bump.id.clone(), bump.clone())]);
        assert_eq!(neighbour_collisions(&road, &silent, perception).len(), 2);
        // ... missed when ten others, in lanes far away, are nearer along the road.
        let mut env: Vec<(VehicleId, VehicleState)> = (1..=10)
            .map(|i| {
                let v = vehicle(&format!("env{i}"), 100.0, 7.2 + f64::from(i) * 3.6);
                (v.id.clone(), v)
            })
            .collect();
        env.push((bump.id.clone(), bump));
        let road = world(&lone, &env);
        assert!(neighbour_collisions(&road, &silent, perception).is_empty());
        assert_eq!(collisions(road.cavs.values(), road.env.values()).len(), 2);
    }
}
