//! Faults and bad input: a killed agent, SUMO dying, Ctrl-C, malformed payloads,
//! unknown ids, missing SUMO, malformed scenario files.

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
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "6"],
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
    assert!(!s["verdict"].as_str().unwrap_or("").is_empty());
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
