//! The locally dynamic distributed graph: each step, the six nearest convoy neighbours of
//! the ego (REFERENCE, Neighbours).

use crate::params::Params;
use crate::peers::Peer;
use convoy_proto::{Lane, NeighbourIds, TaskKind, VehicleId, VehicleState};

/// What the neighbour search needs to know of the ego.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoView {
    pub id: VehicleId,
    /// Front bumper, m along the road, as SUMO reports it.
    pub x: f64,
    /// Lane SUMO reports.
    pub lane: Lane,
    /// The planner's target lane.
    pub target_lane: Lane,
    pub task: TaskKind,
}

/// One of the six neighbour slots, in the reference's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Slot {
    FrontRight,
    BackRight,
    Front,
    Back,
    FrontLeft,
    BackLeft,
}

impl Slot {
    /// The reference's order: `[front-right, back-right, front, back, front-left, back-left]`.
    pub const ALL: [Slot; 6] = [
        Slot::FrontRight,
        Slot::BackRight,
        Slot::Front,
        Slot::Back,
        Slot::FrontLeft,
        Slot::BackLeft,
    ];

    /// The slot of `row` (−1 right, 0 same lane, +1 left) and direction.
    fn of(row: i16, ahead: bool) -> Slot {
        match (row, ahead) {
            (r, true) if r < 0 => Slot::FrontRight,
            (r, false) if r < 0 => Slot::BackRight,
            (0, true) => Slot::Front,
            (0, false) => Slot::Back,
            (_, true) => Slot::FrontLeft,
            (_, false) => Slot::BackLeft,
        }
    }

    /// `front-right`, `back-right`, `front`, `back`, `front-left`, `back-left`.
    pub fn name(self) -> &'static str {
        match self {
            Slot::FrontRight => "front-right",
            Slot::BackRight => "back-right",
            Slot::Front => "front",
            Slot::Back => "back",
            Slot::FrontLeft => "front-left",
            Slot::BackLeft => "back-left",
        }
    }

    pub fn is_front(self) -> bool {
        matches!(self, Slot::FrontRight | Slot::Front | Slot::FrontLeft)
    }

    pub fn same_lane(self) -> bool {
        matches!(self, Slot::Front | Slot::Back)
    }
}

/// The six slots; an empty slot is `None`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Neighbours {
    pub front_right: Option<Peer>,
    pub back_right: Option<Peer>,
    pub front: Option<Peer>,
    pub back: Option<Peer>,
    pub front_left: Option<Peer>,
    pub back_left: Option<Peer>,
}

impl Neighbours {
    /// Fills the six slots from `peers` (the other CAVs heard this step) and `env` (the
    /// perceived environment vehicles), by the reference's rules:
    ///
    /// - a candidate is another CAV that has not left, whose target lane is within one
    ///   lane of the ego's target lane, within `comm_range` of the ego along the road;
    /// - a settled candidate's row (right / same / left) is its target lane relative to
    ///   the ego's target lane; a candidate changing lanes is same-lane when its target
    ///   lane or lane is the ego's target lane, and skipped otherwise;
    /// - front = nearest with Δx ≥ 0, back = nearest with Δx < 0, unless an environment
    ///   vehicle in the ego's lane or target lane is closer in that direction (with
    ///   [`Switches::search_to_traffic`], such a vehicle sets the reach in its direction
    ///   even past `comm_range`);
    /// - a same-lane front nearer than an adjacent-lane front clears the latter (likewise
    ///   behind).
    pub fn find(ego: &EgoView, peers: &[Peer], env: &[VehicleState], p: &Params) -> Self {
        Self::search(
            ego,
            peers,
            env,
            p,
            Neighbours::default(),
            p.switches.stale_later_ids,
        )
    }

    /// The reference's second search of a decision step
    /// ([`Switches::search_again_on_decisions`]): the same rules over every peer's fresh
    /// pose, starting from these slots (their occupants at their fresh poses): a nearer
    /// candidate replaces an occupant; an occupant no candidate beats stays, even one
    /// the first search would not take now.
    pub fn search_again(
        self,
        ego: &EgoView,
        peers: &[Peer],
        env: &[VehicleState],
        p: &Params,
    ) -> Self {
        let fresh =
            |o: Option<Peer>| o.map(|o| peers.iter().find(|q| q.id == o.id).cloned().unwrap_or(o));
        let seed = Neighbours {
            front_right: fresh(self.front_right),
            back_right: fresh(self.back_right),
            front: fresh(self.front),
            back: fresh(self.back),
            front_left: fresh(self.front_left),
            back_left: fresh(self.back_left),
        };
        Self::search(ego, peers, env, p, seed, false)
    }

    /// The search into `nb`'s slots; with `stale`, a peer later in the convoy's order
    /// than the ego is placed where its beacon of the step before put it
    /// ([`Switches::stale_later_ids`]).
    fn search(
        ego: &EgoView,
        peers: &[Peer],
        env: &[VehicleState],
        p: &Params,
        mut nb: Neighbours,
        stale: bool,
    ) -> Self {
        let blocks = |v: &&VehicleState| v.lane == ego.lane || v.lane == ego.target_lane;
        let env_dx = env.iter().filter(blocks).map(|v| v.x - ego.x);
        // The reference counts an environment vehicle level with the ego as neither
        // ahead nor behind.
        let to_traffic = p.switches.search_to_traffic;
        let env_ahead = env_dx
            .clone()
            .filter(|d| *d > 0.0 || (*d == 0.0 && !to_traffic))
            .fold(f64::INFINITY, f64::min);
        let env_behind = env_dx
            .filter(|d| *d < 0.0)
            .map(f64::abs)
            .fold(f64::INFINITY, f64::min);
        // How far the search reaches each way: ours within the V2V range and short of
        // the nearest blocking environment vehicle; the reference's up to that vehicle
        // whatever its distance, or the V2V range when there is none.
        let reach = |env: f64| {
            if to_traffic && env.is_finite() {
                env
            } else {
                env.min(p.comm_range)
            }
        };
        let (reach_ahead, reach_behind) = (reach(env_ahead), reach(env_behind));

        if ego.task == TaskKind::Left {
            return Neighbours::default();
        }
        let ego_n = ego.id.cav_number();
        let pose = |q: &Peer| -> (f64, Lane) {
            match (q.before, q.id.cav_number(), ego_n) {
                (Some(before), Some(n), Some(e)) if stale && n > e => before,
                _ => (q.x, q.lane),
            }
        };
        for peer in peers {
            if peer.id == ego.id || peer.task == TaskKind::Left {
                continue;
            }
            let (x, lane) = pose(peer);
            let diff = i16::from(peer.target_lane) - i16::from(ego.target_lane);
            if diff.abs() > 1 {
                continue;
            }
            let row = if peer.target_lane == lane {
                diff
            } else if peer.target_lane == ego.target_lane || lane == ego.target_lane {
                0
            } else {
                continue;
            };
            let dx = x - ego.x;
            let ahead = dx >= 0.0;
            let dist = dx.abs();
            let reach = if ahead { reach_ahead } else { reach_behind };
            if dist.is_nan() || dist > reach {
                continue;
            }
            let slot = nb.slot_mut(Slot::of(row, ahead));
            let nearer = match slot {
                None => true,
                Some(old) => {
                    let old_dist = (pose(old).0 - ego.x).abs();
                    dist < old_dist || (dist == old_dist && peer.id < old.id)
                }
            };
            if nearer {
                *slot = Some(peer.clone());
            }
        }
        nb.clear_farther_adjacent(|q| (pose(q).0 - ego.x).abs());
        nb
    }

    fn clear_farther_adjacent(&mut self, dist: impl Fn(&Peer) -> f64) {
        let dist = |p: &Option<Peer>| p.as_ref().map(&dist);
        if let Some(front) = dist(&self.front) {
            for adj in [&mut self.front_right, &mut self.front_left] {
                if dist(adj).is_some_and(|d| front < d) {
                    *adj = None;
                }
            }
        }
        if let Some(back) = dist(&self.back) {
            for adj in [&mut self.back_right, &mut self.back_left] {
                if dist(adj).is_some_and(|d| back < d) {
                    *adj = None;
                }
            }
        }
    }

    pub fn get(&self, slot: Slot) -> Option<&Peer> {
        match slot {
            Slot::FrontRight => self.front_right.as_ref(),
            Slot::BackRight => self.back_right.as_ref(),
            Slot::Front => self.front.as_ref(),
            Slot::Back => self.back.as_ref(),
            Slot::FrontLeft => self.front_left.as_ref(),
            Slot::BackLeft => self.back_left.as_ref(),
        }
    }

    fn slot_mut(&mut self, slot: Slot) -> &mut Option<Peer> {
        match slot {
            Slot::FrontRight => &mut self.front_right,
            Slot::BackRight => &mut self.back_right,
            Slot::Front => &mut self.front,
            Slot::Back => &mut self.back,
            Slot::FrontLeft => &mut self.front_left,
            Slot::BackLeft => &mut self.back_left,
        }
    }

    /// The filled slots, in the reference's order.
    pub fn iter(&self) -> impl Iterator<Item = (Slot, &Peer)> + '_ {
        Slot::ALL
            .into_iter()
            .filter_map(|s| self.get(s).map(|p| (s, p)))
    }

    pub fn ids(&self) -> NeighbourIds {
        let id = |s| self.get(s).map(|p| p.id.clone());
        NeighbourIds {
            front_right: id(Slot::FrontRight),
            back_right: id(Slot::BackRight),
            front: id(Slot::Front),
            back: id(Slot::Back),
            front_left: id(Slot::FrontLeft),
            back_left: id(Slot::BackLeft),
        }
    }

    /// SPEC §4's position error: Σ over filled slots of | |x_n − x_ego| − d_desired |, with
    /// d_desired = `d_safe` for the same-lane slots and `d_safe / 2` for the others;
    /// unless `exact`, each term rounded to the centimetre first (the reference's value,
    /// `sumo/mutilEnv.py:199-201`).
    pub fn position_error(&self, ego_x: f64, d_safe: f64, exact: bool) -> f64 {
        self.iter()
            .map(|(slot, n)| {
                let desired = if slot.same_lane() {
                    d_safe
                } else {
                    d_safe / 2.0
                };
                let e = ((n.x - ego_x).abs() - desired).abs();
                if exact {
                    e
                } else {
                    (e * 100.0).round() / 100.0
                }
            })
            .sum()
    }

    /// Whether the ego has a same-lane front or back neighbour.
    pub fn linked(&self) -> bool {
        self.front.is_some() || self.back.is_some()
    }

    /// Whether the ego has both a same-lane front and a same-lane back neighbour: what
    /// the others' graph terms ask of a joining or leaving CAV (REFERENCE; the authors'
    /// `graph_force` skips one whose front or back is missing).
    pub fn enclosed(&self) -> bool {
        self.front.is_some() && self.back.is_some()
    }

    pub fn is_empty(&self) -> bool {
        self.iter().next().is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Switches;
    use crate::peers::fixtures::{peer, vehicle};

    fn ego(x: f64, lane: Lane, target_lane: Lane) -> EgoView {
        EgoView {
            id: VehicleId::cav(5),
            x,
            lane,
            target_lane,
            task: TaskKind::Avoid,
        }
    }

    fn find(ego: &EgoView, peers: &[Peer], env: &[VehicleState]) -> Neighbours {
        Neighbours::find(ego, peers, env, &Params::default())
    }

    fn id(p: &Option<Peer>) -> Option<&str> {
        p.as_ref().map(|p| p.id.as_str())
    }

    #[test]
    fn fills_the_interlaced_formation() {
        // veh5 at 70 in lane 1; lane 1: veh3 60, veh7 80; lane 0: veh4 65, veh6 75.
        let peers = [
            peer(3, 60.0, 1),
            peer(4, 65.0, 0),
            peer(6, 75.0, 0),
            peer(7, 80.0, 1),
        ];
        let nb = find(&ego(70.0, 1, 1), &peers, &[]);
        assert_eq!(id(&nb.front), Some("veh7"));
        assert_eq!(id(&nb.back), Some("veh3"));
        assert_eq!(id(&nb.front_right), Some("veh6"));
        assert_eq!(id(&nb.back_right), Some("veh4"));
        assert_eq!((id(&nb.front_left), id(&nb.back_left)), (None, None));
        assert!(nb.linked());
        let ids = nb.ids();
        assert_eq!(ids.front.map(|i| i.to_string()).as_deref(), Some("veh7"));
    }

    #[test]
    fn an_environment_vehicle_in_between_breaks_the_link() {
        let peers = [peer(7, 80.0, 1), peer(3, 60.0, 1)];
        let env = [vehicle("env1", 75.0, 1, 20.0)];
        let nb = find(&ego(70.0, 1, 1), &peers, &env);
        assert!(nb.front.is_none(), "veh7 is behind env1");
        assert_eq!(id(&nb.back), Some("veh3"));
        // Linked by its back, but not enclosed: a joining or leaving ego would be
        // skipped by the others' graph terms.
        assert!(nb.linked() && !nb.enclosed());
        assert!(find(&ego(70.0, 1, 1), &peers, &[]).enclosed());
        // An environment vehicle in a lane that is neither the ego's nor its target lane
        // does not break anything.
        let env = [vehicle("env1", 75.0, 2, 20.0)];
        assert_eq!(
            id(&find(&ego(70.0, 1, 1), &peers, &env).front),
            Some("veh7")
        );
        // One in the ego's target lane does.
        let env = [vehicle("env1", 65.0, 2, 20.0)];
        assert!(find(&ego(70.0, 1, 2), &[peer(3, 60.0, 2)], &env)
            .back
            .is_none());
    }

    #[test]
    fn a_nearer_same_lane_front_clears_the_adjacent_front() {
        let peers = [
            peer(7, 78.0, 1),
            peer(6, 85.0, 0),
            peer(3, 64.0, 1),
            peer(4, 60.0, 0),
        ];
        let nb = find(&ego(70.0, 1, 1), &peers, &[]);
        assert_eq!(id(&nb.front), Some("veh7"));
        assert!(
            nb.front_right.is_none(),
            "veh6 (15 m) is farther than veh7 (8 m)"
        );
        assert!(
            nb.back_right.is_none(),
            "veh4 (10 m) is farther than veh3 (6 m)"
        );
        // A nearer adjacent front stays.
        let nb = find(&ego(70.0, 1, 1), &[peer(7, 80.0, 1), peer(6, 75.0, 0)], &[]);
        assert_eq!(id(&nb.front_right), Some("veh6"));
    }

    #[test]
    fn changing_lanes_candidates_are_same_lane_only_by_the_rule() {
        let mut moving_in = peer(7, 80.0, 0); // lane 0 → 1, the ego's target lane
        moving_in.target_lane = 1;
        let mut moving_out = peer(3, 60.0, 1); // lane 1 → 0: its lane is the ego's target
        moving_out.target_lane = 0;
        let nb = find(
            &ego(70.0, 1, 1),
            &[moving_in.clone(), moving_out.clone()],
            &[],
        );
        assert_eq!(id(&nb.front), Some("veh7"));
        assert_eq!(id(&nb.back), Some("veh3"));
        assert!(nb.front_right.is_none() && nb.back_right.is_none());
        // Ego in lane 0: a CAV moving 2 → 1 targets a lane one off, but neither its lane
        // nor its target lane is lane 0, so it is skipped; settled in lane 1 it would be
        // a left neighbour.
        let mut passing = peer(6, 75.0, 2);
        passing.target_lane = 1;
        assert!(find(&ego(70.0, 0, 0), &[passing], &[]).is_empty());
        let nb = find(&ego(70.0, 0, 0), &[peer(6, 75.0, 1)], &[]);
        assert_eq!(id(&nb.front_left), Some("veh6"));
        // And the ego's own target lane counts, not its lane: ego 1 → 2 sees moving_in
        // (target 1, one right) as changing and not in lane 2: skipped.
        assert!(find(&ego(70.0, 1, 2), &[moving_in], &[]).is_empty());
    }

    #[test]
    fn a_left_cav_is_nobodys_neighbour() {
        let mut gone = peer(7, 80.0, 1);
        gone.task = TaskKind::Left;
        assert!(find(&ego(70.0, 1, 1), &[gone], &[]).is_empty());
    }

    #[test]
    fn comm_range_bounds_the_search() {
        let peers = [peer(7, 130.0, 1), peer(3, 9.0, 1), peer(6, 131.0, 0)];
        let nb = find(&ego(70.0, 1, 1), &peers, &[]);
        assert_eq!(id(&nb.front), Some("veh7"), "exactly 60 m is in range");
        assert!(nb.back.is_none(), "61 m behind is out of range");
        assert!(nb.front_right.is_none());
    }

    #[test]
    fn their_search_reaches_the_nearest_blocking_environment_vehicle_past_the_v2v_range() {
        let theirs = Params {
            switches: Switches {
                search_to_traffic: true,
                ..Switches::default()
            },
            ..Params::default()
        };
        let search = |peers: &[Peer], env: &[VehicleState], p: &Params| {
            Neighbours::find(&ego(70.0, 1, 1), peers, env, p)
        };
        // A truck 100 m ahead in the ego's lane, 90 m behind in its lane: theirs reach
        // up to it (inclusive) each way, ours stop at 60 m.
        let peers = [peer(7, 150.0, 1), peer(3, -20.0, 1), peer(6, 120.0, 0)];
        let env = [
            vehicle("env1", 170.0, 1, 20.0),
            vehicle("env2", -20.0, 1, 20.0),
        ];
        let nb = search(&peers, &env, &theirs);
        assert_eq!(id(&nb.front), Some("veh7"), "80 m ahead, the truck at 100");
        assert_eq!(id(&nb.back), Some("veh3"), "90 m behind, level with env2");
        assert_eq!(id(&nb.front_right), Some("veh6"), "nearer than the front");
        let ours = search(&peers, &env, &Params::default());
        assert_eq!((id(&ours.front), id(&ours.back)), (None, None));
        assert_eq!(id(&ours.front_right), Some("veh6"));
        // Past the truck: not found, however near the V2V range says.
        let nb = search(&[peer(7, 175.0, 1)], &env, &theirs);
        assert!(nb.front.is_none());
        // With no blocking vehicle (one in a lane two away does not block), 60 m as ours.
        let aside = [vehicle("env1", 170.0, 2, 20.0)];
        let nb = search(&[peer(7, 131.0, 0), peer(6, 130.0, 0)], &aside, &theirs);
        assert!(nb.front.is_none());
        assert_eq!(id(&nb.front_right), Some("veh6"), "exactly 60 m");
        // A blocking vehicle nearer than 60 m stops both searches short of it.
        let close = [vehicle("env1", 100.0, 1, 20.0)];
        for p in [&theirs, &Params::default()] {
            assert!(search(&[peer(7, 110.0, 1)], &close, p).front.is_none());
            assert_eq!(
                id(&search(&[peer(7, 95.0, 1)], &close, p).front),
                Some("veh7")
            );
        }
        // One level with the ego is neither ahead nor behind for theirs (no reach then:
        // 60 m); for ours it is ahead at 0 m.
        let level = [vehicle("env1", 70.0, 1, 20.0)];
        assert_eq!(
            id(&search(&[peer(7, 100.0, 1)], &level, &theirs).front),
            Some("veh7")
        );
        assert!(search(&[peer(7, 100.0, 1)], &level, &Params::default())
            .front
            .is_none());
    }

    #[test]
    fn target_lanes_two_apart_are_not_neighbours() {
        assert!(find(&ego(70.0, 2, 2), &[peer(7, 80.0, 0)], &[]).is_empty());
        let nb = find(&ego(70.0, 2, 2), &[peer(7, 80.0, 1)], &[]);
        assert_eq!(id(&nb.front_right), Some("veh7"));
    }

    #[test]
    fn position_error_sums_over_filled_slots() {
        // front +12 (same lane: |12 − 10| = 2), back −9 (1), front-right +4 (|4 − 5| = 1),
        // back-left −8 (3); the same-lane ones are farther, so nothing is cleared.
        let peers = [
            peer(7, 82.0, 1),
            peer(3, 61.0, 1),
            peer(6, 74.0, 0),
            peer(9, 62.0, 2),
        ];
        let nb = find(&ego(70.0, 1, 1), &peers, &[]);
        assert_eq!(nb.iter().count(), 4);
        let e = nb.position_error(70.0, 10.0, true);
        assert!((e - 7.0).abs() < 1e-12, "{e}");
        assert_eq!(Neighbours::default().position_error(70.0, 10.0, true), 0.0);
        // The reference's value: each term to the centimetre (front 12.004 m ahead:
        // 2.004 → 2.00; back 9.006 m behind: 0.994 → 0.99).
        let near = [peer(7, 82.004, 1), peer(3, 60.994, 1)];
        let nb = find(&ego(70.0, 1, 1), &near, &[]);
        let exact = nb.position_error(70.0, 10.0, true);
        assert!((exact - 2.998).abs() < 1e-9, "{exact}");
        let theirs = nb.position_error(70.0, 10.0, false);
        assert!((theirs - 2.99).abs() < 1e-9, "{theirs}");
    }

    #[test]
    fn their_search_sees_later_cavs_where_the_step_before_left_them() {
        let theirs = Params {
            switches: Switches {
                stale_later_ids: true,
                ..Switches::default()
            },
            ..Params::default()
        };
        // veh7 (later than the ego veh5) has just crossed into lane 2 (target 2); its
        // beacon of the step before had it in lane 1, changing lanes: then it was the
        // same-lane front (`cv.lane == self.target_lane`), now it is the front-left.
        let mut veh7 = peer(7, 80.0, 2);
        veh7.before = Some((79.4, 1));
        let ours = find(&ego(70.0, 1, 1), std::slice::from_ref(&veh7), &[]);
        assert_eq!(id(&ours.front_left), Some("veh7"));
        assert!(ours.front.is_none());
        let nb = Neighbours::find(&ego(70.0, 1, 1), std::slice::from_ref(&veh7), &[], &theirs);
        assert_eq!(id(&nb.front), Some("veh7"));
        assert_eq!(
            nb.front.as_ref().map(|p| p.x),
            Some(80.0),
            "the fresh pose is kept"
        );
        // An earlier CAV (veh3) is seen where it is now.
        let mut veh3 = peer(3, 80.0, 2);
        veh3.before = Some((79.4, 1));
        let nb = Neighbours::find(&ego(70.0, 1, 1), &[veh3], &[], &theirs);
        assert_eq!(id(&nb.front_left), Some("veh3"));
        // Out of range the step before, in range now: not found (60.3 m then).
        let mut far = peer(8, 129.9, 1);
        far.before = Some((130.3, 1));
        assert!(Neighbours::find(&ego(70.0, 1, 1), &[far], &[], &theirs).is_empty());
    }

    #[test]
    fn the_second_search_of_a_decision_step_only_adds_nearer_candidates() {
        let p = Params::default();
        let view = ego(70.0, 1, 1);
        // First search: veh7 the front at 12 m.
        let first = find(&view, &[peer(7, 82.0, 1)], &[]);
        assert_eq!(id(&first.front), Some("veh7"));
        // Fresh poses: veh7 now out of range, veh6 in lane 1 nearer: veh6 replaces it.
        let fresh = [peer(7, 131.0, 1), peer(6, 75.0, 1)];
        let again = first.clone().search_again(&view, &fresh, &[], &p);
        assert_eq!(id(&again.front), Some("veh6"));
        // No nearer candidate: the occupant stays at its fresh pose, out of range or not.
        let again = first.search_again(&view, &[peer(7, 131.0, 1)], &[], &p);
        assert_eq!(id(&again.front), Some("veh7"));
        assert_eq!(again.front.as_ref().map(|p| p.x), Some(131.0));
    }
}
