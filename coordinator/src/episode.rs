//! `convoy run`: one episode over a fleet of processes, to its verdict. A local fleet
//! is started here: the coordinator listens on a loopback Zenoh endpoint and starts the
//! memory (when the run uses it), the bridge and one agent per CAV connected to it. A
//! deployed fleet (the compose fleet) is started elsewhere: the coordinator connects to
//! its bus and waits for it. Either way it shows a live progress line, records every
//! step report, and ends with a verdict whatever happens to the processes.

use crate::fleet::{self, Fleet};
use crate::memory::{self, MemoryPlan};
use crate::results::{Recorder, RunMeta, Summary, WritebackSummary};
use crate::status::StatusLine;
use anyhow::{Context, Result};
use convoy_config::{GraphTerm, PlannerSwitch, Profile};
use convoy_memory_client::MemoryClient;
use convoy_node::pki::{self, RunCa};
use convoy_node::vanish::Vanish;
use convoy_node::{bus, BusConfig, Inbox, Malformed, Shutdown};
use convoy_proto::{caps, encode, keys, Control, RunId, StepReport, Verdict};
use convoy_scenario::Scenario;
use convoy_sumo_bridge::locate::SumoBinaries;
use convoy_sumo_bridge::tasks::task_vehicle;
use std::os::unix::fs::DirBuilderExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use zenoh::{sample::SampleKind, Wait};

/// Where an episode's processes come from.
#[derive(Debug, Clone)]
pub enum FleetMode {
    /// Children of this process on loopback; every one of them (and the coordinator's
    /// own session) gets the Zenoh configuration file, if one is given, under the
    /// endpoints.
    Local {
        zenoh_config: Option<PathBuf>,
        topology: Topology,
        /// Every process's link lease, ms (`--lease-ms`; by default
        /// [`bus::lease_for`] the run's CAVs).
        lease_ms: u64,
    },
    /// Started elsewhere (the compose fleet), on this bus: nothing is started here.
    Deployed { bus: BusConfig },
}

/// How a local fleet's processes reach each other (`--topology`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Topology {
    /// Peers: the coordinator listens, everyone connects to it, and gossip meshes the
    /// peers, so that V2V goes agent to agent (N² links).
    #[default]
    Mesh,
    /// Clients of one Zenoh router (a `convoy router` child): N links, every message
    /// through the router, batched per link.
    Router,
}

/// The options of one episode.
#[derive(Debug, Clone)]
pub struct EpisodeOptions {
    pub scenario: Scenario,
    pub backend: String,
    /// The reasoning flags every agent gets (`ReasoningArgs::to_args`).
    pub agent_args: Vec<String>,
    pub out: PathBuf,
    pub run_id: RunId,
    pub step_deadline: f64,
    pub decision_deadline: f64,
    pub ready_timeout: f64,
    pub all_decide: bool,
    /// Draw `plots/road.gif` and the road stills after the run.
    pub animate: bool,
    /// How long agents dead-reckon a peer they no longer hear, seconds.
    pub peer_max_age: f64,
    /// What the agents' beacons say (`--beacon-from`).
    pub beacon_from: convoy_config::v2v::BeaconFrom,
    /// The safety additions beyond the paper (`--shield`); off reproduces the paper.
    pub shield: bool,
    /// How the agents' graph term combines the neighbour errors (`--graph-term`).
    pub graph_term: GraphTerm,
    /// Ours or the authors' behaviour (`--profile`): the agents' planner switches (the
    /// scenario's preset is already in `scenario`).
    pub profile: Profile,
    /// Planner switches kept as ours under the reference profile (`--ours`).
    pub ours: Vec<PlannerSwitch>,
    /// `--realtime`: the bridge paces steps to FACTOR × real time and the agents' models
    /// answer beside the planning; `None`: lockstep.
    pub realtime: Option<f64>,
    pub sumo: Option<PathBuf>,
    /// Show the live progress line.
    pub progress: bool,
    /// The run's shared memory; `None`: no memory service.
    pub memory: Option<MemoryPlan>,
    /// The agents ask the memory for few-shot examples.
    pub retrieves: bool,
    /// The episode's number, recorded in the experiences it writes back.
    pub episode: u32,
    pub fleet: FleetMode,
    /// Every link of a local fleet is mutual TLS with a CA and certificates made for the
    /// run ([`convoy_node::pki`]) and Zenoh's access control per certificate
    /// ([`convoy_node::acl`]): the default. Without (`--insecure`, `--zenoh-config`,
    /// a deployed fleet) plain TCP, open to anyone who reaches its port.
    pub secure: bool,
    /// `--sign-beacons` (a secure run only): every agent signs its beacons with a key
    /// of its own and checks every beacon it hears ([`convoy_node::sign`]).
    pub sign_beacons: bool,
}

impl EpisodeOptions {
    /// A local episode of `scenario` with the default deadlines, no memory and no
    /// progress line (seeding, benchmarks).
    pub fn local(scenario: Scenario, backend: &str, agent_args: Vec<String>, out: PathBuf) -> Self {
        let lease_ms = bus::lease_for(scenario.convoy.total());
        Self {
            scenario,
            backend: backend.to_owned(),
            agent_args,
            out,
            run_id: crate::new_run_id(),
            step_deadline: 2.0,
            decision_deadline: 120.0,
            ready_timeout: 60.0,
            all_decide: false,
            animate: false,
            peer_max_age: 0.5,
            beacon_from: convoy_config::v2v::BeaconFrom::Plan,
            shield: true,
            graph_term: Profile::Default.graph_term(),
            profile: Profile::Default,
            ours: Vec::new(),
            realtime: None,
            sumo: None,
            progress: false,
            memory: None,
            retrieves: false,
            episode: 0,
            fleet: FleetMode::Local {
                zenoh_config: None,
                topology: Topology::Mesh,
                lease_ms,
            },
            secure: true,
            sign_beacons: false,
        }
    }

    /// The bridge's flags besides run, bus, scenario, work folder and SUMO binary: the
    /// same for a local and a deployed bridge.
    pub fn bridge_args(&self) -> Vec<String> {
        let mut args = vec![
            "--step-deadline".to_owned(),
            self.step_deadline.to_string(),
            "--decision-deadline".to_owned(),
            self.decision_deadline.to_string(),
            "--ready-timeout".to_owned(),
            self.ready_timeout.to_string(),
        ];
        if let Some(factor) = self.realtime {
            args.extend(["--realtime".to_owned(), factor.to_string()]);
        }
        args
    }

    /// Every agent's flags besides run, bus and id: the same for a local agent and a
    /// replica of the compose fleet.
    pub fn agent_args(&self) -> Vec<String> {
        let mut args = vec![
            "--beacon-every".to_owned(),
            self.scenario.run.beacon_every.to_string(),
            "--fleet-timeout".to_owned(),
            self.ready_timeout.to_string(),
            "--shield".to_owned(),
            if self.shield { "on" } else { "off" }.to_owned(),
            "--graph-term".to_owned(),
            self.graph_term.as_str().to_owned(),
            "--profile".to_owned(),
            self.profile.as_str().to_owned(),
            "--peer-max-age".to_owned(),
            self.peer_max_age.to_string(),
            "--beacon-from".to_owned(),
            self.beacon_from.as_str().to_owned(),
        ];
        args.extend(PlannerSwitch::to_args(&self.ours));
        if self.all_decide {
            args.push("--all-decide".to_owned());
        }
        if self.realtime.is_some() {
            args.push("--realtime".to_owned());
        }
        if self.sign_beacons {
            args.push("--sign-beacons".to_owned());
        }
        args.extend(self.agent_args.iter().cloned());
        args
    }
}

/// What an episode produced.
#[derive(Debug, Clone)]
pub struct EpisodeOutcome {
    pub summary: Summary,
    pub verdict: Verdict,
    pub dir: PathBuf,
    /// The plots written (none if drawing failed: a warning says why).
    pub plots: Vec<PathBuf>,
}

/// What reaches the coordinator's loop.
enum Event {
    Report(Box<StepReport>),
    /// The bridge's liveliness token appeared (`true`) or went away.
    Bridge(bool),
}

/// The coordinator's bus: its session and what it listens to.
struct CoordinatorBus {
    session: zenoh::Session,
    inbox: Inbox<Event>,
    malformed: Malformed,
    /// Where a local fleet joins the bus.
    join: Option<Joining>,
    control: zenoh::pubsub::Publisher<'static>,
    /// Where this session joined the bus (a router's endpoint; none as the mesh's hub).
    joined_through: Vec<std::net::SocketAddr>,
    /// How long the bridge's token may stay away while nothing of the bridge's is heard.
    flap_grace: Duration,
    _token: zenoh::liveliness::LivelinessToken,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

/// Where a local fleet's processes join the run's bus: the coordinator's endpoint and,
/// on a secure bus, the run's certificate folder.
struct Joining {
    endpoint: String,
    tls_dir: Option<PathBuf>,
}

fn zerr(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

impl CoordinatorBus {
    /// Opens the session (listening on a free loopback port for a local fleet), declares
    /// the coordinator's token and the control publisher, and watches the bridge. The
    /// reports are subscribed to by [`CoordinatorBus::subscribe_reports`]: the bridge
    /// starts step 0 only once they are.
    fn open(opts: &EpisodeOptions, ca: Option<&RunCa>, infra: &mut Fleet) -> Result<Self> {
        let (config, join) = match &opts.fleet {
            FleetMode::Local {
                zenoh_config,
                topology,
                lease_ms,
            } => {
                let port = bus::free_port().context("no free port for Zenoh")?;
                let scheme = if ca.is_some() { "tls" } else { "tcp" };
                let endpoint = format!("{scheme}/127.0.0.1:{port}");
                let tls = ca
                    .map(|ca| bus::identity(ca.dir(), COORDINATOR))
                    .transpose()?;
                let config = match topology {
                    Topology::Mesh => BusConfig {
                        mode: Some("peer".to_owned()),
                        listen: vec![endpoint.clone()],
                        connect: Vec::new(),
                        zenoh_config: zenoh_config.clone(),
                        tls,
                        lease_ms: Some(*lease_ms),
                    },
                    Topology::Router => {
                        let mut args = vec![
                            "router".to_owned(),
                            "--listen".to_owned(),
                            endpoint.clone(),
                            "--lease-ms".to_owned(),
                            lease_ms.to_string(),
                        ];
                        if let Some(file) = zenoh_config {
                            args.extend(["--zenoh-config".to_owned(), file.display().to_string()]);
                        }
                        if let Some(ca) = ca {
                            let share = share_of(ca.dir(), "router");
                            args.extend(["--tls-dir".to_owned(), share.display().to_string()]);
                        }
                        let exe = std::env::current_exe()
                            .context("cannot find the running executable")?;
                        infra.spawn("router", &exe, &args, &opts.out.join("logs"))?;
                        BusConfig {
                            mode: Some("client".to_owned()),
                            listen: Vec::new(),
                            connect: vec![endpoint.clone()],
                            zenoh_config: zenoh_config.clone(),
                            tls,
                            lease_ms: Some(*lease_ms),
                        }
                    }
                };
                let tls_dir = ca.map(|ca| ca.dir().to_path_buf());
                (config, Some(Joining { endpoint, tls_dir }))
            }
            FleetMode::Deployed { bus } => (bus.clone(), None),
        };
        let session = open_retrying(&config, Duration::from_secs(10))?;
        let run = &opts.run_id;
        let token = session
            .liveliness()
            .declare_token(keys::coordinator_alive(run))
            .wait()
            .map_err(zerr)?;
        let inbox: Inbox<Event> = Inbox::new();
        let tx = inbox.sender();
        let bridge = session
            .liveliness()
            .declare_subscriber(keys::bridge_alive(run))
            .history(true)
            .callback(move |s| {
                let _ = tx.send(Event::Bridge(s.kind() == SampleKind::Put));
            })
            .wait()
            .map_err(zerr)?;
        let control = bus::step_publisher(&session, keys::control(run))?;
        Ok(Self {
            session,
            inbox,
            malformed: Malformed::default(),
            join,
            control,
            joined_through: convoy_node::vanish::joined_through(&config.connect),
            flap_grace: convoy_node::vanish::flap_grace(config.lease_ms),
            _token: token,
            _subscribers: vec![bridge],
        })
    }

    fn subscribe_reports(&mut self, run: &RunId) -> Result<()> {
        let tx = self.inbox.sender();
        let counters = convoy_node::subscribe::Counters {
            malformed: self.malformed.clone(),
            samples: None,
        };
        let reports = convoy_node::subscribe::subscribe(
            &self.session,
            keys::report(run),
            caps::REPORT,
            &counters,
            move |_, r: StepReport| {
                let _ = tx.send(Event::Report(Box::new(r)));
                Ok(())
            },
        )?;
        self._subscribers.push(reports);
        Ok(())
    }
}

/// Opens a session, retrying while its router starts (a client's first connection
/// fails at once without one).
fn open_retrying(config: &BusConfig, within: Duration) -> Result<zenoh::Session> {
    let deadline = Instant::now() + within;
    // Quietly first: Zenoh logs every refused connection.
    let addr = config.connect.first().and_then(|e| bus::socket_addr(e));
    if let (Some(addr), Some("client")) = (addr, config.mode.as_deref()) {
        while std::net::TcpStream::connect_timeout(&addr, Duration::from_millis(100)).is_err()
            && Instant::now() < deadline
        {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    loop {
        match config.open() {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() >= deadline || config.mode.as_deref() != Some("client") => {
                return Err(e.into())
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// Runs one episode to its verdict.
pub fn run_episode(opts: &EpisodeOptions, shutdown: &Shutdown) -> Result<EpisodeOutcome> {
    let started = Instant::now();
    let opts = &EpisodeOptions {
        out: std::path::absolute(&opts.out)
            .with_context(|| format!("bad results folder {}", opts.out.display()))?,
        ..opts.clone()
    };
    let sc = &opts.scenario;
    let local = matches!(opts.fleet, FleetMode::Local { .. });
    // A local bridge needs SUMO here: refuse before anything starts.
    let sumo = if local {
        Some(SumoBinaries::locate(opts.sumo.as_deref())?)
    } else {
        None
    };
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create the results folder {}", opts.out.display()))?;
    let scenario_path = opts.out.join("scenario.toml");
    std::fs::write(&scenario_path, sc.to_toml())
        .with_context(|| format!("cannot write {}", scenario_path.display()))?;
    let mut recorder = Recorder::create(
        &opts.out,
        memory::SceneWriter::of(
            opts.memory
                .as_ref()
                .map_or(convoy_proto::SceneFormat::Ours, |p| p.format),
            sc,
        ),
    )?;
    // The router of a router topology: started first, stopped last.
    let mut infra = Fleet::default();
    // The run's CA and every process's certificate, before anything connects; the
    // folder goes when `ca` drops, at the end of the run (a child started later by
    // hand must join while the run lasts).
    let ca = match (&opts.fleet, opts.secure) {
        (FleetMode::Local { topology, .. }, true) => Some(run_ca(opts, *topology)?),
        _ => None,
    };
    let mut bus = CoordinatorBus::open(opts, ca.as_ref(), &mut infra)?;
    let security = match &opts.fleet {
        FleetMode::Local { .. } if ca.is_some() => "mtls",
        FleetMode::Deployed { bus } if bus.tls.is_some() => "mtls",
        _ => "insecure",
    };
    let run = &opts.run_id;
    if let Some(join) = &bus.join {
        // Where to attach tools (or a hand-started agent) to this run's bus, and on a
        // secure bus the folder of its certificates (`--tls-dir`; its path, never a
        // key). A deployed fleet's command writes its own (the endpoint as seen from
        // outside).
        let bus_path = opts.out.join("bus.json");
        let mut about = serde_json::json!({ "run": run.as_str(), "endpoint": join.endpoint });
        if let Some(dir) = &join.tls_dir {
            about["tls_dir"] = dir.display().to_string().into();
        }
        std::fs::write(&bus_path, about.to_string() + "\n")
            .with_context(|| format!("cannot write {}", bus_path.display()))?;
    }

    let mut fleet = Fleet::default();
    let mut memory_fleet = Fleet::default();
    // The memory first, so that the first decision already finds it: what a run
    // retrieves depends only on the memory's contents at its start.
    let memory_client = match &opts.memory {
        None => None,
        Some(plan) => {
            if let Some(join) = &bus.join {
                spawn_memory(plan, opts, join, &mut memory_fleet)?;
            }
            Some(wait_for_memory(
                plan,
                &bus.session,
                run,
                &mut memory_fleet,
                opts.ready_timeout,
            )?)
        }
    };
    bus.subscribe_reports(run)?;
    if let (Some(join), Some(sumo)) = (&bus.join, &sumo) {
        spawn_local(opts, join, &scenario_path, sumo, &mut fleet)?;
    }
    let watched = watch(
        opts,
        &bus,
        &mut recorder,
        &mut fleet,
        &mut memory_fleet,
        shutdown,
    )?;
    let _ = bus::put(&bus.control, encode(&Control::Shutdown));
    let mut failures = watched.failures;
    fleet.stop(Duration::from_secs(5));
    for (name, status, last) in fleet.reap() {
        if !status.success() {
            failures.push(format!("{name} exited ({status}): {last}"));
        }
    }
    let verdict = watched.verdict;
    let interrupted = shutdown.is_triggered();
    let writeback = match (&opts.memory, &memory_client) {
        (Some(plan), Some(client)) if !interrupted => Some(write_back(
            plan,
            client,
            recorder.take_candidates(),
            &verdict,
            run.as_str(),
            opts.episode,
            &opts.out,
        )),
        (Some(plan), Some(_)) => Some(WritebackSummary {
            policy: plan.writeback.as_str().to_owned(),
            error: Some("interrupted: nothing written back".to_owned()),
            ..WritebackSummary::default()
        }),
        _ => None,
    };
    for (name, status, last) in memory_fleet.reap() {
        failures.push(format!("{name} exited ({status}): {last}"));
    }
    memory_fleet.terminate(Duration::from_secs(3));
    let meta = RunMeta {
        task: sc.task.kind.as_str().to_owned(),
        task_vehicle: task_vehicle(sc, sc.run.seed).map(|v| v.to_string()),
        seed: sc.run.seed,
        env_vehicles: sc.traffic.env_vehicles,
        cavs: sc.convoy.total(),
        backend: opts.backend.clone(),
        beacon_every: sc.run.beacon_every,
        shield: opts.shield,
        graph_term: opts.graph_term.as_str().to_owned(),
        profile: opts.profile.as_str().to_owned(),
        switches: opts
            .profile
            .switches_with(&opts.ours)
            .names()
            .into_iter()
            .map(str::to_owned)
            .chain(sc.preset_differences())
            .collect(),
        channel: serde_json::to_value(&sc.channel).unwrap_or_default(),
        realtime: opts.realtime,
        security: security.to_owned(),
        signed_beacons: opts.sign_beacons && security == "mtls",
    };
    recorder.count_malformed(bus.malformed.counts());
    let summary = recorder.finish(
        &meta,
        &verdict,
        sc.run.dt,
        started.elapsed().as_secs_f64(),
        watched.loop_time_s,
        failures,
        writeback,
    )?;
    let _ = bus.session.close().wait();
    infra.terminate(Duration::from_secs(3));
    // The plots are a view of steps.csv: a failure is reported, the results stand.
    let info = plot_info(sc, &summary);
    let mut plots = match crate::plots::run_plots(&opts.out, &info) {
        Ok(files) => files,
        Err(e) => {
            tracing::warn!(error = %format!("{e:#}"), "cannot draw the plots");
            Vec::new()
        }
    };
    if opts.animate {
        match crate::animation::animate(&opts.out, &info) {
            Ok(files) => plots.extend(files),
            Err(e) => tracing::warn!(error = %format!("{e:#}"), "cannot draw the road"),
        }
    }
    Ok(EpisodeOutcome {
        summary,
        verdict,
        dir: opts.out.clone(),
        plots,
    })
}

/// Starts the bridge and one agent per CAV, joining the bus at `join`.
fn spawn_local(
    opts: &EpisodeOptions,
    join: &Joining,
    scenario: &Path,
    sumo: &SumoBinaries,
    fleet: &mut Fleet,
) -> Result<()> {
    let bins = fleet::bin_dir()?;
    let logs = opts.out.join("logs");
    let mut bridge_args = common_args(opts, join, Some("bridge"));
    bridge_args.extend([
        "--scenario".to_owned(),
        scenario.display().to_string(),
        "--work-dir".to_owned(),
        opts.out.join("sumo").display().to_string(),
        "--sumo".to_owned(),
        sumo.sumo.display().to_string(),
    ]);
    bridge_args.extend(opts.bridge_args());
    fleet.spawn("bridge", &bins.join("convoy-bridge"), &bridge_args, &logs)?;
    // Every agent's flags but its id, for one started again by hand:
    // `CONVOY_ARGS="$(cat DIR/agent-args.json)" convoy-agent --id veh3`.
    let mut shared = common_args(opts, join, None);
    shared.extend(opts.agent_args());
    let file = opts.out.join("agent-args.json");
    std::fs::write(&file, convoy_node::args::to_env(&shared) + "\n")
        .with_context(|| format!("cannot write {}", file.display()))?;
    for id in opts.scenario.convoy.ids() {
        let mut args = common_args(opts, join, Some(id.as_str()));
        args.extend(["--id".to_owned(), id.to_string()]);
        args.extend(opts.agent_args());
        fleet.spawn(id.as_str(), &bins.join("convoy-agent"), &args, &logs)?;
    }
    Ok(())
}

/// The certificate of the coordinator's own session.
const COORDINATOR: &str = "coordinator";

/// Makes the run's CA in a private folder of its own and issues the certificate of
/// every process a local fleet of `opts` starts, each named as the process names itself.
fn run_ca(opts: &EpisodeOptions, topology: Topology) -> Result<RunCa> {
    let ca = RunCa::create(&pki::run_dir(opts.run_id.as_str()), opts.run_id.as_str())?;
    let mut names = vec![COORDINATOR, "bridge"];
    if opts.memory.is_some() {
        names.push("memory");
    }
    if topology == Topology::Router {
        names.push("router");
    }
    let ids = opts.scenario.convoy.ids();
    for name in names
        .iter()
        .copied()
        .chain(ids.iter().map(|id| id.as_str()))
    {
        ca.issue(name)?;
    }
    ca.write_policy(&convoy_node::acl::policy(&opts.run_id, &ids))?;
    if opts.sign_beacons {
        convoy_node::sign::generate(ca.dir(), &ids)?;
    }
    // Each child process gets a share of its own: the public files and its own keys,
    // none of the others' ([`share_of`]).
    let shares = ca.dir().join(SHARES);
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&shares)
        .with_context(|| format!("cannot create {}", shares.display()))?;
    for name in names
        .iter()
        .copied()
        .chain(ids.iter().map(|id| id.as_str()))
    {
        if name != COORDINATOR {
            ca.export(&[name], &shares.join(name))?;
        }
    }
    Ok(ca)
}

/// The subfolder of a local run's certificate folder with one share per child process.
const SHARES: &str = "by-process";

/// Process `name`'s own certificate folder in the run's folder `dir` (made by
/// [`run_ca`]).
fn share_of(dir: &Path, name: &str) -> PathBuf {
    dir.join(SHARES).join(name)
}

/// `--run`, the bus (`--connect` to the coordinator, the configuration file and the
/// certificate folder if any: process `name`'s own share, or with `None` the run's
/// whole folder, for a process started by hand with `--tls-name`).
fn common_args(opts: &EpisodeOptions, join: &Joining, name: Option<&str>) -> Vec<String> {
    let mut common = vec![
        "--run".to_owned(),
        opts.run_id.to_string(),
        "--connect".to_owned(),
        join.endpoint.clone(),
    ];
    if let Some(dir) = &join.tls_dir {
        let dir = match name {
            Some(name) => share_of(dir, name),
            None => dir.clone(),
        };
        common.extend(["--tls-dir".to_owned(), dir.display().to_string()]);
    }
    if let FleetMode::Local {
        zenoh_config,
        topology,
        lease_ms,
    } = &opts.fleet
    {
        common.extend(["--lease-ms".to_owned(), lease_ms.to_string()]);
        if let Some(file) = zenoh_config {
            common.extend(["--zenoh-config".to_owned(), file.display().to_string()]);
        }
        if *topology == Topology::Router {
            common.extend(["--mode".to_owned(), "client".to_owned()]);
        }
    }
    common
}

/// How the watch of an episode ended.
struct Watched {
    verdict: Verdict,
    failures: Vec<String>,
    /// From the first report to the last.
    loop_time_s: f64,
}

/// Records the reports until the verdict, an interruption, or the bridge's end.
fn watch(
    opts: &EpisodeOptions,
    bus: &CoordinatorBus,
    recorder: &mut Recorder,
    fleet: &mut Fleet,
    memory_fleet: &mut Fleet,
    shutdown: &Shutdown,
) -> Result<Watched> {
    let mut progress = Progress::new(opts.progress);
    let mut failures: Vec<String> = Vec::new();
    let mut first_report: Option<Instant> = None;
    let mut last_report = Instant::now();
    // A deployed bridge that never shows up is waited for as long as agents are.
    let bridge_deadline = Instant::now() + Duration::from_secs_f64(opts.ready_timeout + 30.0);
    let mut bridge_seen = false;
    // The bridge's token, watched: a link that flapped (its or ours) is waited out, and
    // a report is the bridge itself.
    let mut bridge = Vanish::new("bridge", keys::bridge_alive(&opts.run_id), bus.flap_grace);
    let verdict = loop {
        if shutdown.is_triggered() {
            break Verdict::Aborted {
                reason: "interrupted".to_owned(),
            };
        }
        let mut ended = None;
        let mut bridge_gone = None;
        let tick = Instant::now() + Duration::from_millis(100);
        while let Some(event) = bus.inbox.recv_deadline(tick) {
            match event {
                Event::Report(report) => {
                    bridge.heard();
                    first_report.get_or_insert_with(Instant::now);
                    last_report = Instant::now();
                    recorder.record(&report)?;
                    progress.update(&report, recorder.mean_speed());
                    if let Some(v) = report.verdict {
                        ended = Some(v);
                        break;
                    }
                }
                Event::Bridge(alive) => {
                    bridge_seen |= alive;
                    bridge.event(&bus.session, alive);
                }
            }
        }
        if bridge.gone(&bus.session, &bus.joined_through) {
            bridge_gone = Some("the bridge's liveliness token went away".to_owned());
        }
        if let Some(v) = ended {
            break v;
        }
        for (name, status, last) in memory_fleet.reap() {
            let line = format!("{name} exited ({status}): {last}");
            progress.message(&format!("warning: {line} (decisions go zero-shot)"));
            failures.push(line);
        }
        for (name, status, last) in fleet.reap() {
            let line = format!("{name} exited ({status}): {last}");
            progress.message(&format!("warning: {line}"));
            if name == "bridge" {
                bridge_gone = Some(line.clone());
            }
            failures.push(line);
        }
        if !bridge_seen && first_report.is_none() && Instant::now() >= bridge_deadline {
            bridge_gone = Some(format!(
                "no bridge appeared on the bus within {:.0} s",
                opts.ready_timeout + 30.0
            ));
        }
        if let Some(line) = bridge_gone {
            if let Some(v) = drain(bus, recorder)? {
                break v;
            }
            break Verdict::Aborted {
                reason: format!("the bridge died: {line}"),
            };
        }
    };
    progress.finish();
    Ok(Watched {
        verdict,
        failures,
        loop_time_s: first_report.map_or(0.0, |t| (last_report - t).as_secs_f64()),
    })
}

/// Reports already sent may still be in flight when the bridge is gone: takes them, and
/// the verdict if one is among them.
fn drain(bus: &CoordinatorBus, recorder: &mut Recorder) -> Result<Option<Verdict>> {
    while let Some(event) = bus
        .inbox
        .recv_deadline(Instant::now() + Duration::from_millis(200))
    {
        if let Event::Report(report) = event {
            recorder.record(&report)?;
            if let Some(v) = report.verdict {
                return Ok(Some(v));
            }
        }
    }
    Ok(None)
}

/// What `convoy run` (and `convoy fleet up`) prints of an episode: the verdict, the
/// figures, where the results and plots went.
pub fn outcome_text(opts: &EpisodeOptions, outcome: &EpisodeOutcome) -> String {
    use std::fmt::Write as _;
    let s = &outcome.summary;
    let mut t = String::new();
    let verdict = match &outcome.verdict {
        Verdict::Success => "success".to_owned(),
        Verdict::Collision { step, vehicles } => format!(
            "collision at step {step}: {}",
            vehicles
                .iter()
                .map(|v| v.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        Verdict::Timeout { reason } => format!("timeout: {reason}"),
        Verdict::Aborted { reason } => format!("aborted: {reason}"),
    };
    let _ = writeln!(
        t,
        "verdict: {verdict}{}",
        if s.degraded { " (degraded)" } else { "" }
    );
    let _ = writeln!(
        t,
        "steps {}  sim {:.2} s  wall {:.2} s  mean convoy speed {:.2} m/s  mean position error {:.3} m",
        s.steps, s.sim_time_s, s.wall_time_s, s.mean_speed_mps, s.mean_position_error_m
    );
    if s.missed_commands > 0 {
        let by: Vec<String> = s
            .missed_commands_by_vehicle
            .iter()
            .map(|(v, n)| format!("{v} {n}"))
            .collect();
        let _ = writeln!(
            t,
            "missed commands: {} ({})",
            s.missed_commands,
            by.join(", ")
        );
    }
    if opts.retrieves {
        let _ = writeln!(
            t,
            "memory: {} decisions answered by the memory, {} zero-shot (memory away)",
            s.memory_hits, s.memory_misses
        );
    }
    if let Some(w) = &s.memory_writeback {
        let _ = match &w.error {
            Some(e) => writeln!(t, "memory write-back ({}): failed: {e}", w.policy),
            None => writeln!(
                t,
                "memory write-back ({}): {} added, {} replaced, {} refused",
                w.policy, w.added, w.replaced, w.rejected
            ),
        };
    }
    if let Some(c) = s.completion_step {
        let _ = writeln!(
            t,
            "{} criterion held at step {c} ({:.2} s)",
            s.task,
            c as f64 * opts.scenario.run.dt
        );
    }
    let _ = writeln!(t, "results: {}", outcome.dir.display());
    if !outcome.plots.is_empty() {
        let _ = writeln!(t, "plots: {}", outcome.dir.join("plots").display());
    }
    t
}

/// What the plots of a run say about it.
pub fn plot_info(sc: &Scenario, s: &Summary) -> crate::plots::RunInfo {
    crate::plots::RunInfo {
        title: format!(
            "{}, seed {}, {} env. vehicles, {}",
            s.task, s.seed, s.env_vehicles, s.backend
        ),
        dt: sc.run.dt,
        lanes: sc.road.lanes,
        task_vehicle: s.task_vehicle.clone(),
        completion_step: s.completion_step,
        lane_width: sc.road.lane_width,
        lane0_y: sc.road.info().lane0_y,
        cav_length: sc.convoy.length,
        cav_width: sc.convoy.width,
    }
}

/// Starts the run's memory service, joining the bus at `join`.
fn spawn_memory(
    plan: &MemoryPlan,
    opts: &EpisodeOptions,
    join: &Joining,
    memory_fleet: &mut Fleet,
) -> Result<()> {
    if let Some(dir) = plan.store.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut args = common_args(opts, join, Some("memory"));
    args.extend([
        "--store".to_owned(),
        std::path::absolute(&plan.store)?.display().to_string(),
        "--scene-format".to_owned(),
        convoy_memory_client::scene_format_flag(plan.format).to_owned(),
        "--follow-coordinator".to_owned(),
    ]);
    args.extend(plan.embedder_args.iter().cloned());
    let bins = fleet::bin_dir()?;
    memory_fleet.spawn(
        "memory",
        &bins.join("convoy-memory"),
        &args,
        &opts.out.join("logs"),
    )
}

/// Waits until the run's memory service answers.
fn wait_for_memory(
    plan: &MemoryPlan,
    session: &zenoh::Session,
    run: &RunId,
    memory_fleet: &mut Fleet,
    ready_timeout: f64,
) -> Result<MemoryClient> {
    let client = MemoryClient::new(session.clone(), run.clone(), Duration::from_secs(5));
    let deadline = Instant::now() + Duration::from_secs_f64(ready_timeout);
    loop {
        if let Some((_, status, last)) = memory_fleet.reap().pop() {
            anyhow::bail!("the memory service exited ({status}): {last}");
        }
        match client.count() {
            Ok(c) => {
                tracing::info!(
                    store = %plan.store.display(),
                    embedder = %c.embedder,
                    experiences = c.total(),
                    "memory ready"
                );
                return Ok(client);
            }
            Err(e) if Instant::now() >= deadline => {
                anyhow::bail!("the memory service did not answer within {ready_timeout} s: {e}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

/// Applies the write-back policy to the episode's decisions. The chosen experiences
/// are first written to `writeback.jsonl` in the results folder (after a header naming
/// their scene format), so that a memory that is away (or refuses) loses nothing:
/// `convoy memory import` takes that file, into a store of that format.
fn write_back(
    plan: &MemoryPlan,
    client: &MemoryClient,
    candidates: Vec<memory::Candidate>,
    verdict: &Verdict,
    run: &str,
    episode: u32,
    dir: &std::path::Path,
) -> WritebackSummary {
    let chosen = memory::select(
        candidates,
        plan.writeback,
        plan.every,
        // Our scene text's store keeps every manoeuvre; the reference's every fifth only.
        plan.format == convoy_proto::SceneFormat::Ours,
        verdict,
        run,
        episode,
    );
    let mut summary = WritebackSummary {
        policy: plan.writeback.as_str().to_owned(),
        offered: chosen.len() as u64,
        ..WritebackSummary::default()
    };
    if chosen.is_empty() {
        return summary;
    }
    let file = dir.join("writeback.jsonl");
    // The header names the scene format, so that an import puts the lines into a store
    // of that format only.
    let header = convoy_proto::MemoryFileHeader::writeback(plan.format);
    let lines: String = std::iter::once(serde_json::to_string(&header).ok())
        .chain(chosen.iter().map(|e| serde_json::to_string(e).ok()))
        .flatten()
        .map(|l| l + "\n")
        .collect();
    if let Err(e) = std::fs::write(&file, lines) {
        tracing::warn!(file = %file.display(), error = %e, "cannot keep the write-back's experiences");
    }
    let (r, error) = memory::write_back(client, plan.format, chosen);
    summary.added = u64::from(r.added);
    summary.replaced = u64::from(r.replaced);
    summary.rejected = r.rejected.len() as u64;
    for (i, why) in r.rejected.iter().take(5) {
        tracing::warn!(index = i, %why, "the memory refused an experience");
    }
    if let Some(e) = error {
        tracing::error!(error = %e, file = %file.display(), "write-back failed: the experiences are in the file");
        summary.error = Some(format!("{e} (the experiences are in {})", file.display()));
    }
    summary
}

/// The live progress line on standard error.
pub(crate) struct Progress {
    line: StatusLine,
    started: Instant,
}

impl Progress {
    pub(crate) fn new(enabled: bool) -> Self {
        Self {
            line: StatusLine::new(enabled, Duration::from_millis(200), Duration::from_secs(5)),
            started: Instant::now(),
        }
    }

    pub(crate) fn update(&mut self, r: &StepReport, mean_speed: f64) {
        if !self.line.due() {
            return;
        }
        let lead = r.rows.iter().map(|row| row.x).fold(f64::NAN, f64::max);
        let rate = (r.step + 1) as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        self.line.draw(&format!(
            "step {:>6}  t {:>6.2} s  lead x {:>6.1} m  mean speed {:>5.2} m/s  {:>6.0} steps/s",
            r.step, r.time_s, lead, mean_speed, rate
        ));
    }

    pub(crate) fn message(&mut self, text: &str) {
        self.line.message(text);
    }

    pub(crate) fn finish(&mut self) {
        self.line.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args_of(convoys: u32) -> Vec<String> {
        let mut sc = Scenario::default();
        sc.convoy.convoys = convoys;
        let opts = EpisodeOptions::local(sc, "rules", Vec::new(), PathBuf::from("out"));
        let join = Joining {
            endpoint: "tcp/127.0.0.1:7447".to_owned(),
            tls_dir: None,
        };
        common_args(&opts, &join, Some("veh1"))
    }

    fn lease_in(args: &[String]) -> Option<&str> {
        args.windows(2)
            .find(|w| w[0] == "--lease-ms")
            .map(|w| w[1].as_str())
    }

    #[test]
    fn every_child_gets_the_runs_lease() {
        assert_eq!(lease_in(&args_of(1)), Some("1000"));
        assert_eq!(lease_in(&args_of(32)), Some("8192"));
    }
}
