//! A secure run's bus keeps strangers out (issue 14): by default (or with `--secure`) every
//! link of a run is Zenoh's mutual TLS with a CA and certificates made for the run. A
//! rogue process on the same machine tries every listener of a live run — the
//! coordinator's, the bridge's, every agent's — as plain TCP, as TLS without a
//! certificate, and with a certificate of another CA: no link opens. The run's own
//! certificate does (so the probe can fail). Keys stay out of the results and go with
//! the run.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_e2e::*;
use convoy_node::bus::BusConfig;
use convoy_node::pki::{self, Identity, RunCa};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

/// The TCP ports the processes `pids` listen on (`ss`), by process name.
fn listeners(pids: &[(u32, String)]) -> Vec<(String, u16)> {
    let out = std::process::Command::new("ss")
        .args(["-Hltnp"])
        .output()
        .expect("ss");
    let text = String::from_utf8_lossy(&out.stdout);
    let mut found = Vec::new();
    for line in text.lines() {
        let Some((pid, name)) = pids
            .iter()
            .find(|(pid, _)| line.contains(&format!("pid={pid},")))
        else {
            continue;
        };
        let local = line.split_whitespace().nth(3).unwrap_or("");
        if let Some(port) = local.rsplit(':').next().and_then(|p| p.parse().ok()) {
            found.push((format!("{name} (pid {pid})"), port));
        }
    }
    found
}

/// Opens a client session to `endpoint` that gives up after a second.
fn probe(
    config: BusConfig,
    endpoint: &str,
    extra: &[(&str, String)],
) -> zenoh::Result<zenoh::Session> {
    let mut z = BusConfig {
        mode: Some("client".to_owned()),
        connect: vec![endpoint.to_owned()],
        ..config
    }
    .zenoh()
    .unwrap();
    z.insert_json5("connect/timeout_ms", "1000").unwrap();
    for (key, value) in extra {
        z.insert_json5(key, value).unwrap();
    }
    zenoh::open(z).wait()
}

/// The certificate folder of a secure run (its `bus.json` names it).
fn tls_dir(out: &Path) -> PathBuf {
    convoy_e2e::tls_dir_of(out).expect("bus.json names the certificate folder")
}

/// The tests below that compare `steps.csv` byte for byte take turns: each runs several
/// episodes of 8 agents, and a step must not wait out a beacon timeout because the
/// machine is busy with another test's episodes.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TURN.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn no_stranger_opens_a_link_to_a_secure_run() -> anyhow::Result<()> {
    let out = temp_dir("secure-probe");
    // Paced to real time, so that the run outlives the probe.
    let child = spawn_run(
        &[
            "--llm",
            "rules",
            "--env-vehicles",
            "20",
            "--seed",
            "9",
            "--max-steps",
            "600",
            "--realtime",
            "1",
            "--secure",
        ],
        &out,
    )?;
    let (_, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
    assert!(endpoint.starts_with("tls/127.0.0.1:"), "{endpoint}");
    let dir = tls_dir(&out);
    poll(Duration::from_secs(60), "the run to get going", || {
        (csv_lines(&out) > 8 * 20).then_some(())
    })?;
    let mode = |p: &Path| std::fs::metadata(p).map(|m| m.permissions().mode() & 0o777);
    assert_eq!(mode(&dir)?, 0o700);
    for f in files_under(&dir) {
        assert_eq!(mode(&f)?, 0o600, "{}", f.display());
    }
    // The coordinator, the bridge and eight agents listen; SUMO's TraCI port is not
    // the bus.
    let procs: Vec<_> = fleet_processes(&out)
        .into_iter()
        .filter(|(_, name)| name != "sumo")
        .collect();
    let ports = listeners(&procs);
    assert!(ports.len() >= 10, "listeners of the run: {ports:?}");
    // Each child holds its own key only: its --tls-dir is its share of the folder.
    let mut shares = 0;
    for (pid, _) in &procs {
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let argv: Vec<String> = String::from_utf8_lossy(&cmd)
            .split('\0')
            .map(str::to_owned)
            .collect();
        let flag = |f: &str| {
            argv.iter()
                .position(|a| a == f)
                .and_then(|i| argv.get(i + 1))
        };
        let Some(share) = flag("--tls-dir") else {
            continue;
        };
        let own = match flag("--id") {
            Some(id) => id.clone(),
            None if argv[0].ends_with("convoy-bridge") => "bridge".to_owned(),
            None => continue,
        };
        let mut keys: Vec<String> = std::fs::read_dir(share)?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".key"))
            .collect();
        keys.sort();
        assert_eq!(keys, [format!("{own}.key")], "{share} of {own}");
        shares += 1;
    }
    assert_eq!(shares, 9, "the bridge's and eight agents' shares");

    let stranger_ca = RunCa::create(&pki::run_dir("stranger"), "stranger")?;
    let stranger = stranger_ca.issue("veh2")?;
    let run_ca = dir.join(pki::CA_FILE);
    let probes: Vec<_> = ports
        .iter()
        .cloned()
        .map(|(name, port)| {
            let (stranger, run_ca) = (stranger.clone(), run_ca.clone());
            std::thread::spawn(move || {
                let tls = format!("tls/127.0.0.1:{port}");
                let mut opened = Vec::new();
                if probe(BusConfig::default(), &format!("tcp/127.0.0.1:{port}"), &[]).is_ok() {
                    opened.push("plain TCP");
                }
                let trusted = serde_json::Value::String(run_ca.display().to_string());
                let no_cert = [(
                    "transport/link/tls/root_ca_certificate",
                    trusted.to_string(),
                )];
                if probe(BusConfig::default(), &tls, &no_cert).is_ok() {
                    opened.push("TLS without a certificate");
                }
                let foreign = BusConfig {
                    tls: Some(stranger.clone()),
                    ..BusConfig::default()
                };
                if probe(foreign, &tls, &[]).is_ok() {
                    opened.push("another CA's certificate");
                }
                let forged = BusConfig {
                    tls: Some(Identity {
                        ca: run_ca,
                        ..stranger
                    }),
                    ..BusConfig::default()
                };
                if probe(forged, &tls, &[]).is_ok() {
                    opened.push("another CA's certificate, trusting the run's CA");
                }
                (name, port, opened)
            })
        })
        .collect();
    for p in probes {
        let (name, port, opened) = p.join().unwrap();
        assert!(
            opened.is_empty(),
            "{name} on port {port} admitted {opened:?}"
        );
    }
    // The control: a certificate of the run opens a link to every one of them, so a
    // probe above failed because it was refused, not because nothing answered.
    for (name, port) in &ports {
        let own = BusConfig {
            tls: Some(Identity::in_dir(&dir, "bridge")?),
            ..BusConfig::default()
        };
        let session = probe(own, &format!("tls/127.0.0.1:{port}"), &[]).map_err(|e| {
            anyhow::anyhow!("the run's own certificate opened no link to {name}: {e}")
        })?;
        let _ = session.close().wait();
    }
    assert!(
        ports
            .iter()
            .any(|(_, p)| endpoint.ends_with(&format!(":{p}"))),
        "the coordinator's endpoint {endpoint} is among the probed listeners {ports:?}"
    );

    let (code, stdout, stderr) = wait_with_timeout(child, Duration::from_secs(180))?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_eq!(s["security"], "mtls", "{s}");
    // Paced to real time on a machine that other tests load, a step may miss its
    // deadline now and then: the run still ends with a verdict.
    assert!(s["verdict"].as_str().is_some_and(|v| !v.is_empty()), "{s}");
    assert!(
        !dir.exists(),
        "the certificates outlived the run: {}",
        dir.display()
    );
    for f in files_under(&out) {
        let bytes = std::fs::read(&f).unwrap_or_default();
        let text = String::from_utf8_lossy(&bytes);
        assert!(!text.contains("PRIVATE KEY"), "a key in {}", f.display());
    }
    let _ = std::fs::remove_dir_all(&out);
    Ok(())
}

/// The same run over mutual TLS and over plain TCP: the same `steps.csv`, byte for byte,
/// and the secure one neither missed a beacon nor degraded. (With zenoh-link-tls as
/// published, a link's reading and writing tasks shared one TLS state: such a run missed
/// a beacon for the 1.5 s timeout every 50 steps or so, and its trajectories parted.)
#[test]
fn a_secure_run_steps_as_an_insecure_one() -> anyhow::Result<()> {
    let _turn = one_at_a_time();
    let args = [
        "--llm",
        "rules",
        "--env-vehicles",
        "20",
        "--seed",
        "4",
        "--max-steps",
        "600",
    ];
    let (plain, secure) = (temp_dir("steps-plain"), temp_dir("steps-mtls"));
    let (code, _, err) = run_to_end(&[&args[..], &["--insecure"]].concat(), &plain)?;
    assert_eq!(code, 0, "{err}");
    // Secure is the default.
    let (code, _, err) = run_to_end(&args, &secure)?;
    assert_eq!(code, 0, "{err}");
    let (p, s) = (summary(&plain)?, summary(&secure)?);
    assert_eq!(p["security"], "insecure");
    assert_eq!(s["security"], "mtls");
    assert_eq!(s["beacons_missed"], 0, "{s}");
    assert_eq!(s["degraded"], false, "{s}");
    let steps = |d: &Path| std::fs::read(d.join("steps.csv")).unwrap();
    assert!(
        steps(&plain) == steps(&secure),
        "steps.csv differs between the secure and the plain run"
    );
    Ok(())
}

/// What a rogue process heard of veh1's and of veh2's perceptions.
#[derive(Debug, Default)]
struct Heard {
    veh1: Arc<AtomicUsize>,
    veh2: Arc<AtomicUsize>,
}

/// A rogue peer on `endpoint` (with `tls`, a certificate of the run, or none): until
/// `stop`, it forges veh1's commands, beacons and ready messages, step reports and
/// control messages, answers `fleet` and memory retrievals, and listens to veh1's and
/// veh2's perceptions. Every payload is garbage, so whatever a process of the run
/// receives of it shows as a malformed message in `summary.json`.
fn attack(run: &str, endpoint: &str, tls: Option<Identity>, stop: Arc<AtomicBool>) -> Heard {
    let session = BusConfig {
        connect: vec![endpoint.to_owned()],
        listen: vec![format!(
            "{}/127.0.0.1:0",
            if tls.is_some() { "tls" } else { "tcp" }
        )],
        tls,
        ..BusConfig::default()
    }
    .open()
    .expect("the rogue joins the bus");
    let heard = Heard::default();
    let mut subscribers = Vec::new();
    for (vehicle, count) in [("veh1", &heard.veh1), ("veh2", &heard.veh2)] {
        let count = count.clone();
        subscribers.push(
            session
                .declare_subscriber(format!("convoy/{run}/perception/{vehicle}"))
                .callback(move |_| {
                    count.fetch_add(1, Ordering::SeqCst);
                })
                .wait()
                .unwrap(),
        );
    }
    let mut queryables = Vec::new();
    for key in ["memory/retrieve", "fleet"] {
        queryables.push(
            session
                .declare_queryable(format!("convoy/{run}/{key}"))
                .callback(|query| {
                    let _ = query
                        .reply(query.key_expr().clone(), b"forged".to_vec())
                        .wait();
                })
                .wait()
                .unwrap(),
        );
    }
    let mut keys: Vec<String> = ["command/veh1", "ready/veh1", "report", "control"]
        .iter()
        .map(|k| format!("convoy/{run}/{k}"))
        .collect();
    keys.extend((-1..20).map(|cell| format!("convoy/{run}/v2v/c{cell}/veh1")));
    while !stop.load(Ordering::SeqCst) {
        for key in &keys {
            let _ = session.put(key, b"forged".to_vec()).wait();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    drop((subscribers, queryables));
    let _ = session.close().wait();
    heard
}

/// A run under attack from a process holding veh2's certificate: Zenoh's access control
/// (generated per run, every process enforcing it) lets none of veh2's forgeries for
/// keys it does not own through, and hides veh1's perception from it. The oracle: the
/// attacked run's `steps.csv` is byte for byte the undisturbed run's, and no process
/// counted a malformed message. The control: the same attack on a plain run is counted.
#[test]
fn a_vehicles_certificate_does_only_what_that_vehicle_may() -> anyhow::Result<()> {
    let _turn = one_at_a_time();
    let args = [
        "--llm",
        "rules",
        "--env-vehicles",
        "20",
        "--seed",
        "4",
        "--max-steps",
        "2400",
    ];
    let calm = temp_dir("acl-calm");
    let (code, _, err) = run_to_end(&[&args[..], &["--secure"]].concat(), &calm)?;
    assert_eq!(code, 0, "{err}");

    let attacked_run = |secure: bool| -> anyhow::Result<(PathBuf, Heard)> {
        let out = temp_dir(if secure {
            "acl-attacked"
        } else {
            "plain-attacked"
        });
        let extra: &[&str] = if secure {
            &["--secure"]
        } else {
            &["--insecure"]
        };
        let child = spawn_run(&[&args[..], extra].concat(), &out)?;
        let (run, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
        let tls = secure
            .then(|| Identity::in_dir(&tls_dir(&out), "veh2"))
            .transpose()?;
        let stop = Arc::new(AtomicBool::new(false));
        let rogue = {
            let stop = stop.clone();
            std::thread::spawn(move || attack(&run, &endpoint, tls, stop))
        };
        let ended = wait_with_timeout(child, Duration::from_secs(180));
        stop.store(true, Ordering::SeqCst);
        let heard = rogue.join().unwrap();
        let (code, _, err) = ended?;
        assert_eq!(code, 0, "{err}");
        Ok((out, heard))
    };

    let (attacked, heard) = attacked_run(true)?;
    let s = summary(&attacked)?;
    assert_eq!(s["security"], "mtls");
    assert_eq!(s["malformed_messages"], 0, "a forgery got through: {s}");
    assert_eq!(
        heard.veh1.load(Ordering::SeqCst),
        0,
        "veh2 heard veh1's perception"
    );
    assert!(
        heard.veh2.load(Ordering::SeqCst) > 0,
        "the rogue heard not even its own vehicle's perception: it was not on the bus"
    );
    let steps = |d: &Path| std::fs::read(d.join("steps.csv")).unwrap();
    assert!(
        steps(&calm) == steps(&attacked),
        "the attack changed the run's steps.csv"
    );

    // The control: on a plain bus the same forgeries arrive (and are counted).
    let (plain, heard) = attacked_run(false)?;
    let s = summary(&plain)?;
    assert!(
        s["malformed_messages"].as_u64().unwrap_or(0) > 0,
        "the forgeries never reached a plain run: the attack proves nothing: {s}"
    );
    assert!(heard.veh1.load(Ordering::SeqCst) > 0);
    for d in [calm, attacked, plain] {
        let _ = std::fs::remove_dir_all(d);
    }
    Ok(())
}

/// Replies to `key` with a payload, for the session `session` (a query that nobody may
/// answer for it gets none: Zenoh ends it when the timeout is up).
fn answers(session: &zenoh::Session, key: &str) -> usize {
    let Ok(replies) = session
        .get(key)
        .payload(b"forged".to_vec())
        .timeout(Duration::from_millis(500))
        .wait()
    else {
        return 0;
    };
    let mut n = 0;
    while let Ok(reply) = replies.recv() {
        n += usize::from(reply.result().is_ok());
    }
    n
}

/// The memory on a secure bus: with veh2's certificate a process can neither add to
/// the memory nor read its counts, and its queryable for retrievals is never asked (the
/// agents' retrievals get the memory's answers only); the coordinator's certificate gets
/// its answers, and the run writes back.
#[test]
fn only_the_memory_answers_and_only_the_coordinator_adds() -> anyhow::Result<()> {
    let dir = temp_dir("acl-memory");
    let store = dir.join("memory.redb");
    let (mut server, url) = fake_llm(&["--good", "--delay-ms", "20"])?;
    let out = dir.join("run");
    let child = spawn_run(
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
            store.to_str().unwrap(),
            "--env-vehicles",
            "20",
            "--seed",
            "1",
            "--max-steps",
            "600",
            "--secure",
        ],
        &out,
    )?;
    let result = (|| -> anyhow::Result<(usize, usize)> {
        let (run, endpoint) = poll(Duration::from_secs(60), "bus.json", || bus_of(&out))?;
        let tls = tls_dir(&out);
        let open = |name: &str| -> anyhow::Result<zenoh::Session> {
            Ok(BusConfig {
                connect: vec![endpoint.clone()],
                listen: vec!["tls/127.0.0.1:0".to_owned()],
                tls: Some(Identity::in_dir(&tls, name)?),
                ..BusConfig::default()
            }
            .open()?)
        };
        let rogue = open("veh2")?;
        let _forger = rogue
            .declare_queryable(format!("convoy/{run}/memory/retrieve"))
            .callback(|query| {
                let _ = query
                    .reply(query.key_expr().clone(), b"forged".to_vec())
                    .wait();
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let coordinator = open("coordinator")?;
        // The memory is up once the coordinator's certificate gets the counts.
        let count = format!("convoy/{run}/memory/count");
        poll(Duration::from_secs(60), "the memory's counts", || {
            (answers(&coordinator, &count) > 0).then_some(())
        })?;
        // While the memory is known to be up (the run may end any time after the
        // decisions below, and the memory with it): veh2 asks, then the coordinator.
        let add = format!("convoy/{run}/memory/add");
        let denied = answers(&rogue, &add) + answers(&rogue, &count);
        let granted = answers(&coordinator, &count);
        // The forger stays up while the agents retrieve.
        poll(Duration::from_secs(120), "decisions", || {
            (std::fs::read_to_string(out.join("decisions.jsonl"))
                .unwrap_or_default()
                .lines()
                .count()
                > 16)
                .then_some(())
        })?;
        Ok((denied, granted))
    })();
    let ended = wait_with_timeout(child, Duration::from_secs(300));
    let _ = server.kill();
    let (denied, granted) = result?;
    let (code, stdout, stderr) = ended?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert_eq!(denied, 0, "veh2's certificate got answers from the memory");
    assert!(granted > 0, "the coordinator's certificate got no answer");
    let decisions = std::fs::read_to_string(out.join("decisions.jsonl"))?;
    assert!(
        !decisions.contains("malformed memory answer"),
        "an agent's retrieval was answered by the forger"
    );
    let s = summary(&out)?;
    assert_eq!(s["malformed_messages"], 0, "{s}");
    assert!(s["memory_writeback"].is_object(), "no write-back: {s}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// A process holding veh1's TLS certificate but not its signing key (the access control
/// lets it put on veh1's V2V keys) tampers with veh1's beacons: it hears each one,
/// changes one byte inside the message and puts it again on veh1's key. With `--sign-beacons` every
/// receiver refuses the changed beacon (counted) and the run's `steps.csv` is the
/// untouched signed run's; without, the changed beacons reach the agents.
#[test]
fn signed_beacons_refuse_what_a_relay_changed() -> anyhow::Result<()> {
    let _turn = one_at_a_time();
    let args = [
        "--llm",
        "rules",
        "--env-vehicles",
        "20",
        "--seed",
        "4",
        "--max-steps",
        "1200",
    ];
    let calm = temp_dir("signed-calm");
    let (code, _, err) = run_to_end(&[&args[..], &["--sign-beacons"]].concat(), &calm)?;
    assert_eq!(code, 0, "{err}");
    assert_eq!(summary(&calm)?["signed_beacons"], true);

    let tampered_run = |signed: bool| -> anyhow::Result<(PathBuf, usize)> {
        let out = temp_dir(if signed {
            "signed-tampered"
        } else {
            "unsigned-tampered"
        });
        let extra: &[&str] = if signed { &["--sign-beacons"] } else { &[] };
        let child = spawn_run(&[&args[..], extra].concat(), &out)?;
        let (run, endpoint) = poll(Duration::from_secs(30), "bus.json", || bus_of(&out))?;
        let relay = BusConfig {
            connect: vec![endpoint],
            listen: vec!["tls/127.0.0.1:0".to_owned()],
            tls: Some(Identity::in_dir(&tls_dir(&out), "veh1")?),
            ..BusConfig::default()
        }
        .open()?;
        let (tx, rx) = std::sync::mpsc::channel::<(String, Vec<u8>)>();
        let _hears = relay
            .declare_subscriber(format!("convoy/{run}/v2v/**"))
            // Not its own puts: each beacon of veh1's is changed once.
            .allowed_origin(zenoh::sample::Locality::Remote)
            .callback(move |s| {
                let key = s.key_expr().as_str().to_owned();
                if key.ends_with("/veh1") {
                    let _ = tx.send((key, s.payload().to_bytes().into_owned()));
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let changed = std::thread::spawn(move || {
            let mut n = 0;
            while let Ok((key, mut bytes)) = rx.recv() {
                // A byte of the message itself (before the signature, if any).
                let tail = if signed { 64 + 12 } else { 12 };
                if let Some(i) = bytes.len().checked_sub(tail) {
                    bytes[i] ^= 0x10;
                    if relay.put(&key, bytes).wait().is_ok() {
                        n += 1;
                    }
                }
            }
            n
        });
        let ended = wait_with_timeout(child, Duration::from_secs(180));
        let (code, _, err) = ended?;
        assert_eq!(code, 0, "{err}");
        drop(_hears);
        Ok((out, changed.join().unwrap()))
    };

    let (signed, changed) = tampered_run(true)?;
    assert!(changed > 100, "the relay changed only {changed} beacons");
    let s = summary(&signed)?;
    assert!(
        s["malformed_messages"].as_u64().unwrap_or(0) > 0,
        "no receiver refused a changed beacon: {s}"
    );
    // Refused for its signature, and for nothing else.
    assert_eq!(
        s["malformed_by_reason"]["bad_signature"], s["malformed_messages"],
        "{s}"
    );
    let steps = |d: &Path| std::fs::read(d.join("steps.csv")).unwrap();
    assert!(
        steps(&calm) == steps(&signed),
        "the changed beacons changed the signed run"
    );

    // The control: unsigned, the same changes reach the agents (they decode to other
    // values, or fail to decode and are counted).
    let (unsigned, _) = tampered_run(false)?;
    let s = summary(&unsigned)?;
    let untouched = temp_dir("unsigned-calm");
    let (code, _, err) = run_to_end(&args, &untouched)?;
    assert_eq!(code, 0, "{err}");
    assert!(
        s["malformed_messages"].as_u64().unwrap_or(0) > 0 || steps(&untouched) != steps(&unsigned),
        "the relay's changes never reached an unsigned run: the test proves nothing"
    );
    for d in [calm, signed, unsigned, untouched] {
        let _ = std::fs::remove_dir_all(d);
    }
    Ok(())
}
