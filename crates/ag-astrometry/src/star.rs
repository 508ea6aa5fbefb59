//! Catalogue stars and their rigorous propagation to the date of observation.
//!
//! A [`CatalogueStar`] holds Gaia DR3 astrometric parameters. [`PreparedStar::propagate`] carries
//! it rigorously (SOFA `pmsafe`: straight-line space motion with light-time, zero parallax and
//! zero radial velocity handled safely) to an epoch near the observation, once per observing
//! block, and stores the BCRS direction and space-motion vector. Per frame only the linear
//! space motion from that epoch to the frame time is applied (SOFA `pmpx`), which is exact for
//! straight-line motion apart from light-time terms that are below a micro-arcsecond over a
//! night.

use crate::error::AstrometryError;
use crate::linalg::{dot, normalize, V3};
use crate::observer::check;
use crate::time::TtEpoch;
use crate::{RAD_PER_DEG, RAD_PER_MAS};

/// Kilometres per second to au per Julian year (SOFA `pmpx`: DAYSEC * DJM / DAU).
const KMS_TO_AU_PER_YEAR: f64 = 86400.0 * 365250.0 / 149597870.7e3;
/// Light time for one au, in Julian years.
const AU_LIGHT_TIME_YEARS: f64 = 149597870.7e3 / 299792458.0 / 86400.0 / 365.25;

/// A star as a catalogue (Gaia DR3) gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CatalogueStar {
    /// ICRS right ascension at `ref_epoch` (degrees).
    pub ra_deg: f64,
    /// ICRS declination at `ref_epoch` (degrees).
    pub dec_deg: f64,
    /// Proper motion in RA, mu_alpha* = mu_alpha cos(dec) (mas/yr), as Gaia gives it.
    pub pmra_masyr: f64,
    /// Proper motion in Dec (mas/yr).
    pub pmdec_masyr: f64,
    /// Parallax (mas); 0 (or negative) means very distant.
    pub parallax_mas: f64,
    /// Radial velocity (km/s, positive receding); 0 means unknown.
    pub rv_kms: f64,
    /// Epoch of the position, as a Julian year (Gaia DR3: 2016.0).
    pub ref_epoch_jyear: f64,
}

impl CatalogueStar {
    /// A fixed point on the sky (no space motion), epoch J2000.0: field centres, sky positions
    /// recovered from pixels.
    pub fn fixed(ra_deg: f64, dec_deg: f64) -> Self {
        CatalogueStar {
            ra_deg,
            dec_deg,
            pmra_masyr: 0.0,
            pmdec_masyr: 0.0,
            parallax_mas: 0.0,
            rv_kms: 0.0,
            ref_epoch_jyear: 2000.0,
        }
    }

    /// Refuse non-finite or impossible parameters, naming the first bad one.
    pub fn validate(&self) -> Result<(), AstrometryError> {
        check("ra (deg)", self.ra_deg, -360.0, 720.0, "-360..720 deg")?;
        check("dec (deg)", self.dec_deg, -90.0, 90.0, "-90..90 deg")?;
        // Barnard's star moves 10.4 arcsec/yr; anything above 20 arcsec/yr is not a star.
        check("pmra (mas/yr)", self.pmra_masyr, -2.0e4, 2.0e4, "|pm| below 20 arcsec/yr")?;
        check("pmdec (mas/yr)", self.pmdec_masyr, -2.0e4, 2.0e4, "|pm| below 20 arcsec/yr")?;
        // Proxima Centauri has 768 mas.
        check("parallax (mas)", self.parallax_mas, -1.0e4, 1.0e4, "below 10 arcsec")?;
        check("radial velocity (km/s)", self.rv_kms, -3.0e4, 3.0e4, "|rv| below 30000 km/s")?;
        check("reference epoch (Julian year)", self.ref_epoch_jyear, 1000.0, 3000.0, "1000..3000")
    }
}

/// A star carried to a reference epoch, ready for cheap per-frame use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreparedStar {
    /// BCRS coordinate direction at `epoch` (unit vector).
    pub(crate) p: V3,
    /// Space motion (radians per Julian year, `pmpx` convention, radial term included).
    pub(crate) pm: V3,
    /// Parallax (radians).
    pub(crate) parallax_rad: f64,
    /// The epoch of `p`.
    pub(crate) epoch: TtEpoch,
}

impl PreparedStar {
    /// Rigorously propagate `star` from its reference epoch to `epoch` (SOFA `pmsafe`).
    pub fn propagate(star: &CatalogueStar, epoch: TtEpoch) -> Result<Self, AstrometryError> {
        star.validate()?;
        let ra = star.ra_deg * RAD_PER_DEG;
        let dec = star.dec_deg * RAD_PER_DEG;
        let cos_dec = dec.cos();
        // Gaia's pmra already includes cos(dec); SOFA wants dRA/dt. At the pole itself the
        // direction of motion is undefined; treat the RA rate as zero there.
        let pmr = if cos_dec.abs() > 1e-12 { star.pmra_masyr * RAD_PER_MAS / cos_dec } else { 0.0 };
        let pmd = star.pmdec_masyr * RAD_PER_MAS;
        let px_arcsec = star.parallax_mas.max(0.0) / 1000.0;
        let moving = star.pmra_masyr != 0.0 || star.pmdec_masyr != 0.0 || star.rv_kms != 0.0;
        let (ra2, dec2, pmr2, pmd2, px2, rv2) = if moving {
            let from = TtEpoch::from_julian_year(star.ref_epoch_jyear);
            match sofars::astro::pmsafe(
                ra,
                dec,
                pmr,
                pmd,
                px_arcsec,
                star.rv_kms,
                from.jd1,
                from.jd2,
                epoch.jd1,
                epoch.jd2,
            ) {
                // Status bit 4 means the light-time iteration did not converge.
                Ok((r, status)) if status & 4 == 0 => (r[0], r[1], r[2], r[3], r[4], r[5]),
                Ok((_, status)) | Err(status) => {
                    return Err(AstrometryError::Propagation { ra_deg: star.ra_deg, dec_deg: star.dec_deg, status })
                }
            }
        } else {
            (ra, dec, 0.0, 0.0, px_arcsec, 0.0)
        };
        Ok(Self::from_parameters(ra2, dec2, pmr2, pmd2, px2, rv2, epoch))
    }

    /// A fixed direction (no space motion, no parallax) at `epoch`.
    pub fn fixed(ra_rad: f64, dec_rad: f64, epoch: TtEpoch) -> Self {
        Self::from_parameters(ra_rad, dec_rad, 0.0, 0.0, 0.0, 0.0, epoch)
    }

    /// From SOFA-convention parameters at `epoch`: RA, Dec (rad), dRA/dt, dDec/dt (rad/yr),
    /// parallax (arcsec), radial velocity (km/s). Mirrors the set-up half of `iauPmpx`.
    fn from_parameters(ra: f64, dec: f64, pmr: f64, pmd: f64, px_arcsec: f64, rv: f64, epoch: TtEpoch) -> Self {
        let (sr, cr) = ra.sin_cos();
        let (sd, cd) = dec.sin_cos();
        let p = [cr * cd, sr * cd, sd];
        let parallax_rad = px_arcsec * crate::RAD_PER_MAS * 1000.0;
        let w = KMS_TO_AU_PER_YEAR * rv * parallax_rad;
        let pdz = pmd * sd;
        let pm = [-pmr * p[1] - pdz * cr + w * p[0], pmr * p[0] - pdz * sr + w * p[1], pmd * cd + w * p[2]];
        PreparedStar { p, pm, parallax_rad, epoch }
    }

    /// The epoch this star was propagated to.
    pub fn epoch(&self) -> TtEpoch {
        self.epoch
    }

    /// ICRS RA (0..2pi) and Dec (radians) at the prepared epoch, seen from the barycentre.
    pub fn ra_dec_rad(&self) -> (f64, f64) {
        let (ra, dec) = crate::linalg::c2s(&self.p);
        (crate::linalg::anp(ra), dec)
    }

    /// Coordinate direction seen from `observer_au` (barycentric, au) at the TT epoch `at`
    /// (SOFA `iauPmpx`, second half: linear space motion with the Roemer delay, and parallax).
    #[inline(always)]
    pub(crate) fn direction(&self, at: &TtEpoch, observer_au: &V3) -> V3 {
        let dt = at.years_since(&self.epoch) + dot(&self.p, observer_au) * AU_LIGHT_TIME_YEARS;
        let q = [
            self.p[0] + dt * self.pm[0] - self.parallax_rad * observer_au[0],
            self.p[1] + dt * self.pm[1] - self.parallax_rad * observer_au[1],
            self.p[2] + dt * self.pm[2] - self.parallax_rad * observer_au[2],
        ];
        normalize(&q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_parameters_are_named() {
        let mut s = CatalogueStar::fixed(10.0, 20.0);
        s.dec_deg = 91.0;
        assert!(PreparedStar::propagate(&s, TtEpoch::from_julian_year(2025.0))
            .unwrap_err()
            .to_string()
            .contains("dec"));
        let mut s = CatalogueStar::fixed(10.0, 20.0);
        s.pmra_masyr = f64::NAN;
        assert!(PreparedStar::propagate(&s, TtEpoch::from_julian_year(2025.0))
            .unwrap_err()
            .to_string()
            .contains("pmra"));
    }

    #[test]
    fn barnards_star_moves_as_published() {
        // Gaia DR3 4472832130942575872 (Barnard's star), epoch 2016.0.
        let s = CatalogueStar {
            ra_deg: 269.44850252543836,
            dec_deg: 4.739420051112412,
            pmra_masyr: -801.551,
            pmdec_masyr: 10362.394,
            parallax_mas: 546.976,
            rv_kms: -110.47,
            ref_epoch_jyear: 2016.0,
        };
        let p = PreparedStar::propagate(&s, TtEpoch::from_julian_year(2026.0)).unwrap();
        let (_, dec) = p.ra_dec_rad();
        // Ten years of 10.36 arcsec/yr north, plus perspective acceleration of about +1.3 mas/yr^2
        // (50 mas over ten years): 103.6 to 103.8 arcsec.
        let moved = (dec / RAD_PER_DEG - s.dec_deg) * 3600.0;
        assert!(moved > 103.6 && moved < 103.8, "{moved}");
    }
}
