//! Decisions that matter, over real processes, SUMO and Zenoh: the action shield
//! against the `adversary` backend (it crashes without the shield and not with it), and
//! real time with a model endpoint slower than the steps.

use convoy_e2e::*;
use std::time::Duration;

/// The seed and density at which the adversary crashes with the shield off (measured:
/// see the closing note of the shield's issue).
const CRASH: [&str; 4] = ["--env-vehicles", "20", "--seed", "1"];

/// The adversary with `--shield off` drives into somebody; with the shield on, the same
/// episode ends without a collision, with its vetoes counted and logged (asked action,
/// applied action, reason).
#[test]
fn the_shield_stops_the_adversary() -> anyhow::Result<()> {
    let off = temp_dir("adversary-off");
    let mut args = vec!["--llm", "adversary"];
    args.extend(CRASH);
    args.extend(["--shield", "off"]);
    let (code, stdout, stderr) = run_to_end(&args, &off)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&off)?;
    assert_eq!(
        s["verdict"], "collision",
        "no crash without the shield: {s}"
    );
    assert_eq!(s["shield"], false, "{s}");
    assert_eq!(s["shield_vetoes"], 0, "{s}");
    assert!(
        s["decision_sources"]["adversary"].as_u64().unwrap_or(0) > 0,
        "{s}"
    );

    let on = temp_dir("adversary-on");
    let mut args = vec!["--llm", "adversary"];
    args.extend(CRASH);
    let (code, stdout, stderr) = run_to_end(&args, &on)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&on)?;
    assert_ne!(s["verdict"], "collision", "the shield let it crash: {s}");
    assert_ne!(s["verdict"], "aborted", "{s}");
    let vetoes = s["shield_vetoes"].as_u64().unwrap_or(0);
    assert!(vetoes > 0, "nothing vetoed: {s}");
    let vetoed: Vec<serde_json::Value> = decisions(&on)?
        .into_iter()
        .filter(|d| !d["shield"].is_null())
        .collect();
    assert_eq!(vetoed.len() as u64, vetoes);
    for d in &vetoed {
        assert_eq!(d["source"], "adversary", "{d}");
        assert_ne!(d["shield"]["asked"], d["action"], "{d}");
        let reason = d["shield"]["reason"].as_str().unwrap_or("");
        assert!(reason.contains("is unsafe"), "{d}");
        // The answer text is the adversary's: it names the action it asked for.
        let asked = d["shield"]["asked"].as_str().unwrap_or("");
        let named = d["reasoning"]
            .as_str()
            .unwrap_or("")
            .lines()
            .last()
            .unwrap_or("");
        assert!(!asked.is_empty() && named.starts_with("#### "), "{d}");
    }
    Ok(())
}

/// Real time against an endpoint that answers every request after 2 s: the steps go on
/// at the wall clock's pace (nothing waits for the model), answers are applied late with
/// their age, decision steps that find a request still running count overruns, and the
/// run ends with a verdict.
#[test]
fn in_real_time_a_slow_model_does_not_hold_the_steps() -> anyhow::Result<()> {
    let (mut server, url) = fake_llm(&["--good", "--delay-ms", "2000"])?;
    let out = temp_dir("realtime").join("r");
    let child = spawn_run(
        &[
            "--llm",
            "openai",
            "--llm-url",
            &url,
            "--llm-model",
            "fake",
            "--llm-timeout",
            "5",
            "--few-shot",
            "0",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            "400",
            "--realtime",
        ],
        &out,
    )?;
    let result = wait_with_timeout(child, Duration::from_secs(120));
    let _ = server.kill();
    let _ = server.wait();
    let (code, stdout, stderr) = result?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_ne!(s["verdict"], "aborted", "{s}");
    assert_ne!(s["verdict"], "collision", "{s}");
    assert_eq!(s["realtime"], 1.0, "{s}");
    assert_eq!(s["steps"], 400, "{s}");
    // 400 steps of 25 ms: 10 s of wall clock, not 2 s per decision round.
    let wall = s["wall_time_s"].as_f64().unwrap_or(0.0);
    assert!(
        (9.5..60.0).contains(&wall),
        "paced to the clock: {wall} s: {s}"
    );
    // Every answer took 2 s = 80 steps; the decision steps between count overruns.
    let age = s["decision_age_steps"]["p50"].as_f64().unwrap_or(0.0);
    assert!(age >= 70.0, "answers land about 80 steps late: {s}");
    assert!(s["decision_overruns"].as_u64().unwrap_or(0) > 0, "{s}");
    let lines: Vec<serde_json::Value> = decisions(&out)?
        .into_iter()
        .filter(|d| d["source"] == "model")
        .collect();
    assert!(!lines.is_empty(), "no model decision landed: {s}");
    for d in &lines {
        assert!(d["age_steps"].as_u64().unwrap_or(0) >= 70, "{d}");
        assert!(d["latency_ms"].as_f64().unwrap_or(0.0) >= 2000.0, "{d}");
    }
    Ok(())
}
