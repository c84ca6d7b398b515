//! The tools around a formation run over Zenoh: `launch` (its rules, and
//! every process of a run as children), the benchmarks, the connection
//! settings of a run's processes (`net`), `record`/`replay`, the live view,
//! the delay proxy, the inspection tools and the secure deployment's
//! certificates and access rules. The node transport they use is
//! `formation-node`'s, re-exported here under its own names.
#![warn(missing_docs)]

pub mod bench;
pub mod discovery;
pub mod foxglove;
pub use formation_node::{codec, keys, node, session};
pub mod inspect;
pub mod launch;
pub mod net;
pub mod proxy;
pub mod record;
/// Result files (re-exported from `formation-output`).
pub use formation_output as output;
pub mod secure;
pub mod view;
