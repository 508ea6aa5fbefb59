//! The observing context of an AG frame, from its FITS header: the keywords `predict` (and later
//! `solve`) read, whoever wrote the frame.
//!
//! DATE-OBS (UTC, ISO 8601, start of exposure), EXPTIME (s; the context is taken at mid-exposure),
//! AGMODE ('LIFU' or 'MOS'), FLDRA, FLDDEC (ICRS, deg), SKYPA (deg), DUT1 (s), XPOLE, YPOLE
//! (arcsec), AMBTEMP (C), PRESSURE (hPa), HUMIDITY (0-1), WAVELEN (um), AGPROF (profile name);
//! optionally ZD, ROTANGLE (deg) and WINDSPD (m/s), which only the telemetry uses.

use ag_astrometry::{EarthOrientation, InstrumentProfile, ObservingConditions, Pointing, UtcTime, Weather};
use ag_imaging::Header;
pub use ag_telemetry::Mode;

use crate::error::{GuideError, Result};

/// Everything the astrometry needs for a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameContext {
    /// Mode.
    pub mode: Mode,
    /// Conditions at mid-exposure.
    pub conditions: ObservingConditions,
    /// Field centre and sky PA.
    pub pointing: Pointing,
    /// Zenith distance (ZD), rotator angle (ROTANGLE, deg) and wind speed (WINDSPD, m/s) at the
    /// start of the exposure, for the telemetry; NaN when the header lacks them.
    pub zd_deg: f64,
    /// See `zd_deg`.
    pub rotator_deg: f64,
    /// See `zd_deg`.
    pub wind_m_s: f64,
}

/// Read the context from a header, checking AGPROF against the profile.
pub fn frame_context(h: &Header, profile: &InstrumentProfile, origin: &str) -> Result<FrameContext> {
    let bad = |key: &str, reason: String| GuideError::Header { origin: origin.to_string(), key: key.into(), reason };
    let num = |k: &str| h.require_f64(k).map_err(|e| bad(k, e.to_string()));
    let text = |k: &str| h.require_str(k).map(|s| s.trim().to_string()).map_err(|e| bad(k, e.to_string()));
    let frame_err = |reason: String| GuideError::Frame { origin: origin.to_string(), reason };
    let mode = match text("AGMODE")?.to_ascii_uppercase().as_str() {
        "LIFU" => Mode::Lifu,
        "MOS" => Mode::Mos,
        other => return Err(frame_err(format!("AGMODE = {other:?}; expected 'LIFU' or 'MOS'"))),
    };
    let prof = text("AGPROF")?;
    if !prof.eq_ignore_ascii_case(&profile.name) {
        return Err(frame_err(format!("AGPROF = {prof:?} but the profile in use is {:?}", profile.name)));
    }
    let start = UtcTime::parse_iso(&text("DATE-OBS")?).map_err(|e| bad("DATE-OBS", e.to_string()))?;
    let exptime = num("EXPTIME")?;
    if !(0.0..=86400.0).contains(&exptime) {
        return Err(frame_err(format!("EXPTIME = {exptime} s is not a plausible exposure time")));
    }
    let utc = start.plus_seconds(exptime / 2.0).map_err(|e| frame_err(format!("mid-exposure time: {e}")))?;
    let conditions = ObservingConditions {
        utc,
        site: profile.site(),
        eop: EarthOrientation::from_arcsec(num("DUT1")?, num("XPOLE")?, num("YPOLE")?),
        weather: Weather {
            temperature_c: num("AMBTEMP")?,
            pressure_hpa: num("PRESSURE")?,
            relative_humidity: num("HUMIDITY")?,
            wavelength_um: num("WAVELEN")?,
        },
    };
    conditions.validate().map_err(|e| frame_err(format!("observing conditions: {e}")))?;
    let pointing = Pointing { ra_deg: num("FLDRA")?, dec_deg: num("FLDDEC")?, sky_pa_deg: num("SKYPA")? };
    let optional = |k: &str| h.get_f64(k).unwrap_or(f64::NAN);
    Ok(FrameContext {
        mode,
        conditions,
        pointing,
        zd_deg: optional("ZD"),
        rotator_deg: optional("ROTANGLE"),
        wind_m_s: optional("WINDSPD"),
    })
}
