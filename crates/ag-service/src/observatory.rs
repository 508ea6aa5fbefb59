//! The observatory's state as the AG reads it from the noticeboard (paper section 1.1: "by
//! querying the noticeboard rather than polling subsystems directly").
//!
//! The TCS (the in-process simulated one, or `weave-ag sim tcs --redis`) publishes:
//!
//! | key | what |
//! |---|---|
//! | `weave:tcs:state` | `{utc, field {ra_deg, dec_deg, sky_pa_deg}, offset_arcsec [E, N], rotator_offset_deg, zd_deg, az_deg, parallactic_deg, rotator_deg, guiding, focus_mm}` |
//! | `weave:tcs:weather` | `{utc, temperature_c, pressure_hpa, relative_humidity, wind_m_s}` |
//!
//! The service's board thread reads both keys every 250 ms into an [`Observatory`] cache; the
//! engine sees the TCS through a [`BoardTcs`], whose weather (refraction, wind) comes from that
//! cache when it is fresh. Commands and the pointing the control loop needs stay the TCS's own
//! answers (they are requests and replies, not shared state). When the noticeboard's weather
//! is missing or older than [`STALE_S`] simulated seconds, the TCS's own is used and the
//! guide thread says so in an event.

use ag_astrometry::{EarthOrientation, Pointing, UtcTime, Weather};
use ag_devices::{DeviceError, GuideCorrection, Tcs, TcsState};
use serde_json::{json, Value};

/// The TCS state key.
pub const TCS_STATE: &str = "weave:tcs:state";
/// The weather key.
pub const TCS_WEATHER: &str = "weave:tcs:weather";
/// Weather older than this (simulated seconds before the TCS's time) is stale.
pub const STALE_S: f64 = 120.0;

/// What a TCS publishes under [`TCS_STATE`].
pub fn state_json(s: &TcsState) -> Value {
    json!({"utc": s.utc.to_iso(), "field": {"ra_deg": s.field.ra_deg, "dec_deg": s.field.dec_deg,
           "sky_pa_deg": s.field.sky_pa_deg}, "offset_arcsec": [s.offset_arcsec.0, s.offset_arcsec.1],
           "rotator_offset_deg": s.rotator_offset_deg, "zd_deg": s.zd_deg, "az_deg": s.az_deg,
           "parallactic_deg": s.parallactic_deg, "rotator_deg": s.rotator_deg, "guiding": s.guiding,
           "focus_mm": s.focus_mm})
}

/// What a TCS publishes under [`TCS_WEATHER`].
pub fn weather_json(utc: &UtcTime, w: &Weather, wind_m_s: Option<f64>) -> Value {
    json!({"utc": utc.to_iso(), "temperature_c": w.temperature_c, "pressure_hpa": w.pressure_hpa,
           "relative_humidity": w.relative_humidity, "wind_m_s": wind_m_s})
}

/// The noticeboard's weather, parsed and checked (a value that is not weather is ignored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardWeather {
    /// When the TCS published it (its time).
    pub utc: UtcTime,
    /// Temperature (C).
    pub temperature_c: f64,
    /// Pressure (hPa).
    pub pressure_hpa: f64,
    /// Relative humidity (0-1).
    pub relative_humidity: f64,
    /// Wind (m/s), if known.
    pub wind_m_s: Option<f64>,
}

impl BoardWeather {
    /// Parse the key's value; why not, when it is not plausible weather.
    pub fn parse(text: &str) -> Result<BoardWeather, String> {
        let v: Value = serde_json::from_str(text).map_err(|e| format!("{TCS_WEATHER}: not JSON: {e}"))?;
        let utc = v["utc"].as_str().and_then(|t| UtcTime::parse_iso(t).ok()).ok_or(format!("{TCS_WEATHER}: no utc"))?;
        let num = |k: &str, lo: f64, hi: f64| match v[k].as_f64() {
            Some(x) if x.is_finite() && (lo..=hi).contains(&x) => Ok(x),
            other => Err(format!("{TCS_WEATHER}: {k} = {other:?} is not in {lo}..{hi}")),
        };
        Ok(BoardWeather {
            utc,
            temperature_c: num("temperature_c", -40.0, 50.0)?,
            pressure_hpa: num("pressure_hpa", 0.0, 1100.0)?,
            relative_humidity: num("relative_humidity", 0.0, 1.0)?,
            wind_m_s: v["wind_m_s"].as_f64().filter(|w| w.is_finite() && (0.0..=100.0).contains(w)),
        })
    }
}

/// What the board thread last read.
#[derive(Debug, Clone, Default)]
pub struct Observatory {
    /// The TCS state as published (JSON), if any.
    pub tcs_state: Option<Value>,
    /// The weather, if any and plausible.
    pub weather: Option<BoardWeather>,
    /// Why the last weather value was refused, if it was.
    pub weather_error: Option<String>,
}

/// Where a [`BoardTcs`] took the weather from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeatherSource {
    /// The noticeboard.
    Noticeboard,
    /// The TCS itself (the noticeboard's was missing or stale).
    Tcs,
}

/// The TCS as the engine sees it on the guide thread: reads only (commands go to the device
/// worker as requests), the weather from the noticeboard when fresh.
pub struct BoardTcs<'a, T: Tcs + Sync + ?Sized> {
    /// The TCS's own answers.
    pub inner: &'a T,
    /// The noticeboard's weather.
    pub weather: Option<BoardWeather>,
    /// Where the weather was last taken from.
    pub source: std::cell::Cell<Option<WeatherSource>>,
}

impl<T: Tcs + Sync + ?Sized> BoardTcs<'_, T> {
    fn fresh(&self) -> Option<BoardWeather> {
        let w = self.weather?;
        let age = self.inner.time().seconds_since(&w.utc).ok()?;
        (age.abs() <= STALE_S).then_some(w)
    }
}

fn read_only(what: &str) -> Result<(), DeviceError> {
    Err(DeviceError { device: "tcs", reason: format!("{what}: the engine's TCS view is read-only") })
}

impl<T: Tcs + Sync + ?Sized> Tcs for BoardTcs<'_, T> {
    fn time(&self) -> UtcTime {
        self.inner.time()
    }
    fn state(&self) -> Result<TcsState, DeviceError> {
        self.inner.state()
    }
    fn weather(&self) -> Weather {
        match self.fresh() {
            Some(b) => {
                self.source.set(Some(WeatherSource::Noticeboard));
                Weather {
                    temperature_c: b.temperature_c,
                    pressure_hpa: b.pressure_hpa,
                    relative_humidity: b.relative_humidity,
                    // The wavelength is the AG's, not the weather station's.
                    wavelength_um: self.inner.weather().wavelength_um,
                }
            }
            None => {
                self.source.set(Some(WeatherSource::Tcs));
                self.inner.weather()
            }
        }
    }
    fn earth_orientation(&self) -> EarthOrientation {
        self.inner.earth_orientation()
    }
    fn slew(&mut self, _field: Pointing) -> Result<(), DeviceError> {
        read_only("slew")
    }
    fn move_field(&mut self, _field: Pointing) -> Result<(), DeviceError> {
        read_only("move_field")
    }
    fn offset(&mut self, _dx: f64, _dy: f64) -> Result<(), DeviceError> {
        read_only("offset")
    }
    fn rotator_offset(&mut self, _d: f64) -> Result<(), DeviceError> {
        read_only("rotator_offset")
    }
    fn set_guiding(&mut self, _on: bool) -> Result<(), DeviceError> {
        read_only("set_guiding")
    }
    fn guide(&mut self, _c: GuideCorrection) -> Result<(), DeviceError> {
        read_only("guide")
    }
    fn set_focus(&mut self, _mm: f64) -> Result<(), DeviceError> {
        read_only("set_focus")
    }
    fn set_offset_rate(&mut self, _dx: f64, _dy: f64) -> Result<(), DeviceError> {
        read_only("set_offset_rate")
    }
    fn wind_m_s(&self) -> Option<f64> {
        match self.fresh() {
            Some(b) => b.wind_m_s,
            None => self.inner.wind_m_s(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ag_devices::SimulatedClock;
    use ag_sim::tcs::{SimTcs, SimTcsConfig};
    use std::sync::Arc;

    #[test]
    fn the_noticeboard_weather_is_used_while_fresh_and_refused_when_absurd() {
        let t0 = UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap();
        let clock = Arc::new(SimulatedClock::new(t0, None).unwrap());
        let tcs = SimTcs::new(SimTcsConfig::default(), clock.clone());
        let text = weather_json(
            &t0,
            &Weather { temperature_c: -3.0, pressure_hpa: 700.0, relative_humidity: 0.9, wavelength_um: 9.0 },
            Some(12.0),
        )
        .to_string();
        let b = BoardWeather::parse(&text).unwrap();
        let view = BoardTcs { inner: &tcs, weather: Some(b), source: Default::default() };
        let w = view.weather();
        assert_eq!((w.temperature_c, w.pressure_hpa, w.relative_humidity), (-3.0, 700.0, 0.9));
        assert_eq!(w.wavelength_um, tcs.weather().wavelength_um, "the AG's wavelength");
        assert_eq!(view.wind_m_s(), Some(12.0));
        assert_eq!(view.source.get(), Some(WeatherSource::Noticeboard));
        // Three minutes on, nothing new: the TCS's own.
        ag_devices::Clock::sleep(clock.as_ref(), 180.0);
        let w = view.weather();
        assert_eq!(w.pressure_hpa, tcs.weather().pressure_hpa);
        assert_eq!(view.source.get(), Some(WeatherSource::Tcs));
        // Nonsense is refused by name.
        let e = BoardWeather::parse(&text.replace("700.0", "1e9")).unwrap_err();
        assert!(e.contains("pressure_hpa"), "{e}");
        assert!(BoardWeather::parse("{}").is_err());
        let mut v = view;
        assert!(v.offset(1.0, 0.0).is_err(), "commands go to the device worker, not through the view");
    }
}
