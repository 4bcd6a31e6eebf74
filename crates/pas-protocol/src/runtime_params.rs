//! The wire types of the runtime parameters (the stage's settings a user may change while
//! the daemon runs: move limits, PI gains, the on-target rule, soft limits, the shaper and
//! notch, the NN's learning rate): `param_list`, `param_get {name}`, `param_set {name,
//! value}`, `param_save` and the `param_changed` event. (Not to be confused with
//! [`crate::params`], the parameters of each command.)
//!
//! A parameter's value is a JSON number, boolean or string ([`ParamValue`]); a string given
//! for a number is read as one (`"1e-3"`, and `"nan"`, which the stage refuses with the
//! range), so a command line can pass what the user typed.

use crate::client::{Client, ClientError};
use crate::command::CommandName;
use crate::params::{NoParams, ParamError, Validate};
use crate::values::Activity;
use serde::{Deserialize, Serialize};

/// File name of the saved parameters inside the daemon's state directory.
pub const PARAMS_FILE: &str = "params.json";

/// Version of the saved-parameters file this build writes and reads.
pub const SAVED_PARAMS_VERSION: u32 = 1;

/// A parameter's value: a number in its unit, a switch, or a choice by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ParamValue {
    /// `true` / `false`.
    Bool(bool),
    /// A number.
    Number(f64),
    /// A choice (`shaper.kind`: `off`, `zv`, `zvd`, `ei`), or a number as text.
    Text(String),
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Number(v) => write!(f, "{v}"),
            ParamValue::Text(s) => f.write_str(s),
        }
    }
}

/// One parameter as `param_list` and `param_get` describe it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamInfo {
    /// Dotted name (`x.pi.kp`).
    pub name: String,
    /// Current value.
    pub value: ParamValue,
    /// Unit (`""` for switches and choices).
    pub unit: String,
    /// `number`, `bool` or `choice`.
    #[serde(rename = "type")]
    pub ty: String,
    /// What it takes, for people: `[0, 0.1]`, `(0, 3050]` (parentheses exclude the bound),
    /// `false | true`, `off | zv | zvd | ei`.
    pub range: String,
    /// Lower bound of a number (see `range` for whether it is included).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    /// Upper bound of a number.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
    /// The choices of a switch or a choice.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub choices: Option<Vec<String>>,
    /// One line on what it does.
    pub doc: String,
    /// The activities during which a set is refused (`busy`): those that depend on it.
    pub blocked_by: Vec<Activity>,
}

/// Result of `param_list`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamListResult {
    /// Every parameter, in a fixed order.
    pub params: Vec<ParamInfo>,
}

/// `param_get` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamGetParams {
    /// The parameter's dotted name.
    pub name: String,
}

impl Validate for ParamGetParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// `param_set` parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSetParams {
    /// The parameter's dotted name.
    pub name: String,
    /// Its new value.
    pub value: ParamValue,
}

impl Validate for ParamSetParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// Result of `param_set` (answered once the control loop applied it, at a tick boundary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamSetResult {
    /// The parameter.
    pub name: String,
    /// Its value before.
    pub old: ParamValue,
    /// Its value now.
    pub new: ParamValue,
    /// Loop time of the tick that applied it, s.
    pub t_s: f64,
}

/// Result of `param_save`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamSaveResult {
    /// The file written on the daemon's host (in its state directory).
    pub path: String,
    /// How many parameters it holds.
    pub params: usize,
}

/// `param_changed`: a parameter was set (recorded on `/pas/event` like every event).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamChanged {
    /// Loop time of the tick that applied it, s.
    pub t_s: f64,
    /// The parameter.
    pub name: String,
    /// Its value before.
    pub old: ParamValue,
    /// Its value now.
    pub new: ParamValue,
}

/// The saved parameters ([`PARAMS_FILE`]): the values, when `param_save` ran, of the parameters
/// set since the start and of those the file held at the start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedParams {
    /// [`SAVED_PARAMS_VERSION`].
    pub version: u32,
    /// Name → value.
    pub params: serde_json::Map<String, serde_json::Value>,
}

impl Client {
    /// `param_list`.
    pub fn param_list(&mut self) -> Result<ParamListResult, ClientError> {
        self.call(CommandName::ParamList, &NoParams {})
    }

    /// `param_get {name}`.
    pub fn param_get(&mut self, name: &str) -> Result<ParamInfo, ClientError> {
        self.call(
            CommandName::ParamGet,
            &ParamGetParams {
                name: name.to_string(),
            },
        )
    }

    /// `param_set {name, value}` (needs the control lease).
    pub fn param_set(
        &mut self,
        name: &str,
        value: ParamValue,
    ) -> Result<ParamSetResult, ClientError> {
        self.call(
            CommandName::ParamSet,
            &ParamSetParams {
                name: name.to_string(),
                value,
            },
        )
    }

    /// `param_save` (needs the control lease).
    pub fn param_save(&mut self) -> Result<ParamSaveResult, ClientError> {
        self.call(CommandName::ParamSave, &NoParams {})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_read_as_json_numbers_booleans_and_strings() {
        let v: ParamValue = serde_json::from_str("0.004").unwrap();
        assert_eq!(v, ParamValue::Number(0.004));
        let v: ParamValue = serde_json::from_str("true").unwrap();
        assert_eq!(v, ParamValue::Bool(true));
        let v: ParamValue = serde_json::from_str("\"zvd\"").unwrap();
        assert_eq!(v, ParamValue::Text("zvd".into()));
        assert!(serde_json::from_str::<ParamValue>("null").is_err());
        let p: Result<ParamSetParams, _> =
            serde_json::from_str(r#"{"name":"x.pi.kp","value":1,"extra":2}"#);
        assert!(p.is_err(), "unknown fields are refused");
    }
}
