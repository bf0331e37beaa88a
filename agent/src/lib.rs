//! One connected autonomous vehicle of the convoy, as its own process: it hears its
//! neighbours' beacons over Zenoh, finds its six neighbours, decides on decision steps
//! with its own backend, plans with the distributed graph control law every step, and
//! publishes its motion command to the bridge.
//!
//! # Layout
//!
//! - [`params`]: every tunable, with the paper's values as the default.
//! - [`gate`]: only the beacons the radio delivered reach the peer table.
//! - [`peers`]: the latest beacon of every other CAV; dead reckoning between beacons.
//! - [`neighbours`]: the six-slot neighbour finder (the locally dynamic graph).
//! - [`planner`]: the graph control law, speed coordination and lateral rules.
//! - [`decoder`]: actions into target lane and target speed.
//! - [`policy`]: the decision-backend seam, the `rules` and `adversary` backends, the
//!   action shield.
//! - [`reasoning`]: scene descriptions, prompts, answers, and the language-model backends.
//! - [`brain`]: the pure per-step core tying the above together.
//! - [`memory`]: few-shot examples from the shared memory, zero-shot when it is away.
//! - [`bus`]: the agent's Zenoh adapter (the only I/O).
//! - [`node`]: the step loop gluing bus and brain.
//! - [`realtime`]: `--realtime`: the backend on its own thread, answers applied late.
//! - [`cli`]: the backend built from the reasoning flags (`convoy-config`).
//! - [`bench`]: `convoy-agent bench-llm`, the local model's decision latency.

pub mod bench;
pub mod brain;
pub mod bus;
pub mod cli;
pub mod decoder;
pub mod gate;
pub mod memory;
pub mod neighbours;
pub mod node;
pub mod params;
pub mod peers;
pub mod planner;
pub mod policy;
pub mod realtime;
pub mod reasoning;

pub use node::{run, AgentConfig, AgentError, BeaconFrom, Exit, MemorySettings, PromptLogging};
