//! Line-chart figures for `plot` and `experiment`: a grid of panels, each with labelled line
//! series, an optional caption line (max/RMS figures), optional event markers (dashed
//! vertical lines, labelled in a strip above the plotting area) and optionally equal aspect
//! (XY paths), drawn with plotters to PNG or SVG (chosen by the output's extension). Legends
//! are placed where they cover no data ([`legend`]).
//!
//! Text uses DejaVu Sans embedded in the binary and registered with plotters' ab_glyph
//! backend, so drawing needs no system fonts (no fontconfig). Series longer than
//! [`MAX_POINTS_PER_SERIES`] are decimated by striding, which keeps SVGs small; the shape of a
//! 10 kHz recording is unaffected at figure resolution.

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;
use std::sync::OnceLock;

pub mod legend;

/// Font family name the figures use (registered from the embedded TTF).
const FONT: &str = "sans-serif";

/// The embedded font (DejaVu Sans, assets/fonts).
static DEJAVU_SANS: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");

/// Font sizes of the figures, px. All even: plotters' ab_glyph backend places each glyph at
/// `trunc(size / 2 + top)` on its own, so at an odd size a small glyph (the decimal point, a
/// comma) lands a pixel off its neighbours' baseline and reads as a raised "0·5"; at an even
/// size every glyph gets the same baseline (the test `decimal_points_sit_on_the_baseline`).
const TITLE_PX: u32 = 18;
/// Panel captions.
const CAPTION_PX: u32 = 14;
/// Tick labels and legends.
const LABEL_PX: u32 = 12;
/// Axis descriptions.
const DESC_PX: u32 = 12;

/// Longest series drawn as is; longer ones are strided down to about this many points.
pub const MAX_POINTS_PER_SERIES: usize = 4000;

/// Line colours, in series order.
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(90, 90, 90),
];

/// One line of a panel.
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points (x, y); non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series from a label and points.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
        }
    }
}

/// What a marker stands for; it chooses the marker's colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MarkerKind {
    /// The controller mode changed.
    Mode,
    /// An activity or command started (move, track, train, servo, ...).
    #[default]
    Start,
    /// An activity ended (settled, track done, ...).
    End,
    /// A fault was latched.
    Fault,
    /// Anything else the recording marks (an event this version does not know).
    Other,
    /// A scan line starts: drawn, never labelled (a scan has many lines).
    Line,
}

impl MarkerKind {
    /// Its name in `--json` output.
    pub const fn as_str(self) -> &'static str {
        match self {
            MarkerKind::Mode => "mode",
            MarkerKind::Start => "start",
            MarkerKind::End => "end",
            MarkerKind::Fault => "fault",
            MarkerKind::Other => "other",
            MarkerKind::Line => "line",
        }
    }
}

/// A vertical line across a time panel at `x`, with a short label above the plotting area.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Marker {
    /// Position on the x axis (the panel's unit).
    pub x: f64,
    /// Short label ("mode pi-nn", "track circle", "fault encoder_jump").
    pub label: String,
    /// Its kind.
    pub kind: MarkerKind,
}

/// One chart in the grid.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    /// Title above the chart.
    pub title: String,
    /// A second line under the title in a smaller font (figures such as max/RMS and what
    /// they are computed over); empty for none.
    pub note: String,
    /// X axis label with unit.
    pub x_label: String,
    /// Y axis label with unit.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Vertical markers (events) with labels.
    pub markers: Vec<Marker>,
    /// One unit on x is as long as one on y (an XY path: a circle looks round).
    pub equal_aspect: bool,
}

/// A figure: a title and panels laid out row by row in `cols` columns.
#[derive(Debug, Clone)]
pub struct Figure {
    /// Title across the top.
    pub title: String,
    /// Number of columns of the grid (rows follow from the number of panels).
    pub cols: usize,
    /// The panels.
    pub panels: Vec<Panel>,
}

fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, DEJAVU_SANS).is_ok()
    });
    if ok {
        Ok(())
    } else {
        bail!("the embedded font could not be loaded")
    }
}

/// Strides `points` down to about `max` points, keeping the last one.
pub fn decimate(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max || max < 2 {
        return points.to_vec();
    }
    let stride = points.len().div_ceil(max);
    let mut out: Vec<(f64, f64)> = points.iter().step_by(stride).copied().collect();
    if let Some(last) = points.last() {
        if out.last() != Some(last) {
            out.push(*last);
        }
    }
    out
}

/// Padded [min, max] of the finite values, never empty.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    let pad = if span > 0.0 {
        span * 0.05
    } else {
        lo.abs().max(1.0) * 0.05
    };
    (lo - pad, hi + pad)
}

/// A tick label for `v` on an axis spanning `span`: as many decimals as the ticks' spacing
/// (about a tenth of the span) needs, and never "-0.0" (a value that rounds to zero is 0).
fn tick_label(v: f64, span: f64) -> String {
    let step = (span.abs() / 10.0).max(1e-12);
    let decimals = (-step.log10().floor()).clamp(0.0, 6.0) as usize;
    let s = format!("{v:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// Rows of marker labels above a time panel; a label that finds no room in either row is
/// left out (its line is still drawn).
const MARKER_LABEL_ROWS: u32 = 2;

/// Inner margin of a legend box and the length of its line symbol, px.
const LEGEND_MARGIN_PX: u32 = 6;
/// Room for a legend entry's line symbol, px.
const LEGEND_SYMBOL_PX: u32 = 24;

/// The colour of a marker of `kind`.
fn marker_color(kind: MarkerKind) -> RGBColor {
    match kind {
        MarkerKind::Mode => RGBColor(148, 103, 189),
        MarkerKind::Start => RGBColor(30, 130, 30),
        MarkerKind::End => RGBColor(110, 110, 110),
        MarkerKind::Fault => RGBColor(214, 39, 40),
        MarkerKind::Other => RGBColor(220, 110, 0),
        MarkerKind::Line => RGBColor(150, 180, 210),
    }
}

/// `x` × `y` widened around their centres so that one unit is as many pixels on both axes
/// of a `plot_px` plotting area.
pub fn equal_aspect(x: (f64, f64), y: (f64, f64), plot_px: (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let per_px = ((x.1 - x.0) / plot_px.0).max((y.1 - y.0) / plot_px.1);
    let widen = |r: (f64, f64), px: f64| {
        let c = 0.5 * (r.0 + r.1);
        (c - 0.5 * per_px * px, c + 0.5 * per_px * px)
    };
    (widen(x, plot_px.0), widen(y, plot_px.1))
}

/// Size of the legend box plotters draws for `labels`, px (its own layout: the text block,
/// the symbol room and a margin on each side).
fn legend_box_px(labels: &[&str]) -> Result<(f64, f64)> {
    let style: TextStyle = (FONT, LABEL_PX).into_font().into();
    let mut text = MultiLineText::<_, &str>::new((0, 0), &style);
    for l in labels {
        text.push_line(*l);
    }
    let (w, h) = text
        .estimate_dimension()
        .map_err(|e| anyhow!("legend text: {e:?}"))?;
    let m = 2 * LEGEND_MARGIN_PX as i32;
    Ok((f64::from(w + LEGEND_SYMBOL_PX as i32 + m), f64::from(h + m)))
}

/// The chart layout of every panel: margins, label areas, and `strip_px` above the
/// plotting area for marker labels.
fn chart_builder<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    strip_px: u32,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.margin(6)
        .margin_top(6 + strip_px)
        .x_label_area_size(34)
        .y_label_area_size(52);
    b
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel) -> Result<()> {
    let mut area = area.clone();
    if !panel.title.is_empty() {
        area = area
            .titled(&panel.title, (FONT, CAPTION_PX))
            .map_err(|e| anyhow!("title: {e}"))?;
    }
    if !panel.note.is_empty() {
        area = area
            .titled(&panel.note, (FONT, LABEL_PX))
            .map_err(|e| anyhow!("note: {e}"))?;
    }
    let strip_px = if panel.markers.is_empty() {
        0
    } else {
        MARKER_LABEL_ROWS * (LABEL_PX + 2) + 2
    };
    let builder = |area| chart_builder(area, strip_px);
    // The plotting area's size does not depend on the ranges: measure it first (building a
    // chart without a caption draws nothing).
    let plot_px = {
        let probe = builder(&area)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)
            .map_err(|e| anyhow!("chart: {e}"))?;
        let (w, h) = probe.plotting_area().dim_in_pixel();
        (f64::from(w.max(1)), f64::from(h.max(1)))
    };
    let drawn: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|s| {
            decimate(&s.points, MAX_POINTS_PER_SERIES)
                .into_iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect()
        })
        .collect();
    let mut x_range = range(drawn.iter().flatten().map(|p| p.0));
    let mut y_range = range(drawn.iter().flatten().map(|p| p.1));
    if panel.equal_aspect {
        (x_range, y_range) = equal_aspect(x_range, y_range, plot_px);
    }
    let labels: Vec<&str> = panel
        .series
        .iter()
        .map(|s| s.label.as_str())
        .filter(|l| !l.is_empty())
        .collect();
    let legend = if labels.is_empty() {
        None
    } else {
        let refs: Vec<&[(f64, f64)]> = drawn.iter().map(Vec::as_slice).collect();
        let place = legend::place_legend(&refs, x_range, y_range, plot_px, legend_box_px(&labels)?);
        if place.y_range != y_range && panel.equal_aspect {
            // Headroom on y: widen x to keep the scale (the data keep their heights in
            // pixels, so the box stays clear of them).
            (x_range, _) = equal_aspect(x_range, place.y_range, plot_px);
        }
        y_range = place.y_range;
        Some(place)
    };
    let (x0, x1) = x_range;
    let (y0, y1) = y_range;
    let mut chart = builder(&area)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| anyhow!("chart: {e}"))?;
    let x_tick = |v: &f64| tick_label(*v, x1 - x0);
    let y_tick = |v: &f64| tick_label(*v, y1 - y0);
    chart
        .configure_mesh()
        .x_label_formatter(&x_tick)
        .y_label_formatter(&y_tick)
        .x_desc(&panel.x_label)
        .y_desc(&panel.y_label)
        .label_style((FONT, LABEL_PX))
        .axis_desc_style((FONT, DESC_PX))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| anyhow!("mesh: {e}"))?;
    // Markers beneath the data, dashed so that they do not read as data.
    let shown: Vec<&Marker> = panel
        .markers
        .iter()
        .filter(|m| m.x.is_finite() && m.x >= x0 && m.x <= x1)
        .collect();
    for m in &shown {
        chart
            .draw_series(DashedLineSeries::new(
                [(m.x, y0), (m.x, y1)],
                4,
                3,
                marker_color(m.kind).mix(0.8).stroke_width(1),
            ))
            .map_err(|e| anyhow!("marker: {e}"))?;
    }
    for (k, (s, pts)) in panel.series.iter().zip(drawn).enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let drawn = chart
            .draw_series(LineSeries::new(pts, color.stroke_width(1)))
            .map_err(|e| anyhow!("series: {e}"))?;
        if !s.label.is_empty() {
            drawn
                .label(s.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
        }
    }
    if let Some(place) = legend {
        chart
            .configure_series_labels()
            .label_font((FONT, LABEL_PX))
            .margin(LEGEND_MARGIN_PX)
            .legend_area_size(LEGEND_SYMBOL_PX)
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::Coordinate(
                place.rect_px.x0.round() as i32,
                place.rect_px.y0.round() as i32,
            ))
            .draw()
            .map_err(|e| anyhow!("legend: {e}"))?;
    }
    draw_marker_labels(
        &area,
        &chart.plotting_area().get_pixel_range(),
        &shown,
        x_range,
    )
}

/// The markers' labels in the strip above the plotting area (`plot` is its pixel range on
/// the backend): each starts just right of its line, in the lowest row where it overlaps no
/// other label; one that fits no row is left out.
fn draw_marker_labels<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    plot: &(std::ops::Range<i32>, std::ops::Range<i32>),
    markers: &[&Marker],
    x_range: (f64, f64),
) -> Result<()> {
    let base = area.get_base_pixel();
    let (left, right) = (plot.0.start - base.0, plot.0.end - base.0);
    let top = plot.1.start - base.1;
    let mut row_end = [i32::MIN; MARKER_LABEL_ROWS as usize];
    let mut sorted = markers.to_vec();
    sorted.sort_by(|a, b| a.x.total_cmp(&b.x));
    for m in sorted {
        if m.label.is_empty() || m.kind == MarkerKind::Line {
            continue;
        }
        let color = marker_color(m.kind);
        let style = TextStyle::from((FONT, LABEL_PX).into_font())
            .color(&color)
            .pos(Pos::new(HPos::Left, VPos::Bottom));
        let (w, _) = area
            .estimate_text_size(&m.label, &style)
            .map_err(|e| anyhow!("marker label: {e}"))?;
        let line_x = left
            + ((m.x - x_range.0) / (x_range.1 - x_range.0) * f64::from(right - left)).round()
                as i32;
        let x = (line_x + 2).min(right - w as i32).max(left);
        let Some(row) = row_end.iter().position(|&end| x >= end + 4) else {
            continue;
        };
        row_end[row] = x + w as i32;
        let y = top - 2 - row as i32 * (LABEL_PX as i32 + 2);
        area.draw(&Text::new(m.label.clone(), (x, y), style))
            .map_err(|e| anyhow!("marker label: {e}"))?;
    }
    Ok(())
}

fn draw_on<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, fig: &Figure) -> Result<()> {
    root.fill(&WHITE).map_err(|e| anyhow!("fill: {e}"))?;
    let root = root
        .titled(&fig.title, (FONT, TITLE_PX))
        .map_err(|e| anyhow!("title: {e}"))?;
    let cols = fig.cols.max(1);
    let rows = fig.panels.len().div_ceil(cols).max(1);
    let areas = root.split_evenly((rows, cols));
    for (panel, area) in fig.panels.iter().zip(areas.iter()) {
        draw_panel(area, panel)?;
    }
    root.present().map_err(|e| anyhow!("write: {e}"))?;
    Ok(())
}

/// Draws `fig` into `out` (`.png` or `.svg`) at `size` pixels.
pub fn draw(fig: &Figure, out: &Path, size: (u32, u32)) -> Result<()> {
    register_font()?;
    // Created here first so that a missing directory or a read-only place is reported as
    // the OS says it, on the path the user gave (the drawing backends report it as a debug
    // dump of their own error type).
    std::fs::File::create(out).with_context(|| format!("cannot write {}", out.display()))?;
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("png") => draw_on(BitMapBackend::new(out, size).into_drawing_area(), fig),
        Some("svg") => draw_on(SVGBackend::new(out, size).into_drawing_area(), fig),
        _ => bail!(
            "unsupported image format `{}` (use .png or .svg)",
            out.display()
        ),
    }
    .with_context(|| format!("drawing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimate_keeps_ends_and_bounds_length() {
        let pts: Vec<(f64, f64)> = (0..10_001).map(|i| (i as f64, 0.0)).collect();
        let d = decimate(&pts, 1000);
        assert!(d.len() <= 1002);
        assert_eq!(d[0], (0.0, 0.0));
        assert_eq!(*d.last().unwrap(), (10_000.0, 0.0));
        assert_eq!(decimate(&pts[..5], 1000).len(), 5);
    }

    #[test]
    fn range_is_padded_and_never_empty() {
        assert_eq!(range([f64::NAN].into_iter()), (0.0, 1.0));
        let (lo, hi) = range([2.0, 2.0].into_iter());
        assert!(lo < 2.0 && hi > 2.0);
    }

    /// The lowest row with ink of `text` drawn at `size` px at the same place.
    fn bottom_row(text: &str, size: u32) -> usize {
        let (w, h) = (40usize, 40usize);
        let mut buf = vec![255u8; w * h * 3];
        {
            let root =
                BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
            root.draw(&Text::new(text, (4, 8), (FONT, size).into_font()))
                .unwrap();
            root.present().unwrap();
        }
        (0..h)
            .rev()
            .find(|y| (0..w).any(|x| buf[(y * w + x) * 3] < 128))
            .expect("some ink")
    }

    #[test]
    fn tick_labels_have_the_spacing_s_decimals_and_no_negative_zero() {
        assert_eq!(tick_label(-0.0001, 8.0), "0.0");
        assert_eq!(tick_label(-0.04, 8.0), "0.0");
        assert_eq!(tick_label(-0.5, 8.0), "-0.5");
        assert_eq!(tick_label(2.5, 8.0), "2.5");
        assert_eq!(tick_label(1500.0, 4000.0), "1500");
        assert_eq!(tick_label(0.125, 0.2), "0.12");
    }

    #[test]
    fn decimal_points_sit_on_the_baseline() {
        register_font().unwrap();
        for size in [TITLE_PX, CAPTION_PX, LABEL_PX, DESC_PX] {
            assert_eq!(
                bottom_row(".", size),
                bottom_row("0", size),
                "at {size} px the decimal point is off the digits' baseline"
            );
        }
    }

    #[test]
    fn equal_aspect_gives_both_axes_the_same_scale() {
        let (x, y) = equal_aspect((0.0, 10.0), (0.0, 2.0), (400.0, 200.0));
        assert_eq!(x, (0.0, 10.0));
        assert_eq!(y, (-1.5, 3.5));
        assert_eq!((x.1 - x.0) / 400.0, (y.1 - y.0) / 200.0);
    }

    #[test]
    fn draws_png_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        let fig = Figure {
            title: "test".into(),
            cols: 2,
            panels: vec![
                Panel {
                    title: "sine".into(),
                    x_label: "t [s]".into(),
                    y_label: "x [µm]".into(),
                    series: vec![Series::new(
                        "x",
                        (0..500)
                            .map(|i| (i as f64, (i as f64 * 0.1).sin()))
                            .collect(),
                    )],
                    note: "max 1.000 µm".into(),
                    markers: vec![
                        Marker {
                            x: 100.0,
                            label: "track circle".into(),
                            kind: MarkerKind::Start,
                        },
                        Marker {
                            x: 101.0,
                            label: "fault encoder_jump".into(),
                            kind: MarkerKind::Fault,
                        },
                        // Outside the data: not drawn.
                        Marker {
                            x: 900.0,
                            label: "late".into(),
                            kind: MarkerKind::End,
                        },
                    ],
                    ..Panel::default()
                },
                Panel {
                    title: "circle".into(),
                    series: vec![Series::new(
                        "path",
                        (0..500).map(|i| (i as f64 * 0.02).sin_cos()).collect(),
                    )],
                    equal_aspect: true,
                    ..Panel::default()
                },
                Panel::default(),
            ],
        };
        for name in ["f.png", "f.svg"] {
            let p = dir.path().join(name);
            draw(&fig, &p, (600, 400)).unwrap();
            assert!(std::fs::metadata(&p).unwrap().len() > 1000);
        }
        assert!(draw(&fig, &dir.path().join("f.gif"), (600, 400)).is_err());
        let missing = dir.path().join("no/such/dir/f.png");
        let e = format!("{:#}", draw(&fig, &missing, (600, 400)).unwrap_err());
        assert!(
            e.starts_with("cannot write ") && e.contains("No such file"),
            "{e}"
        );
        assert!(!e.contains("Os {") && !e.contains("kind:"), "{e}");
    }
}
