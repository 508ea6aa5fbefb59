//! The simulation environment (issue 5): so far the simulated TCS ([`tcs::SimTcs`]) and its
//! tracking ([`tracking::Tracker`]).
//!
//! The simulator uses the astrometry (and later the catalogue) but never the imaging, matching
//! or guiding crates, so that it stays an independent oracle for them.
#![deny(missing_docs)]

pub mod camera;
pub mod tcs;
pub mod tracking;
