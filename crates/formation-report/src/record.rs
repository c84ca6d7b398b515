//! Recording in-process runs: metrics and summary always, and optionally a run
//! directory (`timeseries.csv` + `summary.json`) in the layout `formation sim`
//! writes, so `plot` reads both alike.
//!
//! The CSV writer mirrors `formation-runtime`'s `output::RunRecorder` column for
//! column and float for float (shortest round-trip formatting); this crate does
//! not depend on the runtime (Zenoh). `docs/reproduction.md` records the check
//! that the two write identical bytes.

use crate::error::{io, ReportError, Result};
use formation_core::controller::{ControlLaw, ControllerKind};
use formation_core::engine::Engine;
use formation_core::metrics::Summary;
use formation_core::scenario::Scenario;
use serde::Serialize;
use std::path::Path;

pub use formation_output::{SUMMARY_FILE, TIMESERIES_FILE};

/// The `timeseries.csv` header of a scenario, the same as `formation sim`'s.
pub use formation_core::table::csv_header;

/// The recorder of `formation sim`, shared (see `formation-output`).
pub use formation_output::RunRecorder as Recorder;

/// The settings of a run that `plot` and readers of `summary.json` need.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSettings {
    /// `distance` (Method 1) or `displacement` (Method 2).
    pub kind: String,
    /// `proof` or `printed`.
    pub law: String,
    /// ε of tanh(s/ε); 0 = exact sgn.
    pub sign_eps: f64,
    /// Υ_i delay-compensation terms on.
    pub delay_compensation: bool,
    /// RBF tuning on.
    pub nn_enabled: bool,
}

impl RunSettings {
    /// The settings of a scenario.
    pub fn of(scenario: &Scenario) -> Self {
        let c = &scenario.raw.controller;
        Self {
            kind: kind_name(c.kind).to_string(),
            law: law_name(c.law).to_string(),
            sign_eps: c.sign_eps,
            delay_compensation: c.delay_compensation,
            nn_enabled: scenario.raw.nn.enabled,
        }
    }
}

/// The scenario-file spelling of a controller kind.
pub fn kind_name(kind: ControllerKind) -> &'static str {
    match kind {
        ControllerKind::Distance => "distance",
        ControllerKind::Displacement => "displacement",
    }
}

/// The scenario-file spelling of a control law.
pub fn law_name(law: ControlLaw) -> &'static str {
    match law {
        ControlLaw::Proof => "proof",
        ControlLaw::Printed => "printed",
    }
}

/// `summary.json` of a run directory written by this crate. Its `metrics`,
/// `scenario`, `run`, `agents`, `edges`, `control_period` and `failure` fields
/// are those of `formation sim`'s file; `label`, `leader` and `controller` are extra.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummaryFile<'a> {
    /// Scenario name.
    pub scenario: &'a str,
    /// Run id.
    pub run: &'a str,
    /// Name of the variant (e.g. `method-1-distance`), used as the legend label by `plot`.
    pub label: &'a str,
    /// 1-based id of the agent that tracks the target (p_r = p_leader + e_r).
    pub leader: u32,
    /// Agents.
    pub agents: usize,
    /// Edges.
    pub edges: usize,
    /// Control period, s.
    pub control_period: f64,
    /// Controller settings of the run.
    pub controller: RunSettings,
    /// Metrics.
    pub metrics: &'a Summary,
    /// Present when the run stopped early.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
}

/// Writes `dir/summary.json`.
pub fn write_summary(dir: &Path, summary: &RunSummaryFile<'_>) -> Result<()> {
    let path = dir.join(SUMMARY_FILE);
    let text = serde_json::to_string_pretty(summary)
        .map_err(|e| ReportError::Csv { path: path.clone(), message: e.to_string() })?;
    std::fs::write(&path, text + "\n").map_err(io(&path))
}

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
    let failure = engine.run(&mut rec, &mut |_, _| {}).err().map(|e| e.to_string());
    let summary = rec.finish().map_err(|e| ReportError::Output(e.to_string()))?;
    if let Some(d) = dir {
        write_summary(
            d,
            &RunSummaryFile {
                scenario: &scenario.raw.name,
                run: &scenario.run,
                label,
                leader: scenario.leader_agent(),
                agents: scenario.agent_count(),
                edges: scenario.graph.edge_count(),
                control_period: scenario.control_period(),
                controller: RunSettings::of(scenario),
                metrics: &summary,
                failure: failure.clone(),
            },
        )?;
    }
    Ok(RunOutcome { summary, failure })
}
