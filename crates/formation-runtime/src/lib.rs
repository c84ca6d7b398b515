//! Zenoh runtime of the formation project: key space, wire codec and session
//! configuration for the plant, leader and agent processes.
#![warn(missing_docs)]

pub mod codec;
pub mod keys;
pub mod session;
pub mod node;
pub mod output;
pub mod launch;
pub mod inspect;
pub mod bench;
