//! Zenoh runtime of the formation project: key space, wire codec and session
//! configuration for the plant, leader and agent processes.
#![warn(missing_docs)]

pub mod bench;
pub mod codec;
pub mod inspect;
pub mod keys;
pub mod launch;
pub mod node;
pub mod proxy;
pub mod record;
/// Result files (re-exported from `formation-output`).
pub use formation_output as output;
pub mod secure;
pub mod session;
pub mod view;
