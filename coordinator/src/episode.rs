//! `convoy run`: one episode over a local fleet of processes. The coordinator listens on
//! a loopback Zenoh endpoint, starts the bridge and one agent per CAV connected to it,
//! shows a live progress line, records every step report, and ends with a verdict
//! whatever happens to its children.

use crate::fleet::{self, Fleet};
use crate::memory::{self, MemoryPlan};
use crate::results::{Recorder, RunMeta, Summary, WritebackSummary};
use crate::status::StatusLine;
use anyhow::{Context, Result};
use convoy_agent::params::GraphTerm;
use convoy_memory::MemoryClient;
use convoy_node::{bus, BusConfig, Inbox, Malformed, Shutdown};
use convoy_proto::{decode, encode, keys, Control, RunId, StepReport, Verdict};
use convoy_sumo_bridge::tasks::task_vehicle;
use convoy_sumo_bridge::{locate::SumoBinaries, scenario::Scenario, traci};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use zenoh::Wait;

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
    /// The safety additions beyond the paper (`--shield`); off reproduces the paper.
    pub shield: bool,
    /// How the agents' graph term combines the neighbour errors (`--graph-term`).
    pub graph_term: GraphTerm,
    pub sumo: Option<PathBuf>,
    /// Show the live progress line.
    pub progress: bool,
    /// The run's shared memory; `None`: no memory service.
    pub memory: Option<MemoryPlan>,
    /// The episode's number, recorded in the experiences it writes back.
    pub episode: u32,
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

/// Runs one episode to its verdict.
pub fn run_episode(opts: &EpisodeOptions, shutdown: &Shutdown) -> Result<EpisodeOutcome> {
    let started = Instant::now();
    let sumo = SumoBinaries::locate(opts.sumo.as_deref())?;
    let sc = &opts.scenario;
    let opts = &EpisodeOptions {
        out: std::path::absolute(&opts.out)
            .with_context(|| format!("bad results folder {}", opts.out.display()))?,
        ..opts.clone()
    };
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create the results folder {}", opts.out.display()))?;
    let scenario_path = opts.out.join("scenario.toml");
    std::fs::write(&scenario_path, sc.to_toml())
        .with_context(|| format!("cannot write {}", scenario_path.display()))?;
    let mut recorder = Recorder::create(&opts.out)?;

    // The bus: we listen, everyone connects to us.
    let port = traci::free_port().context("no free port for Zenoh")?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = BusConfig {
        listen: vec![endpoint.clone()],
        ..BusConfig::default()
    }
    .open()?;
    let run = &opts.run_id;
    let _token = session
        .liveliness()
        .declare_token(keys::coordinator_alive(run))
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let inbox: Inbox<StepReport> = Inbox::new();
    let malformed = Malformed::default();
    let (tx, bad) = (inbox.sender(), malformed.clone());
    let _reports = session
        .declare_subscriber(keys::report(run))
        .callback(
            move |s| match decode::<StepReport>(&s.payload().to_bytes()) {
                Ok(r) => {
                    let _ = tx.send(r);
                }
                Err(e) => bad.count(s.key_expr().as_str(), &e),
            },
        )
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let control = bus::step_publisher(&session, keys::control(run))?;
    // Where to attach tools (or a hand-started agent) to this run's bus.
    let bus_path = opts.out.join("bus.json");
    std::fs::write(
        &bus_path,
        serde_json::json!({ "run": run.as_str(), "endpoint": endpoint }).to_string() + "\n",
    )
    .with_context(|| format!("cannot write {}", bus_path.display()))?;

    // The fleet.
    let bins = fleet::bin_dir()?;
    let logs = opts.out.join("logs");
    let mut fleet = Fleet::default();
    let common = vec![
        "--run".to_owned(),
        run.to_string(),
        "--connect".to_owned(),
        endpoint.clone(),
    ];
    // The memory first, so that the first decision already finds it: what a run
    // retrieves depends only on the memory's contents at its start.
    let mut memory_fleet = Fleet::default();
    let memory_client = match &opts.memory {
        None => None,
        Some(plan) => Some(start_memory(
            plan,
            &common,
            &session,
            run,
            &bins,
            &logs,
            &mut memory_fleet,
            opts.ready_timeout,
        )?),
    };
    let mut bridge_args = common.clone();
    bridge_args.extend([
        "--scenario".to_owned(),
        scenario_path.display().to_string(),
        "--work-dir".to_owned(),
        opts.out.join("sumo").display().to_string(),
        "--sumo".to_owned(),
        sumo.sumo.display().to_string(),
        "--step-deadline".to_owned(),
        opts.step_deadline.to_string(),
        "--decision-deadline".to_owned(),
        opts.decision_deadline.to_string(),
        "--ready-timeout".to_owned(),
        opts.ready_timeout.to_string(),
    ]);
    fleet.spawn("bridge", &bins.join("convoy-bridge"), &bridge_args, &logs)?;
    for id in sc.convoy.ids() {
        let mut args = common.clone();
        args.extend([
            "--id".to_owned(),
            id.to_string(),
            "--beacon-every".to_owned(),
            sc.run.beacon_every.to_string(),
            "--fleet-timeout".to_owned(),
            opts.ready_timeout.to_string(),
            "--shield".to_owned(),
            if opts.shield { "on" } else { "off" }.to_owned(),
            "--graph-term".to_owned(),
            opts.graph_term.as_str().to_owned(),
        ]);
        if opts.all_decide {
            args.push("--all-decide".to_owned());
        }
        args.extend(opts.agent_args.iter().cloned());
        fleet.spawn(id.as_str(), &bins.join("convoy-agent"), &args, &logs)?;
    }

    // Reports until the verdict.
    let mut progress = Progress::new(opts.progress);
    let mut failures: Vec<String> = Vec::new();
    let mut first_report: Option<Instant> = None;
    let mut last_report = Instant::now();
    let verdict = loop {
        if shutdown.is_triggered() {
            break Verdict::Aborted {
                reason: "interrupted".to_owned(),
            };
        }
        let mut ended = None;
        let tick = Instant::now() + Duration::from_millis(100);
        while let Some(report) = inbox.recv_deadline(tick) {
            first_report.get_or_insert_with(Instant::now);
            last_report = Instant::now();
            recorder.record(&report)?;
            progress.update(&report, recorder.mean_speed());
            if let Some(v) = report.verdict {
                ended = Some(v);
                break;
            }
        }
        if let Some(v) = ended {
            break v;
        }
        for (name, status, last) in memory_fleet.reap() {
            let line = format!("{name} exited ({status}): {last}");
            progress.message(&format!("warning: {line} (decisions go zero-shot)"));
            failures.push(line);
        }
        let mut bridge_died = None;
        for (name, status, last) in fleet.reap() {
            let line = format!("{name} exited ({status}): {last}");
            progress.message(&format!("warning: {line}"));
            if name == "bridge" {
                bridge_died = Some(line.clone());
            }
            failures.push(line);
        }
        if let Some(line) = bridge_died {
            // Reports already sent may still be in flight: take them first.
            while let Some(report) =
                inbox.recv_deadline(Instant::now() + Duration::from_millis(200))
            {
                recorder.record(&report)?;
                if let Some(v) = report.verdict {
                    ended = Some(v);
                    break;
                }
            }
            break ended.unwrap_or(Verdict::Aborted {
                reason: format!("the bridge died: {line}"),
            });
        }
    };
    progress.finish();
    let loop_time = first_report.map_or(0.0, |t| (last_report - t).as_secs_f64());
    let _ = bus::put(&control, encode(&Control::Shutdown));
    fleet.stop(Duration::from_secs(5));
    for (name, status, last) in fleet.reap() {
        if !status.success() {
            failures.push(format!("{name} exited ({status}): {last}"));
        }
    }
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
        cavs: sc.convoy.cavs,
        backend: opts.backend.clone(),
        beacon_every: sc.run.beacon_every,
        shield: opts.shield,
        graph_term: opts.graph_term.as_str().to_owned(),
    };
    recorder.count_malformed(malformed.get());
    let summary = recorder.finish(
        &meta,
        &verdict,
        sc.run.dt,
        started.elapsed().as_secs_f64(),
        loop_time,
        failures,
        writeback,
    )?;
    let _ = session.close().wait();
    // The plots are a view of steps.csv: a failure is reported, the results stand.
    let plots = match crate::plots::run_plots(&opts.out, &plot_info(sc, &summary)) {
        Ok(files) => files,
        Err(e) => {
            tracing::warn!(error = %format!("{e:#}"), "cannot draw the plots");
            Vec::new()
        }
    };
    Ok(EpisodeOutcome {
        summary,
        verdict,
        dir: opts.out.clone(),
        plots,
    })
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
    }
}

/// Starts the run's memory service and waits until it answers.
#[allow(clippy::too_many_arguments)]
fn start_memory(
    plan: &MemoryPlan,
    common: &[String],
    session: &zenoh::Session,
    run: &convoy_proto::RunId,
    bins: &std::path::Path,
    logs: &std::path::Path,
    memory_fleet: &mut Fleet,
    ready_timeout: f64,
) -> Result<MemoryClient> {
    if let Some(dir) = plan.store.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut args = common.to_vec();
    args.extend([
        "--store".to_owned(),
        std::path::absolute(&plan.store)?.display().to_string(),
        "--follow-coordinator".to_owned(),
    ]);
    args.extend(plan.embedder_args.iter().cloned());
    memory_fleet.spawn("memory", &bins.join("convoy-memory"), &args, logs)?;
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
/// are first written to `writeback.jsonl` in the results folder, so that a memory that
/// is away (or refuses) loses nothing: `convoy memory import` takes that file.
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
    let lines: String = chosen
        .iter()
        .filter_map(|e| serde_json::to_string(e).ok())
        .map(|l| l + "\n")
        .collect();
    if let Err(e) = std::fs::write(&file, lines) {
        tracing::warn!(file = %file.display(), error = %e, "cannot keep the write-back's experiences");
    }
    let (r, error) = memory::write_back(client, chosen);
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
struct Progress {
    line: StatusLine,
    started: Instant,
}

impl Progress {
    fn new(enabled: bool) -> Self {
        Self {
            line: StatusLine::new(enabled, Duration::from_millis(200), Duration::from_secs(5)),
            started: Instant::now(),
        }
    }

    fn update(&mut self, r: &StepReport, mean_speed: f64) {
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

    fn message(&mut self, text: &str) {
        self.line.message(text);
    }

    fn finish(&mut self) {
        self.line.finish();
    }
}
