//! `cargo bench -p convoy-memory --bench search`: the store's top-k search at 1,000 and
//! 10,000 experiences of dimension 384 (all-MiniLM-L6-v2's), against a plain f32 scan of
//! the same vectors in the same run (the baseline the store's two-pass search replaces).
//! Prints p50 and p99 in microseconds; the store's results are checked against the
//! baseline's on every query.

#![allow(clippy::expect_used, clippy::panic)]

use convoy_memory::{EmbedderInfo, Store};
use convoy_proto::{Action, Experience, Outcome, Provenance, TaskKind, VehicleId};
use std::time::Instant;

struct Rng(u64);

impl Rng {
    fn unit(&mut self, dim: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..dim)
            .map(|_| {
                self.0 ^= self.0 >> 12;
                self.0 ^= self.0 << 25;
                self.0 ^= self.0 >> 27;
                let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40;
                x as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

fn main() {
    let dim = 384;
    let info = EmbedderInfo {
        name: "bench".into(),
        dim: dim as u32,
    };
    let dir = std::env::temp_dir().join(format!("convoy-search-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let mut rng = Rng(0x1234_5678_9ABC_DEF1);
    for size in [1_000usize, 10_000] {
        let path = dir.join(format!("m{size}.redb"));
        let mut store = Store::open(&path, &info, convoy_proto::SceneFormat::Ours).expect("store");
        let vectors: Vec<Vec<f32>> = (0..size).map(|_| rng.unit(dim)).collect();
        let batch: Vec<Experience> = vectors
            .iter()
            .enumerate()
            .map(|(i, v)| Experience {
                task: TaskKind::Avoid,
                description: format!("experience {i}"),
                embedding: v.clone(),
                human: String::new(),
                response: "#### 1".into(),
                action: Action::Idle,
                outcome: Outcome::Success,
                provenance: Provenance {
                    run: "bench".into(),
                    episode: 0,
                    vehicle: VehicleId::cav(1),
                    step: i as u64,
                    backend: "bench".into(),
                },
            })
            .collect();
        for chunk in batch.chunks(1000) {
            store.add_many(chunk).expect("add");
        }
        let (mut ours, mut plain) = (Vec::new(), Vec::new());
        for _ in 0..300 {
            let q = rng.unit(dim);
            let t = Instant::now();
            let hits = store.search(TaskKind::Avoid, &q, 3).expect("search");
            ours.push(t.elapsed().as_secs_f64() * 1e6);
            let t = Instant::now();
            let mut scored: Vec<(f32, usize)> = vectors
                .iter()
                .map(|v| v.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>())
                .enumerate()
                .map(|(i, s)| (s, i))
                .collect();
            scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            scored.truncate(3);
            plain.push(t.elapsed().as_secs_f64() * 1e6);
            let ids: Vec<u64> = hits.iter().map(|h| h.id).collect();
            let want: Vec<u64> = scored.iter().map(|s| s.1 as u64).collect();
            assert_eq!(ids, want, "the store's top-k differs from the plain scan");
        }
        println!(
            "{size:>6} experiences: store search p50 {:>7.1} µs p99 {:>7.1} µs | plain f32 scan p50 {:>7.1} µs p99 {:>7.1} µs",
            percentile(&mut ours, 0.5),
            percentile(&mut ours, 0.99),
            percentile(&mut plain, 0.5),
            percentile(&mut plain, 0.99),
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
