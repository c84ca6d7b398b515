//! Recording in-process runs: metrics and summary always, and optionally a run
//! directory (`timeseries.csv` + `summary.json`) in the layout `formation sim`
//! writes, so `plot` reads both alike.
//!
//! The recorder is `formation-output`'s, the one `formation sim` and the plant
//! process use, so the bytes are the same by construction.

use crate::error::{ReportError, Result};
use formation_core::engine::Engine;
use formation_core::metrics::Summary;
use formation_core::scenario::Scenario;
use std::path::Path;

pub use formation_output::{SummaryFile, SUMMARY_FILE, TIMESERIES_FILE};

/// The `timeseries.csv` header of a scenario, the same as `formation sim`'s.
pub use formation_output::csv_header;

/// The recorder of `formation sim`, shared (see `formation-output`).
pub use formation_output::RunRecorder as Recorder;

/// Outcome of one in-process run.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// Headline metrics (of the steps recorded before a failure, if any).
    pub summary: Summary,
    /// Why the run stopped early, if it did.
    pub failure: Option<String>,
}

/// Runs `scenario` to its horizon in-process. With `dir`, writes the run
/// directory (`timeseries.csv`, `summary.json`) there, labelled `label`.
/// An engine error during the run is reported in [`RunOutcome::failure`];
/// an error building the engine or writing files is an `Err`.
pub fn run_scenario(scenario: &Scenario, label: &str, dir: Option<&Path>) -> Result<RunOutcome> {
    let mut engine =
        Engine::new(scenario).map_err(|e| ReportError::Engine { run: label.to_string(), message: e.to_string() })?;
    let mut rec = match dir {
        Some(d) => Recorder::create(scenario, d).map_err(|e| ReportError::Output(e.to_string()))?,
        None => Recorder::summary_only(scenario),
    };
    let start = std::time::Instant::now();
    let failure = engine.run(&mut rec, &mut |_, _| {}).err().map(|e| e.to_string());
    let wall = start.elapsed().as_secs_f64();
    let summary = rec.finish().map_err(|e| ReportError::Output(e.to_string()))?;
    if let Some(d) = dir {
        let file = SummaryFile {
            label: Some(label),
            failure: failure.clone(),
            ..SummaryFile::new(scenario, &summary, "compare", wall)
        };
        formation_output::write_summary(d, &file).map_err(|e| ReportError::Output(e.to_string()))?;
    }
    Ok(RunOutcome { summary, failure })
}
