//! The AG engine: one steppable state machine for an OB, LIFU or MOS alike.
//!
//! The engine never calls a device. It is fed [`Event`]s (started, frame arrived, device action
//! done or failed, timer expired, catalogue answered, command received) and answers with
//! [`Output`]s: at most one [`Request`] for a device action (expose, offset, rotate, guide
//! correction, open or close the loop, move the field, wait, query the catalogue), telemetry
//! rows, [`Notice`]s (state changes with their reason, warnings, commands accepted or refused)
//! and, once, the OB's outcome. It may *read* the TCS (time, state, weather, Earth orientation)
//! through the `&dyn Tcs` it is given, never command it.
//!
//! ```text
//!             Start                    catalogue answered / nothing to prepare
//!   Idle ───────────────▶ Preparing ───────────────────────────────▶ Acquiring ◀──┐
//!                                                                   │   │  Resume │
//!        frame → solve → offset/rotate → telemetry → expose again   │   └─Pause──▶ Paused
//!                                                                   ▼
//!                                       converged: Acquired ──(auto or StartGuiding)──▶ Guiding
//!                                                                                       │  ▲
//!      frame → measure → wait(readout) → guide correction → telemetry → next frame     │  │
//!                                        Dither: loop open → move field → loop closed ─▶ Dithering
//!   Stop: the OB ends at the next frame boundary (loop opened) ──▶ Done
//!   Abort: the action in flight is let finish (its telemetry kept), the loop opened ──▶ Aborted
//!   a device error, or acquisition failing ──▶ Failed
//! ```
//!
//! What depends on the mode (how a frame is solved, when acquisition has converged, how a guide
//! frame becomes a correction) is a [`ModeLogic`]: the LIFU guider and the MOS guider implement
//! it. [`drive`] runs an engine to its end against devices, for batch runs (`simulate`,
//! `campaign`); a service feeds the same engine from its own event loop.

mod commands;
mod driver;
mod gate;
mod machine;
mod mode;
mod resilience;

pub use driver::{drive, perform};
pub use gate::{CorrectionGate, Sent};
pub use machine::Engine;
pub use mode::{
    AcqInput, AcqStep, AcquisitionLog, FibreMark, FrameDetail, GuideFrame, GuideFrameKind, GuideMark, ModeLogic,
    StarMark,
};
pub use resilience::Resilience;

use ag_astrometry::Pointing;
use ag_catalog::{CatalogError, GaiaStar};
use ag_devices::{DeviceError, Frame, GuideCorrection};
use serde::Serialize;

use crate::error::Result;
use crate::lifu::{AcquisitionResult, GuidingResult};
use crate::telemetry::TelemetryRow;

/// A cone search the engine needs answered (ICRS, deg; G limit).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConeQuery {
    /// Centre RA (deg).
    pub ra_deg: f64,
    /// Centre Dec (deg).
    pub dec_deg: f64,
    /// Radius (deg).
    pub radius_deg: f64,
    /// Faintest G.
    pub g_max: f64,
}

/// A device action the engine asks for. The answer comes back as an [`Event`]: `Frame` for an
/// exposure, `Catalogue` for a query, `Timer` for a wait, `Done` for the others, `DeviceError`
/// when the device refused or failed.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Query the catalogue.
    Catalogue(ConeQuery),
    /// Take an AG frame (full frame).
    Expose {
        /// Exposure time (s).
        exposure_s: f64,
    },
    /// Wait (readout and processing between guide frames) (s).
    Wait(f64),
    /// Offset the telescope (arcsec East, North).
    Offset {
        /// East (arcsec).
        dx_arcsec: f64,
        /// North (arcsec).
        dy_arcsec: f64,
    },
    /// Offset the rotator (deg).
    RotatorOffset(f64),
    /// Close (true) or open (false) the TCS guide loop.
    SetGuiding(bool),
    /// Send a guide correction to the TCS loop.
    Guide(GuideCorrection),
    /// Move the field (FLDRA/FLDDEC): dithers, ephemeris following.
    MoveField(Pointing),
}

/// What the engine is told.
#[derive(Debug)]
pub enum Event {
    /// Begin the OB.
    Start,
    /// The frame asked for.
    Frame(Frame),
    /// The action asked for (offset, rotator, loop, correction, field move) is done.
    Done,
    /// The wait asked for is over.
    Timer,
    /// The device failed or refused the action asked for.
    DeviceError(DeviceError),
    /// The catalogue's answer.
    Catalogue(std::result::Result<Vec<GaiaStar>, CatalogError>),
    /// An operator's or sequencer's command, at any moment.
    Command(Command),
}

/// Commands accepted at any moment; one that the state forbids is refused with a reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum Command {
    /// Take no further exposure until resumed (the one in flight completes and is used).
    Pause,
    /// Continue after a pause.
    Resume,
    /// End the OB at the next frame boundary (the guide loop opened).
    Stop,
    /// End the OB now: the action in flight is let finish (it cannot be recalled) and its
    /// telemetry kept; then the loop is opened.
    Abort,
    /// Move the field by (dx, dy) arcsec between guide frames: guiding suspended, field moved,
    /// guiding resumed on the new expected positions.
    Dither {
        /// East (arcsec).
        dx_arcsec: f64,
        /// North (arcsec).
        dy_arcsec: f64,
    },
    /// Exposure time of the following frames (s) in the current phase.
    SetExposure {
        /// Seconds, in (0, 300].
        seconds: f64,
    },
    /// Guide on this catalogue star (LIFU).
    SetGuideStar {
        /// Gaia source id.
        source_id: i64,
    },
    /// Leave these fibres out of the measurement (MOS).
    ExcludeFibres {
        /// Fibre numbers.
        fibres: Vec<u32>,
    },
    /// Close the loop and guide (when acquisition ended with the engine set to wait).
    StartGuiding,
}

impl Command {
    /// The command's name, as the API spells it.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Pause => "pause",
            Command::Resume => "resume",
            Command::Stop => "stop",
            Command::Abort => "abort",
            Command::Dither { .. } => "dither",
            Command::SetExposure { .. } => "set_exposure",
            Command::SetGuideStar { .. } => "set_guide_star",
            Command::ExcludeFibres { .. } => "exclude_fibres",
            Command::StartGuiding => "start_guiding",
        }
    }
}

/// The engine's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AgState {
    /// Not started.
    Idle,
    /// Reading the catalogue, choosing the guide star.
    Preparing,
    /// Acquisition frames and offsets.
    Acquiring,
    /// Acquired; waiting for `StartGuiding`.
    Acquired,
    /// Guide loop closed.
    Guiding,
    /// No exposures until resumed.
    Paused,
    /// Moving the field between guide frames.
    Dithering,
    /// The OB ended (completed or stopped).
    Done,
    /// Acquisition failed, or a device error ended the OB.
    Failed,
    /// Aborted by command.
    Aborted,
}

impl AgState {
    /// The OB is over.
    pub fn is_final(self) -> bool {
        matches!(self, AgState::Done | AgState::Failed | AgState::Aborted)
    }
}

/// Something worth telling whoever watches.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Notice {
    /// The state changed.
    StateChanged {
        /// From.
        from: AgState,
        /// To.
        to: AgState,
        /// Why.
        reason: String,
    },
    /// A command was accepted.
    CommandAccepted {
        /// Its name.
        command: &'static str,
    },
    /// A command was refused.
    CommandRefused {
        /// Its name.
        command: &'static str,
        /// Why.
        reason: String,
    },
    /// A warning (sparse field, encoder fault, cloud, mispositioned fibre, star lost): the
    /// acquisition's warnings as they arise, not only in its result.
    Warning {
        /// What.
        message: String,
    },
}

/// How an OB ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObOutcome {
    /// The acquisition.
    pub acquisition: AcquisitionResult,
    /// Guiding, if it began.
    pub guiding: Option<GuidingResult>,
    /// The final state (done, failed, aborted).
    pub state: AgState,
}

/// What the engine answers to an event.
#[derive(Debug)]
// A few values per step, moved at once: boxing the large variant would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum Output {
    /// A device action to carry out; its answer is the next event.
    Request(Request),
    /// A telemetry row (to be written at once: the device action it follows is done).
    Telemetry(Box<TelemetryRow>),
    /// For whoever watches.
    Notice(Notice),
    /// The OB is over.
    Finished(Result<ObOutcome>),
}

/// The science exposures to guide through.
#[derive(Debug, Clone, PartialEq)]
pub struct GuidePlan {
    /// Field (FLDRA, FLDDEC, PA).
    pub field: Pointing,
    /// Science exposures.
    pub exposures: u32,
    /// Their length (s).
    pub exposure_s: f64,
    /// Readout gap between them (s); guiding continues.
    pub readout_s: f64,
    /// Dither of exposure k (arcsec East, North), `dithers[k - 1]`; empty for none.
    pub dithers: Vec<(f64, f64)>,
}
