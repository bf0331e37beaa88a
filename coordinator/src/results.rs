//! The results folder of a run: `steps.csv` and `decisions.jsonl` written as the
//! reports arrive (so a crash loses nothing already seen), `summary.json` at the end.

use crate::memory::{Candidate, SceneWriter};
use anyhow::{Context, Result};
use convoy_proto::{DecisionSource, MemoryLookup, PromptLog, StepReport, Verdict};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The header of `steps.csv`.
pub const STEPS_HEADER: &str =
    "step,vehicle,x,y,lane,speed,planned_speed,target_lane,target_speed,position_error,task";
/// `road.csv`: the environment vehicles of every road frame (10 per simulated second).
pub const ROAD_HEADER: &str = "step,vehicle,x,y,lane,length";
/// `links.csv`: the V2V links of every road frame.
pub const LINKS_HEADER: &str = "step,a,b";

/// A collision as `summary.json` gives it.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct CollisionSummary {
    pub step: u64,
    pub vehicles: Vec<String>,
}

/// One convoy's verdict in `summary.json`.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct ConvoySummary {
    pub convoy: u32,
    pub verdict: String,
    pub detail: Option<String>,
    pub step: u64,
}

/// A verdict's name and detail, as `summary.json` writes them.
pub fn verdict_text(v: &Verdict) -> (&'static str, Option<String>) {
    match v {
        Verdict::Success => ("success", None),
        Verdict::Collision { step, vehicles } => (
            "collision",
            Some(format!(
                "step {step}: {}",
                vehicles
                    .iter()
                    .map(|v| v.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
        ),
        Verdict::Timeout { reason } => ("timeout", Some(reason.clone())),
        Verdict::Aborted { reason } => ("aborted", Some(reason.clone())),
    }
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Summary {
    pub task: String,
    /// The CAV the task is about (join: the joining one, leave: the leaving one,
    /// escort: the protected one); `null` for avoid.
    pub task_vehicle: Option<String>,
    pub seed: u64,
    pub env_vehicles: u32,
    pub cavs: u32,
    pub backend: String,
    pub beacon_every: u32,
    /// The safety additions beyond the paper were on (`--shield`).
    pub shield: bool,
    /// How the graph term combined the neighbour errors: `mean` (the authors' code) or
    /// `sum` (the paper's equation); summaries from before the choice existed: `mean`.
    #[serde(default = "mean")]
    pub graph_term: String,
    /// `default` (ours) or `reference` (the authors' code where ours differs);
    /// summaries from before profiles: `default`.
    #[serde(default = "default_profile")]
    pub profile: String,
    /// How the run differs from the default profile: the planner switches by name and
    /// the scenario's preset fields as `field = value` (empty: the default profile).
    #[serde(default)]
    pub switches: Vec<String>,
    /// How the run's bus was secured: `mtls` (the default: Zenoh's mutual TLS, a CA and
    /// a certificate per process made for the run, access control per certificate) or
    /// `insecure` (plain TCP, anyone who reaches the endpoint is in: `--insecure`, and
    /// summaries from before it).
    #[serde(default = "insecure")]
    pub security: String,
    /// Whether every beacon was signed by its vehicle and checked by its receivers
    /// (`--sign-beacons`).
    #[serde(default)]
    pub signed_beacons: bool,
    pub success: bool,
    /// `success`, `collision`, `timeout` or `aborted`.
    pub verdict: String,
    pub verdict_detail: Option<String>,
    pub collision: Option<CollisionSummary>,
    pub degraded: bool,
    pub steps: u64,
    /// join, leave, escort: the first step at which the success criterion held (the
    /// episode ends there); `null` otherwise.
    pub completion_step: Option<u64>,
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    pub mean_speed_mps: f64,
    /// The authors' "average speed" (their Fig. 4; `sumo/mutilEnv.py`): per CAV a
    /// running value, the first step's speed and then `round((a + speed) / 2, 2)` every
    /// step, so mostly the last few steps' speed; here its mean over the CAVs (`null`
    /// without rows or in summaries from before it).
    #[serde(default)]
    pub reference_average_speed_mps: Option<f64>,
    /// That running value per CAV at the episode's end.
    #[serde(default)]
    pub reference_average_speeds: BTreeMap<String, f64>,
    pub mean_position_error_m: f64,
    pub decisions: u64,
    /// Decisions by source (`model`, `checker`, `fallback`, `skipped`, `rules`, `replay`).
    pub decision_sources: BTreeMap<String, u64>,
    /// Decisions where the model gave nothing usable and the rules decided.
    pub fallbacks: u64,
    /// Applied LEFT and RIGHT actions by who chose them: the decision's source, or
    /// `shield` where the shield put one in place of what was asked (whether a task's
    /// manoeuvre came from the model; skipped decisions apply nothing new).
    #[serde(default)]
    pub lane_change_actions: BTreeMap<String, u64>,
    /// Decisions whose action the shield replaced as unsafe (`shield` in
    /// `decisions.jsonl` says what was asked and why).
    #[serde(default)]
    pub shield_vetoes: u64,
    /// `--realtime`: the wall-clock factor the bridge paced the steps to; `null` in
    /// lockstep.
    #[serde(default)]
    pub realtime: Option<f64>,
    /// Steps between the scene a decision was asked about and the step it was applied
    /// at (0 in lockstep), over the decisions that were not skipped.
    #[serde(default)]
    pub decision_age_steps: LatencySummary,
    /// Real time: decision steps that found the CAV's previous request still running.
    #[serde(default)]
    pub decision_overruns: u64,
    /// Real time: steps the bridge finished after their wall-clock slot.
    #[serde(default)]
    pub late_steps: u64,
    /// Requests to a model, checker re-prompts and retries included.
    pub llm_calls: u64,
    /// Decision latency over the decisions that were not skipped, ms.
    pub decision_latency_ms: LatencySummary,
    /// Prompt tokens per decision that asked a model, and of those the ones the model
    /// kept from its previous prompt (its KV cache) instead of reading them again.
    #[serde(default)]
    pub prompt_tokens: LatencySummary,
    #[serde(default)]
    pub cached_tokens: LatencySummary,
    /// Model decisions the memory answered (with its examples; none from an empty pool).
    pub memory_hits: u64,
    /// Model decisions that went zero-shot because the memory was down, slow or failed.
    pub memory_misses: u64,
    /// What the write-back policy did after the episode (`null` without the memory).
    pub memory_writeback: Option<WritebackSummary>,
    pub missed_commands: u64,
    pub missed_commands_by_vehicle: BTreeMap<String, u64>,
    pub malformed_messages: u64,
    /// Those, by reason (`too_large`, `undecodable`, `wrong_sender`, `bad_signature`;
    /// reasons with none left out), summed over the bridge, the agents and this
    /// coordinator.
    #[serde(default)]
    pub malformed_by_reason: BTreeMap<String, u64>,
    pub beacons_missed: u64,
    /// The radio channel's faults the run had (`{}`-like defaults: range only).
    #[serde(default)]
    pub channel: serde_json::Value,
    /// Per receiving CAV: beacons the channel delivered, dropped (in range but lost,
    /// cut or partitioned), and that its agent discarded as on no roster.
    #[serde(default)]
    pub beacons_delivered: BTreeMap<String, u64>,
    #[serde(default)]
    pub beacons_dropped: BTreeMap<String, u64>,
    #[serde(default)]
    pub beacons_discarded: BTreeMap<String, u64>,
    /// Every convoy's own verdict (one entry with one convoy).
    #[serde(default)]
    pub convoys: Vec<ConvoySummary>,
    /// Wall time between consecutive step reports, ms.
    #[serde(default)]
    pub step_ms_p50: f64,
    #[serde(default)]
    pub step_ms_p99: f64,
    /// Samples the agents' subscriber callbacks received, per CAV and step.
    #[serde(default)]
    pub messages_per_cav_step: f64,
    /// Messages the bridge refused, by reason (`command_too_fast`, …): they were
    /// decoded but break what the protocol allows, and the CAV went on without them.
    #[serde(default)]
    pub refused: BTreeMap<String, u64>,
    pub steps_per_s: f64,
    pub child_failures: Vec<String>,
}

fn mean() -> String {
    "mean".to_owned()
}

/// One step of the authors' running "average speed" (`sumo/mutilEnv.py`:
/// `aver_speeds[i] = round((aver_speeds[i] + cv.speed) / 2, 2)`, started at the CAV's
/// first speed).
pub fn reference_running_speed(running: f64, speed: f64) -> f64 {
    round((running + speed) / 2.0, 2)
}

fn default_profile() -> String {
    "default".to_owned()
}

fn insecure() -> String {
    "insecure".to_owned()
}

/// The write-back of an episode.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize, PartialEq, Eq)]
pub struct WritebackSummary {
    /// `success`, `never` or `always`.
    pub policy: String,
    /// Decisions offered to the memory (every Nth eligible one).
    pub offered: u64,
    pub added: u64,
    /// Offered experiences that updated one with the same description.
    pub replaced: u64,
    pub rejected: u64,
    /// Why the write-back failed, if it did: `added`, `replaced` and `rejected` count
    /// what was acknowledged before; all that was offered is in `writeback.jsonl`.
    pub error: Option<String>,
}

/// p50, p95 and max of a set of latencies, ms (zeros for none).
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize)]
pub struct LatencySummary {
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
}

impl LatencySummary {
    /// Nearest-rank percentiles of `ms`.
    pub fn of(ms: &[f64]) -> Self {
        use convoy_node::stats::percentile;
        Self {
            p50: round(percentile(ms, 0.5), 3),
            p95: round(percentile(ms, 0.95), 3),
            max: round(percentile(ms, 1.0), 3),
        }
    }
}

/// What the run is, for the summary.
#[derive(Debug, Clone)]
pub struct RunMeta {
    pub task: String,
    pub task_vehicle: Option<String>,
    pub seed: u64,
    pub env_vehicles: u32,
    pub cavs: u32,
    pub backend: String,
    pub beacon_every: u32,
    pub shield: bool,
    pub graph_term: String,
    pub profile: String,
    pub switches: Vec<String>,
    /// `mtls` or `insecure`.
    pub security: String,
    pub signed_beacons: bool,
    /// The channel settings, as `summary.json` gives them.
    pub channel: serde_json::Value,
    /// `--realtime`: the wall-clock factor; `None` in lockstep.
    pub realtime: Option<f64>,
}

/// Writes a run's files as its reports arrive.
#[derive(Debug)]
pub struct Recorder {
    dir: PathBuf,
    steps: BufWriter<File>,
    decisions: BufWriter<File>,
    /// The environment vehicles of the road frames (`road.csv`) and their links
    /// (`links.csv`), for the road animation.
    road: BufWriter<File>,
    links: BufWriter<File>,
    rows: u64,
    speed_sum: f64,
    /// The authors' running "average speed" per CAV ([`Summary::reference_average_speed_mps`]).
    running_speeds: BTreeMap<String, f64>,
    error_sum: f64,
    steps_seen: u64,
    last_step: Option<u64>,
    decision_count: u64,
    sources: BTreeMap<String, u64>,
    lane_changes: BTreeMap<String, u64>,
    llm_calls: u64,
    latencies_ms: Vec<f64>,
    prompt_tokens: Vec<f64>,
    cached_tokens: Vec<f64>,
    memory_hits: u64,
    memory_misses: u64,
    candidates: Vec<Candidate>,
    /// How the candidates' texts are written: the run's scene format.
    writer: SceneWriter,
    missed: BTreeMap<String, u64>,
    malformed: convoy_proto::MalformedCounts,
    own_malformed: convoy_proto::MalformedCounts,
    beacons_missed: u64,
    beacons: Vec<convoy_proto::BeaconCount>,
    convoys: Vec<convoy_proto::ConvoyResult>,
    /// When each step's report arrived.
    arrivals: Vec<std::time::Instant>,
    samples: u64,
    refused: BTreeMap<String, u64>,
    shield_vetoes: u64,
    /// Real time: every applied decision's age, steps.
    ages: Vec<f64>,
    overruns: u64,
    late_steps: u64,
}

fn create(path: &Path) -> Result<BufWriter<File>> {
    Ok(BufWriter::new(File::create(path).with_context(|| {
        format!("cannot create {}", path.display())
    })?))
}

impl Recorder {
    pub fn create(dir: &Path, writer: SceneWriter) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut steps = create(&dir.join("steps.csv"))?;
        writeln!(steps, "{STEPS_HEADER}")?;
        let mut road = create(&dir.join("road.csv"))?;
        writeln!(road, "{ROAD_HEADER}")?;
        let mut links = create(&dir.join("links.csv"))?;
        writeln!(links, "{LINKS_HEADER}")?;
        Ok(Self {
            dir: dir.to_owned(),
            steps,
            decisions: create(&dir.join("decisions.jsonl"))?,
            road,
            links,
            rows: 0,
            speed_sum: 0.0,
            running_speeds: BTreeMap::new(),
            error_sum: 0.0,
            steps_seen: 0,
            last_step: None,
            decision_count: 0,
            sources: BTreeMap::new(),
            lane_changes: BTreeMap::new(),
            llm_calls: 0,
            latencies_ms: Vec::new(),
            prompt_tokens: Vec::new(),
            cached_tokens: Vec::new(),
            memory_hits: 0,
            memory_misses: 0,
            candidates: Vec::new(),
            writer,
            missed: BTreeMap::new(),
            malformed: Default::default(),
            own_malformed: Default::default(),
            beacons_missed: 0,
            refused: BTreeMap::new(),
            shield_vetoes: 0,
            ages: Vec::new(),
            overruns: 0,
            late_steps: 0,
            beacons: Vec::new(),
            convoys: Vec::new(),
            arrivals: Vec::new(),
            samples: 0,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn steps_seen(&self) -> u64 {
        self.steps_seen
    }

    /// The mean convoy speed so far.
    pub fn mean_speed(&self) -> f64 {
        if self.rows == 0 {
            0.0
        } else {
            self.speed_sum / self.rows as f64
        }
    }

    /// Wall time between consecutive step reports, ms.
    fn step_ms(&self) -> Vec<f64> {
        self.arrivals
            .windows(2)
            .map(|w| (w[1] - w[0]).as_secs_f64() * 1000.0)
            .collect()
    }

    /// Counts payloads the coordinator itself dropped (bad reports).
    pub fn count_malformed(&mut self, counts: convoy_proto::MalformedCounts) {
        self.own_malformed = counts;
    }

    /// Appends one step report.
    pub fn record(&mut self, r: &StepReport) -> Result<()> {
        self.malformed = self.malformed.max(r.malformed);
        self.beacons_missed = self.beacons_missed.max(r.beacons_missed);
        if !r.beacons.is_empty() {
            self.beacons.clone_from(&r.beacons);
        }
        if !r.convoys.is_empty() {
            self.convoys.clone_from(&r.convoys);
        }
        self.samples = self.samples.max(r.samples);
        self.overruns = self.overruns.max(r.decision_overruns);
        self.late_steps = self.late_steps.max(r.late_steps);
        for (why, n) in &r.refused {
            let c = self.refused.entry(why.clone()).or_default();
            *c = (*c).max(*n);
        }
        if r.rows.is_empty() {
            return Ok(());
        }
        self.steps_seen += 1;
        self.last_step = Some(r.step);
        if let Some(frame) = &r.road {
            for v in &frame.env {
                writeln!(
                    self.road,
                    "{},{},{:.4},{:.4},{},{:.2}",
                    r.step, v.vehicle, v.x, v.y, v.lane, v.length
                )?;
            }
            for (a, b) in &frame.links {
                writeln!(self.links, "{},{a},{b}", r.step)?;
            }
        }
        self.arrivals.push(std::time::Instant::now());
        for row in &r.rows {
            writeln!(
                self.steps,
                "{},{},{:.4},{:.4},{},{:.4},{:.4},{},{:.4},{:.4},{}",
                r.step,
                row.vehicle,
                row.x,
                row.y,
                row.lane,
                row.speed,
                row.planned_speed,
                row.target_lane,
                row.target_speed,
                row.position_error,
                row.task.as_str()
            )?;
            self.rows += 1;
            self.speed_sum += row.speed;
            let a = self.running_speeds.entry(row.vehicle.to_string());
            let a = a.or_insert(row.speed);
            *a = reference_running_speed(*a, row.speed);
            self.error_sum += row.position_error;
            if row.missed {
                *self.missed.entry(row.vehicle.to_string()).or_default() += 1;
            }
        }
        for d in &r.decisions {
            let line = serde_json::json!({
                "step": d.step,
                "vehicle": d.vehicle.as_str(),
                "backend": d.backend,
                "action": d.action.id(),
                "action_name": d.action.name(),
                "reasoning": d.reasoning,
                "latency_ms": (d.latency_ms * 1000.0).round() / 1000.0,
                "model": d.model,
                "raw_action": d.raw_action,
                "source": d.source.as_str(),
                "fallback_reason": d.fallback_reason,
                "response": d.response,
                "prompt": match &d.prompt {
                    None => serde_json::Value::Null,
                    Some(PromptLog::Full(msgs)) => serde_json::to_value(msgs)?,
                    Some(PromptLog::Hash(_)) => serde_json::Value::Null,
                },
                "prompt_hash": match &d.prompt {
                    Some(PromptLog::Hash(h)) => serde_json::json!(h),
                    _ => serde_json::Value::Null,
                },
                "prompt_tokens": d.prompt_tokens,
                "cached_tokens": d.cached_tokens,
                "completion_tokens": d.completion_tokens,
                "llm_calls": d.llm_calls,
                "scores": d.scores,
                "scene": d.scene,
                "memory": d.memory,
                "shield": d.shield,
                "age_steps": d.age_steps,
                "rules_action": d.rules_action.map(|a| a.id()),
                "calibrated": d.calibrated,
            });
            writeln!(self.decisions, "{line}")?;
            self.decision_count += 1;
            *self
                .sources
                .entry(d.source.as_str().to_owned())
                .or_default() += 1;
            self.llm_calls += u64::from(d.llm_calls);
            if d.shield.is_some() {
                self.shield_vetoes += 1;
            }
            if d.source != DecisionSource::Skipped
                && matches!(
                    d.action,
                    convoy_proto::Action::Left | convoy_proto::Action::Right
                )
            {
                let who = if d.shield.is_some() {
                    "shield"
                } else {
                    d.source.as_str()
                };
                *self.lane_changes.entry(who.to_owned()).or_default() += 1;
            }
            if d.source != DecisionSource::Skipped {
                self.ages.push(d.age_steps as f64);
            }
            if d.source != DecisionSource::Skipped {
                self.latencies_ms.push(d.latency_ms);
            }
            if d.llm_calls > 0 {
                self.prompt_tokens.push(f64::from(d.prompt_tokens));
                self.cached_tokens.push(f64::from(d.cached_tokens));
            }
            match d.memory {
                MemoryLookup::NotAsked => {}
                MemoryLookup::Hit { .. } => self.memory_hits += 1,
                MemoryLookup::Miss { .. } => self.memory_misses += 1,
            }
            if let Some(c) = Candidate::of(d, &self.writer) {
                self.candidates.push(c);
            }
        }
        Ok(())
    }

    /// The decisions seen so far that the memory could take.
    pub fn take_candidates(&mut self) -> Vec<Candidate> {
        std::mem::take(&mut self.candidates)
    }

    /// Flushes the files and writes `summary.json`.
    #[allow(clippy::too_many_arguments)]
    pub fn finish(
        mut self,
        meta: &RunMeta,
        verdict: &Verdict,
        dt: f64,
        wall_time_s: f64,
        loop_time_s: f64,
        child_failures: Vec<String>,
        memory_writeback: Option<WritebackSummary>,
    ) -> Result<Summary> {
        self.steps.flush().context("cannot write steps.csv")?;
        self.road.flush().context("cannot write road.csv")?;
        self.links.flush().context("cannot write links.csv")?;
        self.decisions
            .flush()
            .context("cannot write decisions.jsonl")?;
        let (name, detail) = verdict_text(verdict);
        let collision = match verdict {
            Verdict::Collision { step, vehicles } => Some(CollisionSummary {
                step: *step,
                vehicles: vehicles.iter().map(ToString::to_string).collect(),
            }),
            _ => None,
        };
        let missed: u64 = self.missed.values().sum();
        let step_ms = self.step_ms();
        let summary = Summary {
            task: meta.task.clone(),
            task_vehicle: meta.task_vehicle.clone(),
            seed: meta.seed,
            env_vehicles: meta.env_vehicles,
            cavs: meta.cavs,
            backend: meta.backend.clone(),
            beacon_every: meta.beacon_every,
            shield: meta.shield,
            graph_term: meta.graph_term.clone(),
            profile: meta.profile.clone(),
            switches: meta.switches.clone(),
            security: meta.security.clone(),
            signed_beacons: meta.signed_beacons,
            success: matches!(verdict, Verdict::Success),
            verdict: name.to_owned(),
            verdict_detail: detail,
            collision,
            degraded: missed > 0 || self.beacons_missed > 0,
            steps: self.steps_seen,
            completion_step: self
                .last_step
                .filter(|_| meta.task != "avoid" && matches!(verdict, Verdict::Success)),
            sim_time_s: round(self.steps_seen as f64 * dt, 3),
            wall_time_s: round(wall_time_s, 3),
            mean_speed_mps: round(self.mean_speed(), 4),
            reference_average_speed_mps: (!self.running_speeds.is_empty()).then(|| {
                round(
                    self.running_speeds.values().sum::<f64>() / self.running_speeds.len() as f64,
                    4,
                )
            }),
            reference_average_speeds: self.running_speeds.clone(),
            mean_position_error_m: round(
                if self.rows == 0 {
                    0.0
                } else {
                    self.error_sum / self.rows as f64
                },
                4,
            ),
            decisions: self.decision_count,
            fallbacks: self.sources.get("fallback").copied().unwrap_or(0),
            shield_vetoes: self.shield_vetoes,
            lane_change_actions: self.lane_changes,
            realtime: meta.realtime,
            decision_age_steps: LatencySummary::of(&self.ages),
            decision_overruns: self.overruns,
            late_steps: self.late_steps,
            decision_sources: self.sources,
            llm_calls: self.llm_calls,
            decision_latency_ms: LatencySummary::of(&self.latencies_ms),
            prompt_tokens: LatencySummary::of(&self.prompt_tokens),
            cached_tokens: LatencySummary::of(&self.cached_tokens),
            memory_hits: self.memory_hits,
            memory_misses: self.memory_misses,
            memory_writeback,
            missed_commands: missed,
            missed_commands_by_vehicle: self.missed,
            malformed_messages: self.malformed.plus(self.own_malformed).total(),
            malformed_by_reason: self
                .malformed
                .plus(self.own_malformed)
                .by_reason()
                .into_iter()
                .map(|(why, n)| (why.to_owned(), n))
                .collect(),
            refused: self.refused,
            beacons_missed: self.beacons_missed,
            channel: meta.channel.clone(),
            step_ms_p50: round(convoy_node::stats::percentile(&step_ms, 0.5), 3),
            step_ms_p99: round(convoy_node::stats::percentile(&step_ms, 0.99), 3),
            messages_per_cav_step: round(
                self.samples as f64 / (f64::from(meta.cavs.max(1)) * self.steps_seen.max(1) as f64),
                2,
            ),
            convoys: self
                .convoys
                .iter()
                .map(|c| {
                    let (verdict, detail) = verdict_text(&c.verdict);
                    ConvoySummary {
                        convoy: c.convoy,
                        verdict: verdict.to_owned(),
                        detail,
                        step: c.step,
                    }
                })
                .collect(),
            beacons_delivered: self
                .beacons
                .iter()
                .map(|c| (c.vehicle.to_string(), c.delivered))
                .collect(),
            beacons_dropped: self
                .beacons
                .iter()
                .map(|c| (c.vehicle.to_string(), c.dropped))
                .collect(),
            beacons_discarded: self
                .beacons
                .iter()
                .map(|c| (c.vehicle.to_string(), c.discarded))
                .collect(),
            steps_per_s: round(
                if loop_time_s > 0.0 {
                    self.steps_seen as f64 / loop_time_s
                } else {
                    0.0
                },
                1,
            ),
            child_failures,
        };
        let path = self.dir.join("summary.json");
        let text = serde_json::to_string_pretty(&summary)?;
        std::fs::write(&path, text + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(summary)
    }
}

pub use convoy_node::stats::round;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_average_speed_is_a_halving_running_value() {
        // Started at the first speed: 20, then 21, 22.5, 23.25 (rounded to 2 decimals
        // at each step), far from the mean of 22.
        let mut a = 20.0;
        for (speed, want) in [(20.0, 20.0), (22.0, 21.0), (24.0, 22.5), (24.0, 23.25)] {
            a = reference_running_speed(a, speed);
            assert_eq!(a, want);
        }
        assert_eq!(reference_running_speed(10.0, 10.013), 10.01);
    }
}
