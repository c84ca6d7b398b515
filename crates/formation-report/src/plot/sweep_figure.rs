//! The robustness sweep figures: the plain sweep and the `--param` sweep.

use super::chart::{chart, color, de, draw_curve, finite_range, legend, render, Curve, FONT, TARGET};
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

/// One run of a `--param` sweep as its figure needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamPoint {
    /// Index of the run's value in the axis.
    pub value: usize,
    /// Final ADE, m (NaN: the run never stepped).
    pub final_ade: f64,
    /// Whether the run succeeded.
    pub success: bool,
}

/// Draws the `--param` sweep figure: (a) every run's final ADE against the
/// value of `key` (log scale; successes blue, failures red, the median of
/// each value joined, the ADE threshold dashed, a cross at the top for a
/// value with a run whose final ADE is not finite), (b) the success rate of
/// each value, labelled `ok/total`. `values` label the x axis, evenly spaced
/// (a sweep's values are often geometric).
pub fn plot_param_sweep(
    key: &str,
    values: &[String],
    points: &[ParamPoint],
    threshold: f64,
    criterion: &str,
    path: &Path,
    opts: &PlotOptions,
) -> Result<()> {
    opts.validate()?;
    let n = values.len().max(1);
    let xr = (-0.5, n as f64 - 0.5);
    let label_x = |v: &f64| {
        let i = v.round();
        if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < values.len() {
            values[i as usize].clone()
        } else {
            String::new()
        }
    };
    let runs = points.len() / n;
    let successes = points.iter().filter(|p| p.success).count();
    let title = format!(
        "Sweep of {key} — {} values × {runs} runs, {successes} of {} succeeded ({criterion})",
        values.len(),
        points.len()
    );
    let finite = |p: &&ParamPoint| p.final_ade.is_finite() && p.final_ade > 0.0;
    render(path, opts, &title, |area, st| {
        let (left, right) = area.split_horizontally((f64::from(opts.width) * 0.6) as u32);
        let logs = points.iter().filter(finite).map(|p| p.final_ade.log10()).chain(std::iter::once(threshold.log10()));
        let (lo, hi) = finite_range(logs);
        let (lo, hi) = if lo.is_finite() { (lo.floor(), hi.ceil().max(lo.floor() + 1.0) + 0.3) } else { (-3.0, 0.3) };
        let mut c = chart(&left, st, "(a) final ADE of every run", xr, (lo, hi))?;
        let fmt_log = |v: &f64| {
            if (v - v.round()).abs() < 1e-9 {
                format!("1e{}", v.round() as i32)
            } else {
                String::new()
            }
        };
        c.configure_mesh()
            .x_desc(format!("{key} (values evenly spaced)"))
            .y_desc("final ADE ζ(t_end) (m, log scale)")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(n.max(2))
            .y_labels(((hi - lo) as usize + 1).clamp(2, 12))
            .x_label_formatter(&label_x)
            .y_label_formatter(&fmt_log)
            .draw()
            .map_err(de)?;
        // Runs of one value spread a little sideways, in run order, so that
        // equal outcomes do not hide each other.
        let x_of = |p: &ParamPoint, k: usize| p.value as f64 + 0.3 * ((k as f64 + 0.5) / runs.max(1) as f64 - 0.5);
        let r = st.px(5.0, 3.0);
        let placed: Vec<(f64, f64, bool)> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| finite(p))
            .map(|(j, p)| (x_of(p, j % runs.max(1)), p.final_ade.log10(), p.success))
            .collect();
        let swatch = |col: RGBColor| move |(x, y): (i32, i32)| Circle::new((x + 8, y), 5, col.filled());
        for (ok, name, col) in [(true, "runs that succeeded", color(0)), (false, "runs that failed", color(3))] {
            let these: Vec<(f64, f64)> = placed.iter().filter(|q| q.2 == ok).map(|q| (q.0, q.1)).collect();
            if these.is_empty() {
                continue;
            }
            c.draw_series(these.iter().map(|&q| Circle::new(q, r, col.mix(0.8).filled())))
                .map_err(de)?
                .label(name)
                .legend(swatch(col));
        }
        let median: Vec<(f64, f64)> = (0..values.len())
            .map(|i| {
                let mut v: Vec<f64> =
                    points.iter().filter(|p| p.value == i).filter(finite).map(|p| p.final_ade).collect();
                v.sort_by(f64::total_cmp);
                let m = if v.is_empty() { f64::NAN } else { v[v.len() / 2] };
                (i as f64, if m.is_finite() { m.log10() } else { f64::NAN })
            })
            .collect();
        draw_curve(&mut c, &Curve::new("median of the value's runs", TARGET, st.line(), median), st)?;
        let cross = st.px(7.0, 4.0) as i32;
        let style = ShapeStyle { color: color(3).to_rgba(), filled: false, stroke_width: st.line() + 1 };
        let blown: Vec<usize> =
            (0..values.len()).filter(|&i| points.iter().any(|p| p.value == i && !finite(&p))).collect();
        let shape = move |(x, y): (i32, i32)| {
            EmptyElement::at((x, y))
                + PathElement::new(vec![(-cross, -cross), (cross, cross)], style)
                + PathElement::new(vec![(-cross, cross), (cross, -cross)], style)
        };
        let crosses = c
            .draw_series(blown.iter().map(|&i| {
                EmptyElement::at((i as f64, hi - 0.12))
                    + PathElement::new(vec![(-cross, -cross), (cross, cross)], style)
                    + PathElement::new(vec![(-cross, cross), (cross, -cross)], style)
            }))
            .map_err(de)?;
        if !blown.is_empty() {
            crosses.label("× a run without a finite final ADE").legend(move |(x, y)| shape((x + cross, y)));
        }
        let thr = Curve::new(
            format!("final ADE threshold {threshold} m"),
            color(3),
            st.line(),
            vec![(xr.0, threshold.log10()), (xr.1, threshold.log10())],
        )
        .dashed();
        draw_curve(&mut c, &thr, st)?;
        legend(&mut c, st, SeriesLabelPosition::UpperRight)?;
        // (b) success rate per value.
        let mut c = chart(&right, st, "(b) success rate", xr, (0.0, 1.12))?;
        c.configure_mesh()
            .x_desc(key)
            .y_desc("success rate (1)")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .x_labels(n.max(2))
            .x_label_formatter(&label_x)
            .draw()
            .map_err(de)?;
        let bar = color(2).mix(0.75).filled();
        for i in 0..values.len() {
            let tot = points.iter().filter(|p| p.value == i).count();
            if tot == 0 {
                continue;
            }
            let ok = points.iter().filter(|p| p.value == i && p.success).count();
            let rate = ok as f64 / tot as f64;
            let (x0, x1) = (i as f64 - 0.35, i as f64 + 0.35);
            c.draw_series(std::iter::once(Rectangle::new([(x0, 0.0), (x1, rate)], bar))).map_err(de)?;
            c.draw_series(std::iter::once(Text::new(format!("{ok}/{tot}"), (x0, rate + 0.05), (FONT, st.legend()))))
                .map_err(de)?;
        }
        Ok(())
    })
}
