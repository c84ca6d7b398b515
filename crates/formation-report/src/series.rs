//! Reading a run directory: `timeseries.csv` (as written by `formation sim`,
//! `formation launch` or [`crate::record`]) and, when present, `summary.json`.

use crate::error::{io, ReportError, Result};
use crate::record::{SUMMARY_FILE, TIMESERIES_FILE};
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
}

impl RunMeta {
    /// Reads `dir/summary.json`; a missing file gives the empty meta, a file that
    /// is not JSON is an error naming it.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(SUMMARY_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            Err(e) => return Err(ReportError::Io { path, cause: e }),
        };
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ReportError::Csv { path: path.clone(), message: format!("not JSON: {e}") })?;
        let s = |v: Option<&serde_json::Value>| v.and_then(|x| x.as_str()).map(str::to_string);
        let metrics = v.get("metrics");
        Ok(Self {
            label: s(v.get("label")),
            kind: s(v.get("controller").and_then(|c| c.get("kind"))),
            leader: v.get("leader").and_then(|x| x.as_u64()).and_then(|x| u32::try_from(x).ok()),
            sigma_star: metrics.and_then(|m| m.get("sigma_star")).and_then(|x| x.as_f64()),
            transient: metrics.and_then(|m| m.get("transient")).and_then(|x| x.as_f64()),
            scenario: s(v.get("scenario")),
        })
    }
}

impl TimeSeries {
    /// Reads `dir/timeseries.csv`.
    pub fn read_dir(dir: &Path) -> Result<Self> {
        Self::read(&dir.join(TIMESERIES_FILE))
    }

    /// Reads a `timeseries.csv` file. Every value must parse as a float
    /// (`NaN` and `inf` included); rows must have as many fields as the header.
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
                let v: f64 = field.trim().parse().map_err(|_| ReportError::Csv {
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
