//! The agent's step loop: the glue between the bus and the pure [`Brain`]. Per step
//! (SPEC section 3): take perception(k), publish beacon(k) on beacon steps, wait for the
//! roster's beacons (bounded), let the brain find neighbours, decide and plan, publish
//! command(k).

use crate::brain::Brain;
use crate::bus::{AgentBus, Event};
use crate::gate::{Gate, Window};
use crate::memory::MemoryExamples;
use crate::params::Params;
use crate::peers::PeerTable;
use crate::policy::{Backend, Decision, Scene};
use convoy_memory_client::MemoryClient;
use convoy_node::vanish::Vanish;
use convoy_node::{BusError, Shutdown};
use convoy_proto::{
    AgentHealth, Beacon, ChatMessage, Command, Control, DecisionRecord, Perception, PromptLog,
    Ready, RunId, TargetNote, V2v, VehicleId,
};
use std::collections::{BTreeSet, HashMap};
use std::time::{Duration, Instant};
use tracing::{info, warn};

pub use convoy_config::v2v::BeaconFrom;

/// Everything one agent needs.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    pub id: VehicleId,
    pub run: RunId,
    /// Beacon period in steps; `None` takes the bridge's.
    pub beacon_every: Option<u32>,
    /// Longest wait for the roster's beacons in a step.
    pub beacon_timeout: Duration,
    /// How long a peer that is not heard any more is dead-reckoned from its last beacon
    /// before it is dropped from the graph.
    pub peer_max_age: Duration,
    /// What a beacon says of the CAV: its commanded pose, sent with the command before
    /// (the two-hop step, the default), or SUMO's state, sent with the perception.
    pub beacon_from: BeaconFrom,
    /// Longest wait for the bridge to answer the fleet query at start.
    pub fleet_timeout: Duration,
    /// Every CAV decides on decision steps, not only lane leaders.
    pub all_decide: bool,
    pub params: Params,
    /// How the decision log keeps prompts.
    pub log_prompts: PromptLogging,
    /// Few-shot examples from the run's shared memory; `None`: zero-shot.
    pub memory: Option<MemorySettings>,
    /// The TCP endpoints this agent joined the bus through (`--connect`); empty when a
    /// configuration file names them.
    pub joined_through: Vec<std::net::SocketAddr>,
    /// How long a vanished coordinator or bridge token is waited for while this agent
    /// reaches the others ([`convoy_node::vanish::flap_grace`] of its lease).
    pub flap_grace: Duration,
    /// `--sign-beacons`: this vehicle's signing key and the run's public keys.
    pub signing: Option<convoy_node::sign::Signing>,
}

pub use convoy_config::{MemorySettings, PromptLogging};

/// The prompt as the decision log keeps it under `logging`.
pub fn log_prompt(logging: PromptLogging, prompt: Option<Vec<ChatMessage>>) -> Option<PromptLog> {
    let prompt = prompt?;
    Some(match logging {
        PromptLogging::Full => PromptLog::Full(prompt),
        PromptLogging::Hash => PromptLog::Hash(prompt_hash(&prompt)),
    })
}

/// sha256 over the messages, each as `role\ncontent\n`, in hex.
pub fn prompt_hash(messages: &[ChatMessage]) -> String {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    for m in messages {
        h.update(m.role.as_str().as_bytes());
        h.update(b"\n");
        h.update(m.content.as_bytes());
        h.update(b"\n");
    }
    crate::reasoning::hex(&h.finalize())
}

/// Why an agent stopped.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("unknown vehicle id {id}: this run's CAVs are {fleet}")]
    UnknownVehicle { id: VehicleId, fleet: String },
    #[error("no bridge answered for run {run} within {waited:?}")]
    NoBridge { run: RunId, waited: Duration },
    #[error("the bridge went away")]
    BridgeGone,
    #[error("--beacon-every {ours} but the bridge runs with {bridge}")]
    BeaconMismatch { ours: u32, bridge: u32 },
}

/// Measures the wall time a backend takes; the only clock in the decision path.
struct Timed<'a> {
    inner: &'a mut dyn Backend,
    elapsed: Duration,
}

impl Backend for Timed<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn decide(&mut self, scene: &Scene) -> Decision {
        let start = Instant::now();
        let d = self.inner.decide(scene);
        self.elapsed += start.elapsed();
        d
    }
    fn scripted(&self, step: u64) -> bool {
        self.inner.scripted(step)
    }
    fn poll(&mut self, scene: &Scene, ask: bool) -> Option<Decision> {
        let start = Instant::now();
        let d = self.inner.poll(scene, ask);
        self.elapsed += start.elapsed();
        d
    }
    fn landed(&mut self) -> bool {
        self.inner.landed()
    }
    fn overruns(&self) -> u64 {
        self.inner.overruns()
    }
}

/// How the loop ended without error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    Shutdown,
    CoordinatorGone,
}

/// Runs one agent on an open session until shutdown.
pub fn run(
    session: zenoh::Session,
    cfg: AgentConfig,
    backend: &mut dyn Backend,
    shutdown: Shutdown,
) -> Result<Exit, AgentError> {
    let mut bus = AgentBus::open(session, &cfg.run, &cfg.id, cfg.signing.clone())?;
    let fleet = bus
        .fleet(cfg.fleet_timeout)?
        .ok_or_else(|| AgentError::NoBridge {
            run: cfg.run.clone(),
            waited: cfg.fleet_timeout,
        })?;
    if !fleet.cavs.contains(&cfg.id) {
        let names: Vec<String> = fleet.cavs.iter().map(ToString::to_string).collect();
        return Err(AgentError::UnknownVehicle {
            id: cfg.id.clone(),
            fleet: names.join(", "),
        });
    }
    backend.on_fleet(fleet.convoy_cavs as usize);
    // V2V by road cell from the start: around the departure slot until the first
    // perception says where the CAV is.
    let start_x = fleet
        .cavs
        .iter()
        .position(|c| *c == cfg.id)
        .and_then(|i| fleet.start_x.get(i).copied())
        .unwrap_or(0.0);
    bus.use_cells(fleet.radio_range, start_x)?;
    let members: Vec<VehicleId> = match cfg.id.cav_number() {
        Some(n) if fleet.convoy_cavs > 0 => {
            let first = (n - 1) / fleet.convoy_cavs * fleet.convoy_cavs + 1;
            (first..first + fleet.convoy_cavs)
                .map(VehicleId::cav)
                .filter(|v| fleet.cavs.contains(v))
                .collect()
        }
        _ => fleet.cavs.clone(),
    };
    bus.watch_peers(&members)?;
    let memory = cfg.memory.as_ref().map(|m| {
        let client = MemoryClient::new(bus.session().clone(), cfg.run.clone(), m.timeout);
        backend.use_examples(Box::new(MemoryExamples::new(
            client.clone(),
            m.few_shot,
            cfg.params.switches.scene_format(),
        )));
        client
    });
    bus.declare_alive()?;
    info!(vehicle = %cfg.id, backend = backend.name(), "agent up");
    // Ready (and so the first step) only once the memory answers, so that the first
    // decision finds it: a fleet starts its memory service beside the agents, not
    // before them as a local run does.
    if let Some(client) = &memory {
        if !wait_for_memory(client, &cfg.id, &shutdown) {
            return Ok(Exit::Shutdown);
        }
    }
    let mut agent = Agent {
        brain: Brain::new(cfg.id.clone(), cfg.params.clone()),
        gate: Gate::new(),
        peers: PeerTable::new(),
        episode: None,
        health: AgentHealth::default(),
        stale: Vec::new(),
        lost: Lost {
            coordinator: Vanish::new("coordinator", bus.coordinator_key(), cfg.flap_grace),
            bridge: Vanish::new("bridge", bus.bridge_key(), cfg.flap_grace),
        },
        early_beacon: None,
        constants: None,
        mismatched: 0,
        notes: HashMap::new(),
        cavs: fleet.cavs.iter().cloned().collect(),
        start_x,
        cfg,
        bus,
        samples_before: 0,
    };
    let Some(first) = agent.warm_up(&shutdown)? else {
        return Ok(Exit::Shutdown);
    };
    // The first perception itself is the run's.
    agent.samples_before = agent.bus.samples().saturating_sub(1);
    agent.main_loop(first, backend, &shutdown)
}

/// The longest an agent waits for the run's memory before its first step (the bridge
/// waits 60 s for the agents by default); then it decides without examples until the
/// memory answers (each decision asks again, and counts a miss).
const MEMORY_WAIT: Duration = Duration::from_secs(30);

/// Waits up to [`MEMORY_WAIT`] for the memory service's liveliness token (declared once
/// its queryables are: a vehicle may not ask for counts); false on shutdown.
fn wait_for_memory(client: &MemoryClient, id: &VehicleId, shutdown: &Shutdown) -> bool {
    let started = Instant::now();
    let mut said = false;
    loop {
        if shutdown.is_triggered() {
            return false;
        }
        if client.alive(Duration::from_millis(500)) {
            if said {
                info!(vehicle = %id, waited_s = started.elapsed().as_secs_f64(), "memory ready");
            }
            return true;
        }
        if started.elapsed() >= MEMORY_WAIT {
            warn!(vehicle = %id, waited_s = MEMORY_WAIT.as_secs(), "the memory does not answer: deciding without examples until it does");
            return true;
        }
        if !said {
            info!(vehicle = %id, "waiting for the memory service");
            said = true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

struct Agent {
    cfg: AgentConfig,
    bus: AgentBus,
    brain: Brain,
    /// Between Zenoh and the peer table: only the beacons the radio delivered pass.
    gate: Gate,
    peers: PeerTable,
    episode: Option<u32>,
    health: AgentHealth,
    /// The peers dead-reckoned in the last step, for the log.
    stale: Vec<VehicleId>,
    lost: Lost,
    /// The (episode, step) of the beacon sent ahead with the last command.
    early_beacon: Option<(u32, u64)>,
    /// The departure x: where this CAV says hello before its first perception.
    start_x: f64,
    /// The run's timing and road, from the first perception.
    constants: Option<(convoy_proto::StepTiming, convoy_proto::RoadInfo)>,
    /// First perceptions refused in a row for another beacon period than ours.
    mismatched: u32,
    /// The target notes heard, the newest per (CAV, planned) ([`Agent::hear_front`]).
    notes: HashMap<(VehicleId, bool), TargetNote>,
    /// The run's CAVs (the bridge's fleet).
    cavs: BTreeSet<VehicleId>,
    /// The samples received before the first perception (the warm-up's hellos, a
    /// start-up cost that grows with the time the fleet takes to come up): not counted
    /// in `health.samples`, which are the run's.
    samples_before: u64,
}

/// The coordinator's and the bridge's tokens, watched ([`Vanish`]): either gone for
/// good ends this agent.
#[derive(Debug)]
struct Lost {
    coordinator: Vanish,
    bridge: Vanish,
}

/// Longest wait for a front's target note on a decision step (the bridge's default
/// decision deadline): the front's model may be thinking.
const DECISION_WAIT: Duration = Duration::from_secs(120);

/// First perceptions in a row whose beacon period disagrees with this agent's
/// `--beacon-every` before the disagreement is a configuration error (fewer are
/// refused as possible forgeries).
const MISMATCH_LIMIT: u32 = 5;

enum Flow {
    Continue,
    Stop(Exit),
}

/// What an event that came during a wait within a step asks of the wait.
enum Waited {
    Handled,
    /// A peer vanished (already forgotten).
    PeerGone(VehicleId),
    Stop(Exit),
}

impl Agent {
    /// Until the first perception: says hello on V2V and tells the bridge whom it hears.
    fn warm_up(&mut self, shutdown: &Shutdown) -> Result<Option<Box<Perception>>, AgentError> {
        let mut heard: BTreeSet<VehicleId> = BTreeSet::new();
        let mut next_hello = Instant::now();
        loop {
            if shutdown.is_triggered() {
                return Ok(None);
            }
            if Instant::now() >= next_hello {
                self.bus
                    .send_v2v(self.start_x, &V2v::Hello(self.cfg.id.clone()))?;
                self.bus.send_ready(&Ready {
                    id: self.cfg.id.clone(),
                    heard: heard.iter().cloned().collect(),
                })?;
                next_hello = Instant::now() + Duration::from_millis(100);
            }
            match self.bus.inbox.recv_deadline(next_hello) {
                Some(Event::Perception(p)) => return Ok(Some(p)),
                Some(Event::V2v(V2v::Hello(from))) if heard.insert(from.clone()) => {
                    next_hello = Instant::now();
                }
                Some(Event::V2v(v)) => self.on_v2v(v),
                Some(other) => {
                    if let Flow::Stop(_) = self.on_other(other)? {
                        return Ok(None);
                    }
                }
                None => {
                    if let Flow::Stop(_) = self.check_lost()? {
                        return Ok(None);
                    }
                }
            }
        }
    }

    /// Whether `p` agrees with the run's constants and is this CAV's (always, before
    /// the first perception fixed them).
    fn consistent(&self, p: &Perception) -> bool {
        self.constants.as_ref().is_none_or(|(timing, road)| {
            *timing == p.timing && *road == p.road && p.ego.id == self.cfg.id
        })
    }

    /// Whether `q` has this agent's own beacon period (`--beacon-every`; any without it).
    fn own_period(&self, q: &Perception) -> bool {
        self.cfg
            .beacon_every
            .is_none_or(|ours| ours == q.timing.beacon_every)
    }

    /// Whether `later`, queued behind `p`, may take its place: it agrees with the run's
    /// constants. Before the first perception fixed them, it agrees with `p`'s — unless
    /// `p` has another beacon period than this agent's (then `later` must have ours).
    /// Without this, a forged first-step perception queued behind the real one pushed
    /// it aside, was then refused, and the CAV answered nothing until the decision
    /// deadline.
    fn may_replace(&self, p: &Perception, later: &Perception) -> bool {
        if self.constants.is_some() {
            return self.consistent(later);
        }
        if self.own_period(p) {
            later.timing == p.timing && later.road == p.road && later.ego.id == p.ego.id
        } else {
            self.own_period(later) && later.ego.id == self.cfg.id
        }
    }

    /// A beacon that arrived: into the peer table if the radio delivered it.
    fn offer(&mut self, b: Beacon) {
        if let Some(b) = self.gate.offer(b) {
            self.peers.on_beacon(&b);
        }
    }

    /// A V2V message that arrived (a hello outside the warm-up says nothing new). A
    /// target note is kept, the newest per CAV and kind, from the run's CAVs only (no
    /// stranger fills the table); it is used only while its sender's link is up
    /// ([`Agent::hear_front`]).
    fn on_v2v(&mut self, v: V2v) {
        match v {
            V2v::Hello(_) => {}
            V2v::Beacon(b) => self.offer(b),
            V2v::Target(t) if self.cavs.contains(&t.id) => {
                self.notes.insert((t.id.clone(), t.planned), t);
            }
            V2v::Target(_) => {}
        }
    }

    /// The newest of the perceptions already queued after `p` (an agent that was stopped
    /// or cut off catches up at once instead of answering steps the bridge has left
    /// behind); the other events queued meanwhile are handled on the way.
    fn newest(&mut self, mut p: Box<Perception>) -> Result<(Box<Perception>, Flow), AgentError> {
        while let Some(event) = self.bus.inbox.try_recv() {
            match event {
                Event::Perception(later) if !self.may_replace(&p, &later) => {
                    // Refused where it arrives: it cannot push a real one aside.
                    self.health.perceptions_refused += 1;
                }
                Event::Perception(later) if !self.own_period(&p) => {
                    // `p` disagrees with this agent's beacon period and `later` does
                    // not: `p` is the forgery (it arrived first), whatever the steps.
                    self.health.perceptions_refused += 1;
                    p = later;
                }
                Event::Perception(later) if (later.episode, later.step) > (p.episode, p.step) => {
                    tracing::debug!(vehicle = %self.cfg.id, skipped = p.step, "catching up");
                    p = later;
                }
                Event::Perception(_) => {}
                Event::V2v(v) => self.on_v2v(v),
                other => {
                    if let Flow::Stop(exit) = self.on_other(other)? {
                        return Ok((p, Flow::Stop(exit)));
                    }
                }
            }
        }
        Ok((p, Flow::Continue))
    }

    /// Events other than perception and V2V.
    fn on_other(&mut self, event: Event) -> Result<Flow, AgentError> {
        match event {
            Event::Control(Control::Shutdown) => Ok(Flow::Stop(Exit::Shutdown)),
            Event::Coordinator(alive) => {
                self.lost.coordinator.event(self.bus.session(), alive);
                self.check_lost()
            }
            Event::Bridge(alive) => {
                self.lost.bridge.event(self.bus.session(), alive);
                self.check_lost()
            }
            Event::PeerGone(id) => {
                self.peers.forget(&id);
                Ok(Flow::Continue)
            }
            Event::Perception(_) | Event::V2v(_) => Ok(Flow::Continue),
        }
    }

    /// Whether a vanished coordinator or bridge means the run is over ([`Vanish`]'s
    /// rules: a flap is waited out).
    fn check_lost(&mut self) -> Result<Flow, AgentError> {
        let (session, joined) = (self.bus.session(), &self.cfg.joined_through);
        if self.lost.coordinator.gone(session, joined) {
            return Ok(Flow::Stop(Exit::CoordinatorGone));
        }
        if self.lost.bridge.gone(session, joined) {
            return Err(AgentError::BridgeGone);
        }
        Ok(Flow::Continue)
    }

    fn main_loop(
        &mut self,
        first: Box<Perception>,
        backend: &mut dyn Backend,
        shutdown: &Shutdown,
    ) -> Result<Exit, AgentError> {
        let mut next = Some(first);
        loop {
            let perception = match next.take() {
                Some(p) => p,
                None => loop {
                    if shutdown.is_triggered() {
                        return Ok(Exit::Shutdown);
                    }
                    let tick = Instant::now() + Duration::from_millis(200);
                    match self.bus.inbox.recv_deadline(tick) {
                        Some(Event::Perception(p)) => break p,
                        Some(Event::V2v(v)) => self.on_v2v(v),
                        None => {
                            if let Flow::Stop(exit) = self.check_lost()? {
                                return Ok(exit);
                            }
                        }
                        Some(other) => {
                            if let Flow::Stop(exit) = self.on_other(other)? {
                                return Ok(exit);
                            }
                        }
                    }
                },
            };
            // A perception is the bridge's own word (only it may send one): the bridge
            // lives, and so does the run it steps for the coordinator, whatever their
            // tokens did.
            self.lost.bridge.heard();
            self.lost.coordinator.heard();
            let (perception, flow) = self.newest(perception)?;
            if let Flow::Stop(exit) = flow {
                return Ok(exit);
            }
            match self.step(&perception, backend, &mut next)? {
                Flow::Continue => {}
                Flow::Stop(exit) => return Ok(exit),
            }
        }
    }

    /// Waits (bounded) for the beacons of round `sent` on `p`'s roster. A perception
    /// that arrives meanwhile (the bridge gave up on us) is kept in `next`.
    fn wait_for_round(
        &mut self,
        p: &Perception,
        sent: u64,
        next: &mut Option<Box<Perception>>,
    ) -> Result<Flow, AgentError> {
        let deadline = Instant::now() + self.cfg.beacon_timeout;
        let mut roster = p.roster.clone();
        loop {
            let missing = roster
                .iter()
                .filter(|id| {
                    self.peers
                        .beacon(id)
                        .is_none_or(|b| b.episode != p.episode || b.step != sent)
                })
                .count();
            if missing == 0 {
                return Ok(Flow::Continue);
            }
            let Some(event) = self.bus.inbox.recv_deadline(deadline) else {
                self.health.beacons_missed += missing as u64;
                warn!(vehicle = %self.cfg.id, step = p.step, missing, "beacons missed");
                return Ok(Flow::Continue);
            };
            match self.while_waiting(event, next)? {
                Waited::Handled => {}
                Waited::PeerGone(id) => roster.retain(|r| *r != id),
                Waited::Stop(exit) => return Ok(Flow::Stop(exit)),
            }
        }
    }

    /// An event that came while this agent waits within a step (for beacons, for its
    /// front's target note): V2V into the tables, a perception kept in `next` (the bridge
    /// has moved on) unless it is refused, a vanished peer forgotten and handed back (each
    /// wait has its own rule for it), the rest as [`Agent::on_other`] says.
    fn while_waiting(
        &mut self,
        event: Event,
        next: &mut Option<Box<Perception>>,
    ) -> Result<Waited, AgentError> {
        match event {
            Event::V2v(v) => self.on_v2v(v),
            Event::Perception(later) if !self.consistent(&later) => {
                self.health.perceptions_refused += 1;
            }
            Event::Perception(later) => *next = Some(later),
            Event::PeerGone(id) => {
                self.peers.forget(&id);
                return Ok(Waited::PeerGone(id));
            }
            other => {
                if let Flow::Stop(exit) = self.on_other(other)? {
                    return Ok(Waited::Stop(exit));
                }
            }
        }
        Ok(Waited::Handled)
    }

    /// This CAV's target speed of step `p.step`, after its plan or its decision.
    fn send_target(
        &mut self,
        p: &Perception,
        planned: bool,
        target_speed: f64,
    ) -> Result<(), AgentError> {
        let note = TargetNote {
            episode: p.episode,
            step: p.step,
            id: self.cfg.id.clone(),
            planned,
            target_speed,
        };
        Ok(self.bus.send_v2v(p.ego.x, &V2v::Target(note))?)
    }

    /// The reference's planning order ([`crate::params::Switches::targets_in_planning_order`]),
    /// between the halves of step k: on a decision step this CAV tells its decided target
    /// speed first; then it waits (bounded) for its same-lane front's target speed of
    /// step k: after the front's plan when the front comes earlier in the convoy's order
    /// (a smaller number: the waits follow the order, so none waits in a circle), after
    /// the front's decision on a decision step when it comes later. Otherwise, and for a
    /// front whose link is down this round (dead-reckoned), the front's beacon has it
    /// already. A note that does not come counts as a beacon missed.
    fn hear_front(
        &mut self,
        p: &Perception,
        decided: &mut crate::brain::Decided,
        next: &mut Option<Box<Perception>>,
    ) -> Result<Flow, AgentError> {
        let every = u64::from(p.timing.decision_every.max(1));
        let decision_step = p.step.is_multiple_of(every);
        if decision_step {
            if let Some(v) = self.brain.target_speed() {
                self.send_target(p, false, v)?;
            }
        }
        let Some(front) = decided.front().filter(|f| !f.stale).map(|f| f.id.clone()) else {
            return Ok(Flow::Continue);
        };
        let planned = match (front.cav_number(), self.cfg.id.cav_number()) {
            (Some(f), Some(me)) => f < me,
            _ => return Ok(Flow::Continue),
        };
        if !planned && !decision_step {
            return Ok(Flow::Continue);
        }
        // On a decision step the front's note may wait for its model: until the bridge
        // moves on (a later perception) or its longest decision deadline.
        let wait = if decision_step {
            DECISION_WAIT
        } else {
            self.cfg.beacon_timeout
        };
        let deadline = Instant::now() + wait;
        loop {
            if let Some(n) = self
                .notes
                .get(&(front.clone(), planned))
                .filter(|n| (n.episode, n.step) == (p.episode, p.step))
            {
                decided.set_front_target_speed(n.target_speed);
                return Ok(Flow::Continue);
            }
            // Not in time, or a later perception came (the bridge has moved on).
            let event = match next {
                None => self.bus.inbox.recv_deadline(deadline),
                Some(_) => None,
            };
            let Some(event) = event else {
                self.health.beacons_missed += 1;
                warn!(vehicle = %self.cfg.id, step = p.step, front = %front, planned, "front's target note missed");
                return Ok(Flow::Continue);
            };
            match self.while_waiting(event, next)? {
                Waited::PeerGone(id) if id == front => return Ok(Flow::Continue),
                Waited::Handled | Waited::PeerGone(_) => {}
                Waited::Stop(exit) => return Ok(Flow::Stop(exit)),
            }
        }
    }

    /// Logs the peers that turned stale (dead-reckoned, not heard) and heard again.
    fn log_stale(&mut self, step: u64, peers: &[crate::peers::Peer]) {
        let stale: Vec<VehicleId> = peers
            .iter()
            .filter(|p| p.stale)
            .map(|p| p.id.clone())
            .collect();
        if stale != self.stale {
            let names: Vec<&str> = stale.iter().map(VehicleId::as_str).collect();
            info!(vehicle = %self.cfg.id, step, stale = ?names, "peers not heard, dead-reckoned");
            self.stale = stale;
        }
    }

    /// One step; a perception that arrives early (the bridge gave up on us) is kept in
    /// `next`.
    fn step(
        &mut self,
        p: &Perception,
        backend: &mut dyn Backend,
        next: &mut Option<Box<Perception>>,
    ) -> Result<Flow, AgentError> {
        // The run's constants come with the first perception (a mismatch with this
        // agent's own flags is a configuration error); a later perception that changes
        // them, or one of another CAV, is refused and counted, not obeyed.
        match &self.constants {
            None => {
                if let Some(ours) = self.cfg.beacon_every {
                    if ours != p.timing.beacon_every {
                        // One disagreeing perception may be a forgery: refused. Only a
                        // bridge that keeps disagreeing is a configuration error.
                        self.health.perceptions_refused += 1;
                        self.mismatched += 1;
                        if self.mismatched >= MISMATCH_LIMIT {
                            return Err(AgentError::BeaconMismatch {
                                ours,
                                bridge: p.timing.beacon_every,
                            });
                        }
                        if self.mismatched == 1 {
                            warn!(vehicle = %self.cfg.id, step = p.step, ours, theirs = p.timing.beacon_every, "perception refused: another beacon period than this agent's");
                        }
                        return Ok(Flow::Continue);
                    }
                }
                self.constants = Some((p.timing.clone(), p.road.clone()));
            }
            Some(_) if !self.consistent(p) => {
                self.health.perceptions_refused += 1;
                if self.health.perceptions_refused == 1 {
                    warn!(vehicle = %self.cfg.id, step = p.step, ego = %p.ego.id, "perception refused: it changes the run's constants or is another CAV's (logged once)");
                }
                return Ok(Flow::Continue);
            }
            Some(_) => {}
        }
        self.gate.set_window(Window {
            episode: p.episode,
            step: p.step,
            delay: u64::from(p.timing.delay),
            every: u64::from(p.timing.beacon_every.max(1)),
        });
        if self.episode != Some(p.episode) {
            self.episode = Some(p.episode);
            self.brain.reset(&p.ego);
            // The table starts afresh by itself on the first beacon of a new episode;
            // beacons of this episode may already be in it (they can overtake our
            // perception), so it is not cleared here.
        }
        // A new task holds from this step on, its beacon included (every perception
        // carries the present one).
        if let Some(a) = p
            .assignment
            .as_ref()
            .filter(|a| *a != self.brain.assignment())
        {
            info!(vehicle = %self.cfg.id, step = p.step, task = a.task.as_str(), "task assigned");
            self.brain.assign(a.clone());
        }
        self.brain.observe(p);
        let every = u64::from(p.timing.beacon_every.max(1));
        // Sent already, right after command(k − 1), unless this agent was not there then
        // (its first step, a rejoin) or the beacons come from SUMO's state.
        let sent_early = self.early_beacon == Some((p.episode, p.step));
        self.bus.follow(p.ego.x)?;
        if p.step.is_multiple_of(every) && !sent_early {
            let state = self.brain.beacon_state();
            self.bus.send_v2v(
                p.ego.x,
                &V2v::Beacon(Beacon {
                    episode: p.episode,
                    step: p.step,
                    id: self.cfg.id.clone(),
                    x: p.ego.x,
                    y: p.ego.y,
                    speed: p.ego.speed,
                    lane: p.ego.lane,
                    target_lane: state.target_lane,
                    target_speed: state.target_speed,
                    task: state.task,
                    enclosed: state.enclosed,
                }),
            )?;
        }
        if let Some(sent) = p.roster_step {
            // The round this step delivers: its held beacons pass, the others go.
            for b in self.gate.deliver(p.episode, sent, &p.roster) {
                self.peers.on_beacon(&b);
            }
            if let Flow::Stop(exit) = self.wait_for_round(p, sent, next)? {
                return Ok(Flow::Stop(exit));
            }
        }
        let max_age = (self.cfg.peer_max_age.as_secs_f64() / p.timing.dt.max(1e-6)).round() as u64;
        let peers = self
            .peers
            .peers_at(p.step, p.timing.dt, self.brain.round(), max_age);
        self.log_stale(p.step, &peers);
        let mut timed = Timed {
            inner: backend,
            elapsed: Duration::ZERO,
        };
        let in_order = self.cfg.params.switches.targets_in_planning_order;
        let mut decided = self
            .brain
            .decide(p, &peers, &mut timed, self.cfg.all_decide);
        if in_order {
            if let Flow::Stop(exit) = self.hear_front(p, &mut decided, next)? {
                return Ok(Flow::Stop(exit));
            }
        }
        let out = self.brain.plan(decided, p, &peers);
        if in_order {
            self.send_target(p, true, out.target_speed)?;
        }
        let backend_name = timed.name().to_owned();
        let log_prompts = self.cfg.log_prompts;
        let decision = out.decision.map(|(d, applied)| {
            let t = d.trace;
            DecisionRecord {
                step: p.step,
                vehicle: self.cfg.id.clone(),
                backend: backend_name,
                action: applied,
                reasoning: d.reasoning,
                latency_ms: t.took.unwrap_or(timed.elapsed).as_secs_f64() * 1000.0,
                model: t.model,
                raw_action: t.raw_action,
                source: t.source,
                fallback_reason: t.fallback_reason,
                response: t.response,
                prompt: log_prompt(log_prompts, t.prompt),
                prompt_tokens: t.prompt_tokens,
                cached_tokens: t.cached_tokens,
                completion_tokens: t.completion_tokens,
                llm_calls: t.llm_calls,
                scores: t.scores,
                scene: t.scene,
                memory: t.memory,
                shield: t.shield,
                age_steps: t.age_steps,
                rules_action: t.rules_action,
                calibrated: t.calibrated,
            }
        });
        self.health.malformed = self.bus.malformed.counts();
        self.health.beacons_discarded = self.gate.discarded();
        self.health.beacons_out_of_window = self.gate.out_of_window();
        self.health.samples = self.bus.samples().saturating_sub(self.samples_before);
        self.health.decision_overruns = timed.overruns();
        self.bus.send_command(&Command {
            episode: p.episode,
            step: p.step,
            id: self.cfg.id.clone(),
            x: out.plan.x,
            y: out.plan.y,
            heading: out.plan.heading,
            lane: out.plan.lane,
            planned_speed: out.plan.planned_speed,
            target_lane: out.target_lane,
            target_speed: out.target_speed,
            neighbours: out.neighbours,
            position_error: out.position_error,
            decision,
            health: self.health,
        })?;
        // The two-hop step: this CAV's pose after step k is the one just commanded (the
        // bridge places it there), so beacon(k + 1) goes now and travels while SUMO
        // steps, instead of after perception(k + 1).
        let next = p.step + 1;
        if self.cfg.beacon_from == BeaconFrom::Plan && next.is_multiple_of(every) {
            self.bus.send_v2v(
                out.plan.x,
                &V2v::Beacon(Beacon {
                    episode: p.episode,
                    step: next,
                    id: self.cfg.id.clone(),
                    x: out.plan.x,
                    y: out.plan.y,
                    speed: out.plan.planned_speed,
                    lane: p.road.lane_at(out.plan.y),
                    target_lane: out.target_lane,
                    target_speed: out.target_speed,
                    task: self.brain.task(),
                    enclosed: out.enclosed,
                }),
            )?;
            self.early_beacon = Some((p.episode, next));
        }
        Ok(Flow::Continue)
    }
}
