//! The engine on a `rows × cols` grid of double integrators, no output: the
//! workload of the `engine_step_agents` and `engine_threads` benches as a
//! plain program, for instruction counts (`valgrind --tool=callgrind
//! --toggle-collect='formation_core::engine::Engine::step*'`) and profiles.
//! Prints the time per agent-step of each of `repeats` runs, and of its
//! median step after the first five (the engine is built before each run,
//! untimed; the scenario is validated once).
//!
//! With `copies` C > 1 it instead runs C independent one-thread engines of
//! the grid at once, each on its own thread: parallel work of the same
//! kind with nothing shared, what `threads` = C could give at most (the
//! `engine_threads/…/copies/2` bench). It prints only the whole runs' time
//! then (no warm median): compare it with whole runs.
//!
//! `cargo run --release -p formation-core --example engine_grid -- [rows] [cols] [horizon_s] [threads] [repeats] [copies]`
//! (defaults: 25 40 0.02 1 1 1).

use formation_core::engine::{Engine, NullSink};
use formation_core::scenario::Scenario;
use formation_core::synthetic;
use std::process::ExitCode;

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("engine_grid: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: engine_grid [rows] [cols] [horizon_s] [threads] [repeats] [copies]";
    let arg = |i: usize, default: &str| args.get(i).map_or(default, String::as_str).to_string();
    let rows: usize = arg(0, "25").parse().map_err(|_| usage)?;
    let cols: usize = arg(1, "40").parse().map_err(|_| usage)?;
    let horizon: f64 = arg(2, "0.02").parse().map_err(|_| usage)?;
    let threads: usize = arg(3, "1").parse().map_err(|_| usage)?;
    let repeats: usize = arg(4, "1").parse().map_err(|_| usage)?;
    let copies: usize = arg(5, "1").parse().map_err(|_| usage)?;
    let scenario =
        Scenario::from_toml(&synthetic::grid(rows, cols, horizon), "engine_grid").map_err(|e| e.to_string())?;
    let agent_steps = scenario.agent_count() as f64 * (scenario.steps + 1) as f64;
    if copies > 1 {
        if threads != 1 {
            return Err("copies > 1 runs one-thread engines: threads must be 1".into());
        }
        for _ in 0..repeats {
            let mut engines: Vec<Engine> =
                (0..copies).map(|_| Engine::new(&scenario)).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
            let start = std::time::Instant::now();
            std::thread::scope(|s| {
                let runs: Vec<_> =
                    engines.iter_mut().map(|e| s.spawn(move || e.run(&mut NullSink, &mut |_, _| {}))).collect();
                runs.into_iter()
                    .try_for_each(|r| r.join().expect("an engine thread panicked").map_err(|e| e.to_string()))
            })?;
            let secs = start.elapsed().as_secs_f64();
            println!(
                "{copies} copies of {} agents at once, {} steps: {secs:.3} s, {:.3} us per agent-step of all copies",
                scenario.agent_count(),
                scenario.steps + 1,
                secs * 1e6 / (agent_steps * copies as f64),
            );
        }
        return Ok(());
    }
    for _ in 0..repeats {
        let mut engine = Engine::with_threads(&scenario, threads).map_err(|e| e.to_string())?;
        let start = std::time::Instant::now();
        let mut steps = Vec::new();
        loop {
            let at = std::time::Instant::now();
            let more = engine.step(&mut NullSink).map_err(|e| e.to_string())?;
            steps.push(at.elapsed().as_secs_f64());
            if !more {
                break;
            }
        }
        let secs = start.elapsed().as_secs_f64();
        // The median step after the first five (caches and pages warm).
        let mut warm = steps.get(5..).unwrap_or_default().to_vec();
        warm.sort_by(f64::total_cmp);
        let median = warm.get(warm.len() / 2).copied().unwrap_or(f64::NAN);
        println!(
            "{} agents, {} steps, {threads} thread(s): {secs:.3} s, {:.3} us per agent-step, median warm step {:.3} us per agent-step",
            scenario.agent_count(),
            scenario.steps + 1,
            secs * 1e6 / agent_steps,
            median * 1e6 / scenario.agent_count() as f64
        );
    }
    Ok(())
}
