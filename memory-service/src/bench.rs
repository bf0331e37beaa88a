//! `convoy bench memory` (`convoy-memory bench`): the memory service as agents meet it, a real `convoy-memory`
//! process over Zenoh on loopback. At each store size: retrieval round trips with the
//! embedding excluded (`search`: the query brings its vector) and included
//! (`end_to_end`: the service embeds the scene text), the service's embedding time
//! alone, and adds through the service (embedding and commit included).
//!
//! The store is filled to each size in-process before the service starts, with random
//! unit vectors: an exact search costs the same whatever the vectors hold, and filling
//! 10,000 experiences through the embedder would take most of an hour here. The scenes
//! of the queries and of the measured adds are synthetic but written by the agents' own
//! scene-text writer, so their lengths and wording match a run's.

use crate::embed::{self, EmbedderArgs};
use crate::Store;
use anyhow::{Context, Result};
use convoy_memory_client::MemoryClient;
use convoy_node::stats::{percentile, round};
use convoy_node::{BusConfig, Shutdown};
use convoy_prompt::{prompt, scene};
use convoy_proto::{
    Action, AddRequest, EgoDescription, LaneTraffic, NeighbourSighting, NewExperience, Outcome,
    Provenance, RetrieveRequest, RunId, SceneDescription, Sighting, TaskKind, VehicleId,
};
use serde::Serialize;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The figures at one store size.
#[derive(Debug, Serialize)]
pub struct SizeFigures {
    pub experiences: usize,
    /// Experiences added per second through the service, one per request (embedding,
    /// commit and acknowledgement included).
    pub adds_per_s: f64,
    /// Experiences per second into the store alone, 500 per transaction, no embedding.
    pub store_adds_per_s: f64,
    /// Round trip with the vector given, ms.
    pub search_ms: Percentiles,
    /// Of that, the service's own search time (top-k and reading the hits), ms.
    pub search_in_service_ms: Percentiles,
    /// Round trip with the scene text, ms.
    pub end_to_end_ms: Percentiles,
    /// The service's embedding time of one scene text, ms.
    pub embed_ms: Percentiles,
}

#[derive(Debug, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
}

/// What `convoy bench memory --json` prints.
#[derive(Debug, Serialize)]
pub struct MemoryBench {
    pub embedder: String,
    pub k: u32,
    pub queries: usize,
    pub sizes: Vec<SizeFigures>,
}

fn percentiles(ms: &[f64]) -> Percentiles {
    Percentiles {
        p50: round(percentile(ms, 0.5), 3),
        p99: round(percentile(ms, 0.99), 3),
    }
}

/// The service under test, a child `convoy-memory`; killed and reaped when dropped.
struct Service(Child);

impl Service {
    fn start(args: &[String], log: &Path) -> Result<Self> {
        let exe = std::env::current_exe().context("cannot find the running executable")?;
        let err = std::fs::File::create(log)
            .with_context(|| format!("cannot create {}", log.display()))?;
        let child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .context("cannot start the memory service")?;
        Ok(Self(child))
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A small deterministic generator (xorshift64*), so every run measures the same scenes.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn pick(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// A plausible avoid scene: the ego, up to three lanes of traffic, some neighbours.
fn synthetic_scene(rng: &mut Rng) -> SceneDescription {
    let x = rng.range(100.0, 3000.0);
    let lane = rng.pick(3) as u8;
    let speed = rng.range(15.0, 30.0);
    let sighting = |rng: &mut Rng, ahead: bool| {
        (rng.pick(3) > 0).then(|| {
            let d = rng.range(5.0, 120.0);
            Sighting {
                id: VehicleId::cav(100 + rng.pick(40) as u32),
                x: if ahead { x + d } else { x - d },
                distance: d,
                speed: rng.range(15.0, 30.0),
                accel: rng.range(-3.0, 2.0),
            }
        })
    };
    let traffic = (0..3)
        .map(|l| LaneTraffic {
            lane: l,
            ahead: sighting(rng, true),
            behind: sighting(rng, false),
        })
        .collect();
    let slots = [
        "front",
        "back",
        "front-left",
        "back-left",
        "front-right",
        "back-right",
    ];
    let mut neighbours = Vec::new();
    for slot in slots {
        if rng.pick(2) == 0 {
            continue;
        }
        let d = rng.range(5.0, 40.0);
        neighbours.push(NeighbourSighting {
            slot: slot.to_owned(),
            id: VehicleId::cav(1 + rng.pick(8) as u32),
            lane: rng.pick(3) as u8,
            x: if slot.starts_with("front") {
                x + d
            } else {
                x - d
            },
            distance: d,
            speed: rng.range(15.0, 30.0),
            target_speed: 25.0,
            stale: false,
        });
    }
    SceneDescription {
        task: TaskKind::Avoid,
        lanes: 3,
        ego: EgoDescription {
            id: VehicleId::cav(1 + rng.pick(8) as u32),
            lane,
            x,
            y: 1.6 + 3.2 * f64::from(lane),
            speed,
            target_speed: speed.round(),
            target_lane: lane,
            changing_lanes: false,
            desired_lane: None,
        },
        traffic,
        neighbours,
        task_state: None,
    }
}

fn experience(rng: &mut Rng, i: usize) -> NewExperience {
    let description = scene::text(&synthetic_scene(rng));
    let action = Action::from_id(rng.pick(5) as u8).unwrap_or(Action::Idle);
    NewExperience {
        task: TaskKind::Avoid,
        human: prompt::human(&description, false),
        description,
        response: format!("Synthetic benchmark experience.\n#### {}", action.id()),
        action,
        outcome: Outcome::Success,
        provenance: Provenance {
            run: "bench".to_owned(),
            episode: 0,
            vehicle: VehicleId::cav(1),
            step: i as u64,
            backend: "bench".to_owned(),
        },
    }
}

/// Adds measured through the service at each size.
const MEASURED_ADDS: usize = 50;

/// A random unit vector of `dim` values.
fn random_unit(rng: &mut Rng, dim: usize) -> Vec<f32> {
    let v: Vec<f32> = (0..dim).map(|_| rng.range(-1.0, 1.0) as f32).collect();
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    v.into_iter().map(|x| x / norm).collect()
}

pub fn memory_bench(
    out: &Path,
    embedder: &EmbedderArgs,
    sizes: &[usize],
    queries: usize,
    shutdown: &Shutdown,
) -> Result<MemoryBench> {
    let mut sizes = sizes.to_vec();
    sizes.sort_unstable();
    sizes.dedup();
    if sizes.is_empty() || queries == 0 {
        anyhow::bail!("nothing to measure: give --sizes and --queries");
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let store_path = out.join("bench-memory.redb");
    let _ = std::fs::remove_file(&store_path);
    // The query vectors, embedded here with the service's embedder.
    let mut local = embed::load(embedder)?;
    let info = local.info();

    let port = convoy_node::bus::free_port().context("no free port for Zenoh")?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = BusConfig {
        listen: vec![endpoint.clone()],
        ..BusConfig::default()
    }
    .open()?;
    let mut rng = Rng(0x00C0_FFEE_1234_5678);
    let k = 3;
    let mut figures = Vec::new();
    let mut have = 0usize;
    for &size in &sizes {
        // Fill, in-process.
        let mut store = Store::open(&store_path, &info, convoy_proto::SceneFormat::Ours)?;
        let started = Instant::now();
        let mut filled = 0usize;
        while have < size {
            if shutdown.is_triggered() {
                anyhow::bail!("interrupted");
            }
            let n = (size - have).min(500);
            let batch: Vec<_> = (0..n)
                .map(|i| {
                    experience(&mut rng, have + i)
                        .with_embedding(random_unit(&mut rng, info.dim as usize))
                })
                .collect();
            for r in store.add_many(&batch)? {
                r?;
            }
            have += n;
            filled += n;
        }
        let store_adds_per_s = filled as f64 / started.elapsed().as_secs_f64().max(1e-9);
        drop(store);
        eprintln!("bench memory: {size} experiences in the store, starting the service");

        let run: RunId = format!("bench{}x{size}", std::process::id())
            .parse()
            .context("benchmark run id")?;
        let mut args = vec![
            "--run".to_owned(),
            run.to_string(),
            "--connect".to_owned(),
            endpoint.clone(),
            "--store".to_owned(),
            store_path.display().to_string(),
        ];
        args.extend(embedder.to_args());
        let service = Service::start(&args, &out.join(format!("memory-{size}.log")))?;
        let client = MemoryClient::new(session.clone(), run, Duration::from_secs(10));
        client
            .wait_ready(Duration::from_secs(60))
            .context("the memory service did not come up (see its log)")?;

        // Query scenes (new ones, not in the store) and their vectors.
        let texts: Vec<String> = (0..queries)
            .map(|_| scene::text(&synthetic_scene(&mut rng)))
            .collect();
        let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
        let vectors = local.embed(&refs)?;
        let mut search = Vec::with_capacity(queries);
        let mut in_service = Vec::with_capacity(queries);
        let mut end_to_end = Vec::with_capacity(queries);
        let mut embed = Vec::with_capacity(queries);
        // One warm-up of each kind.
        let _ = client.retrieve(&request(&texts[0], Some(vectors[0].clone()), k))?;
        let _ = client.retrieve(&request(&texts[0], None, k))?;
        for (text, v) in texts.iter().zip(&vectors) {
            if shutdown.is_triggered() {
                anyhow::bail!("interrupted");
            }
            let q = request(text, Some(v.clone()), k);
            let t = Instant::now();
            let got = client.retrieve(&q)?;
            search.push(t.elapsed().as_secs_f64() * 1000.0);
            in_service.push(got.search_us as f64 / 1000.0);
            if got.examples.len() != k as usize {
                anyhow::bail!("a retrieval gave {} examples, not {k}", got.examples.len());
            }
            let q = request(text, None, k);
            let t = Instant::now();
            let got = client.retrieve(&q)?;
            end_to_end.push(t.elapsed().as_secs_f64() * 1000.0);
            embed.push(got.embed_us as f64 / 1000.0);
        }
        // Adds through the service, one per request.
        let started = Instant::now();
        for i in 0..MEASURED_ADDS {
            let r = client.add(
                &AddRequest {
                    format: convoy_proto::SceneFormat::Ours,
                    experiences: vec![experience(&mut rng, have + i)],
                },
                Duration::from_secs(30),
            )?;
            if !r.rejected.is_empty() {
                anyhow::bail!(
                    "the memory refused a benchmark experience: {:?}",
                    r.rejected
                );
            }
        }
        let adds_per_s = MEASURED_ADDS as f64 / started.elapsed().as_secs_f64().max(1e-9);
        have += MEASURED_ADDS;
        drop(service);
        let round1 = |x: f64| round(x, 1);
        figures.push(SizeFigures {
            experiences: size,
            adds_per_s: round1(adds_per_s),
            store_adds_per_s: round1(store_adds_per_s),
            search_ms: percentiles(&search),
            search_in_service_ms: percentiles(&in_service),
            end_to_end_ms: percentiles(&end_to_end),
            embed_ms: percentiles(&embed),
        });
        eprintln!("bench memory: {size} done");
    }
    let _ = session.close().wait();
    let _ = std::fs::remove_file(&store_path);
    Ok(MemoryBench {
        embedder: info.name,
        k,
        queries,
        sizes: figures,
    })
}

fn request(text: &str, embedding: Option<Vec<f32>>, k: u32) -> RetrieveRequest {
    RetrieveRequest {
        format: convoy_proto::SceneFormat::Ours,
        task: TaskKind::Avoid,
        description: text.to_owned(),
        k,
        embedding,
        wait_ms: 0,
    }
}
