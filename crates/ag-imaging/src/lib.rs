//! AG frame -> measured stars, for both modes: FITS I/O, bias and sky, PSF-matched detection,
//! windowed centroids with uncertainties and SNR, Gaussian and Moffat FWHM, flags.
//!
//! # Brief overview
//! - [`fits`]: read and write primary images (BITPIX 8/16/32/-32/-64 with BZERO/BSCALE) and
//!   binary tables, with errors that name the problem; never panics on corrupt input.
//! - [`background`]: bias from the pixels outside the regions of interest; the LIFU sky mesh.
//! - [`detect`]: full-frame detection ([`detect::detect`]) and per-fibre measurement
//!   ([`detect::measure_fibres`]).
//! - [`psf`]: radial-profile Gaussian and Moffat fits.
//!
//! This crate never sees sky coordinates; pixel convention: 0-based, the centre of the first
//! pixel at (0.0, 0.0), x along NAXIS1.
#![deny(missing_docs)]
// `!(x > 0.0)` is the deliberate NaN-rejecting test throughout (NaN fails every comparison).
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops mirror the textbook elimination in the 3x3 solver.
#![allow(clippy::needless_range_loop)]

pub mod background;
pub mod detect;
pub mod fits;
pub mod psf;
pub mod stats;

pub use detect::{
    detect, flags, measure_fibres, DetectConfig, Detection, Detector, EmptyReason, FibreMeasurement, FibreRegion,
    Source,
};
pub use fits::{
    read_header_file, read_image, read_image_file, read_tables, write_fits, Column, FitsError, Header, Image, Storage,
    Table, Value,
};
