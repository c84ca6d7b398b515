//! Figures, comparisons, ablations and sweeps on top of formation-core.
//!
//! - [`plot_run`]: Figs. 2, 3 and 4 of the paper from a run directory
//!   (`timeseries.csv` as `formation sim` and `formation launch` write it).
//! - [`compare()`]: Method 1 against Method 2 and ablations of Method 1, run
//!   in-process in parallel; `comparison.csv`, `comparison.md`, a run directory per row.
//! - [`sweep()`]: a seeded robustness sweep over initial conditions, delays and
//!   model parameters; `sweep.csv`, `sweep.png`; deterministic for a seed,
//!   whatever the thread count; [`param_sweep()`] runs it at each value of
//!   one numeric scenario key (`--param KEY=V1,V2,…`).
//! - [`sim::run_sim`]: `formation sim`, a scenario run in-process into a run
//!   directory, and [`sim::load_scenario`], the scenario with `--set` and a horizon.
//! - [`network_sweep()`]: the formation over a modelled network, a latency ×
//!   loss grid of the core's asynchronous engine; `network.csv`,
//!   `network.png` and the delay margin.
//!
//! Every error is a [`ReportError`] naming the file, column or option at fault.
#![warn(missing_docs)]

pub mod compare;
pub mod error;
pub mod network_sweep;
pub mod param_sweep;
pub mod plot;
pub mod record;
pub mod series;
pub mod sim;
pub mod sweep;

pub use compare::{compare, Ablation, ComparisonRow, ComparisonTable};
pub use error::{ReportError, Result};
pub use network_sweep::{network_sweep, NetworkSweepOptions, NetworkSweepReport};
pub use param_sweep::{param_sweep, ParamAxis, ParamSweepReport};
pub use plot::{plot_run, plot_run_with, PlotOptions};
pub use series::{RunMeta, TimeSeries};
pub use sweep::{sweep, SweepOptions, SweepRanges, SweepReport, SweepRow};
