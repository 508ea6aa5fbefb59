//! A night's queue (`NIGHT.toml`): steps in observing order.
//!
//! ```toml
//! [night]
//! name = "sample"
//! settle = { arcsec = 0.5, time_s = 10, timeout_s = 300 }   # for OBs that give none
//! margin_s = 1800                                          # beyond an OB's own length
//!
//! [[step]]
//! kind = "focus"                      # a focus run: body as POST /api/v1/focus
//! focus = { mode = "mos", steps = 9, step_mm = 0.05 }
//!
//! [[step]]
//! kind = "calibrate"                  # a fibre calibration
//! calibration = "positions"
//!
//! [[step]]
//! kind = "ob"                         # an OB: body as POST /api/v1/ob
//! timeout_s = 4000                    # optional: simulated seconds from load to its end
//! [step.ob]
//! mode = "lifu"
//! ob_id = 101
//! field = { ra_deg = 165.0, dec_deg = 35.0, sky_pa_deg = 40.0 }
//! exposures = 2
//! exposure_s = 600
//! ```
//!
//! The sequencer does not check an OB's fields: the AG does, and names the one at fault.

use serde::Deserialize;
use serde_json::Value;

use crate::{OcsError, Result};

/// The night.
#[derive(Debug, Clone)]
pub struct Night {
    /// Its name.
    pub name: String,
    /// The steps.
    pub steps: Vec<Step>,
}

/// One step of the queue.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// A focus run (the body of `POST /api/v1/focus`).
    Focus(Value),
    /// A fibre calibration: positions or orientations.
    Calibrate(String),
    /// An OB (the body of `POST /api/v1/ob`) and its time limit (simulated seconds from its
    /// load to its end).
    Ob {
        /// The OB.
        ob: Value,
        /// The limit.
        timeout_s: f64,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NightToml {
    #[serde(default)]
    night: Header,
    #[serde(default)]
    step: Vec<StepToml>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct Header {
    #[serde(default)]
    name: String,
    settle: Option<toml::Value>,
    margin_s: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StepToml {
    kind: String,
    ob: Option<toml::Value>,
    focus: Option<toml::Value>,
    calibration: Option<String>,
    timeout_s: Option<f64>,
}

fn json(v: &toml::Value) -> Value {
    // TOML values have JSON equivalents (dates become strings).
    serde_json::to_value(v).unwrap_or(Value::Null)
}

impl Night {
    /// Parse a queue from its TOML text.
    pub fn parse(text: &str) -> Result<Night> {
        let t: NightToml = toml::from_str(text).map_err(|e| OcsError::Queue(e.to_string()))?;
        let margin = t.night.margin_s.unwrap_or(1800.0);
        if !(margin.is_finite() && margin > 0.0) {
            return Err(OcsError::Queue(format!("night.margin_s = {margin}: a positive number of seconds")));
        }
        let mut steps = Vec::new();
        for (k, s) in t.step.iter().enumerate() {
            let at = |what: &str| OcsError::Queue(format!("step {} ({}): {what}", k + 1, s.kind));
            let step = match s.kind.as_str() {
                "focus" => Step::Focus(s.focus.as_ref().map_or(Value::Object(Default::default()), json)),
                "calibrate" => Step::Calibrate(s.calibration.clone().ok_or_else(|| at("needs calibration = ..."))?),
                "ob" => {
                    let mut ob = json(s.ob.as_ref().ok_or_else(|| at("needs an [step.ob] table"))?);
                    let Some(o) = ob.as_object_mut() else { return Err(at("step.ob is not a table")) };
                    if let (None, Some(settle)) = (o.get("settle"), &t.night.settle) {
                        o.insert("settle".into(), json(settle));
                    }
                    let num = |key: &str| o.get(key).and_then(Value::as_f64);
                    let length = num("exposures").unwrap_or(1.0)
                        * (num("exposure_s").unwrap_or(0.0) + num("readout_s").unwrap_or(60.0));
                    // A WTL plate observes its exposures on each of its three fields.
                    let fields = if o.get("wtl") == Some(&Value::Bool(true)) { 3.0 } else { 1.0 };
                    let timeout_s = s.timeout_s.unwrap_or(fields * (length + margin));
                    if !(timeout_s.is_finite() && timeout_s > 0.0) {
                        return Err(at(&format!("timeout_s = {timeout_s}: a positive number of seconds")));
                    }
                    Step::Ob { ob, timeout_s }
                }
                other => return Err(at(&format!("kind {other:?}: focus, calibrate or ob"))),
            };
            steps.push(step);
        }
        if steps.is_empty() {
            return Err(OcsError::Queue("no [[step]] in the queue".into()));
        }
        Ok(Night { name: t.night.name, steps })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_queue_parses_with_defaults_and_bad_ones_say_where() {
        let n = Night::parse(
            r#"
            [night]
            name = "t"
            settle = { arcsec = 0.5, time_s = 10, timeout_s = 300 }
            [[step]]
            kind = "focus"
            [[step]]
            kind = "ob"
            [step.ob]
            mode = "lifu"
            ob_id = 1
            exposures = 2
            exposure_s = 600
            readout_s = 30
            "#,
        )
        .unwrap();
        assert_eq!(n.steps.len(), 2);
        assert_eq!(n.steps[0], Step::Focus(serde_json::json!({})));
        let Step::Ob { ob, timeout_s } = &n.steps[1] else { panic!() };
        assert_eq!(ob["settle"]["arcsec"], 0.5, "the night's settle criterion is the OB's default");
        assert_eq!(*timeout_s, 2.0 * 630.0 + 1800.0);
        let e = Night::parse("[[step]]\nkind = \"dance\"\n").unwrap_err().to_string();
        assert!(e.contains("step 1 (dance)"), "{e}");
        let e = Night::parse("[[step]]\nkind = \"ob\"\n").unwrap_err().to_string();
        assert!(e.contains("needs an [step.ob] table"), "{e}");
        let e = Night::parse("[[step]]\nkind = \"focus\"\ncolour = 1\n").unwrap_err().to_string();
        assert!(e.contains("colour"), "{e}");
        assert!(Night::parse("").is_err(), "an empty queue");
    }
}
