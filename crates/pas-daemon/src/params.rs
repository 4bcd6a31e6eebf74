//! The daemon's side of the runtime parameters ([`pas_core::stage::params`]): what
//! `param_list`, `param_get`, `param_set` and `param_save` do, the wire forms of parameter
//! values, and the saved parameters in the state directory ([`PARAMS_FILE`]).
//!
//! - Values are read from the control thread's snapshot, which carries every parameter's
//!   value each tick ([`crate::control::Snapshot::params`]), so a list shows what the stage
//!   uses (an applied identification's gains too).
//! - A set goes to the stage as `Command::SetParam` like every stage command: the stage
//!   checks it (range, busy) and applies it between two ticks; its `param_changed` event is
//!   broadcast and recorded like the others.
//! - `param_save` writes the parameters the user chose — those set with `param_set` since
//!   the start, and those the saved file held at the start — with their current values into
//!   `state_dir/params.json` atomically ([`crate::state::write_atomic`]: temporary, fsync,
//!   rename, fsync of the directory). The others are not written, so that the config file and
//!   a later identification keep deciding them: a saved file of every value would pin the
//!   config's values of the day of the save and silently override every later edit.
//!   [`Chosen`] keeps the list.
//! - At start [`reapply`] applies that file after the TOML config, the `--weights` file and
//!   the applied identification (`identify.json`): saved parameters win. A file that cannot
//!   be read, parsed or applied (an unknown name, a value out of its range) is a start-up
//!   error naming the file and the parameter — the daemon refuses to start rather than run
//!   with other settings than the ones the user saved (as with `identify.json`); remove the
//!   file to start from the config again.

use crate::bridge::Recorded;
use crate::server::{typed, ServerState};
use crate::wire::ToWire;
use pas_core::shaper::ShaperKind;
use pas_core::stage::params::{range, soft_limits_of, ParamType, RangeFacts};
use pas_core::stage::{Command as StageCmd, Param, ParamValue, ParamValues, Stage};
use pas_protocol::{
    self as wire, ErrorBody, ErrorCode, ParamGetParams, ParamInfo, ParamListResult,
    ParamSaveResult, ParamSetParams, ParamSetResult, SavedParams, PARAMS_FILE,
    SAVED_PARAMS_VERSION,
};
use serde_json::Value;
use std::path::Path;

impl ToWire for ParamValue {
    type Wire = wire::ParamValue;
    fn to_wire(&self) -> wire::ParamValue {
        match *self {
            ParamValue::Number(v) => wire::ParamValue::Number(v),
            ParamValue::Bool(b) => wire::ParamValue::Bool(b),
            ParamValue::Shaper(k) => wire::ParamValue::Text(k.as_str().to_string()),
        }
    }
}

/// The stage value of a wire value for `param`: a number (or a number as text: `"nan"` is
/// passed on, for the stage to refuse with the range), a switch (`true`/`false`, or
/// `on`/`off` as text), a shaper by name. `Err`: the type is wrong; the message says what
/// the parameter takes.
pub fn value_from_wire(
    param: Param,
    value: &wire::ParamValue,
    facts: &RangeFacts,
    values: &ParamValues,
) -> Result<ParamValue, String> {
    let v = match (param.spec().ty, value) {
        (ParamType::Number, wire::ParamValue::Number(x)) => Some(ParamValue::Number(*x)),
        (ParamType::Number, wire::ParamValue::Text(s)) => {
            s.trim().parse::<f64>().ok().map(ParamValue::Number)
        }
        (ParamType::Bool, wire::ParamValue::Bool(b)) => Some(ParamValue::Bool(*b)),
        (ParamType::Bool, wire::ParamValue::Text(s)) => match s.trim() {
            "true" | "on" => Some(ParamValue::Bool(true)),
            "false" | "off" => Some(ParamValue::Bool(false)),
            _ => None,
        },
        (ParamType::Shaper, wire::ParamValue::Text(s)) => ShaperKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s.trim())
            .map(ParamValue::Shaper),
        _ => None,
    };
    v.ok_or_else(|| {
        let unit = param.spec().unit;
        format!(
            "{} = {value} refused: it takes {}{}{unit}; nothing changed",
            param.name(),
            range(param, facts, &soft_limits_of(values)),
            if unit.is_empty() { "" } else { " " },
        )
    })
}

/// One parameter as `param_list` shows it, with the values of `values`.
pub fn info(param: Param, values: &ParamValues, facts: &RangeFacts) -> ParamInfo {
    let spec = param.spec();
    let r = range(param, facts, &soft_limits_of(values));
    let (min, max) = match r {
        pas_core::stage::ParamRange::Number { min, max, .. } => (Some(min), Some(max)),
        _ => (None, None),
    };
    ParamInfo {
        name: spec.name.to_string(),
        value: values[param.index()].to_wire(),
        unit: spec.unit.to_string(),
        ty: match spec.ty {
            ParamType::Number => "number",
            ParamType::Bool => "bool",
            ParamType::Shaper => "choice",
        }
        .to_string(),
        range: r.to_string(),
        min,
        max,
        choices: r
            .choices()
            .map(|c| c.iter().map(|s| s.to_string()).collect()),
        doc: spec.doc.to_string(),
        blocked_by: spec
            .class
            .blocked_by()
            .iter()
            .map(|a| a.to_wire())
            .collect(),
    }
}

/// The settle window per axis in use, µm (the default tolerance of a waiting `move`).
pub fn settle_windows_um(values: &ParamValues) -> [f64; 2] {
    [0, 1].map(|a| match values[Param::SettleWindow(a).index()] {
        ParamValue::Number(v) => v,
        _ => f64::NAN,
    })
}

fn lookup(name: &str) -> Result<Param, ErrorBody> {
    Param::from_name(name).ok_or_else(|| {
        ErrorBody::new(
            ErrorCode::NotFound,
            format!("no parameter `{name}`; `param_list` lists them"),
        )
    })
}

/// `param_list`.
pub(crate) fn list(state: &ServerState) -> Value {
    let values = state.snapshot().params;
    typed(&ParamListResult {
        params: Param::ALL
            .iter()
            .map(|p| info(*p, &values, &state.param_facts))
            .collect(),
    })
}

/// `param_get`.
pub(crate) fn get(state: &ServerState, p: &ParamGetParams) -> Result<Value, ErrorBody> {
    let param = lookup(&p.name)?;
    Ok(typed(&info(
        param,
        &state.snapshot().params,
        &state.param_facts,
    )))
}

/// The parameters the user chose (see the [module docs](self)): what `param_save` writes.
#[derive(Debug, Default)]
pub struct Chosen(std::sync::Mutex<Vec<Param>>);

impl Chosen {
    /// Chosen at start: the ones the saved file held.
    pub fn new(from_file: Vec<Param>) -> Chosen {
        Chosen(std::sync::Mutex::new(from_file))
    }

    /// `param` was set.
    pub fn add(&self, param: Param) {
        let mut v = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if !v.contains(&param) {
            v.push(param);
        }
    }

    /// The chosen parameters, in the order of [`Param::ALL`].
    pub fn list(&self) -> Vec<Param> {
        let v = self.0.lock().unwrap_or_else(|e| e.into_inner());
        Param::ALL.into_iter().filter(|p| v.contains(p)).collect()
    }
}

/// `param_set`: checked and applied by the stage at a tick boundary.
pub(crate) async fn set(
    state: &ServerState,
    p: &ParamSetParams,
    record: &mut Option<Recorded>,
) -> Result<Value, ErrorBody> {
    let param = lookup(&p.name)?;
    let before = state.snapshot().params;
    let value = value_from_wire(param, &p.value, &state.param_facts, &before)
        .map_err(|m| ErrorBody::new(ErrorCode::BadRequest, m))?;
    let applied = state
        .stage_as(StageCmd::SetParam { param, value }, record)
        .await?;
    state.chosen_params.add(param);
    // The snapshot of the applying tick is published before the reply.
    let after = state.snapshot().params;
    Ok(typed(&ParamSetResult {
        name: param.name().to_string(),
        old: before[param.index()].to_wire(),
        new: after[param.index()].to_wire(),
        t_s: applied.t_s,
    }))
}

/// The saved form of the values of `chosen`.
pub fn saved(values: &ParamValues, chosen: &[Param]) -> SavedParams {
    let mut params = serde_json::Map::new();
    for p in chosen {
        params.insert(p.name().to_string(), typed(&values[p.index()].to_wire()));
    }
    SavedParams {
        version: SAVED_PARAMS_VERSION,
        params,
    }
}

/// `param_save`.
pub(crate) async fn save(state: &ServerState) -> Result<Value, ErrorBody> {
    let doc = saved(&state.snapshot().params, &state.chosen_params.list());
    let count = doc.params.len();
    let text = serde_json::to_string_pretty(&doc)
        .map_err(|e| ErrorBody::new(ErrorCode::Internal, e.to_string()))?;
    let path = state
        .keep_in_state_dir(PARAMS_FILE, text, "parameters")
        .await?;
    Ok(typed(&ParamSaveResult {
        path: path.display().to_string(),
        params: count,
    }))
}

/// What [`reapply`] did.
#[derive(Debug, Default, PartialEq)]
pub struct Reapplied {
    /// The parameters the file held (they stay chosen: the next `param_save` keeps them).
    pub named: Vec<Param>,
    /// How many of them differed from what the stage had.
    pub applied: usize,
}

/// Applies the parameters saved in `state_dir` to `stage` (before the control loop starts).
/// See the [module docs](self) for the order and for why a bad file stops the start.
pub fn reapply(state_dir: &Path, stage: &mut Stage) -> anyhow::Result<Reapplied> {
    let path = state_dir.join(PARAMS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Reapplied::default()),
        Err(e) => anyhow::bail!("cannot read {}: {e}", path.display()),
    };
    let doc: SavedParams = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "invalid {}: {e} (remove it to start from the config)",
            path.display()
        )
    })?;
    if doc.version != SAVED_PARAMS_VERSION {
        anyhow::bail!(
            "{}: version {} (this daemon reads {SAVED_PARAMS_VERSION})",
            path.display(),
            doc.version
        );
    }
    let facts = stage.range_facts();
    let mut pending = Vec::new();
    let mut named = Vec::new();
    for (name, v) in &doc.params {
        let bad = |why: String| anyhow::anyhow!("{}: {name}: {why}", path.display());
        let param = Param::from_name(name).ok_or_else(|| bad("no such parameter".into()))?;
        let wv: wire::ParamValue =
            serde_json::from_value(v.clone()).map_err(|e| bad(e.to_string()))?;
        let value = value_from_wire(param, &wv, &facts, &stage.params())
            .map_err(|m| anyhow::anyhow!("{}: {m}", path.display()))?;
        named.push(param);
        if stage.param(param) != value {
            pending.push((param, value));
        }
    }
    // The soft limits' ranges depend on each other: a set refused in the first pass for the
    // order it came in is tried again once.
    let mut applied = 0;
    for pass in 0..2 {
        let mut refused = Vec::new();
        for (param, value) in pending {
            match stage.apply(StageCmd::SetParam { param, value }) {
                Ok(()) => applied += 1,
                Err(e) => refused.push((param, value, e)),
            }
        }
        if let Some((_, _, e)) = refused.first().filter(|_| pass == 1) {
            anyhow::bail!("{}: {e}", path.display());
        }
        pending = refused.into_iter().map(|(p, v, _)| (p, v)).collect();
        if pending.is_empty() {
            break;
        }
    }
    Ok(Reapplied { named, applied })
}

#[cfg(test)]
mod tests {
    use super::*;
    use pas_core::stage::{PlantFacts, StageConfig};

    fn stage() -> Stage {
        Stage::new(
            &StageConfig::default(),
            PlantFacts {
                safe_duty: [0.5; 2],
                resolution_um: 0.061,
            },
            1,
        )
    }

    #[test]
    fn saved_parameters_are_applied_in_any_order_and_bad_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            reapply(dir.path(), &mut stage()).unwrap(),
            Reapplied::default(),
            "no file"
        );
        // Every parameter saved, the stage's own values but four.
        let mut values = stage().params();
        values[Param::SoftMin(0).index()] = ParamValue::Number(2.0);
        values[Param::SoftMax(0).index()] = ParamValue::Number(3.0);
        values[Param::Kp(1).index()] = ParamValue::Number(5e-3);
        values[Param::ShaperKind.index()] = ParamValue::Shaper(ShaperKind::Ei);
        let text = serde_json::to_string(&saved(&values, &Param::ALL)).unwrap();
        std::fs::write(dir.path().join(PARAMS_FILE), &text).unwrap();
        let mut s = stage();
        let r = reapply(dir.path(), &mut s).unwrap();
        assert_eq!((r.named.len(), r.applied), (Param::ALL.len(), 4));
        assert_eq!(s.params(), values);
        // Each applied value queued its param_changed; the daemon drops them before the loop.
        assert_eq!(s.discard_events(), 4);
        assert_eq!(s.discard_events(), 0);
        // Only the chosen ones are written.
        let doc = saved(&values, &[Param::Kp(1), Param::ShaperKind]);
        let names: Vec<&str> = doc.params.keys().map(|k| k.as_str()).collect();
        assert_eq!(names, ["shaper.kind", "y.pi.kp"]);
        // From soft limits [10, 12] to [2, 3] with the maximum first: 3 is refused while the
        // minimum is still 10, and taken in the second pass.
        let text = r#"{"version":1,"params":{"x.soft.max_um":3,"x.soft.min_um":2}}"#;
        std::fs::write(dir.path().join(PARAMS_FILE), text).unwrap();
        let mut s = stage();
        for (param, v) in [(Param::SoftMin(0), 10.0), (Param::SoftMax(0), 12.0)] {
            s.apply(StageCmd::SetParam {
                param,
                value: ParamValue::Number(v),
            })
            .unwrap();
        }
        let r = reapply(dir.path(), &mut s).unwrap();
        assert_eq!(r.applied, 2);
        assert_eq!(r.named, [Param::SoftMax(0), Param::SoftMin(0)]);
        assert_eq!(s.soft_limits().min_um[0], 2.0);
        assert_eq!(s.soft_limits().max_um[0], 3.0);
        for (text, says) in [
            ("{not json", "invalid"),
            (r#"{"version":9,"params":{}}"#, "version 9"),
            (
                r#"{"version":1,"params":{"x.pi.kd":1}}"#,
                "x.pi.kd: no such parameter",
            ),
            (
                r#"{"version":1,"params":{"x.pi.kp":7}}"#,
                "x.pi.kp = 7 refused",
            ),
            (
                r#"{"version":1,"params":{"shaper.kind":"fast"}}"#,
                "shaper.kind",
            ),
        ] {
            std::fs::write(dir.path().join(PARAMS_FILE), text).unwrap();
            let e = reapply(dir.path(), &mut stage()).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains(PARAMS_FILE), "{text}: {e}");
        }
    }

    #[test]
    fn wire_values_convert_by_the_parameters_type() {
        let s = stage();
        let (f, v) = (s.range_facts(), s.params());
        let conv = |p, w: wire::ParamValue| value_from_wire(p, &w, &f, &v);
        assert_eq!(
            conv(Param::Kp(0), wire::ParamValue::Text("1e-3".into())),
            Ok(ParamValue::Number(1e-3))
        );
        assert!(matches!(
            conv(Param::Kp(0), wire::ParamValue::Text("nan".into())),
            Ok(ParamValue::Number(x)) if x.is_nan()
        ));
        assert_eq!(
            conv(Param::NotchEnabled(1), wire::ParamValue::Text("on".into())),
            Ok(ParamValue::Bool(true))
        );
        let e = conv(Param::Kp(0), wire::ParamValue::Bool(true)).unwrap_err();
        assert_eq!(
            e,
            "x.pi.kp = true refused: it takes [0, 0.1] duty/µm; nothing changed"
        );
        assert!(conv(Param::ShaperKind, wire::ParamValue::Number(1.0)).is_err());
        let i = info(Param::SoftMax(1), &v, &f);
        assert_eq!(
            (i.range.as_str(), i.min, i.max),
            ("(0.5, 18]", Some(0.5), Some(18.0))
        );
    }
}
