//! Join, leave and escort over real processes, SUMO and Zenoh; assignments mid-run;
//! `convoy eval` with an episode that crashes, and in shards merged into one table.

use anyhow::Context;
use convoy_e2e::*;
use std::path::Path;
use std::time::Duration;

/// (step, task) of every row of `vehicle` in `steps.csv`.
fn tasks_of(out: &Path, vehicle: &str) -> anyhow::Result<Vec<(u64, String)>> {
    let csv = std::fs::read_to_string(out.join("steps.csv"))?;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let Some(task) = header.iter().position(|h| *h == "task") else {
        anyhow::bail!("steps.csv has no task column");
    };
    Ok(lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[1] == vehicle)
        .map(|f| (f[0].parse().unwrap_or(u64::MAX), f[task].to_owned()))
        .collect())
}

fn plots_exist(out: &Path) {
    for name in ["speed", "position_error", "lanes", "mean_speed"] {
        for ext in ["png", "svg"] {
            let p = out.join("plots").join(format!("{name}.{ext}"));
            let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
            assert!(len > 1000, "{} is missing or empty", p.display());
        }
    }
}

/// Each task with `rules` on seed 1 ends in success, with its completion step, the
/// task vehicle in the summary and the plots; with the default `--graph-term shaped`
/// the escort formation settles in fewer steps than with the paper's law (`mean`).
#[test]
fn join_leave_and_escort_succeed_with_rules() -> anyhow::Result<()> {
    let mut escort_done = None;
    for task in ["join", "leave", "escort"] {
        let out = temp_dir(&format!("task-{task}"));
        let child = spawn_run(&["--llm", "rules", "--task", task, "--seed", "1"], &out)?;
        let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
        assert_eq!(code, 0, "{task}: {stdout}\n{stderr}");
        let s = summary(&out)?;
        assert_eq!(s["task"], task, "{s}");
        assert_eq!(s["verdict"], "success", "{task}: {s}");
        assert_eq!(
            s["env_vehicles"], 0,
            "no environment vehicles by default: {s}"
        );
        let Some(done) = s["completion_step"].as_u64() else {
            anyhow::bail!("{task}: no completion step: {s}");
        };
        assert_eq!(
            s["steps"].as_u64(),
            Some(done + 1),
            "the episode ends there: {s}"
        );
        let vehicle = s["task_vehicle"]
            .as_str()
            .expect("a task vehicle")
            .to_owned();
        let rows = tasks_of(&out, &vehicle)?;
        assert!(
            rows.iter().all(|(_, t)| t == task),
            "{task}: {vehicle}'s task in steps.csv: {:?}",
            rows.iter().find(|(_, t)| t != task)
        );
        assert!(stdout.contains("criterion held at step"), "{stdout}");
        assert_eq!(s["graph_term"], "shaped", "ours by default: {s}");
        plots_exist(&out);
        let _ = std::fs::remove_dir_all(&out);
        if task == "escort" {
            escort_done = Some(done);
        }
    }
    let out = temp_dir("task-escort-mean");
    let args = ["--llm", "rules", "--task", "escort", "--graph-term", "mean"];
    let (code, stdout, stderr) =
        wait_with_timeout(spawn_run(&args, &out)?, Duration::from_secs(180))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_eq!(
        (&s["verdict"], &s["graph_term"]),
        (&"success".into(), &"mean".into()),
        "{s}"
    );
    let (mean, shaped) = (s["completion_step"].as_u64(), escort_done);
    assert!(
        shaped.zip(mean).is_some_and(|(a, b)| a < b),
        "escort settles at step {shaped:?} shaped, {mean:?} with the mean"
    );
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

/// A task a scenario schedules at 2 s takes effect at step 80 exactly: the rows and
/// the CAV's decisions say so, and the CAV that left is counted as left.
#[test]
fn a_task_assigned_mid_run_takes_effect_at_that_step() -> anyhow::Result<()> {
    let out = temp_dir("task-mid-run");
    let scenario = out.join("mid.toml");
    std::fs::write(
        &scenario,
        "[traffic]\nenv_vehicles = 0\n\n[[task.schedule]]\nvehicle = \"veh5\"\ntask = \"leave\"\nat_s = 2.0\n",
    )?;
    let results = out.join("run");
    let child = spawn_run(
        &[
            "--llm",
            "rules",
            "--scenario",
            scenario.to_str().unwrap_or_default(),
        ],
        &results,
    )?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let rows = tasks_of(&results, "veh5")?;
    for (step, task) in &rows {
        match step {
            0..80 => assert_eq!(task, "avoid", "step {step}"),
            _ => assert!(task == "leave" || task == "left", "step {step}: {task}"),
        }
    }
    assert!(
        rows.iter().any(|(s, t)| *s == 80 && t == "leave"),
        "{rows:?}"
    );
    assert!(
        rows.iter().any(|(_, t)| t == "left"),
        "veh5 never got out of range: {:?}",
        rows.last()
    );
    // Its decisions from step 80 on are taken as the leaving vehicle.
    let log = std::fs::read_to_string(results.join("decisions.jsonl"))?;
    let veh5: Vec<serde_json::Value> = log
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .filter(|d: &serde_json::Value| d["vehicle"] == "veh5")
        .collect();
    let at80 = veh5
        .iter()
        .find(|d| d["step"] == 80)
        .expect("veh5 decides at step 80");
    assert_eq!(at80["scene"]["task"], "Leave", "{at80}");
    assert!(
        veh5.iter()
            .filter(|d| d["step"].as_u64() < Some(80))
            .all(|d| d["scene"]["task"] == "Avoid"),
        "a decision before step 80 as a leaving vehicle"
    );
    let s = summary(&results)?;
    assert_eq!(s["task"], "avoid");
    assert_eq!(s["completion_step"], serde_json::Value::Null);
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

/// An evaluation where one episode's SUMO dies still finishes, counts the crash, and
/// writes its table and plots; run again, it keeps the finished episode.
#[test]
fn an_eval_with_a_crashing_episode_finishes_and_counts_it() -> anyhow::Result<()> {
    let out = temp_dir("eval-crash");
    let bin = out.join("sumo-bin");
    std::fs::create_dir_all(&bin)?;
    let real = sumo_home()?.join("bin");
    std::os::unix::fs::symlink(real.join("netconvert"), bin.join("netconvert"))?;
    let wrapper = bin.join("sumo");
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\ncase \"$*\" in *seed2.sumocfg*) echo 'forced crash for the test' >&2; exit 3;; esac\nexec {} \"$@\"\n",
            real.join("sumo").display()
        ),
    )?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755))?;
    let eval_dir = out.join("eval");
    let run_eval = || -> anyhow::Result<(i32, String, String)> {
        let child = convoy()?
            .args([
                "eval",
                "--task",
                "leave",
                "--env-vehicles",
                "0",
                "--seeds",
                "1-2",
            ])
            .args(["--llm", "rules", "--jobs", "2", "--quiet", "--out"])
            .arg(&eval_dir)
            .arg("--")
            .arg("--sumo")
            .arg(&wrapper)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()?;
        wait_with_timeout(child, Duration::from_secs(240))
    };
    let (code, stdout, stderr) = run_eval()?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval_dir.join("eval.json"))?)?;
    let row = &report["rows"][0];
    assert_eq!(row["task"], "leave", "{report}");
    assert_eq!(row["episodes"], 2, "{report}");
    assert_eq!(row["crashed"], 1, "{report}");
    assert_eq!(row["successes"], 1, "{report}");
    assert_eq!(row["success_rate"], 0.5, "{report}");
    assert_eq!(report["crashed"][0]["seed"], 2, "{report}");
    let md = std::fs::read_to_string(eval_dir.join("eval.md"))?;
    assert!(md.contains("| leave | 0 | 2 | 50.0 % |"), "{md}");
    assert!(md.contains("seed 2"), "{md}");
    assert!(stderr.contains("crashed"), "{stderr}");
    for ext in ["png", "svg"] {
        assert!(eval_dir.join(format!("plots/speed_leave.{ext}")).is_file());
    }
    // Again: seed 1 is kept, seed 2 is tried again (and crashes again).
    let (code, _, stderr) = run_eval()?;
    assert_eq!(code, 0, "{stderr}");
    assert!(
        stderr.contains("1 of 2 episodes already have results"),
        "{stderr}"
    );
    let lines = std::fs::read_to_string(eval_dir.join("episodes.jsonl"))?;
    assert_eq!(lines.lines().count(), 3, "{lines}");
    // Other settings into the same folder would mix results: refused.
    let refused = convoy()?
        .args([
            "eval",
            "--task",
            "leave",
            "--env-vehicles",
            "0",
            "--seeds",
            "1-2",
        ])
        .args(["--llm", "rules", "--quiet", "--out"])
        .arg(&eval_dir)
        .args(["--shield", "off"])
        .output()?;
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("other settings"), "{stderr}");
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

#[test]
fn an_eval_run_in_shards_merges_into_one_table() -> anyhow::Result<()> {
    let out = temp_dir("eval-shards");
    let part = |i: u32| -> anyhow::Result<std::path::PathBuf> {
        let dir = out.join(format!("part{i}"));
        let o = convoy()?
            .args(["eval", "--task", "leave", "--env-vehicles", "0"])
            .args(["--seeds", "1-2", "--llm", "rules", "--quiet"])
            .args(["--shard", &format!("{i}/2"), "--out"])
            .arg(&dir)
            .output()?;
        anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        Ok(dir)
    };
    let (one, two) = (part(1)?, part(2)?);
    let merge = |dirs: &[&std::path::Path], to: &str| -> anyhow::Result<std::process::Output> {
        Ok(convoy()?
            .args(["eval", "merge", "--out"])
            .arg(out.join(to))
            .args(dirs)
            .output()?)
    };
    let merged = merge(&[&one, &two], "all")?;
    let stdout = String::from_utf8_lossy(&merged.stdout);
    assert!(
        merged.status.success(),
        "{}",
        String::from_utf8_lossy(&merged.stderr)
    );
    assert!(stdout.contains("| leave | 0 | 2 | "), "{stdout}");
    // The time is the parts', not the merge's own.
    let wall = |dir: &std::path::Path| -> anyhow::Result<f64> {
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("eval.json"))?)?;
        r["wall_time_s"].as_f64().context("wall_time_s")
    };
    let sum = wall(&one)? + wall(&two)?;
    assert!(sum > 1.0, "two episodes take time: {sum}");
    let all = out.join("all");
    assert!((wall(&all)? - sum).abs() < 0.2, "{} vs {sum}", wall(&all)?);
    let md = std::fs::read_to_string(all.join("eval.md"))?;
    assert!(
        md.contains(&format!(
            "Wall time {:.0} s: the 2 parts' wall times, summed.",
            wall(&all)?
        )),
        "{md}"
    );
    // A part twice is an overlap, refused.
    let twice = merge(&[&one, &one], "twice")?;
    assert!(!twice.status.success());
    assert!(
        String::from_utf8_lossy(&twice.stderr).contains("shards overlap"),
        "{twice:?}"
    );
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}
