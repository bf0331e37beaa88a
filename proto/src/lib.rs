//! Everything that crosses a process boundary in convoy: the messages of the step
//! protocol, validated ids, and the Zenoh key expressions they travel on.
//!
//! Messages are encoded with postcard inside a [`Frame`] that carries
//! [`PROTOCOL_VERSION`]; [`decode`] rejects other versions and trailing bytes. Field and
//! variant order are part of the protocol: changes append, and bump the version.
//!
//! # Layout
//!
//! - [`ids`]: `VehicleId` and `RunId`, validated newtypes, ordered the way people read them.
//! - [`msg`]: the messages: perception, beacon, command, step report, control.
//! - [`reasoning`]: chat messages, the structured scene description, decision sources.
//! - [`memory`]: the shared memory's experiences and their provenance.
//! - [`keys`]: one function per key expression, naming its payload and publisher.
//! - [`codec`]: `encode` / `decode` and the protocol version.

pub mod codec;
pub mod ids;
pub mod keys;
pub mod memory;
pub mod msg;
pub mod reasoning;

pub use codec::{caps, decode, decode_within, encode, DecodeError, Frame, PROTOCOL_VERSION};
pub use ids::{IdError, RunId, VehicleId};
pub use memory::*;
pub use msg::*;
pub use reasoning::*;
