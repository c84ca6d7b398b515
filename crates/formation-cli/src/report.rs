//! `formation plot`, `formation compare` and `formation sweep`: flags and glue
//! around `formation-report` (figures, method comparison and ablations,
//! robustness sweeps). The work is in the library; this file parses flags,
//! loads the scenario, draws the progress bar and prints a short report.

use crate::commands::load;
use anyhow::Result;
use formation_report::compare::{METHOD1, METHOD2};
use formation_report::network_sweep::DEFAULT_HOLD_ADE;
use formation_report::sweep::{DEFAULT_SUCCESS_ADE, DEFAULT_SUCCESS_SIGMA};
use formation_report::{NetworkSweepOptions, PlotOptions, SweepOptions, SweepRanges};
use std::io::Write;
use std::path::PathBuf;

/// `formation plot <run-dir> [--compare <dir>]`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlotArgs {
    /// Run directory holding timeseries.csv (written by sim, launch or compare), or an
    /// MCAP file of `sim`/`launch`/`plant --record` (its run directory is rebuilt first).
    pub run_dir: PathBuf,
    /// A second run directory (or `--record` MCAP file) whose ADE and sigma_min are Method 2's curves in fig4.png.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// With an MCAP file: the directory to rebuild timeseries.csv and summary.json into and
    /// draw the figures in (default: beside the file, `NAME-rebuilt` for `NAME.mcap`).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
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
    #[arg(short, long)]
    pub out: PathBuf,
    /// Ablations of Method 1, comma-separated: all (= no-nn,no-delay-comp,printed-sign,tanh), no-nn,
    /// no-delay-comp, printed-sign, tanh[=EPS] (default EPS 0.01); each at most once.
    #[arg(long, value_delimiter = ',')]
    pub ablate: Vec<String>,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub horizon: Option<f64>,
    /// Do not draw fig2-4.png of Method 1 (with Method 2 in fig4.png).
    #[arg(long)]
    pub no_plot: bool,
    #[command(flatten)]
    pub set: crate::args::SetArgs,
}

/// `formation sweep <scenario.toml> --runs N --seed S [...]`.
#[derive(clap::Args, Debug, Clone)]
pub struct SweepArgs {
    /// Scenario file (TOML).
    pub scenario: PathBuf,
    #[command(flatten)]
    pub set: crate::args::SetArgs,
    /// Number of runs.
    #[arg(long, allow_negative_numbers = true)]
    pub runs: usize,
    /// Seed of the sweep (default: the scenario's `seed`).
    #[arg(long, allow_negative_numbers = true)]
    pub seed: Option<u64>,
    /// Worker threads (default: all cores); the results do not depend on it.
    #[arg(long, allow_negative_numbers = true)]
    pub threads: Option<usize>,
    /// Output directory: sweep.csv and sweep.png.
    #[arg(short, long, default_value = "sweep")]
    pub out: PathBuf,
    /// Offset of each initial position component, uniform in [-R, R] (m; default 0.2).
    #[arg(long, allow_negative_numbers = true)]
    pub pos_range: Option<f64>,
    /// Offset of each initial velocity component, uniform in [-R, R] (m/s; default 0.2).
    #[arg(long, allow_negative_numbers = true)]
    pub vel_range: Option<f64>,
    /// Delays tau_i uniform in [0, D] (s); default controller.tau_max.
    #[arg(long, allow_negative_numbers = true)]
    pub delay_max: Option<f64>,
    /// Model parameters scaled by 1 + uniform [-F, F] (0 <= F <= 1; default 0.1).
    #[arg(long, allow_negative_numbers = true)]
    pub param_range: Option<f64>,
    /// Keep the scenario's delays instead of drawing them (not with --delay-max).
    #[arg(long)]
    pub keep_delays: bool,
    /// A run succeeds when all values are finite, it runs to the horizon, its final ADE is at most
    /// this (m; default 0.05) and its final |sigma_min - sigma*| is at most --success-sigma.
    #[arg(long, allow_negative_numbers = true)]
    pub success_ade: Option<f64>,
    /// Largest final |sigma_min - sigma*| of a successful run, so a run ending in the flipped realization
    /// (small ADE, sigma_min near 1, two agents nearly colliding) fails; `inf` turns the check off;
    /// not checked without sigma* or with output.sigma_min = false (default 0.1).
    #[arg(long, allow_negative_numbers = true)]
    pub success_sigma: Option<f64>,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub horizon: Option<f64>,
    /// Network grid instead of the robustness sweep: link latencies in SECONDS, comma-separated
    /// (0,0.001,0.005 = 0, 1 and 5 ms), on every link of the in-process network model; the grid is
    /// --latency x --loss (a missing axis is 0), --runs seeds per cell; writes network.csv and
    /// network.png. The robustness sweep's perturbation and success flags do not apply.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub latency: Vec<f64>,
    /// Network grid: loss probabilities in [0, 1), comma-separated (0,0.01,0.05 = 0, 1 and 5 %).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub loss: Vec<f64>,
    /// Network grid: jitter bound of every link in seconds (each message takes latency + jitter * U[0, 1));
    /// default 0.
    #[arg(long, allow_negative_numbers = true)]
    pub jitter: Option<f64>,
    /// Network grid: a run holds when it is finite to the horizon and its max ADE after the transient
    /// is at most this (m; default 0.1).
    #[arg(long, allow_negative_numbers = true)]
    pub hold_ade: Option<f64>,
    /// The robustness sweep at each value of one numeric scenario key, a dotted path as for --set:
    /// `--param controller.k_c=10,30,100`; --runs runs per value, each value's runs drawing the same
    /// perturbations; sweep.csv gets a first column named by the key, sweep.png shows final ADE and
    /// success rate against the value.
    #[arg(long, value_name = "KEY=V1,V2,...", allow_negative_numbers = true)]
    pub param: Option<String>,
}

/// `formation plot`.
pub fn plot(args: &PlotArgs) -> Result<()> {
    let opts = PlotOptions { width: args.width, height: args.height, max_points: args.max_points };
    let run_dir = run_dir_of(&args.run_dir, args.out.as_deref())?;
    let compare = args.compare.as_deref().map(|c| run_dir_of(c, None)).transpose()?;
    let files = formation_report::plot_run_with(&run_dir, compare.as_deref(), &opts)?;
    if args.compare.is_none() {
        println!("plot: no --compare run given: fig4.png shows this run only");
    }
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

/// The run directory `path`, or, when `path` is a file (an MCAP recording
/// of `sim`, `launch` or `plant --record`), the directory rebuilt from it:
/// `out`, else `NAME-rebuilt` beside `NAME.mcap`.
fn run_dir_of(path: &std::path::Path, out: Option<&std::path::Path>) -> Result<PathBuf> {
    if !path.is_file() {
        anyhow::ensure!(out.is_none(), "--out: only for an MCAP file ({} is not a file)", path.display());
        return Ok(path.to_path_buf());
    }
    // Not the recording run's own directory: its summary.json has more than a rebuild can know.
    let dir = match out {
        Some(d) => d.to_path_buf(),
        None => {
            let stem = path.file_stem().map_or_else(|| "recording".into(), |s| s.to_string_lossy().into_owned());
            path.with_file_name(format!("{stem}-rebuilt"))
        }
    };
    let summary = formation_runtime::output::rebuild_from_mcap(path, &dir)?;
    println!("plot: rebuilt {} steps of {} into {}", summary.steps, path.display(), dir.display());
    Ok(dir)
}

/// `formation compare`.
pub fn compare(args: &CompareArgs) -> Result<()> {
    compare_to(args, &mut std::io::stdout().lock())
}

/// `formation compare`, printing to `out`. Every option is checked (ablations
/// parsed, none twice, every variant's scenario valid) before anything is
/// printed or written.
fn compare_to(args: &CompareArgs, out: &mut dyn Write) -> Result<()> {
    let ablations = formation_report::compare::parse_ablations(&args.ablate)?;
    let scenario = load(&args.scenario, args.horizon, &args.set.set)?;
    formation_report::compare::check(&scenario, &ablations)?;
    writeln!(
        out,
        "compare: {} on {} ({} s): Method 1, Method 2{}{}",
        scenario.raw.name,
        args.scenario.display(),
        scenario.horizon(),
        if ablations.is_empty() { "" } else { ", ablations " },
        ablations.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
    )?;
    let table = formation_report::compare(&scenario, &args.out, &ablations)?;
    write!(out, "{}", table.to_markdown())?;
    writeln!(
        out,
        "-> {}, {}",
        args.out.join(formation_report::compare::COMPARISON_MD).display(),
        args.out.join(formation_report::compare::COMPARISON_CSV).display()
    )?;
    if !args.no_plot {
        let m1 = args.out.join(METHOD1);
        for f in formation_report::plot_run(&m1, Some(&args.out.join(METHOD2)))? {
            writeln!(out, "{}", f.display())?;
        }
    }
    Ok(())
}

/// `formation sweep`.
pub fn sweep(args: &SweepArgs) -> Result<()> {
    if !args.latency.is_empty() || !args.loss.is_empty() {
        if let Some(p) = &args.param {
            anyhow::bail!(
                "--param {p}: --param runs the robustness sweep at each value, not the network grid \
                 (--latency, --loss); sweep a key of the grid with one `sweep --latency … --set KEY=V` per value"
            );
        }
        return sweep_network(args);
    }
    let grid_only =
        crate::args::first_given(&[("--jitter", args.jitter.is_some()), ("--hold-ade", args.hold_ade.is_some())]);
    if let Some(flag) = grid_only {
        anyhow::bail!("{flag} belongs to the network grid (give --latency or --loss), not to the robustness sweep");
    }
    let axis = args.param.as_deref().map(formation_report::ParamAxis::parse).transpose()?;
    let scenario = load(&args.scenario, args.horizon, &args.set.set)?;
    let defaults = SweepRanges::default();
    let opts = SweepOptions {
        runs: args.runs,
        seed: args.seed.unwrap_or(scenario.raw.seed),
        threads: args.threads,
        ranges: SweepRanges {
            pos_range: args.pos_range.unwrap_or(defaults.pos_range),
            vel_range: args.vel_range.unwrap_or(defaults.vel_range),
            delay_max: args.delay_max,
            param_range: args.param_range.unwrap_or(defaults.param_range),
            keep_delays: args.keep_delays,
        },
        success_ade: args.success_ade.unwrap_or(DEFAULT_SUCCESS_ADE),
        success_sigma: args.success_sigma.unwrap_or(DEFAULT_SUCCESS_SIGMA),
    };
    if let Some(axis) = axis {
        return sweep_param(args, &axis, &opts);
    }
    let delay_max = opts.validate(&scenario)?;
    println!(
        "sweep: {} runs of {} ({} s), seed {}: p0 ± {} m, v0 ± {} m/s, {}, parameters ± {} %",
        opts.runs,
        scenario.raw.name,
        scenario.horizon(),
        opts.seed,
        opts.ranges.pos_range,
        opts.ranges.vel_range,
        if args.keep_delays { "the scenario's delays".to_string() } else { format!("tau_i in [0, {delay_max}] s") },
        100.0 * opts.ranges.param_range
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
        "sweep: {} of {} runs succeeded ({:.1} %; {}){}",
        report.successes(),
        report.rows.len(),
        100.0 * report.success_rate(),
        report.criterion(),
        if failed.is_empty() { String::new() } else { format!("; failed runs: {}", failed.join(" ")) }
    );
    println!("-> {}, {}", report.csv.display(), report.png.display());
    Ok(())
}

/// `formation sweep --param KEY=V1,V2,...`: the robustness sweep of `opts`
/// at each value, every value's scenario loaded as with `--set KEY=V`.
fn sweep_param(args: &SweepArgs, axis: &formation_report::ParamAxis, opts: &SweepOptions) -> Result<()> {
    use anyhow::Context;
    axis.check(opts)?;
    let scenarios = (0..axis.values.len())
        .map(|i| {
            let mut set = args.set.set.clone();
            set.push(axis.setting(i));
            load(&args.scenario, args.horizon, &set).with_context(|| format!("--param {}", axis.setting(i)))
        })
        .collect::<Result<Vec<_>>>()?;
    let values: Vec<&str> = axis.values.iter().map(|v| v.0.as_str()).collect();
    println!(
        "sweep: {} = {} on {} ({} s), {} runs per value, seed {}: p0 ± {} m, v0 ± {} m/s, {}, parameters ± {} %",
        axis.key,
        values.join(", "),
        scenarios[0].raw.name,
        scenarios[0].horizon(),
        opts.runs,
        opts.seed,
        opts.ranges.pos_range,
        opts.ranges.vel_range,
        if opts.ranges.keep_delays {
            "the scenario's delays".to_string()
        } else {
            format!("tau_i in [0, {}] s", opts.ranges.delay_max.map_or_else(|| "tau_max".into(), |d| d.to_string()))
        },
        100.0 * opts.ranges.param_range
    );
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} runs (eta {eta})")
            .expect("static template"),
    );
    let report = formation_report::param_sweep(axis, &scenarios, opts, &args.out, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    let report = report?;
    for (i, (text, _)) in axis.values.iter().enumerate() {
        let rows = &report.rows[i];
        let mut ade: Vec<f64> =
            rows.iter().filter_map(|r| r.summary.as_ref().map(|s| s.final_ade)).filter(|a| a.is_finite()).collect();
        ade.sort_by(f64::total_cmp);
        let median = ade.get(ade.len() / 2).map_or_else(|| "n/a".to_string(), |m| format!("{m:.3e}"));
        println!(
            "sweep: {} = {text}: {} of {} runs succeeded, median final ADE {median} m",
            axis.key,
            report.successes(i),
            rows.len()
        );
    }
    println!("({})", report.criterion());
    println!("-> {}, {}", report.csv.display(), report.png.display());
    Ok(())
}

/// `formation sweep --latency L1,L2,... --loss P1,P2,...`: the network grid.
fn sweep_network(args: &SweepArgs) -> Result<()> {
    let robustness_only = crate::args::first_given(&[
        ("--keep-delays", args.keep_delays),
        ("--delay-max", args.delay_max.is_some()),
        ("--pos-range", args.pos_range.is_some()),
        ("--vel-range", args.vel_range.is_some()),
        ("--param-range", args.param_range.is_some()),
        ("--success-ade", args.success_ade.is_some()),
        ("--success-sigma", args.success_sigma.is_some()),
    ]);
    if let Some(flag) = robustness_only {
        anyhow::bail!("{flag} belongs to the robustness sweep, not to the network grid (--latency, --loss)");
    }
    let scenario = load(&args.scenario, args.horizon, &args.set.set)?;
    let or_zero = |v: &[f64]| if v.is_empty() { vec![0.0] } else { v.to_vec() };
    let opts = NetworkSweepOptions {
        latencies: or_zero(&args.latency),
        losses: or_zero(&args.loss),
        jitter: args.jitter.unwrap_or(0.0),
        runs: args.runs,
        seed: args.seed.unwrap_or(scenario.raw.seed),
        threads: args.threads,
        hold_ade: args.hold_ade.unwrap_or(DEFAULT_HOLD_ADE),
    };
    opts.validate(&scenario)?;
    println!(
        "sweep: network grid of {} ({} s): latency {:?} s x loss {:?}, jitter {} s, {} runs per cell (network seed {} + run)",
        scenario.raw.name,
        scenario.horizon(),
        opts.latencies,
        opts.losses,
        opts.jitter,
        opts.runs,
        opts.seed
    );
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} runs (eta {eta})")
            .expect("static template"),
    );
    let report = formation_report::network_sweep(&scenario, &opts, &args.out, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    let report = report?;
    print!("{}", report.to_markdown());
    println!("({})", report.criterion());
    println!("-> {}, {}", report.csv.display(), report.png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use formation_report::Ablation;

    #[derive(clap::Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        compare: CompareArgs,
    }

    const PAPER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/paper-example2.toml");

    fn args(extra: &[&str]) -> CompareArgs {
        let out = std::env::temp_dir().join("formation-report-rs-never-written");
        let mut argv = vec!["compare", PAPER, "--out", out.to_str().unwrap()];
        argv.extend(extra);
        Cli::try_parse_from(argv).unwrap().compare
    }

    #[test]
    fn ablate_all_means_every_ablation() {
        let a = args(&["--ablate", "all"]);
        assert_eq!(formation_report::compare::parse_ablations(&a.ablate).unwrap(), Ablation::ALL);
        let a = args(&["--ablate", "all,tanh=0.05"]);
        let parsed = formation_report::compare::parse_ablations(&a.ablate).unwrap();
        assert_eq!(parsed.len(), 5);
        assert_eq!(parsed[4], Ablation::Tanh { eps: 0.05 });
    }

    #[test]
    fn compare_checks_its_options_before_printing_anything() {
        for bad in ["no-nn,no-nn", "all,printed-sign", "bogus"] {
            let a = args(&["--ablate", bad]);
            let mut out = Vec::new();
            let e = compare_to(&a, &mut out).unwrap_err().to_string();
            assert!(e.contains("--ablate"), "{bad}: {e}");
            assert!(out.is_empty(), "{bad}: printed {:?} before the error", String::from_utf8_lossy(&out));
            assert!(!a.out.exists(), "{bad}: {} was created", a.out.display());
        }
    }
}
