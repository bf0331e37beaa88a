//! The lockstep loop (SPEC section 3): per step, publish every CAV's perception, wait
//! for the commands, apply them with `moveToXY`, step SUMO, judge the step, report.
//! The bridge is the one referee. Nothing here reads the wall clock except to guard
//! liveness with deadlines; a run where no deadline expired is bit-identical whatever
//! the machine load.

use crate::bus::{BridgeBus, Event};
use crate::channel::RadioChannel;
use crate::generate::Generate;
use crate::liveness::{Change, Liveness};
use crate::locate::SumoBinaries;
use crate::referee;
use crate::tasks::{task_of, Answer, Assigned, TaskPlan};
use crate::traci::{self, constants, Client, MoveToXY, SumoProcess};
use crate::world::{World, VEHICLE_VARS};
use convoy_node::vanish::{self, Vanish};
use convoy_node::{BusConfig, BusError, Shutdown};
use convoy_proto::{
    refusal, AgentHealth, Assignment, Command, Control, EnvPose, Perception, Reach, Ready,
    RoadFrame, RunId, StepReport, StepRow, TaskKind, VehicleId, VehicleState, Verdict,
};
use convoy_scenario::Scenario;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// Everything the bridge needs to run.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    pub run: RunId,
    pub bus: BusConfig,
    pub scenario: Scenario,
    /// One episode per seed, in order; SUMO is reset with `load` between them.
    pub seeds: Vec<u64>,
    /// Where the SUMO files and SUMO's own log go.
    pub work_dir: PathBuf,
    pub sumo: SumoBinaries,
    /// Deadline for every CAV's command on ordinary steps.
    pub step_deadline: Duration,
    /// Deadline on decision steps (slow models).
    pub decision_deadline: Duration,
    /// How long to wait for every agent to be ready before the first step.
    pub ready_timeout: Duration,
    /// Real time: steps paced to this factor × the wall clock, each step's commands
    /// waited for until its slot ends; `None`: lockstep.
    pub realtime: Option<f64>,
    /// Wait for a coordinator to subscribe to the reports, and exit when it is gone.
    pub expect_coordinator: bool,
    /// Enrolment (a secure fleet): every claim granted is answered with the vehicle's
    /// certificate and key from this folder (`vehN.pem`, `vehN.key`).
    pub enrol: Option<PathBuf>,
}

/// Why the bridge stopped.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Scenario(#[from] convoy_scenario::ScenarioError),
    #[error(transparent)]
    Generate(#[from] crate::generate::GenerateError),
    #[error("SUMO: {0}")]
    Traci(#[from] traci::TraciError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("agents not ready after {waited:?}: {missing}")]
    NotReady { waited: Duration, missing: String },
    #[error("{0}")]
    Sumo(String),
    #[error("interrupted")]
    Interrupted,
    #[error("the bridge reached nobody on the bus for {0:?}: its link to the router or the coordinator is down")]
    OffBus(Duration),
}

/// What the bridge keeps per CAV between steps.
#[derive(Debug, Clone, Default)]
struct CavMemory {
    /// The last command received from its agent.
    last: Option<Command>,
    health: AgentHealth,
    /// The speed it is moved at while its commands are missing.
    fallback: Option<f64>,
}

/// The running bridge.
pub struct Bridge {
    cfg: BridgeConfig,
    bus: BridgeBus,
    shutdown: Shutdown,
    live: Liveness,
    ready: BTreeMap<VehicleId, Ready>,
    /// Commands refused, by reason (cumulative, in every report).
    refused: BTreeMap<&'static str, u64>,
    /// The coordinator's token, watched: a flap of a link is waited out.
    coordinator: Vanish,
    /// Where this bridge joined the bus (for [`Vanish::gone`]).
    joined_through: Vec<std::net::SocketAddr>,
}

impl std::fmt::Debug for Bridge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bridge")
            .field("run", &self.cfg.run)
            .finish()
    }
}

/// Runs every episode of `cfg`; returns the verdicts.
pub fn run(cfg: BridgeConfig, shutdown: Shutdown) -> Result<Vec<Verdict>, BridgeError> {
    let slots: Vec<(VehicleId, f64)> = cfg
        .scenario
        .slots()
        .into_iter()
        .map(|s| (s.id, s.x))
        .collect();
    let bus = BridgeBus::open(
        &cfg.bus,
        &cfg.run,
        &slots,
        cfg.scenario.radio_range(),
        cfg.scenario.convoy.cavs,
        cfg.enrol.as_deref(),
    )?;
    let coordinator = Vanish::new(
        "coordinator",
        convoy_proto::keys::coordinator_alive(&cfg.run),
        convoy_node::vanish::flap_grace(cfg.bus.lease_ms),
    );
    let joined_through = convoy_node::vanish::joined_through(&cfg.bus.connect);
    let mut bridge = Bridge {
        coordinator,
        joined_through,
        cfg,
        bus,
        shutdown,
        live: Liveness::default(),
        ready: BTreeMap::new(),
        refused: BTreeMap::new(),
    };
    bridge.run_all()
}

impl Bridge {
    fn run_all(&mut self) -> Result<Vec<Verdict>, BridgeError> {
        let seeds = self.cfg.seeds.clone();
        let Some(&first) = seeds.first() else {
            return Ok(Vec::new());
        };
        std::fs::create_dir_all(&self.cfg.work_dir).map_err(|e| {
            BridgeError::Sumo(format!(
                "cannot create {}: {e}",
                self.cfg.work_dir.display()
            ))
        })?;
        let files = self.cfg.scenario.write_sumo_files(
            &self.cfg.work_dir,
            first,
            &self.cfg.sumo.netconvert,
        )?;
        let port = traci::free_port()
            .map_err(|e| BridgeError::Sumo(format!("no free port for SUMO: {e}")))?;
        let stderr_path = self.cfg.work_dir.join("sumo.log");
        let args = vec!["-c".to_owned(), files.config.display().to_string()];
        let (mut sumo, mut client) = SumoProcess::start(
            &self.cfg.sumo.sumo,
            &args,
            port,
            &stderr_path,
            Duration::from_secs(30),
        )?;
        info!(port, pid = sumo.pid(), "SUMO started");
        self.wait_ready()?;
        let mut verdicts = Vec::new();
        for (episode, &seed) in seeds.iter().enumerate() {
            if episode > 0 {
                let files = self.cfg.scenario.write_sumo_files(
                    &self.cfg.work_dir,
                    seed,
                    &self.cfg.sumo.netconvert,
                )?;
                client.load(&["-c".to_owned(), files.config.display().to_string()])?;
            }
            let verdict = match self.episode(&mut client, episode as u32, seed) {
                Ok(v) => v,
                Err(BridgeError::Traci(e)) => {
                    let tail = sumo.stderr_tail(5);
                    let reason = if tail.trim().is_empty() {
                        format!("SUMO failed: {e}")
                    } else {
                        format!(
                            "SUMO failed: {e}; SUMO said: {}",
                            tail.trim().replace('\n', " | ")
                        )
                    };
                    let verdict = Verdict::Aborted {
                        reason: reason.clone(),
                    };
                    self.report_verdict(episode as u32, verdict);
                    self.linger();
                    return Err(BridgeError::Sumo(reason));
                }
                Err(e) => return Err(e),
            };
            info!(episode, seed, ?verdict, "episode over");
            verdicts.push(verdict);
            if self.shutdown.is_triggered() {
                break;
            }
        }
        let _ = client.close();
        let _ = sumo.wait_timeout(Duration::from_secs(5));
        self.linger();
        Ok(verdicts)
    }

    /// After the last report, stays on the bus until the coordinator says shutdown or
    /// goes away, so that the last report is delivered.
    fn linger(&mut self) {
        if !self.cfg.expect_coordinator {
            return;
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline && !self.shutdown.is_triggered() {
            match self
                .bus
                .inbox
                .recv_deadline(Instant::now() + Duration::from_millis(200))
            {
                Some(Event::Control(Control::Shutdown)) | Some(Event::Coordinator(false)) => return,
                _ => {}
            }
        }
    }

    fn report_verdict(&self, episode: u32, verdict: Verdict) {
        let report = StepReport {
            episode,
            step: 0,
            time_s: 0.0,
            rows: Vec::new(),
            decisions: Vec::new(),
            malformed: self.bus.malformed.counts(),
            beacons_missed: 0,
            verdict: Some(verdict),
            beacons: Vec::new(),
            convoys: Vec::new(),
            samples: 0,
            refused: Vec::new(),
            decision_overruns: 0,
            late_steps: 0,
            road: None,
        };
        if let Err(e) = self.bus.send_report(&report) {
            warn!(%e, "cannot send the final report");
        }
    }

    /// Counts a refused command by reason; the first of each reason is logged.
    fn refuse(&mut self, why: &'static str, step: u64, c: &Command) {
        let n = self.refused.entry(why).or_default();
        *n += 1;
        if *n == 1 {
            warn!(step, vehicle = %c.id, reason = why, x = c.x, y = c.y, "command refused (logged once per reason)");
        }
    }

    /// Handles events that are not commands, at `step`; returns the command if it is one.
    fn handle(&mut self, event: Event, step: u64) -> Result<Option<Box<Command>>, BridgeError> {
        match event {
            Event::Command(c) => return Ok(Some(c)),
            Event::Ready(r) => {
                self.ready.insert(r.id.clone(), r);
            }
            Event::Alive(id, present) => {
                if self.live.token(&id, present, step) == Change::Gone {
                    warn!(step, vehicle = %id, "agent gone: no longer waited for");
                }
            }
            Event::Control(Control::Shutdown) => {
                self.shutdown.trigger();
                return Err(BridgeError::Interrupted);
            }
            Event::Coordinator(alive) => {
                if self.cfg.expect_coordinator {
                    self.coordinator.event(self.bus.session(), alive);
                    self.check_coordinator()?;
                }
            }
        }
        Ok(None)
    }

    /// Ends the run once the coordinator's token is gone for good ([`Vanish`]: a link
    /// that flapped is waited out, and the token comes back).
    fn check_coordinator(&mut self) -> Result<(), BridgeError> {
        // The coordinator's report subscriber, still matched, is the coordinator itself.
        if self.coordinator.is_lost() && self.bus.report_matched() {
            self.coordinator.heard();
        }
        if self
            .coordinator
            .gone(self.bus.session(), &self.joined_through)
        {
            self.shutdown.trigger();
            return Err(BridgeError::Interrupted);
        }
        Ok(())
    }

    /// Holds the step while this bridge reaches nobody on the bus (its own link is down:
    /// a stopped router, a cut link). Every agent's token went with the link, and
    /// stepping on would run the rest of the episode without them in a moment (seen
    /// with the router stopped for 2.5 s: 1,480 steps in 0.44 s, then a verdict nobody
    /// heard). Up to [`vanish::ORPHAN_GRACE`]; then the run cannot go on. (With a
    /// coordinator there is always somebody on the bus; a standalone bridge whose
    /// agents all died reaches nobody and goes on without them.)
    fn wait_for_bus(&mut self, step: u64) -> Result<(), BridgeError> {
        if !self.cfg.expect_coordinator || vanish::connected(self.bus.session()) {
            return Ok(());
        }
        warn!(step, "the bridge reaches nobody on the bus: the step waits");
        let since = Instant::now();
        loop {
            if self.shutdown.is_triggered() {
                return Err(BridgeError::Interrupted);
            }
            // Tokens that come back, late commands (answers to earlier steps: dropped).
            let tick = Instant::now() + Duration::from_millis(50);
            while let Some(event) = self.bus.inbox.recv_deadline(tick) {
                let _ = self.handle(event, step)?;
            }
            if vanish::connected(self.bus.session()) {
                info!(
                    step,
                    waited_ms = since.elapsed().as_millis() as u64,
                    "on the bus again"
                );
                return Ok(());
            }
            if since.elapsed() >= vanish::ORPHAN_GRACE {
                return Err(BridgeError::OffBus(since.elapsed()));
            }
        }
    }

    /// How long to wait for the next event before `deadline`: not past the next look at
    /// a vanished coordinator's token.
    fn tick(&self, deadline: Instant) -> Instant {
        if self.coordinator.is_lost() {
            deadline.min(Instant::now() + Duration::from_millis(100))
        } else {
            deadline
        }
    }

    /// Waits until every CAV's agent is live, subscribed to its perception and hears
    /// every other agent, and the coordinator reads the reports.
    fn wait_ready(&mut self) -> Result<(), BridgeError> {
        let started = Instant::now();
        let deadline = started + self.cfg.ready_timeout;
        let cavs = self.cfg.scenario.convoy.ids();
        loop {
            let missing = self.not_ready(&cavs);
            if missing.is_empty() {
                info!(
                    waited_ms = started.elapsed().as_millis() as u64,
                    "all agents ready"
                );
                return Ok(());
            }
            if self.shutdown.is_triggered() {
                return Err(BridgeError::Interrupted);
            }
            if Instant::now() >= deadline {
                return Err(BridgeError::NotReady {
                    waited: self.cfg.ready_timeout,
                    missing: missing.join("; "),
                });
            }
            let tick = (Instant::now() + Duration::from_millis(50)).min(deadline);
            while let Some(event) = self.bus.inbox.recv_deadline(tick) {
                if let Some(c) = self.handle(event, 0)? {
                    warn!(vehicle = %c.id, "command before the first step, dropped");
                }
            }
            self.check_coordinator()?;
        }
    }

    fn not_ready(&self, cavs: &[VehicleId]) -> Vec<String> {
        let slots = self.cfg.scenario.slots();
        let range = self.cfg.scenario.radio_range();
        let expected: BTreeMap<&VehicleId, Vec<&VehicleId>> = slots
            .iter()
            .map(|s| {
                let near = slots
                    .iter()
                    .filter(|o| o.id != s.id && (o.x - s.x).abs() <= range)
                    .map(|o| &o.id)
                    .collect();
                (&s.id, near)
            })
            .collect();
        let mut missing = Vec::new();
        for id in cavs {
            if !self.live.has_token(id) {
                missing.push(format!("{id} has no liveliness token"));
                continue;
            }
            let Some(ready) = self.ready.get(id) else {
                missing.push(format!("{id} has not reported ready"));
                continue;
            };
            // It must hear the CAVs its first roster can hold: those in the radio's
            // reach of its departure slot (not every agent: start-up stays O(N)).
            let deaf: Vec<&str> = expected
                .get(id)
                .into_iter()
                .flatten()
                .filter(|o| !ready.heard.contains(o))
                .map(|o| o.as_str())
                .collect();
            if !deaf.is_empty() {
                missing.push(format!("{id} does not hear {}", deaf.join(",")));
            } else if !self.bus.perception_matched(id) {
                missing.push(format!("{id} is not subscribed to its perception"));
            }
        }
        if missing.is_empty() && self.cfg.expect_coordinator && !self.bus.report_matched() {
            missing.push("the coordinator is not subscribed to the reports".to_owned());
        }
        missing
    }

    /// Applies one step's subscription results to the world.
    fn absorb(
        &self,
        client: &mut Client,
        world: &mut World,
        results: Vec<traci::SubscriptionResult>,
    ) -> Result<(), BridgeError> {
        let mut departed = Vec::new();
        for r in results {
            match r.response_id {
                constants::vehicle::RESPONSE_SUBSCRIBE => world
                    .apply(&r.object_id, &r.values)
                    .map_err(|e| BridgeError::Sumo(e.to_string()))?,
                constants::simulation::RESPONSE_SUBSCRIBE => {
                    if let Some(ids) = r.get(constants::sim_var::DEPARTED_IDS) {
                        departed.extend(ids.as_string_list()?.iter().cloned());
                    }
                    if let Some(ids) = r.get(constants::sim_var::ARRIVED_IDS) {
                        for id in ids.as_string_list()? {
                            if let Ok(id) = id.parse() {
                                world.remove(&id);
                            }
                        }
                    }
                }
                other => warn!(response = other, "unexpected subscription response"),
            }
        }
        // The vehicles this step inserted: subscribed (and the CAVs taken over from
        // SUMO's own driver) in one round trip.
        if !departed.is_empty() {
            let speed_mode = self.cfg.scenario.convoy.speed_mode;
            let ids: Vec<(&str, Option<i32>)> = departed
                .iter()
                .map(|id| {
                    let cav = id.parse::<VehicleId>().is_ok_and(|v| world.is_cav(&v));
                    (id.as_str(), cav.then_some(i32::from(speed_mode)))
                })
                .collect();
            for first in client.adopt_vehicles(&ids, &VEHICLE_VARS)? {
                world
                    .apply(&first.object_id, &first.values)
                    .map_err(|e| BridgeError::Sumo(e.to_string()))?;
            }
        }
        world.reindex();
        Ok(())
    }

    fn episode(
        &mut self,
        client: &mut Client,
        episode: u32,
        seed: u64,
    ) -> Result<Verdict, BridgeError> {
        let sc = self.cfg.scenario.clone();
        let plan = TaskPlan::of(&sc, seed);
        if let Some(v) = &plan.vehicle {
            info!(episode, task = plan.kind.as_str(), vehicle = %v, "task vehicle");
        }
        let mut assigned = Assigned::new();
        // Assignments the referee makes (a CAV that has left), for the next step.
        let mut referee_assigns: Vec<(VehicleId, Assignment)> = Vec::new();
        let mut answers: BTreeMap<VehicleId, Answer> = BTreeMap::new();
        let cavs = sc.convoy.ids();
        // A CAV's task until another is given: avoid, with its formation lane.
        let standing: BTreeMap<VehicleId, Assignment> = cavs
            .iter()
            .map(|id| {
                (
                    id.clone(),
                    crate::tasks::assignment(&sc, id, TaskKind::Avoid),
                )
            })
            .collect();
        let road = sc.road.info();
        let timing = sc.timing();
        let reach = Reach::of(sc.convoy.max_speed, &road);
        let mut world = World::new(cavs.iter().cloned());
        client.subscribe_simulation(&[
            constants::sim_var::DEPARTED_IDS,
            constants::sim_var::ARRIVED_IDS,
        ])?;
        // Step until every CAV is on the road: that state is perception(0).
        let mut warmup = 0;
        while world.cavs.len() < cavs.len() {
            warmup += 1;
            if warmup > 400 {
                let absent: Vec<String> = cavs
                    .iter()
                    .filter(|c| !world.cavs.contains_key(*c))
                    .map(|c| c.to_string())
                    .collect();
                return Err(BridgeError::Sumo(format!(
                    "SUMO did not insert {} within 10 s of simulated time",
                    absent.join(", ")
                )));
            }
            let results = client.step_with(&[])?;
            self.absorb(client, &mut world, results)?;
        }
        self.live.new_episode();
        let mut channel = RadioChannel::with_faults(
            sc.radio_range(),
            sc.run.beacon_every,
            timing.dt,
            seed,
            sc.channel.clone(),
        );
        let mut memory: BTreeMap<VehicleId, CavMemory> = cavs
            .iter()
            .map(|c| (c.clone(), CavMemory::default()))
            .collect();
        let mut judge = referee::Judge::new(&sc);
        let mut pending: BTreeMap<VehicleId, Command> = BTreeMap::new();
        let mut moves: Vec<MoveToXY> = Vec::with_capacity(cavs.len());
        let mut rows: Vec<StepRow> = Vec::with_capacity(cavs.len());
        // Real time: step k's slot ends at (k + 1) · dt / factor after the first.
        let slot = self
            .cfg
            .realtime
            .map(|f| Duration::from_secs_f64(timing.dt / f));
        let started = Instant::now();
        let mut late_steps = 0u64;
        let frame_every = RoadFrame::every(timing.dt);
        for step in 0..sc.run.max_steps {
            self.wait_for_bus(step)?;
            let slot_end = slot.map(|s| started + s.mul_f64((step + 1) as f64));
            let time_s = step as f64 * timing.dt;
            // 1. Perception and rosters.
            let on_road: Vec<VehicleState> = world.cavs.values().cloned().collect();
            let live_positions: Vec<(VehicleId, f64)> = on_road
                .iter()
                .filter(|v| self.live.waited_for(&v.id, step))
                .map(|v| (v.id.clone(), v.x))
                .collect();
            // Each convoy's lead (a cut of `lead` isolates those of its first step).
            // One pass over the road, not one per convoy.
            let mut front: BTreeMap<u32, &VehicleState> = BTreeMap::new();
            for v in &on_road {
                let Some(c) = sc.convoy.convoy_of(&v.id) else {
                    continue;
                };
                if task_of(&assigned, &v.id) == TaskKind::Left {
                    continue;
                }
                let ahead =
                    |f: &VehicleState| v.x.total_cmp(&f.x).then_with(|| f.id.cmp(&v.id)).is_ge();
                if front.get(&c).is_none_or(|f| ahead(f)) {
                    front.insert(c, v);
                }
            }
            let leads: Vec<VehicleId> = front.values().map(|v| v.id.clone()).collect();
            let mut rosters = channel.rosters(step, &live_positions, &leads);
            // The schedule wins over the referee's `left` at the same step.
            let new_tasks: BTreeMap<VehicleId, Assignment> = referee_assigns
                .drain(..)
                .chain(plan.due(step).iter().cloned())
                .collect();
            for (id, a) in new_tasks {
                info!(step, vehicle = %id, task = a.task.as_str(), "task assigned");
                assigned.insert(id, a);
            }
            // Every CAV on the road gets its perception, so that an agent whose token
            // went can answer and be waited for again (`liveness`); those waited for
            // are the ones waited for now, each in its present generation: an agent
            // whose token comes during the wait (one started again) is waited for
            // from the next step on.
            let mut asked: BTreeMap<VehicleId, u64> = BTreeMap::new();
            for ego in &on_road {
                if self.live.waited_for(&ego.id, step) {
                    asked.insert(ego.id.clone(), self.live.generation(&ego.id));
                }
                let perception = Perception {
                    episode,
                    step,
                    time_s,
                    timing: timing.clone(),
                    road: road.clone(),
                    env: world.perceived(ego, sc.run.perception_range, sc.run.perception_max),
                    roster: rosters.by_receiver.remove(&ego.id).unwrap_or_default(),
                    // Every perception carries the CAV's present task (avoid, with its
                    // formation lane, until another is given), so that one missed (a
                    // lost message, an agent that skipped a step, one that was away)
                    // costs nothing.
                    assignment: assigned
                        .get(&ego.id)
                        .or_else(|| standing.get(&ego.id))
                        .cloned(),
                    roster_step: rosters.sent,
                    sensed: world.sensed_cavs(ego, sc.run.perception_range, Perception::MAX_SENSED),
                    ego: ego.clone(),
                };
                self.bus.send_perception(&perception)?;
            }
            // 2. Commands, until every live CAV on the road has answered or the deadline.
            let now = Instant::now();
            let deadline = match (slot, slot_end) {
                // Until the slot ends, at least one slot's length when behind.
                (Some(s), Some(end)) => end.max(now + s).min(now + self.cfg.step_deadline),
                _ => {
                    now + if step.is_multiple_of(u64::from(timing.decision_every)) {
                        self.cfg.decision_deadline
                    } else {
                        self.cfg.step_deadline
                    }
                }
            };
            pending.clear();
            self.check_coordinator()?;
            loop {
                if self.shutdown.is_triggered() {
                    return Err(BridgeError::Interrupted);
                }
                let waiting = asked.iter().any(|(id, g)| {
                    self.live.generation(id) == *g
                        && self.live.waited_for(id, step)
                        && !pending.contains_key(id)
                });
                if !waiting {
                    break;
                }
                let Some(event) = self.bus.inbox.recv_deadline(self.tick(deadline)) else {
                    self.check_coordinator()?;
                    if Instant::now() >= deadline {
                        break;
                    }
                    continue;
                };
                if let Some(c) = self.handle(event, step)? {
                    if c.episode != episode || c.step > step {
                        continue;
                    }
                    // An answer, late or not, says its agent lives (`liveness`), and
                    // holds its claim once its token went (the token holds it before:
                    // no lock of the claims on the step's path while tokens are there).
                    if !self.live.has_token(&c.id) {
                        self.bus.answered(&c.id);
                    }
                    if self.live.answered(&c.id, c.step, step) == Change::Back {
                        warn!(step, vehicle = %c.id, "agent back without its liveliness token: waited for again");
                    }
                    if c.step != step {
                        continue;
                    }
                    let Some(ego) = world.cavs.get(&c.id) else {
                        continue;
                    };
                    // A command its CAV cannot reach (forged, or from a broken agent)
                    // is refused on arrival: the CAV's own command is still waited
                    // for, and without one it goes on as if it had none.
                    match c.check_reachable(ego, timing.dt, &reach, &road) {
                        Ok(()) => {
                            pending.insert(c.id.clone(), *c);
                        }
                        Err(why) => self.refuse(why, step, &c),
                    }
                }
            }
            // 3. Apply: the command, or move the CAV along its lane at its last speed.
            moves.clear();
            rows.clear();
            answers.clear();
            let mut decisions = Vec::new();
            for ego in &on_road {
                let Some(mem) = memory.get_mut(&ego.id) else {
                    continue;
                };
                let (mv, row) = match pending.remove(&ego.id) {
                    Some(mut c) => {
                        mem.fallback = None;
                        if let Some(d) = c.decision.take() {
                            decisions.push(d);
                        }
                        mem.health = c.health;
                        let mv = move_to(ego, c.lane, c.x, c.y, c.heading);
                        let row = row_of(ego, &c, false, task_of(&assigned, &ego.id));
                        answers.insert(
                            ego.id.clone(),
                            Answer {
                                neighbours: c.neighbours.clone(),
                                target_lane: c.target_lane,
                            },
                        );
                        mem.last = Some(c);
                        (mv, row)
                    }
                    None => {
                        let last = mem
                            .fallback
                            .or(mem.last.as_ref().map(|c| c.planned_speed))
                            .unwrap_or(ego.speed);
                        let speed = referee::fallback_speed(
                            ego,
                            last,
                            world.cavs.values().chain(world.env.values()),
                        );
                        mem.fallback = Some(speed);
                        let mv = move_to(ego, ego.lane, ego.x + speed * timing.dt, ego.y, 0.0);
                        let row = match &mem.last {
                            Some(c) => {
                                let mut row = row_of(ego, c, true, task_of(&assigned, &ego.id));
                                row.planned_speed = speed;
                                row
                            }
                            None => StepRow {
                                vehicle: ego.id.clone(),
                                x: ego.x,
                                y: ego.y,
                                lane: ego.lane,
                                speed: ego.speed,
                                planned_speed: speed,
                                target_lane: ego.lane,
                                target_speed: speed,
                                position_error: 0.0,
                                missed: true,
                                task: task_of(&assigned, &ego.id),
                            },
                        };
                        (mv, row)
                    }
                };
                moves.push(mv);
                rows.push(row);
            }
            // The road as the commands saw it, for the animation.
            let road_frame = step
                .is_multiple_of(frame_every)
                .then(|| road_frame(&world, &answers));
            if sc.referee.leave == convoy_scenario::LeaveTest::NoNeighbour {
                world.before = Some((step, world.cavs.clone()));
            }
            // 4. Step SUMO and read the new state.
            let results = client.step_with(&moves)?;
            self.absorb(client, &mut world, results)?;
            // 5. Judge.
            let verdict = judge.step(step, &sc, &plan, &world, &answers, &assigned);
            // A CAV told to leave that is out of range has left: nobody's neighbour.
            for (id, a) in &assigned {
                if a.task == TaskKind::Leave && plan.has_left(id, &world, &answers, &assigned) {
                    info!(step, vehicle = %id, "out of range of the convoy: left");
                    referee_assigns.push((id.clone(), Assignment::plain(TaskKind::Left)));
                }
            }
            let report = StepReport {
                episode,
                step,
                time_s,
                rows: std::mem::take(&mut rows),
                decisions,
                malformed: memory.values().fold(self.bus.malformed.counts(), |all, m| {
                    all.plus(m.health.malformed)
                }),
                beacons_missed: memory.values().map(|m| m.health.beacons_missed).sum(),
                samples: memory.values().map(|m| m.health.samples).sum(),
                refused: {
                    // The bridge's own refusals and those the agents count.
                    let mut all = self.refused.clone();
                    let agents = [
                        (
                            refusal::BEACON_WINDOW,
                            memory
                                .values()
                                .map(|m| m.health.beacons_out_of_window)
                                .sum(),
                        ),
                        (
                            refusal::PERCEPTION,
                            memory.values().map(|m| m.health.perceptions_refused).sum(),
                        ),
                    ];
                    for (why, n) in agents {
                        if n > 0 {
                            all.insert(why, n);
                        }
                    }
                    all.iter().map(|(why, n)| ((*why).to_owned(), *n)).collect()
                },
                decision_overruns: memory.values().map(|m| m.health.decision_overruns).sum(),
                late_steps,
                road: road_frame,
                verdict: verdict.clone(),
                convoys: match &verdict {
                    Some(v) => judge.results(v, step),
                    None => Vec::new(),
                },
                beacons: channel
                    .counts()
                    .into_iter()
                    .map(|mut c| {
                        c.discarded = memory
                            .get(&c.vehicle)
                            .map_or(0, |m| m.health.beacons_discarded);
                        c
                    })
                    .collect(),
            };
            self.bus.send_report(&report)?;
            rows = report.rows;
            if let Some(v) = verdict {
                return Ok(v);
            }
            if let Some(end) = slot_end {
                let now = Instant::now();
                if now > end {
                    late_steps += 1;
                } else {
                    std::thread::sleep(end - now);
                }
            }
        }
        Ok(Verdict::Timeout {
            reason: "no steps".to_owned(),
        })
    }
}

/// The environment vehicles on the road and the links the step's commands name.
fn road_frame(world: &World, answers: &BTreeMap<VehicleId, Answer>) -> RoadFrame {
    let links: BTreeSet<(VehicleId, VehicleId)> = answers
        .iter()
        .flat_map(|(id, a)| {
            a.named()
                .filter(move |n| *n != id)
                .map(move |n| (id.min(n).clone(), id.max(n).clone()))
        })
        .collect();
    RoadFrame {
        env: world
            .env
            .values()
            .map(|v| EnvPose {
                vehicle: v.id.clone(),
                x: v.x,
                y: v.y,
                lane: v.lane,
                length: v.length,
            })
            .collect(),
        links: links.into_iter().collect(),
    }
}

fn move_to(ego: &VehicleState, lane: u8, x: f64, y: f64, heading: f64) -> MoveToXY {
    MoveToXY {
        vehicle: ego.id.to_string(),
        edge: String::new(),
        lane: i32::from(lane),
        x,
        y,
        angle: 90.0 - heading.to_degrees(),
        keep_route: 2,
        match_threshold: 100.0,
    }
}

fn row_of(ego: &VehicleState, c: &Command, missed: bool, task: TaskKind) -> StepRow {
    StepRow {
        vehicle: ego.id.clone(),
        x: ego.x,
        y: ego.y,
        lane: ego.lane,
        speed: ego.speed,
        planned_speed: c.planned_speed,
        target_lane: c.target_lane,
        target_speed: c.target_speed,
        position_error: c.position_error,
        missed,
        task,
    }
}
