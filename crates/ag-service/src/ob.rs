//! An OB as the sequencer loads it (`POST /api/v1/ob`), checked field by field.

use ag_astrometry::Pointing;
use ag_guide::lifu::ObPlan;
use serde::Deserialize;

/// The field of an OB.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldJson {
    /// FLDRA (deg).
    pub ra_deg: f64,
    /// FLDDEC (deg).
    pub dec_deg: f64,
    /// Sky PA (deg).
    #[serde(default)]
    pub sky_pa_deg: f64,
}

/// A LIFU OB.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LifuOb {
    /// The mode: "lifu".
    pub mode: String,
    /// OB identifier (telemetry).
    pub ob_id: u64,
    /// The field.
    pub field: FieldJson,
    /// The guide star (Gaia source id), or the AG's choice.
    #[serde(default)]
    pub guide_star: Option<i64>,
    /// Science exposures.
    pub exposures: u32,
    /// Their length (s).
    pub exposure_s: f64,
    /// Readout gap between them (s).
    #[serde(default = "default_readout")]
    pub readout_s: f64,
    /// Dither of exposure k (arcsec East, North), from the first.
    #[serde(default)]
    pub dithers: Vec<(f64, f64)>,
    /// Guide as soon as acquired (else wait for `POST /api/v1/guide/start`).
    #[serde(default = "yes")]
    pub auto_guide: bool,
    /// When guiding counts as settled (after acquisition and after each dither).
    #[serde(default)]
    pub settle: Settle,
}

/// The settled criterion, as PHD2's: the guide error below `arcsec` for `time_s` seconds
/// (simulated time, frame to frame), within `timeout_s` of the start of settling.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settle {
    /// Largest error that counts as settled (arcsec).
    pub arcsec: f64,
    /// For how long (s).
    pub time_s: f64,
    /// Give up after (s).
    pub timeout_s: f64,
}

impl Default for Settle {
    fn default() -> Self {
        Settle { arcsec: 0.3, time_s: 10.0, timeout_s: 120.0 }
    }
}

fn default_readout() -> f64 {
    60.0
}

fn yes() -> bool {
    true
}

/// Why an OB was refused: the field and the reason.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ObError {
    /// The JSON field at fault (dotted path).
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

fn bad(field: &str, reason: impl Into<String>) -> ObError {
    ObError { field: field.into(), reason: reason.into() }
}

fn range(field: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<(), ObError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is not in {lo}..{hi} {unit}")))
    }
}

impl LifuOb {
    /// Parse and check an OB from its JSON text.
    pub fn parse(text: &str) -> Result<LifuOb, ObError> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| bad("body", format!("not JSON: {e}")))?;
        let ob: LifuOb = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            let msg = e.inner().to_string();
            // A missing field is reported at its parent; serde names it in `...`.
            let named = msg.split('`').nth(1).filter(|_| msg.starts_with("missing"));
            let field = match (named, path.as_str()) {
                (Some(n), "." | "") => n.to_string(),
                (Some(n), p) => format!("{p}.{n}"),
                (None, p) => p.to_string(),
            };
            bad(&field, msg)
        })?;
        ob.check()?;
        Ok(ob)
    }

    fn check(&self) -> Result<(), ObError> {
        if self.mode != "lifu" {
            return Err(bad("mode", format!("{:?}: this service runs LIFU OBs so far (MOS is to come)", self.mode)));
        }
        range("field.ra_deg", self.field.ra_deg, 0.0, 360.0, "deg")?;
        range("field.dec_deg", self.field.dec_deg, -90.0, 90.0, "deg")?;
        range("field.sky_pa_deg", self.field.sky_pa_deg, -360.0, 360.0, "deg")?;
        if !(1..=100).contains(&self.exposures) {
            return Err(bad("exposures", format!("{} is not in 1..100", self.exposures)));
        }
        range("exposure_s", self.exposure_s, 1.0, 7200.0, "s")?;
        range("readout_s", self.readout_s, 0.0, 600.0, "s")?;
        if self.dithers.len() > self.exposures as usize {
            return Err(bad("dithers", format!("{} dithers for {} exposures", self.dithers.len(), self.exposures)));
        }
        range("settle.arcsec", self.settle.arcsec, 0.01, 60.0, "arcsec")?;
        range("settle.time_s", self.settle.time_s, 0.0, 3600.0, "s")?;
        range("settle.timeout_s", self.settle.timeout_s, 1.0, 7200.0, "s")?;
        for (k, (dx, dy)) in self.dithers.iter().enumerate() {
            range(&format!("dithers[{k}][0]"), *dx, -60.0, 60.0, "arcsec")?;
            range(&format!("dithers[{k}][1]"), *dy, -60.0, 60.0, "arcsec")?;
        }
        Ok(())
    }

    /// The field as the AG takes it.
    pub fn pointing(&self) -> Pointing {
        Pointing { ra_deg: self.field.ra_deg, dec_deg: self.field.dec_deg, sky_pa_deg: self.field.sky_pa_deg }
    }

    /// The AG's plan.
    pub fn plan(&self) -> ObPlan {
        ObPlan {
            ob_id: self.ob_id,
            field: self.pointing(),
            guide_star: self.guide_star,
            exposures: self.exposures,
            exposure_s: self.exposure_s,
            readout_s: self.readout_s,
            dithers: self.dithers.clone(),
            ephemeris: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"{"mode":"lifu","ob_id":3,"field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":300}"#;

    #[test]
    fn a_good_ob_parses_and_bad_ones_name_their_field() {
        let ob = LifuOb::parse(OK).unwrap();
        assert_eq!(ob.plan().ob_id, 3);
        assert!(ob.auto_guide && ob.readout_s == 60.0);
        let e = LifuOb::parse(&OK.replace("\"exposures\":1", "\"exposures\":0")).unwrap_err();
        assert_eq!(e.field, "exposures");
        let e = LifuOb::parse(&OK.replace("\"dec_deg\":35", "\"dec_deg\":95")).unwrap_err();
        assert_eq!(e.field, "field.dec_deg");
        let e = LifuOb::parse(&OK.replace("\"ob_id\":3,", "\"ob_id\":3,\"colour\":1,")).unwrap_err();
        assert_eq!(e.field, "colour", "{e}");
        let e = LifuOb::parse(&OK.replace("\"ob_id\":3,", "")).unwrap_err();
        assert_eq!(e.field, "ob_id", "{e}");
        let e = LifuOb::parse("{not json").unwrap_err();
        assert_eq!(e.field, "body");
        let e = LifuOb::parse(&OK.replace("\"lifu\"", "\"mos\"")).unwrap_err();
        assert_eq!(e.field, "mode");
    }
}
