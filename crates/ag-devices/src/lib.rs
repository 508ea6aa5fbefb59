//! The AG's devices as traits (issue 5). The guider talks to devices only through these, never
//! to a simulator type, so the same code runs against real or simulated hardware.
//!
//! - [`Clock`], with [`SystemClock`] (real time) and [`SimulatedClock`] (simulated time that
//!   advances as fast as the work allows, or at a chosen multiple of real time);
//! - [`Tcs`], the telescope control system as the AG sees it;
//! - [`Camera`], the AG camera (LIFU or MOS), returning frames with their FITS header.
#![deny(missing_docs)]

pub mod link;
pub mod net;

use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ag_astrometry::{AstrometryError, EarthOrientation, Pointing, UtcTime, Weather};

/// A source of time. `sleep` waits in the clock's own time.
pub trait Clock: Send + Sync {
    /// The current UTC.
    fn now(&self) -> UtcTime;
    /// Wait `seconds` of this clock's time.
    fn sleep(&self, seconds: f64);
}

/// The computer's clock (POSIX time, which has no leap seconds: the quasi-JD day is the UTC
/// day, as SOFA's convention wants; inside a leap second it repeats).
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> UtcTime {
        let t = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or(Duration::ZERO).as_secs_f64();
        let days = (t / 86400.0).floor();
        UtcTime::from_jd(2440587.5 + days, (t - days * 86400.0) / 86400.0)
    }

    fn sleep(&self, seconds: f64) {
        if seconds > 0.0 && seconds.is_finite() {
            std::thread::sleep(Duration::from_secs_f64(seconds));
        }
    }
}

/// Simulated time: starts at any instant, past or future. With `speed = None` a `sleep`
/// advances the time at once (as fast as the work allows); with `Some(k)` it also waits
/// 1/k of the time for real (k = 1: real time).
#[derive(Debug)]
pub struct SimulatedClock {
    start: UtcTime,
    speed: Option<f64>,
    state: Mutex<(f64, Instant)>,
}

impl SimulatedClock {
    /// A clock starting at `start`.
    pub fn new(start: UtcTime, speed: Option<f64>) -> Result<Self, AstrometryError> {
        if let Some(k) = speed {
            if !(k.is_finite() && k > 0.0) {
                return Err(AstrometryError::OutOfRange {
                    name: "clock speed",
                    value: k,
                    expected: "a positive multiple of real time",
                });
            }
        }
        start.tt()?;
        Ok(SimulatedClock { start, speed, state: Mutex::new((0.0, Instant::now())) })
    }

    /// Simulated seconds since the start.
    pub fn elapsed_s(&self) -> f64 {
        let s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        match self.speed {
            None => s.0,
            Some(k) => s.0 + s.1.elapsed().as_secs_f64() * k,
        }
    }

    /// Jump forward (never backward) by `seconds` without waiting.
    pub fn advance(&self, seconds: f64) {
        if seconds > 0.0 && seconds.is_finite() {
            let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
            s.0 += seconds;
        }
    }
}

impl Clock for SimulatedClock {
    fn now(&self) -> UtcTime {
        // plus_seconds fails only outside SOFA's calendar, which `new` has ruled out for the start.
        self.start.plus_seconds(self.elapsed_s()).unwrap_or(self.start)
    }

    fn sleep(&self, seconds: f64) {
        if !(seconds > 0.0 && seconds.is_finite()) {
            return;
        }
        match self.speed {
            None => self.advance(seconds),
            Some(k) => std::thread::sleep(Duration::from_secs_f64(seconds / k)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulated_time_runs_as_fast_as_asked() {
        let c = SimulatedClock::new(UtcTime::parse_iso("2031-02-03T04:05:06Z").unwrap(), None).unwrap();
        let t0 = Instant::now();
        c.sleep(3600.0);
        assert!(t0.elapsed() < Duration::from_millis(50), "no real waiting");
        assert_eq!(c.now().to_iso(), "2031-02-03T05:05:06.000Z");
        // Scaled: 1000 times real time, 2 simulated seconds take 2 ms.
        let c = SimulatedClock::new(UtcTime::parse_iso("2020-01-01T00:00:00Z").unwrap(), Some(1000.0)).unwrap();
        c.sleep(2.0);
        assert!(c.elapsed_s() >= 2.0);
        assert!(SimulatedClock::new(UtcTime::parse_iso("2020-01-01T00:00:00Z").unwrap(), Some(0.0)).is_err());
    }

    #[test]
    fn system_clock_is_utc_now() {
        let now = SystemClock.now();
        let jd = now.jd().0 + now.jd().1;
        // Between 2020 and 2100.
        assert!(jd > 2458849.5 && jd < 2488069.5, "{jd}");
    }
}

/// A device failure or a refused command, naming the device and the reason.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceError {
    /// Which device.
    pub device: &'static str,
    /// Why.
    pub reason: String,
}

impl std::fmt::Display for DeviceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.device, self.reason)
    }
}

impl std::error::Error for DeviceError {}

/// What the TCS reports about where it points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TcsState {
    /// The instant of the report.
    pub utc: UtcTime,
    /// The demanded field (FLDRA, FLDDEC, sky PA).
    pub field: Pointing,
    /// Sum of the tangent-plane offsets applied since the slew (arcsec, East and North).
    pub offset_arcsec: (f64, f64),
    /// Sum of the rotator offsets applied since the slew (deg).
    pub rotator_offset_deg: f64,
    /// Observed zenith distance and azimuth (N = 0, E = 90) of the field centre (deg).
    pub zd_deg: f64,
    /// See `zd_deg`.
    pub az_deg: f64,
    /// Parallactic angle of the field centre (deg).
    pub parallactic_deg: f64,
    /// Rotator mechanical angle (deg): sky PA minus parallactic angle, plus offsets.
    pub rotator_deg: f64,
    /// Whether the guide loop is closed.
    pub guiding: bool,
    /// Telescope focus (mm).
    pub focus_mm: f64,
}

/// A guide correction: the measured error of the pointing, which the TCS removes through its
/// control loop (at the WHT: integrated with a gain of 0.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuideCorrection {
    /// Error towards East in the tangent plane (arcsec): where the pointing is, East of where
    /// it should be. The TCS moves the telescope against it (West for a positive value), by
    /// its own gain.
    pub dx_arcsec: f64,
    /// Error towards North (arcsec).
    pub dy_arcsec: f64,
    /// Rotation error (deg, counter-clockwise on the sky).
    pub drot_deg: f64,
}

/// The telescope control system, as the AG sees it. Real and simulated TCSs implement it alike.
pub trait Tcs: Send {
    /// The TCS's time.
    fn time(&self) -> UtcTime;
    /// Where it points now.
    fn state(&self) -> Result<TcsState, DeviceError>;
    /// Current weather (temperature, pressure, humidity; the wavelength is the AG's).
    fn weather(&self) -> Weather;
    /// Earth orientation parameters in use.
    fn earth_orientation(&self) -> EarthOrientation;
    /// Slew to a field (clears offsets).
    fn slew(&mut self, field: Pointing) -> Result<(), DeviceError>;
    /// Move to new field coordinates close by (a dither: FLDRA, FLDDEC and sky PA change; the
    /// telescope keeps its tracking, errors and offsets, unlike a slew).
    fn move_field(&mut self, field: Pointing) -> Result<(), DeviceError>;
    /// Offset the pointing in the tangent plane (arcsec, East and North).
    fn offset(&mut self, dx_arcsec: f64, dy_arcsec: f64) -> Result<(), DeviceError>;
    /// Offset the rotator (deg).
    fn rotator_offset(&mut self, ddeg: f64) -> Result<(), DeviceError>;
    /// Close or open the guide loop.
    fn set_guiding(&mut self, on: bool) -> Result<(), DeviceError>;
    /// Send a guide correction (refused unless guiding).
    fn guide(&mut self, correction: GuideCorrection) -> Result<(), DeviceError>;
    /// Move the telescope focus to `mm` (absolute, the TCS's focus scale).
    fn set_focus(&mut self, mm: f64) -> Result<(), DeviceError>;
    /// Move the pointing at a constant rate in the tangent plane (arcsec/s East and North) on top
    /// of sidereal tracking: non-sidereal targets, and streaks for the fibre calibration. Zero
    /// rates stop it; the distance moved so far is kept as an offset.
    fn set_offset_rate(&mut self, dx_arcsec_per_s: f64, dy_arcsec_per_s: f64) -> Result<(), DeviceError>;
    /// Wind speed from the weather station (m/s), if the TCS reports one.
    fn wind_m_s(&self) -> Option<f64> {
        None
    }
    /// The keywords the TCS contributes to the AG frame headers (FLDRA, FLDDEC, SKYPA, ROTANGLE,
    /// DUT1, XPOLE, YPOLE, AMBTEMP, PRESSURE, HUMIDITY, WAVELEN, ZD, AZ, PARANG, TELFOCUS, and
    /// WINDSPD when the wind is known).
    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError> {
        let s = self.state()?;
        let w = self.weather();
        let e = self.earth_orientation();
        let n = |k: &str, v: f64, c: &str| (k.to_string(), CardValue::Real(v), c.to_string());
        let mut cards = vec![
            n("FLDRA", s.field.ra_deg, "field centre RA (ICRS, deg)"),
            n("FLDDEC", s.field.dec_deg, "field centre Dec (ICRS, deg)"),
            n("SKYPA", s.field.sky_pa_deg, "sky position angle (deg)"),
            n("ROTANGLE", s.rotator_deg, "rotator mechanical angle (deg)"),
            n("DUT1", e.dut1_s, "UT1-UTC (s)"),
            n("XPOLE", e.xp_rad * ag_astrometry::ARCSEC_PER_RAD, "polar motion x (arcsec)"),
            n("YPOLE", e.yp_rad * ag_astrometry::ARCSEC_PER_RAD, "polar motion y (arcsec)"),
            n("AMBTEMP", w.temperature_c, "ambient temperature (C)"),
            n("PRESSURE", w.pressure_hpa, "air pressure (hPa)"),
            n("HUMIDITY", w.relative_humidity, "relative humidity (0-1)"),
            n("WAVELEN", w.wavelength_um, "effective wavelength (um)"),
            n("ZD", s.zd_deg, "zenith distance of the field centre (deg)"),
            n("AZ", s.az_deg, "azimuth N=0 E=90 (deg)"),
            n("PARANG", s.parallactic_deg, "parallactic angle (deg)"),
            n("TELFOCUS", s.focus_mm, "telescope focus (mm)"),
        ];
        if let Some(v) = self.wind_m_s().filter(|v| v.is_finite()) {
            cards.push(n("WINDSPD", v, "wind speed (m/s)"));
        }
        Ok(cards)
    }
}

/// A header value as a device reports it (mirrors the FITS value types without tying the device
/// traits to a FITS library).
#[derive(Debug, Clone, PartialEq)]
pub enum CardValue {
    /// A real number.
    Real(f64),
    /// An integer.
    Int(i64),
    /// A string.
    Text(String),
    /// A logical.
    Bool(bool),
}

/// A region of the detector to read out (0-based, x along the rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// First column.
    pub x0: usize,
    /// First row.
    pub y0: usize,
    /// Columns.
    pub nx: usize,
    /// Rows.
    pub ny: usize,
}

/// What to expose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExposeRequest {
    /// Exposure time (s).
    pub exposure_s: f64,
    /// A window, or the full frame.
    pub window: Option<Window>,
}

/// A frame as the camera returns it: pixels (ADU, row-major, `data[y * nx + x]`) and the header
/// cards it carries (the camera's own, DATE-OBS, EXPTIME, AGMODE, ..., plus the TCS's).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Columns.
    pub nx: usize,
    /// Rows.
    pub ny: usize,
    /// Pixels (ADU).
    pub data: Vec<f32>,
    /// Header cards (key, value, comment), in order.
    pub header: Vec<(String, CardValue, String)>,
}

impl Frame {
    /// A header value by key.
    pub fn card(&self, key: &str) -> Option<&CardValue> {
        self.header.iter().find(|c| c.0 == key).map(|c| &c.1)
    }
}

/// Which of the two MOS field plates the AG looks at (WEAVE has two plates, A and B; the
/// guide slide selects the one in the focal plane).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plate {
    /// Plate A.
    A,
    /// Plate B.
    B,
}

/// The AG camera, as the AG sees it.
pub trait Camera: Send {
    /// Expose (blocking, in the clock's time) and read out.
    fn expose(&mut self, request: &ExposeRequest) -> Result<Frame, DeviceError>;
    /// Switch the calibration lamp (MOS fibre flats).
    fn set_lamp(&mut self, on: bool) -> Result<(), DeviceError>;
    /// Select the MOS plate (guide slide). LIFU cameras refuse.
    fn select_plate(&mut self, plate: Plate) -> Result<(), DeviceError>;
    /// Move the AG relay's internal focus actuator (mm, absolute). Cameras without one refuse.
    fn set_internal_focus(&mut self, mm: f64) -> Result<(), DeviceError> {
        let _ = mm;
        Err(DeviceError { device: "camera", reason: "this camera has no internal focus mechanism".into() })
    }
}
