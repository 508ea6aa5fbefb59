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

mod driver;

pub use driver::{drive, perform};

use ag_astrometry::{Pointing, UtcTime};
use ag_catalog::{CatalogError, GaiaStar};
use ag_devices::{DeviceError, Frame, GuideCorrection, Tcs};
use serde::Serialize;

use crate::error::{GuideError, Result};
use crate::lifu::{AcquisitionResult, GuidingResult};
use crate::telemetry::{Phase, TelemetryRow};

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
#[serde(tag = "notice", rename_all = "snake_case")]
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
    /// A warning (sparse field, encoder fault, cloud, star lost).
    Warning(String),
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

/// What a mode's acquisition wants next.
#[derive(Debug, Clone, PartialEq)]
pub enum AcqStep {
    /// Take a frame.
    Expose {
        /// Seconds.
        exposure_s: f64,
    },
    /// Move the telescope (offset; then the rotator when `drot_deg` is not zero); the mode is
    /// told with [`AcqInput::Moved`].
    Move {
        /// East (arcsec).
        dx_arcsec: f64,
        /// North (arcsec).
        dy_arcsec: f64,
        /// Rotator (deg); 0 for none.
        drot_deg: f64,
    },
    /// Acquisition is over (success or not).
    Finished(AcquisitionResult),
}

/// What happened, for a mode's acquisition.
#[derive(Debug)]
pub enum AcqInput {
    /// Acquisition begins.
    Start,
    /// The frame asked for, or the camera's failure.
    Frame(std::result::Result<Frame, DeviceError>),
    /// The move asked for, done or refused.
    Moved(std::result::Result<(), DeviceError>),
    /// Acquisition ends here (stop, abort) for this reason: the mode returns any row it holds
    /// and a failed result.
    Cancelled(String),
}

/// A guide frame, measured.
#[derive(Debug, Clone, PartialEq)]
pub struct GuideFrame {
    /// Its telemetry (`applied_*` filled when a correction is sent).
    pub row: TelemetryRow,
    /// What to send; `None` when nothing is.
    pub correction: Option<GuideCorrection>,
    /// What became of it.
    pub kind: GuideFrameKind,
}

/// A guide frame's verdict, for the engine's bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GuideFrameKind {
    /// Measured, correction sent.
    Guided,
    /// The star(s) not found.
    Lost,
    /// Measured, but the error is beyond the correction gate: nothing sent.
    Refused,
}

/// What a mode (LIFU, MOS) contributes to the engine.
pub trait ModeLogic {
    /// Before acquisition: the catalogue query the mode needs, if any.
    fn prepare(&mut self, tcs: &dyn Tcs) -> Result<Option<ConeQuery>>;
    /// The catalogue's answer to [`ModeLogic::prepare`]'s query.
    fn catalogue(&mut self, stars: Vec<GaiaStar>, tcs: &dyn Tcs) -> Result<()>;
    /// Acquisition: rows to record (in order) and the next step.
    fn acquisition(&mut self, input: AcqInput, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep);
    /// Guiding begins (the loop has just been closed).
    fn guide_start(&mut self, tcs: &dyn Tcs) -> Result<()>;
    /// A science exposure begins (after any dither).
    fn exposure_start(&mut self, tcs: &dyn Tcs) -> Result<()>;
    /// Where the field must be for the coming guide frame, when it moves (a moving target).
    fn field_for_next_frame(&mut self, tcs: &dyn Tcs, exposure_s: f64) -> Result<Option<Pointing>>;
    /// Measure a guide frame of science exposure `exposure`.
    fn guide_frame(&mut self, frame: Frame, exposure: u32) -> Result<GuideFrame>;
    /// The field moved (a dither): forget what followed the old positions.
    fn dithered(&mut self);
    /// Guide exposure (s).
    fn guide_exposure_s(&self) -> f64;
    /// The coming acquisition exposure (s) (after a pause, or a `SetExposure`).
    fn acquisition_exposure_s(&self) -> f64;
    /// Set the exposure time of the phase's following frames.
    fn set_exposure(&mut self, phase: Phase, seconds: f64);
    /// Readout and processing between guide frames (s).
    fn frame_overhead_s(&self) -> f64;
    /// Consecutive lost frames before guiding gives up.
    fn max_lost_frames(&self) -> usize;
    /// Why guiding gave up after `n` lost frames.
    fn lost_message(&self, n: usize) -> String;
    /// The guide star (or first fibre's star) for the result.
    fn guide_star_id(&self) -> i64;
    /// Change the guide star (LIFU); `Err` with the reason when not possible.
    fn set_guide_star(&mut self, source_id: i64) -> std::result::Result<(), String>;
    /// Exclude fibres (MOS); `Err` with the reason when not possible.
    fn exclude_fibres(&mut self, fibres: &[u32]) -> std::result::Result<(), String>;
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

/// What the action in flight was for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pending {
    None,
    Catalogue,
    AcqExpose,
    AcqOffset { drot_deg: f64 },
    AcqRotate,
    LoopClose,
    DitherOpen { dx: f64, dy: f64, planned: bool },
    DitherMove,
    DitherClose,
    EphemerisMove,
    GuideExpose,
    GuideWait,
    GuideSend,
    LoopOpen,
}

/// Where a paused engine continues.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Held {
    AcqExpose,
    NextGuideFrame,
}

/// The engine for one OB.
pub struct Engine<M: ModeLogic> {
    /// The mode's logic (LIFU or MOS guider).
    pub mode: M,
    plan: GuidePlan,
    state: AgState,
    /// Guide automatically once acquired (batch runs); otherwise wait for `StartGuiding`.
    auto_guide: bool,
    pending: Pending,
    held: Option<Held>,
    /// State to return to on resume.
    before_pause: AgState,
    stop: bool,
    abort: bool,
    dither: Option<(f64, f64)>,
    acquisition: Option<AcquisitionResult>,
    guiding: Guiding,
    /// The guide frame waiting for its readout wait and correction.
    frame: Option<GuideFrame>,
    error: Option<GuideError>,
    finished: bool,
}

/// Guiding bookkeeping.
#[derive(Debug, Clone, Default)]
struct Guiding {
    begun: bool,
    loop_closed: bool,
    exposure: u32,
    start: Option<UtcTime>,
    n_frames: usize,
    n_lost: usize,
    lost_run: usize,
    failure: String,
}

/// Seconds from `earlier` to `later` (0 when either time cannot be converted).
fn elapsed(later: &UtcTime, earlier: &UtcTime) -> f64 {
    later.seconds_since(earlier).unwrap_or(0.0)
}

impl<M: ModeLogic> Engine<M> {
    /// An engine for an OB; `auto_guide` starts guiding as soon as acquisition converges.
    pub fn new(mode: M, plan: GuidePlan, auto_guide: bool) -> Self {
        Engine {
            mode,
            plan,
            state: AgState::Idle,
            auto_guide,
            pending: Pending::None,
            held: None,
            before_pause: AgState::Idle,
            stop: false,
            abort: false,
            dither: None,
            acquisition: None,
            guiding: Guiding::default(),
            frame: None,
            error: None,
            finished: false,
        }
    }

    /// The current state.
    pub fn state(&self) -> AgState {
        self.state
    }

    /// Whether a device action is in flight.
    pub fn busy(&self) -> bool {
        self.pending != Pending::None
    }

    /// Feed one event; read the TCS if needed; answer.
    pub fn step(&mut self, event: Event, tcs: &dyn Tcs) -> Vec<Output> {
        let mut out = Vec::new();
        if self.finished {
            if let Event::Command(c) = event {
                out.push(Output::Notice(Notice::CommandRefused { command: c.name(), reason: "the OB is over".into() }));
            }
            return out;
        }
        match event {
            Event::Command(c) => self.command(c, tcs, &mut out),
            Event::Start if self.state == AgState::Idle => self.start(tcs, &mut out),
            Event::Start => out.push(Output::Notice(Notice::Warning("Start ignored: the OB has begun".into()))),
            answer => {
                let pending = std::mem::replace(&mut self.pending, Pending::None);
                if pending == Pending::None {
                    out.push(Output::Notice(Notice::Warning(format!(
                        "an answer ({}) came with no action in flight: ignored",
                        event_name(&answer)
                    ))));
                } else {
                    self.answer(pending, answer, tcs, &mut out);
                }
            }
        }
        out
    }

    fn set_state(&mut self, to: AgState, reason: impl Into<String>, out: &mut Vec<Output>) {
        if to != self.state {
            out.push(Output::Notice(Notice::StateChanged { from: self.state, to, reason: reason.into() }));
            self.state = to;
        }
    }

    fn request(&mut self, pending: Pending, r: Request, out: &mut Vec<Output>) {
        self.pending = pending;
        out.push(Output::Request(r));
    }

    fn start(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.set_state(AgState::Preparing, "OB started", out);
        match self.mode.prepare(tcs) {
            Ok(Some(q)) => self.request(Pending::Catalogue, Request::Catalogue(q), out),
            Ok(None) => self.begin_acquisition(tcs, out),
            Err(e) => self.fail(e, tcs, out),
        }
    }

    fn begin_acquisition(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.set_state(AgState::Acquiring, "prepared", out);
        let step = self.mode.acquisition(AcqInput::Start, tcs);
        self.acq_step(step, tcs, out);
    }

    fn acq_step(&mut self, (rows, step): (Vec<TelemetryRow>, AcqStep), tcs: &dyn Tcs, out: &mut Vec<Output>) {
        for r in rows {
            out.push(Output::Telemetry(Box::new(r)));
        }
        if (self.abort || self.stop) && !matches!(step, AcqStep::Finished(_)) {
            return self.cancel_acquisition(tcs, out);
        }
        match step {
            AcqStep::Expose { exposure_s } => {
                if self.state == AgState::Paused {
                    self.held = Some(Held::AcqExpose);
                } else {
                    self.request(Pending::AcqExpose, Request::Expose { exposure_s }, out);
                }
            }
            AcqStep::Move { dx_arcsec, dy_arcsec, drot_deg } => {
                self.request(Pending::AcqOffset { drot_deg }, Request::Offset { dx_arcsec, dy_arcsec }, out)
            }
            AcqStep::Finished(acq) => {
                let success = acq.success;
                let why = if success { String::new() } else { acq.failure.clone() };
                self.acquisition = Some(acq);
                if !success {
                    self.set_state(AgState::Failed, format!("acquisition failed: {why}"), out);
                    self.end(tcs, out);
                } else if self.abort || self.stop {
                    self.end(tcs, out);
                } else if self.auto_guide {
                    self.set_state(AgState::Acquired, "acquisition converged", out);
                    self.close_loop(out);
                } else {
                    self.set_state(AgState::Acquired, "acquisition converged; waiting for start_guiding", out);
                }
            }
        }
    }

    /// Acquisition ends by command: the mode's rows kept, its result recorded, the OB ended.
    fn cancel_acquisition(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        let why = format!("acquisition {} by command", if self.abort { "aborted" } else { "stopped" });
        let (rows, step) = self.mode.acquisition(AcqInput::Cancelled(why.clone()), tcs);
        for r in rows {
            out.push(Output::Telemetry(Box::new(r)));
        }
        let acq = match step {
            AcqStep::Finished(a) => a,
            other => {
                return self.fail(
                    crate::error::invalid!("the mode answered a cancelled acquisition with {other:?}"),
                    tcs,
                    out,
                )
            }
        };
        self.acquisition = Some(acq);
        self.end(tcs, out);
    }

    fn close_loop(&mut self, out: &mut Vec<Output>) {
        self.request(Pending::LoopClose, Request::SetGuiding(true), out);
    }

    fn answer(&mut self, pending: Pending, event: Event, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        match (pending, event) {
            (Pending::Catalogue, Event::Catalogue(Ok(stars))) => match self.mode.catalogue(stars, tcs) {
                Ok(()) if self.abort || self.stop => self.cancel_acquisition(tcs, out),
                Ok(()) => self.begin_acquisition(tcs, out),
                Err(e) => self.fail(e, tcs, out),
            },
            (Pending::Catalogue, Event::Catalogue(Err(e))) => {
                self.fail(GuideError::Context { context: "catalogue".into(), source: Box::new(e.into()) }, tcs, out)
            }
            (Pending::AcqExpose, Event::Frame(f)) => {
                let step = self.mode.acquisition(AcqInput::Frame(Ok(f)), tcs);
                self.acq_step(step, tcs, out);
            }
            (Pending::AcqExpose, Event::DeviceError(e)) => {
                let step = self.mode.acquisition(AcqInput::Frame(Err(e)), tcs);
                self.acq_step(step, tcs, out);
            }
            (Pending::AcqOffset { drot_deg }, Event::Done) if drot_deg != 0.0 => {
                self.request(Pending::AcqRotate, Request::RotatorOffset(drot_deg), out)
            }
            (Pending::AcqOffset { .. } | Pending::AcqRotate, Event::Done) => {
                let step = self.mode.acquisition(AcqInput::Moved(Ok(())), tcs);
                self.acq_step(step, tcs, out);
            }
            (Pending::AcqOffset { .. } | Pending::AcqRotate, Event::DeviceError(e)) => {
                let step = self.mode.acquisition(AcqInput::Moved(Err(e)), tcs);
                self.acq_step(step, tcs, out);
            }
            (Pending::LoopClose, Event::Done) => {
                self.guiding.loop_closed = true;
                if !self.guiding.begun {
                    self.guiding.begun = true;
                    if let Err(e) = self.mode.guide_start(tcs) {
                        return self.fail(e, tcs, out);
                    }
                    self.set_state(AgState::Guiding, "guide loop closed", out);
                    self.begin_exposure(1, tcs, out);
                }
            }
            (Pending::DitherOpen { dx, dy, planned }, Event::Done) => {
                self.guiding.loop_closed = false;
                let target = if planned {
                    self.plan.field.offset_by(dx, dy)
                } else {
                    match tcs.state() {
                        Ok(s) => s.field.offset_by(dx, dy),
                        Err(e) => return self.fail(GuideError::from(e), tcs, out),
                    }
                };
                self.request(Pending::DitherMove, Request::MoveField(target), out)
            }
            (Pending::DitherMove, Event::Done) => self.request(Pending::DitherClose, Request::SetGuiding(true), out),
            (Pending::DitherClose, Event::Done) => {
                self.guiding.loop_closed = true;
                self.mode.dithered();
                if self.state == AgState::Dithering {
                    self.set_state(AgState::Guiding, "dither done", out);
                }
                if self.guiding.start.is_none() {
                    // A planned dither, at the start of an exposure.
                    self.start_exposure_clock(tcs, out);
                } else {
                    self.next_guide_frame(tcs, out);
                }
            }
            (Pending::EphemerisMove, Event::Done) => self.expose_guide(out),
            (Pending::GuideExpose, Event::Frame(f)) => match self.mode.guide_frame(f, self.guiding.exposure) {
                Ok(g) => {
                    self.guiding.n_frames += 1;
                    self.frame = Some(g);
                    let wait = self.mode.frame_overhead_s();
                    self.request(Pending::GuideWait, Request::Wait(wait), out);
                }
                Err(e) => self.fail(e, tcs, out),
            },
            (Pending::GuideWait, Event::Timer) => {
                let Some(g) = self.frame.as_ref() else { return self.next_guide_frame(tcs, out) };
                match g.correction {
                    Some(c) => self.request(Pending::GuideSend, Request::Guide(c), out),
                    None => self.guide_frame_done(tcs, out),
                }
            }
            (Pending::GuideSend, Event::Done) => self.guide_frame_done(tcs, out),
            (Pending::LoopOpen, _) => {
                // Opened, or the TCS refused: the OB ends either way.
                self.guiding.loop_closed = false;
                self.finish(tcs, out);
            }
            (_, Event::DeviceError(e)) => {
                // The frame measured before a refused correction is still recorded.
                if let Some(mut g) = self.frame.take() {
                    g.row.applied_dx_arcsec = 0.0;
                    g.row.applied_dy_arcsec = 0.0;
                    g.row.applied_drot_mdeg = 0.0;
                    out.push(Output::Telemetry(Box::new(g.row)));
                }
                let what = pending_action(pending);
                self.fail(GuideError::Context { context: what.into(), source: Box::new(e.into()) }, tcs, out)
            }
            (p, e) => {
                let what = pending_action(p);
                self.fail(
                    crate::error::invalid!(
                        "{} came while waiting for {what}: the device driver is confused",
                        event_name(&e)
                    ),
                    tcs,
                    out,
                )
            }
        }
    }

    /// Science exposure `k` begins: its planned dither first, then its clock.
    fn begin_exposure(&mut self, k: u32, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.guiding.exposure = k;
        self.guiding.start = None;
        if let Some(&(dx, dy)) = self.plan.dithers.get(k as usize - 1) {
            let target = self.plan.field.offset_by(dx, dy);
            let now_field = match tcs.state() {
                Ok(s) => s.field,
                Err(e) => {
                    return self.fail(
                        GuideError::Context { context: "reading the TCS state".into(), source: Box::new(e.into()) },
                        tcs,
                        out,
                    )
                }
            };
            if (target.ra_deg - now_field.ra_deg).abs() > 1e-12 || (target.dec_deg - now_field.dec_deg).abs() > 1e-12 {
                return self.request(Pending::DitherOpen { dx, dy, planned: true }, Request::SetGuiding(false), out);
            }
        }
        self.start_exposure_clock(tcs, out);
    }

    fn start_exposure_clock(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.guiding.start = Some(tcs.time());
        if let Err(e) = self.mode.exposure_start(tcs) {
            return self.fail(e, tcs, out);
        }
        self.next_guide_frame(tcs, out);
    }

    /// At a frame boundary: honour pending commands, then the next frame or exposure.
    fn next_guide_frame(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if self.abort || self.stop {
            return self.end(tcs, out);
        }
        if self.state == AgState::Paused {
            self.held = Some(Held::NextGuideFrame);
            return;
        }
        if let Some((dx, dy)) = self.dither.take() {
            self.set_state(AgState::Dithering, format!("dither of ({dx:+.2}, {dy:+.2}) arcsec"), out);
            return self.request(Pending::DitherOpen { dx, dy, planned: false }, Request::SetGuiding(false), out);
        }
        let k = self.guiding.exposure;
        let span = self.plan.exposure_s + if k < self.plan.exposures { self.plan.readout_s } else { 0.0 };
        let start = self.guiding.start.unwrap_or_else(|| tcs.time());
        if elapsed(&tcs.time(), &start) + self.mode.guide_exposure_s() <= span + 1e-9 {
            match self.mode.field_for_next_frame(tcs, self.mode.guide_exposure_s()) {
                Ok(Some(p)) => self.request(Pending::EphemerisMove, Request::MoveField(p), out),
                Ok(None) => self.expose_guide(out),
                Err(e) => self.fail(e, tcs, out),
            }
        } else if k < self.plan.exposures {
            self.begin_exposure(k + 1, tcs, out);
        } else {
            self.end(tcs, out);
        }
    }

    fn expose_guide(&mut self, out: &mut Vec<Output>) {
        let exposure_s = self.mode.guide_exposure_s();
        self.request(Pending::GuideExpose, Request::Expose { exposure_s }, out);
    }

    fn guide_frame_done(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        let Some(g) = self.frame.take() else { return self.next_guide_frame(tcs, out) };
        out.push(Output::Telemetry(Box::new(g.row)));
        match g.kind {
            GuideFrameKind::Guided => self.guiding.lost_run = 0,
            GuideFrameKind::Refused => {
                // Measured, only not sent: the star is there, so the lost run ends.
                self.guiding.n_lost += 1;
                self.guiding.lost_run = 0;
            }
            GuideFrameKind::Lost => {
                self.guiding.n_lost += 1;
                self.guiding.lost_run += 1;
                if self.guiding.lost_run >= self.mode.max_lost_frames() {
                    self.guiding.failure = self.mode.lost_message(self.guiding.lost_run);
                    out.push(Output::Notice(Notice::Warning(self.guiding.failure.clone())));
                    return self.end(tcs, out);
                }
            }
        }
        self.next_guide_frame(tcs, out);
    }

    /// End the OB: open the loop if it is closed, then finish.
    fn end(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if self.guiding.loop_closed {
            self.request(Pending::LoopOpen, Request::SetGuiding(false), out);
        } else {
            self.finish(tcs, out);
        }
    }

    fn fail(&mut self, e: GuideError, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.set_state(AgState::Failed, e.to_string(), out);
        self.error = Some(e);
        self.end(tcs, out);
    }

    fn finish(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        self.finished = true;
        if let Some(e) = self.error.take() {
            out.push(Output::Finished(Err(e)));
            return;
        }
        let acquisition = match self.acquisition.take() {
            Some(a) => a,
            None => match self.mode.acquisition(AcqInput::Cancelled("ended before acquisition".into()), tcs) {
                (rows, AcqStep::Finished(a)) => {
                    out.extend(rows.into_iter().map(|r| Output::Telemetry(Box::new(r))));
                    a
                }
                (rows, _) => {
                    out.extend(rows.into_iter().map(|r| Output::Telemetry(Box::new(r))));
                    AcquisitionResult {
                        success: false,
                        iterations: 0,
                        duration_s: 0.0,
                        failure: "ended before acquisition".into(),
                        warnings: Vec::new(),
                        last_error: None,
                        first: None,
                    }
                }
            },
        };
        let guiding = if self.guiding.begun {
            if self.guiding.n_frames == 0 && !self.abort && !self.stop {
                self.set_state(AgState::Failed, "no guide frame fits in the exposures", out);
                out.push(Output::Finished(Err(crate::error::invalid!("no guide frame fits in the exposures"))));
                return;
            }
            let mut failure = std::mem::take(&mut self.guiding.failure);
            if failure.is_empty() && (self.abort || self.stop) {
                failure = format!("{} by command", if self.abort { "aborted" } else { "stopped" });
            }
            Some(GuidingResult {
                n_frames: self.guiding.n_frames,
                n_lost: self.guiding.n_lost,
                failure,
                guide_star: self.mode.guide_star_id(),
            })
        } else {
            None
        };
        let to = if self.abort {
            AgState::Aborted
        } else if self.stop {
            AgState::Done
        } else if self.state == AgState::Failed || !acquisition.success {
            AgState::Failed
        } else {
            AgState::Done
        };
        let reason = if self.abort {
            "aborted by command"
        } else if self.stop {
            "stopped by command"
        } else {
            "OB complete"
        };
        self.set_state(to, reason, out);
        out.push(Output::Finished(Ok(ObOutcome { acquisition, guiding, state: to })));
    }

    fn command(&mut self, c: Command, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        let name = c.name();
        let refuse = |out: &mut Vec<Output>, reason: String| {
            out.push(Output::Notice(Notice::CommandRefused { command: name, reason }));
        };
        let active =
            matches!(self.state, AgState::Preparing | AgState::Acquiring | AgState::Guiding | AgState::Dithering);
        match c {
            Command::Pause => {
                if !matches!(self.state, AgState::Acquiring | AgState::Guiding) {
                    return refuse(out, format!("nothing to pause while {:?}", self.state));
                }
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
                self.before_pause = self.state;
                self.set_state(AgState::Paused, "paused by command: no exposure until resumed", out);
            }
            Command::Resume => {
                if self.state != AgState::Paused {
                    return refuse(out, format!("not paused ({:?})", self.state));
                }
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
                self.set_state(self.before_pause, "resumed by command", out);
                match self.held.take() {
                    Some(Held::AcqExpose) => {
                        let exposure_s = self.mode.acquisition_exposure_s();
                        self.request(Pending::AcqExpose, Request::Expose { exposure_s }, out)
                    }
                    Some(Held::NextGuideFrame) => self.next_guide_frame(tcs, out),
                    None => {}
                }
            }
            Command::Stop | Command::Abort => {
                if !(active || matches!(self.state, AgState::Paused | AgState::Acquired | AgState::Idle)) {
                    return refuse(out, format!("the OB is {:?}", self.state));
                }
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
                if matches!(c, Command::Abort) {
                    self.abort = true;
                } else {
                    self.stop = true;
                }
                if self.pending == Pending::None {
                    // Nothing in flight (paused, acquired, idle): end now.
                    self.held = None;
                    if self.acquisition.is_none() && self.state != AgState::Idle {
                        return self.cancel_acquisition(tcs, out);
                    }
                    self.end(tcs, out);
                }
            }
            Command::Dither { dx_arcsec, dy_arcsec } => {
                let guiding = self.state == AgState::Guiding
                    || (self.state == AgState::Paused && self.before_pause == AgState::Guiding);
                if !guiding {
                    return refuse(out, format!("dithers are made while guiding, not while {:?}", self.state));
                }
                if !(dx_arcsec.is_finite() && dy_arcsec.is_finite() && dx_arcsec.hypot(dy_arcsec) <= 60.0) {
                    return refuse(out, format!("dither ({dx_arcsec}, {dy_arcsec}) arcsec: at most 60 arcsec"));
                }
                if self.dither.is_some() {
                    return refuse(out, "a dither is already pending".into());
                }
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
                self.dither = Some((dx_arcsec, dy_arcsec));
            }
            Command::SetExposure { seconds } => {
                if !(seconds.is_finite() && seconds > 0.0 && seconds <= 300.0) {
                    return refuse(out, format!("exposure {seconds} s is not in (0, 300]"));
                }
                let phase = match (self.state, self.before_pause) {
                    (AgState::Guiding | AgState::Dithering | AgState::Acquired, _) => Phase::Guiding,
                    (AgState::Paused, AgState::Guiding) => Phase::Guiding,
                    (AgState::Idle | AgState::Preparing | AgState::Acquiring | AgState::Paused, _) => {
                        Phase::Acquisition
                    }
                    _ => return refuse(out, "the OB is over".into()),
                };
                self.mode.set_exposure(phase, seconds);
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
            }
            Command::SetGuideStar { source_id } => match self.mode.set_guide_star(source_id) {
                Ok(()) => out.push(Output::Notice(Notice::CommandAccepted { command: name })),
                Err(why) => refuse(out, why),
            },
            Command::ExcludeFibres { ref fibres } => match self.mode.exclude_fibres(fibres) {
                Ok(()) => out.push(Output::Notice(Notice::CommandAccepted { command: name })),
                Err(why) => refuse(out, why),
            },
            Command::StartGuiding => {
                if self.state != AgState::Acquired || self.guiding.begun || self.pending != Pending::None {
                    return refuse(out, format!("guiding starts from Acquired, not {:?}", self.state));
                }
                out.push(Output::Notice(Notice::CommandAccepted { command: name }));
                self.close_loop(out);
            }
        }
    }
}

fn event_name(e: &Event) -> &'static str {
    match e {
        Event::Start => "start",
        Event::Frame(_) => "a frame",
        Event::Done => "done",
        Event::Timer => "a timer",
        Event::DeviceError(_) => "a device error",
        Event::Catalogue(_) => "a catalogue answer",
        Event::Command(_) => "a command",
    }
}

fn pending_action(p: Pending) -> &'static str {
    match p {
        Pending::None => "nothing",
        Pending::Catalogue => "the catalogue",
        Pending::AcqExpose | Pending::GuideExpose => "the camera",
        Pending::AcqOffset { .. } => "the telescope offset",
        Pending::AcqRotate => "the rotator offset",
        Pending::LoopClose => "closing the guide loop",
        Pending::DitherOpen { .. } => "suspending guiding for a dither",
        Pending::DitherMove => "dithering",
        Pending::DitherClose => "resuming guiding after a dither",
        Pending::EphemerisMove => "following the ephemeris",
        Pending::GuideWait => "the readout wait",
        Pending::GuideSend => "sending the guide correction",
        Pending::LoopOpen => "opening the guide loop",
    }
}

impl<T: ModeLogic + ?Sized> ModeLogic for &mut T {
    fn prepare(&mut self, tcs: &dyn Tcs) -> Result<Option<ConeQuery>> {
        (**self).prepare(tcs)
    }
    fn catalogue(&mut self, stars: Vec<GaiaStar>, tcs: &dyn Tcs) -> Result<()> {
        (**self).catalogue(stars, tcs)
    }
    fn acquisition(&mut self, input: AcqInput, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        (**self).acquisition(input, tcs)
    }
    fn guide_start(&mut self, tcs: &dyn Tcs) -> Result<()> {
        (**self).guide_start(tcs)
    }
    fn exposure_start(&mut self, tcs: &dyn Tcs) -> Result<()> {
        (**self).exposure_start(tcs)
    }
    fn field_for_next_frame(&mut self, tcs: &dyn Tcs, exposure_s: f64) -> Result<Option<Pointing>> {
        (**self).field_for_next_frame(tcs, exposure_s)
    }
    fn guide_frame(&mut self, frame: Frame, exposure: u32) -> Result<GuideFrame> {
        (**self).guide_frame(frame, exposure)
    }
    fn dithered(&mut self) {
        (**self).dithered()
    }
    fn guide_exposure_s(&self) -> f64 {
        (**self).guide_exposure_s()
    }
    fn acquisition_exposure_s(&self) -> f64 {
        (**self).acquisition_exposure_s()
    }
    fn set_exposure(&mut self, phase: Phase, seconds: f64) {
        (**self).set_exposure(phase, seconds)
    }
    fn frame_overhead_s(&self) -> f64 {
        (**self).frame_overhead_s()
    }
    fn max_lost_frames(&self) -> usize {
        (**self).max_lost_frames()
    }
    fn lost_message(&self, n: usize) -> String {
        (**self).lost_message(n)
    }
    fn guide_star_id(&self) -> i64 {
        (**self).guide_star_id()
    }
    fn set_guide_star(&mut self, source_id: i64) -> std::result::Result<(), String> {
        (**self).set_guide_star(source_id)
    }
    fn exclude_fibres(&mut self, fibres: &[u32]) -> std::result::Result<(), String> {
        (**self).exclude_fibres(fibres)
    }
}
