//! `formation sim` as a library call: a scenario loaded with its `--set`
//! settings and an optional horizon, then run in-process into a run
//! directory. The CLI prints around [`run_sim`]; the Python package
//! (`crates/formation-py`) calls the same two functions, so both write the
//! same files and report the same errors.

use crate::error::{ReportError, Result};
use formation_core::engine::Engine;
use formation_core::metrics::Summary;
use formation_core::network::AsyncEngine;
use formation_core::scenario::Scenario;
use formation_output::{RunRecorder, SummaryFile};
use std::path::Path;
use std::time::Instant;

/// The link counters and input ages of a `sim` over a modelled network.
pub const NETWORK_FILE: &str = "network.json";

/// Validates scenario `text` (named `file` in errors) with its `sets`
/// (`KEY=VALUE`, as `--set`), its horizon replaced by `horizon` when given.
/// A bad horizon is reported under `horizon_name` (the CLI's `--horizon`).
pub fn load_scenario(
    text: &str,
    file: &str,
    horizon: Option<f64>,
    sets: &[String],
    horizon_name: &str,
) -> Result<Scenario> {
    let mut raw = Scenario::from_toml_with(text, file, sets).map_err(ReportError::Invalid)?.raw;
    let Some(h) = horizon else { return Scenario::from_raw(raw, file).map_err(ReportError::Invalid) };
    let bad = |message: String| ReportError::InvalidOption {
        option: horizon_name.to_string(),
        value: h.to_string(),
        message,
    };
    if !(h.is_finite() && h > 0.0) {
        return Err(bad("must be a positive number of seconds".into()));
    }
    raw.time.horizon = h;
    Scenario::from_raw(raw, file).map_err(|e| {
        if e.field == "time.horizon" {
            bad(e.message)
        } else {
            ReportError::Invalid(e)
        }
    })
}

/// How to run a [`run_sim`].
#[derive(Debug, Clone)]
pub struct SimOptions<'a> {
    /// Also write an MCAP recording of every message of every step here.
    pub record: Option<&'a Path>,
    /// Worker threads of the lockstep engine (at least 1; 1 with
    /// `[network]`); the bytes do not depend on it.
    pub threads: usize,
}

/// What a [`run_sim`] did.
#[derive(Debug, Clone)]
pub struct SimOutcome {
    /// Headline metrics (of the steps recorded before a failure, if any).
    pub summary: Summary,
    /// Rows written to `timeseries.csv`.
    pub rows: u64,
    /// Wall time of the run, s.
    pub wall_seconds: f64,
    /// Why the run stopped early, if it did (the files hold the steps before).
    pub failure: Option<String>,
}

/// Runs `scenario` in-process into `out` (`timeseries.csv`, `summary.json`,
/// and `network.json` for a scenario with `[network]`), as `formation sim`:
/// the lockstep engine on `threads` threads, or the network model on one.
/// `progress(k)` is called with the step done. A run that stops early
/// still writes its files and is reported in [`SimOutcome::failure`]; an
/// `Err` is a bad option or a file that could not be written.
pub fn run_sim(
    scenario: &Scenario,
    out: &Path,
    opts: &SimOptions<'_>,
    progress: &mut dyn FnMut(u64),
) -> Result<SimOutcome> {
    let threads = opts.threads;
    let invalid = |message: String| ReportError::InvalidOption {
        option: "--threads".into(),
        value: threads.to_string(),
        message,
    };
    if threads < 1 {
        return Err(invalid("at least one thread".into()));
    }
    if threads > 1 && scenario.network.is_some() {
        return Err(invalid("the [network] model runs on one thread".into()));
    }
    let output = |e: formation_output::OutputError| ReportError::Output(e.to_string());
    let mut recorder = RunRecorder::create(scenario, out).map_err(output)?;
    if let Some(file) = opts.record {
        recorder.record_mcap(file, scenario.run.as_str(), scenario).map_err(output)?;
    }
    let start = Instant::now();
    let mut step = |k: u64, _| progress(k);
    // Lockstep, unless the scenario models its links ([network]).
    let (result, network) = match &scenario.network {
        None => (Engine::with_threads(scenario, threads).and_then(|mut e| e.run(&mut recorder, &mut step)), None),
        Some(spec) => match AsyncEngine::new(scenario, spec) {
            Err(e) => (Err(e), None),
            Ok(mut e) => {
                let r = e.run(&mut recorder, &mut step);
                (r, Some(e.stats()))
            }
        },
    };
    let wall_seconds = start.elapsed().as_secs_f64();
    if let Some(stats) = &network {
        let path = out.join(NETWORK_FILE);
        let text = serde_json::to_string_pretty(stats)
            .map_err(|e| ReportError::Output(format!("{}: {e}", path.display())))?
            + "\n";
        std::fs::write(&path, text).map_err(crate::error::io(&path))?;
    }
    let failure = result.err().map(|e| e.to_string());
    let rows = recorder.rows();
    let summary = recorder.finish().map_err(output)?;
    let file = SummaryFile { failure: failure.clone(), ..SummaryFile::new(scenario, &summary, "sim", wall_seconds) };
    formation_output::write_summary(out, &file).map_err(output)?;
    Ok(SimOutcome { summary, rows, wall_seconds, failure })
}
