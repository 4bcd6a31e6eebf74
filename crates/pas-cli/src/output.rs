//! Human-readable renderings of daemon results (the `--json` output prints them as is).

use serde_json::Value;

fn num(v: &Value, decimals: usize) -> String {
    v.as_f64()
        .map_or_else(|| "-".into(), |x| format!("{x:.decimals$}"))
}

fn yes_no(v: &Value) -> &'static str {
    if v.as_bool() == Some(true) {
        "yes"
    } else {
        "no"
    }
}

/// The `status` result as a few short lines.
pub fn status_human(s: &Value) -> String {
    let mut out = String::new();
    for (axis, name) in ["x", "y"].iter().enumerate() {
        out.push_str(&format!(
            "{name}  {:>8} µm  ref {:>8} µm  duty {}{}\n",
            num(&s["position_um"][axis], 3),
            num(&s["reference_um"][axis], 3),
            num(&s["duty"][axis], 4),
            if s["on_target"][axis] == true {
                "  on target"
            } else {
                ""
            }
        ));
    }
    let fault = match &s["fault"] {
        Value::Null => "none".to_string(),
        Value::String(f) => f.clone(),
        other => other.to_string(),
    };
    out.push_str(&format!(
        "mode {}  servo {}  fault {fault}  trained {}  training {}\n",
        s["mode"].as_str().unwrap_or("?"),
        if s["servo"] == true { "on" } else { "off" },
        yes_no(&s["trained"]),
        yes_no(&s["training"]),
    ));
    let l = &s["loop"];
    let lat = &l["lateness_us"];
    out.push_str(&format!(
        "loop {} Hz  ticks {}  missed {}  lateness µs p50 {} p99 {} p99.9 {} max {}\n",
        num(&l["rate_hz"], 0),
        l["ticks"],
        l["missed_deadlines"],
        num(&lat["p50"], 1),
        num(&lat["p99"], 1),
        num(&lat["p999"], 1),
        num(&lat["max"], 1),
    ));
    if let Some(p) = s["recording"]["path"].as_str() {
        out.push_str(&format!("recording {p}\n"));
    }
    out
}

/// One line per status update for `watch`.
pub fn status_line(s: &Value) -> String {
    format!(
        "x {:>8} (ref {:>8})  y {:>8} (ref {:>8}) µm  duty {} {}  {} {}{}",
        num(&s["position_um"][0], 3),
        num(&s["reference_um"][0], 3),
        num(&s["position_um"][1], 3),
        num(&s["reference_um"][1], 3),
        num(&s["duty"][0], 4),
        num(&s["duty"][1], 4),
        s["mode"].as_str().unwrap_or("?"),
        if s["servo"] == true {
            "servo on"
        } else {
            "servo off"
        },
        match s["fault"].as_str() {
            Some(f) => format!("  FAULT {f}"),
            None => String::new(),
        }
    )
}

/// The calibrated LFFC boundary pairs (eqs 1–2), one line per axis.
pub fn lffc_human(lffc: &Value) -> String {
    let mut lines = vec!["LFFC calibrated (boundary pairs, eqs 1–2):".to_string()];
    for (axis, name) in ["x", "y"].iter().enumerate() {
        let a = &lffc[axis];
        lines.push(format!(
            "  {name}: duty {} at {} µm, duty {} at {} µm",
            num(&a["dv_min"], 4),
            num(&a["b_min_um"], 2),
            num(&a["dv_max"], 4),
            num(&a["b_max_um"], 2),
        ));
    }
    lines.join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn renders_the_status_object() {
        let s = json!({"position_um":[10.004,4.98],"reference_um":[10.0,5.0],"duty":[0.61,0.55],
            "mode":"pi-lffc","servo":true,"fault":null,"training":false,"trained":false,
            "on_target":[true,false],
            "loop":{"rate_hz":10000.0,"ticks":123456,"missed_deadlines":0,
                    "lateness_us":{"p50":3.1,"p99":9.8,"p999":21.0,"max":57.2}}});
        let h = status_human(&s);
        assert_eq!(h.lines().count(), 4);
        assert!(
            h.contains("x    10.004 µm  ref   10.000 µm  duty 0.6100  on target"),
            "{h}"
        );
        assert!(h.contains("mode pi-lffc  servo on  fault none"));
        assert!(h.contains("p99.9 21.0 max 57.2"));
        let lffc = json!([{"b_min_um":2.0,"dv_min":0.3173,"b_max_um":16.0,"dv_max":0.7915},
            {"b_min_um":2.0,"dv_min":0.3257,"b_max_um":16.0,"dv_max":0.7984}]);
        let h = lffc_human(&lffc);
        assert!(
            h.contains("x: duty 0.3173 at 2.00 µm, duty 0.7915 at 16.00 µm"),
            "{h}"
        );
        let l = status_line(&s);
        assert!(!l.contains('\n') && l.contains("pi-lffc servo on"), "{l}");
    }
}
