//! One frame's astrometry: the sky frame, the pointing (FLDRA, FLDDEC, sky PA) and the plate
//! geometry, with a fused fast path from prepared star to plate coordinates.
//!
//! The field centre FLDRA/FLDDEC (ICRS, no space motion) is carried through the same chain as
//! every star, and its *observed* place is the tangent point. Dithers and refraction changes
//! therefore need nothing but a new [`FrameAstrometry`] for the new field coordinates or time.

use crate::error::AstrometryError;
use crate::observer::ObservingConditions;
use crate::optics::{FocalPlaneXY, Optics, PlateGeometry, PlateTransform, PlateXY};
use crate::sky::{Observed, SkyFrame};
use crate::star::PreparedStar;
use crate::tangent::{Standard, TangentPlane};
use crate::RAD_PER_DEG;

/// Where the telescope is told to point: the field coordinates and the sky position angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pointing {
    /// FLDRA, ICRS (degrees).
    pub ra_deg: f64,
    /// FLDDEC, ICRS (degrees).
    pub dec_deg: f64,
    /// Sky position angle (degrees).
    pub sky_pa_deg: f64,
}

impl Pointing {
    /// This pointing moved by (`dx_arcsec`, `dy_arcsec`) East and North in its tangent plane
    /// (gnomonic de-projection), the sky PA unchanged: a dither, a telescope offset, image motion.
    pub fn offset_by(&self, dx_arcsec: f64, dy_arcsec: f64) -> Pointing {
        let (xi, eta) = (dx_arcsec / crate::ARCSEC_PER_RAD, dy_arcsec / crate::ARCSEC_PER_RAD);
        let (a0, d0) = (self.ra_deg.to_radians(), self.dec_deg.to_radians());
        let den = d0.cos() - eta * d0.sin();
        let ra = a0 + xi.atan2(den);
        let dec = (d0.sin() + eta * d0.cos()).atan2((xi * xi + den * den).sqrt());
        Pointing { ra_deg: ra.to_degrees().rem_euclid(360.0), dec_deg: dec.to_degrees(), sky_pa_deg: self.sky_pa_deg }
    }

    fn validate(&self) -> Result<(), AstrometryError> {
        crate::observer::check("field RA (deg)", self.ra_deg, -360.0, 720.0, "-360..720 deg")?;
        crate::observer::check("field Dec (deg)", self.dec_deg, -90.0, 90.0, "-90..90 deg")?;
        crate::observer::check("sky PA (deg)", self.sky_pa_deg, -720.0, 720.0, "-720..720 deg")
    }
}

/// Everything needed to map stars to plate coordinates (and back) for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameAstrometry {
    sky: SkyFrame,
    centre: Observed,
    tangent: TangentPlane,
    optics: Optics,
    plate: PlateTransform,
}

impl FrameAstrometry {
    /// Per-frame set-up from the observing conditions, the pointing and the plate geometry.
    /// The sky frame comes from [`SkyFrame::cached`] (interpolated slow terms: a frame every
    /// few seconds costs microseconds, not the 50 us of a fresh ephemeris).
    pub fn new(
        conditions: &ObservingConditions,
        pointing: &Pointing,
        geometry: &PlateGeometry,
    ) -> Result<Self, AstrometryError> {
        Self::with_sky(SkyFrame::cached(conditions)?, pointing, geometry)
    }

    /// Reuse an existing [`SkyFrame`] (same instant and weather) for another pointing.
    pub fn with_sky(sky: SkyFrame, pointing: &Pointing, geometry: &PlateGeometry) -> Result<Self, AstrometryError> {
        pointing.validate()?;
        let field = PreparedStar::fixed(pointing.ra_deg * RAD_PER_DEG, pointing.dec_deg * RAD_PER_DEG, sky.tt());
        let centre = sky.observed(&sky.apparent(&field));
        let zd = centre.zenith_distance_rad();
        // Refraction is meaningless below 3 degrees of elevation; no telescope observes there.
        if zd > 87.0 * RAD_PER_DEG {
            return Err(AstrometryError::BelowHorizon { zd_deg: zd / RAD_PER_DEG });
        }
        let tangent = TangentPlane::new(&sky, &centre).ok_or(AstrometryError::OutOfRange {
            name: "field Dec (deg)",
            value: pointing.dec_deg,
            expected: "not exactly at the observed pole",
        })?;
        Ok(FrameAstrometry {
            sky,
            centre,
            tangent,
            optics: geometry.optics,
            plate: geometry.transform(pointing.sky_pa_deg * RAD_PER_DEG),
        })
    }

    /// The sky frame (time, site, weather part).
    pub fn sky(&self) -> &SkyFrame {
        &self.sky
    }

    /// The observed place of the field centre (the tangent point).
    pub fn centre(&self) -> &Observed {
        &self.centre
    }

    /// The tangent plane.
    pub fn tangent_plane(&self) -> &TangentPlane {
        &self.tangent
    }

    /// The optics (focal length, distortion).
    pub fn optics(&self) -> &Optics {
        &self.optics
    }

    /// The focal-plane-to-plate transform for this frame's sky PA.
    pub fn plate_transform(&self) -> &PlateTransform {
        &self.plate
    }

    /// Standard coordinates of a star (fused path). `None` if 90 degrees or more from the centre.
    #[inline]
    pub fn standard(&self, star: &PreparedStar) -> Option<Standard> {
        self.tangent.standard_of_vector(&self.sky.observed_vector(star))
    }

    /// Plate coordinates of a star: the whole chain, fused (the hot path).
    #[inline]
    pub fn plate(&self, star: &PreparedStar) -> Option<PlateXY> {
        let s = self.standard(star)?;
        Some(self.plate.plate(&self.optics.focal_plane(&s)))
    }

    /// The same, step by step through the public types (reference for the fused path).
    pub fn plate_stepwise(&self, star: &PreparedStar) -> Option<PlateXY> {
        let apparent = self.sky.apparent(star);
        let observed = self.sky.observed(&apparent);
        let standard = self.tangent.standard(&observed)?;
        let fp: FocalPlaneXY = self.optics.focal_plane(&standard);
        Some(self.plate.plate(&fp))
    }

    /// Plate coordinates of a point given by its standard coordinates.
    pub fn plate_of_standard(&self, s: &Standard) -> PlateXY {
        self.plate.plate(&self.optics.focal_plane(s))
    }

    /// Standard coordinates of a plate position.
    pub fn standard_of_plate(&self, p: &PlateXY) -> Standard {
        self.optics.standard(&self.plate.focal_plane(p))
    }

    /// The ICRS position (RA 0..2pi, Dec; radians) that lands on plate position `p`, for a source
    /// without space motion or parallax.
    pub fn icrs_of_plate(&self, p: &PlateXY) -> (f64, f64) {
        let observed = self.tangent.observed(&self.standard_of_plate(p));
        let apparent = self.sky.apparent_from_observed(&observed);
        self.sky.icrs_from_apparent(&apparent)
    }
}
