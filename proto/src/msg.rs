//! The messages of the step protocol (SPEC section 3), in the order they flow.

use crate::ids::VehicleId;
use crate::memory::MemoryLookup;
use crate::reasoning::{DecisionSource, PromptLog, SceneDescription, ShieldVeto};
use serde::{Deserialize, Serialize};

/// Index of a lane on the road; 0 is the rightmost lane.
pub type Lane = u8;

/// A vehicle as SUMO reports it at the start of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    pub id: VehicleId,
    /// Front bumper, metres along the road.
    pub x: f64,
    /// Lateral position of the front bumper, metres (lane 0 is the lowest y).
    pub y: f64,
    /// Speed SUMO reports, m/s.
    pub speed: f64,
    /// Acceleration SUMO reports, m/s².
    pub accel: f64,
    /// Lane index SUMO reports.
    pub lane: Lane,
    /// Heading in radians, 0 = along the road (+x), counter-clockwise positive.
    pub heading: f64,
    pub length: f64,
    pub width: f64,
}

/// The road facts an agent needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadInfo {
    pub lanes: u8,
    pub lane_width: f64,
    /// y of the centre line of lane 0; lane i is at `lane0_y + i * lane_width`.
    pub lane0_y: f64,
    pub length: f64,
    pub speed_limit: f64,
}

impl RoadInfo {
    /// y of the centre line of `lane`.
    pub fn lane_center(&self, lane: Lane) -> f64 {
        self.lane0_y + f64::from(lane) * self.lane_width
    }

    /// The lane whose band contains `y`, clamped to the road.
    pub fn lane_at(&self, y: f64) -> Lane {
        let i = ((y - self.lane0_y) / self.lane_width).round();
        i.clamp(0.0, f64::from(self.lanes.saturating_sub(1))) as Lane
    }
}

/// What a vehicle is doing for the convoy. `Left` is a vehicle that has left: nobody's
/// neighbour any more.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, Default,
)]
pub enum TaskKind {
    #[default]
    Avoid,
    Join,
    Leave,
    Left,
    Escort,
}

impl TaskKind {
    /// The tasks a scenario, a flag, an evaluation or a memory pool names: every kind
    /// but [`TaskKind::Left`], which is a state a CAV reaches, not a task to give.
    pub const TASKS: [TaskKind; 4] = [
        TaskKind::Avoid,
        TaskKind::Join,
        TaskKind::Leave,
        TaskKind::Escort,
    ];

    /// The task named `name` (lowercase, as [`TaskKind::as_str`] writes it); `left` is
    /// none.
    pub fn parse_task(name: &str) -> Option<TaskKind> {
        Self::TASKS.into_iter().find(|t| t.as_str() == name)
    }

    /// Whether this is a task one can give (not [`TaskKind::Left`]).
    pub fn is_task(self) -> bool {
        self != TaskKind::Left
    }

    pub fn as_str(self) -> &'static str {
        match self {
            TaskKind::Avoid => "avoid",
            TaskKind::Join => "join",
            TaskKind::Leave => "leave",
            TaskKind::Left => "left",
            TaskKind::Escort => "escort",
        }
    }
}

impl std::str::FromStr for TaskKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TaskKind::parse_task(s)
            .ok_or_else(|| format!("unknown task {s:?}: use avoid, join, leave or escort"))
    }
}

/// Serde for a task as its lowercase name (scenario files, the CLI's JSON): `left` is
/// refused. Use as `#[serde(with = "convoy_proto::msg::task_name")]`.
pub mod task_name {
    use super::TaskKind;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(task: &TaskKind, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(task.as_str())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<TaskKind, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

/// A task given to one CAV. It takes effect at the step of the perception that carries
/// it and holds until the next one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    pub task: TaskKind,
    /// The lane the CAV should end in: join's and escort's; avoid's is its lane in the
    /// formation.
    pub desired_lane: Option<Lane>,
    /// The vehicle the escort protects.
    pub protected: Option<VehicleId>,
    /// The CAV's escort slot relative to the protected vehicle, in words.
    pub slot: Option<String>,
}

impl Assignment {
    /// The default task: avoid obstacles, nothing more to say.
    pub const AVOID: Assignment = Assignment::plain(TaskKind::Avoid);

    /// `task` with no lane, slot or protected vehicle.
    pub const fn plain(task: TaskKind) -> Self {
        Self {
            task,
            desired_lane: None,
            protected: None,
            slot: None,
        }
    }
}

/// Per-episode parameters every agent must share with the bridge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTiming {
    /// SUMO step length, seconds.
    pub dt: f64,
    /// A decision every this many steps.
    pub decision_every: u32,
    /// Beacons on steps where `step % beacon_every == 0`.
    pub beacon_every: u32,
    /// V2V range, m: how far the neighbour search reaches, so that neighbours and the
    /// leave task agree.
    pub comm_range: f64,
    /// How far the channel carries a beacon, m (≥ `comm_range`): a round brings the
    /// beacons of the CAVs within it.
    pub radio_range: f64,
    /// D_safe, m: the formation gap the referee's position error measures against.
    pub d_safe: f64,
    /// The channel's delay, steps: a beacon sent at step s is on rosters of step
    /// s + delay (agents keep the beacons that needs).
    pub delay: u32,
}

/// bridge → agent, once per step: the SUMO state at the start of step `step` as this CAV
/// perceives it, and the roster of beacons it will receive this step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Perception {
    pub episode: u32,
    pub step: u64,
    pub time_s: f64,
    pub timing: StepTiming,
    pub road: RoadInfo,
    pub ego: VehicleState,
    /// Environment vehicles within perception range, nearest first, at most 10.
    pub env: Vec<VehicleState>,
    /// The CAVs whose beacon of `roster_step` this CAV receives at this step, in id
    /// order (empty on steps that deliver no beacons). Every other beacon is absent for
    /// the agent: its bus adapter discards it.
    pub roster: Vec<VehicleId>,
    /// A new task for this CAV, in effect from this step on.
    pub assignment: Option<Assignment>,
    /// The beacon step the roster's beacons were sent at (`step - delay`); `None` on
    /// steps that deliver no beacons.
    pub roster_step: Option<u64>,
    /// The other CAVs the CAV's own sensors see (within perception range, nearest
    /// first, at most [`Perception::MAX_SENSED`]): a vehicle it could hit is never known
    /// through V2V alone.
    pub sensed: Vec<VehicleState>,
}

impl Perception {
    /// Most CAVs a perception reports as sensed.
    pub const MAX_SENSED: usize = 32;
}

/// agent → agents (V2V), on beacon steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Beacon {
    pub episode: u32,
    pub step: u64,
    pub id: VehicleId,
    pub x: f64,
    pub y: f64,
    pub speed: f64,
    pub lane: Lane,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub task: TaskKind,
    /// Whether this vehicle has both a same-lane front and a same-lane back neighbour
    /// (the planner skips a joining or leaving neighbour that lacks either).
    pub enclosed: bool,
}

/// The five high-level actions, with the ids the prompts use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Action {
    Left = 0,
    Idle = 1,
    Right = 2,
    Accelerate = 3,
    Decelerate = 4,
}

impl Action {
    pub const ALL: [Action; 5] = [
        Action::Left,
        Action::Idle,
        Action::Right,
        Action::Accelerate,
        Action::Decelerate,
    ];

    pub fn id(self) -> u8 {
        self as u8
    }

    pub fn from_id(id: u8) -> Option<Action> {
        Self::ALL.get(usize::from(id)).copied()
    }

    pub fn name(self) -> &'static str {
        match self {
            Action::Left => "Turn-left",
            Action::Idle => "IDLE",
            Action::Right => "Turn-right",
            Action::Accelerate => "Acceleration",
            Action::Decelerate => "Deceleration",
        }
    }
}

/// One decision of one CAV.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    pub step: u64,
    pub vehicle: VehicleId,
    pub backend: String,
    /// The action applied (after decoding impossible actions to IDLE).
    pub action: Action,
    pub reasoning: String,
    pub latency_ms: f64,
    /// The model asked (`rules`, `replay` for those backends).
    pub model: String,
    /// The action id the model named, `None` when it named none (or was not asked).
    pub raw_action: Option<u8>,
    pub source: DecisionSource,
    pub fallback_reason: Option<String>,
    /// The model's raw answer(s), checker answer after the first.
    pub response: Option<String>,
    pub prompt: Option<PromptLog>,
    pub prompt_tokens: u32,
    /// Prompt tokens the model did not read again: the prefix it kept from its last
    /// prompt (the local model's KV cache, an endpoint's reported cache hits).
    pub cached_tokens: u32,
    pub completion_tokens: u32,
    /// Requests to a model for this decision, checker re-prompts included.
    pub llm_calls: u32,
    /// The model's scores for the five actions, by id, when it was asked to score them.
    pub scores: Vec<f32>,
    /// What the prompt described.
    pub scene: Option<SceneDescription>,
    /// How the few-shot examples were found.
    pub memory: MemoryLookup,
    /// The action shield's veto, when it replaced the backend's action.
    pub shield: Option<ShieldVeto>,
    /// Real time: the steps between the scene the backend was asked about and the step
    /// its answer was applied at (0 in lockstep).
    pub age_steps: u64,
    /// What the `rules` backend judged in the same scene, for a decision the model was
    /// asked: the label `convoy calibrate` fits against, the agreement `eval.md` gives.
    #[serde(default)]
    pub rules_action: Option<Action>,
    /// The model's scores after a calibration's bias, by id, when one was applied (the
    /// action is then the best of these).
    #[serde(default)]
    pub calibrated: Vec<f32>,
}

/// The six neighbour slots, in the reference's order.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NeighbourIds {
    pub front_right: Option<VehicleId>,
    pub back_right: Option<VehicleId>,
    pub front: Option<VehicleId>,
    pub back: Option<VehicleId>,
    pub front_left: Option<VehicleId>,
    pub back_left: Option<VehicleId>,
}

/// agent → bridge, once per step: where the CAV goes next.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Command {
    pub episode: u32,
    pub step: u64,
    pub id: VehicleId,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub lane: Lane,
    pub planned_speed: f64,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub neighbours: NeighbourIds,
    pub position_error: f64,
    pub decision: Option<DecisionRecord>,
    pub health: AgentHealth,
}

/// How far a planner's command may move a CAV in one step, given to the bridge's
/// plausibility check ([`Command::check_reachable`]): the planner's own limits, with
/// room to spare. The agent's `Params` stay within them (its tests say so).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    /// Fastest planned speed, m/s: the CAVs' top speed plus the graph term's most.
    pub max_speed: f64,
    /// Fastest lateral speed, m/s: the lateral rules' gain times a lane width.
    pub max_lateral: f64,
}

impl Reach {
    /// The graph term's largest speed offset the planner may add, m/s (its `g_max`).
    pub const GRAPH_TERM_MAX: f64 = 5.0;
    /// The lateral rules' gain, 1/s (its `w_y`).
    pub const LATERAL_GAIN: f64 = 1.8;
    /// Rounding room on every bound, m.
    pub const SLACK: f64 = 0.01;

    /// The planner's own top target speed, m/s (its `max_speed`).
    pub const PLANNER_TOP_SPEED: f64 = 30.0;

    /// The reach of CAVs whose type's top speed is `max_speed` on `road`: the fastest of
    /// that, the road's limit and the planner's top target, plus the graph term.
    pub fn of(max_speed: f64, road: &RoadInfo) -> Self {
        let top = max_speed.max(road.speed_limit).max(Self::PLANNER_TOP_SPEED);
        Self {
            max_speed: top + Self::GRAPH_TERM_MAX,
            max_lateral: Self::LATERAL_GAIN * road.lane_width,
        }
    }
}

/// Why the bridge refused a command (counted by these names in `summary.json`).
pub mod refusal {
    pub const NOT_FINITE: &str = "command_not_finite";
    pub const BACKWARDS: &str = "command_backwards";
    pub const TOO_FAST: &str = "command_too_fast";
    pub const SIDEWAYS: &str = "command_sideways_too_fast";
    pub const LANE: &str = "command_lane_jump";
    pub const OFF_ROAD: &str = "command_off_road";
    /// Counted by the agents ([`super::AgentHealth`]), summed by the bridge.
    pub const BEACON_WINDOW: &str = "beacon_out_of_window";
    pub const PERCEPTION: &str = "perception_refused";
}

impl Command {
    /// Whether this command's pose is one a planner can reach from `ego` (the state the
    /// bridge sent with this step's perception) in `dt` s: forward no faster than
    /// `reach.max_speed` and never backwards, sideways no faster than
    /// `reach.max_lateral`, into its lane or the next one, on the road, and every number
    /// finite. `Err` names the first bound broken ([`refusal`]).
    pub fn check_reachable(
        &self,
        ego: &VehicleState,
        dt: f64,
        reach: &Reach,
        road: &RoadInfo,
    ) -> Result<(), &'static str> {
        let numbers = [
            self.x,
            self.y,
            self.heading,
            self.planned_speed,
            self.target_speed,
            self.position_error,
        ];
        if !numbers.iter().all(|v| v.is_finite()) {
            return Err(refusal::NOT_FINITE);
        }
        let (dx, dy) = (self.x - ego.x, self.y - ego.y);
        if dx < -Reach::SLACK || self.planned_speed < 0.0 {
            return Err(refusal::BACKWARDS);
        }
        if dx > reach.max_speed * dt + Reach::SLACK || self.planned_speed > reach.max_speed {
            return Err(refusal::TOO_FAST);
        }
        if dy.abs() > reach.max_lateral * dt + Reach::SLACK {
            return Err(refusal::SIDEWAYS);
        }
        if self.lane >= road.lanes || self.target_lane >= road.lanes {
            return Err(refusal::OFF_ROAD);
        }
        if self.lane.abs_diff(ego.lane) > 1 {
            return Err(refusal::LANE);
        }
        let half_road = f64::from(road.lanes) * road.lane_width / 2.0;
        let centre = road.lane0_y + (f64::from(road.lanes) - 1.0) * road.lane_width / 2.0;
        if (self.y - centre).abs() > half_road {
            return Err(refusal::OFF_ROAD);
        }
        Ok(())
    }
}

/// Messages a process dropped before using them, by reason (cumulative).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MalformedCounts {
    /// Larger than its key's cap.
    pub too_large: u64,
    /// Not a message of its key's kind.
    pub undecodable: u64,
    /// Speaking for another vehicle than the one its key names, or on a key that
    /// names none.
    pub wrong_sender: u64,
    /// A beacon without a valid signature of its sender (`--sign-beacons`).
    pub bad_signature: u64,
}

impl MalformedCounts {
    pub fn total(&self) -> u64 {
        self.too_large + self.undecodable + self.wrong_sender + self.bad_signature
    }

    /// Field by field, `self + other`.
    pub fn plus(self, o: Self) -> Self {
        Self {
            too_large: self.too_large + o.too_large,
            undecodable: self.undecodable + o.undecodable,
            wrong_sender: self.wrong_sender + o.wrong_sender,
            bad_signature: self.bad_signature + o.bad_signature,
        }
    }

    /// Field by field, the larger (cumulative counts seen twice).
    pub fn max(self, o: Self) -> Self {
        Self {
            too_large: self.too_large.max(o.too_large),
            undecodable: self.undecodable.max(o.undecodable),
            wrong_sender: self.wrong_sender.max(o.wrong_sender),
            bad_signature: self.bad_signature.max(o.bad_signature),
        }
    }

    /// The reasons with a count, by name (for `summary.json`).
    pub fn by_reason(&self) -> Vec<(&'static str, u64)> {
        [
            ("too_large", self.too_large),
            ("undecodable", self.undecodable),
            ("wrong_sender", self.wrong_sender),
            ("bad_signature", self.bad_signature),
        ]
        .into_iter()
        .filter(|(_, n)| *n > 0)
        .collect()
    }
}

/// Cumulative counters an agent reports with every command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AgentHealth {
    /// Payloads this agent dropped before using them, by reason.
    pub malformed: MalformedCounts,
    /// Beacons on a roster (and the reference profile's target notes, [`TargetNote`])
    /// that did not arrive before the agent's wait ran out.
    pub beacons_missed: u64,
    /// Beacons that arrived but were on no roster (dropped by the channel): discarded
    /// before anything saw them.
    pub beacons_discarded: u64,
    /// Every sample this agent's subscriber callbacks received from its first
    /// perception on, used or not (the hellos of the warm-up before it are not counted).
    pub samples: u64,
    /// Beacons of a step outside the window the protocol allows (older than the
    /// channel's delay and a beacon period, or beyond the next beacon step): ignored.
    pub beacons_out_of_window: u64,
    /// Perceptions refused: another CAV's, or changing the run's constants (timing,
    /// road) after the first.
    pub perceptions_refused: u64,
    /// Real time: decision steps that found the previous request still running.
    pub decision_overruns: u64,
}

/// One CAV's row of a step, for the results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    pub vehicle: VehicleId,
    pub x: f64,
    pub y: f64,
    pub lane: Lane,
    pub speed: f64,
    pub planned_speed: f64,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub position_error: f64,
    /// The command missed its deadline; the bridge moved the vehicle along its lane.
    pub missed: bool,
    /// The CAV's task in this step (as the bridge assigned it).
    pub task: TaskKind,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Verdict {
    /// The task's criterion held (avoid: the leading CAV reached the goal; join, leave,
    /// escort: the criterion held in the step of the report).
    Success,
    /// Bounding boxes overlapped after applying `step`'s commands.
    Collision { step: u64, vehicles: Vec<VehicleId> },
    /// The step limit passed, or the road ended before the criterion held.
    Timeout { reason: String },
    /// The bridge could not go on (SUMO died, no CAV alive, ...).
    Aborted { reason: String },
}

/// bridge → coordinator, once per step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    pub episode: u32,
    pub step: u64,
    pub time_s: f64,
    pub rows: Vec<StepRow>,
    pub decisions: Vec<DecisionRecord>,
    /// Cumulative counters of the bridge and every agent.
    pub malformed: MalformedCounts,
    pub beacons_missed: u64,
    /// Set on the last report of an episode.
    pub verdict: Option<Verdict>,
    /// Per receiving CAV, cumulative: beacons the channel delivered and dropped (in
    /// range, lost to loss, a burst, a cut or a partition).
    pub beacons: Vec<BeaconCount>,
    /// On the last report: every convoy's own verdict (the run's is `verdict`).
    pub convoys: Vec<ConvoyResult>,
    /// Every sample the agents' subscriber callbacks received so far, summed.
    pub samples: u64,
    /// Cumulative: the messages the bridge refused, by reason (e.g. a command whose
    /// pose its CAV cannot reach, [`refusal`]).
    pub refused: Vec<(String, u64)>,
    /// Cumulative, every agent's: real-time decision steps that found the previous
    /// request still running.
    pub decision_overruns: u64,
    /// Cumulative, real time: steps the bridge finished after their wall-clock slot.
    pub late_steps: u64,
    /// On every [`RoadFrame::every`]-th step: the rest of the road, for the road
    /// animation (`plots/road.gif`).
    pub road: Option<RoadFrame>,
}

/// What a step's rows do not say about the road: the environment vehicles and the V2V
/// links (each pair of CAVs one of whose commands names the other as a neighbour), as
/// they were when the step's commands were made.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RoadFrame {
    pub env: Vec<EnvPose>,
    /// Each link once, the smaller id first.
    pub links: Vec<(VehicleId, VehicleId)>,
}

impl RoadFrame {
    /// Frames per simulated second of the road animation.
    pub const PER_SECOND: f64 = 10.0;

    /// Every how many steps of `dt` seconds a frame is taken.
    pub fn every(dt: f64) -> u64 {
        ((1.0 / (Self::PER_SECOND * dt)).round() as u64).max(1)
    }
}

/// An environment vehicle's place (front bumper, as SUMO reports it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvPose {
    pub vehicle: VehicleId,
    pub x: f64,
    pub y: f64,
    pub lane: Lane,
    pub length: f64,
}

/// How one convoy of a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConvoyResult {
    /// 0-based.
    pub convoy: u32,
    pub verdict: Verdict,
    /// The step its verdict was reached at.
    pub step: u64,
}

/// One CAV's beacon counts, as a receiver.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BeaconCount {
    pub vehicle: VehicleId,
    pub delivered: u64,
    pub dropped: u64,
    /// Beacons its agent's gate discarded (they arrived but were on no roster).
    pub discarded: u64,
}

/// coordinator → every process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// Finish what you are doing and exit.
    Shutdown,
}

/// What travels on a CAV's V2V key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum V2v {
    /// Sent before the first step until the run starts, so that every agent can tell
    /// the bridge whom it hears (the mesh is complete when everyone hears everyone).
    Hello(VehicleId),
    Beacon(Beacon),
    /// The reference's planning order only (`Switches::targets_in_planning_order`).
    Target(TargetNote),
}

/// agent → agents (V2V) in the middle of a step, the reference profile only: a CAV's
/// target speed of step `step`, after its decision (`planned: false`, sent on decision
/// steps) or after its plan (`planned: true`, every step). The authors' loop applies
/// every decision and then plans the CAVs one by one in their order, each seeing the
/// target speed its same-lane front has at that moment; a CAV hears it this way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetNote {
    pub episode: u32,
    pub step: u64,
    pub id: VehicleId,
    pub planned: bool,
    pub target_speed: f64,
}

/// agent → bridge before the first step: this agent is subscribed and hears these CAVs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ready {
    pub id: VehicleId,
    pub heard: Vec<VehicleId>,
}

/// The bridge's answer to a fleet query: the CAVs of this run, and which claimant holds
/// which CAV (replicas that claimed their id; see [`Claim`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fleet {
    pub cavs: Vec<VehicleId>,
    pub claims: Vec<Held>,
    /// Each CAV's departure x, m, in the order of `cavs`: the road cells an agent
    /// listens to before its first perception.
    pub start_x: Vec<f64>,
    /// How far the radio carries a beacon, m: the size of the road cells an agent
    /// listens to.
    pub radio_range: f64,
    /// CAVs per convoy.
    pub convoy_cavs: u32,
}

/// One CAV id held by a claimant.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Held {
    pub vehicle: VehicleId,
    pub claimant: String,
    /// Its agent's liveliness token exists (else the claim is granted and pending).
    pub alive: bool,
}

/// agent → bridge (query on [`crate::keys::claim`]): an identical replica asks for a CAV
/// id of the run. `claimant` names the replica across restarts (its host name and
/// process id: a container restarted in place asks with the same name).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Claim {
    pub claimant: String,
}

/// bridge → agent: the answer to a [`Claim`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum ClaimReply {
    /// This id is the claimant's until its liveliness token goes away (or, before the
    /// token appears, until the grant expires).
    Granted(VehicleId),
    /// Ask again later: the id this claimant held is still live (its predecessor has not
    /// gone yet).
    Wait(String),
    /// Every CAV of the run is held.
    NoneLeft { cavs: Vec<VehicleId> },
    /// Granted, with the vehicle's certificate and key (a secure fleet's enrolment): the
    /// replica asked with the run's enrolment certificate, which may do nothing else, and
    /// reconnects as `vehicle`.
    Enrolled {
        vehicle: VehicleId,
        credentials: Credentials,
    },
}

/// A vehicle's certificate and private key (PEM), signed by the run's CA, handed to the
/// replica that claimed it. Its `Debug` never shows the key.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Credentials {
    pub cert_pem: String,
    pub key_pem: String,
    /// Its beacon-signing key (PKCS#8, hex) when the run signs beacons.
    pub sign_key: Option<String>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("cert_pem", &format_args!("<{} bytes>", self.cert_pem.len()))
            .field("key_pem", &format_args!("<redacted>"))
            .field("sign_key", &self.sign_key.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn road() -> RoadInfo {
        RoadInfo {
            lanes: 3,
            lane_width: 3.6,
            lane0_y: -3.6,
            length: 1000.0,
            speed_limit: 35.0,
        }
    }

    fn ego() -> VehicleState {
        VehicleState {
            id: VehicleId::cav(2),
            x: 100.0,
            y: 0.0,
            speed: 25.0,
            accel: 0.0,
            lane: 1,
            heading: 0.0,
            length: 4.0,
            width: 1.8,
        }
    }

    /// A command as the planner makes one: forward at `speed`, sideways at `lateral`.
    fn planned(speed: f64, lateral: f64) -> Command {
        let (e, dt) = (ego(), 0.025);
        Command {
            episode: 0,
            step: 0,
            id: e.id.clone(),
            x: e.x + dt * speed,
            y: e.y + dt * lateral,
            heading: lateral.atan2(speed),
            lane: e.lane,
            planned_speed: speed,
            target_lane: 2,
            target_speed: speed,
            neighbours: NeighbourIds::default(),
            position_error: 0.0,
            decision: None,
            health: AgentHealth::default(),
        }
    }

    #[test]
    fn what_a_planner_can_do_passes_and_the_rest_is_refused_by_reason() {
        let (e, r) = (ego(), road());
        let reach = Reach::of(30.0, &r);
        let check = |c: &Command| c.check_reachable(&e, 0.025, &reach, &r);
        // The planner's extremes: stopped, its top speed plus the graph term, a lane
        // change's and a lane keeping's fastest lateral speed.
        for c in [
            planned(0.0, 0.0),
            planned(35.0, 0.0),
            planned(25.0, 3.6),
            planned(25.0, -1.8 * 3.6),
        ] {
            assert_eq!(check(&c), Ok(()), "{c:?}");
        }
        let mut teleport = planned(25.0, 0.0);
        teleport.x += 50.0;
        assert_eq!(check(&teleport), Err(refusal::TOO_FAST));
        assert_eq!(check(&planned(45.0, 0.0)), Err(refusal::TOO_FAST));
        assert_eq!(check(&planned(25.0, 20.0)), Err(refusal::SIDEWAYS));
        let mut back = planned(0.0, 0.0);
        back.x -= 1.0;
        assert_eq!(check(&back), Err(refusal::BACKWARDS));
        let mut nan = planned(25.0, 0.0);
        nan.y = f64::NAN;
        assert_eq!(check(&nan), Err(refusal::NOT_FINITE));
        let mut far = planned(25.0, 0.0);
        far.lane = 3;
        assert_eq!(check(&far), Err(refusal::OFF_ROAD));
        let mut jump = planned(25.0, 0.0);
        jump.lane = 1;
        let mut from_edge = e.clone();
        from_edge.lane = 0;
        from_edge.y = -3.6;
        jump.y = -3.6;
        jump.lane = 2;
        assert_eq!(
            jump.check_reachable(&from_edge, 0.025, &reach, &r),
            Err(refusal::LANE)
        );
        let mut off = planned(25.0, 0.0);
        off.y = 30.0;
        let mut beside = e.clone();
        beside.y = 30.0;
        assert_eq!(
            off.check_reachable(&beside, 0.025, &reach, &r),
            Err(refusal::OFF_ROAD)
        );
    }

    #[test]
    fn an_enrolment_answer_round_trips_and_its_debug_hides_the_key() {
        let reply = ClaimReply::Enrolled {
            vehicle: VehicleId::cav(3),
            credentials: Credentials {
                cert_pem: "-----BEGIN CERTIFICATE-----".to_owned(),
                key_pem: "-----BEGIN PRIVATE KEY-----secret".to_owned(),
                sign_key: Some("5ec7e7".to_owned()),
            },
        };
        let back: ClaimReply =
            crate::decode_within(&crate::encode(&reply), crate::caps::CLAIM).unwrap();
        assert_eq!(back, reply);
        let shown = format!("{reply:?}");
        assert!(
            !shown.contains("secret") && !shown.contains("PRIVATE") && !shown.contains("5ec7e7"),
            "{shown}"
        );
        assert!(shown.contains("veh3"), "{shown}");
    }
}
