//! The docker compose fleet (deploy/): real images built from this build, real
//! containers on their own networks, real SUMO and Zenoh inside them. One fleet at a
//! time (two cores; a fleet's deadlines are wall time). Every test leaves no
//! container, network or volume of its own behind.
//!
//! These tests need Docker Engine and docker-compose; a machine without them fails
//! them with a message that says so (they are not skipped).

use anyhow::{bail, Context, Result};
use convoy_e2e::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::Duration;

/// The repository's deploy folder.
fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn docker(args: &[&str]) -> Result<String> {
    let out = Command::new("docker")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .context("docker")?;
    if !out.status.success() {
        bail!(
            "docker {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// One fleet at a time; the images built once per test process.
fn fleet_lock() -> Result<MutexGuard<'static, ()>> {
    static LOCK: Mutex<()> = Mutex::new(());
    static IMAGES: OnceLock<Result<(), String>> = OnceLock::new();
    let guard = LOCK.lock().unwrap_or_else(PoisonError::into_inner);
    let built = IMAGES.get_or_init(|| {
        if docker(&["info", "--format", "{{.ServerVersion}}"]).is_err() {
            return Err("the fleet tests need Docker Engine and docker-compose, and the Docker engine does not answer here (start it: service docker start)".into());
        }
        let out = Command::new(deploy().join("build-images"))
            .env("CARGO_TARGET_DIR", bin_dir().parent().unwrap_or(Path::new(".")))
            .env("SUMO_HOME", sumo_home().map_err(|e| e.to_string())?)
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("deploy/build-images: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "deploy/build-images failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ));
        }
        eprint!("{}", String::from_utf8_lossy(&out.stdout));
        Ok(())
    });
    match built {
        Ok(()) => Ok(guard),
        Err(e) => bail!("{e}"),
    }
}

/// A fleet's unique name (its project and memory volume).
fn name(test: &str) -> String {
    format!("convoy-e2e-{test}-{}", std::process::id())
}

/// `convoy fleet up ARGS --out OUT` with a private memory volume.
fn fleet_cmd(args: &[&str], out: &Path, project: &str) -> Result<Command> {
    let mut c = convoy()?;
    c.args(["fleet", "up", "--deploy"])
        .arg(deploy())
        .args(["--project", project, "--memory-volume", project])
        .args(args)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    Ok(c)
}

/// Removes what a test's fleet could leave: containers, networks, its volume. Returns
/// what was still there (a test asserts it is nothing).
fn leftovers(project: &str) -> Vec<String> {
    let label = format!("label=com.docker.compose.project={project}");
    let mut left = Vec::new();
    for kind in ["ps", "network"] {
        let args: Vec<&str> = if kind == "ps" {
            vec!["ps", "--all", "--quiet", "--filter", &label]
        } else {
            vec!["network", "ls", "--quiet", "--filter", &label]
        };
        for id in docker(&args).unwrap_or_default().split_whitespace() {
            left.push(format!("{kind} {id}"));
            let _ = if kind == "ps" {
                docker(&["rm", "--force", id])
            } else {
                docker(&["network", "rm", id])
            };
        }
    }
    let _ = docker(&["volume", "rm", "--force", project]);
    left
}

/// The containers of `fleet.json`: (name, service, vehicle).
fn containers(out: &Path) -> Result<Vec<(String, String, Option<String>)>> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fleet.json"))?)?;
    Ok(v["containers"]
        .as_array()
        .context("no containers")?
        .iter()
        .map(|c| {
            (
                c["name"].as_str().unwrap_or_default().to_owned(),
                c["service"].as_str().unwrap_or_default().to_owned(),
                c["vehicle"].as_str().map(str::to_owned),
            )
        })
        .collect())
}

fn steps_csv(out: &Path) -> Result<String> {
    std::fs::read_to_string(out.join("steps.csv")).context("steps.csv")
}

const EPISODE: [&str; 8] = [
    "--llm",
    "rules",
    "--task",
    "avoid",
    "--env-vehicles",
    "20",
    "--seed",
    "1",
];

/// What a stranger and a holder of the fleet's enrolment certificate got from a
/// running secure fleet, beside what its observer heard (the control).
#[derive(Debug, Default)]
struct Probed {
    plain_link: bool,
    enrol_heard: usize,
    observer_reports: usize,
}

/// Probes a secure fleet from the host while it runs: a client without a certificate
/// dials the router's published port; one with the enrolment certificate (every
/// replica's, before it claims) subscribes to all of the run's keys and puts a real
/// `Control::Shutdown`; one with the observer's certificate hears the reports.
fn probe_fleet(out: &Path) -> Result<Probed> {
    use convoy_node::{pki::Identity, BusConfig};
    use zenoh::Wait;
    let z = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    let (run, endpoint) = poll(Duration::from_secs(60), "the fleet's bus.json", || {
        bus_of(out)
    })?;
    let tls = tls_dir_of(out).context("a secure fleet's bus.json names its certificates")?;
    let client = |tls: Option<Identity>, endpoint: &str| -> zenoh::Result<zenoh::Session> {
        let mut z = BusConfig {
            mode: Some("client".to_owned()),
            connect: vec![endpoint.to_owned()],
            tls,
            ..BusConfig::default()
        }
        .zenoh()
        .map_err(|e| e.to_string())?;
        z.insert_json5("connect/timeout_ms", "2000")?;
        zenoh::open(z).wait()
    };
    let observer = Identity::in_dir(&tls.join("observer"), "observer")?;
    let watch = poll(Duration::from_secs(60), "the router's TLS port", || {
        client(Some(observer.clone()), &endpoint).ok()
    })?;
    let mut probed = Probed {
        plain_link: client(None, &endpoint.replacen("tls/", "tcp/", 1)).is_ok(),
        ..Probed::default()
    };
    // A subscriber on `key` that counts what it hears.
    let counting = |session: &zenoh::Session, key: String| {
        let n = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let m = n.clone();
        let sub = session
            .declare_subscriber(key)
            .callback(move |_| {
                m.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            })
            .wait()
            .map_err(z)?;
        anyhow::Ok((sub, n))
    };
    let (_reports, reports) = counting(&watch, format!("convoy/{run}/report"))?;
    // The attack starts once the run steps, and the observer goes on counting.
    poll(Duration::from_secs(120), "the fleet's first report", || {
        (reports.load(std::sync::atomic::Ordering::SeqCst) > 0).then_some(())
    })?;
    reports.store(0, std::sync::atomic::Ordering::SeqCst);
    // One session listens, another puts (a session hears its own puts locally).
    let enrol = Identity::in_dir(&tls.join("agent"), "enrol")?;
    let listener = client(Some(enrol.clone()), &endpoint).map_err(z)?;
    let enrol = client(Some(enrol), &endpoint).map_err(z)?;
    let (_all, heard) = counting(&listener, format!("convoy/{run}/**"))?;
    let shutdown = convoy_proto::encode(&convoy_proto::Control::Shutdown);
    for _ in 0..30 {
        let _ = enrol
            .put(format!("convoy/{run}/control"), shutdown.clone())
            .wait();
        std::thread::sleep(Duration::from_millis(100));
    }
    probed.enrol_heard = heard.load(std::sync::atomic::Ordering::SeqCst);
    probed.observer_reports = reports.load(std::sync::atomic::Ordering::SeqCst);
    let _ = enrol.close().wait();
    let _ = listener.close().wait();
    let _ = watch.close().wait();
    Ok(probed)
}

/// The fleet runs the same lockstep episode as `convoy run`: the same `steps.csv`, a
/// container per CAV, each claimed once, the results of a run, nothing left running.
/// It is secure by default: no link without a certificate of the run, and the
/// enrolment certificate every replica starts with hears nothing and its `Shutdown`
/// stops nothing (the run ends `success`, its `steps.csv` the local run's).
#[test]
fn the_fleet_runs_the_episode_convoy_run_runs() -> Result<()> {
    let _one = fleet_lock()?;
    let project = name("same");
    let (fleet_out, local_out) = (temp_dir("fleet-same"), temp_dir("fleet-same-local"));
    let child = fleet_cmd(&EPISODE, &fleet_out, &project)?.spawn()?;
    let probed = probe_fleet(&fleet_out);
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(300))?;
    let left = leftovers(&project);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("verdict: success"), "{stdout}");
    assert!(left.is_empty(), "left behind: {left:?}\n{stderr}");
    let probed = probed?;
    assert!(
        !probed.plain_link,
        "a client without a certificate reached the router"
    );
    assert_eq!(
        probed.enrol_heard, 0,
        "the enrolment certificate heard the run"
    );
    assert!(
        probed.observer_reports > 0,
        "the observer heard no report during the attack: the probe saw no running fleet"
    );
    assert_eq!(summary(&fleet_out)?["security"], "mtls");
    let tls = tls_dir_of(&fleet_out).context("bus.json names the certificates")?;
    assert!(
        !tls.exists(),
        "the fleet's certificates outlived it: {}",
        tls.display()
    );
    // No key in the results, the containers' logs included (the enrolment answers
    // carried eight of them).
    for file in files_under(&fleet_out) {
        let text = String::from_utf8_lossy(&std::fs::read(&file)?).into_owned();
        assert!(
            !text.contains("PRIVATE KEY"),
            "a key in the results: {}",
            file.display()
        );
    }
    let c = containers(&fleet_out)?;
    let mut vehicles: Vec<String> = c
        .iter()
        .filter(|(_, s, _)| s == "agent")
        .filter_map(|(_, _, v)| v.clone())
        .collect();
    vehicles.sort();
    assert_eq!(
        vehicles,
        (1..=8).map(|i| format!("veh{i}")).collect::<Vec<_>>(),
        "one agent container per CAV: {c:?}"
    );
    assert!(c.iter().all(|(n, _, _)| n.starts_with("convoy")), "{c:?}");
    assert!(c
        .iter()
        .filter(|(_, s, _)| s != "agent")
        .all(|(_, _, v)| v.is_none()));
    for file in [
        "summary.json",
        "decisions.jsonl",
        "scenario.toml",
        "bus.json",
        "plots/speed.png",
        "sumo/road.net.xml",
    ] {
        assert!(
            fleet_out.join(file).exists(),
            "the fleet's results lack {file}"
        );
    }
    for log in ["bridge", "coordinator", "router", "veh1", "veh8"] {
        let text = std::fs::read_to_string(fleet_out.join("logs").join(format!("{log}.log")))?;
        assert!(!text.is_empty(), "{log}.log is empty");
        assert!(
            !text.contains('\u{1b}'),
            "{log}.log has terminal colour codes"
        );
    }
    let (code, stdout, stderr) = run_to_end(&EPISODE, &local_out)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        steps_csv(&fleet_out)? == steps_csv(&local_out)?,
        "the fleet's steps.csv differs from convoy run's"
    );
    Ok(())
}

/// Two compose projects on two networks, joined only through their routers: the
/// core (router, bridge, coordinator) and the agents (their own router, linked to the
/// core's over TLS, with the core's certificates), beacons signed with the keys the
/// replicas were enrolled with. Same `steps.csv` as one fleet (signing changes no
/// step).
#[test]
fn a_fleet_split_over_two_networks_runs_the_same_episode() -> Result<()> {
    let _one = fleet_lock()?;
    let (core, edge) = (name("core"), name("edge"));
    let run = format!("rsplit{}", std::process::id());
    let (core_out, edge_out, local_out) = (
        temp_dir("fleet-core"),
        temp_dir("fleet-edge"),
        temp_dir("fleet-split-local"),
    );
    let mut core_args = EPISODE.to_vec();
    core_args.extend(["--run", &run, "--only", "core", "--sign-beacons"]);
    let core_child = fleet_cmd(&core_args, &core_out, &core)?.spawn()?;
    // The core's network exists once its containers do.
    let network = format!("{core}_default");
    poll(Duration::from_secs(60), "the core's network", || {
        docker(&["network", "inspect", &network]).ok()
    })?;
    // The core's certificates for the agents' side: its `edge` share, named by the
    // core's bus.json (written before its containers start).
    let certs = tls_dir_of(&core_out)
        .context("the secure core's bus.json names its certificates")?
        .join("edge");
    let certs = certs.display().to_string();
    let router = format!("tls/{core}_router_1:7447");
    let mut edge_args = EPISODE.to_vec();
    edge_args.extend([
        "--run",
        &run,
        "--only",
        "agents",
        "--router-network",
        &network,
        "--router-connect",
        &router,
        "--certs",
        &certs,
        "--sign-beacons",
    ]);
    let edge_child = fleet_cmd(&edge_args, &edge_out, &edge)?.spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(core_child, Duration::from_secs(300))?;
    let (edge_code, edge_stdout, edge_stderr) =
        wait_with_timeout(edge_child, Duration::from_secs(120))?;
    let left: Vec<String> = leftovers(&edge)
        .into_iter()
        .chain(leftovers(&core))
        .collect();
    assert_eq!(
        code, 0,
        "{stdout}\n{stderr}\nthe agents' side:\n{edge_stdout}\n{edge_stderr}"
    );
    assert_eq!(edge_code, 0, "{edge_stdout}\n{edge_stderr}");
    assert!(stdout.contains("verdict: success"), "{stdout}");
    assert!(
        left.is_empty(),
        "left behind: {left:?}\n{stderr}\n{edge_stderr}"
    );
    let s = summary(&core_out)?;
    assert_eq!(s["signed_beacons"], true, "{s}");
    assert_eq!(s["security"], "mtls", "{s}");
    assert_eq!(s["malformed_messages"], 0, "no beacon refused: {s}");
    // The agents ran on the edge, not the core.
    assert!(containers(&core_out)?.iter().all(|(_, s, _)| s != "agent"));
    assert_eq!(
        containers(&edge_out)?
            .iter()
            .filter(|(_, s, v)| s == "agent" && v.is_some())
            .count(),
        8
    );
    let (code, stdout, stderr) = run_to_end(&EPISODE, &local_out)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        steps_csv(&core_out)? == steps_csv(&local_out)?,
        "the split fleet's steps.csv differs from convoy run's"
    );
    Ok(())
}

/// `docker kill` of one agent container at step 400: the run goes on degraded (the CAV
/// moved along its lane) and ends with a verdict; the container started again claims
/// the same CAV and its commands resume.
#[test]
fn a_killed_agent_container_degrades_the_run_and_rejoins_when_restarted() -> Result<()> {
    let _one = fleet_lock()?;
    let project = name("kill");
    let out = temp_dir("fleet-kill");
    let args = [
        "--llm",
        "rules",
        "--task",
        "avoid",
        "--env-vehicles",
        "20",
        "--seed",
        "3",
    ];
    let child = fleet_cmd(&args, &out, &project)?.spawn()?;
    let result = (|| -> Result<(u64, u64, String)> {
        // fleet.json is written once every replica's claim is seen (polled every 0.5 s);
        // on a loaded machine that can come after step 400.
        poll(Duration::from_secs(120), "step 400 and fleet.json", || {
            (csv_lines(&out) > 400 * 8 && out.join("fleet.json").is_file()).then_some(())
        })?;
        let container = containers(&out)?
            .into_iter()
            .find(|(_, s, v)| s == "agent" && v.as_deref() == Some("veh3"))
            .map(|(n, _, _)| n)
            .context("no container holds veh3")?;
        let killed_at = (csv_lines(&out) / 8) as u64;
        docker(&["kill", &container])?;
        std::thread::sleep(Duration::from_secs(1));
        docker(&["start", &container])?;
        let started_at = (csv_lines(&out) / 8) as u64;
        Ok((killed_at, started_at, container))
    })();
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(300))?;
    let left = leftovers(&project);
    let (killed_at, started_at, _container) = result?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("(degraded)"), "{stdout}");
    assert!(left.is_empty(), "left behind: {left:?}\n{stderr}");
    let s = summary(&out)?;
    assert_eq!(s["degraded"], true);
    assert!(
        ["success", "collision", "timeout"].contains(&s["verdict"].as_str().unwrap_or("")),
        "{s}"
    );
    let missed = s["missed_commands_by_vehicle"]["veh3"]
        .as_u64()
        .unwrap_or(0);
    let steps = s["steps"].as_u64().unwrap_or(0);
    assert!(missed > 0, "{s}");
    assert_eq!(
        s["missed_commands"].as_u64(),
        Some(missed),
        "only veh3 missed: {s}"
    );
    // Its commands resumed: it missed only the steps it was away, not all after the kill.
    assert!(
        killed_at + missed < steps,
        "veh3 never came back: killed at about step {killed_at}, {missed} missed of {steps}: {s}"
    );
    eprintln!(
        "veh3 killed at about step {killed_at}, started again at about step {started_at}, back at step {} ({missed} steps missed)",
        killed_at + missed
    );
    // The restarted container claimed veh3 again: its log shows two claims of it.
    let log = std::fs::read_to_string(out.join("logs/veh3.log"))?;
    let claims = log
        .lines()
        .filter(|l| l.contains("claimed") && l.contains("vehicle=veh3"))
        .count();
    assert_eq!(claims, 2, "{log}");
    Ok(())
}

/// Each agent container runs its own local model, and the memory service its store on
/// the fleet's volume, seeded once from the host's store: a short episode decides
/// with the model and its few-shot examples, its scores calibrated by the
/// `--calibration` file the fleet mounts into every agent container.
#[test]
fn agent_containers_decide_with_their_own_model_and_the_fleets_memory() -> Result<()> {
    let _one = fleet_lock()?;
    let project = name("local");
    let out = temp_dir("fleet-local");
    let store = out.join("host-memory.redb");
    let store_arg = store.display().to_string();
    // A calibration of the avoiding CAVs' scores, carried to every agent container.
    let bias = [-0.5, 0.0, -0.75, 0.25, 0.5];
    let calibration = out.join("calibration.json");
    std::fs::create_dir_all(&out)?;
    std::fs::write(
        &calibration,
        serde_json::json!({
            "format": "convoy-calibration/1",
            "model": "SmolLM2-135M-Instruct",
            "local_mode": "score",
            "scene_format": "ours/2",
            "tasks": [{"task": "avoid", "bias": bias, "fit": {
                "decisions": 0, "weighting": 0.0, "episodes": [],
                "rules_actions": [0, 0, 0, 0, 0],
                "agreement_before": 0.0, "agreement_after": 0.0,
                "balanced_before": 0.0, "balanced_after": 0.0}}]
        })
        .to_string(),
    )?;
    let calibration_arg = calibration.display().to_string();
    let args = [
        "--calibration",
        &calibration_arg,
        "--llm",
        "local",
        "--task",
        "avoid",
        "--env-vehicles",
        "20",
        "--seed",
        "2",
        "--max-steps",
        "60",
        "--memory",
        &store_arg,
        "--memory-writeback",
        "never",
    ];
    let child = fleet_cmd(&args, &out.join("run"), &project)?.spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(600))?;
    let left = leftovers(&project);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(left.is_empty(), "left behind: {left:?}\n{stderr}");
    let s = summary(&out.join("run"))?;
    assert_eq!(s["backend"], "local");
    assert!(
        s["decision_sources"]["model"].as_u64().unwrap_or(0) > 0,
        "no model decisions: {s}"
    );
    assert!(
        s["memory_hits"].as_u64().unwrap_or(0) > 0,
        "no memory hits: {s}"
    );
    assert_eq!(s["memory_misses"].as_u64(), Some(0), "{s}");
    assert!(
        std::fs::read_to_string(out.join("run/logs/memory.log"))?.contains("seeded the store"),
        "the volume was not seeded from the host's store"
    );
    // Every model decision was calibrated in its container: scores + bias.
    let asked: Vec<serde_json::Value> = decisions(&out.join("run"))?
        .into_iter()
        .filter(|d| d["source"] == "model")
        .collect();
    assert!(!asked.is_empty());
    for d in &asked {
        let scores = d["scores"].as_array().context("scores")?;
        let calibrated = d["calibrated"].as_array().context("calibrated")?;
        assert_eq!((scores.len(), calibrated.len()), (5, 5), "{d}");
        for i in 0..5 {
            let want = scores[i].as_f64().unwrap_or(f64::NAN) + bias[i];
            let got = calibrated[i].as_f64().unwrap_or(f64::NAN);
            assert!((got - want).abs() < 1e-3, "{d}");
        }
    }
    Ok(())
}

/// The last `lines` lines of a log, for a failure message.
fn log_tail(log: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_else(|e| format!("({}: {e})", log.display()));
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Bad fleet flags are refused before any container starts.
#[test]
fn fleet_flags_are_checked_before_anything_starts() -> Result<()> {
    let out = temp_dir("fleet-bad");
    let output = convoy()?
        .args(["fleet", "up", "--deploy"])
        .arg(deploy())
        .args(["--only", "agents", "--llm", "rules", "--out"])
        .arg(&out)
        .output()?;
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--router-connect"), "{stderr}");
    // A secure fleet's agents need the core's certificates, and link over TLS.
    for (extra, expect) in [
        (&["--router-connect", "tls/core:7447"][..], "--certs"),
        (
            &[
                "--router-connect",
                "tcp/core:7447",
                "--certs",
                "/nonexistent",
            ][..],
            "tls/HOST:PORT",
        ),
    ] {
        let output = convoy()?
            .args(["fleet", "up", "--deploy"])
            .arg(deploy())
            .args(["--only", "agents", "--run", "r1", "--llm", "rules"])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .output()?;
        assert_eq!(output.status.code(), Some(2), "{extra:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expect), "{extra:?}: {stderr}");
    }
    Ok(())
}

/// Network faults applied from the host on a schedule (`--faults`): an agent container
/// disconnected from the network for 1 s, packet loss in another's network namespace
/// for 2 s, a third paused for 2 s. The run goes on and ends with a verdict; the
/// disconnected and the paused CAVs miss commands while they are away and come back;
/// `faults.json` says when each fault was applied and reverted.
#[test]
fn network_faults_from_a_schedule_degrade_the_run_but_it_goes_on() -> Result<()> {
    let _one = fleet_lock()?;
    let project = name("faults");
    let out = temp_dir("fleet-faults");
    let schedule = out.join("faults.toml");
    std::fs::write(
        &schedule,
        "[[fault]]\nat_step = 300\ntarget = \"veh2\"\nkind = \"disconnect\"\nduration_s = 1.0\n\n\
         [[fault]]\nat_step = 600\ntarget = \"veh4\"\nkind = \"loss\"\nloss = 0.3\nduration_s = 2.0\n\n\
         [[fault]]\nat_step = 900\ntarget = \"veh6\"\nkind = \"pause\"\nduration_s = 2.0\n",
    )?;
    let schedule_arg = schedule.display().to_string();
    let mut args = EPISODE.to_vec();
    args.extend(["--faults", &schedule_arg]);
    let run_out = out.join("run");
    let child = fleet_cmd(&args, &run_out, &project)?.spawn()?;
    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(300))?;
    let left = leftovers(&project);
    // A failed run says what the bridge, the router and the coordinator saw last.
    let tails = || {
        ["bridge", "router", "coordinator"]
            .iter()
            .map(|who| {
                let log = run_out.join(format!("logs/{who}.log"));
                format!("{who}'s log ends:\n{}", log_tail(&log, 30))
            })
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(code, 0, "{stdout}\n{stderr}\n{}", tails());
    assert!(left.is_empty(), "left behind: {left:?}\n{stderr}");
    let faults: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_out.join("faults.json"))?)?;
    let faults = faults.as_array().context("faults.json")?;
    assert_eq!(faults.len(), 3);
    for f in faults {
        assert!(f["error"].is_null(), "{f}");
        assert!(
            f["applied_step"].as_u64().is_some() && f["reverted_step"].as_u64().is_some(),
            "{f}"
        );
        assert!(f["held_s"].as_f64().unwrap_or(0.0) >= 1.0, "{f}");
    }
    let s = summary(&run_out)?;
    assert_ne!(s["verdict"], "aborted", "{s}\n{}", tails());
    assert_eq!(s["degraded"], true, "{s}");
    let steps = s["steps"].as_u64().unwrap_or(0);
    for (veh, at) in [("veh2", 300), ("veh6", 900)] {
        let missed = s["missed_commands_by_vehicle"][veh].as_u64().unwrap_or(0);
        assert!(missed > 0, "{veh} missed nothing: {s}");
        // It came back before the end: its misses stop.
        anyhow::ensure!(
            at + missed + 50 < steps,
            "{veh} did not come back before the end ({missed} missed of {steps}): {s}\n\
             its log ends:\n{}",
            log_tail(&run_out.join(format!("logs/{veh}.log")), 40)
        );
        eprintln!("{veh}: away {missed} steps");
    }
    Ok(())
}
