//! Figures 2, 3 and 4 of the paper from a run directory, and the sweep figure.
//!
//! PNG through plotters' bitmap backend, with the DejaVu Sans font embedded in
//! the binary (no system font library). Long series are decimated for drawing
//! by keeping, per bucket of consecutive rows, the rows holding the bucket's
//! minimum and maximum: every drawn point is a recorded row, none is invented.
//!
//! Inside: `decimate` (thinning), `chart` (font, styles, legends, axes,
//! panels, PNG rendering), `figures` (Figs. 2, 3, 4), `sweep_figure` and
//! `network_figure` (the latency × loss grid).

mod chart;
mod decimate;
mod figures;
mod network_figure;
mod sweep_figure;

pub use chart::ensure_font;
pub use decimate::decimate;
pub use figures::{plot_run, plot_run_with, sigma_star_label, FIG2_FILE, FIG3_FILE, FIG4_FILE};
pub use network_figure::{plot_network, NetworkPoint};
pub use sweep_figure::{plot_param_sweep, plot_sweep, ParamPoint, SweepPoint};

use crate::error::{invalid, Result};

/// Size and decimation of the figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlotOptions {
    /// Width in pixels (`--width`).
    pub width: u32,
    /// Height in pixels (`--height`).
    pub height: u32,
    /// Most points drawn per curve (`--max-points`).
    pub max_points: usize,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self { width: 1600, height: 1000, max_points: 4000 }
    }
}

impl PlotOptions {
    /// Checks the ranges: 400..=8000 px, at least 16 points per curve.
    pub fn validate(&self) -> Result<()> {
        for (opt, v) in [("--width", self.width), ("--height", self.height)] {
            if !(400..=8000).contains(&v) {
                return Err(invalid(opt, v, "must be between 400 and 8000 pixels"));
            }
        }
        if self.max_points < 16 {
            return Err(invalid("--max-points", self.max_points, "must be at least 16"));
        }
        Ok(())
    }

    fn scale(&self) -> f64 {
        (f64::from(self.width) / 1600.0).min(f64::from(self.height) / 1000.0)
    }
}
