//! The AG's errors: typed, each naming what it concerns. A failed frame or a failed acquisition
//! is data (a status, a failure kind), not an error; errors are for input the AG cannot use
//! (a header without its keywords, a fibre file with a bad line, a plan that cannot be observed)
//! and for devices that refused or died.

use std::path::PathBuf;

use ag_astrometry::AstrometryError;
use ag_catalog::CatalogError;
use ag_devices::DeviceError;

/// Everything that can stop the AG from doing what it was asked.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GuideError {
    /// A frame header lacks a keyword or carries a value the AG cannot use.
    #[error("{origin}: header keyword {key}: {reason}")]
    Header {
        /// Which frame.
        origin: String,
        /// The keyword.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A frame header is inconsistent with the profile or the mode.
    #[error("{origin}: {reason}")]
    Frame {
        /// Which frame.
        origin: String,
        /// What is wrong.
        reason: String,
    },
    /// The astrometry refused its input.
    #[error(transparent)]
    Astrometry(#[from] AstrometryError),
    /// The catalogue could not be read.
    #[error(transparent)]
    Catalog(#[from] CatalogError),
    /// A device failed or refused.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// A file (fibre set-up, calibration) is malformed.
    #[error("{path}{}: {reason}", line.map(|l| format!(" line {l}")).unwrap_or_default())]
    File {
        /// The file.
        path: PathBuf,
        /// The line, when one is at fault.
        line: Option<u64>,
        /// What is wrong.
        reason: String,
    },
    /// Writing an output failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The request cannot be carried out as given (a plan, a configuration, a command).
    #[error("{0}")]
    Invalid(String),
    /// Something the AG was doing when the error below happened.
    #[error("{context}: {source}")]
    Context {
        /// What the AG was doing.
        context: String,
        /// What went wrong.
        #[source]
        source: Box<GuideError>,
    },
}

/// `Result` with a [`GuideError`].
pub type Result<T, E = GuideError> = std::result::Result<T, E>;

/// Adds what the AG was doing to an error, as `anyhow::Context` does, keeping the type. On an
/// `Option`, `None` becomes an [`GuideError::Invalid`] carrying the context as its message.
pub trait Context<T> {
    /// Wrap the error with `context`.
    fn context(self, context: impl Into<String>) -> Result<T>;
    /// Wrap the error with a lazily built context.
    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: Into<GuideError>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.map_err(|e| GuideError::Context { context: context.into(), source: Box::new(e.into()) })
    }

    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| GuideError::Context { context: f().into(), source: Box::new(e.into()) })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.ok_or_else(|| GuideError::Invalid(context.into()))
    }

    fn with_context<S: Into<String>>(self, f: impl FnOnce() -> S) -> Result<T> {
        self.ok_or_else(|| GuideError::Invalid(f().into()))
    }
}

impl From<csv::Error> for GuideError {
    fn from(e: csv::Error) -> Self {
        GuideError::Invalid(format!("csv: {e}"))
    }
}

/// An `Invalid` error from a formatted message.
macro_rules! invalid {
    ($($t:tt)*) => { $crate::error::GuideError::Invalid(format!($($t)*)) };
}
pub(crate) use invalid;

/// Return an `Invalid` error from a formatted message.
macro_rules! bail {
    ($($t:tt)*) => { return Err($crate::error::invalid!($($t)*)) };
}
pub(crate) use bail;
