//! The engine on a `rows × cols` grid of double integrators, no output: the
//! workload of the `engine_step_agents` bench, as a plain program for
//! instruction counts (`valgrind --tool=callgrind
//! --toggle-collect='formation_core::engine::Engine::run*'`).
//!
//! `cargo run --release -p formation-core --example engine_grid -- 25 40 0.02 [threads]`

use formation_core::engine::{Engine, NullSink};
use formation_core::scenario::Scenario;
use formation_core::synthetic;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.to_string());
    let (Ok(rows), Ok(cols), Ok(horizon), Ok(threads)) = (
        arg(0, "25").parse::<usize>(),
        arg(1, "40").parse::<usize>(),
        arg(2, "0.02").parse::<f64>(),
        arg(3, "1").parse::<usize>(),
    ) else {
        eprintln!("usage: engine_grid [rows] [cols] [horizon_s] [threads]");
        std::process::exit(2);
    };
    let scenario = match Scenario::from_toml(&synthetic::grid(rows, cols, horizon), "engine_grid") {
        Ok(s) => s,
        Err(e) => {
            eprintln!("engine_grid: {e}");
            std::process::exit(2);
        }
    };
    let mut engine = Engine::with_threads(&scenario, threads).expect("engine builds");
    let start = std::time::Instant::now();
    engine.run(&mut NullSink, &mut |_, _| {}).expect("engine runs");
    let agent_steps = scenario.agent_count() as f64 * (scenario.steps + 1) as f64;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{} agents, {} steps: {:.3} s, {:.3} µs per agent-step",
        scenario.agent_count(),
        scenario.steps + 1,
        secs,
        secs * 1e6 / agent_steps
    );
}
