//! The simulation harness: everything a simulated observation needs around the AG.
//!
//! - [`scenario`]: what defines a simulated OB ([`Scenario`]), drawn from a seed with the
//!   conditions the options leave open, or parsed from its one-line replay form;
//! - [`run`]: one OB end to end: the simulated TCS and camera set up from the scenario, the
//!   AG (`ag-guide`) run unmodified through its engine, the simulator's truth added to every
//!   telemetry row; MOS fibres allocated, WEAVE-Tumble-Less fields planned ([`wtl`]);
//! - [`summary`]: the typed result of an OB ([`ObSummary`]) and its AG-log line;
//! - [`campaign`]: many OBs in parallel and their statistics;
//! - [`focus`]: a simulated focus run (true focus and tilt known);
//! - [`calibration`]: simulated MOS fibre calibrations (the fibres' true positions known).
//!
//! The binary parses options, calls these, and writes files; nothing here writes a file.
#![deny(missing_docs)]

pub mod calibration;
pub mod campaign;
pub mod focus;
pub mod run;
pub mod scenario;
pub mod soak;
pub mod summary;
pub mod wtl;

pub use run::{run_scenario, Outcome};
pub use scenario::{dither_pattern, draw, Conditions, Scenario, SimulateOptions};
pub use summary::{ob_line, ObSummary};

/// Why a simulated OB could not be set up or run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HarnessError {
    /// A scenario, replay line or option that cannot be used.
    #[error("{0}")]
    Invalid(String),
    /// The AG failed (not an acquisition failure, which is a result: a device or input error).
    #[error(transparent)]
    Guide(#[from] ag_guide::GuideError),
    /// The astrometry refused its input.
    #[error(transparent)]
    Astrometry(#[from] ag_astrometry::AstrometryError),
    /// The catalogue failed.
    #[error(transparent)]
    Catalog(#[from] ag_catalog::CatalogError),
    /// A simulated device failed.
    #[error(transparent)]
    Device(#[from] ag_devices::DeviceError),
    /// Whoever took the telemetry rows failed.
    #[error("writing telemetry: {0}")]
    Sink(String),
    /// What the harness was doing when the error below happened.
    #[error("{context}: {source}")]
    Context {
        /// What.
        context: String,
        /// The error.
        #[source]
        source: Box<HarnessError>,
    },
}

/// `Result` with a [`HarnessError`].
pub type Result<T, E = HarnessError> = std::result::Result<T, E>;

/// Adds what the harness was doing to an error, keeping its type; `None` becomes `Invalid`.
pub(crate) trait Context<T> {
    fn context(self, context: impl Into<String>) -> Result<T>;
    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: Into<HarnessError>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.map_err(|e| HarnessError::Context { context: context.into(), source: Box::new(e.into()) })
    }
    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| HarnessError::Context { context: f().into(), source: Box::new(e.into()) })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.ok_or_else(|| HarnessError::Invalid(context.into()))
    }
    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T> {
        self.ok_or_else(|| HarnessError::Invalid(f().into()))
    }
}

/// Return an `Invalid` error from a formatted message.
macro_rules! bail {
    ($($t:tt)*) => { return Err($crate::HarnessError::Invalid(format!($($t)*))) };
}
pub(crate) use bail;
