//! Catalogue sources: where the AG's reference stars come from.
//!
//! # Brief overview
//! - [`CatalogueSource`]: a cone search returning [`GaiaStar`]s (Gaia DR3 astrometry and G
//!   magnitude); the AG does not care which source answers.
//! - [`GaiaCsv`]: CSV files as the Gaia archive writes them (`source_id, ra, dec, pmra, pmdec,
//!   parallax, radial_velocity, phot_g_mean_mag, ref_epoch`; empty fields allowed: no proper
//!   motion, parallax or radial velocity means zero, i.e. distant and unknown).
//! - [`TapClient`]: an ADQL cone query to a TAP service (the Gaia archive by default), asking
//!   for CSV, parsed by the same reader.
//! - [`Hips2Fits`]: sky cut-outs (FITS) from the CDS hips2fits service, for finding charts.
//!
//! This crate knows nothing of pixels, matching or devices.
#![deny(missing_docs)]

mod csvfile;
mod hips;
mod tap;

pub use csvfile::{write_gaia_csv, GaiaCsv};
pub use hips::{Cutout, Hips2Fits, HIPS2FITS};
pub use tap::TapClient;

use ag_astrometry::CatalogueStar;
use thiserror::Error;

/// A catalogue star: Gaia DR3 astrometric parameters and G magnitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaiaStar {
    /// Gaia source identifier.
    pub source_id: i64,
    /// Astrometric parameters (ICRS at `ref_epoch`).
    pub star: CatalogueStar,
    /// G-band mean magnitude (NaN if the catalogue had none).
    pub g_mag: f64,
}

/// Catalogue problems, each naming what is wrong.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum CatalogError {
    /// A file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A malformed value.
    #[error("{origin} line {line}, column {column}: {reason}")]
    Parse {
        /// File name or service.
        origin: String,
        /// 1-based line number.
        line: u64,
        /// Column name.
        column: String,
        /// What is wrong.
        reason: String,
    },
    /// A required column is absent.
    #[error("{origin}: no column {column:?} in the header")]
    MissingColumn {
        /// File name or service.
        origin: String,
        /// The column.
        column: String,
    },
    /// The service answered with an error.
    #[error("{url}: HTTP {status}: {body}")]
    Http {
        /// The request URL.
        url: String,
        /// HTTP status.
        status: u16,
        /// The start of the answer.
        body: String,
    },
    /// The service could not be reached or did not answer in time.
    #[error("{url}: {reason}")]
    Network {
        /// The request URL.
        url: String,
        /// Why.
        reason: String,
    },
    /// A query parameter out of range.
    #[error("cone search: {0}")]
    BadQuery(String),
}

/// A source of catalogue stars.
pub trait CatalogueSource {
    /// A short name for logs (file name, service URL).
    fn name(&self) -> String;

    /// Stars within `radius_deg` of (`ra_deg`, `dec_deg`), brighter than `g_max` if given.
    fn cone(
        &self,
        ra_deg: f64,
        dec_deg: f64,
        radius_deg: f64,
        g_max: Option<f64>,
    ) -> Result<Vec<GaiaStar>, CatalogError>;
}

/// Validate cone parameters (shared by every source).
pub(crate) fn check_cone(ra_deg: f64, dec_deg: f64, radius_deg: f64, g_max: Option<f64>) -> Result<(), CatalogError> {
    if !(ra_deg.is_finite() && (-360.0..=720.0).contains(&ra_deg)) {
        return Err(CatalogError::BadQuery(format!("RA {ra_deg} deg is not a valid right ascension")));
    }
    if !(dec_deg.is_finite() && (-90.0..=90.0).contains(&dec_deg)) {
        return Err(CatalogError::BadQuery(format!("Dec {dec_deg} deg is not in -90..90")));
    }
    if !(radius_deg.is_finite() && radius_deg > 0.0 && radius_deg <= 10.0) {
        return Err(CatalogError::BadQuery(format!("radius {radius_deg} deg is not in (0, 10]")));
    }
    if let Some(g) = g_max {
        if !g.is_finite() {
            return Err(CatalogError::BadQuery(format!("magnitude limit {g} is not finite")));
        }
    }
    Ok(())
}

/// Angular separation (degrees) between two directions given in degrees (haversine, stable at
/// small separations).
pub fn separation_deg(ra1: f64, dec1: f64, ra2: f64, dec2: f64) -> f64 {
    let (d1, d2) = (dec1.to_radians(), dec2.to_radians());
    let dd = (d2 - d1) / 2.0;
    let da = (ra2 - ra1).to_radians() / 2.0;
    let h = dd.sin().powi(2) + d1.cos() * d2.cos() * da.sin().powi(2);
    (2.0 * h.sqrt().min(1.0).asin()).to_degrees()
}
