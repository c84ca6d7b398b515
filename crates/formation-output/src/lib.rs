#![warn(missing_docs)]
//! Result files of a run: `timeseries.csv` and `summary.json`.
//!
//! `formation sim`, the plant process of `formation launch` and the report
//! crate's `compare` and `sweep` all record through [`RunRecorder`], so they
//! write the same bytes. Floats are
//! printed with Rust's shortest round-trip formatting, so a row is a pure
//! function of the step's values.

use formation_core::engine::{Sink, SinkError};
use formation_core::metrics::{MetricsCalculator, Sample, Summary, SummaryBuilder};
use formation_core::scenario::Scenario;
use formation_core::table;
use serde::Serialize;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// File name of the per-step table.
pub const TIMESERIES_FILE: &str = "timeseries.csv";
/// File name of the summary.
pub const SUMMARY_FILE: &str = "summary.json";

/// Errors writing results.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Could not create or write a file.
    #[error("{}: {cause}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause (in the message, not a `source`, so it is printed once).
        cause: std::io::Error,
    },
}

/// The CSV header for a scenario (see [`formation_core::table::csv_header`]).
pub use formation_core::table::csv_header;

/// The open `timeseries.csv` of a recorder.
#[derive(Debug)]
struct CsvFile {
    out: BufWriter<File>,
    path: PathBuf,
    line: String,
    rows: u64,
}

/// Records every step: metrics and summary always; with a directory, a CSV
/// row every `record_every` steps and at the last step.
#[derive(Debug)]
pub struct RunRecorder {
    calc: MetricsCalculator,
    summary: SummaryBuilder,
    csv: Option<CsvFile>,
    record_every: u64,
    last_step: u64,
    last: Option<(f64, f64)>,
}

impl RunRecorder {
    /// A recorder that keeps only the summary (sweeps).
    pub fn summary_only(scenario: &Scenario) -> Self {
        let o = &scenario.raw.output;
        Self {
            calc: MetricsCalculator::new(
                scenario.graph.clone(),
                scenario.distances.clone(),
                scenario.dim(),
                o.sigma_min,
            ),
            summary: SummaryBuilder::new(scenario.control_period(), o.transient, scenario.sigma_star),
            csv: None,
            record_every: o.record_every,
            last_step: scenario.steps,
            last: None,
        }
    }

    /// Creates `dir` (if needed) and `dir/timeseries.csv` with its header.
    pub fn create(scenario: &Scenario, dir: &Path) -> Result<Self, OutputError> {
        std::fs::create_dir_all(dir).map_err(|cause| OutputError::Io { path: dir.to_path_buf(), cause })?;
        let path = dir.join(TIMESERIES_FILE);
        let file = File::create(&path).map_err(|cause| OutputError::Io { path: path.clone(), cause })?;
        let mut out = BufWriter::with_capacity(1 << 16, file);
        out.write_all(table::csv_header(scenario).as_bytes())
            .map_err(|cause| OutputError::Io { path: path.clone(), cause })?;
        let mut rec = Self::summary_only(scenario);
        rec.csv = Some(CsvFile { out, path, line: String::with_capacity(4096), rows: 0 });
        Ok(rec)
    }

    /// ADE and σ_min of the last recorded step (for progress reports).
    pub fn last_ade_sigma(&self) -> Option<(f64, f64)> {
        self.last
    }

    /// CSV rows written so far.
    pub fn rows(&self) -> u64 {
        self.csv.as_ref().map_or(0, |c| c.rows)
    }

    /// Flushes the CSV (every complete row reaches the file) and returns the summary.
    pub fn finish(self) -> Result<Summary, OutputError> {
        if let Some(mut c) = self.csv {
            c.out.flush().map_err(|cause| OutputError::Io { path: c.path.clone(), cause })?;
        }
        Ok(self.summary.finish())
    }
}

impl Sink for RunRecorder {
    fn record(&mut self, sample: &Sample<'_>) -> Result<(), SinkError> {
        let m = self.calc.eval(sample);
        self.summary.add(sample, &m);
        self.last = Some((m.ade, m.sigma_min));
        let Some(c) = &mut self.csv else {
            return Ok(());
        };
        if !table::is_recorded(sample.step, self.record_every, self.last_step) {
            return Ok(());
        }
        table::format_row(&mut c.line, sample, &m);
        c.out.write_all(c.line.as_bytes()).map_err(|e| SinkError(format!("{}: {e}", c.path.display())))?;
        c.rows += 1;
        Ok(())
    }
}

/// Wall-clock figures of a run; not part of the deterministic results.
#[derive(Debug, Clone, Serialize)]
pub struct Performance {
    /// Wall time of the stepping loop, seconds.
    pub wall_seconds: f64,
    /// Control steps per wall second.
    pub steps_per_second: f64,
    /// How the run was executed: "sim" (in-process), "launch" (processes over
    /// Zenoh) or "compare" (a row of `formation compare`, in-process).
    pub engine: String,
}

/// Counts of dropped wire messages (the plant reports its own in `summary.json`).
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct DropCounters {
    /// Payloads that did not decode, or whose encoding or dimension was wrong.
    pub malformed: u64,
    /// Messages for a step other than the one being assembled.
    pub wrong_step: u64,
    /// A second message for the same step and sender.
    pub duplicate: u64,
    /// Messages whose id field disagrees with their key.
    pub mismatched_id: u64,
    /// Data messages dropped because the process's inbox was full (a flood;
    /// liveliness events are never dropped); a genuine message lost this way
    /// makes the run fail on its step timeout instead of hanging.
    pub inbox_overflow: u64,
    /// A second, *different* message for the same step and sender: two
    /// publishers on one key (say two agents with the same `--id`). The first
    /// was used, so a non-zero count means the run's inputs were ambiguous.
    pub conflicting: u64,
}

impl DropCounters {
    /// Total dropped.
    pub fn total(&self) -> u64 {
        self.malformed + self.wrong_step + self.duplicate + self.mismatched_id + self.inbox_overflow + self.conflicting
    }
}

/// The controller settings of a run, as spelled in the scenario file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSettings {
    /// `distance` (Method 1) or `displacement` (Method 2).
    pub kind: &'static str,
    /// `proof` or `printed`.
    pub law: &'static str,
    /// ε of tanh(s/ε); 0 = exact sgn.
    pub sign_eps: f64,
    /// Υ_i delay-compensation terms on.
    pub delay_compensation: bool,
    /// RBF tuning on.
    pub nn_enabled: bool,
}

impl RunSettings {
    /// The settings of `scenario`.
    pub fn of(scenario: &Scenario) -> Self {
        use formation_core::controller::{ControlLaw, ControllerKind};
        let c = &scenario.raw.controller;
        Self {
            kind: match c.kind {
                ControllerKind::Distance => "distance",
                ControllerKind::Displacement => "displacement",
            },
            law: match c.law {
                ControlLaw::Proof => "proof",
                ControlLaw::Printed => "printed",
            },
            sign_eps: c.sign_eps,
            delay_compensation: c.delay_compensation,
            nn_enabled: scenario.raw.nn.enabled,
        }
    }
}

/// `summary.json`, the same shape for `sim`, `launch`, `compare` and `sweep`
/// run directories.
#[derive(Debug, Clone, Serialize)]
pub struct SummaryFile<'a> {
    /// Scenario name.
    pub scenario: &'a str,
    /// Run id.
    pub run: &'a str,
    /// Name of the variant (e.g. `method-1-distance` in `compare`), the legend label of `plot`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<&'a str>,
    /// 1-based id of the agent that tracks the target (p_r = p_leader + e_r).
    pub leader: u32,
    /// Agents.
    pub agents: usize,
    /// Edges.
    pub edges: usize,
    /// Control period, s.
    pub control_period: f64,
    /// Controller settings.
    pub controller: RunSettings,
    /// Metrics.
    pub metrics: &'a Summary,
    /// Wall-clock figures.
    pub performance: Performance,
    /// Present when the run stopped early: what happened.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    /// Wire messages the plant dropped (distributed runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dropped_messages: Option<DropCounters>,
}

impl<'a> SummaryFile<'a> {
    /// The summary of a run of `scenario` executed by `engine` ("sim", "launch",
    /// "compare") that took `wall_seconds`.
    pub fn new(scenario: &'a Scenario, metrics: &'a Summary, engine: &str, wall_seconds: f64) -> Self {
        Self {
            scenario: &scenario.raw.name,
            run: &scenario.run,
            label: None,
            leader: scenario.leader_agent(),
            agents: scenario.agent_count(),
            edges: scenario.graph.edge_count(),
            control_period: scenario.control_period(),
            controller: RunSettings::of(scenario),
            metrics,
            performance: Performance {
                wall_seconds,
                steps_per_second: metrics.steps as f64 / wall_seconds.max(1e-12),
                engine: engine.to_string(),
            },
            failure: None,
            dropped_messages: None,
        }
    }
}

/// Writes `dir/summary.json`.
pub fn write_summary(dir: &Path, summary: &SummaryFile<'_>) -> Result<(), OutputError> {
    let path = dir.join(SUMMARY_FILE);
    let text = serde_json::to_string_pretty(summary).expect("summary is plain data");
    std::fs::write(&path, text + "\n").map_err(|cause| OutputError::Io { path, cause })
}

#[cfg(test)]
mod tests {
    use super::*;
    use formation_core::engine::Engine;

    const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

    fn paper(horizon: f64) -> Scenario {
        let mut raw = Scenario::from_toml(PAPER, "paper-example2.toml").unwrap().raw;
        raw.time.horizon = horizon;
        Scenario::from_raw(raw, "paper-example2.toml").unwrap()
    }

    fn metrics_json(scenario: &Scenario, summary: &Summary) -> serde_json::Value {
        let file = SummaryFile::new(scenario, summary, "sim", 1.0);
        serde_json::to_value(&file).unwrap()["metrics"].clone()
    }

    #[test]
    fn a_run_shorter_than_the_transient_has_null_after_transient_metrics() {
        let s = paper(1.0);
        assert_eq!(s.raw.output.transient, 2.0);
        let mut rec = RunRecorder::summary_only(&s);
        Engine::new(&s).unwrap().run(&mut rec, &mut |_, _| {}).unwrap();
        let summary = rec.finish().unwrap();
        let m = metrics_json(&s, &summary);
        for key in [
            "mean_ade_after_transient",
            "max_ade_after_transient",
            "max_e_r_after_transient",
            "max_sigma_error_after_transient",
        ] {
            assert!(m[key].is_null(), "{key} = {} (no step after the transient)", m[key]);
        }
        assert_eq!(m["steps_after_transient"], 0);
        assert_eq!(m["all_finite"], true);
        assert!(m["final_ade"].is_f64() && m["min_separation"].is_f64(), "{m:#}");
        // The paper run first reaches ADE ≤ 0.01 m at about 0.5 s.
        assert!(m["first_time_ade_0_01"].is_f64(), "{m:#}");
        assert!(m.get("time_to_ade_0_01").is_none(), "the ambiguous old name is gone");
    }

    #[test]
    fn a_run_without_steps_claims_nothing() {
        let s = paper(0.5);
        let summary = RunRecorder::summary_only(&s).finish().unwrap();
        let m = metrics_json(&s, &summary);
        assert_eq!(m["steps"], 0);
        assert!(m["all_finite"].is_null(), "all_finite = {} with zero rows", m["all_finite"]);
        for key in ["mean_ade_after_transient", "max_ade_after_transient", "final_ade", "min_separation"] {
            assert!(m[key].is_null(), "{key} = {}", m[key]);
        }
    }
}
