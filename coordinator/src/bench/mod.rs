//! `convoy bench loop`: closed-loop throughput of the real fleet (bridge, 8 agent
//! processes, `rules`, lockstep) with beacons every step and every 4 steps, beside bare
//! SUMO stepping the same scenario through the same TraCI client with nothing to
//! control, all in one run. `convoy bench llm` and `convoy bench memory` hand on to
//! `convoy-agent bench-llm` and `convoy-memory bench`, which link the model and the
//! store.

pub mod scale;

use crate::episode::{run_episode, EpisodeOptions};
use anyhow::{Context, Result};
use convoy_node::Shutdown;
use convoy_scenario::Scenario;
use convoy_sumo_bridge::generate::Generate;
use convoy_sumo_bridge::{
    locate::SumoBinaries,
    traci::{self, constants, SumoProcess},
    world::VEHICLE_VARS,
};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// What `convoy bench loop --json` prints.
#[derive(Debug, Serialize)]
pub struct LoopBench {
    /// The bus's security mode: `mtls` (Zenoh's mutual TLS and access control, the
    /// default) or `insecure` (plain TCP, `--insecure`).
    pub security: String,
    /// `--sign-beacons`.
    pub signed_beacons: bool,
    pub cavs: u32,
    pub steps: u64,
    pub closed_loop_steps_per_s: f64,
    pub closed_loop_10hz_steps_per_s: f64,
    pub bare_sumo_steps_per_s: f64,
    pub ratio: f64,
}

/// The fixed scenario of the benchmark: avoid, 20 environment vehicles, seed 1.
pub fn bench_scenario() -> Scenario {
    let mut sc = Scenario::default();
    sc.traffic.env_vehicles = 20;
    sc.run.seed = 1;
    sc
}

pub fn loop_bench(
    out: &Path,
    sumo: Option<PathBuf>,
    secure: bool,
    sign_beacons: bool,
    shutdown: &Shutdown,
) -> Result<LoopBench> {
    let base = bench_scenario();
    let mut rates = Vec::new();
    let mut steps = 0;
    for beacon_every in [1, 4] {
        let mut sc = base.clone();
        sc.run.beacon_every = beacon_every;
        let opts = EpisodeOptions {
            sumo: sumo.clone(),
            secure,
            sign_beacons,
            ..EpisodeOptions::local(
                sc,
                "rules",
                vec!["--llm".to_owned(), "rules".to_owned()],
                out.join(format!("closed-loop-beacon{beacon_every}")),
            )
        };
        let outcome = run_episode(&opts, shutdown)?;
        if outcome.summary.degraded {
            tracing::warn!(beacon_every, "the benchmark run was degraded");
        }
        if beacon_every == 1 {
            steps = outcome.summary.steps;
        }
        rates.push(outcome.summary.steps_per_s);
    }
    let bare = bare_sumo(&base, steps, &out.join("bare-sumo"), sumo.as_deref())?;
    Ok(LoopBench {
        security: if secure { "mtls" } else { "insecure" }.to_owned(),
        signed_beacons: sign_beacons,
        cavs: base.convoy.cavs,
        steps,
        closed_loop_steps_per_s: rates[0],
        closed_loop_10hz_steps_per_s: rates[1],
        bare_sumo_steps_per_s: (bare * 10.0).round() / 10.0,
        ratio: if bare > 0.0 {
            (rates[0] / bare * 1000.0).round() / 1000.0
        } else {
            0.0
        },
    })
}

/// Steps SUMO `steps` times with every vehicle subscribed as the bridge does.
fn bare_sumo(sc: &Scenario, steps: u64, dir: &Path, sumo: Option<&Path>) -> Result<f64> {
    let bins = SumoBinaries::locate(sumo)?;
    let files = sc.write_sumo_files(dir, sc.run.seed, &bins.netconvert)?;
    let port = traci::free_port().context("no free port for SUMO")?;
    let (mut process, mut client) = SumoProcess::start(
        &bins.sumo,
        &["-c".to_owned(), files.config.display().to_string()],
        port,
        &dir.join("sumo.log"),
        Duration::from_secs(30),
    )?;
    client.subscribe_simulation(&[constants::sim_var::DEPARTED_IDS])?;
    let started = Instant::now();
    for _ in 0..steps.max(1) {
        let results = client.step_with(&[])?;
        for r in results {
            if r.response_id != constants::simulation::RESPONSE_SUBSCRIBE {
                continue;
            }
            if let Some(ids) = r.get(constants::sim_var::DEPARTED_IDS) {
                for id in ids.as_string_list()?.to_vec() {
                    client.subscribe_vehicle(&id, &VEHICLE_VARS)?;
                }
            }
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    let _ = client.close();
    let _ = process.wait_timeout(Duration::from_secs(5));
    Ok(steps.max(1) as f64 / elapsed.max(1e-9))
}
