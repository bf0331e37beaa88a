//! The flags of `convoy run` — which `convoy fleet up` takes too — and their resolution
//! into the [`EpisodeOptions`] of one episode: the scenario with the flags applied,
//! the agents' flags, the memory plan, every check that can be made before a process
//! starts.

use crate::episode::{EpisodeOptions, FleetMode};
use crate::memory::{MemoryArgs, MemoryPlan};
use anyhow::{Context, Result};
use clap::builder::TypedValueParser as _;
use convoy_config::model::check_model_file;
use convoy_config::replay::ReplayScript;
use convoy_config::{GraphTerm, Llm, PlannerSwitch, Profile, ReasoningArgs, Switch};
use convoy_node::BusArgs;
use convoy_proto::{RunId, TaskKind};
use convoy_scenario::channel::{Burst, ChannelSettings, Cut, Partition};
use convoy_scenario::Scenario;
use std::path::PathBuf;

/// A flag in seconds: finite and in `lo..=hi`, else an error naming it and the range.
fn seconds(flag: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
    anyhow::ensure!(
        value.is_finite() && (lo..=hi).contains(&value),
        "{flag} {value}: use a finite number of seconds from {lo} to {hi}"
    );
    Ok(())
}

/// The task flag's parser: the names of [`TaskKind::TASKS`], listed in `--help`.
fn task_flag() -> impl clap::builder::TypedValueParser<Value = TaskKind> {
    clap::builder::PossibleValuesParser::new(TaskKind::TASKS.map(TaskKind::as_str))
        .try_map(|name| name.parse::<TaskKind>())
}

/// The flags of one episode.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (TOML); flags below override it.
    #[arg(long, conflicts_with = "scenario_toml")]
    pub scenario: Option<PathBuf>,
    /// The scenario as TOML text instead of a file (flags below still override it).
    #[arg(long, hide = true)]
    pub scenario_toml: Option<String>,
    /// The task (default: the scenario's, else avoid).
    #[arg(long, value_parser = task_flag())]
    pub task: Option<TaskKind>,
    /// join: the joining CAV (default veh1); leave: the leaving CAV (default drawn from
    /// the seed).
    #[arg(long)]
    pub task_vehicle: Option<convoy_proto::VehicleId>,
    /// Number of environment vehicles (default: the scenario's, else 20 for avoid; join,
    /// leave and escort run without, as in the paper).
    #[arg(long)]
    pub env_vehicles: Option<u32>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Convoys, one behind the other out of each other's V2V range (the road and the
    /// traffic grow with them unless the scenario sets a road that fits).
    #[arg(long)]
    pub convoys: Option<u32>,
    /// CAVs per convoy.
    #[arg(long)]
    pub cavs: Option<u32>,
    /// Lanes of the road.
    #[arg(long)]
    pub lanes: Option<u8>,
    #[command(flatten)]
    pub reasoning: ReasoningArgs,
    #[command(flatten)]
    pub memory: MemoryArgs,
    /// Results folder (default: results/<task>-s<seed>-<time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Beacons every N steps (1: every step, the paper's perfect knowledge; 4: 10 Hz).
    #[arg(long)]
    pub beacon_every: Option<u32>,
    #[command(flatten)]
    pub channel: ChannelArgs,
    /// How long an agent dead-reckons a peer it no longer hears from its last beacon
    /// before the peer leaves its graph, seconds.
    #[arg(long, default_value_t = 0.5)]
    pub peer_max_age: f64,
    /// What a beacon says: `plan`, the pose a CAV was just commanded to, sent with its
    /// command (a step costs two message hops); `sumo`, SUMO's state, sent after the
    /// perception (three hops, the reference's knowledge).
    #[arg(long, value_enum, default_value = "plan")]
    pub beacon_from: convoy_config::v2v::BeaconFrom,
    /// Every CAV decides on decision steps, not only lane leaders.
    #[arg(long)]
    pub all_decide: bool,
    /// Also draw the road from above: `plots/road.gif` (10 frames per simulated
    /// second) and stills of the task's key steps (`convoy plot --animate DIR` later).
    #[arg(long)]
    pub animate: bool,
    /// Safety additions beyond the paper (the action shield over every backend, the
    /// per-step longitudinal guard, exposed followers deciding); `off` reproduces the
    /// paper's setting.
    #[arg(long, value_enum, default_value = "on")]
    pub shield: Switch,
    /// How the planner's graph term combines the neighbour errors: `mean` as the
    /// authors' code (the paper's numbers), `sum` as the paper's equation, `shaped` ours
    /// (a speed offset that can be taken back without overshoot; formations settle in
    /// about a third of the steps). Default: the profile's (`shaped`; `mean` for
    /// `--profile reference`).
    #[arg(long, value_enum)]
    pub graph_term: Option<GraphTerm>,
    /// `reference`: behave as the authors' code where ours differs — their traffic
    /// (SUMO places it, it leaves at 700 m, tau 0.025, 10 s depart delay, CAV decel 50;
    /// a scenario file's fields still win) and their planner switches (the lane-change
    /// hold counts convoy vehicles only, speed coordination follows an avoiding front
    /// only). The paper's whole setting adds `--shield off`. `summary.json` lists the
    /// switches.
    #[arg(long, value_enum, default_value = "default")]
    pub profile: Profile,
    /// With `--profile reference`: keep ours for these planner switches
    /// (`hold_convoy_only`, `coordinate_avoiding_front_only`), for ablations one switch
    /// at a time (the scenario's switches: a scenario file over the preset).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub ours: Vec<PlannerSwitch>,
    /// Real time: the bridge paces the steps to FACTOR × the wall clock (default 1),
    /// models answer beside the planning (a CAV plans on with its targets while its
    /// model thinks; a late answer is applied at the step it lands). Default: lockstep,
    /// every step waits for every answer.
    #[arg(long, value_name = "FACTOR", num_args = 0..=1, default_missing_value = "1")]
    pub realtime: Option<f64>,
    /// Deadline for commands on ordinary steps, seconds.
    #[arg(long, default_value_t = 2.0)]
    pub step_deadline: f64,
    /// Deadline for commands on decision steps, seconds.
    #[arg(long, default_value_t = 120.0)]
    pub decision_deadline: f64,
    /// How long to wait for the fleet to come up, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub ready_timeout: f64,
    /// Step limit of the episode.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// The `sumo` binary (default: $SUMO_HOME/bin/sumo).
    #[arg(long, env = "CONVOY_SUMO")]
    pub sumo: Option<PathBuf>,
    /// No progress line.
    #[arg(long, short)]
    pub quiet: bool,
    /// The run id (default: a fresh one). A deployed fleet's processes must share it.
    #[arg(long)]
    pub run: Option<RunId>,
    /// How the local fleet's processes reach each other: `mesh` (peers, V2V agent to
    /// agent, N² links) or `router` (clients of one Zenoh router, N links). Default: a
    /// mesh up to 16 CAVs, a router above (measured: faster each side of that).
    #[arg(long, value_enum)]
    pub topology: Option<crate::episode::Topology>,
    /// Start no processes: the bridge, the agents and the memory are deployed elsewhere
    /// (the compose fleet) on the bus given by the flags below; wait for them.
    #[arg(long)]
    pub deployed: bool,
    /// Mutual TLS on every link of a local run, with a CA and a certificate per process
    /// made for the run, and Zenoh's access control per certificate (`summary.json`:
    /// `"security": "mtls"`). The default for a local run; the flag says so explicitly.
    #[arg(long)]
    pub secure: bool,
    /// A plain TCP bus, open to anyone who reaches its loopback port, without
    /// certificates or permissions (`summary.json`: `"security": "insecure"`): for
    /// attaching plain tools, or for testing convoy's own checks without the access
    /// control masking them.
    #[arg(long)]
    pub insecure: bool,
    /// Every agent signs its beacons with an Ed25519 key of its own and checks every
    /// beacon it hears against its sender's key (as V2X security does): a process that
    /// may put on a vehicle's V2V key still cannot forge its beacons. A secure run only.
    #[arg(long)]
    pub sign_beacons: bool,
    /// The coordinator's bus: with --deployed, where the fleet is (`--connect`); else
    /// only `--zenoh-config`, which every child gets too.
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The radio channel's faults, over the scenario's `[channel]` (docs: `channel.rs`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ChannelArgs {
    /// A channel file (TOML: a `[channel]` table, or its fields at the top); the flags
    /// below override it.
    #[arg(long, value_name = "FILE")]
    pub channel: Option<PathBuf>,
    /// Independent beacon loss, a probability per link and beacon.
    #[arg(long, value_name = "P")]
    pub loss: Option<f64>,
    /// Gilbert-Elliott bursts: good → bad and bad → good probabilities per beacon step,
    /// and the loss in the bad state (default 1).
    #[arg(long, value_name = "P_GB,P_BG[,LOSS_BAD]")]
    pub burst: Option<Burst>,
    /// Beacons arrive this many steps after they are sent.
    #[arg(long, value_name = "STEPS")]
    pub delay: Option<u32>,
    /// Cut every link of a CAV (or of a pair) for a while; `lead` is the convoy's lead
    /// when the cut starts. Repeatable.
    #[arg(long, value_name = "VEH[-VEH]@START_S+DURATION_S")]
    pub cut: Vec<Cut>,
    /// The listed CAVs hear nobody outside them for a while. Repeatable.
    #[arg(long, value_name = "VEH,VEH,…@START_S+DURATION_S")]
    pub partition: Vec<Partition>,
}

impl ChannelArgs {
    /// `base` with the file's settings, then the flags'.
    pub fn apply(&self, base: &ChannelSettings) -> Result<ChannelSettings> {
        let mut c = match &self.channel {
            Some(path) => channel_file(path)?,
            None => base.clone(),
        };
        if let Some(p) = self.loss {
            c.loss = p;
        }
        if let Some(b) = self.burst {
            c.burst = Some(b);
        }
        if let Some(d) = self.delay {
            c.delay = d;
        }
        if !self.cut.is_empty() {
            c.cut = self.cut.clone();
        }
        if !self.partition.is_empty() {
            c.partition = self.partition.clone();
        }
        Ok(c)
    }
}

/// A `--channel` file: a `[channel]` table, or its fields at the top.
fn channel_file(path: &std::path::Path) -> Result<ChannelSettings> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the channel file {}", path.display()))?;
    let table: toml::Table = text
        .parse()
        .with_context(|| format!("malformed channel file {}", path.display()))?;
    let inner = match table.get("channel") {
        Some(toml::Value::Table(t)) if table.len() == 1 => t.clone(),
        _ => table,
    };
    inner
        .try_into()
        .with_context(|| format!("malformed channel file {}", path.display()))
}

/// The scenario a profile starts from (a scenario file is read over it), with the
/// scenario's half of the switches kept as ours in `ours` (the referee's position
/// error, the radio's reach).
pub fn preset(profile: Profile, ours: &[PlannerSwitch]) -> Scenario {
    match profile {
        Profile::Default => Scenario::default(),
        Profile::Reference => {
            let mut sc = Scenario::reference();
            if ours.contains(&PlannerSwitch::PositionErrorCentimetres) {
                sc.referee.position_error = convoy_scenario::ErrorTerms::Exact;
            }
            if ours.contains(&PlannerSwitch::SearchToTraffic) {
                sc.run.radio_range = None;
            }
            sc
        }
    }
}

/// `results/<name>-<unix time>`.
pub fn results_dir(name: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("results").join(format!("{name}-{secs}"))
}

impl RunArgs {
    /// The scenario: the file (or text), then the flags.
    pub fn scenario(&self) -> Result<Scenario> {
        let base = preset(self.profile, &self.ours);
        let mut sc = match (&self.scenario, &self.scenario_toml) {
            (Some(path), _) => Scenario::from_file_over(&base, path)?,
            (None, Some(text)) => Scenario::from_toml_over(&base, text)?,
            (None, None) => base,
        };
        if let Some(t) = self.task {
            sc.task.kind = t;
        }
        if let Some(v) = &self.task_vehicle {
            sc.task.vehicle = Some(v.clone());
        }
        match self.env_vehicles {
            Some(n) => sc.traffic.env_vehicles = n,
            None if !sc.traffic.env_vehicles_given && sc.task.kind != TaskKind::Avoid => {
                sc.traffic.env_vehicles = 0;
            }
            None => {}
        }
        if let Some(s) = self.seed {
            sc.run.seed = s;
        }
        if let Some(b) = self.beacon_every {
            sc.run.beacon_every = b;
        }
        if let Some(m) = self.max_steps {
            sc.run.max_steps = m;
        }
        if let Some(k) = self.convoys {
            sc.convoy.convoys = k;
        }
        if let Some(n) = self.cavs {
            sc.convoy.cavs = n;
        }
        if let Some(l) = self.lanes {
            sc.road.lanes = l;
        }
        if self.env_vehicles.is_some() {
            sc.traffic.env_vehicles_given = true;
        }
        sc.fit_road();
        sc.channel = self.channel.apply(&sc.channel)?;
        sc.validate()?;
        Ok(sc)
    }

    /// Checks the reasoning flags against the files and deadlines they need; returns
    /// them with the paths made absolute. `files`: the model and replay files are on
    /// this machine (not inside the agents' containers).
    pub fn checked_reasoning(&self, files: bool) -> Result<ReasoningArgs> {
        let mut reasoning = self.reasoning.clone();
        match reasoning.llm {
            Llm::Local if files => {
                let path = reasoning.model_path();
                check_model_file(&path, true)?;
                reasoning.model = Some(std::path::absolute(&path)?);
            }
            Llm::Local => {}
            Llm::Replay => {
                let path = reasoning
                    .replay
                    .as_ref()
                    .context("--llm replay needs --replay FILE (a decisions.jsonl)")?;
                if !path.is_file() {
                    anyhow::bail!("--replay {}: no such file", path.display());
                }
                ReplayScript::load(path)?;
                reasoning.replay = Some(std::path::absolute(path)?);
            }
            Llm::Openai => {
                // Refuse bad flags here, once, rather than in every agent.
                let cfg = reasoning.openai()?;
                // A decision is at most two calls (the answer and one checker re-prompt).
                // Plus the wait for the memory's examples.
                let memory = reasoning
                    .memory(self.realtime.is_some())?
                    .map_or(0.0, |m| m.timeout.as_secs_f64());
                let worst = 2.0 * cfg.worst_case().as_secs_f64() + memory;
                if worst >= self.decision_deadline && self.realtime.is_none() {
                    anyhow::bail!(
                        "--llm-timeout {} s with --llm-retries {} (and --memory-timeout {memory} s) can take {worst:.1} s per decision, over --decision-deadline {} s: lower the timeout or the retries, or raise the deadline",
                        reasoning.llm_timeout,
                        reasoning.llm_retries,
                        self.decision_deadline
                    );
                }
            }
            Llm::Rules | Llm::Adversary => {}
        }
        reasoning.memory(self.realtime.is_some())?;
        // Checked in the fleet's coordinator too: the fleet mounts the file there and
        // in every agent container (`compose`).
        if let Some(path) = &reasoning.calibration {
            reasoning.calibration(self.profile.switches_with(&self.ours).scene_format())?;
            reasoning.calibration = Some(std::path::absolute(path)?);
        }
        Ok(reasoning)
    }

    /// The episode these flags describe. With `--deployed` nothing is started: the
    /// processes are waited for on the bus the flags give.
    pub fn episode(&self) -> Result<EpisodeOptions> {
        let sc = self.scenario()?;
        let reasoning = self.checked_reasoning(!self.deployed)?;
        seconds("--peer-max-age", self.peer_max_age, 0.0, 10.0)?;
        seconds("--step-deadline", self.step_deadline, 0.001, 3_600.0)?;
        seconds(
            "--decision-deadline",
            self.decision_deadline,
            0.001,
            86_400.0,
        )?;
        seconds("--ready-timeout", self.ready_timeout, 0.001, 3_600.0)?;
        if let Some(f) = self.realtime {
            anyhow::ensure!(
                f.is_finite() && (0.01..=100.0).contains(&f),
                "--realtime {f}: use a finite factor of real time from 0.01 to 100"
            );
        }
        anyhow::ensure!(
            !(self.secure && self.insecure),
            "--secure and --insecure: choose one (a local run is secure unless --insecure)"
        );
        let fleet = if self.deployed {
            anyhow::ensure!(
                !self.secure && !self.insecure,
                "--secure and --insecure go with a local run: a deployed fleet's bus is the one its flags give (--tls-dir with the fleet's certificates)"
            );
            anyhow::ensure!(
                !self.bus.connect.is_empty() || self.bus.zenoh_config.is_some(),
                "--deployed needs the fleet's bus: --connect ENDPOINT or --zenoh-config FILE"
            );
            FleetMode::Deployed {
                bus: self.bus.config("coordinator")?,
            }
        } else {
            anyhow::ensure!(
                self.bus.connect.is_empty() && self.bus.listen.is_empty() && self.bus.mode.is_none(),
                "--connect, --listen and --mode go with --deployed: a local run listens on a loopback port of its own"
            );
            anyhow::ensure!(
                self.bus.tls_dir.is_none() && self.bus.tls_name.is_none(),
                "--tls-dir and --tls-name go with --deployed: a secure local run makes its own certificates"
            );
            anyhow::ensure!(
                !(self.secure && self.bus.zenoh_config.is_some()),
                "--secure and --zenoh-config: a configuration file may open listeners that are not TLS; use one or the other"
            );
            if self.bus.zenoh_config.is_some() && !self.insecure {
                eprintln!(
                    "convoy: --zenoh-config: the bus is what the file says, without the run's certificates (summary.json: \"security\": \"insecure\")"
                );
            }
            FleetMode::Local {
                zenoh_config: self.bus.zenoh_config.clone(),
                topology: self.topology.unwrap_or(if sc.convoy.total() > 16 {
                    crate::episode::Topology::Router
                } else {
                    crate::episode::Topology::Mesh
                }),
                lease_ms: self
                    .bus
                    .lease_ms
                    .unwrap_or_else(|| convoy_node::bus::lease_for(sc.convoy.total())),
            }
        };
        let task = sc.task.kind.as_str();
        let out = self
            .out
            .clone()
            .unwrap_or_else(|| results_dir(&format!("{task}-s{}", sc.run.seed)));
        Ok(EpisodeOptions {
            backend: reasoning.llm.as_str().to_owned(),
            agent_args: reasoning.to_args(),
            out,
            run_id: self.run.clone().unwrap_or_else(crate::new_run_id),
            step_deadline: self.step_deadline,
            decision_deadline: self.decision_deadline,
            realtime: self.realtime,
            ready_timeout: self.ready_timeout,
            all_decide: self.all_decide,
            animate: self.animate,
            peer_max_age: self.peer_max_age,
            beacon_from: self.beacon_from,
            shield: self.shield == Switch::On,
            graph_term: self.graph_term.unwrap_or(self.profile.graph_term()),
            profile: self.profile,
            ours: {
                self.profile.check_ours(&self.ours)?;
                self.ours.clone()
            },
            sumo: self.sumo.clone(),
            progress: !self.quiet,
            memory: MemoryPlan::of(
                &self.memory,
                reasoning.memory(self.realtime.is_some())?.is_some(),
                self.profile.switches_with(&self.ours).scene_format(),
            ),
            retrieves: reasoning.memory(self.realtime.is_some())?.is_some(),
            episode: 0,
            fleet,
            secure: !self.insecure && !self.deployed && self.bus.zenoh_config.is_none(),
            sign_beacons: {
                let local_secure =
                    !(self.insecure || self.deployed || self.bus.zenoh_config.is_some());
                let deployed_secure = self.deployed && self.bus.tls_dir.is_some();
                anyhow::ensure!(
                    !self.sign_beacons || local_secure || deployed_secure,
                    "--sign-beacons goes with a secure run: its keys are made with the run's certificates (not with --insecure, --zenoh-config, or --deployed without --tls-dir)"
                );
                self.sign_beacons
            },
            scenario: sc,
        })
    }
}
