//! `param list`, `param get NAME`, `param set NAME VALUE` and `param save`: the daemon's
//! runtime parameters (move limits, PI gains, on-target rule, soft limits, shaper and notch,
//! the NN's learning rate).
//!
//! `list` prints a table (name, value, unit, range, doc) and `get` one parameter; with
//! `--json` both print the daemon's result. `set` sends the value as typed: `true`/`false`
//! as a boolean, a finite number as a number, anything else as text (a shaper's name; the
//! daemon reads a number given as text, and refuses `nan` with the range).

use crate::action::Global;
use crate::daemon::Daemon;
use crate::error::CliError;
use pas_protocol::{ParamInfo, ParamValue};

/// What a `param` subcommand asks.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamAction {
    /// `param list`.
    List,
    /// `param get NAME`.
    Get {
        /// Dotted name.
        name: String,
    },
    /// `param set NAME VALUE`.
    Set {
        /// Dotted name.
        name: String,
        /// The value as typed.
        value: String,
    },
    /// `param save`.
    Save,
}

/// The wire value of what the user typed.
pub fn value_of(text: &str) -> ParamValue {
    match text.trim() {
        "true" => ParamValue::Bool(true),
        "false" => ParamValue::Bool(false),
        t => match t.parse::<f64>() {
            Ok(v) if v.is_finite() => ParamValue::Number(v),
            _ => ParamValue::Text(t.to_string()),
        },
    }
}

/// The table `param list` prints: a header and one row per parameter, columns aligned.
pub fn table(params: &[ParamInfo]) -> String {
    let rows: Vec<[String; 5]> = params
        .iter()
        .map(|p| {
            [
                p.name.clone(),
                p.value.to_string(),
                p.unit.clone(),
                p.range.clone(),
                p.doc.clone(),
            ]
        })
        .collect();
    let header = ["name", "value", "unit", "range", "doc"].map(String::from);
    let mut width = [0usize; 5];
    for r in std::iter::once(&header).chain(&rows) {
        for (w, c) in width.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let mut out = String::new();
    for r in std::iter::once(&header).chain(&rows) {
        let mut line = String::new();
        for (k, c) in r.iter().enumerate() {
            if k == 4 {
                line.push_str(c);
            } else {
                line.push_str(c);
                let pad = width[k] - c.chars().count() + 2;
                line.extend(std::iter::repeat_n(' ', pad));
            }
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

fn one(p: &ParamInfo) -> String {
    let unit = if p.unit.is_empty() {
        String::new()
    } else {
        format!(" {}", p.unit)
    };
    let blocked = if p.blocked_by.is_empty() {
        String::new()
    } else {
        let names: Vec<String> = p
            .blocked_by
            .iter()
            .map(|a| {
                serde_json::to_value(a)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            })
            .collect();
        format!("\nrefused while {}", names.join(", "))
    };
    format!(
        "{} = {}{unit}\nrange {}{unit}\n{}{blocked}",
        p.name, p.value, p.range, p.doc
    )
}

/// Runs a `param` subcommand.
pub fn run(d: &mut Daemon, global: &Global, action: ParamAction) -> Result<(), CliError> {
    match action {
        ParamAction::List => {
            let r = d.with(|c| c.param_list())?;
            crate::commands::report(global, &r, || table(&r.params).trim_end().to_string());
        }
        ParamAction::Get { name } => {
            let r = d.with(|c| c.param_get(&name))?;
            crate::commands::report(global, &r, || one(&r));
        }
        ParamAction::Set { name, value } => {
            let r = d.with(|c| c.param_set(&name, value_of(&value)))?;
            crate::commands::report(global, &r, || format!("{}: {} -> {}", r.name, r.old, r.new));
        }
        ParamAction::Save => {
            let r = d.with(|c| c.param_save())?;
            crate::commands::report(global, &r, || {
                format!("saved {} parameters to {}", r.params, r.path)
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_values_and_the_table() {
        assert_eq!(value_of("0.004"), ParamValue::Number(0.004));
        assert_eq!(value_of("true"), ParamValue::Bool(true));
        assert_eq!(value_of("zvd"), ParamValue::Text("zvd".into()));
        assert_eq!(value_of("nan"), ParamValue::Text("nan".into()));
        let p = ParamInfo {
            name: "x.pi.kp".into(),
            value: ParamValue::Number(0.004),
            unit: "duty/µm".into(),
            ty: "number".into(),
            range: "[0, 0.1]".into(),
            min: Some(0.0),
            max: Some(0.1),
            choices: None,
            doc: "gain".into(),
            blocked_by: vec![],
        };
        let t = table(&[p]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "name     value  unit     range     doc");
        assert_eq!(lines[1], "x.pi.kp  0.004  duty/µm  [0, 0.1]  gain");
    }
}
