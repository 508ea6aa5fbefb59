//! The observing context: where (site), when (UTC plus Earth orientation), and through what air
//! (weather and effective wavelength). Always passed explicitly; nothing here is global.

use crate::error::AstrometryError;
use crate::time::UtcTime;
use crate::RAD_PER_DEG;

/// A terrestrial observatory on the WGS84 ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Site {
    /// Longitude, east positive (radians).
    pub longitude_rad: f64,
    /// Geodetic latitude (radians).
    pub latitude_rad: f64,
    /// Height above the ellipsoid (m).
    pub height_m: f64,
}

impl Site {
    /// From degrees east, degrees north and metres.
    pub fn from_degrees(longitude_deg: f64, latitude_deg: f64, height_m: f64) -> Self {
        Site { longitude_rad: longitude_deg * RAD_PER_DEG, latitude_rad: latitude_deg * RAD_PER_DEG, height_m }
    }

    /// The William Herschel Telescope: -17.881861 deg E, +28.760639 deg N, 2344 m.
    pub fn wht() -> Self {
        Site::from_degrees(-17.881861, 28.760639, 2344.0)
    }

    /// Refuse non-finite or impossible coordinates.
    pub fn validate(&self) -> Result<(), AstrometryError> {
        check("site longitude (rad)", self.longitude_rad, -std::f64::consts::TAU, std::f64::consts::TAU, "-2pi..2pi")?;
        check(
            "site latitude (rad)",
            self.latitude_rad,
            -std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            "-pi/2..pi/2",
        )?;
        check("site height (m)", self.height_m, -1000.0, 10000.0, "-1000..10000 m")
    }
}

/// Earth orientation parameters from IERS bulletins.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EarthOrientation {
    /// UT1 - UTC (s).
    pub dut1_s: f64,
    /// Polar motion x (radians).
    pub xp_rad: f64,
    /// Polar motion y (radians).
    pub yp_rad: f64,
}

impl EarthOrientation {
    /// From seconds and arcseconds, as bulletins give them.
    pub fn from_arcsec(dut1_s: f64, xp_arcsec: f64, yp_arcsec: f64) -> Self {
        EarthOrientation {
            dut1_s,
            xp_rad: xp_arcsec / crate::ARCSEC_PER_RAD,
            yp_rad: yp_arcsec / crate::ARCSEC_PER_RAD,
        }
    }

    /// Refuse non-finite or implausible values.
    pub fn validate(&self) -> Result<(), AstrometryError> {
        check("UT1-UTC (s)", self.dut1_s, -1.0, 1.0, "-1..1 s")?;
        let lim = 2.0 / crate::ARCSEC_PER_RAD;
        check("polar motion x (rad)", self.xp_rad, -lim, lim, "within 2 arcsec")?;
        check("polar motion y (rad)", self.yp_rad, -lim, lim, "within 2 arcsec")
    }
}

/// Ambient conditions at the telescope, and the effective wavelength of the AG passband.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weather {
    /// Ambient temperature (deg C).
    pub temperature_c: f64,
    /// Pressure at the telescope (hPa); 0 switches refraction off.
    pub pressure_hpa: f64,
    /// Relative humidity (0-1).
    pub relative_humidity: f64,
    /// Effective wavelength (micrometres).
    pub wavelength_um: f64,
}

impl Weather {
    /// WHT mean conditions quoted in the paper's Appendix A: 5.8 C, 770.6 hPa, 36.7 %.
    pub fn wht_mean(wavelength_um: f64) -> Self {
        Weather { temperature_c: 5.8, pressure_hpa: 770.6, relative_humidity: 0.367, wavelength_um }
    }

    /// Refuse non-finite or impossible values (SOFA would silently clamp some of them).
    pub fn validate(&self) -> Result<(), AstrometryError> {
        check("temperature (C)", self.temperature_c, -150.0, 200.0, "-150..200 C")?;
        check("pressure (hPa)", self.pressure_hpa, 0.0, 1200.0, "0..1200 hPa")?;
        check("relative humidity", self.relative_humidity, 0.0, 1.0, "0..1")?;
        check("wavelength (um)", self.wavelength_um, 0.1, 1.0e6, "0.1 um and above")
    }
}

/// Everything star-independent that the chain needs, for one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservingConditions {
    /// The instant (for an exposure: its middle).
    pub utc: UtcTime,
    /// The observatory.
    pub site: Site,
    /// Earth orientation.
    pub eop: EarthOrientation,
    /// Weather and wavelength.
    pub weather: Weather,
}

impl ObservingConditions {
    /// Validate every part.
    pub fn validate(&self) -> Result<(), AstrometryError> {
        self.site.validate()?;
        self.eop.validate()?;
        self.weather.validate()
    }
}

pub(crate) fn check(
    name: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    expected: &'static str,
) -> Result<(), AstrometryError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(AstrometryError::OutOfRange { name, value, expected })
    }
}
