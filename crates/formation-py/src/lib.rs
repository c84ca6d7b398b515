//! `formation._native`: the extension module of the `formation` Python
//! package (python/formation). Thin by design: each function loads the
//! scenario and calls the same library function as the CLI command of its
//! name (`formation_report::sim`, `formation_report::sweep`,
//! `formation_output::rebuild_from_mcap`, `formation_report::TimeSeries`),
//! with the GIL released while it runs. Errors become
//! `formation.FormationError` with the project's own message (file, field,
//! what is wrong). The Python layer turns the files into `Run` objects.

use formation_core::scenario::Scenario;
use formation_report::sim::{load_scenario, run_sim, SimOptions};
use formation_report::{SweepOptions, SweepRanges, TimeSeries};
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};
use std::path::PathBuf;

mod agent;

pyo3::create_exception!(formation, FormationError, PyException, "An error of the formation project, with its message.");

/// Any displayable error as a `FormationError` carrying its message.
pub(crate) fn error(e: impl std::fmt::Display) -> PyErr {
    FormationError::new_err(e.to_string())
}

/// Where a scenario comes from: a file (named in errors by its path) or TOML text.
#[derive(Debug, Clone)]
struct Source {
    text: String,
    file: String,
}

impl Source {
    fn read(scenario: &str, is_text: bool) -> PyResult<Self> {
        if is_text {
            return Ok(Self { text: scenario.to_string(), file: "<toml>".into() });
        }
        let text =
            std::fs::read_to_string(scenario).map_err(|e| error(format!("{scenario}: cannot read scenario: {e}")))?;
        Ok(Self { text, file: scenario.to_string() })
    }

    fn load(&self, horizon: Option<f64>, overrides: &[String]) -> PyResult<Scenario> {
        load_scenario(&self.text, &self.file, horizon, overrides, "horizon").map_err(error)
    }
}

/// `formation sim`: runs the scenario into `out` (timeseries.csv,
/// summary.json, network.json with `[network]`, and the MCAP `record`);
/// returns why the run stopped early, or None.
#[pyfunction]
#[pyo3(signature = (scenario, is_text, out, horizon=None, overrides=Vec::new(), record=None, threads=1))]
#[allow(clippy::too_many_arguments)]
fn sim(
    py: Python<'_>,
    scenario: &str,
    is_text: bool,
    out: PathBuf,
    horizon: Option<f64>,
    overrides: Vec<String>,
    record: Option<PathBuf>,
    threads: usize,
) -> PyResult<Option<String>> {
    let source = Source::read(scenario, is_text)?;
    py.detach(move || {
        let scenario = source.load(horizon, &overrides)?;
        let opts = SimOptions { record: record.as_deref(), threads };
        let outcome = run_sim(&scenario, &out, &opts, &mut |_| {}).map_err(error)?;
        Ok(outcome.failure)
    })
}

/// `formation check`: validates the scenario; returns what the CLI prints
/// as a dict (warnings included), or raises with the validation error.
#[pyfunction]
#[pyo3(signature = (scenario, is_text, horizon=None, overrides=Vec::new()))]
fn check<'py>(
    py: Python<'py>,
    scenario: &str,
    is_text: bool,
    horizon: Option<f64>,
    overrides: Vec<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let s = Source::read(scenario, is_text)?.load(horizon, &overrides)?;
    let d = PyDict::new(py);
    d.set_item("name", &s.raw.name)?;
    d.set_item("run", s.run.as_str())?;
    d.set_item("agents", s.agent_count())?;
    d.set_item("dim", s.dim())?;
    let edges: Vec<(usize, usize)> = s.graph.edges().iter().map(|&(i, j)| (i + 1, j + 1)).collect();
    d.set_item("edges", edges)?;
    d.set_item("steps", s.steps)?;
    d.set_item("control_period", s.control_period())?;
    d.set_item("horizon", s.horizon())?;
    d.set_item("sigma_star", s.sigma_star)?;
    d.set_item("network", s.network.is_some())?;
    d.set_item("warnings", s.warnings().iter().map(ToString::to_string).collect::<Vec<_>>())?;
    Ok(d)
}

/// `formation sweep --runs N`: the seeded robustness sweep into `out`
/// (sweep.csv, sweep.png); returns (successes, runs, the path of sweep.csv).
#[pyfunction]
#[pyo3(signature = (scenario, is_text, out, runs, seed=None, horizon=None, overrides=Vec::new(), threads=None,
    pos_range=None, vel_range=None, delay_max=None, param_range=None, keep_delays=false, success_ade=None,
    success_sigma=None))]
#[allow(clippy::too_many_arguments)]
fn sweep(
    py: Python<'_>,
    scenario: &str,
    is_text: bool,
    out: PathBuf,
    runs: usize,
    seed: Option<u64>,
    horizon: Option<f64>,
    overrides: Vec<String>,
    threads: Option<usize>,
    pos_range: Option<f64>,
    vel_range: Option<f64>,
    delay_max: Option<f64>,
    param_range: Option<f64>,
    keep_delays: bool,
    success_ade: Option<f64>,
    success_sigma: Option<f64>,
) -> PyResult<(usize, usize, PathBuf)> {
    let source = Source::read(scenario, is_text)?;
    py.detach(move || {
        let scenario = source.load(horizon, &overrides)?;
        let defaults = SweepOptions::new(runs, seed.unwrap_or(scenario.raw.seed));
        let base = SweepRanges::default();
        let opts = SweepOptions {
            threads,
            ranges: SweepRanges {
                pos_range: pos_range.unwrap_or(base.pos_range),
                vel_range: vel_range.unwrap_or(base.vel_range),
                delay_max,
                param_range: param_range.unwrap_or(base.param_range),
                keep_delays,
            },
            success_ade: success_ade.unwrap_or(defaults.success_ade),
            success_sigma: success_sigma.unwrap_or(defaults.success_sigma),
            ..defaults
        };
        let report = formation_report::sweep(&scenario, &opts, &out, &|_, _| {}).map_err(error)?;
        Ok((report.successes(), report.rows.len(), report.csv))
    })
}

/// The columns of a `timeseries.csv` (or any CSV of numbers with a `t`
/// column), in header order: (name, the column's f64 values as native
/// bytes), which numpy takes without a copy of each value through Python.
#[pyfunction]
fn read_timeseries<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyList>> {
    let ts = py.detach(|| TimeSeries::read(&path)).map_err(error)?;
    let columns = PyList::empty(py);
    for name in ts.names() {
        let values = ts.get(name).unwrap_or(&[]);
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
        columns.append((name, PyByteArray::new(py, &bytes)))?;
    }
    Ok(columns)
}

/// `formation plot FILE.mcap`'s first half: rebuilds the run directory of a
/// `sim`/`launch`/`plant --record` MCAP file into `out`, byte for byte.
#[pyfunction]
fn rebuild_mcap(py: Python<'_>, file: PathBuf, out: PathBuf) -> PyResult<()> {
    py.detach(|| formation_output::rebuild_from_mcap(&file, &out).map(drop)).map_err(error)
}

/// The file names the Python layer reads, from the crates that write them.
fn names(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("TIMESERIES_FILE", formation_output::TIMESERIES_FILE)?;
    m.add("SUMMARY_FILE", formation_output::SUMMARY_FILE)?;
    m.add("NETWORK_FILE", formation_report::sim::NETWORK_FILE)?;
    Ok(())
}

/// The Rust side's logs on stderr, filtered by `RUST_LOG` (default: warnings),
/// as the `formation` command prints them; once per process.
fn logs() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    logs();
    m.add("FormationError", m.py().get_type::<FormationError>())?;
    m.add_function(wrap_pyfunction!(sim, m)?)?;
    m.add_function(wrap_pyfunction!(check, m)?)?;
    m.add_function(wrap_pyfunction!(sweep, m)?)?;
    m.add_function(wrap_pyfunction!(read_timeseries, m)?)?;
    m.add_function(wrap_pyfunction!(rebuild_mcap, m)?)?;
    m.add_function(wrap_pyfunction!(agent::run_agent, m)?)?;
    names(m)?;
    Ok(())
}
