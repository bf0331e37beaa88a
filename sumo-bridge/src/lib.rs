//! The SUMO bridge: owns the real SUMO, speaks TraCI with our own client, plays the
//! radio channel, and runs the lockstep step protocol of SPEC section 3 as the one
//! referee.
//!
//! # Layout
//!
//! - [`traci`]: our TraCI client: codec, typed values, the client, starting SUMO.
//! - [`generate`]: the SUMO network, routes and config generated from a scenario
//!   (`convoy-scenario` holds the scenario's schema and validation).
//! - [`locate`]: finding SUMO's binaries.
//! - [`world`]: the vehicles SUMO reports, and what each CAV perceives.
//! - [`claims`]: which agent replica holds which CAV id.
//! - [`channel`]: the radio channel: which V2V links exist at a step.
//! - [`referee`]: the box collision test.
//! - [`tasks`]: the episode's assignments by step, and the tasks' success criteria.
//! - [`bus`]: the bridge's Zenoh adapter.
//! - [`liveness`]: which agents the step waits for.
//! - [`lockstep`]: the step loop.
//! - [`rng`]: a small seeded generator.

pub mod bus;
pub mod channel;
pub mod claims;
pub mod generate;
pub mod liveness;
pub mod locate;
pub mod lockstep;
pub mod referee;
pub mod rng;
pub mod tasks;
pub mod traci;
pub mod world;

pub use lockstep::{run, BridgeConfig, BridgeError};
