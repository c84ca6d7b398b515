//! Method 1 against Method 2, and ablations of Method 1, run in-process and
//! in parallel; `comparison.csv`, `comparison.md` and one run directory per row.

use crate::error::{invalid, io, ReportError, Result};
use crate::record::{run_scenario, RunOutcome};
use formation_core::controller::{ControlLaw, ControllerKind};
use formation_core::metrics::Summary;
use formation_core::scenario::{RawScenario, Scenario};
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// File name of the comparison table (CSV).
pub const COMPARISON_CSV: &str = "comparison.csv";
/// File name of the comparison table (Markdown).
pub const COMPARISON_MD: &str = "comparison.md";
/// Row and run-directory name of Method 1.
pub const METHOD1: &str = "method-1-distance";
/// Row and run-directory name of Method 2.
pub const METHOD2: &str = "method-2-displacement";
/// ε of the `tanh` ablation when none is given.
pub const DEFAULT_TANH_EPS: f64 = 0.01;

/// A change to Method 1 (the scenario with `controller.kind = "distance"`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ablation {
    /// `no-nn`: `nn.enabled = false` (Ŵ stays 0).
    NoNn,
    /// `no-delay-comp`: `controller.delay_compensation = false` (no Υ_i terms).
    NoDelayComp,
    /// `printed-sign`: `controller.law = "printed"` (eq. 15_26 as printed).
    PrintedSign,
    /// `tanh` or `tanh=EPS`: `controller.sign_eps = EPS` (default 0.01) instead of exact sgn.
    Tanh {
        /// Boundary layer ε.
        eps: f64,
    },
}

impl Ablation {
    /// Every ablation, `tanh` with the default ε.
    pub const ALL: [Ablation; 4] =
        [Ablation::NoNn, Ablation::NoDelayComp, Ablation::PrintedSign, Ablation::Tanh { eps: DEFAULT_TANH_EPS }];

    /// Row name, e.g. `m1-no-nn`, `m1-tanh-0.01`.
    pub fn name(&self) -> String {
        match self {
            Ablation::NoNn => "m1-no-nn".into(),
            Ablation::NoDelayComp => "m1-no-delay-comp".into(),
            Ablation::PrintedSign => "m1-printed-sign".into(),
            Ablation::Tanh { eps } => format!("m1-tanh-{eps}"),
        }
    }

    /// The scenario change it makes.
    pub fn description(&self) -> String {
        match self {
            Ablation::NoNn => "Method 1, nn.enabled = false".into(),
            Ablation::NoDelayComp => "Method 1, controller.delay_compensation = false".into(),
            Ablation::PrintedSign => "Method 1, controller.law = \"printed\"".into(),
            Ablation::Tanh { eps } => format!("Method 1, controller.sign_eps = {eps} (tanh(s/ε))"),
        }
    }

    fn apply(&self, raw: &mut RawScenario) {
        match *self {
            Ablation::NoNn => raw.nn.enabled = false,
            Ablation::NoDelayComp => raw.controller.delay_compensation = false,
            Ablation::PrintedSign => raw.controller.law = ControlLaw::Printed,
            Ablation::Tanh { eps } => raw.controller.sign_eps = eps,
        }
    }
}

/// The `--ablate` word for every ablation ([`Ablation::ALL`]).
pub const ALL_ABLATIONS: &str = "all";

/// Parses the items of `--ablate` (already split at commas): each one of
/// `all` (every ablation of [`Ablation::ALL`], in that order), `no-nn`,
/// `no-delay-comp`, `printed-sign`, `tanh` or `tanh=EPS`; the same row twice
/// (also through `all`) is an error naming `--ablate`.
pub fn parse_ablations<S: AsRef<str>>(items: &[S]) -> Result<Vec<Ablation>> {
    let mut out = Vec::new();
    let mut all = false;
    for item in items {
        let item = item.as_ref().trim();
        if item == ALL_ABLATIONS {
            all = true;
            out.extend(Ablation::ALL);
        } else {
            out.push(item.parse()?);
        }
    }
    check_ablations(&out).map_err(|e| match e {
        ReportError::InvalidOption { option, value, message } if all => ReportError::InvalidOption {
            option,
            value,
            message: format!("{message} (`all` already holds no-nn, no-delay-comp, printed-sign and tanh)"),
        },
        e => e,
    })?;
    Ok(out)
}

/// Rejects a list holding the same ablation (the same row name) twice.
pub fn check_ablations(ablations: &[Ablation]) -> Result<()> {
    let mut seen = Vec::new();
    for a in ablations {
        if seen.contains(&a.name()) {
            return Err(invalid("--ablate", a, "given twice"));
        }
        seen.push(a.name());
    }
    Ok(())
}

impl std::fmt::Display for Ablation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Ablation::NoNn => f.write_str("no-nn"),
            Ablation::NoDelayComp => f.write_str("no-delay-comp"),
            Ablation::PrintedSign => f.write_str("printed-sign"),
            Ablation::Tanh { eps } => write!(f, "tanh={eps}"),
        }
    }
}

impl FromStr for Ablation {
    type Err = ReportError;

    /// `no-nn`, `no-delay-comp`, `printed-sign`, `tanh` or `tanh=EPS` (EPS > 0).
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        match s {
            "no-nn" => Ok(Ablation::NoNn),
            "no-delay-comp" => Ok(Ablation::NoDelayComp),
            "printed-sign" => Ok(Ablation::PrintedSign),
            "tanh" => Ok(Ablation::Tanh { eps: DEFAULT_TANH_EPS }),
            _ => match s.strip_prefix("tanh=") {
                Some(v) => match v.parse::<f64>() {
                    Ok(eps) if eps.is_finite() && eps > 0.0 => Ok(Ablation::Tanh { eps }),
                    _ => Err(invalid("--ablate", s, "tanh=EPS needs a positive, finite ε")),
                },
                None => Err(invalid(
                    "--ablate",
                    s,
                    "unknown ablation; expected all, no-nn, no-delay-comp, printed-sign, tanh or tanh=EPS",
                )),
            },
        }
    }
}

/// One row of the comparison.
#[derive(Debug, Clone)]
pub struct ComparisonRow {
    /// Row and run-directory name (e.g. `method-1-distance`, `m1-no-nn`).
    pub name: String,
    /// The scenario settings of the row.
    pub description: String,
    /// Headline metrics (formation_core::metrics::SummaryBuilder).
    pub summary: Summary,
    /// Why the run stopped early, if it did.
    pub failure: Option<String>,
    /// Its run directory (`timeseries.csv`, `summary.json`).
    pub run_dir: PathBuf,
}

/// The comparison of Method 1, Method 2 and the ablations of Method 1.
#[derive(Debug, Clone)]
pub struct ComparisonTable {
    /// Scenario name.
    pub scenario: String,
    /// Horizon, s.
    pub horizon: f64,
    /// Start of the "after transient" window, s.
    pub transient: f64,
    /// Rows: Method 1, Method 2, then the ablations in the order requested.
    pub rows: Vec<ComparisonRow>,
}

/// A CSV field: the number, or empty when there is none (or it is NaN).
fn opt(v: Option<f64>) -> String {
    v.filter(|x| !x.is_nan()).map_or_else(String::new, |x| x.to_string())
}

/// A CSV field: `true`, `false`, or empty when there is nothing to judge.
fn opt_bool(v: Option<bool>) -> String {
    v.map_or_else(String::new, |x| x.to_string())
}

/// A time in s for the Markdown table, `never` when there is none.
fn secs(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_string(), |t| format!("{t:.3}"))
}

fn sci(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3e}")
    } else {
        v.to_string()
    }
}

fn sci_opt(v: Option<f64>, none: &str) -> String {
    v.map_or_else(|| none.to_string(), sci)
}

impl ComparisonTable {
    /// The row called `name`.
    pub fn row(&self, name: &str) -> Option<&ComparisonRow> {
        self.rows.iter().find(|r| r.name == name)
    }

    /// `comparison.csv`: one line per row, full precision. A value that does
    /// not exist (no step after the transient, never reached, no rows) is an
    /// empty field.
    pub fn to_csv(&self) -> String {
        let mut s = String::from(
            "name,description,mean_ade_after_transient,max_ade_after_transient,first_time_ade_0_01,\
             settling_time_ade_0_01,final_sigma_error,control_energy,peak_u,final_ade,max_e_r_after_transient,\
             min_separation,all_finite,failure\n",
        );
        for r in &self.rows {
            let m = &r.summary;
            let _ = writeln!(
                s,
                "{},\"{}\",{},{},{},{},{},{},{},{},{},{},{},\"{}\"",
                r.name,
                r.description.replace('"', "\"\""),
                opt(m.mean_ade_after_transient.get()),
                opt(m.max_ade_after_transient.get()),
                opt(m.first_time_ade_0_01),
                opt(m.settling_time_ade_0_01),
                opt(m.final_sigma_error),
                opt(Some(m.control_energy)),
                opt(Some(m.peak_u)),
                opt((m.steps > 0).then_some(m.final_ade)),
                opt(m.max_e_r_after_transient.get()),
                opt(m.min_separation),
                opt_bool(m.all_finite),
                r.failure.clone().unwrap_or_default().replace('"', "\"\"")
            );
        }
        s
    }

    /// `comparison.md`: a Markdown table, 4 significant digits; `n/a` where a
    /// value does not exist, `never` for a time that was never reached.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "Comparison on `{}`, horizon {} s; \"after transient\" is t ≥ {} s. \"First ADE ≤ 0.01\" is the \
             first time ζ ≤ 0.01 m; \"settled\" is the time from which ζ stays ≤ 0.01 m to the end.\n\n\
             | run | settings | mean ADE after transient (m) | max ADE after transient (m) | \
             first ADE ≤ 0.01 (s) | settled ADE ≤ 0.01 (s) | final \\|σ_min − σ*\\| | ∫‖u‖² dt | peak ‖u‖ | status |\n\
             | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n",
            self.scenario, self.horizon, self.transient
        );
        for r in &self.rows {
            let m = &r.summary;
            let status = match (&r.failure, m.all_finite) {
                (Some(f), _) => format!("stopped: {f}"),
                (None, Some(false)) => "non-finite values".into(),
                (None, None) => "no steps recorded".into(),
                (None, Some(true)) => "ok".into(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                r.name,
                r.description,
                sci_opt(m.mean_ade_after_transient.get(), "n/a"),
                sci_opt(m.max_ade_after_transient.get(), "n/a"),
                secs(m.first_time_ade_0_01),
                secs(m.settling_time_ade_0_01),
                sci_opt(m.final_sigma_error, "n/a"),
                sci(m.control_energy),
                sci(m.peak_u),
                status.replace('|', "\\|")
            );
        }
        s
    }
}

/// One variant to run.
struct Variant {
    name: String,
    description: String,
    scenario: Scenario,
}

fn variant(
    base: &RawScenario,
    file: &str,
    name: String,
    description: String,
    edit: impl FnOnce(&mut RawScenario),
) -> Result<Variant> {
    let mut raw = base.clone();
    edit(&mut raw);
    let scenario =
        Scenario::from_raw(raw, file).map_err(|cause| ReportError::Scenario { context: name.clone(), cause })?;
    Ok(Variant { name, description, scenario })
}

/// Method 1, Method 2 and the ablations as scenarios, each validated.
fn variants(scenario: &Scenario, ablations: &[Ablation]) -> Result<Vec<Variant>> {
    check_ablations(ablations)?;
    let file = format!("{} (compare)", scenario.raw.name);
    let base = &scenario.raw;
    let sgn = if base.controller.sign_eps > 0.0 {
        format!("sign_eps = {}", base.controller.sign_eps)
    } else {
        "exact sgn".to_string()
    };
    let mut variants = vec![
        variant(base, &file, METHOD1.into(), format!("controller.kind = \"distance\" (this paper), {sgn}"), |r| {
            r.controller.kind = ControllerKind::Distance;
        })?,
        variant(
            base,
            &file,
            METHOD2.into(),
            format!("controller.kind = \"displacement\" (READING-NOTES 13), {sgn}"),
            |r| {
                r.controller.kind = ControllerKind::Displacement;
            },
        )?,
    ];
    for a in ablations {
        variants.push(variant(base, &file, a.name(), a.description(), |r| {
            r.controller.kind = ControllerKind::Distance;
            a.apply(r);
        })?);
    }
    Ok(variants)
}

/// Everything [`compare()`] checks before it runs anything: no ablation given
/// twice, and every variant's scenario valid. Nothing is written.
pub fn check(scenario: &Scenario, ablations: &[Ablation]) -> Result<()> {
    variants(scenario, ablations).map(drop)
}

/// Runs Method 1 (`controller.kind = "distance"`), Method 2 (`"displacement"`)
/// and each ablation of Method 1 on `scenario`, in parallel; writes each run's
/// directory `out_dir/<row name>/` (`timeseries.csv`, `summary.json`, as `sim`
/// writes them) and `out_dir/comparison.csv`, `out_dir/comparison.md`.
///
/// Everything else (gains, horizon, `sign_eps`, …) is the scenario's. A run that
/// stops early (engine error) is a row with its failure, not an error.
pub fn compare(scenario: &Scenario, out_dir: &Path, ablations: &[Ablation]) -> Result<ComparisonTable> {
    let variants = variants(scenario, ablations)?;
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let outcomes: Vec<Result<(RunOutcome, PathBuf)>> = variants
        .par_iter()
        .map(|v| {
            let dir = out_dir.join(&v.name);
            run_scenario(&v.scenario, &v.name, Some(&dir)).map(|o| (o, dir))
        })
        .collect();
    let mut rows = Vec::with_capacity(variants.len());
    for (v, outcome) in variants.into_iter().zip(outcomes) {
        let (o, dir) = outcome?;
        rows.push(ComparisonRow {
            name: v.name,
            description: v.description,
            summary: o.summary,
            failure: o.failure,
            run_dir: dir,
        });
    }
    let table = ComparisonTable {
        scenario: scenario.raw.name.clone(),
        horizon: scenario.horizon(),
        transient: scenario.raw.output.transient,
        rows,
    };
    let csv = out_dir.join(COMPARISON_CSV);
    std::fs::write(&csv, table.to_csv()).map_err(io(&csv))?;
    let md = out_dir.join(COMPARISON_MD);
    std::fs::write(&md, table.to_markdown()).map_err(io(&md))?;
    Ok(table)
}
