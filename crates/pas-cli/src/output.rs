//! Human-readable renderings of daemon results (the `--json` output prints them as is).

use pas_protocol::{Axes, LffcPair, RtStatus, StatusResult, AXIS_NAMES};

fn yes_no(v: bool) -> &'static str {
    if v {
        "yes"
    } else {
        "no"
    }
}

/// The `status` result as a few short lines.
pub fn status_human(s: &StatusResult) -> String {
    let mut out = String::new();
    for (axis, name) in AXIS_NAMES.iter().enumerate() {
        out.push_str(&format!(
            "{name}  {:>8.3} µm  ref {:>8.3} µm  duty {:.4}{}\n",
            s.position_um[axis],
            s.reference_um[axis],
            s.duty[axis],
            if s.on_target[axis] { "  on target" } else { "" }
        ));
    }
    let fault = s.fault.map_or("none", |f| f.as_str());
    out.push_str(&format!(
        "mode {}  servo {}  fault {fault}  trained {}  training {}\n",
        s.mode,
        if s.servo { "on" } else { "off" },
        yes_no(s.trained),
        yes_no(s.training),
    ));
    if s.hysteresis_model.iter().any(|&h| h) {
        let held: Vec<&str> = AXIS_NAMES
            .iter()
            .zip(s.hysteresis_model)
            .filter_map(|(n, h)| h.then_some(*n))
            .collect();
        out.push_str(&format!(
            "hysteresis model held: {} (mode pi-pim needs both)\n",
            held.join(" ")
        ));
    }
    if s.notch_on.iter().any(|&n| n) {
        let on: Vec<&str> = AXIS_NAMES
            .iter()
            .zip(s.notch_on)
            .filter_map(|(n, on)| on.then_some(*n))
            .collect();
        out.push_str(&format!("notch on: {}\n", on.join(" ")));
    }
    let l = &s.loop_;
    let lat = &l.lateness_us;
    out.push_str(&format!(
        "loop {:.0} Hz  ticks {}  missed {}  lateness µs p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1}\n",
        l.rate_hz, l.ticks, l.missed_deadlines, lat.p50, lat.p99, lat.p999, lat.max,
    ));
    let lease = match (&s.lease_holder, s.lease_yours) {
        (_, true) => "this connection".to_string(),
        (Some(peer), false) => peer.clone(),
        (None, false) if s.lease_held => "another connection".to_string(),
        (None, false) => "free".to_string(),
    };
    out.push_str(&format!(
        "activity {}  lease {lease}  clients {}  plant {}\n",
        s.activity, s.clients, s.plant
    ));
    out.push_str(&format!("rt {}\n", rt_human(&s.rt)));
    for note in &s.rt.notes {
        out.push_str(&format!("rt note: {note}\n"));
    }
    if let Some(p) = &s.recording.path {
        out.push_str(&format!("recording {p}\n"));
    }
    if let Some(e) = &s.recording.error {
        out.push_str(&format!("recording ended: {e}\n"));
    }
    out
}

/// The real-time settings the control thread obtained, on one line.
fn rt_human(rt: &RtStatus) -> String {
    let sched = rt
        .sched_fifo_priority
        .map_or("normal scheduling".to_string(), |p| {
            format!("SCHED_FIFO {p}")
        });
    let cpu = rt
        .cpu
        .map_or("not pinned".to_string(), |c| format!("pinned to CPU {c}"));
    let slack = rt
        .timer_slack_ns
        .map_or("timer slack default".to_string(), |n| {
            format!("timer slack {n} ns")
        });
    let dma = rt
        .cpu_dma_latency_us
        .map_or(String::new(), |us| format!("  cpu_dma_latency {us} µs"));
    format!(
        "{sched}  {cpu}  mlockall {}  {slack}  spin {} µs{dma}",
        yes_no(rt.mlockall),
        rt.spin_us
    )
}

/// One line per status update for `watch`.
pub fn status_line(s: &StatusResult) -> String {
    format!(
        "x {:>8.3} (ref {:>8.3})  y {:>8.3} (ref {:>8.3}) µm  duty {:.4} {:.4}  {} {}{}",
        s.position_um[0],
        s.reference_um[0],
        s.position_um[1],
        s.reference_um[1],
        s.duty[0],
        s.duty[1],
        s.mode,
        if s.servo { "servo on" } else { "servo off" },
        match s.fault {
            Some(f) => format!("  FAULT {f}"),
            None => String::new(),
        }
    )
}

/// The calibrated LFFC boundary pairs (eqs 1–2), one line per axis.
pub fn lffc_human(lffc: &Axes<LffcPair>) -> String {
    let mut lines = vec!["LFFC calibrated (boundary pairs, eqs 1–2):".to_string()];
    for (a, name) in lffc.iter().zip(AXIS_NAMES) {
        lines.push(format!(
            "  {name}: duty {:.4} at {:.2} µm, duty {:.4} at {:.2} µm",
            a.dv_min, a.b_min_um, a.dv_max, a.b_max_um,
        ));
    }
    lines.join("\n")
}

/// The human form of a `calibrate --hysteresis` result: the fit's residual per axis.
pub fn hysteresis_human(r: &pas_protocol::HysteresisResult) -> String {
    let mut lines = vec![format!(
        "hysteresis model fitted ({} sweep samples; mode pi-pim uses its inverse):",
        r.sweep_samples
    )];
    for (fit, name) in r.hysteresis.iter().zip(AXIS_NAMES) {
        if let Some(f) = fit {
            lines.push(format!(
                "  {name}: residual RMS {:.3} µm, max {:.3} µm ({} samples, grid {})",
                f.rms_um, f.max_um, f.samples, f.grid
            ));
        }
    }
    if r.held != [true, true] {
        lines.push("  (pi-pim needs a model of both axes)".to_string());
    }
    lines.join("\n")
}

/// The fit's residual per axis of the hysteresis model a weights document holds (`x residual
/// RMS 0.166 µm, max 0.955 µm; y residual unknown`): "unknown" when the document's residual
/// is `null`, the model not made by a fit that reported one.
pub fn hysteresis_residual_human(doc: &serde_json::Value) -> String {
    let axes: Vec<String> = AXIS_NAMES
        .iter()
        .filter_map(|&name| {
            let m = doc["hysteresis"].get(name).filter(|m| m.is_object())?;
            let fit = match (m["residual_rms_um"].as_f64(), m["residual_max_um"].as_f64()) {
                (Some(rms), Some(max)) => format!("residual RMS {rms:.3} µm, max {max:.3} µm"),
                _ => "residual unknown".to_string(),
            };
            Some(format!("{name} {fit}"))
        })
        .collect();
    axes.join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_hysteresis_residual_not_known_is_said_so() {
        let doc = json!({"hysteresis": {"model": "pi-ramp-cells",
            "x": {"residual_rms_um": 0.1664, "residual_max_um": 0.955},
            "y": {"residual_rms_um": null, "residual_max_um": null}}});
        assert_eq!(
            hysteresis_residual_human(&doc),
            "x residual RMS 0.166 µm, max 0.955 µm; y residual unknown"
        );
        let only_y = json!({"hysteresis": {"x": null, "y": {"residual_rms_um": null}}});
        assert_eq!(hysteresis_residual_human(&only_y), "y residual unknown");
    }

    #[test]
    fn renders_the_status_object() {
        let s: StatusResult = serde_json::from_value(json!({
            "position_um":[10.004,4.98],"reference_um":[10.0,5.0],"target_um":[10.0,5.0],
            "duty":[0.61,0.55],"mode":"pi-lffc","servo":true,"fault":null,"training":false,
            "trained":false,"on_target":[true,false],"activity":"idle","t_s":1.0,
            "loop":{"rate_hz":10000.0,"ticks":123456,"missed_deadlines":0,
                    "lateness_us":{"p50":3.1,"p99":9.8,"p999":21.0,"max":57.2}},
            "rt":{"sched_fifo_priority":null,"cpu":null,"mlockall":false,"timer_slack_ns":1,
                  "spin_us":0,"notes":[]},
            "recording":{"path":null,"samples_written":0,"dropped_samples":0},
            "plant":"sim","lease_held":false,"lease_yours":false,"clients":1}))
        .unwrap();
        let h = status_human(&s);
        assert_eq!(h.lines().count(), 6, "{h}");
        assert!(
            h.contains("activity idle  lease free  clients 1  plant sim"),
            "{h}"
        );
        assert!(
            h.contains(
                "rt normal scheduling  not pinned  mlockall no  timer slack 1 ns  spin 0 µs"
            ),
            "{h}"
        );
        let mut held = s.clone();
        held.lease_held = true;
        held.lease_holder = Some("127.0.0.1:40000".into());
        held.rt.notes = vec!["SCHED_FIFO: not permitted".into()];
        let h2 = status_human(&held);
        assert!(h2.contains("lease 127.0.0.1:40000"), "{h2}");
        assert!(h2.contains("rt note: SCHED_FIFO: not permitted"), "{h2}");
        assert!(
            h.contains("x    10.004 µm  ref   10.000 µm  duty 0.6100  on target"),
            "{h}"
        );
        assert!(h.contains("mode pi-lffc  servo on  fault none"));
        assert!(h.contains("p99.9 21.0 max 57.2"));
        let lffc: Axes<LffcPair> = serde_json::from_value(json!([
            {"b_min_um":2.0,"dv_min":0.3173,"b_max_um":16.0,"dv_max":0.7915},
            {"b_min_um":2.0,"dv_min":0.3257,"b_max_um":16.0,"dv_max":0.7984}]))
        .unwrap();
        let h = lffc_human(&lffc);
        assert!(
            h.contains("x: duty 0.3173 at 2.00 µm, duty 0.7915 at 16.00 µm"),
            "{h}"
        );
        let l = status_line(&s);
        assert!(!l.contains('\n') && l.contains("pi-lffc servo on"), "{l}");
    }
}
