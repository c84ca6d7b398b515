//! The network sweep figure: ADE against link latency, one curve per loss.

use super::chart::{chart, color, de, draw_curve, legend, render, Curve, FONT};
use super::PlotOptions;
use crate::error::Result;
use plotters::prelude::*;
use std::path::Path;

/// One cell of the latency × loss grid as the figure needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetworkPoint {
    /// The law the point ran, when the figure compares two (`None`: one law).
    pub law: Option<&'static str>,
    /// Link latency, s.
    pub latency: f64,
    /// Loss probability.
    pub loss: f64,
    /// Mean over the bounded runs of their mean ADE after the transient (m); NaN without one.
    pub mean_ade: f64,
    /// Smallest and largest of those per-run means (m).
    pub spread: (f64, f64),
    /// Largest ADE after the transient over the bounded runs (m); NaN without one.
    pub max_ade: f64,
    /// Fraction of the runs that held (bounded, max ADE after the transient within the threshold).
    pub holding: f64,
    /// Fraction of the runs that stayed bounded (finite to the horizon).
    pub bounded: f64,
}

/// `12` for 0.012 s: latencies in ms, without trailing zeros.
fn ms(latency: f64) -> String {
    let s = format!("{:.3}", latency * 1e3);
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Draws the network figure: (a) mean ADE after the transient against the
/// link latency (log scale), one curve per loss, with bars from the smallest
/// to the largest per-run mean, the largest ADE after the transient dashed,
/// the hold threshold `hold_ade` and a cross at the top for every cell without
/// a bounded run; (b) the fraction of runs that held (solid) and stayed
/// bounded (dashed). Latencies are evenly spaced on the x axis (the grid is
/// usually roughly geometric); `criterion` says what "held" means.
pub fn plot_network(
    points: &[NetworkPoint],
    runs: usize,
    hold_ade: f64,
    criterion: &str,
    path: &Path,
    opts: &PlotOptions,
) -> Result<()> {
    opts.validate()?;
    let mut latencies: Vec<f64> = points.iter().map(|p| p.latency).collect();
    latencies.sort_by(f64::total_cmp);
    latencies.dedup();
    // One curve per (law, loss): the laws in the order given, losses ascending.
    let mut series: Vec<(Option<&'static str>, f64)> = Vec::new();
    for p in points {
        if !series.contains(&(p.law, p.loss)) {
            series.push((p.law, p.loss));
        }
    }
    series.sort_by(|a, b| {
        let law = |l: Option<&str>| points.iter().position(|p| p.law == l);
        law(a.0).cmp(&law(b.0)).then(a.1.total_cmp(&b.1))
    });
    let label = |(law, loss): (Option<&str>, f64)| match law {
        Some(law) => format!("{law}, loss {} %", 100.0 * loss),
        None => format!("loss {} %", 100.0 * loss),
    };
    let in_series = |(law, loss): (Option<&'static str>, f64)| {
        let mut cell: Vec<&NetworkPoint> = points.iter().filter(|p| p.law == law && p.loss == loss).collect();
        cell.sort_by(|a, b| a.latency.total_cmp(&b.latency));
        cell
    };
    let nl = series.len().max(1) as f64;
    let x_of = |latency: f64, loss_index: usize| {
        let i = latencies.iter().position(|&l| l == latency).unwrap_or(0) as f64;
        i + (loss_index as f64 - (nl - 1.0) / 2.0) * 0.08
    };
    let xr = (-0.5, latencies.len().max(1) as f64 - 0.5);
    let label_x = |v: &f64| {
        let i = v.round();
        if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < latencies.len() {
            ms(latencies[i as usize])
        } else {
            String::new()
        }
    };
    let title = format!("Network sweep — ADE against link latency, {runs} seeds per cell ({criterion})");
    render(path, opts, &title, |area, st| {
        let (left, right) = area.split_horizontally((f64::from(opts.width) * 0.6) as u32);
        // (a) mean ADE after the transient, log scale.
        let logs: Vec<f64> = points
            .iter()
            .flat_map(|p| [p.mean_ade, p.spread.0, p.spread.1, p.max_ade])
            .chain(std::iter::once(hold_ade))
            .filter(|v| v.is_finite() && *v > 0.0)
            .map(f64::log10)
            .collect();
        let (lo, hi) = logs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo.is_finite() { (lo.floor(), hi.ceil().max(lo.floor() + 1.0)) } else { (-4.0, 0.0) };
        let hi = hi + 0.3;
        let title = "(a) ADE after the transient: mean (solid; bars: range of the runs' means), max (dashed)";
        let mut c = chart(&left, st, title, xr, (lo, hi))?;
        let fmt_log = |v: &f64| {
            if (v - v.round()).abs() < 1e-9 {
                format!("1e{}", v.round() as i32)
            } else {
                String::new()
            }
        };
        c.configure_mesh()
            .x_desc("link latency (ms), every link; grid points evenly spaced")
            .y_desc("ADE ζ after the transient (m, log scale)")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(latencies.len().max(2))
            .y_labels(((hi - lo) as usize + 1).clamp(2, 12))
            .x_label_formatter(&label_x)
            .y_label_formatter(&fmt_log)
            .draw()
            .map_err(de)?;
        let r = st.px(5.0, 3.0);
        for (j, &key) in series.iter().enumerate() {
            let col = color(j);
            let cell = in_series(key);
            let ok = |v: f64| v.is_finite() && v > 0.0;
            let pts: Vec<(f64, f64)> = cell
                .iter()
                .map(|p| (x_of(p.latency, j), if ok(p.mean_ade) { p.mean_ade.log10() } else { f64::NAN }))
                .collect();
            draw_curve(&mut c, &Curve::new(label(key), col, st.line(), pts.clone()), st)?;
            let worst: Vec<(f64, f64)> = cell
                .iter()
                .map(|p| (x_of(p.latency, j), if ok(p.max_ade) { p.max_ade.log10() } else { f64::NAN }))
                .collect();
            draw_curve(&mut c, &Curve::new("", col, st.line(), worst).dashed().labelled(None), st)?;
            let cross = st.px(7.0, 4.0) as i32;
            let style = ShapeStyle { color: col.to_rgba(), filled: false, stroke_width: st.line() + 1 };
            let top = hi - 0.12;
            let none: Vec<f64> = cell.iter().filter(|p| !ok(p.mean_ade)).map(|p| x_of(p.latency, j)).collect();
            let crosses = c
                .draw_series(none.iter().map(|&x| {
                    EmptyElement::at((x, top))
                        + PathElement::new(vec![(-cross, -cross), (cross, cross)], style)
                        + PathElement::new(vec![(-cross, cross), (cross, -cross)], style)
                }))
                .map_err(de)?;
            if j == 0 && points.iter().any(|p| !ok(p.mean_ade)) {
                crosses.label("× no run bounded (blew up)").legend(move |(x, y)| {
                    EmptyElement::at((x + cross, y))
                        + PathElement::new(vec![(-cross, -cross), (cross, cross)], style)
                        + PathElement::new(vec![(-cross, cross), (cross, -cross)], style)
                });
            }
            let style = ShapeStyle { color: col.to_rgba(), filled: false, stroke_width: st.line() };
            let cap = 0.025;
            for p in cell.iter().filter(|p| ok(p.spread.0) && ok(p.spread.1)) {
                let x = x_of(p.latency, j);
                let (a, b) = (p.spread.0.log10(), p.spread.1.log10());
                for seg in [vec![(x, a), (x, b)], vec![(x - cap, a), (x + cap, a)], vec![(x - cap, b), (x + cap, b)]] {
                    c.draw_series(std::iter::once(PathElement::new(seg, style))).map_err(de)?;
                }
            }
            c.draw_series(pts.iter().filter(|q| q.1.is_finite()).map(|&q| Circle::new(q, r, col.filled())))
                .map_err(de)?;
        }
        let thr = Curve::new(
            format!("hold threshold {hold_ade} m (on the max)"),
            RGBColor(0, 0, 0),
            st.line(),
            vec![(xr.0, hold_ade.log10()), (xr.1, hold_ade.log10())],
        )
        .dashed();
        draw_curve(&mut c, &thr, st)?;
        legend(&mut c, st, SeriesLabelPosition::LowerRight)?;
        // (b) fraction of runs that held and that stayed bounded.
        let mut c = chart(&right, st, "(b) runs that held (solid) and stayed bounded (dashed)", xr, (-0.05, 1.1))?;
        c.configure_mesh()
            .x_desc("link latency (ms)")
            .y_desc("fraction of runs (1)")
            .axis_desc_style((FONT, st.label()))
            .label_style((FONT, st.tick()))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(latencies.len().max(2))
            .x_label_formatter(&label_x)
            .draw()
            .map_err(de)?;
        for (j, &key) in series.iter().enumerate() {
            let col = color(j);
            let cell = in_series(key);
            let held: Vec<(f64, f64)> = cell.iter().map(|p| (x_of(p.latency, j), p.holding)).collect();
            let bounded: Vec<(f64, f64)> = cell.iter().map(|p| (x_of(p.latency, j), p.bounded)).collect();
            draw_curve(&mut c, &Curve::new(label(key), col, st.line(), held.clone()), st)?;
            draw_curve(&mut c, &Curve::new("", col, st.line(), bounded).dashed().labelled(None), st)?;
            c.draw_series(held.iter().map(|&q| Circle::new(q, r, col.filled()))).map_err(de)?;
        }
        legend(&mut c, st, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::ms;

    #[test]
    fn latencies_are_labelled_in_ms() {
        assert_eq!(ms(0.0), "0");
        assert_eq!(ms(0.001), "1");
        assert_eq!(ms(0.0025), "2.5");
        assert_eq!(ms(0.05), "50");
    }
}
