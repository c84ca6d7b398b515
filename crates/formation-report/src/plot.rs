//! Figures 2, 3 and 4 of the paper from a run directory, and the sweep figure.
//!
//! PNG through plotters' bitmap backend, with the DejaVu Sans font embedded in
//! the binary (no system font library). Long series are decimated for drawing
//! by keeping, per bucket of consecutive rows, the rows holding the bucket's
//! minimum and maximum: every drawn point is a recorded row, none is invented.

use crate::error::{invalid, ReportError, Result};
use crate::series::{RunMeta, TimeSeries};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static FONT_OK: OnceLock<bool> = OnceLock::new();
const FONT: &str = "sans-serif";

/// Registers the embedded font with plotters (once per process).
pub fn ensure_font() -> Result<()> {
    let ok = *FONT_OK.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    if ok {
        Ok(())
    } else {
        Err(ReportError::Font)
    }
}

/// File names of the run figures.
pub const FIG2_FILE: &str = "fig2.png";
/// Fig. 3.
pub const FIG3_FILE: &str = "fig3.png";
/// Fig. 4.
pub const FIG4_FILE: &str = "fig4.png";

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

/// Font sizes and line widths scaled to the figure size.
#[derive(Debug, Clone, Copy)]
struct Style {
    s: f64,
}

impl Style {
    fn px(&self, base: f64, min: f64) -> u32 {
        (base * self.s).max(min).round() as u32
    }
    fn title(&self) -> u32 {
        self.px(28.0, 16.0)
    }
    fn panel(&self) -> u32 {
        self.px(21.0, 14.0)
    }
    fn label(&self) -> u32 {
        self.px(18.0, 13.0)
    }
    fn tick(&self) -> u32 {
        self.px(15.0, 12.0)
    }
    fn legend(&self) -> u32 {
        self.px(15.0, 12.0)
    }
    fn line(&self) -> u32 {
        self.px(2.0, 1.0)
    }
    fn margin(&self) -> u32 {
        self.px(10.0, 6.0)
    }
    fn x_area(&self) -> u32 {
        self.px(50.0, 38.0)
    }
    fn y_area(&self) -> u32 {
        self.px(78.0, 60.0)
    }
}

/// Ten distinguishable colours (Tableau 10).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

const TARGET: RGBColor = RGBColor(0, 0, 0);

/// Keeps about `max_points` of the rows `(t[k], y[k])` (at most two more): per
/// bucket of consecutive rows, the first non-finite row (so lines break there)
/// and the rows of the minimum and maximum, plus the very first and last rows,
/// in row order. Every point is a recorded row.
pub fn decimate(t: &[f64], y: &[f64], max_points: usize) -> Vec<(f64, f64)> {
    let n = t.len().min(y.len());
    if n <= max_points {
        return (0..n).map(|k| (t[k], y[k])).collect();
    }
    let buckets = (max_points / 3).max(1);
    let mut out = Vec::with_capacity(3 * buckets);
    for b in 0..buckets {
        let (lo, hi) = (b * n / buckets, (b + 1) * n / buckets);
        if lo >= hi {
            continue;
        }
        let (mut kmin, mut kmax, mut knan) = (None::<usize>, None::<usize>, None::<usize>);
        for k in lo..hi {
            let v = y[k];
            if !v.is_finite() {
                knan.get_or_insert(k);
                continue;
            }
            if kmin.is_none_or(|m| v < y[m]) {
                kmin = Some(k);
            }
            if kmax.is_none_or(|m| v > y[m]) {
                kmax = Some(k);
            }
        }
        // The first and last recorded rows always stay, so a curve spans the whole run.
        let ends = [(b == 0).then_some(lo), (b + 1 == buckets).then_some(hi - 1)];
        let mut ks: Vec<usize> = [kmin, kmax, knan].into_iter().chain(ends).flatten().collect();
        ks.sort_unstable();
        ks.dedup();
        out.extend(ks.into_iter().map(|k| (t[k], y[k])));
    }
    out
}

/// Every `stride`-th row of a parametric path and its last row.
fn decimate_path(x: &[f64], y: &[f64], max_points: usize) -> Vec<(f64, f64)> {
    let n = x.len().min(y.len());
    let stride = n.div_ceil(max_points.max(2) - 1).max(1);
    let mut out: Vec<(f64, f64)> = (0..n).step_by(stride).map(|k| (x[k], y[k])).collect();
    if n > 0 && (n - 1) % stride != 0 {
        out.push((x[n - 1], y[n - 1]));
    }
    out
}

/// Most agents (or edges) given a legend entry each; above it one entry
/// stands for all of them, so the legend never covers the plot.
const MAX_LEGEND_ENTRIES: usize = 12;

/// Legend text of series `k` of `n` (named by `name`), or `None` once `n`
/// is too large for one entry each: then only the first series carries
/// `all` (e.g. "agents 1–1000, one colour each").
fn series_label(k: usize, n: usize, name: impl FnOnce() -> String, all: impl FnOnce() -> String) -> Option<String> {
    if n <= MAX_LEGEND_ENTRIES {
        Some(name())
    } else if k == 0 {
        Some(all())
    } else {
        None
    }
}

fn agents_label(n: usize) -> String {
    format!("agents 1–{n}, one colour each")
}

/// `e_ij` with a comma once an id has two digits (`e_1,41`, not `e_141`).
fn edge_name(i: u32, j: u32) -> String {
    if i > 9 || j > 9 {
        format!("e_{i},{j}")
    } else {
        format!("e_{i}{j}")
    }
}

/// One curve of a panel.
#[derive(Debug, Clone)]
struct Curve {
    label: Option<String>,
    color: RGBColor,
    width: u32,
    dashed: bool,
    points: Vec<(f64, f64)>,
}

impl Curve {
    fn new(label: impl Into<String>, color: RGBColor, width: u32, points: Vec<(f64, f64)>) -> Self {
        Self { label: Some(label.into()), color, width, dashed: false, points }
    }
    fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
    fn labelled(mut self, label: Option<String>) -> Self {
        self.label = label;
        self
    }
}

/// A horizontal reference line.
#[derive(Debug, Clone)]
struct HLine {
    y: f64,
    label: String,
    color: RGBColor,
}

#[derive(Debug, Clone)]
struct Panel {
    title: String,
    x_label: String,
    y_label: String,
    curves: Vec<Curve>,
    hlines: Vec<HLine>,
    log_y: bool,
    legend: Option<SeriesLabelPosition>,
    x_range: Option<(f64, f64)>,
}

impl Panel {
    fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            curves: Vec::new(),
            hlines: Vec::new(),
            log_y: false,
            legend: Some(SeriesLabelPosition::UpperRight),
            x_range: None,
        }
    }
}

fn padded(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= 0.0 || span < 1e-12 * hi.abs().max(lo.abs()) {
        let d = if lo.abs() > 0.0 { 0.1 * lo.abs() } else { 1.0 };
        return (lo - d, hi + d);
    }
    (lo - frac * span, hi + frac * span)
}

fn finite_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)))
}

/// Splits points into runs of finite points (lines break at NaN and ±inf).
fn segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    let mut cur = Vec::new();
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            cur.push((x, y));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn de<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// A titled chart with labelled axes on `area`.
fn chart<'a, 'b: 'a>(
    area: &'a Area<'b>,
    st: Style,
    title: &str,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> Result<Chart<'a, 'b>, String> {
    ChartBuilder::on(area)
        .caption(title, (FONT, st.panel()))
        .margin(st.margin())
        .margin_right(st.margin() * 2)
        .x_label_area_size(st.x_area())
        .y_label_area_size(st.y_area())
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(de)
}

fn mesh(c: &mut Chart<'_, '_>, st: Style, x_label: &str, y_label: &str, log_y: bool) -> Result<(), String> {
    let (xr, yr) = (c.x_range(), c.y_range());
    let (xs, ys) = ((xr.end - xr.start).abs(), (yr.end - yr.start).abs());
    let fmt_log = |v: &f64| {
        let x = 10f64.powf(*v);
        if (x.log10() - x.log10().round()).abs() < 1e-9 {
            format!("1e{}", x.log10().round() as i32)
        } else {
            format!("{x:.1e}")
        }
    };
    let fmt_lin = |v: &f64, span: f64| {
        let v = if v.abs() < 1e-9 * span { 0.0 } else { *v };
        let a = v.abs();
        if a != 0.0 && !(1e-3..1e4).contains(&a) {
            format!("{v:.0e}")
        } else {
            let s = format!("{v:.4}");
            let s = s.trim_end_matches('0').trim_end_matches('.');
            if s == "-0" {
                "0".to_string()
            } else {
                s.to_string()
            }
        }
    };
    let fmt_x = |v: &f64| fmt_lin(v, xs);
    let fmt_y = |v: &f64| fmt_lin(v, ys);
    let mut m = c.configure_mesh();
    m.x_desc(x_label)
        .y_desc(y_label)
        .axis_desc_style((FONT, st.label()))
        .label_style((FONT, st.tick()))
        .light_line_style(RGBColor(238, 238, 238))
        .bold_line_style(RGBColor(215, 215, 215))
        .x_labels(8)
        .y_labels(if log_y { (ys.ceil() as usize + 1).clamp(3, 12) } else { 8 })
        .x_label_formatter(&fmt_x);
    if log_y {
        m.y_label_formatter(&fmt_log);
    } else {
        m.y_label_formatter(&fmt_y);
    }
    m.draw().map_err(de)
}

fn draw_curve<'a, 'b: 'a>(c: &mut Chart<'a, 'b>, curve: &Curve, st: Style) -> Result<(), String> {
    let style = ShapeStyle { color: curve.color.to_rgba(), filled: false, stroke_width: curve.width };
    let segs = segments(&curve.points);
    let dash = (st.px(9.0, 6.0), st.px(6.0, 4.0));
    let mut labelled = false;
    let empty = [Vec::new()];
    let segs: &[Vec<(f64, f64)>] = if segs.is_empty() { &empty } else { &segs };
    for seg in segs {
        let anno = if curve.dashed {
            c.draw_series(DashedLineSeries::new(seg.iter().copied(), dash.0, dash.1, style)).map_err(de)?
        } else {
            // Thick polylines are filled polygons with mitred joins in plotters,
            // which spike at the sharp turns of chattering signals: draw each
            // segment on its own instead (no joins).
            c.draw_series(seg.windows(2).map(|w| PathElement::new(vec![w[0], w[1]], style))).map_err(de)?
        };
        if let (Some(label), false) = (&curve.label, labelled) {
            let len = st.px(26.0, 18.0) as i32;
            let dashed = curve.dashed;
            anno.label(label.as_str()).legend(move |(x, y)| {
                if dashed {
                    let half = len / 3;
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(0, 0), (half, 0)], style)
                        + PathElement::new(vec![(2 * half, 0), (len, 0)], style)
                } else {
                    // Same element type as the dashed branch: a second, empty path.
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(0, 0), (len, 0)], style)
                        + PathElement::new(Vec::new(), style)
                }
            });
            labelled = true;
        }
    }
    Ok(())
}

fn legend<'a, 'b: 'a>(c: &mut Chart<'a, 'b>, st: Style, pos: SeriesLabelPosition) -> Result<(), String> {
    c.configure_series_labels()
        .position(pos)
        .margin(st.px(8.0, 5.0))
        .legend_area_size(st.px(34.0, 24.0))
        .label_font((FONT, st.legend()))
        .background_style(WHITE.mix(0.88))
        .border_style(RGBColor(160, 160, 160))
        .draw()
        .map_err(de)
}

fn draw_panel(area: &Area<'_>, st: Style, panel: &Panel) -> Result<(), String> {
    let to_y = |y: f64| {
        if panel.log_y {
            if y > 0.0 {
                y.log10()
            } else {
                f64::NAN
            }
        } else {
            y
        }
    };
    let curves: Vec<Curve> = panel
        .curves
        .iter()
        .map(|c| Curve { points: c.points.iter().map(|&(x, y)| (x, to_y(y))).collect(), ..c.clone() })
        .collect();
    let x = panel.x_range.unwrap_or_else(|| {
        let (a, b) = finite_range(curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)));
        if a.is_finite() && b > a {
            (a, b)
        } else {
            padded(a, b, 0.0)
        }
    });
    let in_x = |px: f64| px >= x.0 && px <= x.1;
    let (ya, yb) = finite_range(
        curves
            .iter()
            .flat_map(|c| c.points.iter().filter(|p| in_x(p.0)).map(|p| p.1))
            .chain(panel.hlines.iter().map(|h| to_y(h.y))),
    );
    let y = padded(ya, yb, 0.05);
    let mut c = chart(area, st, &panel.title, x, y)?;
    mesh(&mut c, st, &panel.x_label, &panel.y_label, panel.log_y)?;
    for curve in &curves {
        let pts: Vec<(f64, f64)> = curve.points.iter().copied().filter(|p| in_x(p.0)).collect();
        draw_curve(&mut c, &Curve { points: pts, ..curve.clone() }, st)?;
    }
    // Reference lines last, so a curve that runs along one (σ_min settling on
    // σ*) does not hide it.
    for h in &panel.hlines {
        let curve = Curve::new(h.label.clone(), h.color, st.line(), vec![(x.0, to_y(h.y)), (x.1, to_y(h.y))]).dashed();
        draw_curve(&mut c, &curve, st)?;
    }
    if let Some(pos) = panel.legend.clone() {
        legend(&mut c, st, pos)?;
    }
    Ok(())
}

fn dir_name(dir: &Path) -> String {
    dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// Renders one figure file: `draw` gets the area below the figure title.
fn render(
    path: &Path,
    opts: &PlotOptions,
    title: &str,
    draw: impl FnOnce(&Area<'_>, Style) -> Result<(), String>,
) -> Result<()> {
    ensure_font()?;
    let st = Style { s: opts.scale() };
    let plot_err = |message: String| ReportError::Plot { path: path.to_path_buf(), message };
    let (w, h) = (opts.width, opts.height);
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(de).map_err(plot_err)?;
        let body = root.titled(title, (FONT, st.title())).map_err(de).map_err(plot_err)?;
        draw(&body, st).map_err(plot_err)?;
        root.present().map_err(de).map_err(plot_err)?;
    }
    write_png(path, w, h, &buf)
}

/// Writes an RGB8 buffer as a PNG with the best deflate compression and
/// adaptive filtering (line plots compress well; figures stay small).
fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<()> {
    let file = std::fs::File::create(path).map_err(crate::error::io(path))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Best);
    enc.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
    let png_err =
        |e: png::EncodingError| ReportError::Plot { path: path.to_path_buf(), message: format!("PNG encoding: {e}") };
    let mut writer = enc.write_header().map_err(png_err)?;
    writer.write_image_data(rgb).map_err(png_err)?;
    writer.finish().map_err(png_err)?;
    Ok(())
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
            let mut first = true;
            for &(i, j) in &edges {
                let (i, j) = (i as usize, j as usize);
                if i == 0 || j == 0 || i > n || j > n {
                    continue;
                }
                let seg = vec![(last(p[i - 1][0]), last(p[i - 1][1])), (last(p[j - 1][0]), last(p[j - 1][1]))];
                if seg.iter().any(|q| !(q.0.is_finite() && q.1.is_finite())) {
                    continue;
                }
                let anno = c.draw_series(LineSeries::new(seg, edge_style)).map_err(de)?;
                if first {
                    let len = st.px(26.0, 18.0) as i32;
                    anno.label(format!("final formation at t = {t_end:.3} s ({} edges)", edges.len()))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_formations_get_one_legend_entry_and_unambiguous_edge_names() {
        let label = |k, n| series_label(k, n, || format!("agent {}", k + 1), || agents_label(n));
        assert_eq!(label(3, 4).as_deref(), Some("agent 4"));
        assert_eq!(label(0, 1000).as_deref(), Some("agents 1–1000, one colour each"));
        assert_eq!(label(1, 1000), None);
        assert_eq!(edge_name(1, 3), "e_13");
        assert_eq!(edge_name(1, 41), "e_1,41");
        assert_ne!(edge_name(14, 1), edge_name(1, 41));
    }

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
