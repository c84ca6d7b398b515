//! Figures 2, 3 and 4 of the paper from a run directory.

use super::chart::{
    agents_label, chart, color, de, draw_curve, draw_panel, edge_name, finite_range, legend, mesh, padded, render,
    series_label, Curve, HLine, Panel, FONT, TARGET,
};
use super::decimate::{decimate, decimate_path};
use super::PlotOptions;
use crate::error::{ReportError, Result};
use crate::series::{RunMeta, TimeSeries};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// File names of the run figures.
pub const FIG2_FILE: &str = "fig2.png";
/// Fig. 3.
pub const FIG3_FILE: &str = "fig3.png";
/// Fig. 4.
pub const FIG4_FILE: &str = "fig4.png";

fn dir_name(dir: &Path) -> String {
    dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// The data of one run the figures need.
struct Run {
    dir: PathBuf,
    ts: TimeSeries,
    meta: RunMeta,
}

impl Run {
    fn read(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(ReportError::Io {
                path: dir.to_path_buf(),
                cause: std::io::Error::new(std::io::ErrorKind::NotFound, "no such run directory"),
            });
        }
        let ts = TimeSeries::read_dir(dir)?;
        if ts.rows() == 0 {
            return Err(ReportError::Csv {
                path: ts.path().to_path_buf(),
                message: "no data rows (only the header): nothing to plot; did the run stop before its first step?"
                    .into(),
            });
        }
        Ok(Self { dir: dir.to_path_buf(), ts, meta: RunMeta::read(dir)? })
    }

    fn leader(&self) -> u32 {
        self.meta.leader.unwrap_or(1)
    }

    fn col(&self, name: &str, why: &str) -> Result<&[f64]> {
        self.ts.column(name, why)
    }

    /// Legend name: the method when known, then the variant label or directory name.
    fn name(&self, default_method: &str) -> String {
        let method = match self.meta.kind.as_deref() {
            Some("distance") => "Method 1 (distance)",
            Some("displacement") => "Method 2 (displacement)",
            _ => default_method,
        };
        match self.meta.label.as_deref() {
            Some(crate::compare::METHOD1 | crate::compare::METHOD2) => method.to_string(),
            Some(label) => format!("{method}: {label}"),
            None => format!("{method}: {}", dir_name(&self.dir)),
        }
    }

    fn check_agents(&self) -> Result<usize> {
        let n = self.ts.agent_count();
        if n == 0 || self.ts.dim() < 2 {
            return Err(ReportError::MissingColumn {
                path: self.ts.path().to_path_buf(),
                column: "p1_x, p1_y".into(),
                why: "agent positions".into(),
            });
        }
        Ok(n)
    }
}

const AXIS: [&str; 3] = ["x", "y", "z"];

/// Draws `fig2.png`, `fig3.png` and `fig4.png` into `run_dir` from its
/// `timeseries.csv` at the default size (1600×1000); Method 2's curves of
/// Fig. 4 come from `compare_dir` when given.
pub fn plot_run(run_dir: &Path, compare_dir: Option<&Path>) -> Result<Vec<PathBuf>> {
    plot_run_with(run_dir, compare_dir, &PlotOptions::default())
}

/// [`plot_run`] with a size and decimation of your choice.
pub fn plot_run_with(run_dir: &Path, compare_dir: Option<&Path>, opts: &PlotOptions) -> Result<Vec<PathBuf>> {
    opts.validate()?;
    let run = Run::read(run_dir)?;
    run.check_agents()?;
    let other = compare_dir.map(Run::read).transpose()?;
    let f2 = run_dir.join(FIG2_FILE);
    fig2(&run, &f2, opts)?;
    let f3 = run_dir.join(FIG3_FILE);
    fig3(&run, &f3, opts)?;
    let f4 = run_dir.join(FIG4_FILE);
    fig4(&run, other.as_ref(), &f4, opts)?;
    Ok(vec![f2, f3, f4])
}

fn fig2(run: &Run, path: &Path, opts: &PlotOptions) -> Result<()> {
    let n = run.check_agents()?;
    let dim = run.ts.dim();
    let t = run.ts.t();
    let l = run.leader();
    let mp = opts.max_points;
    let why_target = format!("the target p_r = p_{l} + e_r");
    let mut p = Vec::new();
    let mut v = Vec::new();
    for i in 1..=n {
        let mut pi = Vec::new();
        let mut vi = Vec::new();
        for a in &AXIS[..dim] {
            pi.push(run.col(&format!("p{i}_{a}"), "agent positions")?);
            vi.push(run.col(&format!("v{i}_{a}"), "agent velocities")?);
        }
        p.push(pi);
        v.push(vi);
    }
    let lead = (l as usize).checked_sub(1).filter(|&k| k < n).ok_or_else(|| ReportError::MissingColumn {
        path: run.ts.path().to_path_buf(),
        column: format!("p{l}_x"),
        why: "the leader agent named in summary.json".into(),
    })?;
    let mut target_p = Vec::new();
    let mut target_v = Vec::new();
    for (k, a) in AXIS[..dim].iter().enumerate() {
        let e = run.col(&format!("e_r_{a}"), &why_target)?;
        let ed = run.col(&format!("e_r_dot_{a}"), "the target velocity v_r = v_leader + ė_r")?;
        target_p.push(p[lead][k].iter().zip(e).map(|(x, y)| x + y).collect::<Vec<f64>>());
        target_v.push(v[lead][k].iter().zip(ed).map(|(x, y)| x + y).collect::<Vec<f64>>());
    }
    let edges = run.ts.edges();
    let t_end = t.last().copied().unwrap_or(0.0);
    let proj = if dim == 3 { " (x–y projection)" } else { "" };
    let title = format!(
        "Fig. 2 — formation and target tracking, {}{}",
        run.meta.scenario.clone().unwrap_or_else(|| dir_name(&run.dir)),
        proj
    );
    render(path, opts, &title, |area, st| {
        let (left, right) = area.split_horizontally((f64::from(opts.width) * 0.42) as u32);
        // (a) paths, equal axis scale.
        {
            let xs = p.iter().flat_map(|pi| pi[0].iter().copied()).chain(target_p[0].iter().copied());
            let ys = p.iter().flat_map(|pi| pi[1].iter().copied()).chain(target_p[1].iter().copied());
            let (x0, x1) = padded_pair(finite_range(xs));
            let (y0, y1) = padded_pair(finite_range(ys));
            let (w, h) = left.dim_in_pixel();
            let title_h = f64::from(st.panel()) * 1.6;
            let pw = f64::from(w) - 3.0 * f64::from(st.margin()) - f64::from(st.y_area());
            let ph = f64::from(h) - 2.0 * f64::from(st.margin()) - f64::from(st.x_area()) - title_h;
            let (mut xr, mut yr) = ((x0, x1), (y0, y1));
            if pw > 10.0 && ph > 10.0 {
                let per_px = ((x1 - x0) / pw).max((y1 - y0) / ph);
                let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
                xr = (cx - 0.5 * per_px * pw, cx + 0.5 * per_px * pw);
                yr = (cy - 0.5 * per_px * ph, cy + 0.5 * per_px * ph);
            }
            let mut c = chart(&left, st, "(a) paths in the plane, final formation", xr, yr)?;
            mesh(&mut c, st, "x (m)", "y (m)", false)?;
            // Final formation edges.
            let last = |s: &[f64]| s.last().copied().unwrap_or(f64::NAN);
            let edge_style =
                ShapeStyle { color: RGBColor(60, 60, 60).to_rgba(), filled: false, stroke_width: st.line() + 1 };
            // An edge with an end absent at the end (removed by an event) is not drawn.
            let segs: Vec<Vec<(f64, f64)>> = edges
                .iter()
                .map(|&(i, j)| (i as usize, j as usize))
                .filter(|&(i, j)| i != 0 && j != 0 && i <= n && j <= n)
                .map(|(i, j)| vec![(last(p[i - 1][0]), last(p[i - 1][1])), (last(p[j - 1][0]), last(p[j - 1][1]))])
                .filter(|seg| seg.iter().all(|q| q.0.is_finite() && q.1.is_finite()))
                .collect();
            let drawn = segs.len();
            let mut first = true;
            for seg in segs {
                let anno = c.draw_series(LineSeries::new(seg, edge_style)).map_err(de)?;
                if first {
                    let len = st.px(26.0, 18.0) as i32;
                    anno.label(format!("final formation at t = {t_end:.3} s ({drawn} edges)"))
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + len, y)], edge_style));
                    first = false;
                }
            }
            let target =
                Curve::new("target p_r", TARGET, st.line(), decimate_path(&target_p[0], &target_p[1], mp)).dashed();
            draw_curve(&mut c, &target, st)?;
            let r = st.px(6.0, 4.0);
            for (i, pi) in p.iter().enumerate() {
                let col = color(i);
                let label = series_label(i, p.len(), || format!("agent {}", i + 1), || agents_label(p.len()));
                let curve = Curve::new("", col, st.line(), decimate_path(pi[0], pi[1], mp)).labelled(label);
                draw_curve(&mut c, &curve, st)?;
                let start = (pi[0].first().copied().unwrap_or(f64::NAN), pi[1].first().copied().unwrap_or(f64::NAN));
                let end = (last(pi[0]), last(pi[1]));
                if start.0.is_finite() && start.1.is_finite() {
                    c.draw_series(std::iter::once(Circle::new(
                        start,
                        r,
                        ShapeStyle { color: col.to_rgba(), filled: false, stroke_width: 2 },
                    )))
                    .map_err(de)?;
                }
                if end.0.is_finite() && end.1.is_finite() {
                    c.draw_series(std::iter::once(Circle::new(end, r, col.filled()))).map_err(de)?;
                }
            }
            let tend = (last(&target_p[0]), last(&target_p[1]));
            if tend.0.is_finite() && tend.1.is_finite() {
                c.draw_series(std::iter::once(Cross::new(
                    tend,
                    r + 2,
                    ShapeStyle { color: TARGET.to_rgba(), filled: false, stroke_width: 2 },
                )))
                .map_err(de)?;
            }
            c.draw_series(std::iter::once(Text::new(
                "○ start   ● end   × target at end",
                (xr.0 + 0.02 * (xr.1 - xr.0), yr.0 + 0.04 * (yr.1 - yr.0)),
                (FONT, st.legend()),
            )))
            .map_err(de)?;
            legend(&mut c, st, SeriesLabelPosition::UpperLeft)?;
        }
        // (b) positions and (c) velocities against t.
        let cells = right.split_evenly((2, 2));
        let specs: [(&str, usize, bool); 4] = [
            ("(b) x against t", 0, false),
            ("(b) y against t", 1, false),
            ("(c) v_x against t", 0, true),
            ("(c) v_y against t", 1, true),
        ];
        for (cell, (name, k, vel)) in cells.iter().zip(specs) {
            let unit = if vel { "m/s" } else { "m" };
            let sym = match (vel, k) {
                (false, 0) => "x",
                (false, _) => "y",
                (true, 0) => "v_x",
                (true, _) => "v_y",
            };
            let mut panel = Panel::new(name, "t (s)", format!("{sym} ({unit})"));
            panel.legend = if k == 0 && !vel { Some(SeriesLabelPosition::UpperLeft) } else { None };
            for i in 0..n {
                let s = if vel { v[i][k] } else { p[i][k] };
                let label = series_label(i, n, || format!("agent {}", i + 1), || agents_label(n));
                panel.curves.push(Curve::new("", color(i), st.line(), decimate(t, s, mp)).labelled(label));
            }
            let s = if vel { &target_v[k] } else { &target_p[k] };
            let tname = if vel { "target v_r" } else { "target p_r" };
            panel.curves.push(Curve::new(tname, TARGET, st.line(), decimate(t, s, mp)).dashed());
            draw_panel(cell, st, &panel)?;
        }
        Ok(())
    })
}

fn padded_pair((a, b): (f64, f64)) -> (f64, f64) {
    padded(a, b, 0.06)
}

fn fig3(run: &Run, path: &Path, opts: &PlotOptions) -> Result<()> {
    let t = run.ts.t();
    let dim = run.ts.dim();
    let mp = opts.max_points;
    let edges = run.ts.edges();
    if edges.is_empty() {
        return Err(ReportError::MissingColumn {
            path: run.ts.path().to_path_buf(),
            column: "e_<i>_<j>".into(),
            why: "the distance errors of Fig. 3a".into(),
        });
    }
    let mut e = Vec::new();
    for &(i, j) in &edges {
        e.push((i, j, run.col(&format!("e_{i}_{j}"), "the distance errors")?));
    }
    let mut er = Vec::new();
    for a in &AXIS[..dim] {
        er.push((
            *a,
            run.col(&format!("e_r_{a}"), "the tracking error")?,
            run.col(&format!("e_r_dot_{a}"), "its derivative")?,
        ));
    }
    let t_end = t.last().copied().unwrap_or(0.0);
    let t0 = t.first().copied().unwrap_or(0.0);
    let wanted = run.meta.transient.unwrap_or(2.0);
    let transient = wanted.clamp(t0, t_end);
    // A run that ends inside the transient has nothing to zoom on: say so.
    let after = if wanted < t_end {
        format!("after the transient, t ≥ {transient} s")
    } else {
        format!("after the transient: none (the run ends at {t_end} s, before t = {wanted} s)")
    };
    let leader = run.leader();
    let title = format!(
        "Fig. 3 — distance errors and tracking error, {}",
        run.meta.scenario.clone().unwrap_or_else(|| dir_name(&run.dir))
    );
    render(path, opts, &title, |area, st| {
        let (top, bottom) = area.split_vertically(area.dim_in_pixel().1 / 2);
        let cells = top.split_evenly((1, 2));
        for (zoom, cell) in [(false, &cells[0]), (true, &cells[1])] {
            let title = if zoom {
                format!("(a) e_ij(t) {after}")
            } else {
                format!("(a) distance errors e_ij = ‖p_ij‖ − d_ij ({} edges)", edges.len())
            };
            let mut panel = Panel::new(title, "t (s)", "e_ij (m)");
            panel.vlines.clone_from(&run.meta.events);
            if zoom {
                panel.x_range = Some((transient, t_end));
            }
            for (k, (i, j, s)) in e.iter().enumerate() {
                let (pts_t, pts_s) = if zoom { tail(t, s, transient) } else { (t, *s) };
                let label =
                    series_label(k, e.len(), || edge_name(*i, *j), || format!("{} edges, one colour each", e.len()));
                panel.curves.push(Curve::new("", color(k), st.line(), decimate(pts_t, pts_s, mp)).labelled(label));
            }
            draw_panel(cell, st, &panel)?;
        }
        let cells = bottom.split_evenly((1, 3));
        for (k, cell) in cells.iter().enumerate() {
            let (title, y_label) = match k {
                0 => (format!("(b) tracking error e_r = p_r − p_{leader}"), "e_r (m)"),
                1 => (format!("(b) e_r {after}"), "e_r (m)"),
                _ => (format!("(b) its derivative ė_r = v_r − v_{leader}"), "ė_r (m/s)"),
            };
            let mut panel = Panel::new(title, "t (s)", y_label);
            panel.vlines.clone_from(&run.meta.events);
            if k == 1 {
                panel.x_range = Some((transient, t_end));
            }
            for (c, (a, s, sd)) in er.iter().enumerate() {
                let (tt, ss) = match k {
                    0 => (t, *s),
                    1 => tail(t, s, transient),
                    _ => (t, *sd),
                };
                let name = if k == 2 { format!("ė_r,{a}") } else { format!("e_r,{a}") };
                panel.curves.push(Curve::new(name, color(c), st.line(), decimate(tt, ss, mp)));
            }
            draw_panel(cell, st, &panel)?;
        }
        Ok(())
    })
}

/// The rows with t ≥ from.
fn tail<'a>(t: &'a [f64], s: &'a [f64], from: f64) -> (&'a [f64], &'a [f64]) {
    let k = t.partition_point(|&x| x < from - 1e-12);
    (&t[k..], &s[k.min(s.len())..])
}

/// σ* of the unit square with one diagonal, √(2 − √2).
fn sigma_star_square() -> f64 {
    (2.0 - 2f64.sqrt()).sqrt()
}

/// The legend label of the σ* line: its closed form when it is the unit
/// square's √(2 − √2) (to 1e-9), else its value; `None` = no summary.json, where
/// the unit square's value is assumed.
pub fn sigma_star_label(sigma_star: Option<f64>) -> (f64, String) {
    let sq = sigma_star_square();
    match sigma_star {
        Some(s) if (s - sq).abs() <= 1e-9 => (s, format!("σ* = √(2 − √2) = {s:.4}")),
        Some(s) => (s, format!("σ* = σ_min at the desired shape = {s:.4}")),
        None => (sq, format!("σ* = √(2 − √2) = {sq:.4} (assumed: unit square, no summary.json)")),
    }
}

/// "Fig. 4 — A against B" only when there are two runs.
fn fig4_title(own: &str, other: Option<&str>, scenario: &str) -> String {
    match other {
        Some(name) => format!("Fig. 4 — {own} against {name}, {scenario}"),
        None => format!("Fig. 4 — ADE and σ_min of {own} (one run), {scenario}"),
    }
}

fn fig4(run: &Run, other: Option<&Run>, path: &Path, opts: &PlotOptions) -> Result<()> {
    let mp = opts.max_points;
    let t = run.ts.t();
    let ade = run.col("ade", "Fig. 4a")?;
    let sig = run.col("sigma_min", "Fig. 4b")?;
    let own = run.name("Method 1 (this run)");
    let theirs = match other {
        Some(o) => {
            Some((o.name("Method 2 (--compare)"), o.ts.t(), o.col("ade", "Fig. 4a")?, o.col("sigma_min", "Fig. 4b")?))
        }
        None => None,
    };
    let (sigma_star, star_label) = sigma_star_label(run.meta.sigma_star);
    let scenario = run.meta.scenario.clone().unwrap_or_else(|| dir_name(&run.dir));
    let title = fig4_title(&own, theirs.as_ref().map(|t| t.0.as_str()), &scenario);
    let t_end = t.last().copied().unwrap_or(0.0);
    let t0 = t.first().copied().unwrap_or(0.0);
    let transient = run.meta.transient.unwrap_or(2.0);
    // The zoom on t ≥ transient only when there is something after it.
    let zoom = (transient > t0 && transient < t_end).then_some(transient);
    render(path, opts, &title, |area, st| {
        let (top, bottom) = area.split_vertically(area.dim_in_pixel().1 / 2);
        let missing = "other method: not given (plot with --compare DIR)";
        let mut a = Panel::new("(a) average distance error ζ(t) = (1/|E|) Σ |e_ij|  (log scale)", "t (s)", "ADE ζ (m)");
        a.log_y = true;
        a.curves.push(Curve::new(own.clone(), color(0), st.line(), decimate(t, ade, mp)));
        match &theirs {
            Some((name, tt, ad, _)) => {
                a.curves.push(Curve::new(name.clone(), color(3), st.line(), decimate(tt, ad, mp)))
            }
            None => a.curves.push(Curve::new(missing, color(3), st.line(), Vec::new())),
        }
        a.hlines.push(HLine { y: 0.01, label: "ζ = 0.01 m".into(), color: RGBColor(120, 120, 120) });
        a.vlines.clone_from(&run.meta.events);
        draw_panel(&top, st, &a)?;
        let (full, zoomed) = match zoom {
            Some(_) => {
                let (l, r) = bottom.split_horizontally((f64::from(bottom.dim_in_pixel().0) * 0.6) as u32);
                (l, Some(r))
            }
            None => (bottom, None),
        };
        let mut b = Panel::new("(b) σ_min of the normalized rigidity matrix at p(t)", "t (s)", "σ_min (1)");
        b.legend = Some(SeriesLabelPosition::LowerRight);
        b.curves.push(Curve::new(own.clone(), color(0), st.line(), decimate(t, sig, mp)));
        match &theirs {
            Some((name, tt, _, sg)) => {
                b.curves.push(Curve::new(name.clone(), color(3), st.line(), decimate(tt, sg, mp)))
            }
            None => b.curves.push(Curve::new(missing, color(3), st.line(), Vec::new())),
        }
        let star = HLine { y: sigma_star, label: star_label.clone(), color: RGBColor(44, 160, 44) };
        b.hlines.push(star.clone());
        b.vlines.clone_from(&run.meta.events);
        b.hlines.push(HLine { y: 2f64.sqrt(), label: "Theorem 1 bound √2".into(), color: RGBColor(120, 120, 120) });
        draw_panel(&full, st, &b)?;
        if let (Some(from), Some(cell)) = (zoom, zoomed) {
            // After the transient, around σ*: without the √2 line, so the y axis
            // fits the curves; the legend names σ* only (the curves are as on the left).
            let mut z = Panel::new(format!("(b) σ_min after the transient, t ≥ {from} s"), "t (s)", "σ_min (1)");
            z.x_range = Some((from, t_end));
            z.legend = Some(SeriesLabelPosition::LowerLeft);
            let (tt, ss) = tail(t, sig, from);
            z.curves.push(Curve { label: None, ..Curve::new("", color(0), st.line(), decimate(tt, ss, mp)) });
            if let Some((_, tt, _, sg)) = &theirs {
                let (tt, ss) = tail(tt, sg, from);
                z.curves.push(Curve { label: None, ..Curve::new("", color(3), st.line(), decimate(tt, ss, mp)) });
            }
            z.hlines.push(star);
            draw_panel(&cell, st, &z)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigma_star_of_the_square_is_labelled_in_closed_form() {
        let sq = (2.0 - 2f64.sqrt()).sqrt();
        assert_eq!(sigma_star_label(Some(sq)).1, "σ* = √(2 − √2) = 0.7654");
        assert_eq!(sigma_star_label(Some(sq + 5e-10)).1, "σ* = √(2 − √2) = 0.7654");
        assert_eq!(sigma_star_label(Some(0.5)), (0.5, "σ* = σ_min at the desired shape = 0.5000".to_string()));
        let (v, label) = sigma_star_label(None);
        assert_eq!(v, sq);
        assert!(label.starts_with("σ* = √(2 − √2) = 0.7654") && label.contains("no summary.json"), "{label}");
    }

    #[test]
    fn fig4_with_one_method_is_not_titled_against() {
        let one = fig4_title("Method 2 (displacement)", None, "paper-example2");
        assert!(!one.contains("against") && !one.contains("Method 1"), "{one}");
        let two = fig4_title("Method 1 (distance)", Some("Method 2 (displacement)"), "paper-example2");
        assert_eq!(two, "Fig. 4 — Method 1 (distance) against Method 2 (displacement), paper-example2");
    }
}
