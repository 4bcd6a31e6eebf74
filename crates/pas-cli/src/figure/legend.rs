//! Where a panel's legend goes so that it covers no data: a pure function of the series'
//! points, the panel's ranges and sizes in pixels ([`place_legend`]), so that the rule is
//! tested without drawing.
//!
//! The rule: the first corner of the plotting area (upper right, upper left, lower right,
//! lower left) whose legend box, grown by [`CLEARANCE_PX`], no drawn line passes through —
//! every segment between consecutive points is checked, not only the points, since the
//! lines are what a reader sees. When the data leave no corner free (a sine that fills the
//! panel), the y range is raised until the box fits in the upper right above the highest
//! point: the legend then sits in headroom of its own instead of on the data.

/// A corner of the plotting area.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corner {
    /// Top right.
    UpperRight,
    /// Top left.
    UpperLeft,
    /// Bottom right.
    LowerRight,
    /// Bottom left.
    LowerLeft,
}

/// The corners in the order they are tried.
pub const CORNERS: [Corner; 4] = [
    Corner::UpperRight,
    Corner::UpperLeft,
    Corner::LowerRight,
    Corner::LowerLeft,
];

/// Distance of the legend box from the plotting area's edges, px (what plotters' own corner
/// positions use).
pub const INSET_PX: f64 = 5.0;

/// Room kept free around the box, px: the lines are a pixel or two wide and their points are
/// rounded to pixels when drawn.
pub const CLEARANCE_PX: f64 = 3.0;

/// A rectangle in pixels of the plotting area (x right, y down, origin top left).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectPx {
    /// Left edge.
    pub x0: f64,
    /// Top edge.
    pub y0: f64,
    /// Right edge.
    pub x1: f64,
    /// Bottom edge.
    pub y1: f64,
}

impl RectPx {
    /// The rectangle grown by `d` on every side.
    pub fn grown(self, d: f64) -> RectPx {
        RectPx {
            x0: self.x0 - d,
            y0: self.y0 - d,
            x1: self.x1 + d,
            y1: self.y1 + d,
        }
    }

    /// Whether the segment `a`–`b` has a point inside (Liang–Barsky clipping).
    pub fn meets_segment(&self, a: (f64, f64), b: (f64, f64)) -> bool {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [
            (-dx, a.0 - self.x0),
            (dx, self.x1 - a.0),
            (-dy, a.1 - self.y0),
            (dy, self.y1 - a.1),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return false;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }
}

/// Where the legend goes: its corner, the y range to draw the panel with (the data's, or
/// raised to make headroom) and its box in pixels of the plotting area.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegendPlace {
    /// The corner.
    pub corner: Corner,
    /// The y range to draw the panel with.
    pub y_range: (f64, f64),
    /// The legend's box, px of the plotting area.
    pub rect_px: RectPx,
}

/// Maps data points to pixels of a `plot_px` plotting area showing `x_range` × `y_range`.
pub fn to_px(
    p: (f64, f64),
    x_range: (f64, f64),
    y_range: (f64, f64),
    plot_px: (f64, f64),
) -> (f64, f64) {
    (
        (p.0 - x_range.0) / (x_range.1 - x_range.0) * plot_px.0,
        (y_range.1 - p.1) / (y_range.1 - y_range.0) * plot_px.1,
    )
}

/// The box of a `box_px` legend in `corner` of a `plot_px` plotting area.
pub fn corner_rect(corner: Corner, plot_px: (f64, f64), box_px: (f64, f64)) -> RectPx {
    let (w, h) = plot_px;
    let (bw, bh) = box_px;
    let x0 = match corner {
        Corner::UpperLeft | Corner::LowerLeft => INSET_PX,
        Corner::UpperRight | Corner::LowerRight => w - bw - INSET_PX,
    };
    let y0 = match corner {
        Corner::UpperLeft | Corner::UpperRight => INSET_PX,
        Corner::LowerLeft | Corner::LowerRight => h - bh - INSET_PX,
    };
    RectPx {
        x0,
        y0,
        x1: x0 + bw,
        y1: y0 + bh,
    }
}

/// Whether any line of `series` (drawn in `x_range` × `y_range` on `plot_px`) enters `rect`.
/// Non-finite points are skipped, as the drawing skips them.
pub fn covers_data(
    rect: RectPx,
    series: &[&[(f64, f64)]],
    x_range: (f64, f64),
    y_range: (f64, f64),
    plot_px: (f64, f64),
) -> bool {
    series.iter().any(|pts| {
        let px: Vec<(f64, f64)> = pts
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|&p| to_px(p, x_range, y_range, plot_px))
            .collect();
        match px.as_slice() {
            [] => false,
            [only] => rect.meets_segment(*only, *only),
            _ => px.windows(2).any(|s| rect.meets_segment(s[0], s[1])),
        }
    })
}

/// Places a `box_px` legend on a `plot_px` plotting area showing `series` in `x_range` ×
/// `y_range` (see the module docs for the rule). The returned box, grown by
/// [`CLEARANCE_PX`], meets no line of the series drawn in the returned y range.
pub fn place_legend(
    series: &[&[(f64, f64)]],
    x_range: (f64, f64),
    y_range: (f64, f64),
    plot_px: (f64, f64),
    box_px: (f64, f64),
) -> LegendPlace {
    for corner in CORNERS {
        let rect = corner_rect(corner, plot_px, box_px);
        if !covers_data(rect.grown(CLEARANCE_PX), series, x_range, y_range, plot_px) {
            return LegendPlace {
                corner,
                y_range,
                rect_px: rect,
            };
        }
    }
    // Headroom: the old top of the range maps to `room` px below the plotting area's top,
    // one pixel below the grown box, so every point (all at or under the old top) is clear.
    let room = INSET_PX + box_px.1 + CLEARANCE_PX + 1.0;
    let h = plot_px.1;
    let span = y_range.1 - y_range.0;
    // A box taller than most of the panel cannot be helped by headroom; keep the data's
    // range (the panel is too small for its legend).
    let y_top = if room < 0.8 * h {
        y_range.1 + room / (h - room) * span
    } else {
        y_range.1
    };
    LegendPlace {
        corner: Corner::UpperRight,
        y_range: (y_range.0, y_top),
        rect_px: corner_rect(Corner::UpperRight, plot_px, box_px),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const PLOT: (f64, f64) = (400.0, 250.0);
    const BOX: (f64, f64) = (120.0, 50.0);

    fn sine(n: usize, periods: f64, amp: f64) -> Vec<(f64, f64)> {
        (0..n)
            .map(|i| {
                let t = i as f64 / (n - 1) as f64;
                (t, amp * (2.0 * PI * periods * t).sin())
            })
            .collect()
    }

    /// The property the drawing relies on: the returned box meets no line.
    fn assert_clear(series: &[&[(f64, f64)]], x: (f64, f64), y: (f64, f64)) -> LegendPlace {
        let place = place_legend(series, x, y, PLOT, BOX);
        assert!(
            !covers_data(
                place.rect_px.grown(CLEARANCE_PX),
                series,
                x,
                place.y_range,
                PLOT
            ),
            "legend {place:?} covers data"
        );
        // And it is inside the plotting area.
        let r = place.rect_px;
        assert!(
            r.x0 >= 0.0 && r.y0 >= 0.0 && r.x1 <= PLOT.0 && r.y1 <= PLOT.1,
            "{r:?}"
        );
        place
    }

    #[test]
    fn segments_meet_rectangles_where_they_cross_them() {
        let r = RectPx {
            x0: 10.0,
            y0: 10.0,
            x1: 20.0,
            y1: 20.0,
        };
        // Crossing with both ends outside: the points alone would miss it.
        assert!(r.meets_segment((0.0, 15.0), (30.0, 15.0)));
        assert!(r.meets_segment((15.0, 15.0), (15.0, 15.0)));
        assert!(!r.meets_segment((0.0, 0.0), (30.0, 5.0)));
        assert!(!r.meets_segment((0.0, 25.0), (25.0, 40.0)));
        assert!(!r.meets_segment((21.0, 0.0), (21.0, 30.0)));
    }

    #[test]
    fn a_free_upper_right_corner_is_taken_as_it_is() {
        // A ramp from bottom left to the middle: the upper right is empty.
        let ramp: Vec<(f64, f64)> = (0..100).map(|i| (i as f64, i as f64 * 0.5)).collect();
        let place = assert_clear(&[&ramp], (0.0, 100.0), (0.0, 100.0));
        assert_eq!(place.corner, Corner::UpperRight);
        assert_eq!(place.y_range, (0.0, 100.0));
    }

    #[test]
    fn data_in_the_upper_right_send_the_legend_to_another_corner() {
        // Fig. 11's shape before: errors that grow to the right and fill its top right.
        let rising: Vec<(f64, f64)> = (0..200)
            .map(|i| (i as f64, (i as f64 / 20.0).sin() * i as f64 / 2.0))
            .collect();
        let place = assert_clear(&[&rising], (0.0, 200.0), (-100.0, 100.0));
        assert_ne!(place.corner, Corner::UpperRight);
        assert_eq!(place.y_range, (-100.0, 100.0), "a corner was free");
        // A step up: the left is low, the right is high (upper left and lower right free).
        let step: Vec<(f64, f64)> = vec![(0.0, 0.0), (50.0, 0.0), (50.0, 10.0), (100.0, 10.0)];
        let place = assert_clear(&[&step], (0.0, 100.0), (-0.5, 10.5));
        assert_eq!(place.corner, Corner::UpperLeft);
    }

    #[test]
    fn data_in_every_corner_raise_the_range_and_the_legend_sits_above_them() {
        let a = sine(2000, 5.0, 1.0);
        let b = sine(2000, 5.5, 0.8);
        let y = (-1.05, 1.05);
        let place = assert_clear(&[&a, &b], (0.0, 1.0), y);
        assert_eq!(place.corner, Corner::UpperRight);
        assert_eq!(place.y_range.0, y.0);
        assert!(place.y_range.1 > y.1, "{place:?}");
        // Every point is below the box.
        for p in a.iter().chain(&b) {
            let (_, py) = to_px(*p, (0.0, 1.0), place.y_range, PLOT);
            assert!(py > place.rect_px.y1 + CLEARANCE_PX, "{p:?} at {py} px");
        }
    }

    #[test]
    fn a_line_crossing_a_corner_between_two_points_is_seen() {
        // Two points only, far outside the upper-right box, joined by a line through it.
        let diagonal = [(0.0, 0.0), (100.0, 100.0)];
        let place = assert_clear(&[&diagonal], (0.0, 100.0), (0.0, 100.0));
        assert_ne!(place.corner, Corner::UpperRight);
        assert_ne!(place.corner, Corner::LowerLeft);
    }

    #[test]
    fn non_finite_points_are_skipped_and_empty_series_are_free() {
        let gappy = [(0.0, f64::NAN), (1.0, 0.0)];
        let place = assert_clear(&[&gappy, &[]], (0.0, 1.0), (0.0, 1.0));
        assert_eq!(place.corner, Corner::UpperRight);
    }
}
