//! The episode's tasks (SPEC §4): who is assigned what at which step — the scenario's
//! task and schedule, resolved for a seed — and the success criteria the referee judges
//! on the positions SUMO reports.

use crate::rng::SplitMix64;
use crate::world::World;
use convoy_proto::{Assignment, Lane, NeighbourIds, TaskKind, VehicleId, VehicleState};
use convoy_scenario::{ErrorTerms, LeaveTest, Referee, Scenario};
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

impl Answer {
    /// The neighbours the command names, in slot order.
    pub fn named(&self) -> impl Iterator<Item = &VehicleId> {
        let n = &self.neighbours;
        [
            &n.front_right,
            &n.back_right,
            &n.front,
            &n.back,
            &n.front_left,
            &n.back_left,
        ]
        .into_iter()
        .flatten()
    }
}

/// The lane a CAV is heading for: its command's target, else the lane it is in.
fn target_lane(answers: &BTreeMap<VehicleId, Answer>, v: &VehicleState) -> Lane {
    answers.get(&v.id).map_or(v.lane, |a| a.target_lane)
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
    referee: Referee,
    /// What a CAV perceives (`run.perception_range`, `run.perception_max`).
    perception: (f64, usize),
    decision_every: u64,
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
    let formation_lane = sc.convoy.formation_lane(vehicle);
    match task {
        // The lane it holds in the formation (the reference's scene text sends an
        // avoiding CAV with nobody near there).
        TaskKind::Avoid => Assignment {
            desired_lane: formation_lane,
            ..Assignment::AVOID
        },
        TaskKind::Leave | TaskKind::Left => Assignment::plain(task),
        TaskKind::Join => Assignment {
            desired_lane: Some(formation_lane.unwrap_or(sc.convoy.lanes[0])),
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
            referee: sc.referee,
            perception: (sc.run.perception_range, sc.run.perception_max),
            decision_every: u64::from(sc.run.decision_every.max(1)),
        }
    }

    /// The assignments that take effect at `step`.
    pub fn due(&self, step: u64) -> &[(VehicleId, Assignment)] {
        self.due.get(&step).map_or(&[], Vec::as_slice)
    }

    /// SPEC §4's position error of `id`: over the neighbours its command named, the sum
    /// of | |x_n − x| − d |, d = D_safe in the same lane and D_safe / 2 in an adjacent
    /// one; with [`ErrorTerms::Centimetres`] each term rounded to the centimetre first.
    /// Infinite when a neighbour is not on the road.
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
        let term = |e: f64| match self.referee.position_error {
            ErrorTerms::Exact => e,
            ErrorTerms::Centimetres => (e * 100.0).round() / 100.0,
        };
        slots
            .iter()
            .filter_map(|(n, f)| n.as_ref().map(|n| (n, f)))
            .map(|(n, f)| {
                cavs.get(n).map_or(f64::INFINITY, |v| {
                    term(((v.x - ego.x).abs() - f * self.d_safe).abs())
                })
            })
            .sum()
    }

    /// Whether `leaver` has left the convoy ([`LeaveTest`]): no other CAV on the road
    /// that has not left is within communication range of it, or (theirs) none would
    /// fill one of its six neighbour slots, found as their loop finds them: a CAV later
    /// in the convoy's order where it was at the start of the step
    /// ([`World::before`]), and on the step before a decision step a second search over
    /// the fresh positions (`run.py`'s `get_all_lead_cvs`).
    pub fn has_left(
        &self,
        leaver: &VehicleId,
        world: &World,
        answers: &BTreeMap<VehicleId, Answer>,
        assigned: &Assigned,
    ) -> bool {
        let Some(me) = world.cavs.get(leaver) else {
            return false;
        };
        let members: Vec<&VehicleState> = world
            .cavs
            .values()
            .filter(|v| v.id != *leaver && task_of(assigned, &v.id) != TaskKind::Left)
            .collect();
        match self.referee.leave {
            LeaveTest::OutOfRange => members.iter().all(|v| (v.x - me.x).abs() > self.comm_range),
            LeaveTest::NoNeighbour => {
                let mine = target_lane(answers, me);
                let (ahead, behind) = self.slot_reach(me, mine, world);
                let (step, before) = match &world.before {
                    Some((s, b)) => (Some(*s), Some(b)),
                    None => (None, None),
                };
                let my_number = leaver.cav_number();
                let stale = |v: &VehicleState| match (
                    before.and_then(|b| b.get(&v.id)),
                    v.id.cav_number(),
                    my_number,
                ) {
                    (Some(b), Some(n), Some(m)) if n > m => (b.x, b.lane),
                    _ => (v.x, v.lane),
                };
                let fresh = |v: &VehicleState| (v.x, v.lane);
                let candidate = |pose: &dyn Fn(&VehicleState) -> (f64, Lane)| {
                    members.iter().any(|v| {
                        let (x, lane) = pose(v);
                        let theirs = target_lane(answers, v);
                        // `sumo/convoyVehicle.py:57-66`: lanes within one; a CAV
                        // changing lanes only into the same-lane slots, and only when
                        // it leaves or enters the leaver's target lane.
                        let lanes = (i16::from(theirs) - i16::from(mine)).abs() <= 1
                            && (theirs == lane || theirs == mine || lane == mine);
                        let dx = x - me.x;
                        lanes && ((0.0..=ahead).contains(&dx) || (-behind..0.0).contains(&dx))
                    })
                };
                let again = step.is_some_and(|s| (s + 1) % self.decision_every == 0);
                !(candidate(&stale) || (again && candidate(&fresh)))
            }
        }
    }

    /// How far ahead and behind their neighbour search reaches from `me` heading for
    /// `lane` (`sumo/convoyVehicle.py:70-83`): to the nearest environment vehicle it
    /// perceives ahead (behind) in its lane or target lane, else the communication range
    /// — further than the range when that vehicle is further.
    fn slot_reach(&self, me: &VehicleState, lane: Lane, world: &World) -> (f64, f64) {
        let (mut ahead, mut behind) = (None::<f64>, None::<f64>);
        for e in world.perceived(me, self.perception.0, self.perception.1) {
            if e.lane != lane && e.lane != me.lane {
                continue;
            }
            let dx = e.x - me.x;
            if dx > 0.0 {
                ahead = Some(ahead.map_or(dx, |a| a.min(dx)));
            } else if dx < 0.0 {
                behind = Some(behind.map_or(-dx, |b| b.min(-dx)));
            }
        }
        (
            ahead.unwrap_or(self.comm_range),
            behind.unwrap_or(self.comm_range),
        )
    }

    /// Whether the task's criterion holds after a step: `cavs` as SUMO reports them,
    /// `answers` the commands of the step (a CAV without one fails join and escort),
    /// `assigned` every CAV's assignment in it (none: avoid). Avoid has no criterion
    /// here (its goal is the road's end).
    pub fn holds(
        &self,
        world: &World,
        answers: &BTreeMap<VehicleId, Answer>,
        assigned: &Assigned,
    ) -> bool {
        let cavs = &world.cavs;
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
            TaskKind::Leave => self.has_left(vehicle, world, answers, assigned),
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
pub(crate) mod tests {
    use super::*;
    use crate::world::tests::vehicle;

    /// A road of these CAVs and environment vehicles (unindexed: queries scan).
    pub(crate) fn world(
        cavs: &BTreeMap<VehicleId, VehicleState>,
        env: &[(VehicleId, VehicleState)],
    ) -> World {
        let mut w = World::new(cavs.keys().cloned());
        w.cavs = cavs.clone();
        w.env = env.iter().cloned().collect();
        w
    }

    pub(crate) fn at(id: &str, x: f64, lane: Lane) -> (VehicleId, VehicleState) {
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
            !plan.holds(&world(&cavs, &[]), &answers, &none),
            "not before veh1 is told to join"
        );
        assert!(plan.holds(&world(&cavs, &[]), &answers, &tasks));
        // 2 cm out.
        let mut off = cavs.clone();
        off.get_mut(&VehicleId::cav(1)).unwrap().x = 79.98;
        assert!(!plan.holds(&world(&off, &[]), &answers, &tasks));
        // Not linked.
        let mut alone = answers.clone();
        alone.insert(VehicleId::cav(1), answer(ids(None, None)));
        assert!(!plan.holds(&world(&cavs, &[]), &alone, &tasks));
        // A CAV that names no neighbour with others in range.
        let mut nobody = answers.clone();
        nobody.insert(VehicleId::cav(5), answer(ids(None, None)));
        assert!(!plan.holds(&world(&cavs, &[]), &nobody, &tasks));
        // A CAV without a command this step.
        let mut missing = answers.clone();
        missing.remove(&VehicleId::cav(5));
        assert!(!plan.holds(&world(&cavs, &[]), &missing, &tasks));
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
        assert!(plan.has_left(&VehicleId::cav(4), &world(&cavs, &[]), &none, &tasks));
        assert!(plan.holds(&world(&cavs, &[]), &none, &tasks));
        cavs.get_mut(&VehicleId::cav(1)).unwrap().x = 140.0;
        assert!(
            !plan.holds(&world(&cavs, &[]), &none, &tasks),
            "exactly 60 m is in range"
        );
        tasks.insert(VehicleId::cav(1), Assignment::plain(TaskKind::Left));
        assert!(
            plan.holds(&world(&cavs, &[]), &none, &tasks),
            "veh1 has left itself"
        );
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
        assert!(plan.holds(&world(&cavs, &[]), &answers, &desired));
        let mut moving = answers.clone();
        moving.get_mut(&VehicleId::cav(4)).unwrap().target_lane = 2;
        assert!(
            !plan.holds(&world(&cavs, &[]), &moving, &desired),
            "still changing lanes"
        );
        let mut elsewhere = desired.clone();
        elsewhere.insert(VehicleId::cav(4), lane(0));
        assert!(
            !plan.holds(&world(&cavs, &[]), &answers, &elsewhere),
            "not in its desired lane"
        );
    }

    fn reference(kind: TaskKind) -> Scenario {
        let mut sc = Scenario::reference();
        sc.task.kind = kind;
        sc.validate().unwrap();
        sc
    }

    #[test]
    fn their_error_terms_are_rounded_to_the_centimetre_before_the_sum() {
        let ours = TaskPlan::of(&scenario(TaskKind::Join), 1);
        let theirs = TaskPlan::of(&reference(TaskKind::Join), 1);
        // veh3 between veh1 and veh5, each term 4 mm out: 12 mm in all.
        let cavs: BTreeMap<_, _> = [
            at("veh1", 80.004, 1),
            at("veh3", 90.0, 1),
            at("veh5", 99.996, 1),
        ]
        .into_iter()
        .collect();
        let nb = ids(Some("veh5"), Some("veh1"));
        let id = VehicleId::cav(3);
        let road = world(&cavs, &[]);
        assert!((ours.position_error(&id, &nb, &road.cavs) - 0.008).abs() < 1e-9);
        assert_eq!(theirs.position_error(&id, &nb, &road.cavs), 0.0);
        let tasks: Assigned = [(VehicleId::cav(1), Assignment::plain(TaskKind::Join))]
            .into_iter()
            .collect();
        let answer = |nb| Answer {
            neighbours: nb,
            target_lane: 1,
        };
        let answers: BTreeMap<_, _> = [
            (VehicleId::cav(1), answer(ids(Some("veh3"), None))),
            (id.clone(), answer(nb.clone())),
            (VehicleId::cav(5), answer(ids(None, Some("veh3")))),
        ]
        .into_iter()
        .collect();
        // veh3's 8 mm sum passes ours, and every rounded term theirs.
        assert!(ours.holds(&road, &answers, &tasks));
        assert!(theirs.holds(&road, &answers, &tasks));
        // 6 mm at one link: within our 1 cm for the sum, a whole centimetre theirs.
        let mut off = cavs.clone();
        off.get_mut(&VehicleId::cav(1)).unwrap().x = 80.0;
        off.get_mut(&VehicleId::cav(5)).unwrap().x = 100.006;
        let road = world(&off, &[]);
        assert!(ours.holds(&road, &answers, &tasks));
        assert!(!theirs.holds(&road, &answers, &tasks));
        assert_eq!(theirs.position_error(&id, &nb, &road.cavs), 0.01);
        // A third link of 4 mm (veh7 ahead on the left): 12 mm for ours, still none
        // theirs.
        let mut three = cavs.clone();
        three.extend([at("veh7", 95.004, 2)]);
        let mut linked = answers.clone();
        let nb3 = NeighbourIds {
            front_left: Some(VehicleId::cav(7)),
            ..nb.clone()
        };
        linked.insert(id.clone(), answer(nb3));
        linked.insert(
            VehicleId::cav(7),
            answer(NeighbourIds {
                back_right: Some(id.clone()),
                ..NeighbourIds::default()
            }),
        );
        let road = world(&three, &[]);
        assert!(!ours.holds(&road, &linked, &tasks));
        assert!(theirs.holds(&road, &linked, &tasks));
    }

    #[test]
    fn their_leaver_has_left_when_no_member_would_fill_one_of_its_slots() {
        let ours = TaskPlan::of(&scenario(TaskKind::Leave), 1);
        let theirs = TaskPlan::of(&reference(TaskKind::Leave), 1);
        let leaver = VehicleId::cav(4);
        let tasks: Assigned = [(leaver.clone(), Assignment::plain(TaskKind::Leave))]
            .into_iter()
            .collect();
        let none = BTreeMap::new();
        let left = |plan: &TaskPlan,
                    cavs: &[(VehicleId, VehicleState)],
                    env: &[(VehicleId, VehicleState)]| {
            let cavs: BTreeMap<_, _> = cavs.iter().cloned().collect();
            plan.has_left(&leaver, &world(&cavs, env), &none, &tasks)
        };
        let me = at("veh4", 200.0, 2);
        // Two lanes away, 20 m behind: in range (ours), in no slot (theirs).
        let two_lanes = [me.clone(), at("veh1", 180.0, 0)];
        assert!(!left(&ours, &two_lanes, &[]));
        assert!(left(&theirs, &two_lanes, &[]));
        // One lane away, 50 m ahead: a neighbour in both.
        let beside = [me.clone(), at("veh1", 250.0, 1)];
        assert!(!left(&ours, &beside, &[]) && !left(&theirs, &beside, &[]));
        // An environment vehicle in the leaver's lane 20 m ahead hides the member 50 m
        // ahead from their search; not from our range.
        let ahead_env = [at("env0", 220.0, 2)];
        assert!(!left(&ours, &beside, &ahead_env));
        assert!(left(&theirs, &beside, &ahead_env));
        // One 100 m ahead stretches their search past the 60 m range: a member 80 m
        // ahead is still a neighbour (ours: out of range, left).
        let far = [me.clone(), at("veh1", 280.0, 1)];
        let far_env = [at("env0", 300.0, 2)];
        assert!(left(&ours, &far, &far_env));
        assert!(
            !left(&theirs, &far, &far_env),
            "their reach follows the vehicle ahead"
        );
        // An environment vehicle in a lane neither drives in limits nothing.
        let other_lane = [at("env0", 220.0, 0)];
        assert!(!left(&theirs, &beside, &other_lane));
        // A member heading for the leaver's lane from two lanes away fills its
        // same-lane slot (their lane-change rule): target lanes come from the commands.
        let changing = [me.clone(), at("veh1", 230.0, 1)];
        let cavs: BTreeMap<_, _> = changing.iter().cloned().collect();
        let heading: BTreeMap<_, _> = [(
            VehicleId::cav(1),
            Answer {
                neighbours: NeighbourIds::default(),
                target_lane: 0,
            },
        )]
        .into_iter()
        .collect();
        // veh1 in lane 1 heading for lane 0: its target is two from the leaver's lane 2.
        assert!(theirs.has_left(&leaver, &world(&cavs, &[]), &heading, &tasks));
        assert!(!theirs.has_left(&leaver, &world(&cavs, &[]), &none, &tasks));
    }

    #[test]
    fn their_leave_test_sees_later_cavs_where_the_step_began() {
        let theirs = TaskPlan::of(&reference(TaskKind::Leave), 1);
        let leaver = VehicleId::cav(3);
        let tasks: Assigned = [(leaver.clone(), Assignment::plain(TaskKind::Leave))]
            .into_iter()
            .collect();
        let none = BTreeMap::new();
        // veh7 59.4 m behind now; at the start of the step it was where 60.6 m is now.
        let cavs: BTreeMap<_, _> = [at("veh3", 200.0, 2), at("veh7", 140.6, 1)]
            .into_iter()
            .collect();
        let mut road = world(&cavs, &[]);
        assert!(
            !theirs.has_left(&leaver, &road, &none, &tasks),
            "fresh: in range"
        );
        let mut before = cavs.clone();
        before.get_mut(&VehicleId::cav(7)).unwrap().x = 139.4;
        road.before = Some((100, before.clone()));
        assert!(
            theirs.has_left(&leaver, &road, &none, &tasks),
            "veh7 (later in the order) where the step began: out of range"
        );
        // After step 109 comes a decision step's second search, over fresh positions.
        road.before = Some((109, before));
        assert!(!theirs.has_left(&leaver, &road, &none, &tasks));
        // An earlier CAV is always seen fresh.
        let cavs: BTreeMap<_, _> = [at("veh3", 200.0, 2), at("veh1", 140.6, 1)]
            .into_iter()
            .collect();
        let mut road = world(&cavs, &[]);
        let mut before = cavs.clone();
        before.get_mut(&VehicleId::cav(1)).unwrap().x = 139.4;
        road.before = Some((100, before));
        assert!(!theirs.has_left(&leaver, &road, &none, &tasks));
    }
}
