#![warn(missing_docs)]
//! Result files of a run: `timeseries.csv` and `summary.json`.
//!
//! `formation sim`, the plant process of `formation launch` and the report
//! crate's `compare` and `sweep` all record through [`RunRecorder`], so they
//! write the same bytes. Floats are
//! printed with Rust's shortest round-trip formatting, so a row is a pure
//! function of the step's values.
//!
//! - [`table`]: the columns and rows of `timeseries.csv`.
//! - [`summary`]: `summary.json`, written from a [`SummaryFile`] and read back
//!   as a [`RunSummary`] by [`read_summary`].

mod decimal;
pub mod mcap;
pub mod scene;
pub mod summary;
pub mod table;

use formation_core::engine::{Sink, SinkError};
use formation_core::messages::{AgentControl, AgentState};
use formation_core::metrics::{MetricsCalculator, Sample, Summary, SummaryBuilder};
use formation_core::scenario::Scenario;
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
    /// A file exists but does not parse (not JSON, or not the shape of `summary.json`).
    #[error("{}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line and column (or the missing field).
        message: String,
    },
}

/// The CSV header for a scenario (see [`table::csv_header`]).
pub use table::csv_header;

pub use summary::{
    read_summary, write_summary, ControllerSettings, DropCounters, Injected, InputAges, Integrity, Performance,
    Quantiles, Realtime, RunSettings, RunSummary, SlowestInput, SummaryFile, TickScheduling, DEFAULT_OVERRUN_LIMIT,
};

/// The open `timeseries.csv` of a recorder.
#[derive(Debug)]
struct CsvFile {
    out: BufWriter<File>,
    path: PathBuf,
    line: String,
    rows: u64,
    /// The edges of its `e_i_j` columns.
    edges: Vec<(usize, usize)>,
    /// Columns before the first `e_i_j`.
    edges_at: usize,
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
    mcap: Option<mcap::McapRecorder>,
    metrics: Option<formation_core::metrics::StepMetrics>,
    /// The scenario as JSON, for an MCAP recording to carry (set by [`RunRecorder::create`]).
    scenario_json: Option<String>,
}

impl RunRecorder {
    /// A recorder that keeps only the summary (sweeps).
    pub fn summary_only(scenario: &Scenario) -> Self {
        let o = &scenario.raw.output;
        Self {
            calc: MetricsCalculator::for_scenario(scenario, o.sigma_min),
            summary: SummaryBuilder::new(scenario.control_period(), o.transient, scenario.sigma_star),
            csv: None,
            record_every: o.record_every,
            last_step: scenario.steps,
            last: None,
            mcap: None,
            metrics: None,
            scenario_json: None,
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
        let edges = scenario.timeline.as_ref().map_or(scenario.graph.edges(), |t| t.edges.as_slice()).to_vec();
        let edges_at = 2 + 3 * scenario.agent_count() * scenario.dim();
        rec.csv = Some(CsvFile { out, path, line: String::with_capacity(4096), rows: 0, edges, edges_at });
        rec.scenario_json = serde_json::to_string(&scenario.raw).ok();
        Ok(rec)
    }

    /// The run changed its scenario from the next step on (`launch
    /// --on-loss continue` removed a dead agent, an operator's event): the
    /// metrics follow its epochs, and when its columns differ from the
    /// CSV's (a join added an agent, a repair an edge, a re-resolved later
    /// event moved some), the rows so far are rewritten in the new columns, so the file is the one `sim`
    /// of the changed scenario writes. The rows so far are all of steps
    /// before the change, where a column the new scenario lacks is empty.
    pub fn reschedule(&mut self, scenario: &Scenario) -> Result<(), OutputError> {
        fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
            move |cause| OutputError::Io { path: path.to_path_buf(), cause }
        }
        self.calc.set_timeline(scenario.timeline.clone());
        if let Some(rec) = &mut self.mcap {
            rec.reschedule(scenario)?;
        }
        let Some(c) = &mut self.csv else {
            return Ok(());
        };
        let edges = scenario.timeline.as_ref().map_or(scenario.graph.edges(), |t| t.edges.as_slice());
        let edges_at = 2 + 3 * scenario.agent_count() * scenario.dim();
        if edges == c.edges.as_slice() && edges_at == c.edges_at {
            return Ok(());
        }
        c.out.flush().map_err(io(&c.path))?;
        let text = std::fs::read_to_string(&c.path).map_err(io(&c.path))?;
        // Column by column name: an agent a join added, an edge a repair
        // added, a later repair's edges in another order.
        let mut new = table::csv_header(scenario);
        let mut lines = text.lines();
        let old_cols: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
        let from: Vec<Option<usize>> =
            new.trim_end().split(',').map(|name| old_cols.iter().position(|o| *o == name)).collect();
        let dropped: Vec<usize> = (0..old_cols.len()).filter(|o| !from.contains(&Some(*o))).collect();
        for (n, line) in lines.enumerate() {
            let cells: Vec<&str> = line.split(',').collect();
            if cells.len() != old_cols.len() || dropped.iter().any(|&o| !cells[o].is_empty()) {
                let cause = std::io::Error::other(format!(
                    "line {}: the run's new columns do not fit the rows written so far",
                    n + 2
                ));
                return Err(OutputError::Io { path: c.path.clone(), cause });
            }
            let row: Vec<&str> = from.iter().map(|o| o.map_or("", |o| cells[o])).collect();
            new.push_str(&row.join(","));
            new.push('\n');
        }
        let tmp = c.path.with_extension("csv.tmp");
        std::fs::write(&tmp, new).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &c.path).map_err(io(&c.path))?;
        let file = std::fs::OpenOptions::new().append(true).open(&c.path).map_err(io(&c.path))?;
        c.out = BufWriter::with_capacity(1 << 16, file);
        c.edges = edges.to_vec();
        c.edges_at = edges_at;
        Ok(())
    }

    /// ADE and σ_min of the last recorded step (for progress reports).
    pub fn last_ade_sigma(&self) -> Option<(f64, f64)> {
        self.last
    }

    /// CSV rows written so far.
    pub fn rows(&self) -> u64 {
        self.csv.as_ref().map_or(0, |c| c.rows)
    }

    /// Writes every complete row so far to the file (the plant calls it on a
    /// short timer, so a `kill -9` loses at most the last few milliseconds).
    pub fn flush(&mut self) -> Result<(), OutputError> {
        if let Some(c) = &mut self.csv {
            c.out.flush().map_err(|cause| OutputError::Io { path: c.path.clone(), cause })?;
        }
        Ok(())
    }

    /// Records every step's messages into the MCAP file `path` too (see
    /// [`mcap::McapRecorder`]), on the keys of run `run`, with the scene of
    /// `scenario` for Foxglove's 3-D panel.
    pub fn record_mcap(&mut self, path: &Path, run: &str, scenario: &Scenario) -> Result<(), OutputError> {
        let scene = mcap::SceneChannel::of(scenario);
        let mut rec = mcap::McapRecorder::create(path, run, scenario.agent_count(), Some(scene))?;
        if let Some(json) = &self.scenario_json {
            rec.write_scenario(json)?;
        }
        self.mcap = Some(rec);
        Ok(())
    }

    /// Flushes the CSV (every complete row reaches the file), closes the
    /// MCAP recording if any, and returns the summary.
    pub fn finish(mut self) -> Result<Summary, OutputError> {
        if let Some(rec) = self.mcap.take() {
            rec.finish()?;
        }
        if let Some(mut c) = self.csv {
            c.out.flush().map_err(|cause| OutputError::Io { path: c.path.clone(), cause })?;
        }
        Ok(self.summary.finish())
    }
}

impl Sink for RunRecorder {
    fn record(&mut self, sample: &Sample<'_>) -> Result<(), SinkError> {
        // One StepMetrics kept across steps: no allocation per step.
        let m = match self.metrics.take() {
            Some(mut m) => {
                self.calc.eval_into(sample, &mut m);
                m
            }
            None => self.calc.eval(sample),
        };
        let result = self.record_metrics(sample, &m);
        self.metrics = Some(m);
        result
    }
}

impl RunRecorder {
    fn record_metrics(
        &mut self,
        sample: &Sample<'_>,
        m: &formation_core::metrics::StepMetrics,
    ) -> Result<(), SinkError> {
        if let Some(epoch) = self.calc.epoch() {
            self.summary.set_sigma_star(Some(epoch.sigma_star));
        }
        self.summary.add(sample, m);
        self.last = Some((m.ade, m.sigma_min));
        if let Some(rec) = &mut self.mcap {
            // Every step, whatever `record_every` keeps in the CSV.
            rec.record(sample, m).map_err(|e| SinkError(e.to_string()))?;
        }
        let Some(c) = &mut self.csv else {
            return Ok(());
        };
        if !table::is_recorded(sample.step, self.record_every, self.last_step) {
            return Ok(());
        }
        let events = self.calc.epoch().zip(self.calc.timeline());
        table::format_row(&mut c.line, sample, m, events);
        c.out.write_all(c.line.as_bytes()).map_err(|e| SinkError(format!("{}: {e}", c.path.display())))?;
        c.rows += 1;
        Ok(())
    }
}

/// Rebuilds a run directory (`timeseries.csv`, `summary.json`) from an MCAP
/// recording of `sim`, `launch` or `plant --record`: the scenario it carries
/// and every step's states, controls and broadcast go through the same
/// [`RunRecorder`] as the run did, so the CSV is the run's, byte for byte.
/// Errors name the file: not MCAP, no scenario (a `formation record` file
/// carries none), a step with a missing message, a value that is not a
/// finite number (`null` in JSON).
pub fn rebuild_from_mcap(file: &Path, out: &Path) -> Result<Summary, OutputError> {
    let parse = |message: String| OutputError::Parse { path: file.to_path_buf(), message };
    let (scenario, steps) = mcap::read_run(file)?;
    let n = scenario.agent_count();
    let mut rec = RunRecorder::create(&scenario, out)?;
    let arrivals = scenario.arrivals();
    for (k, mut step) in steps.into_iter().enumerate() {
        let k = k as u64;
        // An agent a live join added was not on the wire before: it was at
        // its p0 with the plant's zero control, as the run recorded it.
        let t = step.states.values().next().map_or(0.0, |s| s.t);
        for &(agent, _) in arrivals.iter().filter(|&&(_, j)| k < j) {
            let a = &scenario.agents[agent as usize - 1];
            let frozen = || AgentState { step: k, t, agent, p: a.p0.clone(), v: a.v0.clone() };
            step.states.entry(agent).or_insert_with(frozen);
            step.controls.entry(agent).or_insert_with(|| AgentControl::zero(k, agent, scenario.dim()));
        }
        let (Some(broadcast), true, true) = (&step.broadcast, step.states.len() == n, step.controls.len() == n) else {
            return Err(parse(format!(
                "step {k}: {} of {n} states, {} of {n} controls, {} broadcast: the recording is incomplete",
                step.states.len(),
                step.controls.len(),
                if step.broadcast.is_some() { "a" } else { "no" }
            )));
        };
        let states: Vec<_> = step.states.into_values().collect();
        let controls: Vec<_> = step.controls.into_values().collect();
        let sample = Sample { step: k, t: states[0].t, states: &states, broadcast, controls: &controls };
        rec.record(&sample).map_err(|e| parse(format!("step {k}: {e}")))?;
    }
    let summary = rec.finish()?;
    write_summary(out, &SummaryFile::new(&scenario, &summary, "mcap", 0.0))?;
    Ok(summary)
}
