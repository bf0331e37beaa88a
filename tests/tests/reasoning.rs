//! The reasoning module end to end: the local model deciding in a real run, an
//! OpenAI-compatible endpoint that misbehaves in every way, and exact replay.

use anyhow::Context;
use convoy_e2e::*;

#[test]
fn replay_reproduces_a_recorded_run_byte_for_byte() -> anyhow::Result<()> {
    let dir = temp_dir("replay");
    let (a, b) = (dir.join("a"), dir.join("b"));
    let (code, _, stderr) = run_to_end(
        &["--llm", "rules", "--env-vehicles", "20", "--seed", "3"],
        &a,
    )?;
    assert_eq!(code, 0, "{stderr}");
    let log = a.join("decisions.jsonl");
    let log = log.to_str().context("path")?;
    let (code, stdout, stderr) = run_to_end(
        &[
            "--llm",
            "replay",
            "--replay",
            log,
            "--env-vehicles",
            "20",
            "--seed",
            "3",
        ],
        &b,
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let csv_a = std::fs::read(a.join("steps.csv"))?;
    let csv_b = std::fs::read(b.join("steps.csv"))?;
    assert!(
        csv_a == csv_b,
        "replayed steps.csv differs from the recorded one"
    );
    let (da, db) = (decisions(&a)?, decisions(&b)?);
    assert_eq!(da.len(), db.len());
    for (x, y) in da.iter().zip(&db) {
        assert_eq!(
            (&x["step"], &x["vehicle"], &x["action"]),
            (&y["step"], &y["vehicle"], &y["action"])
        );
        assert_eq!(y["source"], "replay");
    }
    // A missing replay file is a clear error before anything starts.
    let (code, _, stderr) = run_to_end(
        &["--llm", "replay", "--replay", "/nonexistent.jsonl"],
        &dir.join("c"),
    )?;
    assert_eq!(code, 2);
    assert!(stderr.contains("no such file"), "{stderr}");
    Ok(())
}

#[test]
fn a_misbehaving_endpoint_gets_checker_prompts_and_fallbacks_and_the_run_goes_on(
) -> anyhow::Result<()> {
    let (mut server, url) = fake_llm(&["--stall-ms", "3000"])?;
    let out = temp_dir("openai").join("r");
    let result = run_to_end(
        &[
            "--llm",
            "openai",
            "--llm-url",
            &url,
            "--llm-model",
            "fake",
            "--llm-timeout",
            "0.5",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            "200",
            "--few-shot",
            "0",
        ],
        &out,
    );
    let _ = server.kill();
    let _ = server.wait();
    let (code, stdout, stderr) = result?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_ne!(s["verdict"], "aborted", "{s}");
    let sources = &s["decision_sources"];
    for src in ["model", "checker", "fallback"] {
        assert!(
            sources[src].as_u64().unwrap_or(0) > 0,
            "no {src} decision: {s}"
        );
    }
    assert_eq!(s["fallbacks"], sources["fallback"]);
    let lines = decisions(&out)?;
    let reasons: Vec<&str> = lines
        .iter()
        .filter(|d| d["source"] == "fallback")
        .map(|d| d["fallback_reason"].as_str().unwrap_or(""))
        .collect();
    // An answer without `####` and an out-of-range id both go to the checker, which
    // this endpoint answers; a body that is not JSON and a stall fall back.
    for needle in ["malformed response", "timeout"] {
        assert!(
            reasons.iter().any(|r| r.contains(needle)),
            "no fallback for {needle}: {reasons:?}"
        );
    }
    for d in &lines {
        assert_eq!(d["model"], "fake");
        assert!(d["prompt"].is_array(), "{d}");
        assert!(d["scene"].is_object(), "{d}");
        let action = d["action"].as_u64().unwrap_or(99);
        assert!(action <= 4, "{d}");
        if d["source"] == "model" {
            assert_eq!(d["raw_action"], 3, "{d}");
            assert_eq!(d["prompt_tokens"], 321);
        }
        if d["source"] == "checker" {
            // The first answer, the checker's, and any retry after an HTTP 500.
            assert!(d["llm_calls"].as_u64().unwrap_or(0) >= 2, "{d}");
            assert!(d["response"]
                .as_str()
                .unwrap_or("")
                .contains("--- checker ---"));
        }
    }
    let calls: u64 = lines
        .iter()
        .map(|d| d["llm_calls"].as_u64().unwrap_or(0))
        .sum();
    assert_eq!(s["llm_calls"].as_u64(), Some(calls));
    Ok(())
}

#[test]
fn the_reference_profile_prompts_with_its_scene_content_and_its_checker_and_keeps_its_own_memory(
) -> anyhow::Result<()> {
    let (_server, url) = fake_llm(&["--stall-ms", "3000"])?;
    let dir = temp_dir("reference-prompt");
    let model = ["--llm", "openai", "--llm-url", &url, "--llm-model", "fake"];
    // A store of our scene text cannot serve the reference's prompts: refused, saying
    // why and what fills the reference's own.
    let ours = dir.join("ours.redb");
    let lines = dir.join("ours.jsonl");
    let d = "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\nYou: veh1, convoy vehicle in lane 1, at 100 m, 24.0 m/s (target 25.0 m/s), keeping your lane.\nOther vehicles: none.\nConvoy neighbours: none.\n";
    std::fs::write(&lines, format!("{}\n", avoid_experience(d, 1)))?;
    let out = convoy()?
        .args(["memory", "import"])
        .arg(&lines)
        .arg("--memory")
        .arg(&ours)
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut args = model.to_vec();
    let ours_s = ours.to_str().context("path")?;
    args.extend([
        "--profile",
        "reference",
        "--max-steps",
        "10",
        "--memory",
        ours_s,
    ]);
    let (code, _, stderr) = run_to_end(&args, &dir.join("refused"))?;
    assert_ne!(code, 0);
    assert!(
        stderr.contains("ours/2 scene text, not reference/1")
            && stderr.contains("convoy memory seed --profile reference"),
        "{stderr}"
    );

    // Three-shot on a store of its own, which the run's decisions go into.
    let store = dir.join("reference.redb");
    let store_s = store.to_str().context("path")?;
    let run = |out: &std::path::Path, steps: &str, writeback: &str| {
        let mut args = model.to_vec();
        args.extend([
            "--profile",
            "reference",
            "--llm-timeout",
            "0.5",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            steps,
            "--memory",
            store_s,
            "--memory-writeback",
            writeback,
        ]);
        run_to_end(&args, out)
    };
    let out = dir.join("r");
    let (code, stdout, stderr) = run(&out, "200", "always")?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_ne!(s["verdict"], "aborted", "{s}");
    assert!(
        s["switches"]
            .as_array()
            .is_some_and(|a| a.iter().any(|x| x == "reference_scene_text")),
        "{s}"
    );
    // The endpoint's answers without `####` went to the reference's checker, which it
    // recognises and answers.
    for src in ["model", "checker"] {
        assert!(
            s["decision_sources"][src].as_u64().unwrap_or(0) > 0,
            "no {src} decision: {s}"
        );
    }
    assert!(
        s["memory_writeback"]["added"].as_u64() > Some(0),
        "nothing written back: {s}"
    );
    let lines = decisions(&out)?;
    let mut cue_or_traffic = 0;
    for d in lines.iter().filter(|d| d["prompt"].is_array()) {
        let prompt = d["prompt"].as_array().context("prompt")?;
        // The memory started empty: the system message and the human message, which
        // holds the preface, the scene, the intentions and the actions.
        assert_eq!(prompt.len(), 2, "{d}");
        let human = prompt[1]["content"].as_str().unwrap_or("");
        assert!(
            human.starts_with("The messages above are examples"),
            "{human}"
        );
        assert!(
            human.contains("#### Driving scene:\nRoad: 3 lanes; you drive in "),
            "{human}"
        );
        assert!(human.contains("#### Available actions:\n"), "{human}");
        // The ego's absolute position, from its description.
        let ego = &d["scene"]["ego"];
        let at = format!(
            "You are at ({:.2}, {:.2})",
            ego["x"].as_f64().unwrap_or(f64::NAN),
            ego["y"].as_f64().unwrap_or(f64::NAN)
        );
        assert!(human.contains(&at), "{at}: {human}");
        if human.contains("change to your desired lane")
            || human.contains("Environment vehicles near you:")
        {
            cue_or_traffic += 1;
        }
    }
    // Every avoiding CAV's scene has the traffic or the cue.
    assert!(cue_or_traffic > 0, "no traffic described");
    let stats = convoy()?
        .args(["memory", "stats", "--json", "--memory", store_s])
        .output()?;
    let stats: serde_json::Value = serde_json::from_slice(&stats.stdout)?;
    assert_eq!(stats["format"], "reference", "{stats}");
    // What went in is what the agent's prompt said: its human message, whose scene is
    // the description.
    let exported = convoy()?
        .args(["memory", "export", "--memory", store_s])
        .output()?;
    assert!(
        exported.status.success(),
        "{}",
        String::from_utf8_lossy(&exported.stderr)
    );
    let text = String::from_utf8(exported.stdout)?;
    let mut rows = text.lines();
    let header: serde_json::Value = serde_json::from_str(rows.next().context("a header")?)?;
    assert_eq!(
        header["convoy_memory"]["scene_format"], "reference/1",
        "{header}"
    );
    let mut checked = 0;
    for row in rows.clone() {
        let e: serde_json::Value = serde_json::from_str(row)?;
        let p = &e["provenance"];
        let d = lines
            .iter()
            .find(|d| d["step"] == p["step"] && d["vehicle"] == p["vehicle"])
            .with_context(|| format!("no decision of {p}"))?;
        let prompt = d["prompt"].as_array().context("prompt")?;
        assert_eq!(e["human"], prompt[prompt.len() - 1]["content"], "{e}");
        let scene = format!(
            "#### Driving scene:\n{}\n#### Driving intentions:",
            e["description"].as_str().unwrap_or("?")
        );
        assert!(e["human"].as_str().unwrap_or("").contains(&scene), "{e}");
        checked += 1;
    }
    assert_eq!(
        checked,
        s["memory_writeback"]["added"].as_u64().unwrap_or(0)
    );
    // The run did not succeed (it stopped at --max-steps), and only successes are
    // shown: imported again as successes.
    let successes = dir.join("successes.jsonl");
    let mut as_successes = text.clone();
    for o in ["timeout", "collision"] {
        as_successes =
            as_successes.replace(&format!("\"outcome\":\"{o}\""), "\"outcome\":\"success\"");
    }
    std::fs::write(&successes, as_successes)?;
    let out = convoy()?
        .args(["memory", "import"])
        .arg(&successes)
        .args(["--memory", store_s])
        .output()?;
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && said.contains(&format!("{checked} replaced")),
        "{said}"
    );

    // The next run's prompts show those decisions as the reference's examples: its
    // human messages, each followed by the response.
    let again = dir.join("again");
    let (code, stdout, stderr) = run(&again, "40", "never")?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let mut shown = 0;
    for d in decisions(&again)?.iter().filter(|d| d["prompt"].is_array()) {
        let prompt = d["prompt"].as_array().context("prompt")?;
        assert!(prompt.len() % 2 == 0, "{d}");
        for pair in prompt[1..prompt.len() - 1].chunks(2) {
            let (human, response) = (&pair[0], &pair[1]);
            assert_eq!(
                (&human["role"], &response["role"]),
                (&"user".into(), &"assistant".into()),
                "{d}"
            );
            let text = human["content"].as_str().unwrap_or("");
            assert!(
                text.starts_with("The messages above are examples")
                    && text.contains("#### Driving scene:\nRoad: 3 lanes; you drive in ")
                    && text.contains("#### Driving intentions:\n"),
                "{text}"
            );
            assert!(
                response["content"].as_str().unwrap_or("").contains("####"),
                "{d}"
            );
            shown += 1;
        }
    }
    assert!(shown > 0, "no example shown");
    Ok(())
}

#[test]
fn the_local_model_decides_in_a_real_run_and_its_scores_are_logged() -> anyhow::Result<()> {
    let dir = temp_dir("local");
    let out = dir.join("r");
    let memory = dir.join("memory.redb");
    let (code, stdout, stderr) = run_to_end(
        &[
            "--memory",
            memory.to_str().context("path")?,
            "--memory-timeout",
            "30",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            "60",
            "--log-prompts",
            "hash",
        ],
        &out,
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_eq!(s["backend"], "local");
    let lines = decisions(&out)?;
    let asked: Vec<&serde_json::Value> = lines.iter().filter(|d| d["source"] == "model").collect();
    assert!(!asked.is_empty(), "the model was never asked: {s}");
    for d in asked {
        assert_eq!(d["model"], "SmolLM2-135M-Instruct");
        let scores = d["scores"].as_array().context("scores")?;
        assert_eq!(scores.len(), 5, "{d}");
        assert!(
            scores.iter().all(|x| x.as_f64().is_some_and(|v| v <= 0.0)),
            "{d}"
        );
        // The applied action is the best-scored one (all five are legal here or IDLE).
        assert_eq!(
            d["raw_action"],
            d["response"]
                .as_str()
                .unwrap_or("")
                .rsplit("#### ")
                .next()
                .unwrap_or("")
                .parse::<u64>()
                .unwrap_or(99)
        );
        assert!(
            d["prompt"].is_null() && d["prompt_hash"].as_str().is_some_and(|h| h.len() == 64),
            "{d}"
        );
        assert!(d["prompt_tokens"].as_u64().unwrap_or(0) > 100, "{d}");
        assert!(
            d["cached_tokens"].as_u64() < d["prompt_tokens"].as_u64(),
            "at least the question is read: {d}"
        );
    }
    // A vehicle's second question finds the system message in its model's cache.
    let mut seen = std::collections::BTreeSet::new();
    let again: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|d| d["source"] == "model" && !seen.insert(d["vehicle"].to_string()))
        .collect();
    assert!(!again.is_empty(), "no vehicle was asked twice");
    for d in again {
        assert!(d["cached_tokens"].as_u64() > Some(100), "{d}");
    }
    assert!(s["cached_tokens"]["max"].as_f64() > Some(100.0), "{s}");
    assert_eq!(s["fallbacks"], 0, "{s}");
    // The (empty) memory answered every model decision.
    assert_eq!(s["memory_misses"], 0, "{s}");
    assert!(s["memory_hits"].as_u64() > Some(0), "{s}");
    Ok(())
}

/// The index of the best of five scores (the first on a tie, as the scorer's).
fn best_of(v: &[serde_json::Value]) -> usize {
    let v: Vec<f64> = v.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect();
    (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b })
}

/// One run's decisions fit a calibration; a run with it on another seed logs the
/// calibrated scores (the scores plus the file's bias for the CAV's task) and answers
/// their best, the model's own best staying `raw_action`; an evaluation of the seed it
/// was fitted on is refused.
#[test]
fn a_calibration_fitted_on_one_run_reorders_the_next_runs_scores() -> anyhow::Result<()> {
    let dir = temp_dir("calibrate");
    let common = [
        "--task",
        "join",
        "--env-vehicles",
        "0",
        "--max-steps",
        "40",
        "--few-shot",
        "0",
        "--log-prompts",
        "hash",
    ];
    let first = dir.join("first");
    let (code, stdout, stderr) = run_to_end(&[&common[..], &["--seed", "1"]].concat(), &first)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    for d in decisions(&first)?.iter().filter(|d| d["source"] == "model") {
        assert!(d["rules_action"].as_u64().is_some_and(|a| a <= 4), "{d}");
        assert_eq!(d["calibrated"], serde_json::json!([]), "{d}");
    }
    let cal = dir.join("cal.json");
    let out = convoy()?
        .args(["calibrate", "--out"])
        .arg(&cal)
        .arg(&first)
        .output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("| join |"), "{stdout}");
    let file: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cal)?)?;
    let tasks = file["tasks"].as_array().context("tasks")?;
    let bias_of = |task: &str| {
        tasks
            .iter()
            .find(|t| t["task"] == task)
            .and_then(|t| t["bias"].as_array().cloned())
    };
    assert!(bias_of("join").is_some(), "{file}");
    assert!(
        tasks
            .iter()
            .all(|t| t["fit"]["episodes"] == serde_json::json!(["join/s1"])),
        "{file}"
    );

    let second = dir.join("second");
    let cal_s = cal.to_str().context("path")?;
    let (code, stdout, stderr) = run_to_end(
        &[&common[..], &["--seed", "2", "--calibration", cal_s]].concat(),
        &second,
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let asked: Vec<serde_json::Value> = decisions(&second)?
        .into_iter()
        .filter(|d| d["source"] == "model")
        .collect();
    assert!(!asked.is_empty());
    for d in &asked {
        let task = d["scene"]["task"].as_str().unwrap_or("").to_lowercase();
        let scores = d["scores"].as_array().context("scores")?;
        let calibrated = d["calibrated"].as_array().context("calibrated")?;
        let Some(bias) = bias_of(&task) else {
            assert!(calibrated.is_empty(), "{d}");
            continue;
        };
        assert_eq!(calibrated.len(), 5, "{d}");
        for i in 0..5 {
            let want = scores[i].as_f64().unwrap_or(0.0) + bias[i].as_f64().unwrap_or(0.0);
            assert!(
                (calibrated[i].as_f64().unwrap_or(f64::NAN) - want).abs() < 1e-3,
                "{d}"
            );
        }
        assert_eq!(
            d["raw_action"].as_u64(),
            Some(best_of(scores) as u64),
            "{d}"
        );
        let answered = d["response"]
            .as_str()
            .unwrap_or("")
            .rsplit("#### ")
            .next()
            .unwrap_or("");
        assert_eq!(answered, best_of(calibrated).to_string(), "{d}");
    }

    let out = convoy()?
        .args([
            "eval",
            "--llm",
            "local",
            "--task",
            "join",
            "--env-vehicles",
            "0",
        ])
        .args(["--seeds", "1-2", "--quiet", "--calibration", cal_s, "--out"])
        .arg(dir.join("eval"))
        .output()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{stderr}");
    assert!(
        stderr.contains("join/s1") && stderr.contains("other seeds"),
        "{stderr}"
    );
    Ok(())
}

#[test]
fn the_llm_benchmark_reads_its_examples_from_the_memory_and_counts_cached_tokens(
) -> anyhow::Result<()> {
    let dir = temp_dir("bench-llm");
    let store = dir.join("memory.redb");
    let store_s = store.to_str().context("path")?;
    // Without a store the few-shot setting names what fills one.
    let out = convoy()?
        .args([
            "bench", "llm", "--json", "--rounds", "1", "--memory", store_s,
        ])
        .output()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0));
    assert!(stderr.contains("convoy memory seed"), "{stderr}");

    // Four avoid experiences: every prompt of the few-shot setting shows three of them.
    let seeds = dir.join("seeds.jsonl");
    let mut lines = String::new();
    for i in 0..4 {
        let d = format!(
            "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\nYou: veh{i}, convoy vehicle in lane 1, at {} m, 24.0 m/s (target 25.0 m/s), keeping your lane.\nOther vehicles:\n- lane 1: ahead 30 m at 20 m/s; no vehicle behind.\nConvoy neighbours: none.\n",
            100 * (i + 1)
        );
        lines.push_str(&format!("{}\n", avoid_experience(&d, i)));
    }
    std::fs::write(&seeds, lines)?;
    let out = convoy()?
        .args([
            "memory",
            "import",
            seeds.to_str().context("path")?,
            "--memory",
            store_s,
        ])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out = convoy()?
        .args([
            "bench", "llm", "--json", "--rounds", "1", "--memory", store_s,
        ])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let b: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let (zero, few) = (&b["zero_shot"], &b["few_shot"]);
    let scenes = b["scenes"].as_u64().context("scenes")?;
    for s in [zero, few] {
        assert_eq!(s["requests"].as_u64(), Some(scenes), "{b}");
        assert_eq!(s["legal_answers"].as_u64(), Some(scenes), "{b}");
        let (prompt, cached, read) = (
            s["mean_prompt_tokens"].as_f64().context("prompt")?,
            s["mean_cached_tokens"].as_f64().context("cached")?,
            s["mean_read_tokens"].as_f64().context("read")?,
        );
        assert!(cached > 0.0 && read > 0.0, "{b}");
        assert!((prompt - cached - read).abs() < 0.2, "{b}");
    }
    assert_eq!(zero["examples"], 0);
    assert_eq!(few["examples"], 3);
    assert!(few["mean_retrieval_ms"].as_f64() > Some(0.0), "{b}");
    // Three examples of about 100 tokens each on top of the same questions, and the
    // examples kept from one prompt to the next: the model reads them once.
    assert!(
        few["mean_prompt_tokens"].as_f64() > zero["mean_prompt_tokens"].as_f64().map(|z| z + 200.0),
        "{b}"
    );
    assert!(
        few["mean_read_tokens"].as_f64() < zero["mean_read_tokens"].as_f64().map(|z| z + 100.0),
        "{b}"
    );
    Ok(())
}
