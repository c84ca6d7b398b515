//! Your own control law in a live run, in Rust: this process joins a
//! lockstep run as one agent, exactly as `formation agent` does (the
//! configuration from the plant, the startup barrier, the wire), and every
//! control it sends goes through a [`ControlHook`] first: here the paper's
//! u_i plus damping of the velocity relative to the target's, −k (v_i − v_r).
//!
//! ```sh
//! F=target/release/formation; E=tcp/127.0.0.1:7447
//! $F plant scenarios/paper-example2.toml --out results/ --endpoint $E &
//! $F leader --run paper-example2 --endpoint $E &
//! for i in 1 3 4; do $F agent --id $i --run paper-example2 --endpoint $E & done
//! cargo run --release -p formation-node --example own_controller -- paper-example2 2 $E 0.5
//! ```
//!
//! A hook that leaves `u` alone gives the run `formation sim` gives, byte
//! for byte; the Python package's `formation.run_agent` is this with a
//! Python callable as the hook.

use formation_core::control_hook::{ControlHook, ControlInputs};
use formation_core::messages::Clock;
use formation_core::run_id::RunId;
use formation_node::node::{self, NodeOptions, RestartOptions, SetupSource};
use formation_node::session::ZenohOptions;
use std::time::Duration;

/// The law added to the paper's: −k (v_i − v_r).
#[derive(Debug)]
struct Damping {
    k: f64,
}

impl ControlHook for Damping {
    fn control(&mut self, inputs: &ControlInputs<'_>, u: &mut [f64]) -> Result<(), String> {
        for ((u, v), v_r) in u.iter_mut().zip(&inputs.own.v).zip(&inputs.broadcast.v_r) {
            *u -= self.k * (v - v_r);
        }
        Ok(())
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run, id, endpoint, k] = args.as_slice() else {
        eprintln!("usage: own_controller RUN AGENT_ID ENDPOINT K   (e.g. paper-example2 2 tcp/127.0.0.1:7447 0.5)");
        std::process::exit(2);
    };
    let parsed = (RunId::new(run.clone()), id.parse::<u32>(), k.parse::<f64>());
    let (Ok(run), Ok(id), Ok(k)) = parsed else {
        eprintln!("own_controller: RUN must be a run id, AGENT_ID a positive integer, K a number");
        std::process::exit(2);
    };
    let opts = NodeOptions {
        // A peer that connects to the plant's endpoint (and listens, for gossip).
        zenoh: ZenohOptions::peer(vec!["tcp/127.0.0.1:0".into()], vec![endpoint.clone()]),
        run,
        startup_timeout: Duration::from_secs(30),
        step_timeout: Duration::from_secs(10),
        restart: RestartOptions::default(),
        clock: Clock::Lockstep,
        overrun_limit: 0.01,
        tick: Default::default(),
    };
    match node::run_agent_with(id, &SetupSource::Plant, &opts, Box::new(Damping { k })) {
        Ok(drops) => println!("agent {id}: done, {} messages dropped", drops.total()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
