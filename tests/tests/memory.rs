//! The shared memory end to end: a run whose prompts carry the memory's examples, whose
//! agents keep deciding zero-shot while the memory service is killed and use it again
//! once it is back, and whose successful episode is written back; then `convoy memory`
//! stats, export and import on the same store.

use anyhow::Context;
use convoy_e2e::*;
use std::io::Write;
use std::process::{Command, Stdio};
use std::time::Duration;

fn decisions(out: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("decisions.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn is_hit(d: &serde_json::Value) -> bool {
    d["memory"].get("hit").is_some()
}

fn is_miss(d: &serde_json::Value) -> bool {
    d["memory"].get("miss").is_some()
}

fn memory_cli(args: &[&str]) -> anyhow::Result<(i32, String, String)> {
    let out = convoy()?.arg("memory").args(args).output()?;
    Ok((
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

const SEEDS: [&str; 3] = [
    "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\nYou: veh7, convoy vehicle in lane 1, at 300 m, 24.0 m/s (target 25.0 m/s), keeping your lane.\nOther vehicles:\n- lane 1: ahead 30 m at 20 m/s; no vehicle behind.\nConvoy neighbours: none.\n",
    "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\nYou: veh8, convoy vehicle in lane 0, at 500 m, 22.0 m/s (target 22.0 m/s), keeping your lane.\nOther vehicles:\n- lane 0: no vehicle ahead; no vehicle behind.\nConvoy neighbours: none.\n",
    "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\nYou: veh7, convoy vehicle in lane 1, at 100 m, 25.0 m/s (target 25.0 m/s), keeping your lane.\nOther vehicles:\n- lane 2: ahead 12 m at 21 m/s; behind 8 m at 23 m/s.\nConvoy neighbours: none.\n",
];

#[test]
fn few_shot_from_the_memory_survives_its_crash_and_is_written_back() -> anyhow::Result<()> {
    let dir = temp_dir("memory");
    let store = dir.join("memory.redb");
    let store_s = store.to_str().context("path")?;

    // A few hand-written experiences, without embeddings: the import embeds them.
    let seeds = dir.join("seeds.jsonl");
    let mut f = std::fs::File::create(&seeds)?;
    for (i, d) in SEEDS.iter().enumerate() {
        writeln!(f, "{}", avoid_experience(d, i))?;
    }
    writeln!(f, "{{\"task\": \"Avoid\", \"description\": 7}}")?;
    drop(f);
    let (code, stdout, stderr) = memory_cli(&[
        "import",
        seeds.to_str().context("path")?,
        "--memory",
        store_s,
    ])?;
    assert_eq!(
        code, 1,
        "a bad line makes the import exit 1\n{stdout}\n{stderr}"
    );
    assert!(
        stdout.contains("3 added") && stdout.contains("1 bad lines"),
        "{stdout}"
    );
    assert!(stderr.contains(":4: not an experience"), "{stderr}");

    // A well-behaved model, slow enough that the run outlives a memory restart.
    let (mut server, url) = fake_llm(&["--good", "--delay-ms", "40"])?;

    let out = dir.join("run");
    let run = spawn_run(
        &[
            "--llm",
            "openai",
            "--llm-url",
            &url,
            "--llm-model",
            "fake",
            "--few-shot",
            "3",
            "--memory",
            store_s,
            "--memory-timeout",
            "0.5",
            "--env-vehicles",
            "20",
            "--seed",
            "1",
        ],
        &out,
    )?;
    let mut restarted: Option<std::process::Child> = None;
    // How many decisions were logged when the memory was killed: a miss before that is
    // a retrieval that outlasted `--memory-timeout` on a loaded machine, not the crash.
    let mut logged_at_kill = 0;
    let result = (|| -> anyhow::Result<()> {
        poll(Duration::from_secs(120), "a decision with examples", || {
            decisions(&out).iter().any(is_hit).then_some(())
        })?;
        let (run_id, endpoint) = bus_of(&out).context("bus.json")?;
        let memory = processes_with(&format!("--run {run_id} "))
            .into_iter()
            .find(|(_, name)| name == "convoy-memory")
            .context("the run's memory process")?;
        logged_at_kill = decisions(&out).len();
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(memory.0 as i32),
            nix::sys::signal::Signal::SIGKILL,
        )?;
        poll(Duration::from_secs(60), "a zero-shot decision", || {
            decisions(&out)
                .get(logged_at_kill..)
                .is_some_and(|after| after.iter().any(is_miss))
                .then_some(())
        })?;
        // Back, on the same store and bus.
        restarted = Some(
            Command::new(bin("convoy-memory"))
                .args(["--run", &run_id, "--connect", &endpoint, "--store", store_s])
                .args(tls_args_of(&out))
                .arg("--follow-coordinator")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(dir.join("memory-again.log"))?)
                .spawn()?,
        );
        Ok(())
    })();
    let ended = wait_with_timeout(run, Duration::from_secs(300));
    let _ = server.kill();
    // The restarted service follows the coordinator: it exits, releasing the store.
    if let Some(mut m) = restarted {
        let gone = poll(
            Duration::from_secs(20),
            "the restarted memory to exit",
            || m.try_wait().ok().flatten(),
        );
        if gone.is_err() {
            let _ = m.kill();
            let _ = m.wait();
        }
        gone?;
    }
    result?;
    let (code, stdout, stderr) = ended?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");

    let ds = decisions(&out);
    assert!(
        ds[..logged_at_kill].iter().any(is_hit),
        "hits before the crash"
    );
    let crash_miss = logged_at_kill
        + ds[logged_at_kill..]
            .iter()
            .position(is_miss)
            .context("a miss after the crash")?;
    assert!(
        ds[crash_miss..].iter().any(is_hit),
        "the memory is used again after its restart"
    );
    for d in ds.iter().filter(|d| is_miss(d)) {
        assert_eq!(
            d["prompt"].as_array().map(Vec::len),
            Some(2),
            "a zero-shot prompt: system and question"
        );
        assert_eq!(d["source"], "model", "the model still decides");
    }
    // The logged prompt of a hit shows its examples as user / assistant turns.
    let hit = ds
        .iter()
        .find(|d| {
            d["memory"]["hit"]["ids"]
                .as_array()
                .is_some_and(|a| a.len() == 3)
        })
        .context("a decision with three examples")?;
    let prompt = hit["prompt"].as_array().context("prompt")?;
    assert_eq!(prompt.len(), 8);
    let roles: Vec<&str> = prompt.iter().filter_map(|m| m["role"].as_str()).collect();
    assert_eq!(
        roles,
        [
            "system",
            "user",
            "assistant",
            "user",
            "assistant",
            "user",
            "assistant",
            "user"
        ]
    );
    assert!(
        SEEDS.iter().any(
            |s| prompt[1]["content"].as_str() == Some(&format!("{s}Which action do you take?"))
        ),
        "{}",
        prompt[1]["content"]
    );
    assert!(prompt[7]["content"]
        .as_str()
        .is_some_and(|c| c.starts_with("The examples above are similar past successes.")));

    let s = summary(&out)?;
    assert_eq!(s["verdict"], "success", "{s}");
    assert!(
        s["child_failures"].as_array().is_some_and(|f| f
            .iter()
            .any(|l| l.as_str().is_some_and(|l| l.starts_with("memory exited")))),
        "the killed memory is reported: {s}"
    );
    let (hits, misses) = (s["memory_hits"].as_u64(), s["memory_misses"].as_u64());
    assert!(hits > Some(0) && misses > Some(0), "{s}");
    assert_eq!(
        hits.unwrap_or(0) + misses.unwrap_or(0),
        ds.iter().filter(|d| is_hit(d) || is_miss(d)).count() as u64
    );
    let w = &s["memory_writeback"];
    assert_eq!(w["policy"], "success");
    assert!(w["added"].as_u64() > Some(0) && w["error"].is_null(), "{w}");
    let kept = std::fs::read_to_string(out.join("writeback.jsonl"))?;
    assert_eq!(
        kept.lines().next(),
        Some(r#"{"convoy_memory":{"schema":0,"embedder":"","dim":0,"scene_format":"ours/2"}}"#),
        "a header names the scene format"
    );
    assert_eq!(
        Some(kept.lines().count() as u64 - 1),
        w["offered"].as_u64(),
        "every offered experience is kept in the results"
    );
    // The kept file goes back into a store of its format, embedded on import.
    let restored = dir.join("restored.redb");
    let kept_s = out.join("writeback.jsonl");
    let (code, stdout, stderr) = memory_cli(&[
        "import",
        kept_s.to_str().context("path")?,
        "--memory",
        restored.to_str().context("path")?,
    ])?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        stdout.contains(&format!("{} embedded again, 0 bad lines", w["offered"])),
        "{stdout}"
    );

    // The store holds the seeds and the write-back, and round-trips through JSONL.
    let (code, stdout, stderr) = memory_cli(&["stats", "--memory", store_s, "--json"])?;
    assert_eq!(code, 0, "{stderr}");
    let counts: serde_json::Value = serde_json::from_str(&stdout)?;
    let avoid = counts["avoid"].as_u64().context("avoid")?;
    assert_eq!(avoid, 3 + w["added"].as_u64().unwrap_or(0), "{counts}");
    let export = dir.join("export.jsonl");
    let (code, _, stderr) = memory_cli(&[
        "export",
        "--memory",
        store_s,
        "--out",
        export.to_str().context("path")?,
    ])?;
    assert_eq!(code, 0, "{stderr}");
    let copy = dir.join("copy.redb");
    let (code, stdout, stderr) = memory_cli(&[
        "import",
        export.to_str().context("path")?,
        "--memory",
        copy.to_str().context("path")?,
    ])?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        stdout.contains(&format!("{avoid} added")) && stdout.contains("0 embedded again"),
        "{stdout}"
    );
    let again = dir.join("again.jsonl");
    memory_cli(&[
        "export",
        "--memory",
        copy.to_str().context("path")?,
        "--out",
        again.to_str().context("path")?,
    ])?;
    assert_eq!(
        std::fs::read(&export)?,
        std::fs::read(&again)?,
        "export → import → export is the identity"
    );
    Ok(())
}

#[test]
fn a_run_seeds_its_default_store_and_keeps_one_of_another_format_aside() -> anyhow::Result<()> {
    let dir = temp_dir("auto-seed");
    // The run's cache is the test's own; the embedder is the setup's.
    let cache = dir.join("cache");
    std::fs::create_dir_all(&cache)?;
    let embedder = convoy_node::paths::model_path("all-MiniLM-L6-v2");
    let embedder_s = embedder.to_str().context("path")?;
    // A store of the reference's scene text where ours belongs: a short reference run
    // writes its decisions into it.
    let misplaced = cache.join("memory.redb");
    let (code, stdout, stderr) = run_to_end(
        &[
            "--llm",
            "rules",
            "--profile",
            "reference",
            "--max-steps",
            "100",
            "--memory",
            misplaced.to_str().context("path")?,
            "--memory-writeback",
            "always",
            "--embedder-dir",
            embedder_s,
        ],
        &dir.join("reference"),
    )?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let stats = |store: &std::path::Path| -> anyhow::Result<serde_json::Value> {
        let (code, stdout, stderr) = memory_cli(&[
            "stats",
            "--json",
            "--memory",
            store.to_str().context("path")?,
        ])?;
        anyhow::ensure!(code == 0, "{stderr}");
        Ok(serde_json::from_str(&stdout)?)
    };
    assert_eq!(stats(&misplaced)?["format"], "reference");

    // A three-shot run on the default store: it is moved aside, and seeded in our
    // scene text before the episode starts.
    let (_server, url) = fake_llm(&["--good"])?;
    let on_default_store = |steps: &str, out: &std::path::Path| -> anyhow::Result<_> {
        Ok(convoy()?
            .env("CONVOY_CACHE", &cache)
            .env_remove("CONVOY_MEMORY")
            .args([
                "run",
                "--llm",
                "openai",
                "--llm-model",
                "fake",
                "--llm-url",
                &url,
            ])
            .args(["--env-vehicles", "20", "--seed", "1", "--max-steps", steps])
            .args(["--embedder-dir", embedder_s, "--quiet", "--out"])
            .arg(out)
            .output()?)
    };
    let out = dir.join("run");
    let run = on_default_store("60", &out)?;
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let aside = cache.join("memory.redb.old-1");
    assert!(
        stderr.contains(&format!(
            "could not be used (it holds experiences in the reference/1 scene text, not ours/2); it is kept as {}",
            aside.display()
        )) && stderr.contains("seeding it first with rules episodes of every task"),
        "{stderr}"
    );
    // The seeding's progress is on stderr, beside the run's; stdout is the run's.
    assert!(stderr.contains("seed escort s3: "), "{stderr}");
    assert!(
        !String::from_utf8_lossy(&run.stdout).contains("seed avoid"),
        "{run:?}"
    );
    assert_eq!(stats(&aside)?["format"], "reference", "kept as it was");
    let seeded = stats(&misplaced)?;
    assert_eq!(seeded["format"], "ours", "{seeded}");
    assert!(seeded["avoid"].as_u64() > Some(0), "{seeded}");
    let s = summary(&out)?;
    assert!(s["memory_hits"].as_u64() > Some(0), "{s}");
    assert!(
        decisions(&out).iter().any(|d| d["memory"]["hit"]["ids"]
            .as_array()
            .is_some_and(|a| !a.is_empty())),
        "no decision had an example"
    );

    // Seeded now: the next run starts at once.
    let again = on_default_store("20", &dir.join("again"))?;
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{stderr}");
    assert!(!stderr.contains("seeding it first"), "{stderr}");
    assert!(!cache.join("memory.redb.old-2").exists());

    // `convoy memory seed --if-empty` (what `scripts/run-episode` runs first) treats a
    // default store of another version as a run does: kept aside, a new one seeded.
    std::fs::copy(&aside, &misplaced)?;
    let seed = |store: Option<&std::path::Path>| -> anyhow::Result<_> {
        let mut c = convoy()?;
        c.env("CONVOY_CACHE", &cache)
            .env_remove("CONVOY_MEMORY")
            .args(["memory", "seed", "--if-empty", "--episodes", "1"])
            .args(["--embedder-dir", embedder_s, "--out"])
            .arg(dir.join("seed"));
        if let Some(store) = store {
            c.arg("--memory").arg(store);
        }
        Ok(c.output()?)
    };
    let seeded = seed(None)?;
    let out = String::from_utf8_lossy(&seeded.stdout);
    assert!(
        seeded.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&seeded.stderr)
    );
    assert!(
        out.contains(&format!(
            "could not be used (it holds experiences in the reference/1 scene text, not ours/2); it is kept as {}: seeding a new one",
            cache.join("memory.redb.old-2").display()
        )),
        "{out}"
    );
    assert_eq!(stats(&misplaced)?["format"], "ours");
    // Named with --memory, a store of another version is refused, not replaced.
    let refused = seed(Some(&aside))?;
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("give `--memory` a new file"),
        "{err}"
    );
    assert_eq!(stats(&aside)?["format"], "reference", "left as it was");
    Ok(())
}

/// An import without `--scene-format` creates the store of the scene text its file's
/// header names (a reference export goes into a reference store, not an `ours` one
/// that would refuse every line).
#[test]
fn an_import_takes_the_scene_format_its_files_header_names() -> anyhow::Result<()> {
    let dir = temp_dir("import-format");
    std::fs::create_dir_all(&dir)?;
    let file = dir.join("reference.jsonl");
    std::fs::write(
        &file,
        "{\"convoy_memory\":{\"schema\":1,\"embedder\":\"minilm\",\"dim\":384,\"scene_format\":\"reference/1\"}}\n",
    )?;
    let store = dir.join("new.redb");
    let store_s = store.to_str().context("path")?;
    let (code, stdout, stderr) = memory_cli(&[
        "import",
        file.to_str().context("path")?,
        "--memory",
        store_s,
    ])?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        stderr.contains("the header names the reference/1 scene text"),
        "{stderr}"
    );
    let (code, stdout, stderr) = memory_cli(&["stats", "--memory", store_s])?;
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("reference/1 scene text"), "{stdout}");
    Ok(())
}
