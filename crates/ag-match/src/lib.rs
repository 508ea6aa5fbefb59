//! Measured <-> expected: which detected star is which catalogue star, and the rigid transform
//! between them (paper, sections 2.2.2-2.2.4 and Appendix C).
//!
//! # Brief overview
//! - [`rigid`]: the linearised, iterated rigid solver with per-axis weights, covariance, optional
//!   sigma clipping and a rotation-conditioning measure; a similarity variant for diagnostics.
//! - [`hash`]: the paper's four-star asterism hash (`h = (xC, yC, xD, yD)`, A at (0,0), B at (1,1)),
//!   reference hashes precomputed into a sorted index in hash space; the blind matcher.
//! - [`vote`]: the prior-driven matcher beyond the paper: the guider knows its scale and roughly
//!   its pointing and rotation, so rotation hypotheses times translation votes find the match from
//!   as few as two stars, with an ambiguity test that refuses to guess.
//! - [`Matcher`]: `auto` = prior voting, then hashes, then a wider prior; every candidate is
//!   confirmed on all stars and judged by a false-alarm probability, not by a bare count.
//!
//! All coordinates are in one consistent linear unit (mm or arcsec) chosen by the caller. The
//! transform maps reference onto measured: `measured = R(rotation) reference + (tx, ty)`, rotation
//! counter-clockwise about the coordinate origin.
//!
//! This crate knows nothing of the sky, pixels or devices.
#![deny(missing_docs)]

pub mod hash;
mod index;
mod matcher;
pub mod rigid;
mod significance;
pub mod vote;

pub use matcher::{MatchConfig, MatchMethod, MatchResult, MatchStatus, Matcher, Point};
pub use rigid::{fit_rigid, fit_similarity, PointPair, RigidConfig, RigidFit, SimilarityFit};

use thiserror::Error;

/// What can go wrong in the solver or the matchers.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum MatchError {
    /// Too few points for the requested fit.
    #[error("need at least {needed} point(s), got {got}")]
    NotEnoughPoints {
        /// Required.
        needed: usize,
        /// Given.
        got: usize,
    },
    /// A non-finite coordinate or weight.
    #[error("{what} #{index} is not finite")]
    NonFinite {
        /// What was bad.
        what: &'static str,
        /// Its index.
        index: usize,
    },
    /// The normal equations are singular (e.g. all points coincide).
    #[error("the fit is degenerate (points coincide or weights vanish)")]
    Degenerate,
    /// A configuration value out of range.
    #[error("configuration: {0}")]
    Config(String),
}
