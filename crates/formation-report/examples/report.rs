//! A minimal driver of the report crate, for use before the CLI is wired:
//!
//! ```sh
//! cargo run --release -p formation-report --example report -- plot RUN_DIR [COMPARE_DIR|-] [WIDTH HEIGHT [MAX_POINTS]]
//! cargo run --release -p formation-report --example report -- compare SCENARIO OUT [HORIZON]
//! cargo run --release -p formation-report --example report -- sweep SCENARIO OUT RUNS SEED [THREADS] [HORIZON]
//! ```

use formation_core::scenario::Scenario;
use formation_report::{Ablation, PlotOptions, SweepOptions};
use std::path::Path;

fn load(path: &str, horizon: Option<f64>) -> Result<Scenario, Box<dyn std::error::Error>> {
    let text = std::fs::read_to_string(path)?;
    let mut raw = Scenario::from_toml(&text, path)?.raw;
    if let Some(h) = horizon {
        raw.time.horizon = h;
    }
    Ok(Scenario::from_raw(raw, path)?)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |k: usize| args.get(k).map(String::as_str);
    match arg(0) {
        Some("plot") => {
            let dir = arg(1).ok_or("plot RUN_DIR")?;
            let cmp = arg(2).filter(|s| !s.is_empty() && *s != "-");
            let mut opts = PlotOptions::default();
            if let (Some(w), Some(h)) = (arg(3), arg(4)) {
                opts.width = w.parse()?;
                opts.height = h.parse()?;
            }
            if let Some(m) = arg(5) {
                opts.max_points = m.parse()?;
            }
            for f in formation_report::plot_run_with(Path::new(dir), cmp.map(Path::new), &opts)? {
                println!("{}", f.display());
            }
        }
        Some("compare") => {
            let s = load(arg(1).ok_or("compare SCENARIO OUT")?, arg(3).map(str::parse).transpose()?)?;
            let t = formation_report::compare(&s, Path::new(arg(2).ok_or("OUT")?), &Ablation::ALL)?;
            print!("{}", t.to_markdown());
        }
        Some("sweep") => {
            let s = load(arg(1).ok_or("sweep SCENARIO OUT RUNS SEED")?, arg(6).map(str::parse).transpose()?)?;
            let mut o = SweepOptions::new(arg(3).ok_or("RUNS")?.parse()?, arg(4).ok_or("SEED")?.parse()?);
            o.threads = arg(5).map(str::parse).transpose()?;
            // Ranges from the environment: SWEEP_POS, SWEEP_VEL, SWEEP_DELAY_MAX, SWEEP_PARAM, SWEEP_KEEP_DELAYS=1.
            let env = |k: &str| std::env::var(k).ok();
            if let Some(v) = env("SWEEP_POS") {
                o.ranges.pos_range = v.parse()?;
            }
            if let Some(v) = env("SWEEP_VEL") {
                o.ranges.vel_range = v.parse()?;
            }
            if let Some(v) = env("SWEEP_DELAY_MAX") {
                o.ranges.delay_max = Some(v.parse()?);
            }
            if let Some(v) = env("SWEEP_PARAM") {
                o.ranges.param_range = v.parse()?;
            }
            o.ranges.keep_delays = env("SWEEP_KEEP_DELAYS").is_some_and(|v| v == "1");
            let r = formation_report::sweep(&s, &o, Path::new(arg(2).ok_or("OUT")?), &|_, _| {})?;
            println!("{} of {} runs succeeded -> {}", r.successes(), r.rows.len(), r.csv.display());
        }
        _ => return Err("usage: report plot|compare|sweep ...".into()),
    }
    Ok(())
}
