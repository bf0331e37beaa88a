//! `convoy eval`: many episodes (tasks × densities × seeds), each a `convoy run` child
//! process with its own Zenoh port and SUMO, run in parallel up to `--jobs`, with a
//! progress bar and an ETA. An episode that crashes is reported and counted; the
//! evaluation goes on. Every finished episode is appended to `episodes.jsonl` at once,
//! and an episode whose `summary.json` is already there is not run again, so an
//! interrupted evaluation resumes where it stopped. At the end: `eval.json`, `eval.md`
//! and the speed distributions per density (the paper's Fig. 4).

mod merge;
mod table;

pub(crate) use merge::episode_dirs;
pub use merge::{merge, shard_of, Shard};
pub use table::{markdown, rows};

use crate::fleet::last_error;
use crate::grid::ChannelVariant;
use crate::plots;
use crate::results::{round, Summary};
use crate::status::StatusLine;
use anyhow::{Context, Result};
use convoy_node::Shutdown;
use convoy_proto::TaskKind;

use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub tasks: Vec<TaskKind>,
    pub densities: Vec<u32>,
    pub seeds: Vec<u64>,
    /// Episodes at once.
    pub jobs: usize,
    pub out: PathBuf,
    /// The backend's name, for the tables.
    pub backend: String,
    /// Flags every `convoy run` gets besides task, density, seed, folder and channel.
    pub run_args: Vec<String>,
    /// The settings the folder is tied to: `run_args` and the channel grid.
    pub manifest_args: Vec<String>,
    /// The `convoy` binary to run episodes with.
    pub exe: PathBuf,
    /// The channel grid: every episode runs under each (one without a grid).
    pub channels: Vec<ChannelVariant>,
    /// Only this part of the episodes (`--shard I/N`).
    pub shard: Option<Shard>,
    /// A memory store each parallel slot gets its own copy of (fixed for the whole
    /// evaluation: `--memory-writeback never`); `None`: the runs' own setting.
    pub memory: Option<PathBuf>,
    pub progress: bool,
}

/// One episode of the evaluation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Episode {
    pub task: TaskKind,
    pub env_vehicles: u32,
    pub seed: u64,
    /// Its channel of the grid (index into [`EvalOptions::channels`]) and that
    /// channel's folder name.
    pub channel: usize,
    pub channel_label: String,
}

impl Episode {
    /// Whether `s` is this episode's summary.
    fn is(&self, s: &Summary) -> bool {
        s.task == self.task.as_str() && s.env_vehicles == self.env_vehicles && s.seed == self.seed
    }

    pub fn dir(&self, out: &Path) -> PathBuf {
        let base = out
            .join(self.task.as_str())
            .join(format!("env{}", self.env_vehicles));
        let base = if self.channel_label.is_empty() {
            base
        } else {
            base.join(&self.channel_label)
        };
        base.join(format!("s{}", self.seed))
    }
}

/// How one episode ended.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub task: String,
    pub env_vehicles: u32,
    pub seed: u64,
    /// Its channel of the grid (empty without a grid).
    pub channel: String,
    /// `success`, `collision`, `timeout`, or `crashed` (no verdict: the run failed or
    /// aborted).
    pub outcome: String,
    pub detail: Option<String>,
    pub mean_speed_mps: Option<f64>,
    /// The authors' running "average speed" ([`Summary::reference_average_speed_mps`]).
    pub reference_average_speed_mps: Option<f64>,
    pub mean_position_error_m: Option<f64>,
    pub completion_step: Option<u64>,
    pub steps: u64,
    pub fallbacks: u64,
    /// Actions the shield replaced as unsafe.
    #[serde(default)]
    pub shield_vetoes: u64,
    /// Applied lane-change actions by who chose them ([`Summary::lane_change_actions`]).
    #[serde(default)]
    pub lane_change_actions: BTreeMap<String, u64>,
    pub missed_commands: u64,
    pub wall_time_s: f64,
    /// Taken from an earlier run of the evaluation.
    pub resumed: bool,
}

/// One row of `eval.json`: a task at a density.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Row {
    pub task: String,
    pub env_vehicles: u32,
    /// The channel of the grid (`null` without a grid): its loss, bursts and delay.
    pub channel: Option<ChannelVariant>,
    pub episodes: u32,
    pub success_rate: f64,
    pub successes: u32,
    pub collisions: u32,
    pub timeouts: u32,
    pub crashed: u32,
    /// Over the episodes that did not crash.
    pub mean_speed_mps: Option<f64>,
    /// The authors' average-speed metric, over the same episodes.
    pub mean_reference_average_speed_mps: Option<f64>,
    pub mean_position_error_m: Option<f64>,
    /// Over the successful join, leave and escort episodes.
    pub mean_completion_steps: Option<f64>,
    pub max_completion_steps: Option<u64>,
    pub fallbacks: u64,
    pub shield_vetoes: u64,
    /// Applied lane-change actions, and those of them with source `model` (the model's
    /// first answer, not vetoed): whose the manoeuvres were.
    pub lane_changes: u64,
    pub model_lane_changes: u64,
    pub missed_commands: u64,
}

/// `eval.json`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Every episode has a result (false after an interrupt: the same command
    /// finishes it).
    pub complete: bool,
    pub backend: String,
    /// The flags every episode's `convoy run` got besides task, density, seed and folder.
    pub run_args: Vec<String>,
    pub seeds: Vec<u64>,
    pub rows: Vec<Row>,
    pub crashed: Vec<EpisodeResult>,
    /// The evaluation's wall time; of a merged one, its parts' wall times summed.
    pub wall_time_s: f64,
    /// The parts a merged evaluation was tabulated from (`convoy eval merge`); 0 for
    /// one that ran its episodes itself.
    pub merged_parts: usize,
    pub plots: Vec<PathBuf>,
}

/// What the episodes of a folder were run with: `DIR/eval-manifest.json`. Resuming
/// with another backend or other flags would mix results, so it is refused.
fn check_manifest(o: &EvalOptions) -> Result<()> {
    let path = o.out.join("eval-manifest.json");
    let mine = serde_json::json!({ "backend": o.backend, "run_args": o.manifest_args });
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let theirs: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("malformed {}", path.display()))?;
            anyhow::ensure!(
                theirs == mine,
                "{} holds episodes run with other settings ({theirs}; now {mine}): use another --out",
                o.out.display()
            );
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(&path, mine.to_string() + "\n")
                .with_context(|| format!("cannot write {}", path.display()))
        }
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

/// Parses `1-50`, `1,3,7`, `1-10,20-25`.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let a: u64 = a
                    .trim()
                    .parse()
                    .with_context(|| format!("bad seed {a:?} in {text:?}"))?;
                let b: u64 = b
                    .trim()
                    .parse()
                    .with_context(|| format!("bad seed {b:?} in {text:?}"))?;
                anyhow::ensure!(a <= b, "seed range {part} runs backwards");
                anyhow::ensure!(b - a < 1_000_000, "seed range {part} is too long");
                out.extend(a..=b);
            }
            None => out.push(part.parse().with_context(|| format!("bad seed {part:?}"))?),
        }
    }
    anyhow::ensure!(!out.is_empty(), "no seeds in {text:?}");
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// Reads the verdict of an episode folder, if the run wrote one.
fn read_summary(dir: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}

fn result_of(
    e: &Episode,
    summary: Option<Summary>,
    failure: Option<String>,
    resumed: bool,
) -> EpisodeResult {
    let base = EpisodeResult {
        task: e.task.as_str().to_owned(),
        env_vehicles: e.env_vehicles,
        seed: e.seed,
        channel: e.channel_label.clone(),
        outcome: "crashed".to_owned(),
        detail: failure,
        mean_speed_mps: None,
        reference_average_speed_mps: None,
        mean_position_error_m: None,
        completion_step: None,
        steps: 0,
        fallbacks: 0,
        shield_vetoes: 0,
        lane_change_actions: BTreeMap::new(),
        missed_commands: 0,
        wall_time_s: 0.0,
        resumed,
    };
    match summary {
        Some(s) if s.verdict != "aborted" => EpisodeResult {
            outcome: s.verdict.clone(),
            detail: s.verdict_detail.clone(),
            mean_speed_mps: Some(s.mean_speed_mps),
            reference_average_speed_mps: s.reference_average_speed_mps,
            mean_position_error_m: Some(s.mean_position_error_m),
            completion_step: s.completion_step,
            steps: s.steps,
            fallbacks: s.fallbacks,
            shield_vetoes: s.shield_vetoes,
            lane_change_actions: s.lane_change_actions.clone(),
            missed_commands: s.missed_commands,
            wall_time_s: s.wall_time_s,
            ..base
        },
        Some(s) => EpisodeResult {
            detail: Some(format!("aborted: {}", s.verdict_detail.unwrap_or_default())),
            wall_time_s: s.wall_time_s,
            ..base
        },
        None => base,
    }
}

/// An episode stopped by an interrupt: not a result (it is run again next time).
fn interrupted(e: &Episode) -> EpisodeResult {
    EpisodeResult {
        outcome: "interrupted".to_owned(),
        ..result_of(e, None, Some("interrupted".to_owned()), false)
    }
}

/// Runs one episode as a child `convoy run`.
fn run_one(
    o: &EvalOptions,
    e: &Episode,
    memory: Option<&Path>,
    shutdown: &Shutdown,
) -> EpisodeResult {
    let dir = e.dir(&o.out);
    if let Err(err) = std::fs::create_dir_all(&dir) {
        return result_of(
            e,
            None,
            Some(format!("cannot create {}: {err}", dir.display())),
            false,
        );
    }
    // A summary left by an interrupted attempt would be taken for this one.
    let _ = std::fs::remove_file(dir.join("summary.json"));
    let log = dir.join("run.log");
    let file = match std::fs::File::create(&log) {
        Ok(f) => f,
        Err(err) => {
            return result_of(
                e,
                None,
                Some(format!("cannot create {}: {err}", log.display())),
                false,
            )
        }
    };
    let mut cmd = Command::new(&o.exe);
    cmd.arg("run")
        .args(["--task", e.task.as_str()])
        .args(["--env-vehicles", &e.env_vehicles.to_string()])
        .args(["--seed", &e.seed.to_string()])
        .arg("--out")
        .arg(&dir)
        .arg("--quiet")
        .args(&o.run_args)
        .args(&o.channels[e.channel].args);
    if let Some(m) = memory {
        cmd.arg("--memory")
            .arg(m)
            .args(["--memory-writeback", "never"]);
    }
    let stderr = file.try_clone();
    cmd.stdin(Stdio::null()).stdout(file);
    if let Ok(f) = stderr {
        cmd.stderr(f);
    }
    let status = match cmd.spawn() {
        Ok(mut child) => loop {
            match child.try_wait() {
                Ok(Some(s)) => break Ok(s),
                Ok(None) if shutdown.is_triggered() => {
                    // Tell the child itself (a terminal's Ctrl-C reached it already, a
                    // `kill` of ours did not) and give it time to stop its fleet: a
                    // SIGKILL would leave the fleet's process groups behind.
                    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
                    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
                    let deadline = Instant::now() + Duration::from_secs(30);
                    while Instant::now() < deadline {
                        if let Ok(Some(_)) = child.try_wait() {
                            return interrupted(e);
                        }
                        std::thread::sleep(Duration::from_millis(100));
                    }
                    let _ = child.kill();
                    let _ = child.wait();
                    return interrupted(e);
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(100)),
                Err(err) => break Err(err),
            }
        },
        Err(err) => Err(err),
    };
    let summary = read_summary(&dir);
    let failure = match &status {
        Err(err) => Some(format!("cannot run {}: {err}", o.exe.display())),
        Ok(s) if summary.is_none() => Some(format!("{s}: {}", last_error(&log))),
        Ok(_) => None,
    };
    result_of(e, summary, failure, false)
}

/// The progress bar on standard error.
struct Bar {
    line: StatusLine,
    total: usize,
    started: Instant,
}

impl Bar {
    fn draw(&mut self, done: usize, fresh: usize, failed: usize, force: bool) {
        if !force && !self.line.due() {
            return;
        }
        let elapsed = self.started.elapsed().as_secs_f64();
        let left = self.total - done;
        let eta = if fresh > 0 {
            fmt_secs(elapsed / fresh as f64 * left as f64)
        } else {
            "?".to_owned()
        };
        let width = 30;
        let filled = (done * width).checked_div(self.total).unwrap_or(width);
        self.line.draw(&format!(
            "[{}{}] {done}/{} episodes, {failed} not successful  elapsed {}  ETA {eta}",
            "#".repeat(filled),
            ".".repeat(width - filled),
            self.total,
            fmt_secs(elapsed)
        ));
    }

    fn say(&self, text: &str) {
        self.line.message(text);
    }
}

fn fmt_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s / 60 % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

/// Runs the evaluation to the end (or an interrupt) and writes its files.
pub fn eval(o: &EvalOptions, shutdown: &Shutdown) -> Result<EvalReport> {
    let started = Instant::now();
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("cannot create {}", o.out.display()))?;
    check_manifest(o)?;
    let mut densities = o.densities.clone();
    let mut seen = std::collections::BTreeSet::new();
    densities.retain(|n| seen.insert(*n));
    let mut all = Vec::new();
    for &task in &o.tasks {
        for &env_vehicles in &densities {
            for (channel, variant) in o.channels.iter().enumerate() {
                for &seed in &o.seeds {
                    all.push(Episode {
                        task,
                        env_vehicles,
                        seed,
                        channel,
                        channel_label: variant.label.clone(),
                    });
                }
            }
        }
    }
    // This shard's part: every N-th episode of the whole list, which every shard
    // builds alike.
    if let Some(shard) = o.shard {
        all = all
            .into_iter()
            .enumerate()
            .filter(|(i, _)| shard_of(*i, shard.count) == shard.index)
            .map(|(_, e)| e)
            .collect();
    }
    let mut results: Vec<EpisodeResult> = Vec::new();
    let mut queue = VecDeque::new();
    for e in &all {
        match read_summary(&e.dir(&o.out)) {
            Some(s) if s.verdict != "aborted" && e.is(&s) => {
                results.push(result_of(e, Some(s), None, true))
            }
            _ => queue.push_back(e.clone()),
        }
    }
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(o.out.join("episodes.jsonl"))
        .with_context(|| format!("cannot open {}", o.out.join("episodes.jsonl").display()))?;
    let jobs = o.jobs.max(1).min(queue.len().max(1));
    let mut bar = Bar {
        line: StatusLine::new(
            o.progress,
            Duration::from_millis(500),
            Duration::from_secs(30),
        ),
        total: all.len(),
        started,
    };
    if !results.is_empty() {
        bar.say(&format!(
            "{} of {} episodes already have results in {}: not run again",
            results.len(),
            all.len(),
            o.out.display()
        ));
    }
    // Each slot's own copy of the memory (a store serves one process at a time).
    let mut memories: Vec<Option<PathBuf>> = Vec::new();
    for slot in 0..jobs {
        memories.push(match &o.memory {
            Some(src) => {
                anyhow::ensure!(
                    src.is_file(),
                    "no memory at {}: fill it with `convoy memory seed` (`--profile reference` for the reference's scene text), or evaluate zero-shot with --few-shot 0",
                    src.display()
                );
                let dst = o.out.join("memory").join(format!("slot{slot}.redb"));
                if let Some(d) = dst.parent() {
                    std::fs::create_dir_all(d)?;
                }
                std::fs::copy(src, &dst).with_context(|| {
                    format!(
                        "cannot copy the memory {} to {}",
                        src.display(),
                        dst.display()
                    )
                })?;
                Some(dst)
            }
            None => None,
        });
    }
    let queue = Arc::new(Mutex::new(queue));
    let (tx, rx) = mpsc::channel::<EpisodeResult>();
    let mut workers = Vec::new();
    for memory in memories {
        let (queue, tx, o, shutdown) = (queue.clone(), tx.clone(), o.clone(), shutdown.clone());
        workers.push(std::thread::spawn(move || loop {
            if shutdown.is_triggered() {
                return;
            }
            let next = queue.lock().ok().and_then(|mut q| q.pop_front());
            let Some(e) = next else {
                return;
            };
            let r = run_one(&o, &e, memory.as_deref(), &shutdown);
            if tx.send(r).is_err() {
                return;
            }
        }));
    }
    drop(tx);
    let mut fresh = 0;
    let not_ok = |rs: &[EpisodeResult]| rs.iter().filter(|r| r.outcome != "success").count();
    bar.draw(results.len(), fresh, not_ok(&results), true);
    loop {
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(r) if r.outcome == "interrupted" => {}
            Ok(r) => {
                fresh += 1;
                if let Ok(line) = serde_json::to_string(&r) {
                    let _ = writeln!(log, "{line}");
                    let _ = log.flush();
                }
                if r.outcome == "crashed" {
                    bar.say(&format!(
                        "episode {} at {} env. vehicles, seed {} crashed: {}",
                        r.task,
                        r.env_vehicles,
                        r.seed,
                        r.detail.as_deref().unwrap_or("")
                    ));
                }
                results.push(r);
                // A terminal sees every episode; a log a line every 30 s.
                let tty = bar.line.tty();
                bar.draw(results.len(), fresh, not_ok(&results), tty);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                bar.draw(results.len(), fresh, not_ok(&results), false)
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    for w in workers {
        let _ = w.join();
    }
    bar.draw(results.len(), fresh, not_ok(&results), true);
    bar.line.finish();
    results.sort_by(|a, b| {
        (a.task.as_str(), a.env_vehicles, &a.channel, a.seed).cmp(&(
            b.task.as_str(),
            b.env_vehicles,
            &b.channel,
            b.seed,
        ))
    });
    let table = Table {
        tasks: &o.tasks,
        densities: &densities,
        channels: &o.channels,
        seeds: &o.seeds,
        backend: &o.backend,
        run_args: &o.run_args,
    };
    let complete = results.len() == all.len();
    let report = table.write(
        &o.out,
        &results,
        complete,
        Elapsed::Ran(started.elapsed()),
        |m| bar.say(m),
    )?;
    Ok(report)
}

/// What an evaluation's files are drawn from.
#[derive(Debug, Clone, Copy)]
pub struct Table<'a> {
    pub tasks: &'a [TaskKind],
    pub densities: &'a [u32],
    pub channels: &'a [ChannelVariant],
    pub seeds: &'a [u64],
    pub backend: &'a str,
    pub run_args: &'a [String],
}

/// The time an evaluation's table reports.
#[derive(Debug, Clone, Copy)]
pub enum Elapsed {
    /// It ran its episodes for this long.
    Ran(std::time::Duration),
    /// Merged from this many parts, whose wall times sum to this many seconds.
    Merged { parts: usize, sum_s: f64 },
}

impl Table<'_> {
    /// Writes `eval.json`, `eval.md` and the plots of `results` into `out`.
    pub fn write(
        &self,
        out: &Path,
        results: &[EpisodeResult],
        complete: bool,
        elapsed: Elapsed,
        warn: impl Fn(&str),
    ) -> Result<EvalReport> {
        let (wall_time_s, merged_parts) = match elapsed {
            Elapsed::Ran(d) => (d.as_secs_f64(), 0),
            Elapsed::Merged { parts, sum_s } => (sum_s, parts),
        };
        let mut report = EvalReport {
            complete,
            backend: self.backend.to_owned(),
            run_args: self.run_args.to_vec(),
            seeds: self.seeds.to_vec(),
            rows: rows(self.tasks, self.densities, self.channels, results),
            crashed: results
                .iter()
                .filter(|r| r.outcome == "crashed")
                .cloned()
                .collect(),
            wall_time_s: round(wall_time_s, 1),
            merged_parts,
            plots: Vec::new(),
        };
        let plot_dir = out.join("plots");
        std::fs::create_dir_all(&plot_dir)?;
        for t in self.tasks {
            let groups: Vec<(String, Vec<f64>)> = self
                .densities
                .iter()
                .map(|&n| {
                    let speeds = results
                        .iter()
                        .filter(|r| r.task == t.as_str() && r.env_vehicles == n)
                        .filter_map(|r| r.mean_speed_mps)
                        .collect();
                    (format!("{n} env. vehicles"), speeds)
                })
                .collect();
            match plots::histogram(
                &format!(
                    "Mean convoy speed per episode: {}, {}",
                    t.as_str(),
                    self.backend
                ),
                "mean convoy speed of an episode (m/s)",
                &groups,
                0.25,
                &plot_dir.join(format!("speed_{}", t.as_str())),
            ) {
                Ok(files) => report.plots.extend(files),
                Err(e) => warn(&format!(
                    "warning: cannot draw the speed plot of {}: {e:#}",
                    t.as_str()
                )),
            }
        }
        match crate::plots::loss_plots(&report.rows, self.backend, &plot_dir) {
            Ok(files) => report.plots.extend(files),
            Err(e) => warn(&format!("warning: cannot draw the channel plots: {e:#}")),
        }
        let json = serde_json::to_string_pretty(&report)? + "\n";
        std::fs::write(out.join("eval.json"), json)
            .with_context(|| format!("cannot write {}", out.join("eval.json").display()))?;
        std::fs::write(out.join("eval.md"), markdown(&report))
            .with_context(|| format!("cannot write {}", out.join("eval.md").display()))?;
        Ok(report)
    }
}

/// The tasks `--task` names: one, a list, or `all`.
pub fn parse_tasks(text: &str) -> Result<Vec<TaskKind>> {
    if text == "all" {
        return Ok(TaskKind::TASKS.to_vec());
    }
    let mut out = Vec::new();
    for name in text.split(',').map(str::trim) {
        let t = TaskKind::parse_task(name).with_context(|| {
            format!("unknown task {name:?}: use avoid, join, leave, escort or all")
        })?;
        if !out.contains(&t) {
            out.push(t);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_and_tasks_parse() {
        assert_eq!(parse_seeds("1-5").unwrap(), vec![1, 2, 3, 4, 5]);
        assert_eq!(parse_seeds("3, 1,2-3").unwrap(), vec![1, 2, 3]);
        assert!(parse_seeds("5-1").is_err());
        assert!(parse_seeds("x").is_err());
        assert!(parse_seeds("").is_err());
        assert_eq!(parse_tasks("all").unwrap().len(), 4);
        assert_eq!(
            parse_tasks("join,leave,join").unwrap(),
            vec![TaskKind::Join, TaskKind::Leave]
        );
        assert!(parse_tasks("fly").is_err());
    }

    fn result(
        task: &str,
        n: u32,
        outcome: &str,
        speed: Option<f64>,
        done: Option<u64>,
    ) -> EpisodeResult {
        EpisodeResult {
            task: task.to_owned(),
            env_vehicles: n,
            seed: 1,
            channel: String::new(),
            outcome: outcome.to_owned(),
            detail: None,
            mean_speed_mps: speed,
            reference_average_speed_mps: speed.map(|v| v + 1.0),
            mean_position_error_m: speed.map(|_| 0.5),
            completion_step: done,
            steps: 100,
            fallbacks: 1,
            shield_vetoes: 3,
            lane_change_actions: [("model".to_owned(), 2), ("shield".to_owned(), 1)].into(),
            missed_commands: 0,
            wall_time_s: 1.0,
            resumed: false,
        }
    }

    #[test]
    fn rows_count_crashes_as_failures() {
        let rs = vec![
            result("join", 0, "success", Some(25.0), Some(300)),
            result("join", 0, "success", Some(24.0), Some(500)),
            result("join", 0, "crashed", None, None),
            result("join", 0, "timeout", Some(23.0), None),
            result("join", 20, "collision", Some(20.0), None),
        ];
        let rows = rows(
            &[TaskKind::Join],
            &[0, 20, 30],
            &[ChannelVariant::none()],
            &rs,
        );
        assert_eq!(rows.len(), 3);
        let r = &rows[0];
        assert_eq!(
            (r.episodes, r.successes, r.crashed, r.timeouts),
            (4, 2, 1, 1)
        );
        assert_eq!(r.success_rate, 0.5);
        assert_eq!(r.mean_speed_mps, Some(24.0));
        assert_eq!(r.mean_reference_average_speed_mps, Some(25.0));
        assert_eq!(r.mean_completion_steps, Some(400.0));
        assert_eq!(r.max_completion_steps, Some(500));
        assert_eq!(r.fallbacks, 4);
        assert_eq!(r.shield_vetoes, 12);
        assert_eq!((r.model_lane_changes, r.lane_changes), (8, 12));
        assert_eq!(rows[1].collisions, 1);
        assert_eq!((rows[2].episodes, rows[2].mean_speed_mps), (0, None));
        let report = EvalReport {
            complete: true,
            backend: "rules".to_owned(),
            run_args: vec![
                "--llm".into(),
                "rules".into(),
                "--graph-term".into(),
                "shaped".into(),
            ],
            seeds: vec![1, 2, 3],
            rows,
            crashed: vec![result("join", 0, "crashed", None, None)],
            wall_time_s: 3.0,
            merged_parts: 0,
            plots: Vec::new(),
        };
        let md = markdown(&report);
        assert!(md.contains("\nWall time 3 s.\n"), "{md}");
        let merged = markdown(&EvalReport {
            wall_time_s: 2014.4,
            merged_parts: 2,
            ..report
        });
        assert!(
            merged.contains("\nWall time 2014 s: the 2 parts' wall times, summed.\n"),
            "{merged}"
        );
        assert!(md.contains("seeds 1-3"), "{md}");
        assert!(
            md.contains("Every episode: `convoy run --llm rules --graph-term shaped`."),
            "{md}"
        );
        assert!(
            md.contains(
                "| join | 0 | 4 | 50.0 % | 0 | 1 | 1 | 24.00 | 25.00 | 0.500 | 400.0 | 500 | 4 | 12 | 8 / 12 | 0 |"
            ),
            "{md}"
        );
        assert!(md.contains("## Crashed episodes"));
    }
}
