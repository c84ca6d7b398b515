//! `formation sweep SCENARIO --param KEY=V1,V2,…`: the robustness sweep at
//! each value of one numeric scenario key.
//!
//! The caller builds one scenario per value (the file with `--set KEY=V`,
//! checked like the file); value v's runs k = 0..R−1 draw exactly the
//! perturbations of the plain sweep's runs k (the same seed and streams), so
//! the values differ by the key alone (common random numbers). Rows are
//! value-major, runs in index order: the files are a function of the
//! scenarios, the options and the seed, whatever the thread count.

use crate::error::{invalid, io, Result};
use crate::plot::{plot_param_sweep, ParamPoint, PlotOptions};
use crate::sweep::on_threads;
use crate::sweep::{criterion, run_one, sigma_checked, to_csv, SweepOptions, SweepRow, SWEEP_CSV, SWEEP_PNG};
use formation_core::scenario::Scenario;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// One key and the values a `--param` sweep gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamAxis {
    /// The dotted path, as `--set` takes it (`controller.k_c`, `agents.1.delay`).
    pub key: String,
    /// The values, ascending, without repeats: (as written, as a number).
    pub values: Vec<(String, f64)>,
}

impl ParamAxis {
    /// Parses `KEY=V1,V2,…`: every value a finite number (TOML's syntax:
    /// `100`, `0.5`, `1e-3`), at least one.
    pub fn parse(spec: &str) -> Result<Self> {
        let bad = |why: String| invalid("--param", spec, why);
        let Some((key, list)) = spec.split_once('=') else {
            return Err(bad("expected KEY=V1,V2,… (e.g. controller.k_c=10,30,100)".into()));
        };
        let key = key.trim();
        if key.is_empty() {
            return Err(bad("an empty KEY (a dotted path as for --set, e.g. controller.k_c)".into()));
        }
        let mut values: Vec<(String, f64)> = Vec::new();
        for text in list.split(',').map(str::trim) {
            if text.is_empty() {
                return Err(bad(format!("{key}: an empty value (give numbers separated by commas)")));
            }
            let number = toml::from_str::<toml::Table>(&format!("v = {text}"))
                .ok()
                .and_then(|t| match t.get("v") {
                    Some(toml::Value::Integer(i)) => Some(*i as f64),
                    Some(toml::Value::Float(f)) => Some(*f),
                    _ => None,
                })
                .filter(|v| v.is_finite());
            match number {
                Some(v) => values.push((text.to_string(), v)),
                None => {
                    return Err(bad(format!(
                        "{key}: {text:?} is not a number (--param sweeps a numeric key: finite numbers, \
                         e.g. 10,30,100 or 1e-3,2e-3)"
                    )))
                }
            }
        }
        values.sort_by(|a, b| a.1.total_cmp(&b.1));
        values.dedup_by(|a, b| a.1 == b.1);
        Ok(Self { key: key.to_string(), values })
    }

    /// The `--set` of value `i`: `KEY=V` as written.
    pub fn setting(&self, i: usize) -> String {
        format!("{}={}", self.key, self.values[i].0)
    }

    /// Refuses a key the robustness sweep itself draws: with drawn delays,
    /// `agents.N.delay` would be overwritten in every run.
    pub fn check(&self, opts: &SweepOptions) -> Result<()> {
        let last = self.key.rsplit(['.', ']']).find(|s| !s.is_empty()).unwrap_or("");
        let agent_key = self.key.starts_with("agents.") || self.key.starts_with("agents[");
        if agent_key && last == "delay" && !opts.ranges.keep_delays {
            return Err(invalid(
                "--param",
                &self.key,
                "the sweep draws every τ_i from U[0, --delay-max]: give --keep-delays to sweep a delay",
            ));
        }
        Ok(())
    }
}

/// Result of [`param_sweep`].
#[derive(Debug, Clone)]
pub struct ParamSweepReport {
    /// The key and its values.
    pub axis: ParamAxis,
    /// Per value, in the axis' order, its runs in run order.
    pub rows: Vec<Vec<SweepRow>>,
    /// Success threshold on the final ADE (m).
    pub success_ade: f64,
    /// Whether success checks σ_min (every value's scenario has σ* and computes σ_min).
    pub sigma_checked: bool,
    /// Success threshold on the final |σ_min − σ*|.
    pub success_sigma: f64,
    /// `sweep.csv`.
    pub csv: PathBuf,
    /// `sweep.png`.
    pub png: PathBuf,
}

impl ParamSweepReport {
    /// Runs of value `i` that succeeded.
    pub fn successes(&self, i: usize) -> usize {
        self.rows[i].iter().filter(|r| r.success).count()
    }

    /// The success criterion in words.
    pub fn criterion(&self) -> String {
        criterion(self.success_ade, self.sigma_checked.then_some(self.success_sigma), false)
    }
}

/// Runs the robustness sweep of `opts` on `scenarios[i]`, the scenario at
/// `axis.values[i]`, and writes `out_dir/sweep.csv` (the plain sweep's
/// columns after one named by the key) and `out_dir/sweep.png` (final ADE
/// and success rate against the value). `progress(done, total)` is called
/// from worker threads as runs finish.
pub fn param_sweep(
    axis: &ParamAxis,
    scenarios: &[Scenario],
    opts: &SweepOptions,
    out_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<ParamSweepReport> {
    if scenarios.len() != axis.values.len() || scenarios.is_empty() {
        return Err(invalid("--param", &axis.key, "one scenario per value is needed"));
    }
    axis.check(opts)?;
    let bounds = scenarios
        .iter()
        .zip(&axis.values)
        .map(|(s, (text, _))| {
            opts.validate(s).map_err(|e| invalid("--param", format!("{}={text}", axis.key), e.to_string()))
        })
        .collect::<Result<Vec<f64>>>()?;
    let (r, total) = (opts.runs, opts.runs * scenarios.len());
    let done = AtomicUsize::new(0);
    progress(0, total);
    let work = || -> Vec<Result<SweepRow>> {
        (0..total)
            .into_par_iter()
            .map(|j| {
                let (v, k) = (j / r, j % r);
                let row = run_one(&scenarios[v], opts, bounds[v], k);
                progress(done.fetch_add(1, Ordering::SeqCst) + 1, total);
                row
            })
            .collect()
    };
    let results = on_threads(opts.threads, work)?;
    let flat = results.into_iter().collect::<Result<Vec<_>>>()?;
    let rows: Vec<Vec<SweepRow>> = flat.chunks(r).map(<[SweepRow]>::to_vec).collect();
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let csv = out_dir.join(SWEEP_CSV);
    let values: Vec<String> = axis.values.iter().map(|(_, v)| v.to_string()).collect();
    let mut text = String::new();
    for (i, (s, rows)) in scenarios.iter().zip(&rows).enumerate() {
        let part = to_csv(s, rows);
        let mut lines = part.lines();
        let header = lines.next().unwrap_or_default();
        if i == 0 {
            text.push_str(&format!("{},{header}\n", csv_name(&axis.key)));
        }
        for line in lines {
            text.push_str(&format!("{},{line}\n", values[i]));
        }
    }
    std::fs::write(&csv, text).map_err(io(&csv))?;
    let checked = scenarios.iter().all(|s| sigma_checked(s, opts));
    let points: Vec<ParamPoint> = rows
        .iter()
        .enumerate()
        .flat_map(|(i, rows)| {
            rows.iter().map(move |row| ParamPoint {
                value: i,
                final_ade: row.summary.as_ref().map_or(f64::NAN, |s| s.final_ade),
                success: row.success,
            })
        })
        .collect();
    let png = out_dir.join(SWEEP_PNG);
    plot_param_sweep(
        &axis.key,
        &values,
        &points,
        opts.success_ade,
        &criterion(opts.success_ade, checked.then_some(opts.success_sigma), true),
        &png,
        &PlotOptions { width: 1600, height: 700, max_points: 4000 },
    )?;
    Ok(ParamSweepReport {
        axis: axis.clone(),
        rows,
        success_ade: opts.success_ade,
        sigma_checked: checked,
        success_sigma: opts.success_sigma,
        csv,
        png,
    })
}

/// The key as a CSV column name: quoted when it holds a comma or a quote.
fn csv_name(key: &str) -> String {
    if key.contains([',', '"']) {
        format!("\"{}\"", key.replace('"', "\"\""))
    } else {
        key.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_numbers_sorted_once_each() {
        let a = ParamAxis::parse("controller.k_c=100, 10,1e1,30").unwrap();
        assert_eq!(a.key, "controller.k_c");
        let v: Vec<f64> = a.values.iter().map(|x| x.1).collect();
        assert_eq!(v, [10.0, 30.0, 100.0]);
        assert_eq!(a.setting(2), "controller.k_c=100");
        assert_eq!(ParamAxis::parse("time.substeps=5").unwrap().setting(0), "time.substeps=5");
    }

    #[test]
    fn a_bad_spec_names_the_key_and_what_was_expected() {
        for (spec, want) in [
            ("controller.k_c", "expected KEY=V1,V2"),
            ("=1,2", "an empty KEY"),
            ("controller.k_c=1,,2", "controller.k_c: an empty value"),
            ("controller.k_c=1,fast", "controller.k_c: \"fast\" is not a number"),
            ("controller.k_c=nan", "is not a number"),
            ("controller.k_c=[1, 2]", "is not a number"),
        ] {
            let e = ParamAxis::parse(spec).unwrap_err().to_string();
            assert!(e.starts_with("--param ") && e.contains(want), "{spec}: {e}");
        }
    }

    #[test]
    fn a_drawn_delay_is_refused_unless_kept() {
        let a = ParamAxis::parse("agents.1.delay=0,0.1").unwrap();
        let mut o = SweepOptions::new(2, 1);
        assert!(a.check(&o).unwrap_err().to_string().contains("--keep-delays"));
        o.ranges.keep_delays = true;
        a.check(&o).unwrap();
        ParamAxis::parse("controller.tau_max=0.1").unwrap().check(&SweepOptions::new(2, 1)).unwrap();
    }
}
