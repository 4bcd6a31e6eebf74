//! Line-chart figures for `plot` and `experiment`: a grid of panels, each with labelled line
//! series, drawn with plotters to PNG or SVG (chosen by the output's extension).
//!
//! Text uses DejaVu Sans embedded in the binary and registered with plotters' ab_glyph
//! backend, so drawing needs no system fonts (no fontconfig). Series longer than
//! [`MAX_POINTS_PER_SERIES`] are decimated by striding, which keeps SVGs small; the shape of a
//! 10 kHz recording is unaffected at figure resolution.

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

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

/// One chart in the grid.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    /// Title above the chart.
    pub title: String,
    /// X axis label with unit.
    pub x_label: String,
    /// Y axis label with unit.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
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

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel) -> Result<()> {
    let xs = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0));
    let ys = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1));
    let (x0, x1) = range(xs);
    let (y0, y1) = range(ys);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FONT, CAPTION_PX))
        .margin(6)
        .x_label_area_size(34)
        .y_label_area_size(52)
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
    for (k, s) in panel.series.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let pts: Vec<(f64, f64)> = decimate(&s.points, MAX_POINTS_PER_SERIES)
            .into_iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(1)))
            .map_err(|e| anyhow!("series: {e}"))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    if panel.series.iter().any(|s| !s.label.is_empty()) {
        chart
            .configure_series_labels()
            .label_font((FONT, LABEL_PX))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| anyhow!("legend: {e}"))?;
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
