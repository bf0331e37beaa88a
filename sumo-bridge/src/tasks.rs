//! The episode's tasks (SPEC §4): who is assigned what at which step — the scenario's
//! task and schedule, resolved for a seed — and the success criteria the referee judges
//! on the positions SUMO reports.

use crate::rng::SplitMix64;
use convoy_proto::{Assignment, Lane, NeighbourIds, TaskKind, VehicleId, VehicleState};
use convoy_scenario::Scenario;
use std::collections::BTreeMap;

/// The escort slots of the paper's formation around `veh4` (REFERENCE, Prompts).
const ESCORT_SLOTS: [&str; 8] = [
    "10 m behind {p} in the same lane",
    "5 m behind {p} in the lane on its right",
    "5 m behind {p} in the lane on its left",
    "",
    "5 m ahead of {p} in the lane on its left",
    "5 m ahead of {p} in the lane on its right",
    "10 m ahead of {p} in the same lane",
    "10 m ahead of veh7 in the same lane as {p}",
];

/// Every CAV's present assignment; a CAV without one avoids obstacles.
pub type Assigned = BTreeMap<VehicleId, Assignment>;

/// The task of `id` in `assigned`.
pub fn task_of(assigned: &Assigned, id: &VehicleId) -> TaskKind {
    assigned.get(id).map_or(TaskKind::Avoid, |a| a.task)
}

/// What a CAV's command says that the criteria need.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub neighbours: NeighbourIds,
    pub target_lane: Lane,
}

/// An episode's assignments and criterion.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskPlan {
    pub kind: TaskKind,
    /// The CAV the task is about: the joining or leaving one, the protected one.
    pub vehicle: Option<VehicleId>,
    /// Assignments by the step they take effect at.
    due: BTreeMap<u64, Vec<(VehicleId, Assignment)>>,
    tolerance: f64,
    d_safe: f64,
    comm_range: f64,
}

/// The step that starts at or after `at_s`.
fn step_of(at_s: f64, dt: f64) -> u64 {
    (at_s / dt - 1e-9).ceil().max(0.0) as u64
}

/// The CAV a task is about, for `seed`: join's joiner (default `veh1`), leave's leaver
/// (default drawn from the seed), escort's protected vehicle.
pub fn task_vehicle(sc: &Scenario, seed: u64) -> Option<VehicleId> {
    let t = &sc.task;
    match t.kind {
        // A scenario's task is never `Left` (its parser refuses it).
        TaskKind::Avoid | TaskKind::Left => None,
        TaskKind::Join => Some(t.joiner()),
        TaskKind::Leave => Some(t.vehicle.clone().unwrap_or_else(|| {
            let mut rng = SplitMix64::new(seed ^ 0x1EA7_E000_0000_0005);
            VehicleId::cav(1 + rng.below(u64::from(sc.convoy.cavs)) as u32)
        })),
        TaskKind::Escort => Some(t.protected.clone()),
    }
}

/// What `task` means for `vehicle` in `sc`: its desired lane, slot, protected vehicle.
pub fn assignment(sc: &Scenario, vehicle: &VehicleId, task: TaskKind) -> Assignment {
    let index = (1..=sc.convoy.cavs)
        .position(|n| VehicleId::cav(n) == *vehicle)
        .unwrap_or(0);
    match task {
        TaskKind::Avoid => Assignment::AVOID,
        TaskKind::Leave | TaskKind::Left => Assignment::plain(task),
        TaskKind::Join => Assignment {
            desired_lane: Some(sc.convoy.lanes[index % 2]),
            ..Assignment::plain(TaskKind::Join)
        },
        TaskKind::Escort => {
            let t = &sc.task;
            let paper = t.escort_lanes == [1, 0, 2, 1, 2, 0, 1, 1] && sc.convoy.cavs == 8;
            let slot = if *vehicle == t.protected {
                Some("you are the protected vehicle".to_owned())
            } else if paper && t.protected == VehicleId::cav(4) {
                Some(ESCORT_SLOTS[index].replace("{p}", t.protected.as_str()))
            } else {
                None
            };
            Assignment {
                desired_lane: t.escort_lanes.get(index).copied(),
                protected: Some(t.protected.clone()),
                slot,
                ..Assignment::plain(TaskKind::Escort)
            }
        }
    }
}

impl TaskPlan {
    /// The plan of `sc` for `seed`.
    pub fn of(sc: &Scenario, seed: u64) -> Self {
        let t = &sc.task;
        let dt = sc.run.dt;
        let vehicle = task_vehicle(sc, seed);
        let mut due: BTreeMap<u64, Vec<(VehicleId, Assignment)>> = BTreeMap::new();
        let at = step_of(t.at_s, dt);
        match t.kind {
            TaskKind::Avoid | TaskKind::Left => {}
            TaskKind::Escort => {
                for id in sc.convoy.ids() {
                    let a = assignment(sc, &id, TaskKind::Escort);
                    due.entry(at).or_default().push((id, a));
                }
            }
            TaskKind::Join | TaskKind::Leave => {
                if let Some(v) = &vehicle {
                    let a = assignment(sc, v, t.kind);
                    due.entry(at).or_default().push((v.clone(), a));
                }
            }
        }
        for s in &t.schedule {
            let a = assignment(sc, &s.vehicle, s.task);
            let list = due.entry(step_of(s.at_s, dt)).or_default();
            // A later entry for the same vehicle and step wins.
            list.retain(|(v, _)| *v != s.vehicle);
            list.push((s.vehicle.clone(), a));
        }
        Self {
            kind: t.kind,
            vehicle,
            due,
            tolerance: t.position_tolerance,
            d_safe: t.d_safe,
            comm_range: sc.run.comm_range,
        }
    }

    /// The assignments that take effect at `step`.
    pub fn due(&self, step: u64) -> &[(VehicleId, Assignment)] {
        self.due.get(&step).map_or(&[], Vec::as_slice)
    }

    /// SPEC §4's position error of `id`: over the neighbours its command named, the sum
    /// of | |x_n − x| − d |, d = D_safe in the same lane and D_safe / 2 in an adjacent
    /// one. Infinite when a neighbour is not on the road.
    pub fn position_error(
        &self,
        id: &VehicleId,
        nb: &NeighbourIds,
        cavs: &BTreeMap<VehicleId, VehicleState>,
    ) -> f64 {
        let Some(ego) = cavs.get(id) else {
            return f64::INFINITY;
        };
        let slots = [
            (&nb.front_right, 0.5),
            (&nb.back_right, 0.5),
            (&nb.front, 1.0),
            (&nb.back, 1.0),
            (&nb.front_left, 0.5),
            (&nb.back_left, 0.5),
        ];
        slots
            .iter()
            .filter_map(|(n, f)| n.as_ref().map(|n| (n, f)))
            .map(|(n, f)| {
                cavs.get(n).map_or(f64::INFINITY, |v| {
                    ((v.x - ego.x).abs() - f * self.d_safe).abs()
                })
            })
            .sum()
    }

    /// Whether `leaver` is out of communication range of every other CAV on the road
    /// that has not left.
    pub fn has_left(
        &self,
        leaver: &VehicleId,
        cavs: &BTreeMap<VehicleId, VehicleState>,
        assigned: &Assigned,
    ) -> bool {
        let Some(me) = cavs.get(leaver) else {
            return false;
        };
        cavs.values()
            .filter(|v| v.id != *leaver && task_of(assigned, &v.id) != TaskKind::Left)
            .all(|v| (v.x - me.x).abs() > self.comm_range)
    }

    /// Whether the task's criterion holds after a step: `cavs` as SUMO reports them,
    /// `answers` the commands of the step (a CAV without one fails join and escort),
    /// `assigned` every CAV's assignment in it (none: avoid). Avoid has no criterion
    /// here (its goal is the road's end).
    pub fn holds(
        &self,
        cavs: &BTreeMap<VehicleId, VehicleState>,
        answers: &BTreeMap<VehicleId, Answer>,
        assigned: &Assigned,
    ) -> bool {
        let Some(vehicle) = &self.vehicle else {
            return false;
        };
        // Not before the task is given.
        let given = match self.kind {
            TaskKind::Avoid | TaskKind::Left => false,
            TaskKind::Join => task_of(assigned, vehicle) == TaskKind::Join,
            TaskKind::Leave => {
                matches!(task_of(assigned, vehicle), TaskKind::Leave | TaskKind::Left)
            }
            TaskKind::Escort => task_of(assigned, vehicle) == TaskKind::Escort,
        };
        if !given {
            return false;
        }
        // The errors are over the neighbours each command names; a CAV with another
        // member in range that names none is not in formation (an agent cannot pass
        // by naming nobody).
        let in_formation = |id: &VehicleId| {
            answers.get(id).is_some_and(|a| {
                let named = a.neighbours != NeighbourIds::default();
                let near = cavs.get(id).is_some_and(|me| {
                    cavs.values().any(|v| {
                        v.id != *id
                            && task_of(assigned, &v.id) != TaskKind::Left
                            && (v.x - me.x).abs() <= self.comm_range
                    })
                });
                (named || !near) && self.position_error(id, &a.neighbours, cavs) < self.tolerance
            })
        };
        let members = || {
            cavs.keys()
                .filter(|id| task_of(assigned, id) != TaskKind::Left)
        };
        match self.kind {
            TaskKind::Avoid | TaskKind::Left => false,
            TaskKind::Join => {
                let linked = answers
                    .get(vehicle)
                    .is_some_and(|a| a.neighbours.front.is_some() || a.neighbours.back.is_some());
                linked && cavs.contains_key(vehicle) && members().all(in_formation)
            }
            TaskKind::Leave => self.has_left(vehicle, cavs, assigned),
            TaskKind::Escort => members().all(|id| {
                let lane = assigned.get(id).and_then(|a| a.desired_lane);
                let settled = lane.is_some()
                    && cavs.get(id).map(|v| v.lane) == lane
                    && answers.get(id).map(|a| a.target_lane) == lane;
                settled && in_formation(id)
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::tests::vehicle;

    fn at(id: &str, x: f64, lane: Lane) -> (VehicleId, VehicleState) {
        let mut v = vehicle(id, x, 0.0);
        v.lane = lane;
        (v.id.clone(), v)
    }

    fn scenario(kind: TaskKind) -> Scenario {
        let mut sc = Scenario::default();
        sc.task.kind = kind;
        sc.validate().unwrap();
        sc
    }

    fn ids(front: Option<&str>, back: Option<&str>) -> NeighbourIds {
        let id = |s: Option<&str>| s.map(|s| s.parse().unwrap());
        NeighbourIds {
            front: id(front),
            back: id(back),
            ..NeighbourIds::default()
        }
    }

    #[test]
    fn assignments_come_at_their_step() {
        let mut sc = scenario(TaskKind::Leave);
        sc.task.vehicle = Some(VehicleId::cav(3));
        sc.task.schedule.push(convoy_scenario::Scheduled {
            vehicle: VehicleId::cav(6),
            task: TaskKind::Leave,
            at_s: 2.0,
        });
        let plan = TaskPlan::of(&sc, 1);
        assert_eq!(plan.due(0).len(), 1);
        assert_eq!(plan.due(0)[0].0, VehicleId::cav(3));
        assert_eq!(
            plan.due(80)[0].0,
            VehicleId::cav(6),
            "2 s at 0.025 s a step"
        );
        assert!(plan.due(79).is_empty() && plan.due(81).is_empty());
        let esc = TaskPlan::of(&scenario(TaskKind::Escort), 1);
        let lanes: Vec<Option<Lane>> = esc.due(0).iter().map(|(_, a)| a.desired_lane).collect();
        let want: Vec<Option<Lane>> = [1, 0, 2, 1, 2, 0, 1, 1].into_iter().map(Some).collect();
        assert_eq!(lanes, want);
        let slot = esc.due(0)[7].1.slot.clone().unwrap();
        assert_eq!(slot, "10 m ahead of veh7 in the same lane as veh4");
    }

    #[test]
    fn the_leaver_is_drawn_from_the_seed() {
        let sc = scenario(TaskKind::Leave);
        let a = task_vehicle(&sc, 1);
        assert_eq!(a, task_vehicle(&sc, 1));
        let drawn: std::collections::BTreeSet<_> =
            (1..40).filter_map(|s| task_vehicle(&sc, s)).collect();
        assert!(drawn.len() > 4, "{drawn:?}");
        assert!(drawn.iter().all(|v| sc.convoy.ids().contains(v)));
    }

    #[test]
    fn join_needs_a_same_lane_link_and_every_error_small() {
        let plan = TaskPlan::of(&scenario(TaskKind::Join), 1);
        let cavs: BTreeMap<_, _> = [
            at("veh1", 80.0, 1),
            at("veh3", 90.0, 1),
            at("veh5", 100.0, 1),
        ]
        .into_iter()
        .collect();
        let none = Assigned::new();
        let tasks: Assigned = [(VehicleId::cav(1), Assignment::plain(TaskKind::Join))]
            .into_iter()
            .collect();
        let mut answers: BTreeMap<VehicleId, Answer> = BTreeMap::new();
        let answer = |nb| Answer {
            neighbours: nb,
            target_lane: 1,
        };
        answers.insert(VehicleId::cav(1), answer(ids(Some("veh3"), None)));
        answers.insert(VehicleId::cav(3), answer(ids(Some("veh5"), Some("veh1"))));
        answers.insert(VehicleId::cav(5), answer(ids(None, Some("veh3"))));
        assert!(
            !plan.holds(&cavs, &answers, &none),
            "not before veh1 is told to join"
        );
        assert!(plan.holds(&cavs, &answers, &tasks));
        // 2 cm out.
        let mut off = cavs.clone();
        off.get_mut(&VehicleId::cav(1)).unwrap().x = 79.98;
        assert!(!plan.holds(&off, &answers, &tasks));
        // Not linked.
        let mut alone = answers.clone();
        alone.insert(VehicleId::cav(1), answer(ids(None, None)));
        assert!(!plan.holds(&cavs, &alone, &tasks));
        // A CAV that names no neighbour with others in range.
        let mut nobody = answers.clone();
        nobody.insert(VehicleId::cav(5), answer(ids(None, None)));
        assert!(!plan.holds(&cavs, &nobody, &tasks));
        // A CAV without a command this step.
        let mut missing = answers.clone();
        missing.remove(&VehicleId::cav(5));
        assert!(!plan.holds(&cavs, &missing, &tasks));
    }

    #[test]
    fn leave_holds_out_of_range_of_everyone_but_those_who_left() {
        let mut sc = scenario(TaskKind::Leave);
        sc.task.vehicle = Some(VehicleId::cav(4));
        let plan = TaskPlan::of(&sc, 1);
        let mut cavs: BTreeMap<_, _> = [
            at("veh4", 200.0, 2),
            at("veh1", 139.9, 1),
            at("veh2", 100.0, 0),
        ]
        .into_iter()
        .collect();
        let mut tasks: Assigned = [(VehicleId::cav(4), Assignment::plain(TaskKind::Leave))]
            .into_iter()
            .collect();
        let none = BTreeMap::new();
        assert!(plan.has_left(&VehicleId::cav(4), &cavs, &tasks));
        assert!(plan.holds(&cavs, &none, &tasks));
        cavs.get_mut(&VehicleId::cav(1)).unwrap().x = 140.0;
        assert!(
            !plan.holds(&cavs, &none, &tasks),
            "exactly 60 m is in range"
        );
        tasks.insert(VehicleId::cav(1), Assignment::plain(TaskKind::Left));
        assert!(plan.holds(&cavs, &none, &tasks), "veh1 has left itself");
    }

    #[test]
    fn escort_needs_every_cav_settled_in_its_lane() {
        let plan = TaskPlan::of(&scenario(TaskKind::Escort), 1);
        let cavs: BTreeMap<_, _> = [at("veh1", 90.0, 1), at("veh4", 100.0, 1)]
            .into_iter()
            .collect();
        let lane = |l| Assignment {
            desired_lane: Some(l),
            ..Assignment::plain(TaskKind::Escort)
        };
        let desired: Assigned = [(VehicleId::cav(1), lane(1)), (VehicleId::cav(4), lane(1))]
            .into_iter()
            .collect();
        let mut answers = BTreeMap::new();
        answers.insert(
            VehicleId::cav(1),
            Answer {
                neighbours: ids(Some("veh4"), None),
                target_lane: 1,
            },
        );
        answers.insert(
            VehicleId::cav(4),
            Answer {
                neighbours: ids(None, Some("veh1")),
                target_lane: 1,
            },
        );
        assert!(plan.holds(&cavs, &answers, &desired));
        let mut moving = answers.clone();
        moving.get_mut(&VehicleId::cav(4)).unwrap().target_lane = 2;
        assert!(
            !plan.holds(&cavs, &moving, &desired),
            "still changing lanes"
        );
        let mut elsewhere = desired.clone();
        elsewhere.insert(VehicleId::cav(4), lane(0));
        assert!(
            !plan.holds(&cavs, &answers, &elsewhere),
            "not in its desired lane"
        );
    }
}
