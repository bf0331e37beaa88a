//! One CAV's pure per-step core (SPEC §3, steps 3-5): neighbours from the peers heard,
//! a decision on decision steps when this CAV decides, the plan, and what the next beacon
//! says. No I/O and no clock: the step number is the time.

use crate::decoder::decode;
use crate::neighbours::{EgoView, Neighbours};
use crate::params::Params;
use crate::peers::Peer;
use crate::planner::{Plan, Planner};
use crate::policy::{decides, Backend, Decision, Scene};
use convoy_proto::{Action, Lane, NeighbourIds, Perception, TaskKind, VehicleId, VehicleState};

/// What beacon(k) carries besides the SUMO state: the targets, task and link as they
/// stood after step k − 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeaconState {
    pub target_lane: Lane,
    pub target_speed: f64,
    pub task: TaskKind,
    pub linked: bool,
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
    /// Has a same-lane front or back neighbour.
    pub linked: bool,
    /// On decision steps of a CAV that decides: the backend's decision and the action
    /// the decoder applied (IDLE when the asked one was impossible). Latency is the
    /// caller's to measure.
    pub decision: Option<(Decision, Action)>,
}

/// One CAV's state across steps.
#[derive(Debug, Clone)]
pub struct Brain {
    id: VehicleId,
    params: Params,
    task: TaskKind,
    planner: Option<Planner>,
    /// The episode of the last step; a step of another one starts afresh.
    episode: Option<u32>,
    linked: bool,
    neighbours: Neighbours,
}

impl Brain {
    pub fn new(id: VehicleId, params: Params) -> Self {
        Self {
            id,
            params,
            task: TaskKind::Avoid,
            planner: None,
            episode: None,
            linked: false,
            neighbours: Neighbours::default(),
        }
    }

    pub fn id(&self) -> &VehicleId {
        &self.id
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// A new episode: the planner starts from `ego` (its lane, the desired speed).
    pub fn reset(&mut self, ego: &VehicleState) {
        let mut planner = Planner::new(ego, &self.params);
        planner.set_task(self.task);
        self.planner = Some(planner);
        self.episode = None;
        self.linked = false;
        self.neighbours = Neighbours::default();
    }

    pub fn task(&self) -> TaskKind {
        self.task
    }

    /// Assigns a task; it holds from the next step on.
    pub fn set_task(&mut self, task: TaskKind) {
        self.task = task;
        if let Some(pl) = &mut self.planner {
            pl.set_task(task);
        }
    }

    pub fn planner(&self) -> Option<&Planner> {
        self.planner.as_ref()
    }

    /// The neighbours found in the last step.
    pub fn neighbours(&self) -> &Neighbours {
        &self.neighbours
    }

    /// For beacon(k): targets, task and link after step k − 1 (after [`Brain::reset`]:
    /// the ego's lane and the desired speed, unlinked; before any reset: lane 0).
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
            task: self.task,
            linked: self.linked,
        }
    }

    /// Step k: `perception` is perception(k), `peers` the other CAVs at step k (from
    /// [`crate::peers::PeerTable::peers_at`]). A step of a new episode without a
    /// [`Brain::reset`] first resets from `perception.ego`.
    pub fn step(
        &mut self,
        perception: &Perception,
        peers: &[Peer],
        backend: &mut dyn Backend,
        all_decide: bool,
    ) -> StepOutput {
        let dt = perception.timing.dt;
        if dt.is_finite() && dt > 0.0 {
            self.params.dt = dt;
        }
        let new_episode = self.episode.is_some_and(|e| e != perception.episode);
        if self.planner.is_none() || new_episode {
            self.reset(&perception.ego);
        }
        self.episode = Some(perception.episode);
        let p = &self.params;
        let ego = &perception.ego;
        let task = self.task;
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
        let nb = Neighbours::find(&view, peers, &perception.env, p);

        let every = u64::from(perception.timing.decision_every.max(1));
        let decision = if perception.step.is_multiple_of(every) && decides(task, &nb, all_decide) {
            let scene = Scene {
                step: perception.step,
                ego,
                speed: planner.speed(),
                lane: planner.lane(),
                target_lane: planner.target_lane(),
                target_speed: planner.target_speed(),
                changing_lanes: planner.changing_lanes(),
                road: &perception.road,
                env: &perception.env,
                neighbours: &nb,
                peers,
                task,
                params: p,
            };
            let d = backend.decide(&scene);
            let decoded = decode(
                d.action,
                planner.lane(),
                planner.target_lane(),
                planner.target_speed(),
                &perception.road,
                p,
            );
            planner.set_targets(decoded.target_lane, decoded.target_speed);
            Some((d, decoded.applied))
        } else {
            None
        };

        let plan = planner.step(ego, &perception.road, &nb, &perception.env, peers, p);
        let out = StepOutput {
            plan,
            target_lane: planner.target_lane(),
            target_speed: planner.target_speed(),
            neighbours: nb.ids(),
            position_error: nb.position_error(ego.x, p.d_safe),
            linked: nb.linked(),
            decision,
        };
        self.linked = out.linked;
        self.neighbours = nb;
        out
    }
}
