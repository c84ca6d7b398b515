//! The experiment the paper leaves open: the formation over a network with
//! latency and loss between plant, leader and agents. Runs the core's
//! asynchronous engine ([`formation_core::network`]) over a latency × loss
//! grid, R seeds per cell, on all cores; writes `network.csv` and
//! `network.png`, and finds the delay margin.
//!
//! Every run of cell (L, p) replaces the scenario's `[network]` (if any) by
//! `latency = L`, `loss = p`, `jitter = J` on every link with no per-link
//! override, and `seed = S + r` for run r = 0..R−1 (the same seeds in every
//! cell: common random numbers, so cells differ by L and p, not by draws).
//! With J = 0 and p = 0 the R runs are the same run.
//!
//! A run is **bounded** when it reaches the horizon with every value finite,
//! and **holds** when it is bounded and its largest ADE after the transient
//! (`output.transient`) is at most `hold_ade` (default 0.1 m). The **delay
//! margin** at loss p lies between the largest latency below which every run
//! of every cell held and the first latency at which one did not.
//!
//! The files are a function of the scenario and the options alone: runs are
//! collected in grid order, whatever the thread count.

use crate::error::{invalid, io, ReportError, Result};
use crate::plot::{plot_network, NetworkPoint, PlotOptions};
use crate::sweep::on_threads;
use formation_core::delay_robust::RobustDesign;
use formation_core::metrics::Summary;
use formation_core::network::{AsyncEngine, NetworkStats};
use formation_core::scenario::{RawNetwork, Scenario};
use formation_output::RunRecorder;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// File name of the per-cell table.
pub const NETWORK_CSV: &str = "network.csv";
/// File name of the figure.
pub const NETWORK_PNG: &str = "network.png";
/// The paper's law's cells when the scenario runs the delay-robust variant.
pub const NETWORK_PAPER_CSV: &str = "network-paper.csv";
/// Default `hold_ade` (m): a run holds when its max ADE after the transient is at most this.
pub const DEFAULT_HOLD_ADE: f64 = 0.1;

/// The columns of `network.csv`, in order.
pub const NETWORK_COLUMNS: [&str; 23] = [
    "latency_s",
    "loss",
    "jitter_s",
    "runs",
    "bounded",
    "bounded_fraction",
    "held",
    "held_fraction",
    "mean_ade",
    "mean_ade_min",
    "mean_ade_max",
    "max_ade",
    "max_sigma_error",
    "max_e_r",
    "control_energy",
    "peak_u",
    "own_age_s",
    "neighbor_age_s",
    "broadcast_age_s",
    "control_age_s",
    "idle_fraction",
    "lost_fraction",
    "unbounded_t_mean",
];

/// Options of [`network_sweep`].
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkSweepOptions {
    /// `--latency`: link latencies, s (sorted, duplicates dropped).
    pub latencies: Vec<f64>,
    /// `--loss`: loss probabilities in [0, 1) (sorted, duplicates dropped).
    pub losses: Vec<f64>,
    /// `--jitter`: jitter bound of every link, s.
    pub jitter: f64,
    /// `--runs` R ≥ 1: seeds per cell.
    pub runs: usize,
    /// `--seed` S: run r uses network seed S + r.
    pub seed: u64,
    /// `--threads`; `None` = all cores. Does not change the results.
    pub threads: Option<usize>,
    /// A run holds when its max ADE after the transient is at most this (m).
    pub hold_ade: f64,
}

impl NetworkSweepOptions {
    /// No jitter, all cores, [`DEFAULT_HOLD_ADE`].
    pub fn new(latencies: Vec<f64>, losses: Vec<f64>, runs: usize, seed: u64) -> Self {
        Self { latencies, losses, jitter: 0.0, runs, seed, threads: None, hold_ade: DEFAULT_HOLD_ADE }
    }

    /// Checks every option against the scenario.
    pub fn validate(&self, scenario: &Scenario) -> Result<()> {
        if self.latencies.is_empty() {
            return Err(invalid("--latency", "(none)", "give at least one latency"));
        }
        if self.losses.is_empty() {
            return Err(invalid("--loss", "(none)", "give at least one loss probability"));
        }
        for &l in &self.latencies {
            if !(l.is_finite() && l >= 0.0) {
                return Err(invalid("--latency", l, "must be a finite, non-negative number of seconds (0.005 = 5 ms)"));
            }
        }
        for &p in &self.losses {
            if !(p.is_finite() && (0.0..1.0).contains(&p)) {
                return Err(invalid("--loss", p, "must be a probability in [0, 1) (0.05 = 5 %)"));
            }
        }
        if !(self.jitter.is_finite() && self.jitter >= 0.0) {
            return Err(invalid("--jitter", self.jitter, "must be a finite, non-negative number of seconds"));
        }
        if self.runs == 0 {
            return Err(invalid("--runs", 0, "must be at least 1"));
        }
        if self.threads == Some(0) {
            return Err(invalid("--threads", 0, "must be at least 1"));
        }
        if !(self.hold_ade.is_finite() && self.hold_ade > 0.0) {
            return Err(invalid("--hold-ade", self.hold_ade, "must be a positive, finite ADE in m"));
        }
        let (horizon, transient) = (scenario.horizon(), scenario.raw.output.transient);
        if horizon <= transient {
            return Err(invalid(
                "--horizon",
                horizon,
                format!("must exceed output.transient = {transient} s: the ADE statistics are taken after it"),
            ));
        }
        Ok(())
    }

    fn axis(v: &[f64]) -> Vec<f64> {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v.dedup();
        v
    }
}

/// One run of a cell.
#[derive(Debug, Clone)]
pub struct NetworkRun {
    /// Its network seed.
    pub seed: u64,
    /// Metrics of the steps done.
    pub summary: Summary,
    /// What happened on the links.
    pub stats: NetworkStats,
    /// Why the run stopped early (a state left the finite numbers).
    pub failure: Option<String>,
    /// Reached the horizon with every value finite.
    pub bounded: bool,
    /// Bounded, and max ADE after the transient ≤ `hold_ade`.
    pub held: bool,
}

/// The runs of one (latency, loss) cell, and their statistics.
#[derive(Debug, Clone)]
pub struct NetworkCell {
    /// Link latency, s.
    pub latency: f64,
    /// Loss probability.
    pub loss: f64,
    /// Jitter bound, s.
    pub jitter: f64,
    /// The runs, in seed order.
    pub runs: Vec<NetworkRun>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

fn max(v: impl Iterator<Item = f64>) -> Option<f64> {
    v.fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))))
}

impl NetworkCell {
    /// Runs that stayed bounded.
    pub fn bounded(&self) -> usize {
        self.runs.iter().filter(|r| r.bounded).count()
    }

    /// Runs that held.
    pub fn held(&self) -> usize {
        self.runs.iter().filter(|r| r.held).count()
    }

    /// Every run held.
    pub fn all_held(&self) -> bool {
        self.held() == self.runs.len()
    }

    fn of_bounded<'a>(&'a self, f: impl Fn(&Summary) -> Option<f64> + 'a) -> impl Iterator<Item = f64> + 'a {
        self.runs.iter().filter(|r| r.bounded).filter_map(move |r| f(&r.summary))
    }

    /// Mean over the bounded runs of their mean ADE after the transient (m).
    pub fn mean_ade(&self) -> Option<f64> {
        mean(self.of_bounded(|s| s.mean_ade_after_transient.get()))
    }

    /// Smallest and largest per-run mean ADE after the transient, over the bounded runs.
    pub fn mean_ade_spread(&self) -> Option<(f64, f64)> {
        let v: Vec<f64> = self.of_bounded(|s| s.mean_ade_after_transient.get()).collect();
        Some((v.iter().copied().reduce(f64::min)?, v.iter().copied().reduce(f64::max)?))
    }

    /// Largest ADE after the transient over the bounded runs (m).
    pub fn max_ade(&self) -> Option<f64> {
        max(self.of_bounded(|s| s.max_ade_after_transient.get()))
    }

    /// Largest |σ_min − σ*| after the transient over the bounded runs.
    pub fn max_sigma_error(&self) -> Option<f64> {
        max(self.of_bounded(|s| s.max_sigma_error_after_transient.get()))
    }

    /// Largest ‖e_r‖ after the transient over the bounded runs (m).
    pub fn max_e_r(&self) -> Option<f64> {
        max(self.of_bounded(|s| s.max_e_r_after_transient.get()))
    }

    /// Mean over the bounded runs of ∫ Σ‖u_i‖² dt.
    pub fn control_energy(&self) -> Option<f64> {
        mean(self.of_bounded(|s| Some(s.control_energy)))
    }

    /// Largest ‖u_i‖ over the bounded runs.
    pub fn peak_u(&self) -> Option<f64> {
        max(self.of_bounded(|s| Some(s.peak_u)))
    }

    /// Mean over all runs of the mean age of one kind of input (s).
    pub fn mean_age(&self, f: impl Fn(&NetworkStats) -> Option<f64>) -> Option<f64> {
        mean(self.runs.iter().filter_map(|r| f(&r.stats)))
    }

    /// Fraction of the agents' control instants at which they did not act
    /// (an input had never arrived), over all runs.
    pub fn idle_fraction(&self) -> Option<f64> {
        let (idle, all) = self.runs.iter().fold((0u64, 0u64), |(i, a), r| {
            let n = r.stats.idle_samples.len() as u64;
            (i + r.stats.idle_samples.iter().sum::<u64>(), a + n * r.summary.steps)
        });
        (all > 0).then(|| idle as f64 / all as f64)
    }

    /// Messages lost over messages sent, over all runs and links.
    pub fn lost_fraction(&self) -> Option<f64> {
        mean(self.runs.iter().map(|r| r.stats.loss_fraction()))
    }

    /// Mean time of the last step of the runs that did not stay bounded (s).
    pub fn unbounded_t_mean(&self) -> Option<f64> {
        mean(self.runs.iter().filter(|r| !r.bounded).map(|r| r.summary.t_final))
    }
}

/// Where the formation stops holding at one loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayMargin {
    /// Loss probability.
    pub loss: f64,
    /// The largest grid latency up to which every run of every cell held
    /// (`None`: already the smallest latency did not hold).
    pub holds_up_to: Option<f64>,
    /// The first grid latency at which a run did not hold (`None`: every cell held).
    pub fails_at: Option<f64>,
}

/// Result of [`network_sweep`].
#[derive(Debug, Clone)]
pub struct NetworkSweepReport {
    /// One cell per (loss, latency), loss-major, each axis ascending.
    pub cells: Vec<NetworkCell>,
    /// One per loss, ascending.
    pub margins: Vec<DelayMargin>,
    /// The hold threshold (m).
    pub hold_ade: f64,
    /// Seeds per cell.
    pub runs: usize,
    /// `network.csv`.
    pub csv: PathBuf,
    /// `network.png`.
    pub png: PathBuf,
    /// With the delay-robust variant: the same grid under the paper's law.
    pub paper: Option<PaperLaw>,
}

/// The paper's law on the grid of a sweep of the delay-robust variant.
#[derive(Debug, Clone)]
pub struct PaperLaw {
    /// As [`NetworkSweepReport::cells`].
    pub cells: Vec<NetworkCell>,
    /// As [`NetworkSweepReport::margins`].
    pub margins: Vec<DelayMargin>,
    /// `network-paper.csv`.
    pub csv: PathBuf,
}

fn fmt_opt(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite()).map_or_else(String::new, |x| x.to_string())
}

fn sci(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite()).map_or_else(|| "–".to_string(), |x| format!("{x:.2e}"))
}

fn ms_opt(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite()).map_or_else(|| "–".to_string(), |x| format!("{:.1}", 1e3 * x))
}

fn criterion(hold_ade: f64, unicode: bool) -> String {
    if unicode {
        format!("held: finite to the horizon, max ADE after the transient ≤ {hold_ade} m")
    } else {
        format!("held: finite to the horizon, max ADE after the transient <= {hold_ade} m")
    }
}

impl NetworkSweepReport {
    /// What "held" means, in words.
    pub fn criterion(&self) -> String {
        criterion(self.hold_ade, false)
    }

    /// The table as Markdown (ages in ms, ADE and the rest in SI units).
    pub fn to_markdown(&self) -> String {
        let mut s = String::from(
            "| latency (ms) | loss (%) | held | bounded | mean ADE (m) | per-run min–max | max ADE (m) | \
             max \\|σ_min − σ*\\| | max ‖e_r‖ (m) | ∫‖u‖² | input age own / neighbour / broadcast / control (ms) |\n\
             | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for c in &self.cells {
            let spread = c.mean_ade_spread().map_or_else(|| "–".to_string(), |(a, b)| format!("{a:.2e}–{b:.2e}"));
            let _ = writeln!(
                s,
                "| {} | {} | {}/{} | {}/{} | {} | {} | {} | {} | {} | {} | {} / {} / {} / {} |",
                1e3 * c.latency,
                100.0 * c.loss,
                c.held(),
                c.runs.len(),
                c.bounded(),
                c.runs.len(),
                sci(c.mean_ade()),
                spread,
                sci(c.max_ade()),
                sci(c.max_sigma_error()),
                sci(c.max_e_r()),
                sci(c.control_energy()),
                ms_opt(c.mean_age(|s| s.ages.own_state.mean())),
                ms_opt(c.mean_age(|s| s.ages.neighbor_state.mean())),
                ms_opt(c.mean_age(|s| s.ages.broadcast.mean())),
                ms_opt(c.mean_age(|s| s.ages.control.mean())),
            );
        }
        s.push('\n');
        for m in &self.margins {
            let _ = writeln!(s, "- {}", margin_sentence(m));
        }
        if let Some(paper) = &self.paper {
            let _ = writeln!(s, "\nThe paper's law on the same grid ({}):", paper.csv.display());
            for m in &paper.margins {
                let _ = writeln!(s, "- {}", margin_sentence(m));
            }
        }
        s
    }
}

/// "loss 5 %: holds up to 2 ms, fails at 5 ms" and the like.
pub fn margin_sentence(m: &DelayMargin) -> String {
    let ms = |l: f64| format!("{} ms", 1e3 * l);
    let loss = format!("loss {} %", 100.0 * m.loss);
    match (m.holds_up_to, m.fails_at) {
        (Some(a), Some(b)) => format!("{loss}: every run holds up to {}, not at {}", ms(a), ms(b)),
        (None, Some(b)) => format!("{loss}: not every run holds even at {}", ms(b)),
        (Some(a), None) => format!("{loss}: every run holds on the whole grid (up to {})", ms(a)),
        (None, None) => format!("{loss}: no cell"),
    }
}

/// Runs one run of the grid.
fn run_one(scenario: &Scenario, latency: f64, loss: f64, jitter: f64, seed: u64, hold_ade: f64) -> Result<NetworkRun> {
    let mut raw = scenario.raw.clone();
    raw.network = Some(RawNetwork { latency, jitter, loss, seed: Some(seed), links: BTreeMap::new() });
    let file = format!("{} (latency {latency} s, loss {loss}, seed {seed})", scenario.raw.name);
    let s = Scenario::from_raw(raw, &file).map_err(|cause| ReportError::Scenario { context: file.clone(), cause })?;
    let net = s.network.expect("the section was just set");
    let engine_err =
        |e: formation_core::engine::EngineError| ReportError::Engine { run: file.clone(), message: e.to_string() };
    let mut engine = AsyncEngine::new(&s, &net).map_err(engine_err)?;
    let mut rec = RunRecorder::summary_only(&s);
    let failure = engine.run(&mut rec, &mut |_, _| {}).err().map(|e| e.to_string());
    let summary = rec.finish().map_err(|e| ReportError::Output(e.to_string()))?;
    let bounded = failure.is_none() && summary.all_finite == Some(true) && summary.steps == s.steps + 1;
    let held = bounded && summary.max_ade_after_transient.get().is_some_and(|m| m <= hold_ade);
    Ok(NetworkRun { seed, summary, stats: engine.stats(), failure, bounded, held })
}

/// Runs the cells `(latency, loss)` of `grid`, R runs each, in parallel; in grid order.
fn run_cells(
    scenario: &Scenario,
    opts: &NetworkSweepOptions,
    grid: &[(f64, f64)],
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<NetworkCell>> {
    let r = opts.runs;
    let total = grid.len() * r;
    let done = AtomicUsize::new(0);
    progress(0, total);
    let work = || -> Vec<Result<NetworkRun>> {
        (0..total)
            .into_par_iter()
            .map(|k| {
                let (latency, loss) = grid[k / r];
                let seed = opts.seed.wrapping_add((k % r) as u64);
                let run = run_one(scenario, latency, loss, opts.jitter, seed, opts.hold_ade);
                progress(done.fetch_add(1, Ordering::SeqCst) + 1, total);
                run
            })
            .collect()
    };
    let results = on_threads(opts.threads, work)?;
    let mut runs = results.into_iter();
    grid.iter()
        .map(|&(latency, loss)| {
            let runs = runs.by_ref().take(r).collect::<Result<Vec<_>>>()?;
            Ok(NetworkCell { latency, loss, jitter: opts.jitter, runs })
        })
        .collect()
}

/// The delay margin of each loss from the cells (loss-major, latency ascending).
fn margins(cells: &[NetworkCell], losses: &[f64]) -> Vec<DelayMargin> {
    losses
        .iter()
        .map(|&loss| {
            let mut m = DelayMargin { loss, holds_up_to: None, fails_at: None };
            for c in cells.iter().filter(|c| c.loss == loss) {
                if c.all_held() {
                    m.holds_up_to = Some(c.latency);
                } else {
                    m.fails_at = Some(c.latency);
                    break;
                }
            }
            m
        })
        .collect()
}

/// The figure's name of the variant's curves.
fn robust_label(design: RobustDesign) -> &'static str {
    match design {
        RobustDesign::Predict => "robust (predict)",
        RobustDesign::Bound => "robust (bound)",
    }
}

/// The figure's points of `cells`, labelled `law` (`None`: the only law).
fn points_of<'a>(cells: &'a [NetworkCell], law: Option<&'static str>) -> impl Iterator<Item = NetworkPoint> + 'a {
    cells.iter().map(move |c| {
        let n = c.runs.len().max(1) as f64;
        NetworkPoint {
            law,
            latency: c.latency,
            loss: c.loss,
            mean_ade: c.mean_ade().unwrap_or(f64::NAN),
            spread: c.mean_ade_spread().unwrap_or((f64::NAN, f64::NAN)),
            max_ade: c.max_ade().unwrap_or(f64::NAN),
            holding: c.held() as f64 / n,
            bounded: c.bounded() as f64 / n,
        }
    })
}

/// Runs the grid and writes `out_dir/network.csv` and `out_dir/network.png`.
/// With the delay-robust variant enabled the same grid also runs the
/// paper's law (the scenario without `[controller.robust]`), into
/// `network-paper.csv` and beside the variant in the figure.
/// `progress(done, total)` is called from worker threads as runs finish.
pub fn network_sweep(
    scenario: &Scenario,
    opts: &NetworkSweepOptions,
    out_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<NetworkSweepReport> {
    opts.validate(scenario)?;
    let (latencies, losses) = (NetworkSweepOptions::axis(&opts.latencies), NetworkSweepOptions::axis(&opts.losses));
    let grid: Vec<(f64, f64)> = losses.iter().flat_map(|&p| latencies.iter().map(move |&l| (l, p))).collect();
    let robust = scenario.gains().robust.map(|r| r.design);
    let runs = grid.len() * opts.runs * if robust.is_some() { 2 } else { 1 };
    let cells = run_cells(scenario, opts, &grid, &|done, _| progress(done, runs))?;
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let csv = out_dir.join(NETWORK_CSV);
    std::fs::write(&csv, to_csv(&cells)).map_err(io(&csv))?;
    let paper = match robust {
        None => None,
        Some(_) => {
            let mut raw = scenario.raw.clone();
            raw.controller.robust = None;
            let file = format!("{} (the paper's law)", scenario.raw.name);
            let s = Scenario::from_raw(raw, &file).map_err(|cause| ReportError::Scenario { context: file, cause })?;
            let done = cells.iter().map(|c| c.runs.len()).sum::<usize>();
            let cells = run_cells(&s, opts, &grid, &|d, _| progress(done + d, runs))?;
            let csv = out_dir.join(NETWORK_PAPER_CSV);
            std::fs::write(&csv, to_csv(&cells)).map_err(io(&csv))?;
            let margins = margins(&cells, &losses);
            Some(PaperLaw { cells, margins, csv })
        }
    };
    let png = out_dir.join(NETWORK_PNG);
    let points: Vec<NetworkPoint> = match (&paper, robust) {
        (Some(paper), Some(design)) => {
            points_of(&paper.cells, Some("paper's law")).chain(points_of(&cells, Some(robust_label(design)))).collect()
        }
        _ => points_of(&cells, None).collect(),
    };
    let title = format!("{}; jitter {} ms", criterion(opts.hold_ade, true), 1e3 * opts.jitter);
    plot_network(
        &points,
        opts.runs,
        opts.hold_ade,
        &title,
        &png,
        &PlotOptions { width: 1600, height: 800, max_points: 4000 },
    )?;
    let margins = margins(&cells, &losses);
    Ok(NetworkSweepReport { cells, margins, hold_ade: opts.hold_ade, runs: opts.runs, csv, png, paper })
}

/// Narrows the delay margin at `loss` by bisection on the latency: starting
/// from `lo` (every run holds) and `hi` (not every run holds), halves the
/// bracket until it is at most `tol` seconds wide, running `opts.runs` seeds
/// at each midpoint. Returns the final `(lo, hi)`. Errors when the bracket's
/// ends do not behave as claimed.
pub fn refine_margin(
    scenario: &Scenario,
    opts: &NetworkSweepOptions,
    loss: f64,
    (mut lo, mut hi): (f64, f64),
    tol: f64,
) -> Result<(f64, f64)> {
    opts.validate(scenario)?;
    if !(tol.is_finite() && tol > 0.0) {
        return Err(invalid("tol", tol, "must be positive"));
    }
    if !(lo.is_finite() && hi.is_finite()) || lo >= hi {
        return Err(invalid("lo", lo, format!("must be below hi = {hi}")));
    }
    let holds = |latency: f64| -> Result<bool> {
        Ok(run_cells(scenario, opts, &[(latency, loss)], &|_, _| {})?.remove(0).all_held())
    };
    if !holds(lo)? {
        return Err(invalid("lo", lo, "not every run holds there"));
    }
    if holds(hi)? {
        return Err(invalid("hi", hi, "every run holds there"));
    }
    while hi - lo > tol {
        let mid = 0.5 * (lo + hi);
        if holds(mid)? {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok((lo, hi))
}

fn to_csv(cells: &[NetworkCell]) -> String {
    let mut s = NETWORK_COLUMNS.join(",");
    s.push('\n');
    for c in cells {
        let n = c.runs.len().max(1) as f64;
        let spread = c.mean_ade_spread();
        let fields = [
            c.latency.to_string(),
            c.loss.to_string(),
            c.jitter.to_string(),
            c.runs.len().to_string(),
            c.bounded().to_string(),
            (c.bounded() as f64 / n).to_string(),
            c.held().to_string(),
            (c.held() as f64 / n).to_string(),
            fmt_opt(c.mean_ade()),
            fmt_opt(spread.map(|s| s.0)),
            fmt_opt(spread.map(|s| s.1)),
            fmt_opt(c.max_ade()),
            fmt_opt(c.max_sigma_error()),
            fmt_opt(c.max_e_r()),
            fmt_opt(c.control_energy()),
            fmt_opt(c.peak_u()),
            fmt_opt(c.mean_age(|s| s.ages.own_state.mean())),
            fmt_opt(c.mean_age(|s| s.ages.neighbor_state.mean())),
            fmt_opt(c.mean_age(|s| s.ages.broadcast.mean())),
            fmt_opt(c.mean_age(|s| s.ages.control.mean())),
            fmt_opt(c.idle_fraction()),
            fmt_opt(c.lost_fraction()),
            fmt_opt(c.unbounded_t_mean()),
        ];
        debug_assert_eq!(fields.len(), NETWORK_COLUMNS.len());
        s.push_str(&fields.join(","));
        s.push('\n');
    }
    s
}
