//! Integration tests of the `formation` binary (one test binary, ripgrep style).
//!
//! They run the binary cargo built (`CARGO_BIN_EXE_formation`), each test in
//! its own temp dir, on its own loopback port and with its own run id, so they
//! run in parallel (cargo test threads or cargo-nextest processes).

#[macro_use]
mod support;

mod cli;
mod discovery;
mod distributed;
mod events;
mod foxglove;
mod gallery;
mod integrity;
mod namespaces;
mod python;
mod realtime;
mod record;
mod restart;
mod router;
mod secure;
mod setup;
mod view;
