//! A whole episode over real processes, real SUMO and real Zenoh.

use convoy_e2e::*;
use std::time::Duration;

fn check_results(out: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let s = summary(out)?;
    for key in [
        "task",
        "seed",
        "env_vehicles",
        "cavs",
        "backend",
        "success",
        "collision",
        "degraded",
        "steps",
        "sim_time_s",
        "wall_time_s",
        "mean_speed_mps",
        "reference_average_speed_mps",
        "mean_position_error_m",
        "decisions",
        "missed_commands",
        "missed_commands_by_vehicle",
        "steps_per_s",
    ] {
        assert!(s.get(key).is_some(), "summary.json lacks {key}: {s}");
    }
    let csv = std::fs::read_to_string(out.join("steps.csv"))?;
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("step,vehicle,x,y,lane,speed,planned_speed,target_lane,target_speed,position_error,task")
    );
    let mut last: Option<(u64, u32)> = None;
    let mut rows = 0;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 11, "{line}");
        let key = (
            f[0].parse::<u64>()?,
            f[1].trim_start_matches("veh").parse::<u32>()?,
        );
        if let Some(prev) = last {
            assert!(key > prev, "rows out of order: {prev:?} then {key:?}");
        }
        for v in &f[2..10] {
            v.parse::<f64>()?;
        }
        assert!(
            ["avoid", "join", "leave", "left", "escort"].contains(&f[10]),
            "task: {line}"
        );
        assert_eq!(
            f[2].split('.').nth(1).map(str::len),
            Some(4),
            "fixed decimals: {line}"
        );
        last = Some(key);
        rows += 1;
    }
    assert!(rows > 1000, "only {rows} rows");
    let decisions = std::fs::read_to_string(out.join("decisions.jsonl"))?;
    let mut n = 0;
    for line in decisions.lines() {
        let d: serde_json::Value = serde_json::from_str(line)?;
        for key in [
            "step",
            "vehicle",
            "backend",
            "action",
            "reasoning",
            "latency_ms",
        ] {
            assert!(d.get(key).is_some(), "decision lacks {key}: {line}");
        }
        assert!(d["reasoning"].as_str().unwrap_or("").contains("####"));
        n += 1;
    }
    assert_eq!(Some(n), s["decisions"].as_u64());
    assert!(n > 0);
    Ok(s)
}

/// One avoid episode: one agent process per CAV while it runs, a verdict, results that
/// parse; the same run again under CPU load gives a byte-identical steps.csv.
#[test]
fn avoid_episode_is_deterministic_under_load() -> anyhow::Result<()> {
    let a = temp_dir("episode-a");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "1"],
        &a,
    )?;
    // During the run: one convoy-agent process per CAV (and one bridge). Counted once
    // SUMO runs: while the bridge forks netconvert and SUMO, the child briefly carries
    // the bridge's command line.
    let agents = poll(Duration::from_secs(60), "8 agent processes", || {
        let procs = fleet_processes(&a);
        let n = procs
            .iter()
            .filter(|(_, name)| name == "convoy-agent")
            .count();
        let sumo = procs.iter().any(|(_, name)| name == "sumo");
        (n == 8 && sumo).then_some(procs)
    })?;
    assert_eq!(
        agents.iter().filter(|(_, n)| n == "convoy-bridge").count(),
        1
    );
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(120))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("verdict: "), "{stdout}");
    assert!(
        stdout.contains(&format!("results: {}", a.display())),
        "{stdout}"
    );
    let s = check_results(&a)?;
    assert_eq!(s["degraded"], false, "{s}");
    assert_eq!(s["cavs"], 8);
    assert_eq!(s["profile"], "default");
    assert_eq!(s["switches"], serde_json::json!([]));
    // Every child has exited.
    assert!(fleet_processes(&a).is_empty(), "children left behind");

    // Again, while two CPU-heavy processes compete for the two cores.
    let mut hogs: Vec<std::process::Child> = (0..2)
        .map(|_| {
            std::process::Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .spawn()
        })
        .collect::<Result<_, _>>()?;
    let b = temp_dir("episode-b");
    let result = run_to_end(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "1"],
        &b,
    );
    for h in &mut hogs {
        let _ = h.kill();
        let _ = h.wait();
    }
    let (code, stdout, stderr) = result?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert_eq!(summary(&b)?["degraded"], false);
    let csv_a = std::fs::read(a.join("steps.csv"))?;
    let csv_b = std::fs::read(b.join("steps.csv"))?;
    assert!(csv_a == csv_b, "steps.csv differs between identical runs");
    Ok(())
}

/// Beacons every 4 steps (10 Hz V2V, dead reckoning in between) still run to a verdict.
#[test]
fn ten_hertz_beacons_run_to_a_verdict() -> anyhow::Result<()> {
    // Also from another working directory with a relative results folder, as the
    // README's command runs it.
    let base = temp_dir("beacon4");
    let output = convoy()?
        .current_dir(&base)
        .args([
            "run",
            "--llm",
            "rules",
            "--env-vehicles",
            "30",
            "--seed",
            "2",
            "--beacon-every",
            "4",
        ])
        .args(["--out", "rel/results", "--quiet"])
        .output()?;
    let (stdout, stderr) = (
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr),
    );
    assert_eq!(output.status.code(), Some(0), "{stdout}\n{stderr}");
    let out = base.join("rel/results");
    assert!(
        stdout.contains(&format!("results: {}", out.display())),
        "{stdout}"
    );
    let s = check_results(&out)?;
    assert_eq!(s["beacon_every"], 4);
    assert_eq!(s["degraded"], false, "{s}");
    Ok(())
}

/// The target speed each CAV logged at each step, from `steps.csv`.
fn target_speeds(
    out: &std::path::Path,
) -> anyhow::Result<std::collections::BTreeMap<(u64, String), f64>> {
    let csv = std::fs::read_to_string(out.join("steps.csv"))?;
    let mut rows = std::collections::BTreeMap::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        rows.insert((f[0].parse()?, f[1].to_owned()), f[8].parse()?);
    }
    Ok(rows)
}

/// The reference's planning order (`targets_in_planning_order`): veh8, at the front of
/// its lane, accelerates at step 20; veh6 behind it blends towards veh8's new target in
/// the same step (25.5 m/s at step 20), as the authors' loop does, where our agents,
/// hearing it in veh8's next beacon, blend one step later. veh4 behind veh6 (a larger
/// number ahead, not deciding) follows at step 21 either way.
#[test]
fn the_reference_blends_towards_the_fronts_target_of_the_same_step() -> anyhow::Result<()> {
    let base = temp_dir("planning-order");
    std::fs::create_dir_all(&base)?;
    let script = base.join("script.jsonl");
    std::fs::write(
        &script,
        "{\"step\": 20, \"vehicle\": \"veh8\", \"action\": 3}\n",
    )?;
    let script = script.display().to_string();
    let mut at = Vec::new();
    for ours in [false, true] {
        let out = base.join(if ours { "ours" } else { "theirs" });
        let mut args = vec![
            "--llm",
            "replay",
            "--replay",
            &script,
            "--profile",
            "reference",
            "--shield",
            "off",
            "--env-vehicles",
            "0",
            "--seed",
            "1",
            "--max-steps",
            "30",
        ];
        if ours {
            args.extend(["--ours", "targets_in_planning_order"]);
        }
        let (code, stdout, stderr) = run_to_end(&args, &out)?;
        assert_eq!(code, 0, "{stdout}\n{stderr}");
        let s = summary(&out)?;
        assert_eq!(s["beacons_missed"], 0, "{s}");
        at.push(target_speeds(&out)?);
    }
    let v = |run: usize, step: u64, veh: &str| at[run][&(step, veh.to_owned())];
    for run in 0..2 {
        assert_eq!(v(run, 20, "veh8"), 26.0, "veh8 accelerated");
        assert_eq!(v(run, 19, "veh6"), 25.0);
    }
    assert_eq!(
        (v(0, 20, "veh6"), v(0, 21, "veh6")),
        (25.5, 25.75),
        "theirs: the same step"
    );
    assert_eq!(
        (v(1, 20, "veh6"), v(1, 21, "veh6")),
        (25.0, 25.5),
        "ours: one step later"
    );
    assert_eq!((v(0, 20, "veh4"), v(0, 21, "veh4")), (25.0, 25.25));
    assert_eq!((v(1, 21, "veh4"), v(1, 22, "veh4")), (25.0, 25.25));
    Ok(())
}

/// The paper's setting, `--profile reference --shield off`: the authors' traffic and
/// planner switches run to a verdict, and the summary says which switches were set.
#[test]
fn the_reference_profile_runs_to_a_verdict_and_lists_its_switches() -> anyhow::Result<()> {
    let out = temp_dir("reference");
    let (code, stdout, stderr) = run_to_end(
        &[
            "--llm",
            "rules",
            "--profile",
            "reference",
            "--shield",
            "off",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
        ],
        &out,
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = check_results(&out)?;
    assert_eq!(s["profile"], "reference", "{s}");
    let switches: Vec<&str> = s["switches"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    for want in [
        "hold_convoy_only",
        "coordinate_avoiding_front_only",
        "traffic.insertion = sumo",
        "traffic.route = first_edge",
        "convoy.decel = 50",
        "convoy.speed_mode = 31",
        "position_error_centimetres",
        "stale_later_ids",
        "search_again_on_decisions",
        "join_heads_for_its_lane",
        "leaver_keeps_graph_term",
        "speed_actions_gated_by_sumo_speed",
        "held_change_moves_at_centre",
        "targets_in_planning_order",
        "reference_scene_text",
        "search_to_traffic",
        "strict_answer",
        "run.radio_range = 150",
        "referee.position_error = centimetres",
        "referee.leave = no_neighbour",
        "referee.collisions = neighbours",
    ] {
        assert!(switches.contains(&want), "{want} not in {switches:?}");
    }
    assert_eq!(s["shield"], false);
    assert_eq!(s["graph_term"], "mean", "the authors' law: {s}");
    // The position error in steps.csv is theirs: whole centimetres.
    let csv = std::fs::read_to_string(out.join("steps.csv"))?;
    let header: Vec<&str> = csv.lines().next().unwrap_or("").split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "position_error")
        .ok_or_else(|| anyhow::anyhow!("no position_error column in {header:?}"))?;
    let mut nonzero = 0;
    for line in csv.lines().skip(1) {
        let e: f64 = line.split(',').nth(col).unwrap_or("").parse()?;
        assert!(
            ((e * 100.0).round() - e * 100.0).abs() < 1e-6,
            "{e} is not whole centimetres: {line}"
        );
        nonzero += usize::from(e > 0.0);
    }
    assert!(nonzero > 0, "every position error was 0");

    // An ablation: the reference with ours for one planner switch and one scenario
    // field (a scenario text over the preset); the others stay theirs.
    let ablated = temp_dir("reference-ablated");
    let (code, stdout, stderr) = run_to_end(
        &[
            "--llm",
            "rules",
            "--profile",
            "reference",
            "--ours",
            "hold_convoy_only,position_error_centimetres,search_to_traffic",
            "--scenario-toml",
            "[traffic]\ninsertion = \"spaced\"\n",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            "200",
            "--animate",
        ],
        &ablated,
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&ablated)?;
    // The road from above: 50 frames of 0.1 s, the environment and links recorded.
    for f in [
        "road.gif",
        "road-given.png",
        "road-halfway.png",
        "road-completed.png",
    ] {
        let path = ablated.join("plots").join(f);
        assert!(
            path.metadata().is_ok_and(|m| m.len() > 1000),
            "{}",
            path.display()
        );
    }
    let road = std::fs::read_to_string(ablated.join("road.csv"))?;
    let frames: std::collections::BTreeSet<&str> = road
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .collect();
    assert_eq!(frames.len(), 50, "one frame every 4 steps of 200");
    assert!(
        std::fs::read_to_string(ablated.join("links.csv"))?
            .lines()
            .count()
            > 50
    );
    let switches: Vec<&str> = s["switches"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    assert!(!switches.contains(&"hold_convoy_only"), "{switches:?}");
    // One name sets both halves of the position error (and of the search's reach:
    // the radio's) back to ours.
    for ours in [
        "position_error_centimetres",
        "referee.position_error = centimetres",
        "search_to_traffic",
        "run.radio_range = 150",
    ] {
        assert!(!switches.contains(&ours), "{switches:?}");
    }
    assert!(
        switches.contains(&"referee.leave = no_neighbour"),
        "{switches:?}"
    );
    assert!(
        !switches.contains(&"traffic.insertion = sumo"),
        "{switches:?}"
    );
    assert!(
        switches.contains(&"coordinate_avoiding_front_only"),
        "{switches:?}"
    );
    assert!(
        switches.contains(&"traffic.route = first_edge"),
        "{switches:?}"
    );
    // `--ours` means nothing under the default profile: refused before anything starts.
    let (code, _, stderr) = run_to_end(
        &["--llm", "rules", "--ours", "hold_convoy_only"],
        &temp_dir("ours-default"),
    )?;
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("--profile reference"), "{stderr}");
    Ok(())
}
