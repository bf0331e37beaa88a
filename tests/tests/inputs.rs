//! Hostile inputs to `convoy run`, `convoy eval` and `convoy bench scale`: scenario
//! files, channel files and flags with values out of range, not finite, or counts the
//! road cannot hold. Each gets one clear error line naming the field or flag, exit code
//! 2, no panic, and nothing is started (the run never reaches SUMO).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_e2e::{convoy, temp_dir};
use std::path::Path;

/// Runs `convoy ARGS` and checks the refusal: exit 2, one line on stderr that starts
/// `convoy: error:` and contains `names`.
fn refused(args: &[&str], names: &str) {
    let out = convoy().unwrap().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    assert_eq!(lines.len(), 1, "{args:?}: one line, not {stderr}");
    assert!(lines[0].starts_with("convoy: error:"), "{args:?}: {stderr}");
    assert!(
        lines[0].contains(names),
        "{args:?} must name {names}: {stderr}"
    );
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

#[test]
fn scenario_files_with_bad_numbers_are_refused_by_field() {
    let dir = temp_dir("inputs-scenario");
    let out = dir.join("never").display().to_string();
    for (text, field) in [
        ("[run]\ncomm_range = nan\n", "run.comm_range"),
        (
            "[traffic]\nenv_vehicles = 4000000000\n",
            "traffic.env_vehicles",
        ),
        ("[run]\nperception_range = inf\n", "run.perception_range"),
        ("[road]\nlanes = 0\n", "road.lanes"),
        ("[convoy]\ncavs = 0\n", "convoy.cavs"),
        ("[channel]\nloss = 1.5\n", "channel.loss"),
        ("[task]\nkind = \"left\"\n", "unknown task"),
        ("[run]\nno_such_field = 1\n", "no_such_field"),
    ] {
        let file = write(&dir, "bad.toml", text);
        refused(&["run", "--scenario", &file, "--out", &out], field);
    }
    assert!(
        !dir.join("never").exists(),
        "a refused run writes no results"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn flags_with_bad_numbers_are_refused_by_name() {
    let dir = temp_dir("inputs-flags");
    let out = dir.join("never").display().to_string();
    let channel = write(&dir, "channel.toml", "delay = 100000\n");
    for (flags, name) in [
        (vec!["--loss", "nan"], "channel.loss"),
        (vec!["--burst", "0.1,nan"], "burst"),
        (vec!["--channel", channel.as_str()], "channel.delay"),
        (vec!["--env-vehicles", "4000000000"], "traffic.env_vehicles"),
        (vec!["--cavs", "0"], "convoy.cavs"),
        (vec!["--lanes", "9"], "road.lanes"),
        (vec!["--beacon-every", "0"], "run.beacon_every"),
        (vec!["--max-steps", "0"], "run.max_steps"),
        (vec!["--peer-max-age", "nan"], "--peer-max-age"),
        (vec!["--ready-timeout", "nan"], "--ready-timeout"),
        (vec!["--step-deadline=-1"], "--step-deadline"),
        (vec!["--decision-deadline", "inf"], "--decision-deadline"),
        (vec!["--cut", "veh99@1+1"], "veh99"),
        // Bus flags that would leave a secure run with a plain link, or be ignored.
        (
            vec!["--secure", "--zenoh-config", channel.as_str()],
            "--secure and --zenoh-config",
        ),
        (vec!["--tls-dir", "/nonexistent"], "--tls-dir"),
        (
            vec!["--secure", "--deployed", "--connect", "tcp/127.0.0.1:1"],
            "--secure and --insecure go with a local run",
        ),
        (vec!["--secure", "--insecure"], "--secure and --insecure"),
        (
            vec!["--sign-beacons", "--insecure"],
            "--sign-beacons goes with a secure run",
        ),
    ] {
        let mut args = vec!["run", "--out", out.as_str()];
        args.extend(flags);
        refused(&args, name);
    }
    assert!(
        !dir.join("never").exists(),
        "a refused run writes no results"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn evaluations_and_benchmarks_refuse_the_same_way() {
    let dir = temp_dir("inputs-eval");
    let out = dir.join("never").display().to_string();
    refused(
        &["eval", "--out", &out, "--loss", "nan", "--seeds", "1"],
        "--loss",
    );
    refused(
        &["eval", "--out", &out, "--delay", "100000", "--seeds", "1"],
        "channel.delay",
    );
    refused(
        &[
            "eval",
            "--out",
            &out,
            "--env-vehicles",
            "20,4000000000",
            "--seeds",
            "1",
        ],
        "traffic.env_vehicles",
    );
    // The reference's scene text has its own memory: evaluating three-shot without one
    // names what fills it; a switch name that does not exist is refused.
    let model = [
        "--llm",
        "openai",
        "--llm-url",
        "http://127.0.0.1:9/v1",
        "--llm-model",
        "m",
    ];
    let none = format!("{out}/no-memory.redb");
    let mut args = vec![
        "eval",
        "--out",
        &out,
        "--seeds",
        "1",
        "--profile",
        "reference",
        "--memory",
        &none,
    ];
    args.extend(model);
    refused(&args, "`convoy memory seed` (`--profile reference`");
    args.extend(["--", "--ours", "reference_scene_text,nonsense"]);
    refused(&args, "--ours nonsense after `--`");
    refused(
        &[
            "bench",
            "scale",
            "--cavs",
            "8",
            "--beacon-every",
            "0",
            "--json",
        ],
        "run.beacon_every",
    );
    let _ = std::fs::remove_dir_all(&dir);
}
