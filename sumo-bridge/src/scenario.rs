//! Scenarios: the road, the convoy, the environment traffic and the run's timing, read
//! from a TOML file (every field has the paper's default), and the SUMO network, routes
//! and configuration generated from them. The environment traffic depends on the seed
//! only: positions, lanes and speed classes are drawn here with [`SplitMix64`], not by
//! SUMO.

use crate::rng::SplitMix64;
use convoy_proto::{Lane, RoadInfo, StepTiming, TaskKind, VehicleId};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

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
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("netconvert failed ({binary}): {message}")]
    Netconvert { binary: PathBuf, message: String },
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

/// The convoy and its vehicles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Convoy {
    /// Number of CAVs, `veh1` … `vehN`.
    pub cavs: u32,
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
}

impl Default for Convoy {
    fn default() -> Self {
        Self {
            cavs: 8,
            lanes: [1, 0],
            rear_x: 50.0,
            spacing: 10.0,
            depart_speed: 25.0,
            max_speed: 30.0,
            length: 4.0,
            width: 1.8,
            decel: 8.0,
            emergency_decel: 9.0,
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
    pub fn ids(&self) -> Vec<VehicleId> {
        (1..=self.cavs).map(VehicleId::cav).collect()
    }

    /// Departure slots of the interlaced formation.
    pub fn slots(&self) -> Vec<Slot> {
        (0..self.cavs)
            .map(|i| Slot {
                id: VehicleId::cav(i + 1),
                lane: self.lanes[(i % 2) as usize],
                x: self.rear_x + self.spacing / 2.0 * f64::from(i),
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
}

impl Default for Traffic {
    fn default() -> Self {
        Self {
            env_vehicles: 20,
            env_vehicles_given: false,
            max_speeds: vec![[20.0, 0.6], [22.0, 0.3], [25.0, 0.1]],
            min_clearance: 25.0,
            max_depart_delay: 0.0,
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
    /// V2V range, m (longitudinal).
    pub comm_range: f64,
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
            perception_range: 150.0,
            perception_max: 10,
        }
    }
}

/// The tasks a scenario file names (a CAV that has left is a state, not a task to give).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TaskName {
    #[default]
    Avoid,
    Join,
    Leave,
    Escort,
}

impl TaskName {
    pub const ALL: [TaskName; 4] = [
        TaskName::Avoid,
        TaskName::Join,
        TaskName::Leave,
        TaskName::Escort,
    ];

    pub fn kind(self) -> TaskKind {
        match self {
            TaskName::Avoid => TaskKind::Avoid,
            TaskName::Join => TaskKind::Join,
            TaskName::Leave => TaskKind::Leave,
            TaskName::Escort => TaskKind::Escort,
        }
    }

    pub fn as_str(self) -> &'static str {
        self.kind().as_str()
    }

    pub fn parse(name: &str) -> Option<TaskName> {
        Self::ALL.into_iter().find(|t| t.as_str() == name)
    }
}

/// An assignment a scenario schedules: `vehicle` takes `task` at `at_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scheduled {
    pub vehicle: VehicleId,
    pub task: TaskName,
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
    pub kind: TaskName,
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
            kind: TaskName::Avoid,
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
}

/// An environment vehicle at insertion.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvVehicle {
    pub id: String,
    pub lane: Lane,
    pub x: f64,
    pub max_speed: f64,
}

/// The files SUMO needs for one episode.
#[derive(Debug, Clone)]
pub struct SumoFiles {
    pub net: PathBuf,
    pub routes: PathBuf,
    pub config: PathBuf,
}

impl Scenario {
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
        scenario.validate()?;
        Ok(scenario)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Checks the ranges that would otherwise make SUMO or the loop misbehave.
    pub fn validate(&self) -> Result<()> {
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
        if c.lanes.iter().any(|&l| l >= r.lanes) {
            return bad(format!(
                "convoy.lanes {:?} must be lanes of a {}-lane road",
                c.lanes, r.lanes
            ));
        }
        let front = c.rear_x + c.spacing / 2.0 * f64::from(c.cavs - 1);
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
        if s.max_steps == 0 || s.goal_x <= c.rear_x || s.goal_x > r.length {
            return bad("run.goal_x must lie beyond the convoy on the road; max_steps ≥ 1".into());
        }
        self.channel
            .validate(&c.ids())
            .map_err(ScenarioError::Invalid)?;
        self.validate_task()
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
        if t.vehicle.is_some() && matches!(t.kind, TaskName::Avoid | TaskName::Escort) {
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
            t.kind == TaskName::Escort || t.schedule.iter().any(|s| s.task == TaskName::Escort);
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
        if t.kind == TaskName::Join {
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
        if self.task.kind != TaskName::Join {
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

    pub fn timing(&self) -> StepTiming {
        StepTiming {
            dt: self.run.dt,
            decision_every: self.run.decision_every,
            beacon_every: self.run.beacon_every,
            comm_range: self.run.comm_range,
            d_safe: self.task.d_safe,
            delay: self.channel.delay,
        }
    }

    /// The environment vehicles of `seed`: lanes uniform, positions uniform on the
    /// first edge with at least `min_clearance` to any vehicle in the same lane.
    pub fn env_vehicles(&self, seed: u64) -> Result<Vec<EnvVehicle>> {
        let t = &self.traffic;
        let mut rng = SplitMix64::new(seed ^ 0x0C0A_0E5E_ED00_0001);
        let mut taken: Vec<(Lane, f64)> = self.slots().iter().map(|s| (s.lane, s.x)).collect();
        let length = 4.0;
        let mut out = Vec::with_capacity(t.env_vehicles as usize);
        for i in 0..t.env_vehicles {
            let mut placed = None;
            for _ in 0..10_000 {
                let lane = rng.below(u64::from(self.road.lanes)) as Lane;
                let x = length + rng.next_f64() * (self.road.first_edge - length - 1.0);
                let free = taken
                    .iter()
                    .all(|&(l, other)| l != lane || (other - x).abs() >= t.min_clearance);
                if free {
                    placed = Some((lane, x));
                    break;
                }
            }
            let Some((lane, x)) = placed else {
                return Err(ScenarioError::Invalid(format!(
                    "cannot place {} environment vehicles {} m apart on a {} m, {}-lane edge",
                    t.env_vehicles, t.min_clearance, self.road.first_edge, self.road.lanes
                )));
            };
            let draw = rng.next_f64();
            let mut acc = 0.0;
            let mut max_speed = t.max_speeds.last().map_or(20.0, |p| p[0]);
            for p in &t.max_speeds {
                acc += p[1];
                if draw < acc {
                    max_speed = p[0];
                    break;
                }
            }
            taken.push((lane, x));
            out.push(EnvVehicle {
                id: format!("env{i}"),
                lane,
                x: (x * 100.0).round() / 100.0,
                max_speed,
            });
        }
        out.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.lane.cmp(&b.lane)));
        Ok(out)
    }

    /// Writes the network (once per directory) and the routes and configuration of
    /// `seed` into `dir`.
    pub fn write_sumo_files(&self, dir: &Path, seed: u64, netconvert: &Path) -> Result<SumoFiles> {
        let write = |path: PathBuf, text: &str| -> Result<PathBuf> {
            std::fs::write(&path, text).map_err(|source| ScenarioError::Write {
                path: path.clone(),
                source,
            })?;
            Ok(path)
        };
        std::fs::create_dir_all(dir).map_err(|source| ScenarioError::Write {
            path: dir.to_owned(),
            source,
        })?;
        let r = &self.road;
        let nodes = write(
            dir.join("road.nod.xml"),
            &format!(
                "<nodes>\n  <node id=\"n0\" x=\"0\" y=\"0\"/>\n  <node id=\"n1\" x=\"{}\" y=\"0\"/>\n  <node id=\"n2\" x=\"{}\" y=\"0\"/>\n</nodes>\n",
                r.first_edge, r.length
            ),
        )?;
        let edge = |id: &str, from: &str, to: &str| {
            format!(
                "  <edge id=\"{id}\" from=\"{from}\" to=\"{to}\" numLanes=\"{}\" speed=\"{}\" width=\"{}\" spreadType=\"center\"/>\n",
                r.lanes, r.speed_limit, r.lane_width
            )
        };
        let edges = write(
            dir.join("road.edg.xml"),
            &format!(
                "<edges>\n{}{}</edges>\n",
                edge("e0", "n0", "n1"),
                edge("e1", "n1", "n2")
            ),
        )?;
        let net = dir.join("road.net.xml");
        let output = Command::new(netconvert)
            .arg("--node-files")
            .arg(&nodes)
            .arg("--edge-files")
            .arg(&edges)
            .arg("--output-file")
            .arg(&net)
            .args([
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
                "--no-warnings",
                "true",
            ])
            .output()
            .map_err(|e| ScenarioError::Netconvert {
                binary: netconvert.to_owned(),
                message: e.to_string(),
            })?;
        if !output.status.success() {
            return Err(ScenarioError::Netconvert {
                binary: netconvert.to_owned(),
                message: String::from_utf8_lossy(&output.stderr).trim().to_owned(),
            });
        }
        let routes = write(
            dir.join(format!("seed{seed}.rou.xml")),
            &self.routes_xml(seed)?,
        )?;
        let config = write(
            dir.join(format!("seed{seed}.sumocfg")),
            &format!(
                "<configuration>\n  <input>\n    <net-file value=\"{}\"/>\n    <route-files value=\"{}\"/>\n  </input>\n  <time>\n    <step-length value=\"{}\"/>\n  </time>\n  <processing>\n    <max-depart-delay value=\"{}\"/>\n    <eager-insert value=\"true\"/>\n    <collision.action value=\"none\"/>\n    <time-to-teleport value=\"-1\"/>\n    <lanechange.duration value=\"1.5\"/>\n  </processing>\n  <random_number>\n    <seed value=\"{seed}\"/>\n  </random_number>\n  <report>\n    <no-warnings value=\"true\"/>\n    <no-step-log value=\"true\"/>\n    <duration-log.disable value=\"true\"/>\n  </report>\n</configuration>\n",
                file_name(&net),
                file_name(&routes),
                self.run.dt,
                self.traffic.max_depart_delay
            ),
        )?;
        Ok(SumoFiles {
            net,
            routes,
            config,
        })
    }

    /// The route file of `seed`: vehicle types, the CAVs, the environment vehicles.
    pub fn routes_xml(&self, seed: u64) -> Result<String> {
        let c = &self.convoy;
        let mut xml = String::from("<routes>\n");
        let _ = writeln!(
            xml,
            "  <vType id=\"cav\" length=\"{}\" width=\"{}\" maxSpeed=\"{}\" accel=\"1.0\" decel=\"{}\" emergencyDecel=\"{}\" sigma=\"0\" tau=\"0.025\" minGap=\"0\" lcKeepRight=\"0\" color=\"yellow\"/>",
            c.length, c.width, c.max_speed, c.decel, c.emergency_decel
        );
        for [speed, _] in &self.traffic.max_speeds {
            let _ = writeln!(
                xml,
                "  <vType id=\"env{speed}\" carFollowModel=\"IDM\" length=\"4\" width=\"1.8\" accel=\"5\" decel=\"5\" minGap=\"5\" sigma=\"0.5\" maxSpeed=\"{speed}\" lcCooperative=\"0.2\" lcStrategic=\"0\" lcSpeedGain=\"0\" lcKeepRight=\"0\" color=\"red\"/>"
            );
        }
        let _ = writeln!(xml, "  <route id=\"road\" edges=\"e0 e1\"/>");
        for s in self.slots() {
            let _ = writeln!(
                xml,
                "  <vehicle id=\"{}\" type=\"cav\" route=\"road\" depart=\"0\" departPos=\"{}\" departLane=\"{}\" departSpeed=\"{}\"/>",
                s.id, s.x, s.lane, c.depart_speed
            );
        }
        for v in self.env_vehicles(seed)? {
            let _ = writeln!(
                xml,
                "  <vehicle id=\"{}\" type=\"env{}\" route=\"road\" depart=\"0\" departPos=\"{}\" departLane=\"{}\" departSpeed=\"max\"/>",
                v.id, v.max_speed, v.x, v.lane
            );
        }
        xml.push_str("</routes>\n");
        Ok(xml)
    }
}

/// A path's file name: SUMO resolves the config's paths relative to the config.
fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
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
    fn environment_depends_on_the_seed_only() {
        let mut s = Scenario::default();
        s.traffic.env_vehicles = 40;
        let a = s.env_vehicles(3).unwrap();
        assert_eq!(a, s.env_vehicles(3).unwrap());
        assert_ne!(a, s.env_vehicles(4).unwrap());
        assert_eq!(a.len(), 40);
        for v in &a {
            assert!(v.x >= 4.0 && v.x < 700.0 && v.lane < 3);
            for w in &a {
                if v.id != w.id && v.lane == w.lane {
                    assert!((v.x - w.x).abs() >= 24.99, "{v:?} {w:?}");
                }
            }
            for c in s.convoy.slots() {
                assert!(c.lane != v.lane || (c.x - v.x).abs() >= 24.99);
            }
        }
        s.traffic.env_vehicles = 1000;
        assert!(s.env_vehicles(1).is_err());
    }

    #[test]
    fn round_trips_through_toml() {
        let mut s = Scenario::default();
        s.traffic.env_vehicles = 30;
        s.traffic.env_vehicles_given = true;
        s.run.seed = 9;
        assert_eq!(Scenario::from_toml(&s.to_toml()).unwrap(), s);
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
}
