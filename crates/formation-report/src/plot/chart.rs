//! Shared chart helpers: the embedded font, styles and colours, legend labels,
//! panels of curves, axes, and rendering a figure to PNG.

use super::PlotOptions;
use crate::error::{ReportError, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::Path;
use std::sync::OnceLock;

static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static FONT_OK: OnceLock<bool> = OnceLock::new();
pub(super) const FONT: &str = "sans-serif";

/// Registers the embedded font with plotters (once per process).
pub fn ensure_font() -> Result<()> {
    let ok = *FONT_OK.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    if ok {
        Ok(())
    } else {
        Err(ReportError::Font)
    }
}

/// Font sizes and line widths scaled to the figure size.
#[derive(Debug, Clone, Copy)]
pub(super) struct Style {
    s: f64,
}

impl Style {
    pub(super) fn px(&self, base: f64, min: f64) -> u32 {
        (base * self.s).max(min).round() as u32
    }
    pub(super) fn title(&self) -> u32 {
        self.px(28.0, 16.0)
    }
    pub(super) fn panel(&self) -> u32 {
        self.px(21.0, 14.0)
    }
    pub(super) fn label(&self) -> u32 {
        self.px(18.0, 13.0)
    }
    pub(super) fn tick(&self) -> u32 {
        self.px(15.0, 12.0)
    }
    pub(super) fn legend(&self) -> u32 {
        self.px(15.0, 12.0)
    }
    pub(super) fn line(&self) -> u32 {
        self.px(2.0, 1.0)
    }
    pub(super) fn margin(&self) -> u32 {
        self.px(10.0, 6.0)
    }
    pub(super) fn x_area(&self) -> u32 {
        self.px(50.0, 38.0)
    }
    pub(super) fn y_area(&self) -> u32 {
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

pub(super) fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

pub(super) const TARGET: RGBColor = RGBColor(0, 0, 0);

/// Most agents (or edges) given a legend entry each; above it one entry
/// stands for all of them, so the legend never covers the plot.
const MAX_LEGEND_ENTRIES: usize = 12;

/// Legend text of series `k` of `n` (named by `name`), or `None` once `n`
/// is too large for one entry each: then only the first series carries
/// `all` (e.g. "agents 1–1000, one colour each").
pub(super) fn series_label(
    k: usize,
    n: usize,
    name: impl FnOnce() -> String,
    all: impl FnOnce() -> String,
) -> Option<String> {
    if n <= MAX_LEGEND_ENTRIES {
        Some(name())
    } else if k == 0 {
        Some(all())
    } else {
        None
    }
}

pub(super) fn agents_label(n: usize) -> String {
    format!("agents 1–{n}, one colour each")
}

/// `e_ij` with a comma once an id has two digits (`e_1,41`, not `e_141`).
pub(super) fn edge_name(i: u32, j: u32) -> String {
    if i > 9 || j > 9 {
        format!("e_{i},{j}")
    } else {
        format!("e_{i}{j}")
    }
}

/// One curve of a panel.
#[derive(Debug, Clone)]
pub(super) struct Curve {
    pub(super) label: Option<String>,
    pub(super) color: RGBColor,
    pub(super) width: u32,
    pub(super) dashed: bool,
    pub(super) points: Vec<(f64, f64)>,
}

impl Curve {
    pub(super) fn new(label: impl Into<String>, color: RGBColor, width: u32, points: Vec<(f64, f64)>) -> Self {
        Self { label: Some(label.into()), color, width, dashed: false, points }
    }
    pub(super) fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
    pub(super) fn labelled(mut self, label: Option<String>) -> Self {
        self.label = label;
        self
    }
}

/// A horizontal reference line.
#[derive(Debug, Clone)]
pub(super) struct HLine {
    pub(super) y: f64,
    pub(super) label: String,
    pub(super) color: RGBColor,
}

#[derive(Debug, Clone)]
pub(super) struct Panel {
    pub(super) title: String,
    pub(super) x_label: String,
    pub(super) y_label: String,
    pub(super) curves: Vec<Curve>,
    pub(super) hlines: Vec<HLine>,
    /// Vertical marks (scenario events): at x, labelled.
    pub(super) vlines: Vec<(f64, String)>,
    pub(super) log_y: bool,
    pub(super) legend: Option<SeriesLabelPosition>,
    pub(super) x_range: Option<(f64, f64)>,
}

impl Panel {
    pub(super) fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            curves: Vec::new(),
            hlines: Vec::new(),
            vlines: Vec::new(),
            log_y: false,
            legend: Some(SeriesLabelPosition::UpperRight),
            x_range: None,
        }
    }
}

pub(super) fn padded(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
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

pub(super) fn finite_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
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

pub(super) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
pub(super) type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

pub(super) fn de<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// A titled chart with labelled axes on `area`.
pub(super) fn chart<'a, 'b: 'a>(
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

pub(super) fn mesh(c: &mut Chart<'_, '_>, st: Style, x_label: &str, y_label: &str, log_y: bool) -> Result<(), String> {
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

pub(super) fn draw_curve<'a, 'b: 'a>(c: &mut Chart<'a, 'b>, curve: &Curve, st: Style) -> Result<(), String> {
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

pub(super) fn legend<'a, 'b: 'a>(c: &mut Chart<'a, 'b>, st: Style, pos: SeriesLabelPosition) -> Result<(), String> {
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

pub(super) fn draw_panel(area: &Area<'_>, st: Style, panel: &Panel) -> Result<(), String> {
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
    for (k, (vx, label)) in panel.vlines.iter().filter(|(vx, _)| in_x(*vx)).enumerate() {
        let shade = RGBColor(150, 60, 150);
        let name = if k == 0 { format!("event: {label}") } else { label.clone() };
        let curve = Curve::new(name, shade, st.line(), vec![(*vx, y.0), (*vx, y.1)]).dashed();
        draw_curve(&mut c, &curve, st)?;
    }
    if let Some(pos) = panel.legend.clone() {
        legend(&mut c, st, pos)?;
    }
    Ok(())
}

/// Renders one figure file: `draw` gets the area below the figure title.
pub(super) fn render(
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
}
