//! `formation plot`, `formation compare` and `formation sweep`: flags and glue
//! around `formation-report` (figures, method comparison and ablations,
//! robustness sweeps). The work is in the library; this file parses flags,
//! loads the scenario, draws the progress bar and prints a short report.

use crate::load;
use anyhow::Result;
use formation_report::compare::{METHOD1, METHOD2};
use formation_report::{Ablation, PlotOptions, SweepOptions, SweepRanges};
use std::path::PathBuf;

/// `formation plot <run-dir> [--compare <dir>]`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlotArgs {
    /// Run directory holding timeseries.csv (written by sim, launch or compare).
    pub run_dir: PathBuf,
    /// A second run directory whose ADE and sigma_min are Method 2's curves in fig4.png.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Figure width in pixels.
    #[arg(long, default_value_t = 1600)]
    pub width: u32,
    /// Figure height in pixels.
    #[arg(long, default_value_t = 1000)]
    pub height: u32,
    /// Most points drawn per curve (rows are decimated by min/max buckets, never interpolated).
    #[arg(long, default_value_t = 4000)]
    pub max_points: usize,
}

/// `formation compare <scenario.toml> --out <dir> [--ablate ...] [--horizon S]`.
#[derive(clap::Args, Debug, Clone)]
pub struct CompareArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    /// Output directory: comparison.csv, comparison.md and one run directory per row.
    #[arg(long)]
    pub out: PathBuf,
    /// Ablations of Method 1, comma-separated: no-nn, no-delay-comp, printed-sign, tanh[=EPS] (default EPS 0.01).
    #[arg(long, value_delimiter = ',')]
    pub ablate: Vec<Ablation>,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub horizon: Option<f64>,
    /// Do not draw fig2-4.png of Method 1 (with Method 2 in fig4.png).
    #[arg(long)]
    pub no_plot: bool,
}

/// `formation sweep <scenario.toml> --runs N --seed S [...]`.
#[derive(clap::Args, Debug, Clone)]
pub struct SweepArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    /// Number of runs.
    #[arg(long)]
    pub runs: usize,
    /// Seed of the sweep (default: the scenario's `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Worker threads (default: all cores); the results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Output directory: sweep.csv and sweep.png.
    #[arg(long, default_value = "sweep")]
    pub out: PathBuf,
    /// Offset of each initial position component, uniform in [-R, R] (m).
    #[arg(long, allow_negative_numbers = true, default_value_t = SweepRanges::default().pos_range)]
    pub pos_range: f64,
    /// Offset of each initial velocity component, uniform in [-R, R] (m/s).
    #[arg(long, allow_negative_numbers = true, default_value_t = SweepRanges::default().vel_range)]
    pub vel_range: f64,
    /// Delays tau_i uniform in [0, D] (s); default controller.tau_max.
    #[arg(long, allow_negative_numbers = true)]
    pub delay_max: Option<f64>,
    /// Model parameters scaled by 1 + uniform [-F, F] (0 <= F <= 1).
    #[arg(long, allow_negative_numbers = true, default_value_t = SweepRanges::default().param_range)]
    pub param_range: f64,
    /// Keep the scenario's delays instead of drawing them (not with --delay-max).
    #[arg(long)]
    pub keep_delays: bool,
    /// A run succeeds when all values are finite and its final ADE is at most this (m).
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.05)]
    pub success_ade: f64,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub horizon: Option<f64>,
}

/// `formation plot`.
pub fn plot(args: &PlotArgs) -> Result<()> {
    let opts = PlotOptions { width: args.width, height: args.height, max_points: args.max_points };
    let files = formation_report::plot_run_with(&args.run_dir, args.compare.as_deref(), &opts)?;
    if args.compare.is_none() {
        println!("plot: no --compare run given: fig4.png shows this run only");
    }
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

/// `formation compare`.
pub fn compare(args: &CompareArgs) -> Result<()> {
    let scenario = load(&args.scenario, args.horizon)?;
    println!(
        "compare: {} on {} ({} s): Method 1, Method 2{}{}",
        scenario.raw.name,
        args.scenario.display(),
        scenario.raw.time.horizon,
        if args.ablate.is_empty() { "" } else { ", ablations " },
        args.ablate.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
    );
    let table = formation_report::compare(&scenario, &args.out, &args.ablate)?;
    print!("{}", table.to_markdown());
    println!(
        "-> {}, {}",
        args.out.join(formation_report::compare::COMPARISON_MD).display(),
        args.out.join(formation_report::compare::COMPARISON_CSV).display()
    );
    if !args.no_plot {
        let m1 = args.out.join(METHOD1);
        for f in formation_report::plot_run(&m1, Some(&args.out.join(METHOD2)))? {
            println!("{}", f.display());
        }
    }
    Ok(())
}

/// `formation sweep`.
pub fn sweep(args: &SweepArgs) -> Result<()> {
    let scenario = load(&args.scenario, args.horizon)?;
    let opts = SweepOptions {
        runs: args.runs,
        seed: args.seed.unwrap_or(scenario.raw.seed),
        threads: args.threads,
        ranges: SweepRanges {
            pos_range: args.pos_range,
            vel_range: args.vel_range,
            delay_max: args.delay_max,
            param_range: args.param_range,
            keep_delays: args.keep_delays,
        },
        success_ade: args.success_ade,
    };
    let delay_max = opts.validate(&scenario)?;
    println!(
        "sweep: {} runs of {} ({} s), seed {}: p0 ± {} m, v0 ± {} m/s, {}, parameters ± {} %",
        opts.runs,
        scenario.raw.name,
        scenario.raw.time.horizon,
        opts.seed,
        args.pos_range,
        args.vel_range,
        if args.keep_delays { "the scenario's delays".to_string() } else { format!("tau_i in [0, {delay_max}] s") },
        100.0 * args.param_range
    );
    let bar = indicatif::ProgressBar::new(opts.runs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} runs (eta {eta})")
            .expect("static template"),
    );
    let report = formation_report::sweep(&scenario, &opts, &args.out, &|done, _| bar.set_position(done as u64));
    bar.finish_and_clear();
    let report = report?;
    let failed: Vec<String> = report.rows.iter().filter(|r| !r.success).map(|r| r.run.to_string()).collect();
    println!(
        "sweep: {} of {} runs succeeded ({:.1} %; final ADE <= {} m){}",
        report.successes(),
        report.rows.len(),
        100.0 * report.success_rate(),
        report.success_ade,
        if failed.is_empty() { String::new() } else { format!("; failed runs: {}", failed.join(" ")) }
    );
    println!("-> {}, {}", report.csv.display(), report.png.display());
    Ok(())
}
