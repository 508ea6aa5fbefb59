//! An INDI client for the AG: the protocol ([`protocol`]), a client that keeps the server's
//! properties up to date on a reader thread ([`client`]).
//!
//! Why our own client rather than the `indi` crate (5.x): that crate is built on tokio, and the
//! AG's devices are synchronous threads; a fresh clone would compile an async runtime for one
//! socket. INDI is a small protocol (a stream of XML elements), and owning the reader lets it
//! bound what a server can make the AG hold (one message's size) and name every malformed
//! element. The XML itself is read by `quick-xml`.

pub mod camera;
pub mod client;
pub mod mount;
pub mod profile;
pub mod protocol;
pub mod pulses;

pub use camera::IndiCamera;
pub use client::Client;
pub use mount::IndiMount;
pub use protocol::{Kind, Message, PropState, Value, Vector};
pub use pulses::PulseCalibration;

/// What can go wrong talking INDI.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IndiError {
    /// The connection failed or closed.
    #[error("INDI connection: {0}")]
    Io(String),
    /// The server sent what is not well-formed XML.
    #[error("INDI server sent malformed XML: {0}")]
    Xml(String),
    /// Well-formed but not INDI as a client can use it.
    #[error("INDI server: {0}")]
    Protocol(String),
    /// A property did not reach the state asked for in time.
    #[error("{what}: no answer within {seconds} s")]
    Timeout {
        /// Device.property and what was awaited.
        what: String,
        /// How long was waited.
        seconds: f64,
    },
    /// A property went to Alert.
    #[error("{what} is in Alert: {message}")]
    Alert {
        /// Device.property.
        what: String,
        /// The server's message, if any.
        message: String,
    },
    /// The server has no such property (yet).
    #[error("{0}: no such property on the server")]
    Missing(String),
    /// A property was deleted while it was awaited: its driver stopped or restarted.
    #[error("{0} was deleted while awaited: its driver stopped or restarted")]
    Gone(String),
}
