//! Faults and bad input: a killed agent, SUMO dying, Ctrl-C, a stopped router,
//! malformed payloads, unknown ids, missing SUMO, malformed scenario files.

use convoy_e2e::*;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::time::Duration;

fn pid_of(out: &std::path::Path, name: &str, arg: Option<&str>) -> Option<u32> {
    fleet_processes(out).into_iter().find_map(|(pid, n)| {
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        (n == name && arg.is_none_or(|a| cmd.contains(a))).then_some(pid)
    })
}

/// Waits until the run writing to `out` has more than `lines` lines of steps.csv.
fn wait_for_rows(out: &std::path::Path, lines: usize) -> anyhow::Result<()> {
    poll(Duration::from_secs(60), "the run to get going", || {
        (csv_lines(out) > lines).then_some(())
    })
}

/// kill -9 of one agent mid-run: its vehicle goes on along its lane, its misses are
/// counted by vehicle, the run ends degraded with a verdict, every child exits.
#[test]
fn killed_agent_degrades_the_run_but_it_ends() -> anyhow::Result<()> {
    let out = temp_dir("kill-agent");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "3"],
        &out,
    )?;
    wait_for_rows(&out, 800)?;
    let pid = poll(Duration::from_secs(5), "veh3's process", || {
        pid_of(&out, "convoy-agent", Some("--id veh3 "))
    })?;
    kill(Pid::from_raw(pid as i32), Signal::SIGKILL)?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(120))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("(degraded)"), "{stdout}");
    assert!(stdout.contains("veh3"), "{stdout}");
    let s = summary(&out)?;
    assert_eq!(s["degraded"], true);
    let by = &s["missed_commands_by_vehicle"];
    let missed = by["veh3"].as_u64().unwrap_or(0);
    assert!(missed > 10, "{s}");
    assert_eq!(
        by.as_object().map(|m| m.len()),
        Some(1),
        "only veh3 missed: {s}"
    );
    assert_eq!(s["missed_commands"].as_u64(), Some(missed));
    let failures = s["child_failures"].to_string();
    assert!(failures.contains("veh3"), "{failures}");
    // veh3 went on along its lane: x grows, lane constant over its missed steps.
    let csv = std::fs::read_to_string(out.join("steps.csv"))?;
    let veh3: Vec<(f64, String)> = csv
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("veh3"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[2].parse().unwrap_or(0.0), f[4].to_owned())
        })
        .collect();
    let tail = &veh3[veh3.len().saturating_sub(missed as usize)..];
    assert!(tail.windows(2).all(|w| w[1].0 > w[0].0 && w[1].1 == w[0].1));
    assert!(fleet_processes(&out).is_empty(), "children left behind");
    Ok(())
}

/// SUMO dying mid-run: a clear one-line error, a non-zero exit, an aborted verdict.
#[test]
fn sumo_dying_mid_run_aborts_cleanly() -> anyhow::Result<()> {
    let out = temp_dir("kill-sumo");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "4"],
        &out,
    )?;
    wait_for_rows(&out, 400)?;
    let pid = poll(Duration::from_secs(5), "SUMO", || {
        pid_of(&out, "sumo", None)
    })?;
    kill(Pid::from_raw(pid as i32), Signal::SIGKILL)?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(60))?;
    assert_eq!(code, 2, "{stdout}\n{stderr}");
    assert!(stdout.contains("verdict: aborted: SUMO failed"), "{stdout}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(summary(&out)?["verdict"], "aborted");
    assert!(fleet_processes(&out).is_empty(), "children left behind");
    Ok(())
}

/// Ctrl-C: the run stops with a verdict, every child exits.
#[test]
fn interrupt_stops_everything() -> anyhow::Result<()> {
    let out = temp_dir("sigint");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "5"],
        &out,
    )?;
    wait_for_rows(&out, 100)?;
    kill(Pid::from_raw(child.id() as i32), Signal::SIGINT)?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(30))?;
    assert_eq!(code, 2, "{stdout}\n{stderr}");
    assert!(stdout.contains("aborted: interrupted"), "{stdout}");
    assert!(out.join("summary.json").exists());
    assert!(fleet_processes(&out).is_empty(), "children left behind");
    Ok(())
}

/// Malformed Zenoh payloads on the command and V2V keys are dropped and counted; the
/// run goes on to its verdict. A hand-started agent with an unknown id is refused.
#[test]
fn malformed_payloads_and_unknown_ids_are_refused() -> anyhow::Result<()> {
    let out = temp_dir("garbage");
    let child = spawn_run(
        // Our own checks, without the access control that would keep the garbage out.
        &[
            "--llm",
            "rules",
            "--env-vehicles",
            "20",
            "--seed",
            "6",
            "--insecure",
        ],
        &out,
    )?;
    let (run, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
    wait_for_rows(&out, 50)?;
    let status = std::process::Command::new(bin("convoy-fault-publisher"))
        .args([
            endpoint.as_str(),
            "30",
            &format!("convoy/{run}/command/veh2"),
            &format!("convoy/{run}/v2v/veh5"),
        ])
        .status()?;
    assert!(status.success());
    let rogue = std::process::Command::new(bin("convoy-agent"))
        .args(["--id", "veh99", "--run", &run, "--connect", &endpoint])
        .args(["--fleet-timeout", "10"])
        .output()?;
    let stderr = String::from_utf8_lossy(&rogue.stderr);
    assert_eq!(rogue.status.code(), Some(1), "{stderr}");
    let last = stderr.lines().last().unwrap_or("");
    assert!(last.contains("unknown vehicle id veh99"), "{stderr}");
    assert!(!stderr.contains("panicked"));
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(120))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert!(s["malformed_messages"].as_u64().unwrap_or(0) >= 30, "{s}");
    // Counted by reason: garbage does not decode, and the reasons add up.
    let by = &s["malformed_by_reason"];
    assert!(by["undecodable"].as_u64().unwrap_or(0) >= 30, "{s}");
    let sum: u64 = by
        .as_object()
        .into_iter()
        .flatten()
        .filter_map(|(_, n)| n.as_u64())
        .sum();
    assert_eq!(Some(sum), s["malformed_messages"].as_u64(), "{s}");
    assert!(!s["verdict"].as_str().unwrap_or("").is_empty());
    Ok(())
}

/// Well-formed commands that move a CAV where it cannot go (a 50 m teleport, a
/// not-a-number pose, a 3 m sideways jump, reversing, a jump over a lane), forged for
/// veh2 at every step: the bridge refuses each on arrival and counts it by reason, and
/// veh2's own command still drives it, so the run's steps.csv is byte for byte the one
/// without the forger.
#[test]
fn forged_commands_are_refused_and_change_nothing() -> anyhow::Result<()> {
    let args = [
        "--llm",
        "rules",
        "--env-vehicles",
        "20",
        "--seed",
        "7",
        "--max-steps",
        "1200",
        // Our own checks, without the access control that would keep the forger out.
        "--insecure",
    ];
    let clean = temp_dir("forge-clean");
    let (code, stdout, stderr) = run_to_end(&args, &clean)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let out = temp_dir("forged");
    let child = spawn_run(&args, &out)?;
    let (run, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
    let forger = std::process::Command::new(bin("convoy-fault-publisher"))
        .args(["forge", endpoint.as_str(), run.as_str(), "veh2", "120"])
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    // The forger outlives the run: stop it.
    let _ = kill(Pid::from_raw(forger.id() as i32), Signal::SIGKILL);
    let _ = forger.wait_with_output();
    let s = summary(&out)?;
    let refused = s["refused"].as_object().cloned().unwrap_or_default();
    let count = |k: &str| refused.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
    let total: u64 = refused.values().filter_map(|v| v.as_u64()).sum();
    assert!(total > 100, "forged commands refused: {s}");
    for reason in [
        "command_too_fast",
        "command_not_finite",
        "command_sideways_too_fast",
        "command_backwards",
    ] {
        assert!(count(reason) > 0, "{reason}: {refused:?}");
    }
    assert!(
        count("command_lane_jump") + count("command_off_road") > 0,
        "{refused:?}"
    );
    assert_eq!(
        std::fs::read(clean.join("steps.csv"))?,
        std::fs::read(out.join("steps.csv"))?,
        "the forged commands changed the run"
    );
    let _ = std::fs::remove_dir_all(&clean);
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

/// A perception that changes the run's constants (here its beacon period, for the next
/// step) is refused by its agent, not fatal, and a beacon for a step far outside the
/// protocol's window (episode and step u32::MAX and u64::MAX) is ignored; both are
/// counted by reason in summary.json, and the run goes on to its verdict.
#[test]
fn forged_perceptions_and_beacons_out_of_window_are_refused() -> anyhow::Result<()> {
    let out = temp_dir("forged-perception");
    let child = spawn_run(
        &[
            "--llm",
            "rules",
            "--env-vehicles",
            "20",
            "--seed",
            "8",
            "--max-steps",
            "800",
            // Our own checks, without the access control that would keep the forger out.
            "--insecure",
        ],
        &out,
    )?;
    let (run, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
    let forger = std::process::Command::new(bin("convoy-fault-publisher"))
        .args([
            "forge-perception",
            endpoint.as_str(),
            run.as_str(),
            "veh3",
            "10",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
    let _ = kill(Pid::from_raw(forger.id() as i32), Signal::SIGKILL);
    let _ = forger.wait_with_output();
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        !stderr.contains("veh3 exited"),
        "the forged perceptions killed veh3: {stderr}"
    );
    let s = summary(&out)?;
    let refused = &s["refused"];
    assert!(
        refused["perception_refused"].as_u64().unwrap_or(0) > 0,
        "{s}"
    );
    assert!(
        refused["beacon_out_of_window"].as_u64().unwrap_or(0) > 0,
        "{s}"
    );
    assert!(!s["verdict"].as_str().unwrap_or("").is_empty());
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

/// Bad input: one clear line, a non-zero exit, no panic.
#[test]
fn bad_input_gets_one_clear_line() -> anyhow::Result<()> {
    let dir = temp_dir("bad-input");
    let check = |args: &[&str], expect: &str| -> anyhow::Result<()> {
        let output = convoy()?.args(args).output()?;
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{args:?}: {stderr}");
        let line = stderr.lines().last().unwrap_or("");
        assert!(line.starts_with("convoy: error:"), "{args:?}: {stderr}");
        assert!(line.contains(expect), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        Ok(())
    };
    let out = dir.join("r");
    let out = out.to_str().unwrap_or("r");
    check(
        &["run", "--sumo", "/nonexistent/sumo", "--out", out],
        "does not exist",
    )?;
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[road]\nlanes = \"three\"\n")?;
    let bad = bad.to_str().unwrap_or("");
    check(
        &["run", "--scenario", bad, "--out", out],
        "malformed scenario",
    )?;
    let unknown = dir.join("unknown.toml");
    std::fs::write(&unknown, "[road]\nlanez = 3\n")?;
    check(
        &[
            "run",
            "--scenario",
            unknown.to_str().unwrap_or(""),
            "--out",
            out,
        ],
        "lanez",
    )?;
    check(
        &["run", "--scenario", "/nonexistent.toml", "--out", out],
        "cannot read",
    )?;
    // The agent binary refuses a malformed id before touching the network.
    let output = std::process::Command::new(bin("convoy-agent"))
        .args([
            "--id",
            "veh/1",
            "--run",
            "x",
            "--connect",
            "tcp/127.0.0.1:1",
        ])
        .output()?;
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("invalid vehicle id"));
    Ok(())
}

/// veh3's steps since the start: `missed` commands of a vehicle are the steps the
/// bridge moved it without one; a vehicle back in the run misses no more.
fn missed_of(s: &serde_json::Value, veh: &str) -> u64 {
    s["missed_commands_by_vehicle"][veh].as_u64().unwrap_or(0)
}

/// kill -9 of an agent at step 400, started again by hand a second later with the
/// command the README gives (`CONVOY_ARGS="$(cat DIR/agent-args.json)" convoy-agent
/// --id veh3`): it rejoins, its commands resume, the run ends with a verdict.
#[test]
fn a_killed_agent_started_again_by_hand_rejoins() -> anyhow::Result<()> {
    let out = temp_dir("restart-agent");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "3"],
        &out,
    )?;
    wait_for_rows(&out, 400 * 8)?;
    let pid = poll(Duration::from_secs(5), "veh3's process", || {
        pid_of(&out, "convoy-agent", Some("--id veh3 "))
    })?;
    kill(Pid::from_raw(pid as i32), Signal::SIGKILL)?;
    let killed_at = (csv_lines(&out) / 8) as u64;
    std::thread::sleep(Duration::from_secs(1));
    let args = std::fs::read_to_string(out.join("agent-args.json"))?;
    let log = std::fs::File::create(out.join("logs/veh3-again.log"))?;
    let mut again = std::process::Command::new(bin("convoy-agent"))
        .env("CONVOY_ARGS", args.trim())
        .args(["--id", "veh3"])
        .stdin(std::process::Stdio::null())
        .stderr(log)
        .spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(120))?;
    let restarted = again.wait()?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(restarted.success(), "the restarted agent failed");
    let s = summary(&out)?;
    let missed = missed_of(&s, "veh3");
    let steps = s["steps"].as_u64().unwrap_or(0);
    assert!(
        missed > 0 && killed_at + missed < steps,
        "veh3 never came back: {s}"
    );
    eprintln!("veh3 killed at about step {killed_at}, back after {missed} steps");
    assert!(fleet_processes(&out).is_empty(), "processes left behind");
    Ok(())
}

/// SIGSTOP of an agent: the bridge stops waiting for it within the lease (its CAV
/// moves on without it); SIGCONT: it rejoins (it does not take the others' vanished
/// tokens for the end of the run) and the run ends with a verdict.
#[test]
fn a_stopped_agent_is_absent_and_rejoins_when_continued() -> anyhow::Result<()> {
    let out = temp_dir("stop-agent");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "1"],
        &out,
    )?;
    wait_for_rows(&out, 400 * 8)?;
    let pid = poll(Duration::from_secs(5), "veh1's process", || {
        pid_of(&out, "convoy-agent", Some("--id veh1 "))
    })?;
    let stopped_at = csv_lines(&out) / 8;
    kill(Pid::from_raw(pid as i32), Signal::SIGSTOP)?;
    // The others go on without it: the run advances while it is stopped.
    poll(
        Duration::from_secs(10),
        "the run to go on without veh1",
        || (csv_lines(&out) / 8 > stopped_at + 100).then_some(()),
    )?;
    std::thread::sleep(Duration::from_secs(1));
    kill(Pid::from_raw(pid as i32), Signal::SIGCONT)?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(120))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    let missed = missed_of(&s, "veh1");
    let steps = s["steps"].as_u64().unwrap_or(0);
    assert!(missed >= 100, "{s}");
    assert!(
        stopped_at as u64 + missed < steps,
        "veh1 never came back: {s}"
    );
    assert_eq!(s["child_failures"].as_array().map(Vec::len), Some(0), "{s}");
    assert!(fleet_processes(&out).is_empty(), "processes left behind");
    Ok(())
}

/// kill -9 of the coordinator: every child (bridge, SUMO, agents) is gone within 2 s.
#[test]
fn a_killed_coordinator_takes_every_child_down() -> anyhow::Result<()> {
    let out = temp_dir("kill-coordinator");
    let child = spawn_run(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "2"],
        &out,
    )?;
    wait_for_rows(&out, 200 * 8)?;
    let before = fleet_processes(&out);
    assert!(before.len() >= 10, "bridge, SUMO and 8 agents: {before:?}");
    kill(Pid::from_raw(child.id() as i32), Signal::SIGKILL)?;
    let killed = std::time::Instant::now();
    let _ = wait_with_timeout(child, Duration::from_secs(10));
    poll(Duration::from_secs(2), "every child to exit", || {
        fleet_processes(&out).is_empty().then_some(())
    })
    .map_err(|e| anyhow::anyhow!("{e}: left {:?}", fleet_processes(&out)))?;
    eprintln!(
        "every child gone {:?} after the coordinator",
        killed.elapsed()
    );
    Ok(())
}

/// SIGSTOP of a local run's router (`--topology router`) for two and a half leases:
/// every link through it runs out and every token with it, for every process at once;
/// SIGCONT: the sessions reconnect. No process takes the vanished tokens for the end
/// of the run (`node::vanish`): it goes on to a verdict, and every child is still there
/// at the end.
#[test]
fn a_router_stopped_for_longer_than_the_lease_does_not_end_the_run() -> anyhow::Result<()> {
    let out = temp_dir("stop-router");
    let child = spawn_run(
        &[
            "--llm",
            "rules",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--topology",
            "router",
        ],
        &out,
    )?;
    wait_for_rows(&out, 300 * 8)?;
    let router = poll(Duration::from_secs(5), "the run's router", || {
        let (_, endpoint) = bus_of(&out)?;
        processes_with(&format!(" router --listen {endpoint} "))
            .first()
            .map(|(pid, _)| *pid)
    })?;
    let stopped_at = csv_lines(&out) / 8;
    kill(Pid::from_raw(router as i32), Signal::SIGSTOP)?;
    std::thread::sleep(Duration::from_millis(2500));
    kill(Pid::from_raw(router as i32), Signal::SIGCONT)?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_ne!(s["verdict"], "aborted", "{s}");
    let steps = s["steps"].as_u64().unwrap_or(0);
    assert!(
        steps > stopped_at as u64 + 200,
        "the run stopped at the router's stop ({stopped_at} of {steps}): {s}"
    );
    assert_eq!(s["child_failures"].as_array().map(Vec::len), Some(0), "{s}");
    assert!(fleet_processes(&out).is_empty(), "processes left behind");
    Ok(())
}
