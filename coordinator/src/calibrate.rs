//! `convoy calibrate --out FILE DIR…`: fits the local model's calibration
//! ([`convoy_config::calibration`]) on the decision logs of finished runs and
//! evaluations, and writes the file `--calibration` reads.
//!
//! Each DIR is a run's results folder (`decisions.jsonl` and `summary.json`) or an
//! evaluation's (`<task>/env<N>/[<channel>/]s<seed>/…`). A sample is a decision the model
//! was asked (source `model`) with its five scores and the rules' action in the same
//! scene; decisions are grouped by the deciding CAV's task. Lines that do not parse are
//! counted and reported; decisions scored in another mode than `--local-mode`, or by
//! another model, stop the fit (one calibration is for one way of scoring).

use crate::eval::episode_dirs;
use anyhow::{bail, Context, Result};
use convoy_config::calibration::{self, Calibration, LoggedDecision, Sample, TaskBias};
use convoy_config::{LocalMode, Profile};
use convoy_proto::{Action, TaskKind};
use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};

/// What `convoy calibrate` is asked to do.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    pub dirs: Vec<PathBuf>,
    pub out: PathBuf,
    pub local_mode: LocalMode,
    pub profile: Profile,
}

/// The fit and what it read.
#[derive(Debug)]
pub struct CalibrateReport {
    pub calibration: Calibration,
    pub episodes: usize,
    pub malformed_lines: usize,
    /// Model decisions without a rules action (logged by a build before it).
    pub unlabelled: usize,
}

/// One episode's folder with its task and seed.
struct EpisodeLog {
    task: TaskKind,
    seed: u64,
    dir: PathBuf,
}

fn episodes_in(dir: &Path) -> Result<Vec<EpisodeLog>> {
    if dir.join("decisions.jsonl").is_file() {
        let path = dir.join("summary.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: a run's folder needs its summary.json", dir.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("malformed {}", path.display()))?;
        let task = v["task"]
            .as_str()
            .and_then(TaskKind::parse_task)
            .with_context(|| format!("{}: no task", path.display()))?;
        let seed = v["seed"]
            .as_u64()
            .with_context(|| format!("{}: no seed", path.display()))?;
        return Ok(vec![EpisodeLog {
            task,
            seed,
            dir: dir.to_owned(),
        }]);
    }
    if !dir.join("eval-manifest.json").is_file() {
        bail!(
            "{} is neither a run's results folder (decisions.jsonl) nor an evaluation's (eval-manifest.json)",
            dir.display()
        );
    }
    Ok(episode_dirs(dir)
        .into_iter()
        .filter(|(_, d)| d.join("decisions.jsonl").is_file())
        .map(|(e, d)| EpisodeLog {
            task: e.task,
            seed: e.seed,
            dir: d,
        })
        .collect())
}

/// The scoring label [`LocalMode`]'s completions carry (`agent::reasoning::local`).
fn mode_of(response: &str) -> Option<LocalMode> {
    let first = response.lines().next().unwrap_or("");
    if first.starts_with("Scores (log-probability of each action id)") {
        Some(LocalMode::Score)
    } else if first.starts_with("Scores (log-probability of each action's name") {
        Some(LocalMode::Names)
    } else {
        None
    }
}

/// Numbers the stretches of lane-change labels ([`Sample::stretch`]): one CAV's
/// consecutive samples in one episode whose rules action is the same lane change. A
/// decision skipped as unchanged is no sample and ends none (it keeps the decision
/// before it); a sample with another label ends the CAV's stretch.
#[derive(Default)]
struct Stretches {
    next: u32,
    open: BTreeMap<String, (Action, u32)>,
}

impl Stretches {
    fn next_episode(&mut self) {
        self.open.clear();
    }

    fn of(&mut self, vehicle: &str, label: Action) -> Option<u32> {
        if !matches!(label, Action::Left | Action::Right) {
            self.open.remove(vehicle);
            return None;
        }
        match self.open.get(vehicle) {
            Some((l, id)) if *l == label => Some(*id),
            _ => {
                let id = self.next;
                self.next += 1;
                self.open.insert(vehicle.to_owned(), (label, id));
                Some(id)
            }
        }
    }
}

/// Reads the folders and fits one bias per task; writes nothing.
pub fn fit(o: &CalibrateOptions) -> Result<CalibrateReport> {
    let mut logs = Vec::new();
    for d in &o.dirs {
        logs.extend(episodes_in(d)?);
    }
    if logs.is_empty() {
        bail!("no episode with a decisions.jsonl in the folders given");
    }
    let mut samples: BTreeMap<TaskKind, Vec<Sample>> = BTreeMap::new();
    let mut sources: BTreeMap<TaskKind, BTreeSet<String>> = BTreeMap::new();
    let mut malformed_lines = 0;
    let mut unlabelled = 0;
    let mut stretches = Stretches::default();
    for log in &logs {
        stretches.next_episode();
        let path = log.dir.join("decisions.jsonl");
        let file = std::fs::File::open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        for (n, line) in std::io::BufReader::new(file).lines().enumerate() {
            let line = line.with_context(|| format!("cannot read {}", path.display()))?;
            if line.trim().is_empty() {
                continue;
            }
            let Ok(r) = serde_json::from_str::<LoggedDecision>(&line) else {
                malformed_lines += 1;
                continue;
            };
            if r.source != "model" || r.scores.is_empty() {
                continue;
            }
            if r.model != convoy_config::model::MODEL_NAME {
                bail!(
                    "{}:{}: decided by model {:?}; a calibration is of {}",
                    path.display(),
                    n + 1,
                    r.model,
                    convoy_config::model::MODEL_NAME
                );
            }
            let mode = r.response.as_deref().and_then(mode_of);
            if mode != Some(o.local_mode) {
                bail!(
                    "{}:{}: scored {}, not with --local-mode {}: fit on runs of one mode",
                    path.display(),
                    n + 1,
                    mode.map_or("in no mode this build knows", |m| m.as_str()),
                    o.local_mode.as_str()
                );
            }
            let task = r.scene.as_ref().map_or(log.task, |s| s.task);
            // A CAV that has left is asked as a lane leader only, and `left` is no
            // task a calibration file can name.
            if !task.is_task() {
                continue;
            }
            match Sample::of(&r) {
                Some(mut s) => {
                    s.stretch = stretches.of(&r.vehicle, s.label);
                    samples.entry(task).or_default().push(s);
                    sources
                        .entry(task)
                        .or_default()
                        .insert(calibration::episode_name(log.task, log.seed));
                }
                None => unlabelled += 1,
            }
        }
    }
    if samples.is_empty() {
        bail!(
            "no model decision with scores and a rules action in {} episodes ({unlabelled} without a rules action: logged by an earlier build?)",
            logs.len()
        );
    }
    let mut tasks: Vec<TaskBias> = Vec::new();
    for (task, s) in &samples {
        let episodes = sources
            .get(task)
            .map(|e| e.iter().cloned().collect())
            .unwrap_or_default();
        tasks.push(calibration::fit_task(*task, s, episodes)?);
    }
    Ok(CalibrateReport {
        calibration: Calibration {
            format: calibration::FORMAT.to_owned(),
            model: convoy_config::model::MODEL_NAME.to_owned(),
            local_mode: o.local_mode.as_str().to_owned(),
            scene_format: o
                .profile
                .switches_with(&[])
                .scene_format()
                .as_str()
                .to_owned(),
            tasks,
        },
        episodes: logs.len(),
        malformed_lines,
        unlabelled,
    })
}

/// Fits and writes `o.out`.
pub fn calibrate(o: &CalibrateOptions) -> Result<CalibrateReport> {
    let report = fit(o)?;
    let text = serde_json::to_string_pretty(&report.calibration)? + "\n";
    if let Some(parent) = o.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    // Written whole or not at all: a calibration half written would be refused anyway.
    let tmp = o.out.with_extension("json.part");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &o.out).with_context(|| format!("cannot write {}", o.out.display()))?;
    Ok(report)
}

/// The report as a table.
pub fn markdown(r: &CalibrateReport) -> String {
    let mut s = format!(
        "Fitted on {} episodes ({} malformed lines skipped, {} model decisions without a rules action).\n\n",
        r.episodes, r.malformed_lines, r.unlabelled
    );
    s.push_str("| task | decisions | rules' actions (L/I/R/A/D) | agreement | balanced | lane-change stretches caught | false lane changes | weighting | bias (L/I/R/A/D) |\n");
    s.push_str("|---|---:|---|---|---|---|---|---:|---|\n");
    for t in &r.calibration.tasks {
        let f = &t.fit;
        let counts: Vec<String> = f.rules_actions.iter().map(|c| c.to_string()).collect();
        let bias: Vec<String> = t.bias.iter().map(|b| format!("{b:+.2}")).collect();
        s.push_str(&format!(
            "| {} | {} | {} | {:.0} % → {:.0} % | {:.0} % → {:.0} % | {} → {} of {} | {} → {} | {} | {} |\n",
            t.task.as_str(),
            f.decisions,
            counts.join("/"),
            100.0 * f.agreement_before,
            100.0 * f.agreement_after,
            100.0 * f.balanced_before,
            100.0 * f.balanced_after,
            f.stretches_caught_before,
            f.stretches_caught_after,
            f.lane_change_stretches,
            f.false_lane_changes_before,
            f.false_lane_changes_after,
            f.weighting,
            bias.join(" ")
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mode_is_read_off_the_scorers_first_line() {
        assert_eq!(
            mode_of("Scores (log-probability of each action id): 0: -1.0.\n#### 0"),
            Some(LocalMode::Score)
        );
        assert_eq!(
            mode_of("Scores (log-probability of each action's name, by id): 0: -1.0.\n#### 0"),
            Some(LocalMode::Names)
        );
        assert_eq!(mode_of("I change left.\n#### 0"), None);
    }

    /// One CAV's consecutive lane-change labels are one stretch; another label, another
    /// CAV or another episode starts a new one.
    #[test]
    fn stretches_follow_one_cav_through_one_episode() {
        let mut s = Stretches::default();
        s.next_episode();
        assert_eq!(s.of("veh3", Action::Left), Some(0));
        assert_eq!(s.of("veh5", Action::Left), Some(1));
        assert_eq!(s.of("veh3", Action::Left), Some(0));
        assert_eq!(s.of("veh3", Action::Right), Some(2));
        assert_eq!(s.of("veh3", Action::Idle), None);
        assert_eq!(s.of("veh3", Action::Right), Some(3));
        assert_eq!(s.of("veh5", Action::Left), Some(1));
        s.next_episode();
        assert_eq!(s.of("veh5", Action::Left), Some(4));
    }

    fn line(source: &str, scores: &str, rules: &str, response: &str) -> String {
        format!(
            r#"{{"step":0,"vehicle":"veh3","backend":"local","action":1,"action_name":"IDLE","reasoning":"","latency_ms":1.0,"model":"SmolLM2-135M-Instruct","raw_action":1,"source":"{source}","fallback_reason":null,"response":"{response}","scores":{scores},"scene":null,"rules_action":{rules}}}"#
        )
    }

    /// A run's folder: the model's decisions with their rules labels are fitted (by the
    /// run's task, the scene being absent), the rest skipped and counted, and a decision
    /// scored in another mode stops the fit.
    #[test]
    fn a_runs_decisions_are_fitted_and_written() {
        let dir = std::env::temp_dir().join(format!("convoy-calibrate-{}", std::process::id()));
        let run = dir.join("run");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("summary.json"), r#"{"task":"join","seed":11}"#).unwrap();
        let scored = "Scores (log-probability of each action id): ...";
        let idle = "[-3.0,-0.5,-1.0,-3.0,-3.0]";
        let right = "[-3.0,-0.5,-0.7,-3.0,-3.0]";
        let mut lines = Vec::new();
        for _ in 0..8 {
            lines.push(line("model", idle, "1", scored));
        }
        for _ in 0..2 {
            lines.push(line("model", right, "2", scored));
        }
        lines.push(line("skipped", "[]", "null", "kept"));
        lines.push(line("model", right, "null", scored));
        // A CAV that has left, asked as a lane leader: no task to calibrate.
        lines.push(
            line("model", idle, "1", scored)
                .replace("\"scene\":null", "\"scene\":{\"task\":\"Left\"}"),
        );
        lines.push("{not json".into());
        std::fs::write(run.join("decisions.jsonl"), lines.join("\n") + "\n").unwrap();
        let o = CalibrateOptions {
            dirs: vec![run.clone()],
            out: dir.join("out/calibration.json"),
            local_mode: LocalMode::Score,
            profile: Profile::Default,
        };
        let r = calibrate(&o).unwrap();
        assert_eq!((r.episodes, r.malformed_lines, r.unlabelled), (1, 1, 1));
        let back = Calibration::load(&o.out).unwrap();
        assert_eq!(back.scene_format, "ours/2");
        let join = &back.tasks[0];
        assert_eq!(join.task, TaskKind::Join);
        assert_eq!(join.fit.decisions, 10);
        assert_eq!(join.fit.rules_actions, [0, 8, 2, 0, 0]);
        // The two RIGHTs, one after the other, are one stretch.
        assert_eq!(join.fit.lane_change_stretches, 1);
        assert_eq!(join.fit.episodes, vec!["join/s11".to_owned()]);
        assert_eq!(
            (join.fit.balanced_before, join.fit.balanced_after),
            (0.5, 1.0)
        );
        assert!(back.fitted_on(TaskKind::Join, 11));
        assert!(
            markdown(&r).contains("| join | 10 | 0/8/2/0/0 |"),
            "{}",
            markdown(&r)
        );

        let names = "Scores (log-probability of each action's name, by id): ...";
        lines.push(line("model", idle, "1", names));
        std::fs::write(run.join("decisions.jsonl"), lines.join("\n") + "\n").unwrap();
        let e = fit(&o).unwrap_err().to_string();
        assert!(e.contains("not with --local-mode score"), "{e}");
        let e = fit(&CalibrateOptions {
            dirs: vec![dir.join("nothing")],
            ..o
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("neither a run's results folder"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
