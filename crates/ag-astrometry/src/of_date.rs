//! Apparent places referred to the true equator and equinox of date ("JNow"): what INDI mounts
//! and many telescope controllers take and report (`EQUATORIAL_EOD_COORD`). SOFA's ICRS to CIRS
//! (aberration, light deflection, precession-nutation; `atci13`) and the equation of the origins
//! (the CIO-based right ascension minus EO is the equinox-based one).

use crate::{AstrometryError, UtcTime};

/// ICRS (deg, a fixed point: no space motion) to apparent RA and Dec of date (deg) at `utc`.
pub fn icrs_to_equinox_of_date(ra_deg: f64, dec_deg: f64, utc: UtcTime) -> Result<(f64, f64), AstrometryError> {
    let tt = utc.tt()?;
    let (ri, di, eo) =
        sofars::astro::atci13(ra_deg.to_radians(), dec_deg.to_radians(), 0.0, 0.0, 0.0, 0.0, tt.jd1, tt.jd2);
    Ok((sofars::vm::anp(ri - eo).to_degrees(), di.to_degrees()))
}

/// Apparent RA and Dec of date (deg) to ICRS (deg) at `utc`: the inverse of
/// [`icrs_to_equinox_of_date`].
pub fn equinox_of_date_to_icrs(ra_deg: f64, dec_deg: f64, utc: UtcTime) -> Result<(f64, f64), AstrometryError> {
    let tt = utc.tt()?;
    let eo = sofars::pnp::eo06a(tt.jd1, tt.jd2);
    let (rc, dc, _) =
        sofars::astro::atic13(sofars::vm::anp(ra_deg.to_radians() + eo), dec_deg.to_radians(), tt.jd1, tt.jd2);
    Ok((rc.to_degrees(), dc.to_degrees()))
}
