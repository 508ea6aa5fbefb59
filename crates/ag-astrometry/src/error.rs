//! Errors of the astrometric chain. Each variant names the quantity at fault and its value.

use thiserror::Error;

/// What can go wrong when setting up or running the chain.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum AstrometryError {
    /// A UTC timestamp that cannot be parsed or is not a valid calendar date and time.
    #[error("invalid UTC time {text:?}: {reason}")]
    InvalidTime {
        /// The text or numbers as given.
        text: String,
        /// Why it was refused.
        reason: String,
    },
    /// A physical parameter that is not finite or outside its valid range.
    #[error("{name} = {value} is out of range ({expected})")]
    OutOfRange {
        /// The parameter's name, with its unit.
        name: &'static str,
        /// The value given.
        value: f64,
        /// The accepted range, in words.
        expected: &'static str,
    },
    /// The rigorous space-motion propagation failed (SOFA status given).
    #[error(
        "space-motion propagation failed for the star at RA {ra_deg} deg, Dec {dec_deg} deg (SOFA status {status})"
    )]
    Propagation {
        /// Catalogue RA of the star.
        ra_deg: f64,
        /// Catalogue Dec of the star.
        dec_deg: f64,
        /// Status returned by `pmsafe`.
        status: i32,
    },
    /// The field centre is below the horizon, so no observed place exists.
    #[error("field centre is below the horizon (zenith distance {zd_deg:.3} deg)")]
    BelowHorizon {
        /// Zenith distance of the field centre.
        zd_deg: f64,
    },
    /// The instrument profile could not be read or is inconsistent.
    #[error("instrument profile: {0}")]
    Profile(String),
}
