//! The node transport of formation over Zenoh: every key expression
//! ([`keys`]), the wire codec ([`codec`]), session configuration
//! ([`session`]) and the plant, leader and agent processes ([`node`]) that
//! drive `formation-core`'s protocol machines on real links. The tools
//! around a run (launch, bench, record, replay, view, proxy, certificates)
//! are `formation-runtime`'s.
#![warn(missing_docs)]

pub mod codec;
pub mod keys;
pub mod lifecycle;
pub mod node;
/// Result files (re-exported from `formation-output`).
pub use formation_output as output;
pub mod session;
