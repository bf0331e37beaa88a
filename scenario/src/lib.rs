//! Scenarios: the road, the convoy, the environment traffic and the run's timing, read
//! from a TOML file (every field has the paper's default), and the SUMO network, routes
//! and configuration generated from them. The environment traffic depends on the seed
//! only: positions, lanes and speed classes are drawn here with [`SplitMix64`], not by
//! SUMO.

pub mod channel;

use convoy_proto::{Lane, RoadInfo, StepTiming, TaskKind, VehicleId};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Why a scenario could not be read or generated.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read scenario {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("malformed scenario {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid scenario: {0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, ScenarioError>;

/// The straight highway.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Road {
    /// Total length, m.
    pub length: f64,
    /// Length of the first edge, m; environment vehicles are inserted on it.
    pub first_edge: f64,
    pub lanes: u8,
    /// Lane width, m.
    pub lane_width: f64,
    /// Speed limit of every lane, m/s.
    pub speed_limit: f64,
}

impl Default for Road {
    fn default() -> Self {
        Self {
            length: 1000.0,
            first_edge: 700.0,
            lanes: 3,
            lane_width: 3.6,
            speed_limit: 35.0,
        }
    }
}

impl Road {
    /// The road facts agents receive. Lanes are centred on y = 0 (netconvert's
    /// `spreadType="center"` with normalisation off), lane 0 lowest.
    pub fn info(&self) -> RoadInfo {
        RoadInfo {
            lanes: self.lanes,
            lane_width: self.lane_width,
            lane0_y: -(f64::from(self.lanes) - 1.0) / 2.0 * self.lane_width,
            length: self.length,
            speed_limit: self.speed_limit,
        }
    }
}

/// The convoys and their vehicles: `convoys` convoys of `cavs` CAVs each, one behind
/// the other, `gap` apart (beyond V2V range by default, so that they do not hear each
/// other); convoy c holds `veh(c·cavs + 1)` … `veh((c + 1)·cavs)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Convoy {
    /// CAVs per convoy.
    pub cavs: u32,
    /// Convoys, each with its own lead and formation (1: the paper's one convoy).
    pub convoys: u32,
    /// From one convoy's front to the next convoy's rear, m.
    pub gap: f64,
    /// Interlaced formation: odd vehicles in `lanes[0]`, even ones in `lanes[1]`.
    pub lanes: [Lane; 2],
    /// Front bumper of `veh1`, m.
    pub rear_x: f64,
    /// Same-lane spacing, m; the other lane is offset by half of it.
    pub spacing: f64,
    pub depart_speed: f64,
    pub max_speed: f64,
    pub length: f64,
    pub width: f64,
    /// The CAV type's `decel`, m/s². CAVs are moved kinematically, so this is only what
    /// SUMO assumes of them: when it inserts an environment vehicle just ahead of a CAV
    /// and when environment vehicles follow one. The reference has 50, which lets SUMO
    /// insert vehicles a few metres ahead of a CAV at speed; 8 keeps insertions honest.
    pub decel: f64,
    /// The CAV type's `emergencyDecel`, m/s² (the reference: 50).
    pub emergency_decel: f64,
    /// The SUMO speed mode each CAV gets when it is taken over (lane change mode 0 with
    /// it). Ours 0: SUMO checks nothing of the speed a placement implies. The reference
    /// keeps SUMO's default 31 (it never sets one): SUMO then reports a CAV placed by
    /// `moveToXY` no slower than its emergency braking allows (`emergencyDecel` · dt
    /// below its last speed), so the reported speed lags a hard deceleration by a step.
    pub speed_mode: u8,
}

impl Default for Convoy {
    fn default() -> Self {
        Self {
            cavs: 8,
            convoys: 1,
            gap: 120.0,
            lanes: [1, 0],
            rear_x: 50.0,
            spacing: 10.0,
            depart_speed: 25.0,
            max_speed: 30.0,
            length: 4.0,
            width: 1.8,
            decel: 8.0,
            emergency_decel: 9.0,
            speed_mode: 0,
        }
    }
}

/// One CAV's place at departure.
#[derive(Debug, Clone, PartialEq)]
pub struct Slot {
    pub id: VehicleId,
    pub lane: Lane,
    pub x: f64,
}

impl Convoy {
    /// Every CAV of every convoy.
    pub fn ids(&self) -> Vec<VehicleId> {
        (1..=self.total()).map(VehicleId::cav).collect()
    }

    /// CAVs in all.
    pub fn total(&self) -> u32 {
        self.cavs.saturating_mul(self.convoys.max(1))
    }

    /// The CAVs of convoy `c` (0-based).
    pub fn members(&self, c: u32) -> Vec<VehicleId> {
        (c * self.cavs + 1..=(c + 1) * self.cavs)
            .map(VehicleId::cav)
            .collect()
    }

    /// The convoy of a CAV (0-based); `None` for an id that is none of the run's.
    pub fn convoy_of(&self, id: &VehicleId) -> Option<u32> {
        let n = id.cav_number()?;
        (n >= 1 && n <= self.total()).then(|| (n - 1) / self.cavs.max(1))
    }

    /// From one convoy's rear to the next one's, m.
    pub fn pitch(&self) -> f64 {
        self.spacing / 2.0 * f64::from(self.cavs.saturating_sub(1)) + self.gap
    }

    /// A CAV's lane in the interlaced formation of its convoy; `None` for an id that is
    /// none of the run's.
    pub fn formation_lane(&self, id: &VehicleId) -> Option<Lane> {
        let n = id.cav_number()?;
        (n >= 1 && n <= self.total())
            .then(|| self.lanes[(((n - 1) % self.cavs.max(1)) % 2) as usize])
    }

    /// Departure slots of the interlaced formation, convoy after convoy.
    pub fn slots(&self) -> Vec<Slot> {
        (0..self.total())
            .map(|i| {
                let (c, j) = (i / self.cavs, i % self.cavs);
                Slot {
                    id: VehicleId::cav(i + 1),
                    lane: self.lanes[(j % 2) as usize],
                    x: self.rear_x
                        + f64::from(c) * self.pitch()
                        + self.spacing / 2.0 * f64::from(j),
                }
            })
            .collect()
    }
}

/// The ordinary traffic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Traffic {
    /// Default 20; a join, leave or escort scenario that does not give it runs without
    /// (the paper's set-up; see [`Traffic::env_vehicles_given`]).
    pub env_vehicles: u32,
    /// Whether `env_vehicles` was given (by the file, or set by the caller): without it,
    /// `convoy run` takes 0 for join, leave and escort. Not a file field.
    #[serde(skip)]
    pub env_vehicles_given: bool,
    /// Max-speed classes and their probabilities: `[[20.0, 0.6], [22.0, 0.3], [25.0, 0.1]]`.
    pub max_speeds: Vec<[f64; 2]>,
    /// Smallest front-to-front distance to any vehicle in the same lane at insertion, m.
    /// SUMO refuses to insert an IDM vehicle at speed much closer than this, and a
    /// refused vehicle would otherwise appear seconds later wherever the road is free.
    pub min_clearance: f64,
    /// SUMO's `max-depart-delay`, s: how long a vehicle SUMO cannot insert at time 0 may
    /// wait before it is dropped. The reference has 10, which lets vehicles appear
    /// suddenly next to a moving convoy; 0 drops them at once (with `eager-insert`, one
    /// refused vehicle no longer holds back the others).
    pub max_depart_delay: f64,
    /// Who places the environment vehicles at time 0 ([`Insertion`]).
    pub insertion: Insertion,
    /// Where they drive to ([`EnvRoute`]).
    pub route: EnvRoute,
    /// Their SUMO `tau`, s (none: SUMO's default, 1 s; the reference: 0.025).
    pub tau: Option<f64>,
    /// SUMO's `eager-insert`: a vehicle SUMO cannot insert does not hold back the ones
    /// after it (the reference leaves SUMO's default, off).
    pub eager_insert: bool,
}

impl Default for Traffic {
    fn default() -> Self {
        Self {
            env_vehicles: 20,
            env_vehicles_given: false,
            max_speeds: vec![[20.0, 0.6], [22.0, 0.3], [25.0, 0.1]],
            min_clearance: 25.0,
            max_depart_delay: 0.0,
            insertion: Insertion::Spaced,
            route: EnvRoute::Road,
            tau: None,
            eager_insert: true,
        }
    }
}

/// Who places the environment vehicles at time 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Insertion {
    /// Ours: lanes, positions and speed classes drawn from the seed by the bridge,
    /// `min_clearance` from every vehicle in the lane, CAVs included.
    #[default]
    Spaced,
    /// The reference's: SUMO draws each vehicle's lane and position on the first edge
    /// (`departLane="random" departPos="random"`) and its speed class (a
    /// `vTypeDistribution`) with its seeded generator; SUMO's insertion checks decide
    /// what fits, and `max_depart_delay` how long a refused vehicle keeps trying.
    Sumo,
}

impl Insertion {
    pub fn as_str(self) -> &'static str {
        match self {
            Insertion::Spaced => "spaced",
            Insertion::Sumo => "sumo",
        }
    }
}

/// Where the environment vehicles drive to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvRoute {
    /// To the end of the road: the convoy meets them up to its goal (ours).
    #[default]
    Road,
    /// The first edge only: they leave the road where it ends (the reference's
    /// `<route edges="E0"/>`).
    FirstEdge,
}

impl EnvRoute {
    pub fn as_str(self) -> &'static str {
        match self {
            EnvRoute::Road => "road",
            EnvRoute::FirstEdge => "first_edge",
        }
    }
}

/// How the referee judges a step where ours and the authors' code differ (the
/// reference profile's preset sets theirs; `docs/ARCHITECTURE.md`, Profiles).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Referee {
    /// Join and escort: how a CAV's position error is summed ([`ErrorTerms`]).
    pub position_error: ErrorTerms,
    /// Leave: when the leaver has left ([`LeaveTest`]).
    pub leave: LeaveTest,
    /// Which pairs the collision test compares ([`CollisionTest`]).
    pub collisions: CollisionTest,
}

/// How the terms of a position error are summed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorTerms {
    /// Ours: each term as measured.
    #[default]
    Exact,
    /// Theirs: each term rounded to the centimetre before the sum
    /// (`sumo/mutilEnv.py:199-201`, `round(abs(dis - d), 2)`), so a term under 5 mm
    /// counts as none.
    Centimetres,
}

/// When a leaving CAV has left the convoy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LeaveTest {
    /// Ours: no member of the convoy within communication range, in any lane.
    #[default]
    OutOfRange,
    /// Theirs: none of its six neighbour slots filled (`sumo/mutilEnv.py:176`): no member
    /// within communication range whose target lane is within one of the leaver's
    /// (`sumo/convoyVehicle.py:57`), so a CAV two lanes away no longer counts.
    NoNeighbour,
}

/// Which pairs of vehicles the collision test compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionTest {
    /// Ours: every CAV against every vehicle within reach, the CAVs that have left
    /// included.
    #[default]
    All,
    /// Theirs (`sumo/mutilEnv.py:136-150`): a CAV against the CAVs its command names as
    /// neighbours (either way round) and the ten environment vehicles nearest to it
    /// along the road within 150 m (`sumo/convoyVehicle.py:119`, `find_surround_evs`).
    Neighbours,
}

impl ErrorTerms {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorTerms::Exact => "exact",
            ErrorTerms::Centimetres => "centimetres",
        }
    }
}

impl LeaveTest {
    pub fn as_str(self) -> &'static str {
        match self {
            LeaveTest::OutOfRange => "out_of_range",
            LeaveTest::NoNeighbour => "no_neighbour",
        }
    }
}

impl CollisionTest {
    pub fn as_str(self) -> &'static str {
        match self {
            CollisionTest::All => "all",
            CollisionTest::Neighbours => "neighbours",
        }
    }
}

/// Timing and ending of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSettings {
    pub seed: u64,
    /// SUMO step, s.
    pub dt: f64,
    pub decision_every: u32,
    pub beacon_every: u32,
    /// The run is a timeout after this many steps.
    pub max_steps: u64,
    /// Avoid succeeds when the leading CAV's front reaches this x, m.
    pub goal_x: f64,
    /// V2V range, m (longitudinal): how far the neighbour search reaches.
    pub comm_range: f64,
    /// How far the radio carries a beacon, m (longitudinal; default: `comm_range`).
    /// The reference's neighbour search reaches past `comm_range` (up to an environment
    /// vehicle within the perception range), so its preset sets the perception range.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radio_range: Option<f64>,
    /// Perception range, m (longitudinal), and how many environment vehicles a CAV sees.
    pub perception_range: f64,
    pub perception_max: usize,
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            seed: 1,
            dt: 0.025,
            decision_every: 10,
            beacon_every: 1,
            max_steps: 20_000,
            goal_x: 980.0,
            comm_range: 60.0,
            radio_range: None,
            perception_range: 150.0,
            perception_max: 10,
        }
    }
}

/// The longest road a scenario may have, m (and the farthest position on it).
pub const MAX_ROAD: f64 = 100_000.0;

/// The least room an environment vehicle takes in its lane at insertion, m (its 4 m and
/// SUMO's 5 m `minGap`).
const MIN_ENV_PITCH: f64 = 9.0;

/// `value` is finite and in `lo..=hi`, else an error naming `field` and the range.
fn real(field: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        return Ok(());
    }
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    Err(ScenarioError::Invalid(format!(
        "{field} = {value}: use a finite number from {lo} to {hi}{unit}"
    )))
}

/// `value` is in `lo..=hi`, else an error naming `field` and the range.
fn count(field: &str, value: u64, lo: u64, hi: u64) -> Result<()> {
    if (lo..=hi).contains(&value) {
        return Ok(());
    }
    Err(ScenarioError::Invalid(format!(
        "{field} = {value}: use a whole number from {lo} to {hi}"
    )))
}

/// An assignment a scenario schedules: `vehicle` takes `task` at `at_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scheduled {
    pub vehicle: VehicleId,
    #[serde(with = "convoy_proto::msg::task_name")]
    pub task: TaskKind,
    /// Simulated time from step 0, s (the step that starts at or after it).
    #[serde(default)]
    pub at_s: f64,
}

/// The episode's task (SPEC §4): what is assigned, to whom, when, and how success is
/// judged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskSettings {
    /// The task whose criterion ends the episode.
    #[serde(with = "convoy_proto::msg::task_name")]
    pub kind: TaskKind,
    /// join: the joining CAV (default `veh1`); leave: the leaving CAV (default drawn from
    /// the seed).
    pub vehicle: Option<VehicleId>,
    /// When the task is assigned, s from step 0.
    pub at_s: f64,
    /// escort: the protected vehicle.
    pub protected: VehicleId,
    /// escort: every CAV's desired lane, `veh1` first.
    pub escort_lanes: Vec<Lane>,
    /// join: the joining CAV starts at `convoy.rear_x` in this lane ...
    pub join_lane: Lane,
    /// ... and the rest of the convoy this far ahead of it, m.
    pub join_gap: f64,
    /// join, escort: every position error must be below this, m.
    pub position_tolerance: f64,
    /// D_safe of the position error, m (the agents' default).
    pub d_safe: f64,
    /// More assignments, e.g. `{ vehicle = "veh5", task = "leave", at_s = 8.0 }`.
    pub schedule: Vec<Scheduled>,
}

impl Default for TaskSettings {
    fn default() -> Self {
        Self {
            kind: TaskKind::Avoid,
            vehicle: None,
            at_s: 0.0,
            protected: VehicleId::cav(4),
            escort_lanes: vec![1, 0, 2, 1, 2, 0, 1, 1],
            join_lane: 2,
            join_gap: 40.0,
            position_tolerance: 0.01,
            d_safe: 10.0,
            schedule: Vec::new(),
        }
    }
}

impl TaskSettings {
    /// The joining CAV: `vehicle`, default `veh1`.
    pub fn joiner(&self) -> VehicleId {
        self.vehicle.clone().unwrap_or(VehicleId::cav(1))
    }
}

/// `over`'s tables merged into `into`, key by key; other values replace.
fn merge(into: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (into.get_mut(&key), value) {
            (Some(toml::Value::Table(inner)), toml::Value::Table(value)) => merge(inner, value),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

/// A whole scenario. Every section and field is optional in the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub road: Road,
    pub convoy: Convoy,
    pub traffic: Traffic,
    pub run: RunSettings,
    pub task: TaskSettings,
    /// The radio channel's faults (range only by default).
    pub channel: crate::channel::ChannelSettings,
    /// How the referee judges ([`Referee`]).
    pub referee: Referee,
}

impl Scenario {
    /// The reference profile's scenario: the authors' environment
    /// (`configs/convoy_*.rou_scene.xml` and `configs/convoy_*.sumocfg` of
    /// github.com/chuduanfeng/ConvoyLLM) where ours differs; every other field is the
    /// default's. [`Scenario::preset_differences`] names what it changes.
    pub fn reference() -> Self {
        let mut s = Scenario::default();
        // `<flow … departPos="random" departLane="random">` of a `vTypeDistribution`
        // (written as single vehicles: a flow's ids `id.N` are not valid vehicle ids).
        s.traffic.insertion = Insertion::Sumo;
        // `<route edges="E0"/>`.
        s.traffic.route = EnvRoute::FirstEdge;
        // `tau="0.025"` on every environment vType.
        s.traffic.tau = Some(0.025);
        // `<max-depart-delay value="10"/>`, and no `eager-insert`.
        s.traffic.max_depart_delay = 10.0;
        s.traffic.eager_insert = false;
        // The CAV type `Car0`: `decel="50.0"` (no emergencyDecel: SUMO takes decel).
        s.convoy.decel = 50.0;
        s.convoy.emergency_decel = 50.0;
        // Their CAVs keep SUMO's default speed mode: `sumo/mutilEnv.py` only places them.
        s.convoy.speed_mode = 31;
        // Their CAVs know every CAV's state, and their neighbour search reaches an
        // environment vehicle up to the perception range (`sumo/convoyVehicle.py:70-90`):
        // the beacons carry as far.
        s.run.radio_range = Some(s.run.perception_range);
        // Their referee (`sumo/mutilEnv.py`, `get_reward` and `get_position_error`).
        s.referee = Referee {
            position_error: ErrorTerms::Centimetres,
            leave: LeaveTest::NoNeighbour,
            collisions: CollisionTest::Neighbours,
        };
        s
    }

    /// The fields [`Scenario::reference`] sets, where this scenario differs from the
    /// default profile's, as `field = value` (for `summary.json`).
    pub fn preset_differences(&self) -> Vec<String> {
        let (t, d) = (&self.traffic, Traffic::default());
        let c = Convoy::default();
        let mut out = Vec::new();
        if t.insertion != d.insertion {
            out.push(format!("traffic.insertion = {}", t.insertion.as_str()));
        }
        if t.route != d.route {
            out.push(format!("traffic.route = {}", t.route.as_str()));
        }
        if t.tau != d.tau {
            out.push(format!(
                "traffic.tau = {}",
                t.tau.map_or("SUMO's default".to_owned(), |v| v.to_string())
            ));
        }
        if t.max_depart_delay != d.max_depart_delay {
            out.push(format!("traffic.max_depart_delay = {}", t.max_depart_delay));
        }
        if t.eager_insert != d.eager_insert {
            out.push(format!("traffic.eager_insert = {}", t.eager_insert));
        }
        if self.convoy.decel != c.decel {
            out.push(format!("convoy.decel = {}", self.convoy.decel));
        }
        if self.convoy.emergency_decel != c.emergency_decel {
            out.push(format!(
                "convoy.emergency_decel = {}",
                self.convoy.emergency_decel
            ));
        }
        if self.convoy.speed_mode != c.speed_mode {
            out.push(format!("convoy.speed_mode = {}", self.convoy.speed_mode));
        }
        if let Some(r) = self.run.radio_range {
            out.push(format!("run.radio_range = {r}"));
        }
        let (r, ours) = (&self.referee, Referee::default());
        if r.position_error != ours.position_error {
            out.push(format!(
                "referee.position_error = {}",
                r.position_error.as_str()
            ));
        }
        if r.leave != ours.leave {
            out.push(format!("referee.leave = {}", r.leave.as_str()));
        }
        if r.collisions != ours.collisions {
            out.push(format!("referee.collisions = {}", r.collisions.as_str()));
        }
        out
    }

    /// TOML text over `base` (a profile's preset): the fields the text gives, `base`'s
    /// elsewhere. Validated; errors name the text's bytes as [`Scenario::from_toml`].
    pub fn from_toml_over(base: &Scenario, text: &str) -> Result<Self> {
        let given = Self::parse(text)?;
        if base == &Scenario::default() {
            given.validate()?;
            return Ok(given);
        }
        let table: toml::Table =
            text.parse()
                .map_err(|e: toml::de::Error| ScenarioError::Parse {
                    path: PathBuf::from("<text>"),
                    message: e.message().to_owned(),
                })?;
        let mut merged = toml::Table::try_from(base).map_err(|e| ScenarioError::Parse {
            path: PathBuf::from("<preset>"),
            message: e.to_string(),
        })?;
        merge(&mut merged, table);
        let mut scenario: Scenario =
            toml::Value::Table(merged)
                .try_into()
                .map_err(|e: toml::de::Error| ScenarioError::Parse {
                    path: PathBuf::from("<text>"),
                    message: e.message().to_owned(),
                })?;
        scenario.traffic.env_vehicles_given = given.traffic.env_vehicles_given;
        scenario.validate()?;
        Ok(scenario)
    }

    /// A TOML scenario file over `base` ([`Scenario::from_toml_over`]).
    pub fn from_file_over(base: &Scenario, path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_over(base, &text).map_err(|e| match e {
            ScenarioError::Parse { message, .. } => ScenarioError::Parse {
                path: path.to_owned(),
                message,
            },
            other => other,
        })
    }

    /// Reads a TOML scenario file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ScenarioError::Parse { message, .. } => ScenarioError::Parse {
                path: path.to_owned(),
                message,
            },
            other => other,
        })
    }

    /// Parses TOML text and validates it.
    pub fn from_toml(text: &str) -> Result<Self> {
        let scenario = Self::parse(text)?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// TOML text as a scenario over the defaults, not validated.
    fn parse(text: &str) -> Result<Self> {
        let mut scenario: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: PathBuf::from("<text>"),
            message: e.message().to_owned()
                + &e.span()
                    .map(|s| format!(" (at byte {})", s.start))
                    .unwrap_or_default(),
        })?;
        // The text parsed as a scenario, so it is a table.
        scenario.traffic.env_vehicles_given = text
            .parse::<toml::Table>()
            .ok()
            .and_then(|t| t.get("traffic")?.get("env_vehicles").cloned())
            .is_some();
        Ok(scenario)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Makes room for every convoy: with several, the road and its first edge grow by
    /// one convoy pitch per convoy beyond the first (every convoy finds the road the
    /// first one has), and the environment traffic grows with the first edge unless it
    /// was given. A road that already fits is left as it is.
    pub fn fit_road(&mut self) {
        let extra = self.convoy.pitch() * f64::from(self.convoy.convoys.max(1) - 1);
        if extra <= 0.0 || self.goal_of(self.convoy.convoys - 1) <= self.road.length {
            return;
        }
        let before = self.road.first_edge;
        self.road.first_edge += extra;
        self.road.length += extra;
        if !self.traffic.env_vehicles_given {
            let scaled = f64::from(self.traffic.env_vehicles) * self.road.first_edge / before;
            self.traffic.env_vehicles = scaled.round() as u32;
        }
    }

    /// Convoy `c`'s goal: `run.goal_x` for the first, as far beyond its start for each
    /// next one (every convoy drives the same distance).
    pub fn goal_of(&self, c: u32) -> f64 {
        self.run.goal_x + f64::from(c) * self.convoy.pitch()
    }

    /// Checks the ranges that would otherwise make SUMO or the loop misbehave.
    pub fn validate(&self) -> Result<()> {
        self.check_ranges()?;
        let bad = |m: String| Err(ScenarioError::Invalid(m));
        let r = &self.road;
        if !(r.length > 0.0 && r.first_edge > 0.0 && r.first_edge < r.length) {
            return bad(format!(
                "road.first_edge ({}) must lie inside road.length ({})",
                r.first_edge, r.length
            ));
        }
        if !(1..=8).contains(&r.lanes) {
            return bad(format!("road.lanes = {}: use 1 to 8", r.lanes));
        }
        if !(r.lane_width >= 2.0 && r.lane_width <= 6.0) || r.speed_limit <= 0.0 {
            return bad("road.lane_width must be 2-6 m and road.speed_limit positive".into());
        }
        let c = &self.convoy;
        if !(1..=999).contains(&c.cavs) {
            return bad(format!("convoy.cavs = {}: use 1 to 999", c.cavs));
        }
        if !(1..=256).contains(&c.convoys) || c.total() > 1024 {
            return bad(format!(
                "convoy.convoys = {}: use 1 to 256, at most 1024 CAVs in all",
                c.convoys
            ));
        }
        if !(c.gap.is_finite() && c.gap >= 0.0) {
            return bad(format!("convoy.gap = {}: a distance ≥ 0 m", c.gap));
        }
        if c.convoys > 1 && self.task.kind != TaskKind::Avoid {
            return bad(format!(
                "task.kind = {}: several convoys run the avoid task (join, leave and escort with one convoy)",
                self.task.kind.as_str()
            ));
        }
        if c.lanes.iter().any(|&l| l >= r.lanes) {
            return bad(format!(
                "convoy.lanes {:?} must be lanes of a {}-lane road",
                c.lanes, r.lanes
            ));
        }
        let front = c.rear_x
            + c.pitch() * f64::from(c.convoys - 1)
            + c.spacing / 2.0 * f64::from(c.cavs - 1);
        if c.rear_x < c.length || front >= r.first_edge || c.spacing < 2.0 * c.length {
            return bad(format!(
                "the convoy ({} m to {front} m, spacing {}) must fit on the first edge",
                c.rear_x, c.spacing
            ));
        }
        if !(c.depart_speed > 0.0 && c.depart_speed <= c.max_speed) {
            return bad("convoy.depart_speed must be in (0, max_speed]".into());
        }
        if !(c.decel > 0.0 && c.emergency_decel >= c.decel && c.emergency_decel.is_finite()) {
            return bad("convoy.decel must be positive and convoy.emergency_decel ≥ decel".into());
        }
        let t = &self.traffic;
        if !(t.max_depart_delay >= 0.0 && t.max_depart_delay.is_finite()) {
            return bad("traffic.max_depart_delay must be ≥ 0 s".into());
        }
        let total: f64 = t.max_speeds.iter().map(|p| p[1]).sum();
        if t.env_vehicles > 0
            && (t.max_speeds.is_empty()
                || (total - 1.0).abs() > 1e-6
                || t.max_speeds.iter().any(|p| p[0] <= 0.0 || p[1] < 0.0))
        {
            return bad(
                "traffic.max_speeds must be [speed, probability] pairs summing to 1".into(),
            );
        }
        let s = &self.run;
        if !(s.dt > 0.0 && s.dt <= 1.0) || s.decision_every == 0 || s.beacon_every == 0 {
            return bad("run.dt must be in (0, 1] s; decision_every and beacon_every ≥ 1".into());
        }
        let last_goal = self.goal_of(c.convoys - 1);
        if s.max_steps == 0 || s.goal_x <= c.rear_x || last_goal > r.length {
            return bad(format!(
                "run.goal_x must lie beyond the convoy on the road (the last convoy's goal is {last_goal} m, the road {} m long); max_steps ≥ 1",
                r.length
            ));
        }
        self.channel
            .validate(&c.ids())
            .map_err(ScenarioError::Invalid)?;
        self.validate_task()
    }

    /// Every number of the file on its own: finite and in its range, the error naming
    /// the field and the range. What the numbers mean together is [`Scenario::validate`]'s.
    fn check_ranges(&self) -> Result<()> {
        let (r, c, t, s, k) = (
            &self.road,
            &self.convoy,
            &self.traffic,
            &self.run,
            &self.task,
        );
        let m = "m";
        let mps = "m/s";
        let mps2 = "m/s²";
        let sec = "s";
        real("road.length", r.length, 10.0, MAX_ROAD, m)?;
        real("road.first_edge", r.first_edge, 1.0, MAX_ROAD, m)?;
        real("road.lane_width", r.lane_width, 2.0, 6.0, m)?;
        real("road.speed_limit", r.speed_limit, 1.0, 100.0, mps)?;
        real("convoy.gap", c.gap, 0.0, 10_000.0, m)?;
        real("convoy.rear_x", c.rear_x, 0.0, MAX_ROAD, m)?;
        real("convoy.spacing", c.spacing, 1.0, 1_000.0, m)?;
        real("convoy.max_speed", c.max_speed, 1.0, 100.0, mps)?;
        real("convoy.depart_speed", c.depart_speed, 0.1, 100.0, mps)?;
        real("convoy.length", c.length, 1.0, 30.0, m)?;
        real("convoy.width", c.width, 0.5, 5.0, m)?;
        real("convoy.decel", c.decel, 0.1, 100.0, mps2)?;
        count("convoy.speed_mode", u64::from(c.speed_mode), 0, 127)?;
        real(
            "convoy.emergency_decel",
            c.emergency_decel,
            0.1,
            100.0,
            mps2,
        )?;
        for (i, [speed, p]) in t.max_speeds.iter().enumerate() {
            real(
                &format!("traffic.max_speeds[{i}] speed"),
                *speed,
                1.0,
                100.0,
                mps,
            )?;
            real(
                &format!("traffic.max_speeds[{i}] probability"),
                *p,
                0.0,
                1.0,
                "",
            )?;
        }
        real("traffic.min_clearance", t.min_clearance, 0.0, 1_000.0, m)?;
        if let Some(tau) = t.tau {
            real("traffic.tau", tau, 0.001, 10.0, sec)?;
        }
        real(
            "traffic.max_depart_delay",
            t.max_depart_delay,
            0.0,
            3_600.0,
            sec,
        )?;
        real("run.dt", s.dt, 0.001, 1.0, sec)?;
        count("run.decision_every", u64::from(s.decision_every), 1, 10_000)?;
        count("run.beacon_every", u64::from(s.beacon_every), 1, 10_000)?;
        count("run.max_steps", s.max_steps, 1, 10_000_000)?;
        real("run.goal_x", s.goal_x, 0.0, MAX_ROAD, m)?;
        real("run.comm_range", s.comm_range, 1.0, 10_000.0, m)?;
        if let Some(r) = s.radio_range {
            real("run.radio_range", r, s.comm_range, 10_000.0, m)?;
        }
        real("run.perception_range", s.perception_range, 1.0, 10_000.0, m)?;
        count("run.perception_max", s.perception_max as u64, 0, 64)?;
        real("task.at_s", k.at_s, 0.0, 1e7, sec)?;
        real("task.join_gap", k.join_gap, 0.0, 10_000.0, m)?;
        real(
            "task.position_tolerance",
            k.position_tolerance,
            1e-6,
            1_000.0,
            m,
        )?;
        real("task.d_safe", k.d_safe, 0.1, 1_000.0, m)?;
        // What the road can hold: every environment vehicle needs its clearance (at
        // least a vehicle and SUMO's gap) in its lane of the first edge.
        if r.first_edge.is_finite() && (1..=8).contains(&r.lanes) {
            // SUMO's own insertion keeps no clearance of ours.
            let clearance = match t.insertion {
                Insertion::Spaced => t.min_clearance.max(MIN_ENV_PITCH),
                Insertion::Sumo => MIN_ENV_PITCH,
            };
            let per_lane = (r.first_edge / clearance).floor();
            let room = (per_lane * f64::from(r.lanes)) as u64;
            count("traffic.env_vehicles", u64::from(t.env_vehicles), 0, room).map_err(|_| {
                ScenarioError::Invalid(format!(
                    "traffic.env_vehicles = {}: use at most {room} (what a {} m first edge of {} lanes holds at {clearance} m clearance)",
                    t.env_vehicles,
                    r.first_edge,
                    r.lanes,
                ))
            })?;
        }
        Ok(())
    }

    fn validate_task(&self) -> Result<()> {
        let bad = |m: String| Err(ScenarioError::Invalid(m));
        let t = &self.task;
        let c = &self.convoy;
        let ids = c.ids();
        let known = |v: &VehicleId| ids.contains(v);
        if !(t.at_s >= 0.0 && t.at_s < self.run.max_steps as f64 * self.run.dt) {
            return bad(format!(
                "task.at_s = {}: use a time from 0 to the step limit",
                t.at_s
            ));
        }
        if t.vehicle.is_some() && matches!(t.kind, TaskKind::Avoid | TaskKind::Escort) {
            return bad(format!(
                "task.vehicle names the joining or leaving CAV: {} has none (escort protects task.protected)",
                t.kind.as_str()
            ));
        }
        if let Some(v) = t.vehicle.as_ref().filter(|v| !known(v)) {
            return bad(format!(
                "task.vehicle {v} is not a CAV of this convoy (veh1 … veh{})",
                c.cavs
            ));
        }
        let escort =
            t.kind == TaskKind::Escort || t.schedule.iter().any(|s| s.task == TaskKind::Escort);
        if escort {
            if !known(&t.protected) {
                return bad(format!(
                    "task.protected {} is not a CAV of this convoy",
                    t.protected
                ));
            }
            if t.escort_lanes.len() != c.cavs as usize {
                return bad(format!(
                    "task.escort_lanes names {} lanes for {} CAVs: give one desired lane per CAV",
                    t.escort_lanes.len(),
                    c.cavs
                ));
            }
            if let Some(l) = t.escort_lanes.iter().find(|&&l| l >= self.road.lanes) {
                return bad(format!(
                    "task.escort_lanes: lane {l} is not a lane of a {}-lane road",
                    self.road.lanes
                ));
            }
        }
        if t.kind == TaskKind::Join {
            if t.join_lane >= self.road.lanes {
                return bad(format!(
                    "task.join_lane {} is not a lane of the road",
                    t.join_lane
                ));
            }
            if !(t.join_gap >= 2.0 * c.length && t.join_gap.is_finite()) {
                return bad(format!(
                    "task.join_gap = {} m: use at least two vehicle lengths",
                    t.join_gap
                ));
            }
            let front = self.slots().iter().map(|s| s.x).fold(0.0, f64::max);
            if front >= self.road.first_edge {
                return bad(format!(
                    "the joining convoy reaches {front} m: it must fit on the first edge"
                ));
            }
        }
        let positive = |x: f64| x > 0.0 && x.is_finite();
        if !positive(t.position_tolerance) || !positive(t.d_safe) {
            return bad("task.position_tolerance and task.d_safe must be positive".into());
        }
        for s in &t.schedule {
            if !known(&s.vehicle) {
                return bad(format!(
                    "task.schedule: {} is not a CAV of this convoy",
                    s.vehicle
                ));
            }
            let end = self.run.max_steps as f64 * self.run.dt;
            if !(s.at_s >= 0.0 && s.at_s < end) {
                return bad(format!(
                    "task.schedule: at_s = {} for {}: use a time from 0 to the step limit ({end} s)",
                    s.at_s, s.vehicle
                ));
            }
        }
        Ok(())
    }

    /// Departure slots: the interlaced formation; for join, the joining CAV at
    /// `convoy.rear_x` in `task.join_lane` and the others `task.join_gap` ahead.
    pub fn slots(&self) -> Vec<Slot> {
        let mut slots = self.convoy.slots();
        if self.task.kind != TaskKind::Join {
            return slots;
        }
        let joiner = self.task.joiner();
        let rest_rear = slots
            .iter()
            .filter(|s| s.id != joiner)
            .map(|s| s.x)
            .fold(f64::INFINITY, f64::min);
        let shift = if rest_rear.is_finite() {
            self.convoy.rear_x + self.task.join_gap - rest_rear
        } else {
            0.0
        };
        for s in &mut slots {
            if s.id == joiner {
                s.x = self.convoy.rear_x;
                s.lane = self.task.join_lane;
            } else {
                s.x += shift;
            }
        }
        slots
    }

    /// How far the radio carries a beacon, m ([`RunSettings::radio_range`]).
    pub fn radio_range(&self) -> f64 {
        self.run.radio_range.unwrap_or(self.run.comm_range)
    }

    pub fn timing(&self) -> StepTiming {
        StepTiming {
            dt: self.run.dt,
            decision_every: self.run.decision_every,
            beacon_every: self.run.beacon_every,
            comm_range: self.run.comm_range,
            radio_range: self.radio_range(),
            d_safe: self.task.d_safe,
            delay: self.channel.delay,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let s = Scenario::from_toml("").unwrap();
        assert_eq!(s.convoy.cavs, 8);
        let slots = s.convoy.slots();
        assert_eq!((slots[0].lane, slots[0].x), (1, 50.0));
        assert_eq!((slots[1].lane, slots[1].x), (0, 55.0));
        assert_eq!((slots[7].lane, slots[7].x), (0, 85.0));
        assert_eq!(s.road.info().lane_center(1), 0.0);
        assert_eq!(s.road.info().lane_center(0), -3.6);
    }

    #[test]
    fn a_cavs_formation_lane_is_its_departure_slots() {
        // Odd convoy sizes restart the interlacing with every convoy.
        let c = Convoy {
            cavs: 3,
            convoys: 3,
            ..Convoy::default()
        };
        for slot in c.slots() {
            assert_eq!(c.formation_lane(&slot.id), Some(slot.lane), "{}", slot.id);
        }
        assert_eq!(c.formation_lane(&VehicleId::cav(10)), None);
        assert_eq!(c.formation_lane(&"env1".parse().unwrap()), None);
    }

    #[test]
    fn a_file_over_the_reference_preset_keeps_the_fields_it_does_not_give() {
        let r = Scenario::reference();
        r.validate().unwrap();
        assert!(Scenario::default().preset_differences().is_empty());
        assert_eq!(
            r.preset_differences(),
            [
                "traffic.insertion = sumo",
                "traffic.route = first_edge",
                "traffic.tau = 0.025",
                "traffic.max_depart_delay = 10",
                "traffic.eager_insert = false",
                "convoy.decel = 50",
                "convoy.emergency_decel = 50",
                "convoy.speed_mode = 31",
                "run.radio_range = 150",
                "referee.position_error = centimetres",
                "referee.leave = no_neighbour",
                "referee.collisions = neighbours",
            ]
        );
        // A referee switch set back to ours over the preset (an ablation).
        let s = Scenario::from_toml_over(&r, "[referee]\ncollisions = \"all\"\n").unwrap();
        assert_eq!(s.referee.collisions, CollisionTest::All);
        assert_eq!(s.referee.leave, LeaveTest::NoNeighbour);
        let e = Scenario::from_toml_over(&r, "[referee]\nleave = \"never\"\n").unwrap_err();
        assert!(e.to_string().contains("never"), "{e}");
        let s = Scenario::from_toml_over(&r, "[traffic]\nenv_vehicles = 30\ntau = 0.5\n").unwrap();
        assert_eq!((s.traffic.env_vehicles, s.traffic.tau), (30, Some(0.5)));
        assert!(s.traffic.env_vehicles_given);
        assert_eq!(s.traffic.insertion, Insertion::Sumo);
        assert_eq!(s.convoy.decel, 50.0);
        // Over the default, the same text is the default's scenario with it.
        let d = Scenario::from_toml_over(&Scenario::default(), "[traffic]\ntau = 0.5\n").unwrap();
        assert_eq!(
            (d.traffic.insertion, d.traffic.tau),
            (Insertion::Spaced, Some(0.5))
        );
        // Errors are the text's.
        let e = Scenario::from_toml_over(&r, "[traffic]\ntua = 1").unwrap_err();
        assert!(e.to_string().contains("tua"), "{e}");
        let e = Scenario::from_toml_over(&r, "[traffic]\ntau = -1.0").unwrap_err();
        assert!(e.to_string().contains("traffic.tau"), "{e}");
        // SUMO's insertion needs no clearance of ours: more vehicles fit.
        let crowded = "[traffic]\nenv_vehicles = 150\n";
        assert!(Scenario::from_toml(crowded).is_err());
        assert!(Scenario::from_toml_over(&r, crowded).is_ok());
    }

    #[test]
    fn malformed_and_invalid_files_are_errors() {
        let e = Scenario::from_toml("[road]\nlanes = \"three\"").unwrap_err();
        assert!(e.to_string().contains("malformed"), "{e}");
        let e = Scenario::from_toml("[road]\nlanez = 3").unwrap_err();
        assert!(e.to_string().contains("lanez"), "{e}");
        let e = Scenario::from_toml("[road]\nlanes = 0").unwrap_err();
        assert!(e.to_string().contains("road.lanes"), "{e}");
        let e = Scenario::from_toml("[convoy]\ncavs = 200").unwrap_err();
        assert!(e.to_string().contains("first edge"), "{e}");
    }

    #[test]
    fn round_trips_through_toml() {
        let mut s = Scenario::default();
        s.traffic.env_vehicles = 30;
        s.traffic.env_vehicles_given = true;
        s.run.seed = 9;
        assert_eq!(Scenario::from_toml(&s.to_toml()).unwrap(), s);
        let mut r = Scenario::reference();
        r.traffic.env_vehicles_given = true;
        assert_eq!(Scenario::from_toml(&r.to_toml()).unwrap(), r);
    }

    #[test]
    fn a_file_says_whether_it_gives_the_environment_vehicles() {
        let silent = Scenario::from_toml("[task]\nkind = \"join\"\n").unwrap();
        assert_eq!(
            (
                silent.traffic.env_vehicles,
                silent.traffic.env_vehicles_given
            ),
            (20, false)
        );
        let given = Scenario::from_toml("[traffic]\nenv_vehicles = 20\n").unwrap();
        assert!(given.traffic.env_vehicles_given);
        assert!(!Scenario::default().traffic.env_vehicles_given);
    }

    #[test]
    fn every_number_is_finite_and_in_its_range_with_the_field_named() {
        // Each case: one bad value, the field the error must name. TOML has nan and
        // inf literals, so a file can say them.
        let cases = [
            ("[run]\ncomm_range = nan", "run.comm_range"),
            ("[run]\nradio_range = 30.0", "run.radio_range"),
            ("[run]\ncomm_range = -5.0", "run.comm_range"),
            ("[run]\nperception_range = inf", "run.perception_range"),
            ("[run]\nperception_max = 100000", "run.perception_max"),
            ("[run]\ngoal_x = nan", "run.goal_x"),
            ("[run]\ndt = nan", "run.dt"),
            ("[run]\nbeacon_every = 0", "run.beacon_every"),
            ("[run]\ndecision_every = 4000000000", "run.decision_every"),
            ("[run]\nmax_steps = 0", "run.max_steps"),
            (
                "[traffic]\nenv_vehicles = 4000000000",
                "traffic.env_vehicles",
            ),
            ("[traffic]\nenv_vehicles = 85", "traffic.env_vehicles"),
            ("[traffic]\nmin_clearance = nan", "traffic.min_clearance"),
            (
                "[traffic]\nmax_depart_delay = inf",
                "traffic.max_depart_delay",
            ),
            (
                "[traffic]\nmax_speeds = [[nan, 1.0]]",
                "traffic.max_speeds[0] speed",
            ),
            ("[road]\nlength = nan", "road.length"),
            ("[road]\nspeed_limit = inf", "road.speed_limit"),
            ("[road]\nlane_width = 1.0", "road.lane_width"),
            ("[convoy]\nmax_speed = nan", "convoy.max_speed"),
            ("[convoy]\nlength = 0.0", "convoy.length"),
            ("[convoy]\nwidth = nan", "convoy.width"),
            ("[convoy]\nspacing = inf", "convoy.spacing"),
            ("[convoy]\ngap = -1.0", "convoy.gap"),
            ("[convoy]\ndecel = nan", "convoy.decel"),
            ("[task]\nd_safe = nan", "task.d_safe"),
            (
                "[task]\nposition_tolerance = inf",
                "task.position_tolerance",
            ),
            ("[channel]\nloss = nan", "channel.loss"),
        ];
        for (text, field) in cases {
            let e = Scenario::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(field), "{text:?}: {e}");
            assert!(e.contains("use "), "{text:?} must say what to use: {e}");
            assert!(!e.contains('\n'), "one line: {e}");
        }
        // The road's capacity grows with it: 84 vehicles fit the default first edge.
        assert!(Scenario::from_toml("[traffic]\nenv_vehicles = 84").is_ok());
        // A task that is a state, not a task, is refused by name.
        let e = Scenario::from_toml("[task]\nkind = \"left\"").unwrap_err();
        assert!(e.to_string().contains("unknown task"), "{e}");
    }
}
