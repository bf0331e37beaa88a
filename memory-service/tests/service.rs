//! The memory service as a real process over real Zenoh on loopback, with the real
//! all-MiniLM-L6-v2 embedder (`scripts/setup` fetches it): retrieval by meaning within
//! the right pool, durability of acknowledged adds across `kill -9`, and error answers
//! (not crashes) for malformed and invalid queries.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_memory::Store;
use convoy_memory_client::{ClientError, MemoryClient};
use convoy_node::BusConfig;
use convoy_proto::{
    decode, keys, Action, AddRequest, MemoryReply, NewExperience, Outcome, Provenance,
    RetrieveRequest, Retrieved, RunId, SceneFormat, TaskKind, VehicleId,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::Wait;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("convoy-memory-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A test's bus (it listens) and the service processes it starts.
struct Bench {
    session: zenoh::Session,
    endpoint: String,
    run: RunId,
}

impl Bench {
    fn new(run: &str) -> Self {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let session = BusConfig {
            listen: vec![endpoint.clone()],
            ..BusConfig::default()
        }
        .open()
        .unwrap();
        Self {
            session,
            endpoint,
            run: run.parse().unwrap(),
        }
    }

    fn start(&self, store: &Path, log: &Path) -> Child {
        let child = Command::new(env!("CARGO_BIN_EXE_convoy-memory"))
            .args([
                "--run",
                self.run.as_str(),
                "--connect",
                &self.endpoint,
                "--store",
            ])
            .arg(store)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap();
        self.client()
            .wait_ready(Duration::from_secs(60))
            .unwrap_or_else(|e| {
                panic!(
                    "the service did not come up: {e}\n{}",
                    std::fs::read_to_string(log).unwrap_or_default()
                )
            });
        child
    }

    fn client(&self) -> MemoryClient {
        MemoryClient::new(
            self.session.clone(),
            self.run.clone(),
            Duration::from_secs(10),
        )
    }
}

fn exp(task: TaskKind, description: &str, action: Action) -> NewExperience {
    NewExperience {
        task,
        description: description.to_owned(),
        human: format!("{description}\nWhich action do you take?"),
        response: format!("Because.\n#### {}", action.id()),
        action,
        outcome: Outcome::Success,
        provenance: Provenance {
            run: "test".into(),
            episode: 1,
            vehicle: VehicleId::cav(3),
            step: 10,
            backend: "rules".into(),
        },
    }
}

fn add(client: &MemoryClient, experiences: Vec<NewExperience>) -> Result<(), ClientError> {
    let r = client.add(
        &AddRequest {
            format: SceneFormat::Ours,
            experiences,
        },
        Duration::from_secs(30),
    )?;
    assert!(r.rejected.is_empty(), "{:?}", r.rejected);
    Ok(())
}

fn retrieve(client: &MemoryClient, task: TaskKind, text: &str, k: u32) -> Retrieved {
    client
        .retrieve(&RetrieveRequest {
            format: SceneFormat::Ours,
            task,
            description: text.to_owned(),
            k,
            embedding: None,
            wait_ms: 0,
        })
        .unwrap()
}

#[test]
fn retrieves_the_nearest_experiences_of_the_right_pool() {
    let dir = temp("nearest");
    let bench = Bench::new("tnearest");
    let mut service = bench.start(&dir.join("m.redb"), &dir.join("memory.log"));
    let c = bench.client();
    let truck = "A heavy truck is braking hard in your lane, 20 m ahead of you.";
    add(
        &c,
        vec![
            exp(TaskKind::Avoid, truck, Action::Left),
            exp(
                TaskKind::Avoid,
                "The lane on your left is empty for 200 m and traffic flows freely.",
                Action::Idle,
            ),
            exp(
                TaskKind::Avoid,
                "Sunny weather, the radio plays jazz and the passengers are asleep.",
                Action::Idle,
            ),
            exp(
                TaskKind::Join,
                "You are behind the convoy and must change to lane 1.",
                Action::Accelerate,
            ),
        ],
    )
    .unwrap();
    let counts = c.count().unwrap();
    assert_eq!(
        (
            counts.avoid,
            counts.join,
            counts.embedder.as_str(),
            counts.dim
        ),
        (3, 1, "minilm", 384)
    );

    let got = retrieve(
        &c,
        TaskKind::Avoid,
        "The truck ahead in my lane brakes sharply, 25 m away.",
        2,
    );
    assert_eq!(got.examples.len(), 2);
    assert_eq!(
        got.examples[0].human,
        format!("{truck}\nWhich action do you take?")
    );
    assert_eq!(got.examples[0].action, Action::Left);
    assert!(got.examples[0].score > got.examples[1].score);
    assert!(got.embed_us > 0);
    // The same text is found with similarity 1.
    let same = retrieve(&c, TaskKind::Avoid, truck, 1);
    assert!(
        (same.examples[0].score - 1.0).abs() < 1e-4,
        "{}",
        same.examples[0].score
    );
    // Only the join pool's one experience, however similar the avoid ones are.
    let join = retrieve(&c, TaskKind::Join, truck, 3);
    assert_eq!(join.examples.len(), 1);
    assert_eq!(join.examples[0].action, Action::Accelerate);
    assert!(retrieve(&c, TaskKind::Escort, truck, 3).examples.is_empty());
    service.kill().unwrap();
    service.wait().unwrap();
}

#[test]
fn kill_9_during_a_stream_of_adds_loses_nothing_acknowledged() {
    let dir = temp("kill9");
    let store = dir.join("m.redb");
    let bench = Bench::new("tkill9");
    let mut service = bench.start(&store, &dir.join("memory-1.log"));
    let client = bench.client();
    let writer = std::thread::spawn(move || {
        let mut acked = Vec::new();
        let mut failures = 0;
        for i in 0..100_000u32 {
            let d = format!(
                "Experience number {i}: a car {} m ahead in lane {}.",
                i % 97,
                i % 3
            );
            match add(&client, vec![exp(TaskKind::Avoid, &d, Action::Idle)]) {
                Ok(()) => acked.push(d),
                Err(_) => {
                    failures += 1;
                    if failures >= 3 {
                        break;
                    }
                }
            }
        }
        acked
    });
    // Let a stream of acknowledged adds build up, then kill the service mid-stream.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let n = bench.client().count().map(|c| c.avoid).unwrap_or(0);
        if n >= 30 || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(service.id() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    service.wait().unwrap();
    let acked = writer.join().unwrap();
    assert!(
        acked.len() >= 30,
        "only {} adds were acknowledged",
        acked.len()
    );

    // Everything acknowledged is there after the crash, to a new process...
    let mut again = bench.start(&store, &dir.join("memory-2.log"));
    let n = bench.client().count().unwrap().avoid;
    assert!(
        n >= acked.len() as u64,
        "{n} experiences, {} acknowledged",
        acked.len()
    );
    again.kill().unwrap();
    again.wait().unwrap();
    // ... and each one by its description.
    let (info, format) = Store::identity_of(&store).unwrap();
    let s = Store::open(&store, &info, format).unwrap();
    let have: std::collections::HashSet<String> = s
        .all(convoy_proto::TaskKind::Avoid)
        .unwrap()
        .into_iter()
        .map(|e| e.description)
        .collect();
    let lost: Vec<&String> = acked.iter().filter(|d| !have.contains(*d)).collect();
    assert!(lost.is_empty(), "acknowledged but lost: {lost:?}");
}

#[test]
fn malformed_and_invalid_queries_get_errors_and_the_service_goes_on() {
    let dir = temp("malformed");
    let bench = Bench::new("tmalformed");
    let mut service = bench.start(&dir.join("m.redb"), &dir.join("memory.log"));
    let c = bench.client();
    // Bytes that are no message at all, on every queryable.
    for key in [
        keys::memory_retrieve(&bench.run),
        keys::memory_add(&bench.run),
    ] {
        let replies = bench
            .session
            .get(key.clone())
            .payload(vec![0xff, 0x13, 0x37, 0x00, 0x42])
            .timeout(Duration::from_secs(10))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("an answer");
        let sample = reply.result().expect("an ok reply carrying the error");
        let answer: MemoryReply<Retrieved> = decode(&sample.payload().to_bytes()).unwrap();
        let why = answer.unwrap_err();
        assert!(why.contains("malformed"), "{key}: {why}");
    }
    let bad = |r: RetrieveRequest| match c.retrieve(&r) {
        Err(ClientError::Refused(why)) => why,
        other => panic!("{other:?}"),
    };
    let ok = RetrieveRequest {
        format: SceneFormat::Ours,
        task: TaskKind::Avoid,
        description: "a scene".into(),
        k: 3,
        embedding: None,
        wait_ms: 0,
    };
    assert!(bad(RetrieveRequest {
        task: TaskKind::Left,
        ..ok.clone()
    })
    .contains("no pool"));
    assert!(bad(RetrieveRequest {
        k: 10_000,
        ..ok.clone()
    })
    .contains("at most"));
    assert!(bad(RetrieveRequest {
        description: " ".into(),
        ..ok.clone()
    })
    .contains("empty"));
    assert!(bad(RetrieveRequest {
        embedding: Some(vec![1.0; 7]),
        ..ok.clone()
    })
    .contains("7 values"));
    assert!(bad(RetrieveRequest {
        embedding: Some(vec![f32::NAN; 384]),
        ..ok.clone()
    })
    .contains("not finite"));
    // A request in the other scene text than the store's.
    let why = bad(RetrieveRequest {
        format: SceneFormat::Reference,
        ..ok.clone()
    });
    assert!(
        why.contains("reference/1 scene text, this memory's store holds ours/2"),
        "{why}"
    );
    match c.add(
        &AddRequest {
            format: SceneFormat::Reference,
            experiences: vec![exp(TaskKind::Avoid, "theirs", Action::Idle)],
        },
        Duration::from_secs(30),
    ) {
        Err(ClientError::Refused(why)) => assert!(why.contains("one scene format"), "{why}"),
        other => panic!("{other:?}"),
    }
    // Invalid records are refused one by one; the good one in the batch gets in.
    let mut long = exp(TaskKind::Avoid, "long", Action::Idle);
    long.response = "x".repeat(300 * 1024);
    let r = c
        .add(
            &AddRequest {
                format: SceneFormat::Ours,
                experiences: vec![
                    exp(TaskKind::Left, "left", Action::Idle),
                    long,
                    exp(TaskKind::Avoid, "fine", Action::Idle),
                ],
            },
            Duration::from_secs(30),
        )
        .unwrap();
    assert_eq!(r.added, 1);
    assert_eq!(
        r.rejected.iter().map(|(i, _)| *i).collect::<Vec<_>>(),
        [0, 1]
    );
    // Still serving.
    assert_eq!(c.count().unwrap().avoid, 1);
    assert_eq!(retrieve(&c, TaskKind::Avoid, "fine", 3).examples.len(), 1);
    service.kill().unwrap();
    service.wait().unwrap();
    // Nothing answers now: a clear error, quickly.
    let t = Instant::now();
    let e = c.retrieve(&ok).unwrap_err();
    assert!(
        matches!(e, ClientError::Down | ClientError::Timeout(_)),
        "{e:?}"
    );
    assert!(t.elapsed() < Duration::from_secs(11));
}

#[test]
fn stats_says_a_store_of_another_version_by_its_exit_status() {
    let dir = temp("version");
    let stats = |store: &Path| {
        Command::new(env!("CARGO_BIN_EXE_convoy-memory"))
            .args(["stats", "--json", "--memory"])
            .arg(store)
            .output()
            .unwrap()
    };
    let info = convoy_memory::EmbedderInfo {
        name: "test".into(),
        dim: 3,
    };
    // This build's store: counts, exit 0.
    let ours = dir.join("ours.redb");
    drop(Store::open(&ours, &info, SceneFormat::Ours).unwrap());
    let out = stats(&ours);
    assert!(out.status.success(), "{out:?}");
    let counts: convoy_proto::MemoryCounts = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((counts.total(), counts.format), (0, SceneFormat::Ours));
    // A later build's scene format, and a later schema: another version, exit 3.
    let meta: redb::TableDefinition<&str, &[u8]> = redb::TableDefinition::new("meta");
    for (key, value) in [
        ("scene_format", b"ours/3".to_vec()),
        ("schema", 9u32.to_le_bytes().to_vec()),
    ] {
        let later = dir.join(format!("{key}.redb"));
        drop(Store::open(&later, &info, SceneFormat::Ours).unwrap());
        {
            let db = redb::Database::create(&later).unwrap();
            let tx = db.begin_write().unwrap();
            tx.open_table(meta)
                .unwrap()
                .insert(key, value.as_slice())
                .unwrap();
            tx.commit().unwrap();
        }
        let out = stats(&later);
        assert_eq!(
            out.status.code(),
            Some(i32::from(convoy_proto::OTHER_VERSION_EXIT)),
            "{key}: {out:?}"
        );
        assert!(!String::from_utf8_lossy(&out.stderr).is_empty());
    }
    // Not a store at all: a plain failure.
    let junk = dir.join("junk.redb");
    std::fs::write(&junk, b"no database").unwrap();
    assert_eq!(stats(&junk).status.code(), Some(1));
}
