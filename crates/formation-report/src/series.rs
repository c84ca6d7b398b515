//! Reading a run directory: `timeseries.csv` (as written by `formation sim`,
//! `formation launch` or [`crate::record`]) and, when present, `summary.json`.

use crate::error::{io, ReportError, Result};
use crate::record::TIMESERIES_FILE;
use formation_output::{OutputError, RunSummary};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The columns of a `timeseries.csv`, by name.
#[derive(Debug, Clone)]
pub struct TimeSeries {
    path: PathBuf,
    names: Vec<String>,
    index: HashMap<String, usize>,
    columns: Vec<Vec<f64>>,
}

/// What a run's `summary.json` says that the figures use; every field is optional
/// (a run directory without the file still plots).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunMeta {
    /// Variant name (written by [`crate::compare()`]).
    pub label: Option<String>,
    /// `distance` or `displacement` (written by [`crate::compare()`]).
    pub kind: Option<String>,
    /// 1-based id of the agent that tracks the target.
    pub leader: Option<u32>,
    /// σ* of the desired shape.
    pub sigma_star: Option<f64>,
    /// Start of the "after transient" window, s.
    pub transient: Option<f64>,
    /// Scenario name.
    pub scenario: Option<String>,
    /// Scenario events applied: their time t = step · Δ and a label.
    pub events: Vec<(f64, String)>,
}

impl RunMeta {
    /// Reads `dir/summary.json` (with [`formation_output::read_summary`]); a
    /// missing file gives the empty meta, a file that does not parse is an
    /// error naming it.
    pub fn read(dir: &Path) -> Result<Self> {
        match formation_output::read_summary(dir) {
            Ok(summary) => Ok(summary.as_ref().map(Self::from).unwrap_or_default()),
            Err(OutputError::Io { path, cause }) => Err(ReportError::Io { path, cause }),
            Err(OutputError::Parse { path, message }) => Err(ReportError::Csv { path, message }),
        }
    }
}

impl From<&RunSummary> for RunMeta {
    fn from(s: &RunSummary) -> Self {
        Self {
            label: s.label.clone(),
            kind: Some(s.controller.kind.clone()),
            leader: Some(s.leader),
            sigma_star: s.metrics.sigma_star,
            // `null` in the file reads as NaN: no transient given.
            transient: Some(s.metrics.transient).filter(|t| t.is_finite()),
            scenario: Some(s.scenario.clone()),
            events: s
                .events
                .iter()
                .flatten()
                .map(|e| (e.step as f64 * s.control_period, e.label()))
                .filter(|(t, _)| t.is_finite())
                .collect(),
        }
    }
}

impl TimeSeries {
    /// Reads `dir/timeseries.csv`.
    pub fn read_dir(dir: &Path) -> Result<Self> {
        Self::read(&dir.join(TIMESERIES_FILE))
    }

    /// Reads a `timeseries.csv` file. Every value must parse as a float
    /// (`NaN` and `inf` included) or be empty (read as NaN: absent); rows
    /// must have as many fields as the header.
    pub fn read(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(io(path))?;
        let mut reader =
            csv::ReaderBuilder::new().has_headers(true).flexible(false).from_reader(std::io::BufReader::new(file));
        let csv_err = |e: csv::Error| ReportError::Csv { path: path.to_path_buf(), message: e.to_string() };
        let names: Vec<String> = reader.headers().map_err(csv_err)?.iter().map(|h| h.trim().to_string()).collect();
        if names.is_empty() || names.iter().all(String::is_empty) {
            return Err(ReportError::Csv { path: path.to_path_buf(), message: "empty header".into() });
        }
        let mut index = HashMap::with_capacity(names.len());
        for (k, n) in names.iter().enumerate() {
            if index.insert(n.clone(), k).is_some() {
                return Err(ReportError::Csv {
                    path: path.to_path_buf(),
                    message: format!("column {n:?} appears twice in the header"),
                });
            }
        }
        let mut columns: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
        let mut record = csv::StringRecord::new();
        while reader.read_record(&mut record).map_err(csv_err)? {
            let line = record.position().map_or(0, |p| p.line());
            for (k, field) in record.iter().enumerate() {
                // Empty: no value at this step (with scenario events, an
                // agent or an edge not in the formation), drawn as a gap.
                let field = field.trim();
                if field.is_empty() {
                    columns[k].push(f64::NAN);
                    continue;
                }
                let v: f64 = field.parse().map_err(|_| ReportError::Csv {
                    path: path.to_path_buf(),
                    message: format!("line {line}, column {}: {field:?} is not a number", names[k]),
                })?;
                columns[k].push(v);
            }
        }
        let ts = Self { path: path.to_path_buf(), names, index, columns };
        ts.column("t", "the time axis")?;
        Ok(ts)
    }

    /// The file read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.columns.first().map_or(0, Vec::len)
    }

    /// Column names in header order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// A column by name, if present.
    pub fn get(&self, name: &str) -> Option<&[f64]> {
        self.index.get(name).map(|&k| self.columns[k].as_slice())
    }

    /// A column by name; `why` says what it is needed for in the error.
    pub fn column(&self, name: &str, why: &str) -> Result<&[f64]> {
        self.get(name).ok_or_else(|| ReportError::MissingColumn {
            path: self.path.clone(),
            column: name.to_string(),
            why: why.to_string(),
        })
    }

    /// The time column.
    pub fn t(&self) -> &[f64] {
        self.get("t").unwrap_or(&[])
    }

    /// Number of agents: the `p<i>_x` columns present, counted from 1.
    pub fn agent_count(&self) -> usize {
        (1..).take_while(|i| self.index.contains_key(&format!("p{i}_x"))).count()
    }

    /// Space dimension from the `p1_<axis>` columns (2 or 3; 0 if no agents).
    pub fn dim(&self) -> usize {
        ["x", "y", "z"].iter().take_while(|a| self.index.contains_key(&format!("p1_{a}"))).count()
    }

    /// Edges (1-based pairs) from the `e_<i>_<j>` column names, in header order.
    pub fn edges(&self) -> Vec<(u32, u32)> {
        self.names
            .iter()
            .filter_map(|n| {
                let rest = n.strip_prefix("e_")?;
                let (i, j) = rest.split_once('_')?;
                Some((i.parse().ok()?, j.parse().ok()?))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_meta_of_a_missing_summary_is_empty_and_of_a_bad_one_an_error_naming_it() {
        let dir = std::env::temp_dir().join(format!("formation-report-meta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let _ = std::fs::remove_file(dir.join(crate::record::SUMMARY_FILE));
        assert_eq!(RunMeta::read(&dir).unwrap(), RunMeta::default());
        let path = dir.join(crate::record::SUMMARY_FILE);
        std::fs::write(&path, "{ not json").unwrap();
        let e = RunMeta::read(&dir).unwrap_err();
        assert!(matches!(&e, ReportError::Csv { path: p, .. } if *p == path), "{e}");
        assert!(e.to_string().contains("not JSON"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
