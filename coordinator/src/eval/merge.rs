//! Evaluations beyond one machine: `convoy eval --shard I/N` runs the I-th of N disjoint
//! parts of the episode list (every shard builds the same list, in the same order, and
//! takes the episodes whose index is I − 1 modulo N), and `convoy eval merge DIR…`
//! tabulates the parts' episodes into one `eval.json`, `eval.md` and plots. A batch
//! system — a Slurm array, a Kubernetes indexed job, N hosts each with a fleet — runs
//! one shard per task, each into its own folder.

use super::{read_summary, result_of, Elapsed, Episode, EpisodeResult, EvalReport, Table};
use crate::grid::ChannelVariant;
use anyhow::{bail, Context, Result};
use convoy_proto::TaskKind;

use std::path::{Path, PathBuf};
use std::str::FromStr;

/// The I-th (1-based) of N parts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: expected I/N with 1 ≤ I ≤ N, e.g. 2/8");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if index == 0 || index > count || count > 100_000 {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// The shard (1-based) that runs the episode at `index` of the list.
pub fn shard_of(index: usize, count: usize) -> usize {
    index % count.max(1) + 1
}

/// The manifest every part must share.
fn manifest(dir: &Path) -> Result<serde_json::Value> {
    let path = dir.join("eval-manifest.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{} is not an evaluation's folder (no eval-manifest.json)",
            dir.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("malformed {}", path.display()))
}

/// Every episode folder under an evaluation's folder: `<task>/env<N>/[<channel>/]s<seed>`.
pub(crate) fn episode_dirs(dir: &Path) -> Vec<(Episode, PathBuf)> {
    let mut found = Vec::new();
    let entries = |d: &Path| -> Vec<PathBuf> {
        std::fs::read_dir(d)
            .map(|r| {
                r.flatten()
                    .map(|e| e.path())
                    .filter(|p| p.is_dir())
                    .collect()
            })
            .unwrap_or_default()
    };
    let name = |p: &Path| {
        p.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_owned()
    };
    for task_dir in entries(dir) {
        let Some(task) = TaskKind::parse_task(&name(&task_dir)) else {
            continue;
        };
        for env_dir in entries(&task_dir) {
            let Some(n) = name(&env_dir)
                .strip_prefix("env")
                .and_then(|n| n.parse().ok())
            else {
                continue;
            };
            for sub in entries(&env_dir) {
                let seed_of = |p: &Path| {
                    name(p)
                        .strip_prefix('s')
                        .and_then(|s| s.parse::<u64>().ok())
                };
                let (label, seeds) = match seed_of(&sub) {
                    Some(_) => (String::new(), vec![sub.clone()]),
                    None => (name(&sub), entries(&sub)),
                };
                for seed_dir in seeds {
                    if let Some(seed) = seed_of(&seed_dir) {
                        found.push((
                            Episode {
                                task,
                                env_vehicles: n,
                                seed,
                                channel: 0,
                                channel_label: label.clone(),
                            },
                            seed_dir,
                        ));
                    }
                }
            }
        }
    }
    found
}

/// `convoy eval merge --out OUT DIR…`: one table of the parts' episodes.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<EvalReport> {
    anyhow::ensure!(!dirs.is_empty(), "name the evaluations' folders to merge");
    let first = manifest(&dirs[0])?;
    for d in &dirs[1..] {
        let m = manifest(d)?;
        if m != first {
            bail!(
                "{} was run with other settings than {} ({m}; {first}): only parts of one evaluation merge",
                d.display(),
                dirs[0].display()
            );
        }
    }
    let backend = first["backend"].as_str().unwrap_or("").to_owned();
    let run_args: Vec<String> = first["run_args"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_owned))
                .collect()
        })
        .unwrap_or_default();
    let mut results: Vec<EpisodeResult> = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut wall_s = 0.0;
    for d in dirs {
        let before = results.len();
        for (e, dir) in episode_dirs(d) {
            let key = (
                e.task.as_str(),
                e.env_vehicles,
                e.channel_label.clone(),
                e.seed,
            );
            if !seen.insert(key) {
                bail!(
                    "{}: an episode two parts both ran (shards overlap): {} at {} env. vehicles, seed {}",
                    dir.display(),
                    e.task.as_str(),
                    e.env_vehicles,
                    e.seed
                );
            }
            let summary = read_summary(&dir);
            let failure = summary.is_none().then(|| "no summary".to_owned());
            results.push(result_of(&e, summary, failure, true));
        }
        // The part's own wall time; its episodes' summed when it wrote no table (it was
        // interrupted).
        wall_s += part_wall_time(d)
            .unwrap_or_else(|| results[before..].iter().map(|r| r.wall_time_s).sum::<f64>());
    }
    anyhow::ensure!(!results.is_empty(), "no episodes in {}", dirs[0].display());
    let mut tasks: Vec<TaskKind> = Vec::new();
    for t in TaskKind::TASKS {
        if results.iter().any(|r| r.task == t.as_str()) {
            tasks.push(t);
        }
    }
    let mut densities: Vec<u32> = results.iter().map(|r| r.env_vehicles).collect();
    densities.sort_unstable();
    densities.dedup();
    let mut seeds: Vec<u64> = results.iter().map(|r| r.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    let mut labels: Vec<String> = results.iter().map(|r| r.channel.clone()).collect();
    labels.sort();
    labels.dedup();
    let channels: Vec<ChannelVariant> = labels
        .into_iter()
        .map(|label| ChannelVariant {
            loss: loss_of(&label),
            label,
            ..ChannelVariant::none()
        })
        .collect();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("eval-manifest.json"), first.to_string() + "\n")?;
    let table = Table {
        tasks: &tasks,
        densities: &densities,
        channels: &channels,
        seeds: &seeds,
        backend: &backend,
        run_args: &run_args,
    };
    let complete = results.iter().all(|r| r.outcome != "interrupted");
    table.write(
        out,
        &results,
        complete,
        Elapsed::Merged {
            parts: dirs.len(),
            sum_s: wall_s,
        },
        |m| eprintln!("{m}"),
    )
}

/// The wall time in a part's `eval.json`, if it wrote one.
fn part_wall_time(dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join("eval.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["wall_time_s"]
        .as_f64()
        .filter(|s| s.is_finite() && *s >= 0.0)
}

/// The loss rate a channel folder's name gives (`loss0.3-delay2` → 0.3).
fn loss_of(label: &str) -> Option<f64> {
    label
        .split('-')
        .find_map(|part| part.strip_prefix("loss"))
        .and_then(|l| l.parse().ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_list_without_overlap() {
        assert_eq!("2/8".parse::<Shard>(), Ok(Shard { index: 2, count: 8 }));
        assert!("0/8".parse::<Shard>().is_err() && "9/8".parse::<Shard>().is_err());
        let mut taken = vec![0; 3];
        for i in 0..30 {
            taken[shard_of(i, 3) - 1] += 1;
        }
        assert_eq!(taken, [10, 10, 10]);
        assert_eq!(loss_of("loss0.3-delay2"), Some(0.3));
        assert_eq!(loss_of(""), None);
    }
}
