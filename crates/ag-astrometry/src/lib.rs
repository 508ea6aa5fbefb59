//! Sky to detector and back: the astrometric chain of the WEAVE acquisition and guiding system.
//!
//! This crate predicts where a catalogue star appears on an AG detector, and where on the sky a
//! measured pixel points, following Appendix B of Gafton et al. (the WEAVE AG paper). It reads no
//! pixels and does no I/O beyond parsing the instrument profile it is handed.
//!
//! # Brief overview
//! The chain, one type per step, each with its inverse:
//!
//! | step | type | paper / SLALIB | here |
//! |------|------|----------------|------|
//! | mean ICRS + space motion | [`CatalogueStar`] -> [`PreparedStar`] | catalogue | [`PreparedStar::propagate`] (rigorous, `pmsafe`) |
//! | geocentric apparent | [`Apparent`] | `slaMAP` | [`SkyFrame::apparent`] |
//! | observed (refracted) | [`Observed`] | `slaAOP` | [`SkyFrame::observed`] |
//! | standard coordinates xi, eta | [`Standard`] | `slaDS2TP` | [`TangentPlane::standard`] |
//! | focal plane (distortion) | [`FocalPlaneXY`] | `x = f F(rho) xi` | [`Optics::focal_plane`] |
//! | plate | [`PlateXY`] | rotation `r0 + PA`, offset `x0, y0` | [`PlateTransform::plate`] |
//! | detector | [`PixelXY`] | `px = s (plate - Delta)` | [`LifuDetector`], [`FibreMapping`] |
//!
//! The per-frame work that depends only on time, site and weather (the analogue of `eraApco13`)
//! lives in [`SkyFrame`]; [`FrameAstrometry`] adds the pointing (FLDRA, FLDDEC, sky PA) and the
//! instrument geometry, and offers a fused fast path from a prepared star to plate coordinates
//! that is tested against the step-by-step composition.
//!
//! Differential refraction is not computed separately: the observed place of every star and of
//! the field centre includes refraction, and the tangent plane is centred on the *observed* field
//! centre, so the standard coordinates carry only the differential part (paper, Appendix A).
//!
//! # Example
//! (compiled and run by the test command as `tests/doc_example.rs`; the test command skips the
//! doc-test pass, which cost a second build of the workspace)
//! ```ignore
//! use ag_astrometry::*;
//! let profile = InstrumentProfile::weave();
//! let conditions = ObservingConditions {
//!     utc: UtcTime::parse_iso("2025-07-07T23:30:00Z").unwrap(),
//!     site: profile.site(),
//!     eop: EarthOrientation::default(),
//!     weather: Weather { temperature_c: 5.8, pressure_hpa: 770.6, relative_humidity: 0.367, wavelength_um: 0.65 },
//! };
//! let pointing = Pointing { ra_deg: 280.0, dec_deg: 30.0, sky_pa_deg: 0.0 };
//! let frame = FrameAstrometry::new(&conditions, &pointing, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
//! let star = CatalogueStar::fixed(280.0, 29.0 - 74.0 / 56.7 * 1000.0 / 3600.0 + 1.0);
//! let prepared = PreparedStar::propagate(&star, frame.sky().tt()).unwrap();
//! let plate = frame.plate(&prepared).unwrap();
//! let pixel = profile.lifu.detector.pixel(plate);
//! assert!(pixel.x.is_finite() && pixel.y.is_finite());
//! ```
#![deny(missing_docs)]

mod detector;
mod error;
mod frame;
mod linalg;
mod observer;
mod of_date;
mod optics;
mod profile;
pub mod refraction;
mod sky;
mod star;
mod tangent;
mod time;

pub use detector::{FibreMapping, LifuDetector, PixelXY};
pub use error::AstrometryError;
pub use frame::{FrameAstrometry, Pointing};
pub use observer::{EarthOrientation, ObservingConditions, Site, Weather};
pub use of_date::{equinox_of_date_to_icrs, icrs_to_equinox_of_date};
pub use optics::{FocalPlaneXY, Optics, PlateGeometry, PlateTransform, PlateXY};
pub use profile::{InstrumentProfile, LifuProfile, MosFibreDefault, MosProfile, OpticsProfile, WEAVE_PROFILE_TOML};
pub use sky::{Apparent, EphemerisCache, Observed, SkyFrame, SlowTerms};
pub use star::{CatalogueStar, PreparedStar};
pub use tangent::{Standard, TangentPlane};
pub use time::{TtEpoch, UtcTime};

/// Arcseconds per radian.
pub const ARCSEC_PER_RAD: f64 = 180.0 * 3600.0 / std::f64::consts::PI;
/// Radians per degree.
pub const RAD_PER_DEG: f64 = std::f64::consts::PI / 180.0;
/// Radians per milliarcsecond.
pub const RAD_PER_MAS: f64 = 1.0 / (ARCSEC_PER_RAD * 1000.0);
