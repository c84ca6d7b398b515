//! Pure math of neuro-adaptive, distance-based formation control of nonlinear
//! multi-agent systems with state time-delay (Aryankia & Selmic, IEEE L-CSS 2020).
//!
//! No I/O, no clock reads, no networking: every function here is a function of
//! its arguments, so the in-process engine and the distributed runtime give the
//! same bytes.
#![warn(missing_docs)]

pub mod control_hook;
pub mod controller;
pub mod dde;
pub mod delay_robust;
pub mod dynamics;
pub mod engine;
pub mod events;
pub mod leader;
pub mod messages;
pub mod metrics;
pub mod network;
pub mod network_engine;
pub mod plant;
pub mod protocol;
pub mod rbf;
pub mod rigidity;
pub mod run_id;
pub mod scenario;
pub mod shapes;
pub mod synthetic;
