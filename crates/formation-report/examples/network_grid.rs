//! The latency × loss grid of docs/realtime.md, with the delay margin refined
//! by bisection at every loss:
//!
//! ```sh
//! cargo run --release -p formation-report --example network_grid -- \
//!     scenarios/paper-example2.toml results/network RUNS \
//!     [--jitter S] [--control-period S] [--losses P,P,..] [--tol S]
//! ```
//!
//! Latencies 0, 1, 2, 5, 10, 20, 50 ms; losses 0, 1, 5, 20 % (or `--losses`);
//! RUNS seeds per cell (network seed = the scenario's seed + r);
//! `--control-period` replaces Δ (the horizon stays). Prints the wall time,
//! the table (Markdown) and the margins, refined to `--tol` (default 0.05 ms);
//! writes network.csv and network.png.

use formation_core::scenario::Scenario;
use formation_report::network_sweep::{refine_margin, DelayMargin};
use formation_report::{network_sweep, NetworkSweepOptions};
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [scenario, out, runs, rest @ ..] = args.as_slice() else {
        return Err(
            "usage: network_grid SCENARIO OUT_DIR RUNS [--jitter S] [--control-period S] [--losses P,..]".into()
        );
    };
    let text = std::fs::read_to_string(scenario)?;
    let mut scenario = Scenario::from_toml(&text, scenario)?;
    let latencies = vec![0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05];
    let mut losses = vec![0.0, 0.01, 0.05, 0.2];
    let mut opts = NetworkSweepOptions::new(latencies, Vec::new(), runs.parse()?, scenario.raw.seed);
    let mut tol = 5e-5;
    for pair in rest.chunks(2) {
        let [flag, value] = pair else { return Err(format!("{pair:?}: a flag needs a value").into()) };
        match flag.as_str() {
            "--jitter" => opts.jitter = value.parse()?,
            "--tol" => tol = value.parse()?,
            "--losses" => losses = value.split(',').map(str::parse).collect::<Result<_, _>>()?,
            "--control-period" => {
                let mut raw = scenario.raw.clone();
                raw.time.control_period = value.parse()?;
                scenario = Scenario::from_raw(raw, "control period override")?;
            }
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    opts.losses = losses;
    let start = Instant::now();
    let report = network_sweep(&scenario, &opts, &PathBuf::from(out), &|_, _| {})?;
    println!(
        "grid: {} cells x {} runs, horizon {} s, control period {} s, jitter {} s: {:.1} s wall on {} threads",
        report.cells.len(),
        opts.runs,
        scenario.horizon(),
        scenario.control_period(),
        opts.jitter,
        start.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    print!("{}", report.to_markdown());
    for &DelayMargin { loss, holds_up_to, fails_at } in &report.margins {
        if let (Some(lo), Some(hi)) = (holds_up_to, fails_at) {
            let start = Instant::now();
            let (lo, hi) = refine_margin(&scenario, &opts, loss, (lo, hi), tol)?;
            println!(
                "refined, loss {} %: every run holds at {:.3} ms, not at {:.3} ms ({:.1} s)",
                100.0 * loss,
                1e3 * lo,
                1e3 * hi,
                start.elapsed().as_secs_f64()
            );
        }
    }
    println!("-> {}, {}", report.csv.display(), report.png.display());
    Ok(())
}
