//! The robustness sweep figure.

use super::chart::{chart, color, de, draw_curve, finite_range, legend, render, Curve, FONT};
use super::PlotOptions;
use crate::error::Result;
use plotters::prelude::*;
use std::path::Path;

/// One run of a sweep as the sweep figure needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    /// Final ADE, m.
    pub final_ade: f64,
    /// Largest sampled delay, s.
    pub largest_delay: f64,
    /// Whether the run succeeded.
    pub success: bool,
}

/// Draws the sweep figure: (a) histogram of log10 final ADE with the ADE
/// success threshold, successes and failures stacked (a run can fail with a
/// small final ADE, e.g. in the flipped realization), (b) success rate against
/// the largest delay, binned on `[0, delay_max]`. `criterion` is the success
/// criterion in words, for the title.
pub fn plot_sweep(
    points: &[SweepPoint],
    threshold: f64,
    criterion: &str,
    delay_max: f64,
    path: &Path,
    opts: &PlotOptions,
) -> Result<()> {
    opts.validate()?;
    let finite: Vec<(f64, bool)> = points
        .iter()
        .filter(|p| p.final_ade.is_finite() && p.final_ade > 0.0)
        .map(|p| (p.final_ade.log10(), p.success))
        .collect();
    let not_shown = points.len() - finite.len();
    let successes = points.iter().filter(|p| p.success).count();
    let title = format!("Robustness sweep — {} runs, {} succeeded ({criterion})", points.len(), successes);
    render(path, opts, &title, |area, st| {
        let (left, right) = area.split_horizontally(area.dim_in_pixel().0 / 2);
        // (a) histogram of log10 final ADE, 4 bins per decade.
        let (lo, hi) = finite_range(finite.iter().map(|p| p.0).chain(std::iter::once(threshold.log10())));
        let (lo, hi) =
            if lo.is_finite() { ((lo * 4.0).floor() / 4.0, (hi * 4.0).floor() / 4.0 + 0.25) } else { (-3.0, 0.0) };
        let bins = (((hi - lo) * 4.0).round() as usize).max(1);
        let mut counts = vec![0usize; bins];
        let mut fails = vec![0usize; bins];
        for &(a, ok) in &finite {
            let k = (((a - lo) * 4.0).floor() as usize).min(bins - 1);
            counts[k] += 1;
            fails[k] += usize::from(!ok);
        }
        let ymax = counts.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.15;
        let note = if not_shown > 0 { format!(" — {not_shown} non-finite or zero not shown") } else { String::new() };
        let mut c = chart(&left, st, &format!("(a) final ADE, histogram{note}"), (lo, hi), (0.0, ymax))?;
        let fmt_log = |v: &f64| format!("{:.1e}", 10f64.powf(*v));
        c.configure_mesh()
            .x_desc("final ADE ζ(t_end) (m, log scale)")
            .y_desc("runs")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .x_label_formatter(&fmt_log)
            // Counts are whole: label only whole ticks (a small y range would
            // otherwise round 0.5 and 1.5 to repeated labels).
            .y_label_formatter(&|v: &f64| if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { String::new() })
            .draw()
            .map_err(de)?;
        let bar = color(0).mix(0.75).filled();
        let fail_bar = color(3).mix(0.75).filled();
        let box_at = |k: usize, y0: usize, y1: usize| {
            let x0 = lo + k as f64 / 4.0;
            [(x0 + 0.01, y0 as f64), (x0 + 0.24, y1 as f64)]
        };
        let swatch = move |c: ShapeStyle| move |(x, y): (i32, i32)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], c);
        c.draw_series(
            counts
                .iter()
                .zip(&fails)
                .enumerate()
                .filter(|(_, (&n, &f))| n > f)
                .map(|(k, (&n, &f))| Rectangle::new(box_at(k, 0, n - f), bar)),
        )
        .map_err(de)?
        .label("runs that succeeded")
        .legend(swatch(bar));
        if fails.iter().any(|&f| f > 0) {
            c.draw_series(
                counts
                    .iter()
                    .zip(&fails)
                    .enumerate()
                    .filter(|(_, (_, &f))| f > 0)
                    .map(|(k, (&n, &f))| Rectangle::new(box_at(k, n - f, n), fail_bar)),
            )
            .map_err(de)?
            .label("runs that failed (stacked)")
            .legend(swatch(fail_bar));
        }
        let thr = Curve::new(
            format!("final ADE threshold {threshold} m"),
            color(3),
            st.line(),
            vec![(threshold.log10(), 0.0), (threshold.log10(), ymax)],
        )
        .dashed();
        draw_curve(&mut c, &thr, st)?;
        legend(&mut c, st, SeriesLabelPosition::UpperRight)?;
        // (b) success rate against the largest delay.
        let nb = points.len().clamp(1, 8);
        let width = if delay_max > 0.0 { delay_max / nb as f64 } else { 1.0 };
        let mut tot = vec![0usize; nb];
        let mut ok = vec![0usize; nb];
        for p in points {
            let k = if delay_max > 0.0 { ((p.largest_delay / width).floor() as usize).min(nb - 1) } else { 0 };
            tot[k] += 1;
            ok[k] += usize::from(p.success);
        }
        let xr = (0.0, width * nb as f64);
        let mut c = chart(&right, st, "(b) success rate against the largest delay max_i τ_i", xr, (0.0, 1.12))?;
        c.configure_mesh()
            .x_desc("largest delay max_i τ_i (s), binned")
            .y_desc("success rate (1)")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(de)?;
        let bar = color(2).mix(0.75).filled();
        for k in 0..nb {
            let x0 = k as f64 * width;
            let (x0, x1) = (x0 + 0.04 * width, x0 + 0.96 * width);
            if tot[k] == 0 {
                continue;
            }
            let rate = ok[k] as f64 / tot[k] as f64;
            c.draw_series(std::iter::once(Rectangle::new([(x0, 0.0), (x1, rate)], bar))).map_err(de)?;
            c.draw_series(std::iter::once(Text::new(
                format!("{}/{}", ok[k], tot[k]),
                (x0, rate + 0.05),
                (FONT, st.legend()),
            )))
            .map_err(de)?;
        }
        Ok(())
    })
}
