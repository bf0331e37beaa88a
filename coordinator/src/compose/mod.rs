//! `convoy fleet up` (what `deploy/fleet up` runs): one episode as a docker compose
//! fleet. A Zenoh router, the bridge with SUMO, the memory service with its store on a
//! named volume, the coordinator writing the results to a bind-mounted folder, and the
//! `agent` service scaled to one replica per CAV, each claiming its CAV id from the
//! bridge. Every setting reaches the containers through the environment written here
//! (one JSON list of arguments per service, `CONVOY_ARGS` inside), computed by the same
//! code as `convoy run`'s children's command lines, so the same flags give the same
//! lockstep run and the same `steps.csv`.
//!
//! This process follows the run through the router's port published on the host: it
//! draws the progress line, writes `fleet.json` (which container is which CAV) once
//! every replica has claimed its id, waits for the verdict, keeps every container's
//! log and the bridge's SUMO files, and takes the fleet down on success, failure and
//! Ctrl-C alike.

mod docker;
mod faults;
mod tls;

use crate::cli::RunArgs;
use crate::episode::{EpisodeOptions, Progress};
use crate::results::Summary;
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use convoy_config::PlannerSwitch;
use convoy_node::{args::to_env, BusConfig, Inbox, Shutdown};
use convoy_proto::{caps, decode_within, keys, Fleet, RunId, StepReport, VehicleId};
pub use docker::{check_docker, deploy_dir, docker, Down, Project};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Which services this command starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Part {
    /// Everything on this host.
    All,
    /// The router, the bridge, the memory and the coordinator (the agents run
    /// elsewhere, their router linked to this one).
    Core,
    /// A router and the agents (the core runs elsewhere: give `--router-connect`).
    Agents,
}

/// The flags of `convoy fleet up`: those of `convoy run`, and the fleet's own.
#[derive(Debug, clap::Args)]
pub struct FleetUpArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Agent replicas (default: one per CAV of the scenario).
    #[arg(long)]
    pub agents: Option<u32>,
    /// The compose project's name (default: convoy-<run id>).
    #[arg(long)]
    pub project: Option<String>,
    /// Which services to start here.
    #[arg(long, value_enum, default_value = "all")]
    pub only: Part,
    /// Link this fleet's router to another router, e.g. `tcp/core-host:7447` (the core
    /// of a fleet split over two hosts).
    #[arg(long)]
    pub router_connect: Vec<String>,
    /// Also attach this fleet's router to an existing docker network (two compose
    /// projects joined only through their routers).
    #[arg(long)]
    pub router_network: Option<String>,
    /// The host address the router's port is published on (0.0.0.0: reachable from
    /// other hosts).
    #[arg(long, default_value = "127.0.0.1")]
    pub router_address: String,
    /// The host port the router is published on (default: a free one).
    #[arg(long)]
    pub router_port: Option<u16>,
    /// Another name the router's certificate holds (a host name or address others
    /// dial to reach it, e.g. the core's host in a fleet split over two hosts); it
    /// always holds `router`, its container's name, localhost and 127.0.0.1.
    #[arg(long, value_name = "NAME")]
    pub router_name: Vec<String>,
    /// The core's certificates for `--only agents` of a secure fleet: the folder
    /// `convoy fleet up --only core` printed (its `edge` share).
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// The named volume holding the memory store (seeded once, when empty, from the
    /// host's store, which `convoy memory seed --if-empty` fills).
    #[arg(long, default_value = "convoy-memory")]
    pub memory_volume: String,
    /// A fault schedule (TOML): network and container faults applied from the host at
    /// given steps or times (disconnect, loss, pause, stop, kill; see `faults.rs`).
    #[arg(long, value_name = "FILE")]
    pub faults: Option<PathBuf>,
    /// The deploy folder with `compose.yml` (default: `$CONVOY_DEPLOY`, else the
    /// `deploy/` folder of the source tree the binary was built in, else `./deploy`).
    #[arg(long, env = "CONVOY_DEPLOY")]
    pub deploy: Option<PathBuf>,
}

/// The flags of `convoy fleet down`.
#[derive(Debug, clap::Args)]
pub struct FleetDownArgs {
    /// The compose project (as `convoy fleet up` printed it).
    #[arg(long)]
    pub project: String,
    #[arg(long, env = "CONVOY_DEPLOY")]
    pub deploy: Option<PathBuf>,
}

/// One container of the fleet, in `fleet.json`.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Container {
    pub name: String,
    pub service: String,
    /// The CAV an agent container claimed (`null` for the other services).
    pub vehicle: Option<String>,
}

/// Inside the containers.
const ZENOH_CLIENT: &str = "/etc/convoy/zenoh/client.json5";
const ZENOH_ROUTER: &str = "/etc/convoy/zenoh/router.json5";
const RESULTS: &str = "/results";
const REPLAY: &str = "/inputs/replay.jsonl";
/// Where the agents and the coordinator find `--calibration`'s file.
const CALIBRATION: &str = "/inputs/calibration.json";
/// The volume's store of a scene format: one file each, as on the host, so that a fleet
/// of the other profile never opens it.
fn volume_store(format: convoy_proto::SceneFormat) -> &'static str {
    match format {
        convoy_proto::SceneFormat::Ours => "/store/memory.redb",
        convoy_proto::SceneFormat::Reference => "/store/memory-reference.redb",
    }
}
const SEED: &str = "/seed/memory.redb";
const SUMO_WORK: &str = "/work/sumo";
/// A service's share of a secure fleet's certificates ([`tls`]).
const TLS: &str = "/tls";
/// The router, as its clients dial it on a secure fleet.
const ROUTER_TLS: &str = "tls/router:7447";

/// The images each part needs.
fn images(part: Part, memory: bool) -> Vec<&'static str> {
    let mut v = vec!["convoy-coordinator"];
    if part != Part::Agents {
        v.push("convoy-bridge");
        if memory {
            v.push("convoy-memory");
        }
    }
    if part != Part::Core {
        v.push("convoy-agent");
    }
    v
}

/// The services each part starts.
fn services(part: Part, memory: bool) -> Vec<&'static str> {
    let mut v = vec!["router"];
    if part != Part::Agents {
        v.extend(["bridge", "coordinator"]);
        if memory {
            v.push("memory");
        }
    }
    if part != Part::Core {
        v.push("agent");
    }
    v
}

/// `uid:gid` of this process, for the containers that write the results.
fn user() -> String {
    format!("{}:{}", nix::unistd::getuid(), nix::unistd::getgid())
}

/// The settings of every service, as the environment of `docker-compose`.
fn environment(
    a: &FleetUpArgs,
    opts: &EpisodeOptions,
    out: &Path,
    port: u16,
    tls: Option<&tls::FleetTls>,
    work: &Path,
) -> Result<BTreeMap<String, String>> {
    let run = opts.run_id.to_string();
    // A secure fleet: every process shows the certificate of its share (`/tls`) on a
    // TLS link to the router, the router listens on TLS only.
    let secure: Vec<String> = match tls {
        Some(_) => ["--tls-dir", TLS, "--connect", ROUTER_TLS]
            .map(str::to_owned)
            .to_vec(),
        None => Vec::new(),
    };
    // The files' 1 s lease, or longer for a large fleet on a few cores
    // (`bus::lease_for`), or `--lease-ms`: every process of the fleet gets the same.
    let lease_ms = a
        .run
        .bus
        .lease_ms
        .unwrap_or_else(|| convoy_node::bus::lease_for(opts.scenario.convoy.total()));
    let lease = ["--lease-ms".to_owned(), lease_ms.to_string()];
    let client = |mut v: Vec<String>| {
        let mut c = vec![
            "--run".to_owned(),
            run.clone(),
            "--zenoh-config".to_owned(),
            ZENOH_CLIENT.to_owned(),
        ];
        c.extend(lease.iter().cloned());
        c.extend(secure.iter().cloned());
        c.append(&mut v);
        c
    };
    let mut router = vec![
        "router".to_owned(),
        "--zenoh-config".to_owned(),
        ZENOH_ROUTER.to_owned(),
    ];
    router.extend(lease.iter().cloned());
    if tls.is_some() {
        router.extend(["--tls-dir", TLS, "--listen", "tls/0.0.0.0:7447"].map(str::to_owned));
    }
    if !a.router_connect.is_empty() {
        router.extend(["--connect".to_owned(), a.router_connect.join(",")]);
    }
    let scenario = opts.scenario.to_toml();
    let mut bridge = vec![
        "--scenario-toml".to_owned(),
        scenario.clone(),
        "--work-dir".to_owned(),
        SUMO_WORK.to_owned(),
    ];
    bridge.extend(opts.bridge_args());
    if tls.is_some() {
        // The bridge answers each claim with the vehicle's certificate (its share
        // holds every CAV's): the replicas' enrolment.
        bridge.push("--enrol".to_owned());
    }
    let mut agent = opts.agent_args();
    let mut replay = "/dev/null".to_owned();
    if let Some(i) = agent.iter().position(|x| x == "--replay") {
        if let Some(path) = agent.get_mut(i + 1) {
            replay = std::mem::replace(path, REPLAY.to_owned());
        }
    }
    // The calibration file is mounted where the agents and the coordinator read it.
    let mut calibration = "/dev/null".to_owned();
    if let Some(i) = agent.iter().position(|x| x == "--calibration") {
        if let Some(path) = agent.get_mut(i + 1) {
            calibration = std::mem::replace(path, CALIBRATION.to_owned());
        }
    }
    if let Some(i) = agent.iter().position(|x| x == "--model") {
        // The agent image carries the setup's model; another one is not shipped.
        agent.drain(i..(i + 2).min(agent.len()));
    }
    let format = opts
        .memory
        .as_ref()
        .map_or(convoy_proto::SceneFormat::Ours, |p| p.format);
    let mut memory = vec![
        "--store".to_owned(),
        volume_store(format).to_owned(),
        "--scene-format".to_owned(),
        convoy_memory_client::scene_format_flag(format).to_owned(),
        "--seed".to_owned(),
        SEED.to_owned(),
        "--follow-coordinator".to_owned(),
    ];
    let mut coordinator = vec![
        "run".to_owned(),
        "--deployed".to_owned(),
        "--zenoh-config".to_owned(),
        ZENOH_CLIENT.to_owned(),
        "--run".to_owned(),
        run.clone(),
        "--out".to_owned(),
        RESULTS.to_owned(),
        "--scenario-toml".to_owned(),
        scenario,
    ];
    coordinator.extend(lease.iter().cloned());
    coordinator.extend(secure.iter().cloned());
    if opts.sign_beacons {
        // The keys are made with the fleet's certificates; the summary says so.
        coordinator.push("--sign-beacons".to_owned());
    }
    coordinator.extend(opts.agent_args.iter().cloned());
    for (flag, inside) in [("--replay", REPLAY), ("--calibration", CALIBRATION)] {
        if let Some(i) = coordinator.iter().position(|x| x == flag) {
            if let Some(path) = coordinator.get_mut(i + 1) {
                *path = inside.to_owned();
            }
        }
    }
    coordinator.extend([
        "--shield".to_owned(),
        if opts.shield { "on" } else { "off" }.to_owned(),
        "--graph-term".to_owned(),
        opts.graph_term.as_str().to_owned(),
        "--profile".to_owned(),
        opts.profile.as_str().to_owned(),
    ]);
    coordinator.extend(PlannerSwitch::to_args(&opts.ours));
    coordinator.extend([
        "--peer-max-age".to_owned(),
        opts.peer_max_age.to_string(),
        "--beacon-from".to_owned(),
        opts.beacon_from.as_str().to_owned(),
    ]);
    if opts.all_decide {
        coordinator.push("--all-decide".to_owned());
    }
    coordinator.extend(opts.bridge_args());
    let mut seed = "/dev/null".to_owned();
    if let Some(plan) = &opts.memory {
        if plan.embedder_args.iter().any(|x| x == "--embedder-dir") {
            bail!("--embedder-dir: the memory image carries the setup's embedder; another one is not shipped to the fleet");
        }
        memory.extend(plan.embedder_args.iter().cloned());
        coordinator.extend([
            "--memory-writeback".to_owned(),
            plan.writeback.as_str().to_owned(),
            "--memory-every".to_owned(),
            plan.every.to_string(),
        ]);
        coordinator.extend(plan.embedder_args.iter().cloned());
        if plan.store.is_file() {
            seed = std::path::absolute(&plan.store)?.display().to_string();
        }
    }
    let agents = a.agents.unwrap_or(opts.scenario.convoy.total());
    // Every service mounts its share; an insecure fleet's is an empty folder.
    let share = |name: &str| match tls {
        Some(t) => t.share(name).display().to_string(),
        None => work.join("no-certificates").display().to_string(),
    };
    let env = [
        ("CONVOY_USER", user()),
        (
            "CONVOY_SERVICE_USER",
            tls.map_or_else(user, |t| t.service_user.clone()),
        ),
        ("CONVOY_TLS_ROUTER", share("router")),
        ("CONVOY_TLS_BRIDGE", share("bridge")),
        ("CONVOY_TLS_MEMORY", share("memory")),
        ("CONVOY_TLS_COORDINATOR", share("coordinator")),
        ("CONVOY_TLS_AGENT", share("agent")),
        ("CONVOY_OUT", out.display().to_string()),
        ("CONVOY_ROUTER_ADDRESS", a.router_address.clone()),
        ("CONVOY_ROUTER_PORT", port.to_string()),
        ("CONVOY_ROUTER_ARGS", to_env(&router)),
        ("CONVOY_BRIDGE_ARGS", to_env(&client(bridge))),
        ("CONVOY_AGENT_ARGS", to_env(&client(agent))),
        ("CONVOY_MEMORY_ARGS", to_env(&client(memory))),
        ("CONVOY_COORDINATOR_ARGS", to_env(&coordinator)),
        ("CONVOY_REPLAY", replay),
        ("CONVOY_CALIBRATION", calibration),
        ("CONVOY_MEMORY_SEED", seed),
        ("CONVOY_MEMORY_VOLUME", a.memory_volume.clone()),
        ("CONVOY_AGENTS", agents.to_string()),
    ];
    Ok(env.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())
}

/// The compose file that attaches the router to an existing network.
fn router_network_file(dir: &Path, network: &str) -> Result<PathBuf> {
    let file = dir.join("router-network.yml");
    let text = format!(
        "version: \"3.7\"\nservices:\n  router:\n    networks: [default, uplink]\nnetworks:\n  uplink:\n    external: true\n    name: {}\n",
        serde_json::to_string(network)?
    );
    std::fs::write(&file, text).with_context(|| format!("cannot write {}", file.display()))?;
    Ok(file)
}

/// `convoy fleet up`.
pub fn up(a: &FleetUpArgs, shutdown: &Shutdown) -> Result<std::process::ExitCode> {
    anyhow::ensure!(
        !a.run.deployed,
        "--deployed is what the fleet's coordinator runs with; `convoy fleet up` takes the flags of `convoy run`"
    );
    anyhow::ensure!(
        a.run.bus.zenoh_config.is_none(),
        "--zenoh-config: a fleet's processes take the deploy folder's Zenoh files (deploy/zenoh)"
    );
    let started = Instant::now();
    let mut opts = a.run.episode()?;
    // Secure unless --insecure: mutual TLS and access control on every link of the
    // fleet, the replicas enrolled ([`tls`]).
    let secure = !a.run.insecure;
    opts.secure = secure;
    let part = a.only;
    anyhow::ensure!(
        a.certs.is_none() || (part == Part::Agents && secure),
        "--certs goes with --only agents of a secure fleet"
    );
    if let Some(e) = a
        .router_connect
        .iter()
        .find(|e| secure && !e.starts_with("tls/"))
    {
        bail!("--router-connect {e}: a secure fleet's routers link over TLS (tls/HOST:PORT), or give --insecure on both sides");
    }
    if part == Part::Agents {
        anyhow::ensure!(
            !a.router_connect.is_empty() || a.router_network.is_some(),
            "--only agents needs the core's router: --router-connect ENDPOINT"
        );
        anyhow::ensure!(
            a.run.run.is_some(),
            "--only agents needs the core's run id: --run RUN (as `convoy fleet up --only core` printed it)"
        );
        anyhow::ensure!(
            !secure || a.certs.is_some(),
            "--only agents of a secure fleet needs the core's certificates: --certs DIR (the folder `convoy fleet up --only core` printed), or --insecure on both sides"
        );
    }
    let memory = opts.memory.is_some() && part != Part::Agents;
    check_docker()?;
    let need = images(part, memory);
    if let Err(e) = docker(&[&["image", "inspect", "--format", "{{.Id}}"][..], &need[..]].concat())
    {
        bail!("the fleet's images are missing ({e:#}): build them with deploy/build-images");
    }
    if opts.retrieves && part != Part::Agents {
        seed_host_memory(&opts)?;
    }
    let deploy = deploy_dir(a.deploy.as_deref())?;
    let out = std::path::absolute(&opts.out)?;
    std::fs::create_dir_all(out.join("logs"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    opts.out = out.clone();
    let port = match a.router_port {
        Some(p) => p,
        None => convoy_node::bus::free_port().context("no free port for the router")?,
    };
    let run = opts.run_id.clone();
    let host_address = if a.router_address == "0.0.0.0" {
        "127.0.0.1"
    } else {
        a.router_address.as_str()
    };
    let host_endpoint = format!(
        "{}/{host_address}:{port}",
        if secure { "tls" } else { "tcp" }
    );
    let project_name = a
        .project
        .clone()
        .unwrap_or_else(|| format!("convoy-{}", run.as_str().to_lowercase()));
    anyhow::ensure!(
        project_name.starts_with("convoy"),
        "--project {project_name}: fleet projects are named convoy…"
    );
    let mut files = vec![deploy.join("compose.yml")];
    let work = std::env::temp_dir().join(format!("convoy-fleet-{}", std::process::id()));
    std::fs::create_dir_all(work.join("no-certificates"))?;
    // Removed however this command ends: it holds the fleet's keys.
    let _work_guard = RemoveOnDrop(work.clone());
    if let Some(net) = &a.router_network {
        files.push(router_network_file(&work, net)?);
    }
    let tls = if secure {
        let mut names = vec![
            "router".to_owned(),
            format!("{project_name}_router_1"),
            host_address.to_owned(),
        ];
        names.extend(a.router_name.iter().cloned());
        let cavs = opts.scenario.convoy.ids();
        Some(tls::FleetTls::make(
            &work.join("tls"),
            &run,
            &cavs,
            &names,
            part,
            a.certs.as_deref(),
            opts.sign_beacons,
        )?)
    } else {
        None
    };
    if part != Part::Agents {
        let mut about = serde_json::json!({ "run": run.as_str(), "endpoint": host_endpoint });
        if let Some(t) = &tls {
            about["tls_dir"] = t.root().display().to_string().into();
        }
        std::fs::write(out.join("bus.json"), about.to_string() + "\n")?;
    }
    let project = Project {
        name: project_name,
        files,
        env: environment(a, &opts, &out, port, tls.as_ref(), &work)?,
    };
    // A bad fault file stops the fleet before it starts.
    let faults = match &a.faults {
        Some(file) => Some(faults::Schedule::load(
            file,
            format!("{}_default", project.name),
        )?),
        None => None,
    };
    let agents = a.agents.unwrap_or(opts.scenario.convoy.total());
    eprintln!(
        "fleet {}: run {run}, {} agent replicas, router on {host_endpoint}",
        project.name,
        if part == Part::Core { 0 } else { agents }
    );
    match &tls {
        Some(t) => {
            eprintln!(
                "fleet {}: mutual TLS and access control on every link, the replicas enrolled (certificates in {}, removed when the fleet is down)",
                project.name,
                t.root().display()
            );
            if part == Part::Core {
                eprintln!(
                    "fleet {}: the agents' side takes --certs {}",
                    project.name,
                    t.share("edge").display()
                );
            }
        }
        None => eprintln!(
            "fleet {}: --insecure: the bus is plain TCP, open to every container on its network (summary.json: \"security\": \"insecure\")",
            project.name
        ),
    }
    let down_guard = Down(&project);
    let scale = format!("agent={agents}");
    let mut up = vec!["up", "--detach", "--no-build"];
    if part != Part::Core {
        up.extend(["--scale", &scale]);
    }
    let names = services(part, memory);
    up.extend(names.iter().copied());
    project.run(&up)?;
    let bus = BusConfig {
        mode: Some("client".to_owned()),
        connect: vec![host_endpoint.clone()],
        tls: match &tls {
            Some(t) => Some(convoy_node::bus::identity(
                &t.share("observer"),
                convoy_node::acl::OBSERVER,
            )?),
            None => None,
        },
        ..BusConfig::default()
    };
    let mut w = Watch {
        project: &project,
        bus,
        run: run.clone(),
        part,
        agents,
        out: &out,
        started,
        faults,
    };
    let watch = follow(&mut w, shutdown)?;
    collect(&project, &out, &watch.claims)?;
    drop(down_guard);
    if shutdown.is_triggered() {
        eprintln!("interrupted: the fleet is taken down");
        return Ok(std::process::ExitCode::from(130));
    }
    if part == Part::Agents {
        println!("agents done: logs in {}", out.join("logs").display());
        return Ok(std::process::ExitCode::SUCCESS);
    }
    let summary_path = out.join("summary.json");
    let summary: Summary = match std::fs::read_to_string(&summary_path) {
        Ok(text) => serde_json::from_str(&text)
            .with_context(|| format!("malformed {}", summary_path.display()))?,
        Err(_) => bail!(
            "the fleet's coordinator wrote no summary ({}); its log: {}",
            watch.coordinator_exit,
            out.join("logs/coordinator.log").display()
        ),
    };
    let outcome = crate::episode::EpisodeOutcome {
        verdict: summary_verdict(&summary),
        plots: if out.join("plots").is_dir() {
            vec![out.join("plots")]
        } else {
            Vec::new()
        },
        summary,
        dir: out.clone(),
    };
    if let Some(t) = watch.first_report {
        println!(
            "fleet: step 0 after {:.1} s, {:.1} steps/s",
            t.as_secs_f64(),
            outcome.summary.steps_per_s
        );
    }
    print!("{}", crate::episode::outcome_text(&opts, &outcome));
    println!("fleet: {}", out.join("fleet.json").display());
    Ok(if outcome.summary.verdict == "aborted" {
        std::process::ExitCode::from(2)
    } else {
        std::process::ExitCode::SUCCESS
    })
}

/// Removes a folder when dropped (the fleet's working folder, with its keys).
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The verdict a summary records, as far as the outcome text needs it.
fn summary_verdict(s: &Summary) -> convoy_proto::Verdict {
    use convoy_proto::Verdict;
    let detail = s.verdict_detail.clone().unwrap_or_default();
    match s.verdict.as_str() {
        "success" => Verdict::Success,
        "collision" => Verdict::Collision {
            step: s.collision.as_ref().map_or(0, |c| c.step),
            vehicles: s
                .collision
                .iter()
                .flat_map(|c| c.vehicles.iter())
                .filter_map(|v| v.parse().ok())
                .collect(),
        },
        "timeout" => Verdict::Timeout { reason: detail },
        _ => Verdict::Aborted { reason: detail },
    }
}

/// When the host store is empty or missing, seeds it as `scripts/run-episode` does
/// (`convoy memory seed --if-empty`), so that the volume starts from useful examples; a
/// store of another version is refused, naming `convoy memory seed`.
fn seed_host_memory(opts: &EpisodeOptions) -> Result<()> {
    match &opts.memory {
        Some(plan) => crate::memory::ensure_seeded(plan, false, "fleet", opts),
        None => Ok(()),
    }
}

/// What following a fleet found.
struct Followed {
    /// Claimant host → vehicle.
    claims: BTreeMap<String, VehicleId>,
    /// From `up` to the first step report.
    first_report: Option<Duration>,
    coordinator_exit: String,
}

/// What [`follow`] follows.
struct Watch<'a> {
    project: &'a Project,
    bus: BusConfig,
    run: RunId,
    part: Part,
    agents: u32,
    out: &'a Path,
    started: Instant,
    faults: Option<faults::Schedule>,
}

/// Follows the run until the coordinator's container exits (the agents' containers, for
/// `--only agents`), or Ctrl-C: the progress line, `fleet.json`, the fault schedule.
fn follow(w: &mut Watch<'_>, shutdown: &Shutdown) -> Result<Followed> {
    let session = open_retrying(&w.bus, Duration::from_secs(30), shutdown)?;
    let inbox: Inbox<StepReport> = Inbox::new();
    let tx = inbox.sender();
    // What does not decode is dropped (this command only draws the progress line).
    let _reports = convoy_node::subscribe::subscribe(
        &session,
        keys::report(&w.run),
        caps::REPORT,
        &convoy_node::subscribe::Counters::default(),
        move |_, r: StepReport| {
            let _ = tx.send(r);
            Ok(())
        },
    )?;
    let mut progress = Progress::new(true);
    let mut followed = Followed {
        claims: BTreeMap::new(),
        first_report: None,
        coordinator_exit: String::new(),
    };
    let mut fleet_written = false;
    let mut next_poll = Instant::now();
    let (mut speed_sum, mut speed_n) = (0.0, 0u64);
    let mut last: Option<(u64, f64)> = None;
    // (name, service) and container name → CAV, once every replica has claimed.
    let mut containers: Vec<(String, String)> = Vec::new();
    let mut by_name: BTreeMap<String, VehicleId> = BTreeMap::new();
    loop {
        if shutdown.is_triggered() {
            break;
        }
        while let Some(r) = inbox.try_recv() {
            followed
                .first_report
                .get_or_insert_with(|| w.started.elapsed());
            speed_sum += r.rows.iter().map(|row| row.speed).sum::<f64>();
            speed_n += r.rows.len() as u64;
            if !r.rows.is_empty() {
                last = Some((r.step, r.time_s));
            }
            progress.update(&r, speed_sum / speed_n.max(1) as f64);
        }
        if let (Some(schedule), Some((step, time_s)), true) = (&mut w.faults, last, fleet_written) {
            for line in schedule.tick(step, time_s, &containers, &by_name) {
                progress.message(&line);
            }
        }
        if Instant::now() >= next_poll {
            next_poll = Instant::now() + Duration::from_millis(500);
            if !fleet_written && w.part != Part::Core {
                if let Some(claims) = claims(&session, &w.run, w.agents) {
                    followed.claims = claims;
                    write_fleet_json(w.project, w.out, &followed.claims)?;
                    for (id, name, service) in w.project.containers()? {
                        if let Some(v) = vehicle_of(&id, &followed.claims) {
                            by_name.insert(name.clone(), v);
                        }
                        containers.push((name, service));
                    }
                    fleet_written = true;
                    progress.message(&format!(
                        "fleet: every replica claimed its CAV ({})",
                        w.out.join("fleet.json").display()
                    ));
                }
            }
            if w.part == Part::Core && !fleet_written {
                for (_, name, service) in w.project.containers()? {
                    containers.push((name, service));
                }
                fleet_written = true;
            }
            if let Some(exit) = finished(w.project, w.part)? {
                followed.coordinator_exit = exit;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    progress.finish();
    if let Some(schedule) = &mut w.faults {
        schedule.finish(last.map(|(s, _)| s));
        schedule.write(w.out)?;
    }
    // Written already when every replica claimed; else as far as the claims go.
    if w.part == Part::Core || by_name.is_empty() {
        if let Some(claims) = claims(&session, &w.run, 0) {
            followed.claims = claims;
        }
        write_fleet_json(w.project, w.out, &followed.claims)?;
    }
    let _ = session.close().wait();
    Ok(followed)
}

/// Opens a session once the router's published port accepts connections (polled
/// quietly: Zenoh would log every refused attempt), retrying while the router starts.
fn open_retrying(bus: &BusConfig, within: Duration, shutdown: &Shutdown) -> Result<zenoh::Session> {
    let deadline = Instant::now() + within;
    let addr = bus
        .connect
        .first()
        .and_then(|e| convoy_node::bus::socket_addr(e));
    if let Some(addr) = addr {
        while std::net::TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
            if Instant::now() >= deadline || shutdown.is_triggered() {
                bail!("the fleet's router did not come up on {addr} within {within:?} (see logs/router.log)");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    loop {
        match bus.open() {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() >= deadline || shutdown.is_triggered() => {
                return Err(e).context("cannot reach the fleet's router");
            }
            Err(_) => std::thread::sleep(Duration::from_millis(300)),
        }
    }
}

/// The bridge's claims, once `agents` replicas have claimed and are live (all of them
/// so far with 0): claimant host → vehicle.
fn claims(
    session: &zenoh::Session,
    run: &RunId,
    agents: u32,
) -> Option<BTreeMap<String, VehicleId>> {
    let replies = session
        .get(keys::fleet(run))
        .timeout(Duration::from_millis(500))
        .wait()
        .ok()?;
    let reply = replies.recv().ok()?;
    let fleet: Fleet =
        decode_within(&reply.result().ok()?.payload().to_bytes(), caps::FLEET).ok()?;
    let live = fleet.claims.iter().filter(|h| h.alive).count();
    if agents > 0 && live < agents.min(fleet.cavs.len() as u32) as usize {
        return None;
    }
    Some(
        fleet
            .claims
            .into_iter()
            .map(|h| {
                let host = h.claimant.split(':').next().unwrap_or_default().to_owned();
                (host, h.vehicle)
            })
            .collect(),
    )
}

/// The vehicle of the container with id `id`, by its claim (a container's host name
/// is the start of its id).
fn vehicle_of(id: &str, claims: &BTreeMap<String, VehicleId>) -> Option<VehicleId> {
    claims
        .iter()
        .find(|(host, _)| !host.is_empty() && id.starts_with(host.as_str()))
        .map(|(_, v)| v.clone())
}

fn write_fleet_json(
    project: &Project,
    out: &Path,
    claims: &BTreeMap<String, VehicleId>,
) -> Result<()> {
    let containers: Vec<Container> = project
        .containers()?
        .into_iter()
        .map(|(id, name, service)| Container {
            vehicle: (service == "agent")
                .then(|| vehicle_of(&id, claims).map(|v| v.to_string()))
                .flatten(),
            name,
            service,
        })
        .collect();
    let path = out.join("fleet.json");
    let tmp = out.join("fleet.json.part");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&serde_json::json!({ "containers": containers }))? + "\n",
    )?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))
}

/// `Some(how)` once the part's work is over: the coordinator's container has exited
/// (the agents' containers, for `--only agents`).
fn finished(project: &Project, part: Part) -> Result<Option<String>> {
    let containers = project.containers()?;
    let watched: Vec<&(String, String, String)> = containers
        .iter()
        .filter(|(_, _, s)| match part {
            Part::Agents => s == "agent",
            _ => s == "coordinator",
        })
        .collect();
    if watched.is_empty() {
        // Removed from outside (`docker rm`, `fleet down`): nothing left to wait for.
        return Ok(Some(match part {
            Part::Agents => "the agent containers are gone".to_owned(),
            _ => "the coordinator's container is gone".to_owned(),
        }));
    }
    let mut states = Vec::new();
    for (id, name, _) in &watched {
        let state = docker(&[
            "inspect",
            "--format",
            "{{.State.Status}} {{.State.ExitCode}}",
            id,
        ])?;
        let mut f = state.split_whitespace();
        let (status, code) = (f.next().unwrap_or(""), f.next().unwrap_or(""));
        if status != "exited" && status != "dead" {
            return Ok(None);
        }
        states.push(format!("{name} exited with {code}"));
    }
    Ok(Some(states.join(", ")))
}

/// Every container's log into `logs/` (agents by the CAV they claimed), and the
/// bridge's SUMO files into `sumo/`.
fn collect(project: &Project, out: &Path, claims: &BTreeMap<String, VehicleId>) -> Result<()> {
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs)?;
    for (id, name, service) in project.containers()? {
        let file = match vehicle_of(&id, claims).filter(|_| service == "agent") {
            Some(v) => format!("{v}.log"),
            None if service == "agent" => format!("{name}.log"),
            None => format!("{service}.log"),
        };
        let log = std::fs::File::create(logs.join(&file))?;
        let err = log.try_clone()?;
        let status = Command::new("docker")
            .args(["logs", &id])
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .status();
        if !status.is_ok_and(|s| s.success()) {
            eprintln!("warning: cannot keep the log of {name}");
        }
        if service == "bridge" {
            let _ = std::fs::remove_dir_all(out.join("sumo"));
            let from = format!("{id}:{SUMO_WORK}");
            if let Err(e) = docker(&["cp", &from, &out.join("sumo").display().to_string()]) {
                eprintln!("warning: cannot copy the bridge's SUMO files: {e:#}");
            }
        }
    }
    Ok(())
}

/// `convoy fleet down`.
pub fn down_cmd(a: &FleetDownArgs) -> Result<std::process::ExitCode> {
    anyhow::ensure!(
        a.project.starts_with("convoy"),
        "--project {}: fleet projects are named convoy…",
        a.project
    );
    check_docker()?;
    let project = Project {
        name: a.project.clone(),
        files: vec![deploy_dir(a.deploy.as_deref())?.join("compose.yml")],
        env: placeholder_env(),
    };
    project.down();
    Ok(std::process::ExitCode::SUCCESS)
}

/// Values that let compose read the file for `down` (which needs none of them).
fn placeholder_env() -> BTreeMap<String, String> {
    [
        "CONVOY_USER",
        "CONVOY_OUT",
        "CONVOY_ROUTER_ADDRESS",
        "CONVOY_ROUTER_PORT",
        "CONVOY_ROUTER_ARGS",
        "CONVOY_BRIDGE_ARGS",
        "CONVOY_AGENT_ARGS",
        "CONVOY_MEMORY_ARGS",
        "CONVOY_COORDINATOR_ARGS",
        "CONVOY_REPLAY",
        "CONVOY_CALIBRATION",
        "CONVOY_MEMORY_SEED",
        "CONVOY_MEMORY_VOLUME",
        "CONVOY_AGENTS",
        "CONVOY_SERVICE_USER",
        "CONVOY_TLS_ROUTER",
        "CONVOY_TLS_BRIDGE",
        "CONVOY_TLS_MEMORY",
        "CONVOY_TLS_COORDINATOR",
        "CONVOY_TLS_AGENT",
    ]
    .into_iter()
    .map(|k| {
        let v = match k {
            "CONVOY_ROUTER_PORT" => "7447",
            "CONVOY_ROUTER_ADDRESS" => "127.0.0.1",
            "CONVOY_MEMORY_VOLUME" => "convoy-memory",
            "CONVOY_USER" | "CONVOY_SERVICE_USER" => "0:0",
            "CONVOY_OUT" | "CONVOY_REPLAY" | "CONVOY_CALIBRATION" | "CONVOY_MEMORY_SEED" => {
                "/dev/null"
            }
            k if k.starts_with("CONVOY_TLS_") => "/dev/null",
            _ => "[]",
        };
        (k.to_owned(), v.to_owned())
    })
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_container_is_matched_to_its_claim_by_host_name() {
        let claims: BTreeMap<String, VehicleId> = [
            ("0123456789ab".to_owned(), VehicleId::cav(2)),
            ("ba9876543210".to_owned(), VehicleId::cav(1)),
        ]
        .into_iter()
        .collect();
        assert_eq!(
            vehicle_of("0123456789abcdef0000", &claims),
            Some(VehicleId::cav(2))
        );
        assert_eq!(vehicle_of("ffff", &claims), None);
        assert_eq!(vehicle_of("x", &BTreeMap::new()), None);
    }

    #[test]
    fn each_part_starts_its_services() {
        assert_eq!(
            services(Part::All, true),
            ["router", "bridge", "coordinator", "memory", "agent"]
        );
        assert_eq!(
            services(Part::Core, false),
            ["router", "bridge", "coordinator"]
        );
        assert_eq!(services(Part::Agents, true), ["router", "agent"]);
        assert_eq!(
            images(Part::Agents, true),
            ["convoy-coordinator", "convoy-agent"]
        );
    }
}
