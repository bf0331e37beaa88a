//! One CAV's pure per-step core (SPEC §3, steps 3-5): neighbours from the peers heard,
//! a decision on decision steps when this CAV decides, the plan, and what the next beacon
//! says. No I/O and no clock: the step number is the time.

use crate::neighbours::{EgoView, Neighbours};
use crate::params::Params;
use crate::peers::Peer;
use crate::planner::{Plan, Planner};
use crate::policy::{decides, exposed, Backend, Decision, Scene, Shield};
use convoy_proto::{
    Action, Assignment, Lane, NeighbourIds, Perception, TaskKind, VehicleId, VehicleState,
};
use std::collections::VecDeque;

/// What beacon(k) carries besides the SUMO state: the targets and link as they stood
/// after step k − 1, and the task of step k (an assignment takes effect at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeaconState {
    pub target_lane: Lane,
    pub target_speed: f64,
    pub task: TaskKind,
    pub enclosed: bool,
}

/// Everything command(k) needs from the core.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub plan: Plan,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub neighbours: NeighbourIds,
    /// SPEC §4's position error over this step's neighbours, m.
    pub position_error: f64,
    /// Has both a same-lane front and a same-lane back neighbour.
    pub enclosed: bool,
    /// On decision steps of a CAV that decides: the backend's decision (with the
    /// shield's veto in its trace) and the action the decoder applied (the shield's
    /// replacement, or IDLE when the asked one was impossible). Latency is the caller's
    /// to measure.
    pub decision: Option<(Decision, Action)>,
}

/// Step k half done ([`Brain::decide`]): what [`Brain::plan`] goes on from.
#[derive(Debug, Clone)]
pub struct Decided {
    neighbours: Neighbours,
    /// The perceived environment vehicles and the sensed CAVs the last round did not bring.
    obstacles: Vec<VehicleState>,
    decision: Option<(Decision, Action)>,
}

impl Decided {
    /// The same-lane front neighbour, if any.
    pub fn front(&self) -> Option<&Peer> {
        self.neighbours.front.as_ref()
    }

    /// The front's target speed as heard between the halves of the step.
    pub fn set_front_target_speed(&mut self, target_speed: f64) {
        if let Some(f) = &mut self.neighbours.front {
            f.target_speed = target_speed;
        }
    }
}

/// One CAV's state across steps.
#[derive(Debug, Clone)]
pub struct Brain {
    id: VehicleId,
    params: Params,
    assignment: Assignment,
    planner: Option<Planner>,
    /// The episode of the last step; a step of another one starts afresh.
    episode: Option<u32>,
    enclosed: bool,
    neighbours: Neighbours,
    /// The last delivered beacon round (the step its beacons were sent at).
    round: Option<u64>,
    /// What the sensors saw at recent steps: (step, the CAVs in V2V range), as
    /// far back as a round can be delivered late.
    seen: VecDeque<(u64, Vec<VehicleId>)>,
}

/// The CAVs that the sensors saw in V2V range when a round was sent, so that the round
/// should have brought their beacons, but that were not heard in it: their V2V state is
/// missing or stale, so they are obstacles seen by the sensors (the guard, the lane
/// change hold and the rules keep a gap from what the sensors see; no blind following
/// of a dead-reckoned ghost). In a fault-free run there are none: every CAV in range
/// when a round is sent is on its roster.
pub fn unheard(
    sensed: &[VehicleState],
    expected: &[VehicleId],
    peers: &[Peer],
    ego_x: f64,
    range: f64,
) -> Vec<VehicleState> {
    sensed
        .iter()
        .filter(|c| (c.x - ego_x).abs() <= range && expected.contains(&c.id))
        .filter(|c| !peers.iter().any(|p| p.id == c.id && !p.stale))
        .cloned()
        .collect()
}

/// How far a round's beacons come from: the channel's reach, never short of the V2V
/// range (a malformed timing falls back to it).
fn radio_reach(t: &convoy_proto::StepTiming) -> f64 {
    if t.radio_range.is_finite() && t.radio_range >= t.comm_range {
        t.radio_range
    } else {
        t.comm_range
    }
}

impl Brain {
    pub fn new(id: VehicleId, params: Params) -> Self {
        Self {
            id,
            params,
            assignment: Assignment::AVOID,
            planner: None,
            episode: None,
            enclosed: false,
            neighbours: Neighbours::default(),
            round: None,
            seen: VecDeque::new(),
        }
    }

    pub fn id(&self) -> &VehicleId {
        &self.id
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// A new episode: the planner starts from `ego` (its lane, the desired speed), the
    /// task is avoid until an assignment says otherwise.
    pub fn reset(&mut self, ego: &VehicleState) {
        self.assignment = Assignment::AVOID;
        self.planner = Some(Planner::new(ego, &self.params));
        self.episode = None;
        self.enclosed = false;
        self.neighbours = Neighbours::default();
        self.round = None;
        self.seen.clear();
    }

    /// The last delivered beacon round.
    pub fn round(&self) -> Option<u64> {
        self.round
    }

    /// Records what perception(k) says of the radio and the sensors: the round it
    /// delivers, if any, and the CAVs in V2V range. Called before the peers of the step
    /// are taken ([`Brain::step`] calls it too; calling it twice is harmless).
    pub fn observe(&mut self, perception: &Perception) {
        let new_episode = self.episode.is_some_and(|e| e != perception.episode);
        if new_episode || self.planner.is_none() {
            self.reset(&perception.ego);
        }
        self.episode = Some(perception.episode);
        if let Some(sent) = perception.roster_step {
            self.round = Some(sent);
        }
        if self.seen.back().is_none_or(|(s, _)| *s != perception.step) {
            let range = radio_reach(&perception.timing);
            let ego_x = perception.ego.x;
            let in_range = perception
                .sensed
                .iter()
                .filter(|c| (c.x - ego_x).abs() <= range)
                .map(|c| c.id.clone())
                .collect();
            self.seen.push_back((perception.step, in_range));
            let keep = u64::from(perception.timing.delay)
                + u64::from(perception.timing.beacon_every.max(1));
            while self
                .seen
                .front()
                .is_some_and(|(s, _)| s + keep < perception.step)
            {
                self.seen.pop_front();
            }
        }
    }

    /// The CAVs in V2V range when the last delivered round was sent.
    fn expected(&self) -> &[VehicleId] {
        self.round
            .and_then(|r| self.seen.iter().find(|(s, _)| *s == r))
            .map_or(&[], |(_, ids)| ids.as_slice())
    }

    pub fn task(&self) -> TaskKind {
        self.assignment.task
    }

    pub fn assignment(&self) -> &Assignment {
        &self.assignment
    }

    /// Assigns a task; it holds from the step about to be taken (its beacon included).
    pub fn assign(&mut self, assignment: Assignment) {
        if let Some(pl) = &mut self.planner {
            pl.set_task(assignment.task);
            // The reference's joiner heads for its desired lane from the start.
            if let (true, TaskKind::Join, Some(lane)) = (
                self.params.switches.join_heads_for_its_lane,
                assignment.task,
                assignment.desired_lane,
            ) {
                pl.set_targets(lane, pl.target_speed());
            }
        }
        self.assignment = assignment;
    }

    pub fn planner(&self) -> Option<&Planner> {
        self.planner.as_ref()
    }

    /// The neighbours found in the last step.
    pub fn neighbours(&self) -> &Neighbours {
        &self.neighbours
    }

    /// For beacon(k): targets, task and link after step k − 1 (after [`Brain::reset`]:
    /// the ego's lane and the desired speed, not enclosed; before any reset: lane 0).
    pub fn beacon_state(&self) -> BeaconState {
        let (target_lane, target_speed) = self
            .planner
            .as_ref()
            .map_or((0, self.params.desired_speed), |pl| {
                (pl.target_lane(), pl.target_speed())
            });
        BeaconState {
            target_lane,
            target_speed,
            task: self.assignment.task,
            enclosed: self.enclosed,
        }
    }

    /// Step k: `perception` is perception(k), `peers` the other CAVs at step k (from
    /// [`crate::peers::PeerTable::peers_at`]). A step of a new episode without a
    /// [`Brain::reset`] first resets from `perception.ego`. [`Brain::decide`], then
    /// [`Brain::plan`] with nothing heard between them.
    pub fn step(
        &mut self,
        perception: &Perception,
        peers: &[Peer],
        backend: &mut dyn Backend,
        all_decide: bool,
    ) -> StepOutput {
        let decided = self.decide(perception, peers, backend, all_decide);
        self.plan(decided, perception, peers)
    }

    /// Step k's first half: the neighbours found and, on a decision step of a CAV that
    /// decides, the decision taken (its targets set); nothing planned yet. The reference's
    /// loop lets a CAV hear its front's target speed of this step between the halves
    /// ([`crate::params::Switches::targets_in_planning_order`]).
    pub fn decide(
        &mut self,
        perception: &Perception,
        peers: &[Peer],
        backend: &mut dyn Backend,
        all_decide: bool,
    ) -> Decided {
        // The episode's shared parameters (the bridge's channel and referee use them).
        let t = &perception.timing;
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if positive(t.dt) {
            self.params.dt = t.dt;
        }
        if positive(t.comm_range) {
            self.params.comm_range = t.comm_range;
        }
        if positive(t.d_safe) {
            self.params.d_safe = t.d_safe;
        }
        self.observe(perception);
        self.episode = Some(perception.episode);
        if let Some(a) = &perception.assignment {
            if *a != self.assignment {
                self.assign(a.clone());
            }
        }
        // The sensed CAVs the last round should have brought but did not.
        let mut obstacles = perception.env.clone();
        obstacles.extend(unheard(
            &perception.sensed,
            self.expected(),
            peers,
            perception.ego.x,
            radio_reach(&perception.timing),
        ));
        let p = &self.params;
        let ego = &perception.ego;
        let task = self.assignment.task;
        let planner = self.planner.get_or_insert_with(|| Planner::new(ego, p));
        planner.set_task(task);
        planner.sync_lane(ego);

        let view = EgoView {
            id: self.id.clone(),
            x: ego.x,
            lane: ego.lane,
            target_lane: planner.target_lane(),
            task,
        };
        let every = u64::from(perception.timing.decision_every.max(1));
        let mut nb = Neighbours::find(&view, peers, &perception.env, p);
        if p.switches.search_again_on_decisions && perception.step.is_multiple_of(every) {
            nb = nb.search_again(&view, peers, &perception.env, p);
        }

        let deciding = decides(task, &nb, all_decide)
            || (p.guard_followers && exposed(&nb, planner.target_lane(), planner.changing_lanes()));
        let scripted = backend.scripted(perception.step);
        let ask = (perception.step.is_multiple_of(every) && deciding) || scripted;
        let decision = if ask || backend.landed() {
            let scene = Scene {
                step: perception.step,
                ego,
                speed: planner.speed(),
                lane: planner.lane(),
                target_lane: planner.target_lane(),
                target_speed: planner.target_speed(),
                changing_lanes: planner.changing_lanes(),
                road: &perception.road,
                env: &obstacles,
                neighbours: &nb,
                peers,
                assignment: &self.assignment,
                params: p,
            };
            backend.poll(&scene, ask).map(|mut d| {
                // Every decision's log line keeps the scene it was taken in (the memory
                // learns from rules decisions too).
                if d.trace.scene.is_none() {
                    d.trace.scene = Some(crate::reasoning::scene::describe(&scene));
                }
                // Judged against the scene of the step it is applied at (in real time,
                // a later one than it was asked about).
                let action = if p.shield {
                    let (action, veto) = Shield::new().check(&scene, d.action);
                    d.trace.shield = veto;
                    action
                } else {
                    d.action
                };
                let decoded = scene.decode(action);
                planner.set_targets(decoded.target_lane, decoded.target_speed);
                (d, decoded.applied)
            })
        } else {
            None
        };
        Decided {
            neighbours: nb,
            obstacles,
            decision,
        }
    }

    /// This CAV's target speed now (between [`Brain::decide`] and [`Brain::plan`]: the
    /// decided one); `None` before its first step.
    pub fn target_speed(&self) -> Option<f64> {
        self.planner.as_ref().map(Planner::target_speed)
    }

    /// Step k's second half: the plan over the neighbours [`Brain::decide`] found.
    pub fn plan(
        &mut self,
        decided: Decided,
        perception: &Perception,
        peers: &[Peer],
    ) -> StepOutput {
        let Decided {
            neighbours: nb,
            obstacles,
            decision,
        } = decided;
        let p = &self.params;
        let ego = &perception.ego;
        let planner = self.planner.get_or_insert_with(|| Planner::new(ego, p));
        let plan = planner.step(ego, &perception.road, &nb, &obstacles, peers, p);
        let out = StepOutput {
            plan,
            target_lane: planner.target_lane(),
            target_speed: planner.target_speed(),
            neighbours: nb.ids(),
            position_error: nb.position_error(ego.x, p.d_safe, p.switches.exact_position_error),
            enclosed: nb.enclosed(),
            decision,
        };
        self.enclosed = out.enclosed;
        self.neighbours = nb;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Switches;
    use crate::peers::fixtures::{peer, road, vehicle};
    use crate::policy::Rules;
    use convoy_proto::{RoadInfo, StepTiming};

    /// Always answers `action`; counts its calls.
    struct Fixed {
        action: Action,
        calls: usize,
    }

    impl Backend for Fixed {
        fn name(&self) -> &str {
            "fixed"
        }
        fn decide(&mut self, _: &Scene<'_>) -> Decision {
            self.calls += 1;
            Decision::answer(self.action, "because")
        }
    }

    fn perception(step: u64, ego: VehicleState, env: Vec<VehicleState>) -> Perception {
        Perception {
            episode: 0,
            step,
            time_s: step as f64 * 0.025,
            timing: StepTiming {
                dt: 0.025,
                decision_every: 10,
                beacon_every: 1,
                comm_range: 60.0,
                radio_range: 60.0,
                d_safe: 10.0,
                delay: 0,
            },
            road: road(),
            ego,
            env,
            roster: Vec::new(),
            assignment: None,
            roster_step: Some(step),
            sensed: Vec::new(),
        }
    }

    #[test]
    fn a_round_reaches_as_far_as_the_radio_never_short_of_v2v() {
        let mut t = perception(0, vehicle("veh1", 0.0, 1, 25.0), Vec::new()).timing;
        t.radio_range = 150.0;
        assert_eq!(radio_reach(&t), 150.0);
        // A malformed timing (short of V2V, or not a number) falls back to V2V.
        for wrong in [30.0, f64::NAN, f64::INFINITY] {
            t.radio_range = wrong;
            assert_eq!(radio_reach(&t), 60.0, "{wrong}");
        }
    }

    fn brain(ego: &VehicleState) -> Brain {
        let mut b = Brain::new(ego.id.clone(), Params::default());
        b.reset(ego);
        b
    }

    #[test]
    fn decides_on_decision_steps_only_and_decodes() {
        let ego = vehicle("veh7", 100.0, 2, 25.0);
        let mut b = brain(&ego);
        let mut backend = Fixed {
            action: Action::Left,
            calls: 0,
        };
        for step in 0..20 {
            let out = b.step(
                &perception(step, ego.clone(), vec![]),
                &[],
                &mut backend,
                false,
            );
            assert_eq!(out.decision.is_some(), step % 10 == 0, "step {step}");
            if let Some((d, applied)) = out.decision {
                assert!(d.reasoning.ends_with("#### 0"));
                assert_eq!(applied, Action::Idle, "left from the leftmost lane");
            }
            assert_eq!(out.target_lane, 2);
        }
        assert_eq!(backend.calls, 2);
        backend.action = Action::Decelerate;
        let out = b.step(&perception(20, ego, vec![]), &[], &mut backend, false);
        assert_eq!(out.decision.map(|(_, a)| a), Some(Action::Decelerate));
        assert_eq!(out.target_speed, 23.0);
    }

    #[test]
    fn followers_take_idle_unless_exposed() {
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let mut backend = Fixed {
            action: Action::Accelerate,
            calls: 0,
        };
        let front = peer(7, 110.0, 1);
        let mut b = brain(&ego);
        let out = b.step(
            &perception(0, ego.clone(), vec![]),
            std::slice::from_ref(&front),
            &mut backend,
            false,
        );
        assert!(out.decision.is_none());
        assert!(!out.enclosed && !b.beacon_state().enclosed, "a front only");
        let out = b.step(
            &perception(10, ego.clone(), vec![]),
            std::slice::from_ref(&front),
            &mut backend,
            true,
        );
        assert!(out.decision.is_some(), "all decide");
        let mut leaving = front;
        leaving.target_lane = 2;
        let out = b.step(
            &perception(20, ego.clone(), vec![]),
            &[leaving.clone()],
            &mut backend,
            false,
        );
        assert!(out.decision.is_some(), "its front is leaving the lane");
        b.params.guard_followers = false;
        let out = b.step(
            &perception(30, ego, vec![]),
            &[leaving],
            &mut backend,
            false,
        );
        assert!(out.decision.is_none());
    }

    #[test]
    fn a_front_target_heard_between_the_halves_is_the_one_blended_towards() {
        // veh5 follows veh3 (25 m/s in its beacon) in lane 1; between decide and plan it
        // hears veh3's target of this step, 27 m/s: the blend (w_v 0.5) goes half way there.
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let mut backend = Fixed {
            action: Action::Idle,
            calls: 0,
        };
        let front = peer(3, 110.0, 1);
        let mut b = brain(&ego);
        let q = perception(1, ego.clone(), vec![]);
        let mut decided = b.decide(&q, std::slice::from_ref(&front), &mut backend, false);
        assert_eq!(decided.front().map(|f| f.id.as_str()), Some("veh3"));
        assert_eq!(b.target_speed(), Some(25.0), "nothing decided");
        decided.set_front_target_speed(27.0);
        let out = b.plan(decided, &q, std::slice::from_ref(&front));
        assert_eq!(out.target_speed, 26.0);
        // Without a note, decide and plan are one step: the beacon's 25 m/s.
        let mut again = brain(&ego);
        let out = again.step(&q, std::slice::from_ref(&front), &mut backend, false);
        assert_eq!(out.target_speed, 25.0);
    }

    #[test]
    fn the_beacon_says_enclosed_with_a_same_lane_front_and_back() {
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let mut backend = Fixed {
            action: Action::Idle,
            calls: 0,
        };
        let mut b = brain(&ego);
        let out = b.step(
            &perception(0, ego, vec![]),
            &[peer(7, 110.0, 1), peer(3, 90.0, 1)],
            &mut backend,
            false,
        );
        assert!(out.enclosed && b.beacon_state().enclosed);
    }

    #[test]
    fn the_reference_joiner_heads_for_its_desired_lane_when_told_to_join() {
        let ego = vehicle("veh1", 50.0, 2, 25.0);
        let join = Assignment {
            desired_lane: Some(1),
            ..Assignment::plain(TaskKind::Join)
        };
        let mut ours = brain(&ego);
        ours.assign(join.clone());
        assert_eq!(
            ours.beacon_state().target_lane,
            2,
            "ours waits for a decision"
        );
        let mut theirs = Brain::new(
            ego.id.clone(),
            Params {
                switches: Switches {
                    join_heads_for_its_lane: true,
                    ..Switches::default()
                },
                ..Params::default()
            },
        );
        theirs.reset(&ego);
        theirs.assign(join);
        // Before its first step: its first beacon says so already.
        assert_eq!(theirs.beacon_state().target_lane, 1);
    }

    #[test]
    fn beacon_state_is_the_state_after_the_previous_step() {
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let mut b = brain(&ego);
        let s = b.beacon_state();
        assert_eq!(
            (s.target_lane, s.target_speed, s.task, s.enclosed),
            (1, 25.0, TaskKind::Avoid, false)
        );
        let mut backend = Fixed {
            action: Action::Right,
            calls: 0,
        };
        let out = b.step(
            &perception(0, ego, vec![]),
            &[peer(3, 90.0, 1)],
            &mut backend,
            false,
        );
        assert_eq!(out.target_lane, 0);
        let s = b.beacon_state();
        assert_eq!((s.target_lane, s.enclosed), (0, false), "a back only");
        assert!((out.position_error - 0.0).abs() < 1e-12);
    }

    /// A tiny kinematic world: the ego goes where it plans, SUMO's lane is the one its
    /// y is in, environment vehicles keep their speed.
    fn drive(lead_speed: f64, block_sides: bool, steps: u64) -> (f64, Vec<Lane>, f64) {
        let road: RoadInfo = road();
        let mut ego = vehicle("veh7", 100.0, 1, 25.0);
        let mut env = vec![vehicle("slow", 160.0, 1, lead_speed)];
        if block_sides {
            // Long walls of traffic alongside at the slow speed.
            for (i, lane) in [(0, 0), (1, 2)] {
                for k in 0..8 {
                    let x = 70.0 + 12.0 * f64::from(k) + f64::from(i);
                    env.push(vehicle(&format!("w{lane}_{k}"), x, lane, lead_speed));
                }
            }
        }
        let mut b = brain(&ego);
        let mut rules = Rules::new();
        let mut min_gap = f64::INFINITY;
        let mut lanes = Vec::new();
        for step in 0..steps {
            let p = perception(step, ego.clone(), env.clone());
            let out = b.step(&p, &[], &mut rules, false);
            for v in &mut env {
                v.x += v.speed * 0.025;
            }
            ego.x = out.plan.x;
            ego.y = out.plan.y;
            ego.lane = road.lane_at(ego.y);
            lanes.push(ego.lane);
            for v in &env {
                let overlap_y = (v.y - ego.y).abs() <= 1.8;
                if overlap_y {
                    min_gap = min_gap.min((v.x - ego.x).abs() - 4.0);
                }
            }
        }
        (min_gap, lanes, ego.x - env[0].x)
    }

    #[test]
    fn boxed_in_behind_a_slow_vehicle_it_slows_down_in_time() {
        let (min_gap, lanes, ahead) = drive(15.0, true, 1600);
        assert!(lanes.iter().all(|&l| l == 1), "no way out");
        assert!((-60.0..0.0).contains(&ahead), "follows it: {ahead:.1} m");
        assert!(min_gap >= 10.0, "closest approach {min_gap:.1} m");
    }

    #[test]
    fn with_a_free_lane_it_overtakes() {
        let (min_gap, lanes, ahead) = drive(15.0, false, 1600);
        assert!(lanes.iter().any(|&l| l != 1), "changes lanes");
        assert!(ahead > 100.0, "passed it: {ahead:.1} m ahead");
        assert!(min_gap > 0.0, "closest approach {min_gap:.1} m");
    }
}
