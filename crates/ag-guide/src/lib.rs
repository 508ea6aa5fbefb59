//! The AG itself: per-frame solving and the acquisition and guiding loops, talking to the
//! telescope and camera only through the `ag-devices` traits (real or simulated alike).
//!
//! - [`error`]: the typed errors every fallible call returns.
//! - [`engine`]: the steppable AG state machine (events in, device requests and telemetry
//!   out) and the batch driver; [`algorithms`]: the guide loop's shared building blocks.
//! - [`context`]: the observing context of a frame from its FITS header (the keywords any
//!   frame must carry to be solved, whoever wrote it).
//! - [`frame`]: device frames as FITS images.
//! - [`focus`]: focus sweeps (telescope or internal AG focus), parabola per star, focal-plane tilt.
//! - [`lifu`]: the LIFU AG: frame solver, acquisition, guiding.
//! - [`mos`]: the MOS/mIFU AG: per-fibre measurement, solver, acquisition with a spiral search,
//!   guiding; [`mos_calib`]: fibre positions from lamp flats, orientations from streaks.
//! - [`telemetry`]: per-frame records, CSV (flushed per frame) and FITS binary tables.
#![deny(missing_docs)]

pub mod algorithms;
pub mod context;
pub mod engine;
pub mod error;
pub mod focus;
pub mod frame;
pub mod lifu;
pub mod mos;
pub mod mos_calib;
pub mod seeing;
pub use ag_telemetry as telemetry;
pub use error::{GuideError, Result};
