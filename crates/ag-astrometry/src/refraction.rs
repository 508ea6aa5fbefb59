//! Differential refraction across the field, as it comes out of the chain (paper, Appendix A).
//!
//! The AG never computes refraction on its own: the observed places of the stars and of the
//! field centre include it, and the tangent plane is centred on the observed centre, so the
//! standard coordinates hold only the differential part. [`across_field`] measures exactly that:
//! it places stars on the vertical through a field centre at topocentric zenith distance `z`,
//! runs them through the full chain (ICRS to standard coordinates) once with the weather and
//! once without an atmosphere, and reports the difference of their angular offsets from the
//! centre. [`model_refraction_rad`] is the same `A tan z + B tan^3 z` model (with SOFA's
//! Newton-Raphson correction) evaluated directly, for comparison.

use crate::error::AstrometryError;
use crate::frame::{FrameAstrometry, Pointing};
use crate::observer::ObservingConditions;
use crate::optics::{Optics, PlateGeometry};
use crate::sky::{Observed, SkyFrame};
use crate::{ARCSEC_PER_RAD, RAD_PER_DEG};

/// Refraction (radians) of a source at topocentric zenith distance `z_rad` for the refraction
/// constants (A, B), exactly as `iauAtioq` applies it.
pub fn model_refraction_rad(z_rad: f64, refa: f64, refb: f64) -> f64 {
    let r = z_rad.sin().max(1e-6);
    let c = z_rad.cos().max(0.05);
    let tz = r / c;
    let w = refb * tz * tz;
    (refa + w) * tz / (1.0 + (refa + 3.0 * w) / (c * c))
}

/// One point of the differential-refraction profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DifferentialRefraction {
    /// Offset from the field centre along the vertical (degrees, positive towards the horizon).
    pub offset_deg: f64,
    /// Differential refraction from the chain: how much less (positive) the star appears
    /// displaced from the centre than it would without an atmosphere (arcsec).
    pub chain_arcsec: f64,
    /// The same from [`model_refraction_rad`]: R(z + offset) - R(z) (arcsec).
    pub model_arcsec: f64,
}

/// Differential refraction relative to a field centre at topocentric zenith distance `zd_deg`
/// on the southern meridian, for stars offset along the vertical by `offsets_deg`.
pub fn across_field(
    conditions: &ObservingConditions,
    zd_deg: f64,
    offsets_deg: &[f64],
) -> Result<Vec<DifferentialRefraction>, AstrometryError> {
    crate::observer::check("zenith distance (deg)", zd_deg, 0.0, 85.0, "0..85 deg")?;
    let wet = SkyFrame::new(conditions)?;
    let mut vacuum = *conditions;
    vacuum.weather.pressure_hpa = 0.0;
    let dry = SkyFrame::new(&vacuum)?;
    // A place at topocentric zenith distance z on the southern meridian (x points South), as an
    // ICRS direction (in vacuum the observed place is the topocentric one).
    let icrs_at = |z_deg: f64| {
        let z = z_deg * RAD_PER_DEG;
        let topo = Observed { ae: [z.sin(), 0.0, z.cos()] };
        dry.icrs_from_apparent(&dry.apparent_from_observed(&topo))
    };
    let (ra_c, dec_c) = icrs_at(zd_deg);
    let pointing = Pointing { ra_deg: ra_c / RAD_PER_DEG, dec_deg: dec_c / RAD_PER_DEG, sky_pa_deg: 0.0 };
    // Optics do not matter here: only standard coordinates are used.
    let geometry = PlateGeometry {
        optics: Optics { focal_length_mm: 1.0, d2: 0.0, d4: 0.0 },
        r0_rad: 0.0,
        x0_mm: 0.0,
        y0_mm: 0.0,
    };
    let frame_wet = FrameAstrometry::with_sky(wet.clone(), &pointing, &geometry)?;
    let frame_dry = FrameAstrometry::with_sky(dry.clone(), &pointing, &geometry)?;
    let (refa, refb) = wet.refraction_constants();
    let r_centre = model_refraction_rad(zd_deg * RAD_PER_DEG, refa, refb);
    let mut out = Vec::with_capacity(offsets_deg.len());
    for &offset in offsets_deg {
        let (ra, dec) = icrs_at(zd_deg + offset);
        let star = crate::star::PreparedStar::fixed(ra, dec, wet.tt());
        let signed = |f: &FrameAstrometry| -> Result<f64, AstrometryError> {
            let s = f.standard(&star).ok_or(AstrometryError::OutOfRange {
                name: "field offset (deg)",
                value: offset,
                expected: "within 90 deg of the centre",
            })?;
            Ok(offset.signum() * (s.xi * s.xi + s.eta * s.eta).sqrt().atan())
        };
        let chain = (signed(&frame_dry)? - signed(&frame_wet)?) * ARCSEC_PER_RAD;
        let model = (model_refraction_rad((zd_deg + offset) * RAD_PER_DEG, refa, refb) - r_centre) * ARCSEC_PER_RAD;
        out.push(DifferentialRefraction { offset_deg: offset, chain_arcsec: chain, model_arcsec: model });
    }
    Ok(out)
}
