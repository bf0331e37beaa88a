//! The coordinator's side of the shared memory (SPEC §6): the memory flags of a run, the
//! write-back policy applied after an episode, and what `convoy memory seed` needs (the
//! store's tools themselves are `convoy-memory stats|export|import`, which `convoy
//! memory` hands on to).
//!
//! Write-back is a policy, never a prompt: `success` (the default) adds an episode's
//! decisions when it ended in success, `always` whatever the verdict, `never` keeps
//! the memory as it was (a study's fixed memory). Every `--memory-every`-th eligible
//! decision is added (5, as in the paper); eligible are the decisions the backend
//! answered itself (not `skipped`, not a `fallback` to the rules) with a scene and a
//! response that names the applied action.

use anyhow::{Context, Result};
use convoy_memory_client::{ClientError, EmbedderArgs, MemoryClient};
use convoy_prompt::{answer, prompt, reference, scene};
use convoy_proto::{
    AddReply, AddRequest, DecisionRecord, DecisionSource, NewExperience, Outcome, Provenance,
    SceneDescription, SceneFormat, TaskKind, VehicleId, Verdict,
};
use convoy_scenario::Scenario;
use std::path::PathBuf;
use std::time::Duration;

/// When an episode's decisions go into the memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Writeback {
    /// After an episode that ended in success.
    Success,
    /// Never: the memory stays as it was at the start.
    Never,
    /// After every episode, whatever its verdict (the outcome is recorded).
    Always,
}

impl Writeback {
    pub fn as_str(self) -> &'static str {
        match self {
            Writeback::Success => "success",
            Writeback::Never => "never",
            Writeback::Always => "always",
        }
    }
}

/// The memory flags of `convoy run` (and `convoy memory`).
#[derive(Debug, Clone, clap::Args)]
pub struct MemoryArgs {
    /// The memory store (default: $CONVOY_CACHE/memory.redb, or memory-reference.redb
    /// for the reference's scene text: one store per scene format).
    #[arg(long, env = "CONVOY_MEMORY")]
    pub memory: Option<PathBuf>,
    /// When the episode's decisions are added to the memory. Default: `success` when the
    /// run uses the memory (a model backend with --few-shot > 0); the memory is not
    /// started otherwise unless this is given.
    #[arg(long, value_enum)]
    pub memory_writeback: Option<Writeback>,
    /// Add every Nth eligible decision (the paper's 5).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    pub memory_every: u32,
    #[command(flatten)]
    pub embedder: EmbedderArgs,
}

impl MemoryArgs {
    /// The store's path, for texts in `format`.
    pub fn store(&self, format: SceneFormat) -> PathBuf {
        self.memory
            .clone()
            .unwrap_or_else(|| convoy_node::paths::memory_store(format))
    }
}

/// What the run does with the memory.
#[derive(Debug, Clone)]
pub struct MemoryPlan {
    pub store: PathBuf,
    /// The scene text of the run's prompts: the store's, and the write-back's.
    pub format: SceneFormat,
    pub writeback: Writeback,
    pub every: u32,
    /// The `convoy-memory` flags for its embedder.
    pub embedder_args: Vec<String>,
}

impl MemoryPlan {
    /// The plan of a run whose agents ask the memory (`retrieves`) or not, in scene text
    /// `format`; `None` when the run needs no memory at all.
    pub fn of(args: &MemoryArgs, retrieves: bool, format: SceneFormat) -> Option<Self> {
        let writeback = match (args.memory_writeback, retrieves) {
            (Some(w), _) => w,
            (None, true) => Writeback::Success,
            (None, false) => return None,
        };
        if !retrieves && writeback == Writeback::Never {
            return None;
        }
        Some(Self {
            store: args.store(format),
            format,
            writeback,
            every: args.memory_every,
            embedder_args: args.embedder.to_args(),
        })
    }
}

/// How a run's decisions become the texts of experiences: in the run's scene format,
/// as its agents wrote their prompts (a prompt shows an example's human message beside
/// the present scene's).
#[derive(Debug, Clone)]
pub enum SceneWriter {
    /// Our scene text and human message.
    Ours,
    /// The reference's: its human message holds the task's intentions, whose mission
    /// (desired lane, escort slot) is rebuilt from the scenario as the bridge assigns it.
    Reference { scenario: Box<Scenario> },
}

impl SceneWriter {
    pub fn of(format: SceneFormat, sc: &Scenario) -> Self {
        match format {
            SceneFormat::Ours => SceneWriter::Ours,
            SceneFormat::Reference => SceneWriter::Reference {
                scenario: Box::new(sc.clone()),
            },
        }
    }

    pub fn format(&self) -> SceneFormat {
        match self {
            SceneWriter::Ours => SceneFormat::Ours,
            SceneWriter::Reference { .. } => SceneFormat::Reference,
        }
    }

    /// The description and the human message of `vehicle`'s decision on `desc`.
    pub fn texts(&self, vehicle: &VehicleId, desc: &SceneDescription) -> (String, String) {
        match self {
            SceneWriter::Ours => {
                let text = scene::text(desc);
                (text.clone(), prompt::human(&text, false))
            }
            SceneWriter::Reference { scenario } => {
                let a = convoy_sumo_bridge::tasks::assignment(scenario, vehicle, desc.task);
                let mission = prompt::Mission {
                    task: desc.task,
                    cavs: scenario.convoy.cavs,
                    comm_range: scenario.run.comm_range,
                    desired_lane: a.desired_lane,
                    slot: a.slot,
                    protected: a.protected,
                };
                let text = reference::scene_text(desc);
                let human = reference::human(&mission, &text, desc.lanes);
                (text, human)
            }
        }
    }
}

/// One decision that may go into the memory.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub task: TaskKind,
    pub description: String,
    pub human: String,
    pub response: String,
    pub record_step: u64,
    pub vehicle: convoy_proto::VehicleId,
    pub backend: String,
    pub action: convoy_proto::Action,
}

impl Candidate {
    /// The decision as an experience candidate, its texts written by `writer`, if it is
    /// eligible.
    pub fn of(d: &DecisionRecord, writer: &SceneWriter) -> Option<Self> {
        // Skipped decisions asked nobody; a fallback's text is the rules', not the
        // backend's answer; the adversary's are what not to do; a vetoed action was
        // unsafe (and is not the one applied).
        if matches!(
            d.source,
            DecisionSource::Skipped | DecisionSource::Fallback | DecisionSource::Adversary
        ) || d.shield.is_some()
        {
            return None;
        }
        let desc = d.scene.as_ref()?;
        // The response must name the action that was applied.
        if answer::parse(&d.reasoning).ok()? != d.action {
            return None;
        }
        let (description, human) = writer.texts(&d.vehicle, desc);
        Some(Self {
            task: desc.task,
            human,
            description,
            response: d.reasoning.clone(),
            record_step: d.step,
            vehicle: d.vehicle.clone(),
            backend: d.backend.clone(),
            action: d.action,
        })
    }
}

impl Candidate {
    /// A lane change in any task; in join, leave and escort any action but IDLE (the
    /// joiner's speeding up, the leaver's moving away).
    pub fn is_manoeuvre(&self) -> bool {
        match self.action {
            convoy_proto::Action::Left | convoy_proto::Action::Right => true,
            convoy_proto::Action::Idle => false,
            convoy_proto::Action::Accelerate | convoy_proto::Action::Decelerate => matches!(
                self.task,
                TaskKind::Join | TaskKind::Leave | TaskKind::Escort
            ),
        }
    }
}

/// The outcome of a verdict, as experiences record it.
pub fn outcome(v: &Verdict) -> Outcome {
    match v {
        Verdict::Success => Outcome::Success,
        Verdict::Collision { .. } => Outcome::Collision,
        Verdict::Timeout { .. } => Outcome::Timeout,
        Verdict::Aborted { .. } => Outcome::Aborted,
    }
}

/// The experiences `policy` adds from an episode's candidates: none unless the verdict
/// qualifies; then every `every`-th, in (step, vehicle) order, and with `manoeuvres`
/// every manoeuvre besides ([`Candidate::is_manoeuvre`]: the decisions a task turns on
/// are a few among hundreds, and every fifth would miss most of them).
pub fn select(
    mut candidates: Vec<Candidate>,
    policy: Writeback,
    every: u32,
    manoeuvres: bool,
    verdict: &Verdict,
    run: &str,
    episode: u32,
) -> Vec<NewExperience> {
    let qualifies = match policy {
        Writeback::Never => false,
        Writeback::Success => matches!(verdict, Verdict::Success),
        Writeback::Always => true,
    };
    if !qualifies {
        return Vec::new();
    }
    candidates.sort_by(|a, b| (a.record_step, &a.vehicle).cmp(&(b.record_step, &b.vehicle)));
    let outcome = outcome(verdict);
    candidates
        .into_iter()
        .enumerate()
        .filter(|(i, c)| {
            (*i as u64 + 1).is_multiple_of(u64::from(every.max(1)))
                || (manoeuvres && c.is_manoeuvre())
        })
        .map(|(_, c)| NewExperience {
            task: c.task,
            description: c.description,
            human: c.human,
            response: c.response,
            action: c.action,
            outcome,
            provenance: Provenance {
                run: run.to_owned(),
                episode,
                vehicle: c.vehicle,
                step: c.record_step,
                backend: c.backend,
            },
        })
        .collect()
}

/// Adds `experiences` through the run's memory service, in batches: the summed reply of
/// the batches that were acknowledged, and the error that stopped the rest, if any.
pub fn write_back(
    client: &MemoryClient,
    format: SceneFormat,
    experiences: Vec<NewExperience>,
) -> (AddReply, Option<ClientError>) {
    let mut total = AddReply {
        added: 0,
        replaced: 0,
        rejected: Vec::new(),
    };
    for (n, chunk) in experiences.chunks(WRITEBACK_BATCH).enumerate() {
        // Embedding takes ~0.1 s a description with minilm here, a remote embedder
        // up to its own timeout per request: give a batch ample time.
        let timeout = Duration::from_secs(60) + Duration::from_secs(2) * chunk.len() as u32;
        match client.add(
            &AddRequest {
                format,
                experiences: chunk.to_vec(),
            },
            timeout,
        ) {
            Ok(r) => {
                total.added += r.added;
                total.replaced += r.replaced;
                let base = u32::try_from(n * WRITEBACK_BATCH).unwrap_or(u32::MAX);
                total.rejected.extend(
                    r.rejected
                        .into_iter()
                        .map(|(i, why)| (base.saturating_add(i), why)),
                );
            }
            Err(e) => return (total, Some(e)),
        }
    }
    (total, None)
}

/// Experiences per add request of a write-back.
const WRITEBACK_BATCH: usize = 64;

/// What the store file at a path holds, as `convoy-memory stats` reads it (the
/// coordinator links no store).
#[derive(Debug, Clone, PartialEq)]
pub enum StoreState {
    /// No file there.
    Missing,
    /// A store of this build's, with its counts and scene format.
    Holds(convoy_proto::MemoryCounts),
    /// A store of another version (schema or scene format), with `convoy-memory`'s
    /// message.
    OtherVersion(String),
}

/// What the store at `path` holds.
pub fn store_state(path: &std::path::Path) -> Result<StoreState> {
    if !path.is_file() {
        return Ok(StoreState::Missing);
    }
    let bin = crate::fleet::bin_dir()?.join("convoy-memory");
    let out = std::process::Command::new(&bin)
        .args(["stats", "--json", "--memory"])
        .arg(path)
        .output()
        .with_context(|| format!("cannot run {}", bin.display()))?;
    let stderr = || {
        let e = String::from_utf8_lossy(&out.stderr);
        e.trim()
            .trim_start_matches("convoy-memory: error: ")
            .to_owned()
    };
    if out.status.code() == Some(i32::from(convoy_proto::OTHER_VERSION_EXIT)) {
        return Ok(StoreState::OtherVersion(stderr()));
    }
    if !out.status.success() {
        anyhow::bail!("convoy-memory stats {}: {}", path.display(), stderr());
    }
    let counts: convoy_proto::MemoryCounts =
        serde_json::from_slice(&out.stdout).context("convoy-memory stats printed no counts")?;
    Ok(StoreState::Holds(counts))
}

/// The experiences in the store at `path`; `None` when there is no store there.
pub fn stored_experiences(path: &std::path::Path) -> Result<Option<u64>> {
    match store_state(path)? {
        StoreState::Missing => Ok(None),
        StoreState::Holds(c) => Ok(Some(c.total())),
        StoreState::OtherVersion(why) => anyhow::bail!("{why}"),
    }
}

/// Whether a store must be seeded before a run in `format` uses it, and why; `Err` for a
/// store that cannot be used as it is.
#[derive(Debug, Clone, PartialEq)]
pub enum SeedNeed {
    /// It holds experiences in the run's format.
    Ready(u64),
    /// Missing or empty: seed it.
    Empty,
    /// Of another version, or of the other scene format: seed a new one in its place
    /// (after moving it aside, when it is the default store), with the reason.
    Replace(String),
}

impl SeedNeed {
    pub fn of(state: &StoreState, format: SceneFormat) -> Self {
        match state {
            StoreState::Missing => SeedNeed::Empty,
            StoreState::Holds(c) if c.format != format => SeedNeed::Replace(format!(
                "it holds experiences in the {} scene text, not {format}",
                c.format
            )),
            StoreState::Holds(c) if c.total() == 0 => SeedNeed::Empty,
            StoreState::Holds(c) => SeedNeed::Ready(c.total()),
            StoreState::OtherVersion(why) => SeedNeed::Replace(why.clone()),
        }
    }
}

/// `path` renamed to a free name beside it (`memory.redb.old-1`, `-2`, …), so that a
/// store this build cannot use is kept for the build that wrote it.
pub fn move_aside(path: &std::path::Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .context("a store path without a file name")?
        .to_string_lossy()
        .into_owned();
    for n in 1..10_000 {
        let aside = path.with_file_name(format!("{name}.old-{n}"));
        if !aside.exists() {
            std::fs::rename(path, &aside).with_context(|| {
                format!(
                    "cannot move {} aside to {}",
                    path.display(),
                    aside.display()
                )
            })?;
            return Ok(aside);
        }
    }
    anyhow::bail!("{}: no free name to move it aside to", path.display())
}

/// The profile whose episodes write `format` (the one that seeds a store of it).
pub fn seeding_profile(format: SceneFormat) -> convoy_config::Profile {
    match format {
        SceneFormat::Ours => convoy_config::Profile::Default,
        SceneFormat::Reference => convoy_config::Profile::Reference,
    }
}

/// Before a run that retrieves examples from `plan.store`: seeds it with `rules`
/// episodes (`convoy memory seed`, in this process's executable) when it is missing or
/// empty. A store of another version or scene format is moved aside first and seeded
/// anew when `replace` (the default store: nothing is lost, and the run gets examples
/// it can read), and refused otherwise, naming `convoy memory seed`. `who` prefixes
/// the messages (`convoy`, `fleet`). The seeding runs with the run's `--sumo` and
/// `--shield`.
pub fn ensure_seeded(
    plan: &MemoryPlan,
    replace: bool,
    who: &str,
    run: &crate::episode::EpisodeOptions,
) -> Result<()> {
    let store = &plan.store;
    if matches!(
        SeedNeed::of(&store_state(store)?, plan.format),
        SeedNeed::Ready(_)
    ) {
        return Ok(());
    }
    // One seeding at a time per store: a second run waits here, then finds it seeded.
    let _lock = SeedLock::take(store, who)?;
    let why = match SeedNeed::of(&store_state(store)?, plan.format) {
        SeedNeed::Ready(_) => return Ok(()),
        SeedNeed::Empty => "holds no experiences".to_owned(),
        SeedNeed::Replace(why) if replace => {
            let aside = move_aside(store)?;
            format!(
                "could not be used ({why}); it is kept as {}",
                aside.display()
            )
        }
        SeedNeed::Replace(why) => anyhow::bail!(
            "memory {}: {why}; `convoy memory seed{} --memory FILE` fills a store of this build's",
            store.display(),
            seed_flag(plan.format)
        ),
    };
    eprintln!(
        "{who}: the memory {} {why}: seeding it first with rules episodes of every task (convoy memory seed{}{}) …",
        store.display(),
        seed_flag(plan.format),
        if run.shield { "" } else { " --shield off" }
    );
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    let mut seed = std::process::Command::new(exe);
    seed.args([
        "memory",
        "seed",
        "--if-empty",
        "--profile",
        seeding_profile(plan.format).as_str(),
        "--memory",
    ])
    .arg(store)
    .args(&plan.embedder_args)
    .args(["--shield", if run.shield { "on" } else { "off" }]);
    if let Some(sumo) = &run.sumo {
        seed.arg("--sumo").arg(sumo);
    }
    let status = seed
        .stdin(std::process::Stdio::null())
        // Its progress beside ours: the run's stdout stays its result.
        .stdout(std::io::stderr())
        .status()
        .context("cannot run convoy memory seed")?;
    anyhow::ensure!(status.success(), "convoy memory seed failed ({status})");
    Ok(())
}

/// An exclusive lock on `<store>.seeding` while a store is seeded (released when
/// dropped, or when the process dies: the kernel's lock, not the file's existence).
struct SeedLock {
    _held: std::fs::File,
}

impl SeedLock {
    fn take(store: &std::path::Path, who: &str) -> Result<Self> {
        if let Some(dir) = store.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        let mut name = store.as_os_str().to_owned();
        name.push(".seeding");
        let path = PathBuf::from(name);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                eprintln!(
                    "{who}: another process is seeding {}: waiting for it …",
                    store.display()
                );
                file.lock()
                    .with_context(|| format!("cannot lock {}", path.display()))?;
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()))
            }
        }
        Ok(Self { _held: file })
    }
}

/// The flag `convoy memory seed` needs to fill a store of `format` (none for the
/// default profile's).
fn seed_flag(format: SceneFormat) -> String {
    match seeding_profile(format) {
        convoy_config::Profile::Default => String::new(),
        p => format!(" --profile {}", p.as_str()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::{Action, VehicleId};

    fn candidate(step: u64, veh: u32) -> Candidate {
        Candidate {
            task: TaskKind::Avoid,
            description: format!("scene {step} {veh}"),
            human: format!("scene {step} {veh}\nWhich action do you take?"),
            response: "#### 1".into(),
            record_step: step,
            vehicle: VehicleId::cav(veh),
            backend: "rules".into(),
            action: Action::Idle,
        }
    }

    #[test]
    fn the_policy_decides_and_every_nth_is_offered_in_step_order() {
        let all: Vec<Candidate> = (0..12)
            .rev()
            .map(|i| candidate(i / 2 * 10, 1 + (i % 2) as u32))
            .collect();
        let collision = Verdict::Collision {
            step: 5,
            vehicles: vec![VehicleId::cav(1)],
        };
        assert!(select(
            all.clone(),
            Writeback::Never,
            5,
            true,
            &Verdict::Success,
            "r",
            0
        )
        .is_empty());
        assert!(select(all.clone(), Writeback::Success, 5, true, &collision, "r", 0).is_empty());
        let picked = select(
            all.clone(),
            Writeback::Success,
            5,
            true,
            &Verdict::Success,
            "r",
            3,
        );
        let at: Vec<(u64, String)> = picked
            .iter()
            .map(|e| (e.provenance.step, e.provenance.vehicle.to_string()))
            .collect();
        // Sorted: (0,veh1) (0,veh2) (10,veh1) (10,veh2) (20,veh1) ... the 5th and 10th.
        assert_eq!(at, [(20, "veh1".to_owned()), (40, "veh2".to_owned())]);
        assert!(picked
            .iter()
            .all(|e| e.outcome == Outcome::Success && e.provenance.episode == 3));
        // A lane change between the fifths is kept too, an avoider's speed change is
        // not; without `manoeuvres` neither.
        let mut changes = all.clone();
        changes[0].action = Action::Left; // (50, veh2)
        changes[1].action = Action::Accelerate; // (50, veh1), avoid
        let mut joining = candidate(30, 2);
        joining.task = TaskKind::Join;
        joining.action = Action::Accelerate;
        changes.push(joining);
        let at = |manoeuvres: bool| -> Vec<(u64, u32)> {
            select(
                changes.clone(),
                Writeback::Success,
                5,
                manoeuvres,
                &Verdict::Success,
                "r",
                0,
            )
            .iter()
            .map(|e| {
                (
                    e.provenance.step,
                    e.provenance.vehicle.cav_number().unwrap_or(0),
                )
            })
            .collect()
        };
        assert_eq!(at(true), [(20, 1), (30, 2), (40, 1), (50, 2)]);
        assert_eq!(at(false), [(20, 1), (40, 1)]);
        let kept = select(all.clone(), Writeback::Always, 1, false, &collision, "r", 0);
        assert_eq!(kept.len(), 12);
        assert!(kept.iter().all(|e| e.outcome == Outcome::Collision));
    }

    #[test]
    fn only_answered_decisions_whose_response_names_the_applied_action_qualify() {
        let scene = convoy_proto::SceneDescription {
            task: TaskKind::Avoid,
            lanes: 3,
            ego: convoy_proto::EgoDescription {
                id: VehicleId::cav(3),
                lane: 1,
                x: 100.0,
                y: 4.8,
                speed: 25.0,
                target_speed: 25.0,
                target_lane: 1,
                changing_lanes: false,
                desired_lane: Some(1),
            },
            traffic: Vec::new(),
            neighbours: Vec::new(),
            task_state: None,
        };
        let record = DecisionRecord {
            step: 40,
            vehicle: VehicleId::cav(3),
            backend: "local".into(),
            action: Action::Left,
            reasoning: "Free on the left.\n#### 0".into(),
            latency_ms: 1.0,
            model: "m".into(),
            raw_action: Some(0),
            source: DecisionSource::Model,
            fallback_reason: None,
            response: None,
            prompt: None,
            prompt_tokens: 0,
            cached_tokens: 0,
            completion_tokens: 0,
            llm_calls: 1,
            scores: Vec::new(),
            scene: Some(scene),
            memory: convoy_proto::MemoryLookup::NotAsked,
            shield: None,
            age_steps: 0,
            rules_action: None,
            calibrated: Vec::new(),
        };
        let ours = SceneWriter::Ours;
        let c = Candidate::of(&record, &ours).expect("eligible");
        assert_eq!(
            c.human,
            format!("{}Which action do you take?", c.description)
        );
        assert!(c.description.starts_with("Road: 3 lanes"));
        // In the reference's scene text, its human message is the one its prompt shows.
        let sc = Scenario::default();
        let theirs = SceneWriter::of(SceneFormat::Reference, &sc);
        assert_eq!(theirs.format(), SceneFormat::Reference);
        let r = Candidate::of(&record, &theirs).expect("eligible");
        let desc = record.scene.as_ref().unwrap();
        assert_eq!(r.description, reference::scene_text(desc));
        assert_eq!(
            r.human,
            reference::human(&prompt::Mission::avoid(sc.convoy.cavs), &r.description, 3)
        );
        // A joiner's intentions name its lane, an escort's its slot, as the bridge
        // assigns them.
        for task in [TaskKind::Join, TaskKind::Escort] {
            let mut record = record.clone();
            record.scene.as_mut().unwrap().task = task;
            let a = convoy_sumo_bridge::tasks::assignment(&sc, &record.vehicle, task);
            let mission = prompt::Mission {
                task,
                cavs: sc.convoy.cavs,
                comm_range: sc.run.comm_range,
                desired_lane: a.desired_lane,
                slot: a.slot.clone(),
                protected: a.protected,
            };
            let r = Candidate::of(&record, &theirs).expect("eligible");
            assert_eq!(r.human, reference::human(&mission, &r.description, 3));
            let lane = reference::lane_name(a.desired_lane.expect("a desired lane"), 3);
            assert!(r.human.contains(&lane), "{task:?}: {}", r.human);
            if task == TaskKind::Escort {
                assert!(r.human.contains(a.slot.as_deref().unwrap()), "{}", r.human);
            }
        }
        for source in [
            DecisionSource::Skipped,
            DecisionSource::Fallback,
            DecisionSource::Adversary,
        ] {
            let other = DecisionRecord {
                source,
                ..record.clone()
            };
            assert!(Candidate::of(&other, &ours).is_none(), "{source:?}");
        }
        // The model said LEFT, the decoder applied IDLE: not an example of either.
        let decoded = DecisionRecord {
            action: Action::Idle,
            ..record.clone()
        };
        assert!(Candidate::of(&decoded, &ours).is_none());
        // Vetoed by the shield: unsafe, whatever was applied instead.
        let vetoed = DecisionRecord {
            shield: Some(convoy_proto::ShieldVeto {
                asked: Action::Accelerate,
                reason: "too close".into(),
            }),
            ..record.clone()
        };
        assert!(Candidate::of(&vetoed, &ours).is_none());
        let no_scene = DecisionRecord {
            scene: None,
            ..record
        };
        assert!(Candidate::of(&no_scene, &ours).is_none());
    }

    #[test]
    fn a_store_is_seeded_when_empty_and_replaced_when_of_another_version() {
        let counts = |avoid: u64, format: SceneFormat| convoy_proto::MemoryCounts {
            avoid,
            join: 0,
            leave: 0,
            escort: 0,
            embedder: "minilm".into(),
            dim: 384,
            format,
        };
        let ours = SceneFormat::Ours;
        assert_eq!(SeedNeed::of(&StoreState::Missing, ours), SeedNeed::Empty);
        assert_eq!(
            SeedNeed::of(&StoreState::Holds(counts(0, ours)), ours),
            SeedNeed::Empty
        );
        assert_eq!(
            SeedNeed::of(&StoreState::Holds(counts(7, ours)), ours),
            SeedNeed::Ready(7)
        );
        // Even an empty store of the other format is replaced, not added to.
        let SeedNeed::Replace(why) =
            SeedNeed::of(&StoreState::Holds(counts(0, SceneFormat::Reference)), ours)
        else {
            panic!("a reference store is no ours store")
        };
        assert!(why.contains("reference/1 scene text, not ours/2"), "{why}");
        assert_eq!(
            SeedNeed::of(&StoreState::OtherVersion("ours/2".into()), ours),
            SeedNeed::Replace("ours/2".into())
        );
        assert_eq!(seeding_profile(ours), convoy_config::Profile::Default);
        assert_eq!(
            seeding_profile(SceneFormat::Reference),
            convoy_config::Profile::Reference
        );
        assert_eq!(seed_flag(ours), "");
        assert_eq!(seed_flag(SceneFormat::Reference), " --profile reference");
    }

    #[test]
    fn a_store_moved_aside_keeps_its_bytes_under_a_free_name() {
        let dir = std::env::temp_dir().join(format!("convoy-aside-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let store = dir.join("memory.redb");
        std::fs::write(dir.join("memory.redb.old-1"), b"an older one").unwrap();
        std::fs::write(&store, b"the store").unwrap();
        let aside = move_aside(&store).unwrap();
        assert_eq!(aside, dir.join("memory.redb.old-2"));
        assert!(!store.exists());
        assert_eq!(std::fs::read(&aside).unwrap(), b"the store");
        assert_eq!(
            std::fs::read(dir.join("memory.redb.old-1")).unwrap(),
            b"an older one"
        );
        assert!(move_aside(&store).is_err(), "nothing left to move");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
