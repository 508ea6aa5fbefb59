//! The simulated TCS: pointing errors and drifts, offsets, a guide loop with a fixed gain, and
//! RK4 tracking for the zenith distance, azimuth and parallactic angle it reports.
//!
//! Pointing model. The optical axis sits at a tangent-plane displacement from the demanded
//! field centre (FLDRA, FLDDEC):
//! `displacement(t) = initial error + drift x (t - slew) + commanded offsets + guide response`,
//! and the field rotates by the rotator error, drift and offsets likewise. A guide correction is
//! the AG's measurement of that error; the TCS integrates it with gain `g` (0.3 at the WHT), so
//! the guide response moves by `-g x correction`. The camera simulator renders at
//! [`SimTcs::actual_pointing`]; the AG only ever sees the [`Tcs`] trait.
//!
//! The displacement is applied in the ICRS tangent plane of the field; the AG measures in the
//! observed one. The two differ by a rotation of at most a few tenths of a degree (precession
//! since J2000), which acquisition absorbs in its iterations.

use std::sync::{Arc, Mutex};

use ag_astrometry::{
    EarthOrientation, ObservingConditions, Pointing, PreparedStar, Site, UtcTime, Weather, ARCSEC_PER_RAD,
};
use ag_devices::{Clock, DeviceError, GuideCorrection, Tcs, TcsState};

use crate::tracking::Tracker;

/// Simulated TCS settings (all errors configurable; defaults are a well-behaved telescope).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimTcsConfig {
    /// Observatory.
    pub site: Site,
    /// Weather (its wavelength is the AG's effective wavelength).
    pub weather: Weather,
    /// Earth orientation.
    pub eop: EarthOrientation,
    /// Gain of the guide loop (WHT: 0.3).
    pub gain: f64,
    /// Pointing error after a slew (arcsec, East and North).
    pub pointing_error_arcsec: (f64, f64),
    /// Rotator error after a slew (deg).
    pub rotator_error_deg: f64,
    /// Tracking drift (arcsec per hour, East and North).
    pub drift_arcsec_per_hour: (f64, f64),
    /// Rotator drift (deg per hour).
    pub rotator_drift_deg_per_hour: f64,
}

impl Default for SimTcsConfig {
    fn default() -> Self {
        SimTcsConfig {
            site: Site::wht(),
            weather: Weather::wht_mean(0.65),
            eop: EarthOrientation::default(),
            gain: 0.3,
            pointing_error_arcsec: (0.0, 0.0),
            rotator_error_deg: 0.0,
            drift_arcsec_per_hour: (0.0, 0.0),
            rotator_drift_deg_per_hour: 0.0,
        }
    }
}

#[derive(Debug, Clone)]
struct Slewed {
    field: Pointing,
    at: UtcTime,
    offset: (f64, f64),
    rotator_offset: f64,
    guide: (f64, f64, f64),
    tracker: Tracker,
    tracked_s: f64,
}

/// The simulated TCS.
pub struct SimTcs {
    config: SimTcsConfig,
    clock: Arc<dyn Clock>,
    slewed: Mutex<Option<Slewed>>,
    guiding: bool,
}

fn err(reason: impl Into<String>) -> DeviceError {
    DeviceError { device: "simulated TCS", reason: reason.into() }
}

fn finite(name: &str, v: f64) -> Result<(), DeviceError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(err(format!("{name} = {v} is not a finite number")))
    }
}

impl SimTcs {
    /// A TCS on `clock`, not yet pointed anywhere.
    pub fn new(config: SimTcsConfig, clock: Arc<dyn Clock>) -> Self {
        SimTcs { config, clock, slewed: Mutex::new(None), guiding: false }
    }

    fn conditions(&self, utc: UtcTime) -> ObservingConditions {
        ObservingConditions { utc, site: self.config.site, eop: self.config.eop, weather: self.config.weather }
    }

    /// The true displacement of the optical axis from the field centre (arcsec East, North) and
    /// the true rotation error (deg), now. `None` before the first slew.
    pub fn pointing_error(&self) -> Option<(f64, f64, f64)> {
        let s = self.slewed.lock().unwrap_or_else(|p| p.into_inner());
        let s = s.as_ref()?;
        let hours = self.clock.now().tt().ok()?.years_since(&s.at.tt().ok()?) * 365.25 * 24.0;
        let c = &self.config;
        Some((
            c.pointing_error_arcsec.0 + c.drift_arcsec_per_hour.0 * hours + s.offset.0 + s.guide.0,
            c.pointing_error_arcsec.1 + c.drift_arcsec_per_hour.1 * hours + s.offset.1 + s.guide.1,
            c.rotator_error_deg + c.rotator_drift_deg_per_hour * hours + s.rotator_offset + s.guide.2,
        ))
    }

    /// Where the telescope really points (ICRS centre and sky PA), for the camera simulator.
    pub fn actual_pointing(&self) -> Option<Pointing> {
        let (dx, dy, drot) = self.pointing_error()?;
        let field = self.slewed.lock().unwrap_or_else(|p| p.into_inner()).as_ref()?.field;
        // Gnomonic de-projection of (xi, eta) = (dx, dy) about the field centre.
        let (xi, eta) = (dx / ARCSEC_PER_RAD, dy / ARCSEC_PER_RAD);
        let (a0, d0) = (field.ra_deg.to_radians(), field.dec_deg.to_radians());
        let den = d0.cos() - eta * d0.sin();
        let ra = a0 + xi.atan2(den);
        let dec = (d0.sin() + eta * d0.cos()).atan2((xi * xi + den * den).sqrt());
        Some(Pointing {
            ra_deg: ra.to_degrees().rem_euclid(360.0),
            dec_deg: dec.to_degrees(),
            sky_pa_deg: field.sky_pa_deg + drot,
        })
    }
}

impl Tcs for SimTcs {
    fn time(&self) -> UtcTime {
        self.clock.now()
    }

    fn state(&self) -> Result<TcsState, DeviceError> {
        let now = self.clock.now();
        let mut guard = self.slewed.lock().unwrap_or_else(|p| p.into_inner());
        let s = guard.as_mut().ok_or_else(|| err("not pointed anywhere yet: slew first"))?;
        // Track from the last reported instant to now (RK4, 10 s steps).
        let since =
            now.tt().and_then(|t| Ok(t.years_since(&s.at.tt()?) * 365.25 * 86400.0)).map_err(|e| err(e.to_string()))?;
        if since > s.tracked_s {
            s.tracker.advance(since - s.tracked_s, 10.0);
            s.tracked_s = since;
        }
        let (zd, az, pa) = s.tracker.zd_az_pa();
        // What the TCS believes: its errors are what the AG is there to measure.
        Ok(TcsState {
            utc: now,
            field: s.field,
            offset_arcsec: s.offset,
            rotator_offset_deg: s.rotator_offset,
            zd_deg: zd.to_degrees(),
            az_deg: az.to_degrees(),
            parallactic_deg: pa.to_degrees(),
            rotator_deg: s.field.sky_pa_deg + s.rotator_offset - pa.to_degrees(),
            guiding: self.guiding,
        })
    }

    fn weather(&self) -> Weather {
        self.config.weather
    }

    fn earth_orientation(&self) -> EarthOrientation {
        self.config.eop
    }

    fn slew(&mut self, field: Pointing) -> Result<(), DeviceError> {
        let now = self.clock.now();
        let target = PreparedStar::fixed(
            field.ra_deg.to_radians(),
            field.dec_deg.to_radians(),
            now.tt().map_err(|e| err(e.to_string()))?,
        );
        let tracker = Tracker::new(&self.conditions(now), &target)
            .map_err(|e| err(format!("cannot point at RA {} Dec {}: {e}", field.ra_deg, field.dec_deg)))?;
        let (zd, _, _) = tracker.zd_az_pa();
        if zd.to_degrees() > 80.0 {
            return Err(err(format!("field at zenith distance {:.1} deg is beyond the 80 deg limit", zd.to_degrees())));
        }
        *self.slewed.lock().unwrap_or_else(|p| p.into_inner()) = Some(Slewed {
            field,
            at: now,
            offset: (0.0, 0.0),
            rotator_offset: 0.0,
            guide: (0.0, 0.0, 0.0),
            tracker,
            tracked_s: 0.0,
        });
        self.guiding = false;
        Ok(())
    }

    fn offset(&mut self, dx_arcsec: f64, dy_arcsec: f64) -> Result<(), DeviceError> {
        finite("offset x (arcsec)", dx_arcsec)?;
        finite("offset y (arcsec)", dy_arcsec)?;
        if dx_arcsec.hypot(dy_arcsec) > 3600.0 {
            return Err(err(format!("offset of {:.0} arcsec exceeds the 1 deg limit", dx_arcsec.hypot(dy_arcsec))));
        }
        let mut s = self.slewed.lock().unwrap_or_else(|p| p.into_inner());
        let s = s.as_mut().ok_or_else(|| err("offset before any slew"))?;
        s.offset = (s.offset.0 + dx_arcsec, s.offset.1 + dy_arcsec);
        Ok(())
    }

    fn rotator_offset(&mut self, ddeg: f64) -> Result<(), DeviceError> {
        finite("rotator offset (deg)", ddeg)?;
        if ddeg.abs() > 10.0 {
            return Err(err(format!("rotator offset of {ddeg} deg exceeds the 10 deg limit")));
        }
        let mut s = self.slewed.lock().unwrap_or_else(|p| p.into_inner());
        let s = s.as_mut().ok_or_else(|| err("rotator offset before any slew"))?;
        s.rotator_offset += ddeg;
        Ok(())
    }

    fn set_guiding(&mut self, on: bool) -> Result<(), DeviceError> {
        if on && self.slewed.lock().unwrap_or_else(|p| p.into_inner()).is_none() {
            return Err(err("cannot guide before any slew"));
        }
        self.guiding = on;
        Ok(())
    }

    fn guide(&mut self, c: GuideCorrection) -> Result<(), DeviceError> {
        if !self.guiding {
            return Err(err("guide correction while the guide loop is open"));
        }
        finite("guide dx (arcsec)", c.dx_arcsec)?;
        finite("guide dy (arcsec)", c.dy_arcsec)?;
        finite("guide drot (deg)", c.drot_deg)?;
        let g = self.config.gain;
        let mut s = self.slewed.lock().unwrap_or_else(|p| p.into_inner());
        let s = s.as_mut().ok_or_else(|| err("guide correction before any slew"))?;
        s.guide = (s.guide.0 - g * c.dx_arcsec, s.guide.1 - g * c.dy_arcsec, s.guide.2 - g * c.drot_deg);
        Ok(())
    }
}
