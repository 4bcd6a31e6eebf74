//! The figures (PNG, via [`crate::figure`]) and the `results.md` report of `experiment`,
//! from its [`Results`].

use super::*;
use crate::figure::{self, Figure, Panel, Series};
use pas_core::Axes;
use std::fmt::Write as _;

fn single(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> Figure {
    Figure {
        title: String::new(),
        cols: 1,
        panels: vec![Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series,
            ..Panel::default()
        }],
    }
}

/// Reports averaged in the SSE plot and in the table's "early" / "late" columns: one report
/// (500 measurements, eqs 18–19) depends much on which five pairs it covered.
const SSE_SMOOTHING_REPORTS: usize = 10;

/// Trailing running mean over `window` values (shorter at the start).
pub(super) fn running_mean(v: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for (i, x) in v.iter().enumerate() {
        sum += x;
        if i >= window {
            sum -= v[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// Mean of SSE x and y over `reports` (per axis).
pub(super) fn mean_sse(reports: &[(f64, f64, f64)]) -> (f64, f64) {
    let n = reports.len().max(1) as f64;
    let (x, y) = reports
        .iter()
        .fold((0.0, 0.0), |(x, y), &(_, sx, sy)| (x + sx, y + sy));
    (x / n, y / n)
}

/// (duty, position) → (position, duty) for a duty-vs-displacement plot.
fn swap(v: &[(f64, f64)]) -> Vec<(f64, f64)> {
    v.iter().map(|&(d, p)| (p, d)).collect()
}

/// Draws every figure into `dir` and returns their file names.
pub fn write_figures(r: &Results, dir: &Path) -> Result<Vec<String>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut names = Vec::new();
    let mut draw = |name: &str, fig: Figure| -> Result<()> {
        figure::draw(&fig, &dir.join(name), FIG_SIZE)?;
        names.push(name.to_string());
        Ok(())
    };
    draw(
        "fig4_open_loop_ptp.png",
        single(
            "Fig. 4: six open-loop PTP moves, X (0→15→30→15→10→15→0 µm)",
            "displacement x [µm]",
            "PWM duty",
            vec![Series::new("", swap(&r.fig4.trace))],
        ),
    )?;
    draw(
        "fig5_lffc_vs_plant.png",
        single(
            "Fig. 5: LFFC (eq 1) vs the plant, X",
            "displacement x [µm]",
            "PWM duty",
            vec![
                Series::new("trajectory 1 (2→16 µm)", swap(&r.fig5.traj1)),
                Series::new("trajectory 2 (16→2 µm)", swap(&r.fig5.traj2)),
                Series::new("LFFC", swap(&r.fig5.lffc_line)),
            ],
        ),
    )?;
    let mut sse_series = Vec::new();
    for t in &r.train {
        let sse = &t.sse;
        let name = match t.variant {
            NnVariant::Two => "two NNs",
            NnVariant::One => "one NN",
            NnVariant::State => "state NN",
        };
        for (axis, label) in ["x", "y"].iter().enumerate() {
            let values: Vec<f64> = sse.iter().map(|&(_, sx, sy)| [sx, sy][axis]).collect();
            let smooth = running_mean(&values, SSE_SMOOTHING_REPORTS);
            sse_series.push(Series::new(
                format!("{name}, SSE {label}"),
                sse.iter()
                    .zip(smooth)
                    .map(|(&(t, _, _), v)| (t, v.max(1e-12).log10()))
                    .collect(),
            ));
        }
    }
    draw(
        "fig7_sse.png",
        single(
            "Fig. 7: SSE during training (eqs 18–19; running mean of 10 reports)",
            "training time [s]",
            "log10(SSE / µm²)",
            sse_series,
        ),
    )?;
    for (axis, (fig, name)) in [("fig9_ptp_x.png", "X"), ("fig10_ptp_y.png", "Y")]
        .iter()
        .enumerate()
    {
        let mut series = Vec::new();
        if let Some(first) = r.ptp.first() {
            series.push(Series::new(
                "reference",
                first.trace[axis]
                    .iter()
                    .map(|&(t, rf, _)| (t, rf))
                    .collect(),
            ));
        }
        for run in &r.ptp {
            series.push(Series::new(
                run.mode.as_str(),
                run.trace[axis].iter().map(|&(t, _, p)| (t, p)).collect(),
            ));
        }
        draw(
            fig,
            single(
                &format!(
                    "Fig. {}: PTP responses, {name} (pi and pi-nn, same gains)",
                    9 + axis
                ),
                "t [s]",
                &format!("{} [µm]", name.to_lowercase()),
                series,
            ),
        )?;
    }
    for (axis, (fig, name)) in [("fig11_circle_x.png", "X"), ("fig12_circle_y.png", "Y")]
        .iter()
        .enumerate()
    {
        draw(fig, circle_error_figure(r, axis, name))?;
    }
    draw(steps::FIGURE_FILE, steps::figure(&r.steps, false))?;
    draw(steps::ERROR_FIGURE_FILE, steps::figure(&r.steps, true))?;
    let (xy, size) = circle_xy_figure(r);
    figure::draw(&xy, &dir.join(CIRCLE_XY_FILE), size)?;
    names.push(CIRCLE_XY_FILE.to_string());
    for (name, fig, size) in compare::figures(&r.compare) {
        figure::draw(&fig, &dir.join(&name), size)?;
        names.push(name);
    }
    Ok(names)
}

/// The XY figure of the circle runs (beside Figs. 11–12).
pub const CIRCLE_XY_FILE: &str = "circle_xy.png";

/// The size of one of its panels, px (they stand side by side).
const CIRCLE_XY_PANEL_PX: (u32, u32) = (620, 600);

/// Magnifications the XY error panel chooses from.
const MAGNIFICATIONS: [f64; 9] = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0];

/// Largest magnified error in the XY error panel, as a fraction of the radius: the shapes
/// stay recognisably circles.
const MAGNIFIED_ERROR_OF_RADIUS: f64 = 0.4;

/// What the error figures of the circle say their numbers are taken over.
fn circle_stats_note() -> String {
    format!(
        "max |error| and RMS over the {CIRCLE_CYCLES} measured revolutions (the stage's \
         track_done, as in results.md)"
    )
}

/// Fig. 11 (`axis` 0) or 12: the tracking error of every circle run vs time, each run's
/// max and RMS in its legend entry.
fn circle_error_figure(r: &Results, axis: usize, name: &str) -> Figure {
    let series = r
        .circle
        .iter()
        .map(|c| {
            Series::new(
                format!(
                    "{}: max {:.3}, RMS {:.3} µm",
                    circle_label(c),
                    c.max_error_um[axis],
                    c.rms_error_um[axis]
                ),
                c.error
                    .iter()
                    .map(|&(t, ex, ey)| (t, [ex, ey][axis]))
                    .collect(),
            )
        })
        .collect();
    let mut fig = single(
        &format!(
            "Fig. {}: circle r = {CIRCLE_RADIUS_UM} µm at {CIRCLE_FREQ_HZ} Hz, tracking error {name}",
            11 + axis
        ),
        "t from the track command [s]",
        "reference − position [µm]",
        series,
    );
    fig.panels[0].note = circle_stats_note();
    fig
}

/// The runs the XY figure compares: `pi` and the longest-trained `pi-nn`.
fn circle_xy_runs(r: &Results) -> Vec<&CircleRun> {
    let pi = r.circle.iter().find(|c| c.mode == Mode::Pi);
    let nn = r
        .circle
        .iter()
        .filter(|c| c.mode == Mode::PiNn)
        .max_by(|a, b| {
            a.trained_s
                .unwrap_or(0.0)
                .total_cmp(&b.trained_s.unwrap_or(0.0))
        });
    pi.into_iter().chain(nn).collect()
}

/// The measured revolutions of a run's path (reference, position).
fn measured_path(c: &CircleRun) -> Vec<(Axes<f64>, Axes<f64>)> {
    let (from, to) = c.measured_s;
    c.error
        .iter()
        .zip(&c.path_um)
        .filter(|(e, _)| e.0 >= from && e.0 < to)
        .map(|(_, &p)| p)
        .collect()
}

/// The largest of `MAGNIFICATIONS` that keeps `max_error_um` within
/// `MAGNIFIED_ERROR_OF_RADIUS` of the radius.
pub(super) fn magnification(max_error_um: f64) -> f64 {
    let limit = MAGNIFIED_ERROR_OF_RADIUS * CIRCLE_RADIUS_UM;
    MAGNIFICATIONS
        .into_iter()
        .filter(|k| k * max_error_um <= limit)
        .fold(1.0, f64::max)
}

/// The circle in the XY plane, `pi` vs `pi-nn`, over the measured revolutions: the paths at
/// true scale, and when the errors are small enough to magnify, beside them the errors
/// magnified (reference + k·(position − reference)) so that their shapes read at a glance.
/// Each run's max and RMS per axis are in its legend entry. Returns the figure and its size.
pub fn circle_xy_figure(r: &Results) -> (Figure, (u32, u32)) {
    let runs = circle_xy_runs(r);
    let paths: Vec<_> = runs.iter().map(|c| measured_path(c)).collect();
    let largest = paths
        .iter()
        .flatten()
        .map(|(rf, p)| (p[0] - rf[0]).hypot(p[1] - rf[1]))
        .fold(0.0, f64::max);
    let k = magnification(largest);
    let reference: Vec<(f64, f64)> = paths
        .first()
        .map(|p| p.iter().map(|(rf, _)| (rf[0], rf[1])).collect())
        .unwrap_or_default();
    let stats_label = |c: &CircleRun| {
        format!(
            "{}: max {:.3} / {:.3}, RMS {:.3} / {:.3} µm",
            circle_label(c),
            c.max_error_um[0],
            c.max_error_um[1],
            c.rms_error_um[0],
            c.rms_error_um[1]
        )
    };
    let note = format!(
        "legend: max |error| and RMS, x / y, over the {CIRCLE_CYCLES} measured revolutions"
    );
    let mut true_scale = vec![Series::new("reference", reference.clone())];
    let mut magnified = vec![Series::new("reference", reference)];
    for (c, path) in runs.iter().zip(&paths) {
        let label = if k > 1.0 {
            circle_label(c)
        } else {
            stats_label(c)
        };
        true_scale.push(Series::new(
            label,
            path.iter().map(|(_, p)| (p[0], p[1])).collect(),
        ));
        magnified.push(Series::new(
            stats_label(c),
            path.iter()
                .map(|(rf, p)| (rf[0] + k * (p[0] - rf[0]), rf[1] + k * (p[1] - rf[1])))
                .collect(),
        ));
    }
    let mut panels = vec![Panel {
        title: "true scale".into(),
        x_label: "x [µm]".into(),
        y_label: "y [µm]".into(),
        series: true_scale,
        equal_aspect: true,
        ..Panel::default()
    }];
    if k > 1.0 {
        panels.push(Panel {
            title: format!("error ×{k:.0}: reference + {k:.0}·(position − reference)"),
            note,
            x_label: "x [µm]".into(),
            y_label: "y [µm]".into(),
            series: magnified,
            equal_aspect: true,
            ..Panel::default()
        });
    } else {
        panels[0].note = note;
    }
    let size = (
        CIRCLE_XY_PANEL_PX.0 * panels.len() as u32,
        CIRCLE_XY_PANEL_PX.1,
    );
    let fig = Figure {
        title: format!(
            "Circle r = {CIRCLE_RADIUS_UM} µm at {CIRCLE_FREQ_HZ} Hz in the XY plane, pi vs \
             pi-nn, {CIRCLE_CYCLES} measured revolutions"
        ),
        cols: panels.len(),
        panels,
    };
    (fig, size)
}

fn circle_label(c: &CircleRun) -> String {
    match c.trained_s {
        Some(t) => format!("{} (trained {t:.0} s)", c.mode),
        None => c.mode.to_string(),
    }
}

fn pct(new: f64, base: f64) -> String {
    format!("{:+.0}%", 100.0 * (new - base) / base)
}

/// The `results.md` text. `figures_rel` is the figures' directory relative to results.md.
pub fn results_markdown(r: &Results, figures_rel: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Results: the paper's experiments on the simulated stage\n"
    );
    let _ = writeln!(
        s,
        "Generated by `pas-cli experiment --out <dir> --train-s {} --seed {}`: the daemon's \
         controller (`pas_core::stage::Stage`) drives the calibrated simulator \
         (`pas_plant::sim::SimPlant`) at {} kHz in simulated time, with the default \
         configuration (the same PI gains in `pi`, `pi-lffc` and `pi-nn`). Numbers are from \
         the encoder ({} µm counts) unless said otherwise. Re-run the command to \
         reproduce them; the run is deterministic for a given seed.\n",
        r.train_s,
        r.seed,
        RATE_HZ / 1000.0,
        r.resolution_um
    );

    let _ = writeln!(s, "## Fig. 4 — hysteresis of X in open loop\n");
    let _ = writeln!(
        s,
        "Six PTP moves 0→15→30→15→10→15→0 µm, each an open-loop duty ramp at {} duty/s \
         stopped at the first encoder reading at the target, then held 0.5 s.\n",
        OPEN_LOOP_RAMP_DUTY_PER_S
    );
    let _ = writeln!(
        s,
        "| move | target [µm] | duty at arrival (ours) | duty (paper) | position after 0.5 s hold [µm] |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- |");
    let paper = ["0.79", "—", "0.55", "—", "0.65", "—"];
    let mut prev = 0.0;
    for (k, (target, duty, pos)) in r.fig4.moves.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {prev:.0} → {target:.0} | {duty:.3} | {} | {pos:.2} |",
            k + 1,
            paper[k]
        );
        prev = *target;
    }
    let _ = writeln!(s, "\n![Fig. 4]({figures_rel}/fig4_open_loop_ptp.png)\n");

    let f5 = &r.fig5;
    let _ = writeln!(s, "## Fig. 5 — the LFFC against the plant (X)\n");
    let _ = writeln!(
        s,
        "The LFFC boundary pairs were measured by the stage's own `calibrate` (the duty that \
         holds each boundary under PI): X duty {:.3} at {:.1} µm and {:.3} at {:.1} µm. \
         Trajectory 1 is the open-loop branch 2→16 µm, trajectory 2 16→2 µm.\n",
        f5.lffc.dv_min, f5.lffc.b_min_um, f5.lffc.dv_max, f5.lffc.b_max_um
    );
    let _ = writeln!(s, "| quantity | ours | paper |");
    let _ = writeln!(s, "| --- | --- | --- |");
    let _ = writeln!(
        s,
        "| LFFC duty for 10 µm | {:.3} | 0.59 |",
        f5.lffc_duty_10um
    );
    let _ = writeln!(
        s,
        "| duty that holds 10 µm, trajectory 1 / 2 | {:.3} / {:.3} | 0.75 / 0.48 |",
        f5.duty_at_10um[0], f5.duty_at_10um[1]
    );
    let _ = writeln!(
        s,
        "| position at the LFFC duty on trajectory 1 / 2 [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.lffc_position_on_branch_um[0], f5.lffc_position_on_branch_um[1]
    );
    let _ = writeln!(
        s,
        "| position at duty 0.59 (the paper's LFFC value) on trajectory 1 / 2 [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.paper_duty_position_on_branch_um[0], f5.paper_duty_position_on_branch_um[1]
    );
    let _ = writeln!(
        s,
        "| our LFFC duty for 10 µm applied from 2 µm / from 16 µm, after 1 s [µm] | {:.2} / {:.2} | 6.4 / 13.8 |",
        f5.lffc_hold_position_um[0], f5.lffc_hold_position_um[1]
    );
    let _ = writeln!(s, "\n![Fig. 5]({figures_rel}/fig5_lffc_vs_plant.png)\n");

    let _ = writeln!(s, "## Fig. 7 — SSE during training\n");
    let _ = writeln!(
        s,
        "Online training as the daemon runs it (`pas_core::train`, default `TrainConfig`), \
         budget {} s of plant time per layout, both axes at once. SSE per eqs (18)–(19): the \
         sum of squared errors over 500 measurements.\n",
        r.train_s
    );
    let _ = writeln!(
        s,
        "| layout | SSE x / y, first {k} reports [µm²] | SSE x / y, last {k} reports [µm²] | change x / y | measurements | stopped because |",
        k = SSE_SMOOTHING_REPORTS
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    let mut late_sum = Vec::new();
    for t in &r.train {
        let (variant, sse, reason, m) = (t.variant, &t.sse, &t.reason, t.measurements);
        let k = SSE_SMOOTHING_REPORTS.min(sse.len());
        let early = mean_sse(&sse[..k]);
        let late = mean_sse(&sse[sse.len() - k..]);
        late_sum.push((variant, late.0 + late.1));
        let _ = writeln!(
            s,
            "| {} | {:.4} / {:.4} | {:.4} / {:.4} | {} / {} | {m} | {reason} |",
            variant.as_str(),
            early.0,
            early.1,
            late.0,
            late.1,
            pct(late.0, early.0),
            pct(late.1, early.1)
        );
    }
    if let [(va, a), (vb, b)] = late_sum[..] {
        let best = if a <= b { va } else { vb };
        let _ = writeln!(
            s,
            "\nThe paper chose two NNs because their SSE was lower than the single 4-input \
             net's. Here the late SSE summed over both axes is lower with `{}` ({:.4} vs \
             {:.4} µm²).\n",
            best.as_str(),
            a.min(b),
            a.max(b)
        );
    }
    let _ = writeln!(s, "![Fig. 7]({figures_rel}/fig7_sse.png)\n");

    let _ = writeln!(s, "## Figs. 9–10 — PTP responses over the workspace\n");
    let _ = writeln!(
        s,
        "Both axes step together through {} targets, each held {PTP_HOLD_S} s, with the \
         jerk-limited move profile; `pi` and `pi-nn` use the same PI gains. Overshoot is \
         measured beyond the target in the direction of the move; settling is the time to \
         get and stay within two encoder counts ({} µm); both on the simulator's true \
         (noise-free, unquantized) position, since encoder noise is not overshoot. The paper: `pi` overshoots on \
         some steps, `pi-nn` does not on any.\n",
        PTP_TARGETS_UM.len(),
        2.0 * r.resolution_um
    );
    let _ = writeln!(
        s,
        "| mode | max overshoot x / y [µm] | within 1 count ({} µm)? | longest settling from the command x / y [s] | longest reference profile x / y [s] | longest settling after the profile x / y [s] |",
        r.resolution_um
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    for p in &r.ptp {
        let within = p.max_overshoot_um.iter().all(|o| *o <= r.resolution_um);
        let _ = writeln!(
            s,
            "| {} | {:.3} / {:.3} | {} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} |",
            p.mode,
            p.max_overshoot_um[0],
            p.max_overshoot_um[1],
            if within { "yes" } else { "no" },
            p.max_settle_s[0],
            p.max_settle_s[1],
            p.max_profile_s[0],
            p.max_profile_s[1],
            p.max_settle_after_profile_s[0],
            p.max_settle_after_profile_s[1]
        );
    }
    let within = |m: Mode| {
        r.ptp
            .iter()
            .find(|p| p.mode == m)
            .map(|p| p.max_overshoot_um.iter().all(|o| *o <= r.resolution_um))
    };
    if within(Mode::Pi) == Some(true) && within(Mode::PiNn) == Some(true) {
        let _ = writeln!(
            s,
            "\nWith the jerk-limited move profile neither mode overshoots beyond one count: \
             unlike the paper's PI, ours follows a shaped reference, so the NN's benefit shows \
             in tracking (below) rather than in the step responses."
        );
    }
    let _ = writeln!(
        s,
        "\n![Fig. 9]({figures_rel}/fig9_ptp_x.png)\n![Fig. 10]({figures_rel}/fig10_ptp_y.png)\n"
    );

    let _ = writeln!(s, "## Figs. 11–12 — circle tracking, r = 7.5 µm at 2 Hz\n");
    let _ = writeln!(
        s,
        "Centred in the workspace, {CIRCLE_CYCLES} measured revolutions (after the \
         trajectory's lead-in), errors = reference − encoder position. The paper reports a \
         20% lower maximum error with the NN than with PI alone.\n"
    );
    let _ = writeln!(
        s,
        "| mode | max error x [µm] | max error y [µm] | RMS x [µm] | RMS y [µm] | max vs pi x / y | RMS vs pi x / y |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- | --- |");
    let base = r.circle.iter().find(|c| c.mode == Mode::Pi);
    for c in &r.circle {
        let (mx, rx) = match base {
            Some(b) => (
                format!(
                    "{} / {}",
                    pct(c.max_error_um[0], b.max_error_um[0]),
                    pct(c.max_error_um[1], b.max_error_um[1])
                ),
                format!(
                    "{} / {}",
                    pct(c.rms_error_um[0], b.rms_error_um[0]),
                    pct(c.rms_error_um[1], b.rms_error_um[1])
                ),
            ),
            None => ("—".into(), "—".into()),
        };
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {mx} | {rx} |",
            circle_label(c),
            c.max_error_um[0],
            c.max_error_um[1],
            c.rms_error_um[0],
            c.rms_error_um[1]
        );
    }
    let f = &r.pim_fit;
    let _ = writeln!(
        s,
        "\n`pi-pim` is PI plus the inverse of a hysteresis model of each axis (a modified \
         Prandtl–Ishlinskii model, `pas_core::hysteresis`) identified on its own calibrated \
         stage by the sweep of `pas-cli calibrate --hysteresis` — {:.1} s of loop time, {} \
         samples — and fitted off the tick; no training. The fit's residual: RMS {:.3} / {:.3} \
         µm, max {:.3} / {:.3} µm (x / y).",
        f.sweep_s,
        f.samples,
        f.residual_um[0].0,
        f.residual_um[1].0,
        f.residual_um[0].1,
        f.residual_um[1].1
    );
    let _ = writeln!(
        s,
        "\n![Fig. 11]({figures_rel}/fig11_circle_x.png)\n![Fig. 12]({figures_rel}/fig12_circle_y.png)\n"
    );
    let _ = writeln!(
        s,
        "The measured revolutions in the XY plane, `pi` against the longest-trained `pi-nn` \
         (with the errors magnified beside them when they are small enough to magnify):\n\n\
         ![Circle, XY]({figures_rel}/{CIRCLE_XY_FILE})\n"
    );
    s.push_str(&steps::markdown(
        &r.steps,
        r.resolution_um,
        r.steps_trained_s,
        figures_rel,
    ));
    s.push('\n');
    s.push_str(&scans::markdown(&r.scans, r.scans_trained_s));
    s.push('\n');
    s.push_str(&compare::markdown(&r.compare, figures_rel));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_xy_error_magnification_keeps_the_circle_a_circle() {
        // 0.4 of the 7.5 µm radius is 3 µm of magnified error.
        assert_eq!(magnification(0.1), 20.0);
        assert_eq!(magnification(0.06), 50.0);
        assert_eq!(magnification(1.5), 2.0);
        // Errors too large to magnify, and none at all.
        assert_eq!(magnification(4.0), 1.0);
        assert_eq!(magnification(0.0), 500.0);
    }
}
