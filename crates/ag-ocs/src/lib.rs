//! A simulated OCS sequencer, the training platform of the paper's section 1.1: it knows the
//! AG only through its control API (`/api/v1`, [`client`]), reads a night's queue from a TOML
//! file ([`queue`]) and runs it step by step ([`sequencer`]): focus runs and calibrations as
//! operations; OBs loaded, acquired, watched until guiding has settled, the science shutter
//! "opened", followed through their exposures and dithers to their end; a line per step.
#![deny(missing_docs)]

pub mod client;
pub mod queue;
pub mod sequencer;

pub use client::Client;
pub use queue::{Night, Step};
pub use sequencer::{run_night, StepReport};

/// Why the sequencer could not go on.
#[derive(Debug, thiserror::Error)]
pub enum OcsError {
    /// The queue file is not a queue.
    #[error("queue: {0}")]
    Queue(String),
    /// The AG's API could not be reached or answered nonsense.
    #[error("{0}")]
    Api(String),
}

/// `Result` with an [`OcsError`].
pub type Result<T, E = OcsError> = std::result::Result<T, E>;
