//! The `convoy` command: loads a scenario, launches the local fleet (the bridge and one
//! agent process per CAV) on a loopback Zenoh bus — or a docker compose fleet, a
//! container per CAV — runs episodes, records every step and decision, and writes the
//! results; also the benchmarks and the fleet's Zenoh router.
//!
//! # Layout
//!
//! - [`cli`]: the flags of an episode and their resolution into its options.
//! - [`episode`]: one episode over a fleet of processes, to its verdict.
//! - [`fleet`]: child processes, their logs, their orderly shutdown.
//! - [`compose`]: `convoy fleet up|down`: an episode as a docker compose fleet.
//! - [`router`]: `convoy router`, a Zenoh router session.
//! - [`results`]: `steps.csv`, `decisions.jsonl`, `summary.json`.
//! - [`memory`]: the memory flags, the write-back policy, `convoy memory seed`.
//! - [`plots`]: the plots of a run and of an evaluation (PNG and SVG).
//! - [`animation`]: the road from above, `plots/road.gif` and its stills.
//! - [`grid`]: the channel grid of an evaluation (`--loss 0,0.1,0.3`).
//! - [`eval`]: `convoy eval`: many episodes in parallel, the table, the distributions.
//! - [`status`]: the live status line of a run and of an evaluation.
//! - [`bench`]: `convoy bench loop`.
//! - [`calibrate`]: `convoy calibrate`: the local model's calibration, fitted on decision logs.

pub mod animation;
pub mod bench;
pub mod calibrate;
pub mod cli;
pub mod compose;
pub mod episode;
pub mod eval;
pub mod fleet;
pub mod grid;
pub mod memory;
pub mod plots;
pub mod results;
pub mod router;
pub mod status;

use convoy_proto::RunId;

/// A fresh run id: unique per process and call, valid in key expressions.
pub fn new_run_id() -> RunId {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("r{}x{nanos:x}x{n}", std::process::id())
        .parse()
        .unwrap_or_else(|_| RunId::default_run())
}
