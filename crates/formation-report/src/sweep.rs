//! Robustness sweep: many runs of a scenario with perturbed initial
//! conditions, delays and model parameters; `sweep.csv` and `sweep.png`.
//!
//! Run k draws from its own ChaCha8 stream, `ChaCha8Rng::seed_from_u64(seed)`
//! with `set_stream(k)`, in a fixed order (per agent: position offsets,
//! velocity offsets, delay, six model factors), and the runs are collected in
//! index order, so the files are a function of the scenario, the options and
//! the seed alone: the same for any thread count.

use crate::error::{invalid, io, ReportError, Result};
use crate::plot::{plot_sweep, PlotOptions, SweepPoint};
use crate::record::run_scenario;
use formation_core::metrics::Summary;
use formation_core::scenario::{ModelSpec, RawScenario, Scenario};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// File name of the per-run table.
pub const SWEEP_CSV: &str = "sweep.csv";
/// File name of the sweep figure.
pub const SWEEP_PNG: &str = "sweep.png";
/// Default `--success-ade` (m).
pub const DEFAULT_SUCCESS_ADE: f64 = 0.05;
/// Default `--success-sigma`.
pub const DEFAULT_SUCCESS_SIGMA: f64 = 0.1;

/// What is perturbed, and by how much.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepRanges {
    /// `--pos-range` R (m): each component of p_i(0) is offset by U[−R, R].
    pub pos_range: f64,
    /// `--vel-range` R (m/s): each component of v_i(0) is offset by U[−R, R].
    pub vel_range: f64,
    /// `--delay-max` D (s): each τ_i is drawn from U[0, D]; `None` = `controller.tau_max`.
    /// A draw below one plant step h (which the plant rejects) is rounded to 0 or h, whichever is nearer.
    pub delay_max: Option<f64>,
    /// `--param-range` F: each paper-model parameter a1, b1, c1, c2, d1, d2 is
    /// multiplied by 1 + U[−F, F] (0 ≤ F ≤ 1). The agents' Υ_i weights are not
    /// changed: the controller keeps its nominal bound.
    pub param_range: f64,
    /// `--keep-delays`: keep the scenario's τ_i instead of drawing them
    /// (the draw is still made, so the other draws of run k do not change).
    pub keep_delays: bool,
}

impl Default for SweepRanges {
    fn default() -> Self {
        Self { pos_range: 0.2, vel_range: 0.2, delay_max: None, param_range: 0.1, keep_delays: false }
    }
}

/// Options of [`sweep`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepOptions {
    /// `--runs` N ≥ 1.
    pub runs: usize,
    /// `--seed`.
    pub seed: u64,
    /// `--threads` T ≥ 1; `None` = rayon's default (all cores). Does not change the results.
    pub threads: Option<usize>,
    /// Perturbation ranges.
    pub ranges: SweepRanges,
    /// `--success-ade` (m): a run succeeds when every value is finite, it ran to
    /// the horizon, its final ADE is at most this (default 0.05) and its final
    /// σ_min is near σ* (see `success_sigma`).
    pub success_ade: f64,
    /// `--success-sigma`: a run also needs its final |σ_min − σ*| at most this
    /// (default 0.1), so that a run which ends in the *other* realization of
    /// the same distances (the flipped square: small ADE, σ_min ≈ 1 against
    /// σ* = 0.765, two agents nearly on top of each other) is not a success,
    /// while a late excursion that the ADE threshold accepts (|σ_min − σ*| up to
    /// about 0.08 in the paper runs) still is. Not checked when the scenario has
    /// no σ* or does not compute σ_min (`output.sigma_min = false`); `inf` turns
    /// the check off.
    pub success_sigma: f64,
}

impl SweepOptions {
    /// Default ranges, success thresholds 0.05 m (final ADE) and 0.1 (final
    /// |σ_min − σ*|), all cores.
    pub fn new(runs: usize, seed: u64) -> Self {
        Self {
            runs,
            seed,
            threads: None,
            ranges: SweepRanges::default(),
            success_ade: DEFAULT_SUCCESS_ADE,
            success_sigma: DEFAULT_SUCCESS_SIGMA,
        }
    }

    /// Checks every option against the scenario; returns the effective delay bound D
    /// (with `keep_delays`, the largest of the scenario's τ_i).
    pub fn validate(&self, scenario: &Scenario) -> Result<f64> {
        if self.runs == 0 {
            return Err(invalid("--runs", self.runs, "must be at least 1"));
        }
        if self.threads == Some(0) {
            return Err(invalid("--threads", 0, "must be at least 1"));
        }
        let r = &self.ranges;
        for (name, v) in [("--pos-range", r.pos_range), ("--vel-range", r.vel_range), ("--param-range", r.param_range)]
        {
            non_negative(name, v)?;
        }
        if r.param_range > 1.0 {
            return Err(invalid(
                "--param-range",
                r.param_range,
                "must be at most 1 (a relative ± fraction; larger would flip parameter signs)",
            ));
        }
        if !(self.success_ade.is_finite() && self.success_ade > 0.0) {
            return Err(invalid("--success-ade", self.success_ade, "must be a positive, finite ADE in m"));
        }
        if self.success_sigma.is_nan() || self.success_sigma <= 0.0 {
            return Err(invalid("--success-sigma", self.success_sigma, "must be positive (inf turns the check off)"));
        }
        let tau_max = scenario.raw.controller.tau_max;
        let h = plant_step(scenario);
        // The plant rejects 0 < τ_i < h; draws below h are rounded to 0 or h, so a
        // bound inside (0, h) would make every run with a rounded-up draw fail.
        let inside_step = |d: f64| d > 0.0 && d < h * (1.0 - 1e-12);
        match (r.keep_delays, r.delay_max) {
            (true, Some(d)) => Err(invalid("--delay-max", d, "cannot be combined with --keep-delays")),
            (true, None) => Ok(scenario.raw.agents.iter().map(|a| a.delay).fold(0.0, f64::max)),
            (false, None) => {
                if inside_step(tau_max) {
                    return Err(invalid(
                        "--delay-max",
                        format!("(not given; default controller.tau_max = {tau_max})"),
                        format!(
                            "the delay bound must be 0 or at least the plant step h = {h} s \
                             (time.control_period / time.substeps): the plant rejects 0 < τ_i < h; give --delay-max 0"
                        ),
                    ));
                }
                Ok(tau_max)
            }
            (false, Some(d)) => {
                non_negative("--delay-max", d)?;
                if d > tau_max {
                    return Err(invalid(
                        "--delay-max",
                        d,
                        format!("exceeds controller.tau_max {tau_max} (Assumption 4: τ_i ≤ τ_M)"),
                    ));
                }
                if inside_step(d) {
                    return Err(invalid(
                        "--delay-max",
                        d,
                        format!(
                            "must be 0 or at least the plant step h = {h} s (time.control_period / time.substeps): \
                             the plant rejects delays 0 < τ_i < h"
                        ),
                    ));
                }
                Ok(d)
            }
        }
    }
}

/// The plant's integration step h = control period / substeps.
/// Runs `work` on `threads` threads (`None`: rayon's global pool); a pool
/// that cannot be started is an error naming the count. Every sweep's runs
/// are independent, so the rows are the same for any count.
pub(crate) fn on_threads<T: Send>(threads: Option<usize>, work: impl FnOnce() -> T + Send) -> Result<T> {
    match threads {
        None => Ok(work()),
        Some(t) => Ok(rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .map_err(|e| ReportError::ThreadPool { threads: t, message: e.to_string() })?
            .install(work)),
    }
}

fn plant_step(scenario: &Scenario) -> f64 {
    scenario.control_period() / f64::from(scenario.substeps())
}

fn non_negative(name: &str, v: f64) -> Result<()> {
    if !v.is_finite() {
        return Err(invalid(name, v, "must be a finite number"));
    }
    if v < 0.0 {
        return Err(invalid(name, v, "must not be negative"));
    }
    Ok(())
}

/// One run of a sweep: what was drawn and how it went.
#[derive(Debug, Clone)]
pub struct SweepRow {
    /// Run index k (also its ChaCha8 stream).
    pub run: usize,
    /// τ_i used, per agent (s).
    pub delays: Vec<f64>,
    /// Offsets added to p_i(0), agent-major (m).
    pub pos_offsets: Vec<f64>,
    /// Offsets added to v_i(0), agent-major (m/s).
    pub vel_offsets: Vec<f64>,
    /// Factors applied to (a1, b1, c1, c2, d1, d2) per agent; `None` for models without parameters.
    pub param_factors: Vec<Option<[f64; 6]>>,
    /// Metrics of the run (of the steps done, when it stopped early).
    pub summary: Option<Summary>,
    /// Why the run did not complete (validation or engine error).
    pub failure: Option<String>,
    /// All finite, ran to the horizon, final ADE ≤ `success_ade` and (where
    /// checked) final |σ_min − σ*| ≤ `success_sigma`.
    pub success: bool,
}

impl SweepRow {
    /// Largest τ_i.
    pub fn largest_delay(&self) -> f64 {
        self.delays.iter().copied().fold(0.0, f64::max)
    }
}

/// Result of [`sweep`].
#[derive(Debug, Clone)]
pub struct SweepReport {
    /// One row per run, in run order.
    pub rows: Vec<SweepRow>,
    /// Effective delay bound D (s); with `keep_delays`, the largest scenario τ_i.
    pub delay_max: f64,
    /// Success threshold on the final ADE (m).
    pub success_ade: f64,
    /// Success threshold on the final |σ_min − σ*|, when checked (`sigma_checked`).
    pub success_sigma: f64,
    /// Whether success checks σ_min (the scenario has σ* and computes σ_min, and
    /// `success_sigma` is finite).
    pub sigma_checked: bool,
    /// `sweep.csv`.
    pub csv: PathBuf,
    /// `sweep.png`.
    pub png: PathBuf,
}

impl SweepReport {
    /// Runs that succeeded.
    pub fn successes(&self) -> usize {
        self.rows.iter().filter(|r| r.success).count()
    }

    /// Fraction of runs that succeeded.
    pub fn success_rate(&self) -> f64 {
        self.successes() as f64 / self.rows.len().max(1) as f64
    }

    /// The success criterion in words, e.g. `all finite, to the horizon, final
    /// ADE <= 0.05 m, final |sigma_min - sigma*| <= 0.1`.
    pub fn criterion(&self) -> String {
        criterion(self.success_ade, self.sigma_checked.then_some(self.success_sigma), false)
    }
}

/// Whether a sweep of `scenario` with `opts` checks σ_min for success.
pub(crate) fn sigma_checked(scenario: &Scenario, opts: &SweepOptions) -> bool {
    scenario.sigma_star.is_some() && scenario.raw.output.sigma_min && opts.success_sigma.is_finite()
}

pub(crate) fn criterion(ade: f64, sigma: Option<f64>, unicode: bool) -> String {
    let (le, sig) = if unicode { ("≤", "|σ_min − σ*|") } else { ("<=", "|sigma_min - sigma*|") };
    let mut s = format!("all finite, to the horizon, final ADE {le} {ade} m");
    if let Some(x) = sigma {
        s.push_str(&format!(", final {sig} {le} {x}"));
    }
    s
}

const AXES: [&str; 3] = ["x", "y", "z"];
const PARAMS: [&str; 6] = ["a1", "b1", "c1", "c2", "d1", "d2"];

/// Draws run `k`'s perturbation and applies it to a copy of `base`.
fn perturb(
    base: &RawScenario,
    seed: u64,
    k: usize,
    r: &SweepRanges,
    delay_max: f64,
    plant_step: f64,
) -> (RawScenario, SweepRow) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(k as u64);
    let mut sym = |range: f64| range * (2.0 * rng.gen::<f64>() - 1.0);
    let mut raw = base.clone();
    let mut row = SweepRow {
        run: k,
        delays: Vec::new(),
        pos_offsets: Vec::new(),
        vel_offsets: Vec::new(),
        param_factors: Vec::new(),
        summary: None,
        failure: None,
        success: false,
    };
    for agent in &mut raw.agents {
        for x in &mut agent.p0 {
            let d = sym(r.pos_range);
            *x += d;
            row.pos_offsets.push(d);
        }
        for x in &mut agent.v0 {
            let d = sym(r.vel_range);
            *x += d;
            row.vel_offsets.push(d);
        }
        let mut tau = 0.5 * (sym(delay_max) + delay_max);
        if tau > 0.0 && tau < plant_step {
            tau = if tau < 0.5 * plant_step { 0.0 } else { plant_step };
        }
        if !r.keep_delays {
            agent.delay = tau.min(delay_max);
        }
        row.delays.push(agent.delay);
        let mut f = [0.0; 6];
        for x in &mut f {
            *x = 1.0 + sym(r.param_range);
        }
        match &mut agent.model {
            ModelSpec::Paper { a1, b1, c1, c2, d1, d2 } => {
                for (p, s) in [a1, b1, c1, c2, d1, d2].into_iter().zip(f) {
                    *p *= s;
                }
                row.param_factors.push(Some(f));
            }
            ModelSpec::DoubleIntegrator {} => row.param_factors.push(None),
        }
    }
    (raw, row)
}

pub(crate) fn run_one(scenario: &Scenario, opts: &SweepOptions, delay_max: f64, k: usize) -> Result<SweepRow> {
    let (raw, mut row) = perturb(&scenario.raw, opts.seed, k, &opts.ranges, delay_max, plant_step(scenario));
    let check_sigma = sigma_checked(scenario, opts);
    let file = format!("{} (sweep run {k})", scenario.raw.name);
    match Scenario::from_raw(raw, &file) {
        Err(e) => row.failure = Some(e.to_string()),
        Ok(s) => match run_scenario(&s, &file, None) {
            Ok(o) => {
                let sigma_ok = !check_sigma || o.summary.final_sigma_error.is_some_and(|e| e <= opts.success_sigma);
                row.success = o.failure.is_none()
                    && o.summary.all_finite == Some(true)
                    && o.summary.steps == s.steps + 1
                    && o.summary.final_ade <= opts.success_ade
                    && sigma_ok;
                row.failure = o.failure;
                row.summary = Some(o.summary);
            }
            Err(ReportError::Engine { message, .. }) => row.failure = Some(message),
            Err(e) => return Err(e),
        },
    }
    Ok(row)
}

/// Runs the sweep and writes `out_dir/sweep.csv` and `out_dir/sweep.png`.
/// `progress(done, total)` is called from worker threads as runs finish.
pub fn sweep(
    scenario: &Scenario,
    opts: &SweepOptions,
    out_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SweepReport> {
    let delay_max = opts.validate(scenario)?;
    let total = opts.runs;
    let done = AtomicUsize::new(0);
    progress(0, total);
    let work = || -> Vec<Result<SweepRow>> {
        (0..total)
            .into_par_iter()
            .map(|k| {
                let row = run_one(scenario, opts, delay_max, k);
                progress(done.fetch_add(1, Ordering::SeqCst) + 1, total);
                row
            })
            .collect()
    };
    let results = on_threads(opts.threads, work)?;
    let rows = results.into_iter().collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let csv = out_dir.join(SWEEP_CSV);
    std::fs::write(&csv, to_csv(scenario, &rows)).map_err(io(&csv))?;
    let png = out_dir.join(SWEEP_PNG);
    let points: Vec<SweepPoint> = rows
        .iter()
        .map(|r| SweepPoint {
            final_ade: r.summary.as_ref().map_or(f64::NAN, |s| s.final_ade),
            largest_delay: r.largest_delay(),
            success: r.success,
        })
        .collect();
    let checked = sigma_checked(scenario, opts);
    plot_sweep(
        &points,
        opts.success_ade,
        &criterion(opts.success_ade, checked.then_some(opts.success_sigma), true),
        delay_max,
        &png,
        &PlotOptions { width: 1600, height: 700, max_points: 4000 },
    )?;
    Ok(SweepReport {
        rows,
        delay_max,
        success_ade: opts.success_ade,
        success_sigma: opts.success_sigma,
        sigma_checked: checked,
        csv,
        png,
    })
}

pub(crate) fn to_csv(scenario: &Scenario, rows: &[SweepRow]) -> String {
    let n = scenario.agent_count();
    let axes = &AXES[..scenario.dim()];
    let mut s = String::from("run");
    for i in 1..=n {
        let _ = write!(s, ",tau{i}");
    }
    s.push_str(",tau_largest");
    for prefix in ["dp", "dv"] {
        for i in 1..=n {
            for a in axes {
                let _ = write!(s, ",{prefix}{i}_{a}");
            }
        }
    }
    for i in 1..=n {
        for p in PARAMS {
            let _ = write!(s, ",k{i}_{p}");
        }
    }
    let _ = writeln!(
        s,
        ",final_ade,mean_ade_after_transient,max_ade_after_transient,final_sigma_min,final_sigma_error,\
         first_time_ade_0_01,settling_time_ade_0_01,min_separation,final_min_separation,\
         control_energy,peak_u,all_finite,success,failure"
    );
    let o = |v: Option<f64>| v.filter(|x| !x.is_nan()).map_or_else(String::new, |x| x.to_string());
    // NaN (σ_min not computed, fewer than two agents) is an empty field too.
    let f = |x: f64| if x.is_nan() { String::new() } else { x.to_string() };
    for r in rows {
        let _ = write!(s, "{}", r.run);
        for x in r.delays.iter().chain(std::iter::once(&r.largest_delay())).chain(&r.pos_offsets).chain(&r.vel_offsets)
        {
            let _ = write!(s, ",{x}");
        }
        for f in &r.param_factors {
            match f {
                Some(f) => f.iter().for_each(|x| {
                    let _ = write!(s, ",{x}");
                }),
                None => s.push_str(",,,,,,"),
            }
        }
        match r.summary.as_ref().filter(|m| m.steps > 0) {
            Some(m) => {
                let _ = write!(
                    s,
                    ",{},{},{},{},{},{},{},{},{},{},{},{}",
                    f(m.final_ade),
                    o(m.mean_ade_after_transient.get()),
                    o(m.max_ade_after_transient.get()),
                    f(m.final_sigma_min),
                    o(m.final_sigma_error),
                    o(m.first_time_ade_0_01),
                    o(m.settling_time_ade_0_01),
                    o(m.min_separation),
                    f(m.final_min_separation),
                    f(m.control_energy),
                    f(m.peak_u),
                    m.all_finite.map_or_else(String::new, |b| b.to_string())
                );
            }
            None => s.push_str(",,,,,,,,,,,,"),
        }
        let failure = r.failure.clone().unwrap_or_default().replace('"', "\"\"");
        let _ = writeln!(s, ",{},\"{failure}\"", r.success);
    }
    s
}
