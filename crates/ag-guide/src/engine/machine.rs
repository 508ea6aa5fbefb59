//! The engine's state machine: one OB from `Start` to `Finished`, at most one device action in
//! flight, commands honoured at the next safe point (see the module docs for the diagram).

use ag_astrometry::UtcTime;
use ag_devices::Tcs;

use super::{AcqInput, AcqStep, AgState, Event, GuideFrame, GuideFrameKind, GuidePlan, ModeLogic, Notice};
use super::{ObOutcome, Output, Request};
use crate::error::GuideError;
use crate::lifu::{AcquisitionResult, GuidingResult};
use crate::telemetry::TelemetryRow;

/// What the action in flight was for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Pending {
    None,
    Catalogue,
    AcqExpose,
    AcqOffset {
        drot_deg: f64,
    },
    AcqRotate,
    /// Closing the TCS loop for an acquisition trim, then sending it.
    AcqTrimLoop(ag_devices::GuideCorrection),
    AcqTrim,
    LoopClose,
    DitherOpen {
        dx: f64,
        dy: f64,
        planned: bool,
    },
    DitherMove,
    DitherClose,
    EphemerisMove,
    GuideExpose,
    /// Waiting to retry a failed guide exposure.
    GuideRetry,
    GuideWait,
    GuideSend,
    LoopOpen,
}

/// Where a paused engine continues.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Held {
    AcqExpose,
    NextGuideFrame,
    /// Acquisition converged on the frame exposed before the pause: guiding begins on resume.
    CloseLoop,
}

/// The engine for one OB.
pub struct Engine<M: ModeLogic> {
    /// The mode's logic (LIFU or MOS guider).
    pub mode: M,
    pub(super) plan: GuidePlan,
    pub(super) state: AgState,
    /// Guide automatically once acquired (batch runs); otherwise wait for `StartGuiding`.
    pub(super) auto_guide: bool,
    pub(super) pending: Pending,
    pub(super) held: Option<Held>,
    /// State to return to on resume.
    pub(super) before_pause: AgState,
    pub(super) stop: bool,
    pub(super) abort: bool,
    pub(super) dither: Option<(f64, f64)>,
    pub(super) acquisition: Option<AcquisitionResult>,
    pub(super) guiding: Guiding,
    /// The guide frame waiting for its readout wait and correction.
    pub(super) frame: Option<GuideFrame>,
    pub(super) error: Option<GuideError>,
    pub(super) finished: bool,
    /// Acquisition warnings already told as notices.
    pub(super) warned: usize,
    /// The gate every correction passes ([`super::CorrectionGate`]).
    pub gate: super::CorrectionGate,
    /// What has passed it in this OB.
    pub(super) sent: super::Sent,
    /// How guiding rides through faults ([`super::Resilience`]).
    pub resilience: super::Resilience,
}

/// Guiding bookkeeping.
#[derive(Debug, Clone, Default)]
pub(super) struct Guiding {
    pub(super) begun: bool,
    pub(super) loop_closed: bool,
    pub(super) exposure: u32,
    pub(super) start: Option<UtcTime>,
    pub(super) n_frames: usize,
    pub(super) n_lost: usize,
    pub(super) lost_run: usize,
    pub(super) failure: String,
    /// A device or frame fault under way: since when, and the attempts so far.
    pub(super) trouble: Option<(UtcTime, u32, &'static str)>,
    /// Frames without any star: since when.
    pub(super) dark_since: Option<UtcTime>,
    /// Guided frames in a row on which the guide star itself was not measured.
    pub(super) guide_unseen: usize,
    /// The warnings of the guiding phase (the first `MAX_KEPT_WARNINGS`), and how many more.
    pub(super) warnings: Vec<String>,
    pub(super) warnings_dropped: usize,
}

/// Warnings kept in an OB's guiding result.
pub const MAX_KEPT_WARNINGS: usize = 200;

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
            warned: 0,
            gate: super::CorrectionGate::default(),
            sent: super::Sent::default(),
            resilience: super::Resilience::default(),
        }
    }

    /// The science exposures it guides through.
    pub fn plan(&self) -> &GuidePlan {
        &self.plan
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
        // A frame whose pixels do not fill the size it declares (a transfer cut short) is the
        // camera's failure, never the measurement's input.
        let event = match event {
            Event::Frame(f) if f.data.len() != f.nx.saturating_mul(f.ny) => {
                Event::DeviceError(ag_devices::DeviceError {
                    device: "camera",
                    reason: format!(
                        "a frame of {} pixels where its size says {} x {}: cut short",
                        f.data.len(),
                        f.nx,
                        f.ny
                    ),
                })
            }
            e => e,
        };
        match event {
            Event::Command(c) => self.command(c, tcs, &mut out),
            Event::Start if self.state == AgState::Idle => self.start(tcs, &mut out),
            Event::Start => {
                out.push(Output::Notice(Notice::Warning { message: "Start ignored: the OB has begun".into() }))
            }
            answer => {
                let pending = std::mem::replace(&mut self.pending, Pending::None);
                if pending == Pending::None {
                    out.push(Output::Notice(Notice::Warning {
                        message: format!("an answer ({}) came with no action in flight: ignored", event_name(&answer)),
                    }));
                } else {
                    self.answer(pending, answer, tcs, &mut out);
                }
            }
        }
        out
    }

    pub(super) fn set_state(&mut self, to: AgState, reason: impl Into<String>, out: &mut Vec<Output>) {
        if to != self.state {
            out.push(Output::Notice(Notice::StateChanged { from: self.state, to, reason: reason.into() }));
            self.state = to;
        }
    }

    pub(super) fn request(&mut self, pending: Pending, r: Request, out: &mut Vec<Output>) {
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
        // The acquisition's warnings as they arise (the result keeps them all too).
        let warnings = match &step {
            AcqStep::Finished(a) => a.warnings.as_slice(),
            _ => self.mode.warnings(),
        };
        for w in warnings.iter().skip(self.warned) {
            out.push(Output::Notice(Notice::Warning { message: w.clone() }));
        }
        self.warned = self.warned.max(warnings.len());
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
                match self.gate.pass(&mut self.sent, dx_arcsec, dy_arcsec, drot_deg) {
                    Ok(()) => {
                        self.request(Pending::AcqOffset { drot_deg }, Request::Offset { dx_arcsec, dy_arcsec }, out)
                    }
                    Err(why) => self.gate_refused("move", why, tcs, out),
                }
            }
            AcqStep::Trim(c) => match self.gate.pass(&mut self.sent, c.dx_arcsec, c.dy_arcsec, c.drot_deg) {
                Ok(()) if self.guiding.loop_closed => self.request(Pending::AcqTrim, Request::Guide(c), out),
                Ok(()) => self.request(Pending::AcqTrimLoop(c), Request::SetGuiding(true), out),
                Err(why) => self.gate_refused("trim", why, tcs, out),
            },
            AcqStep::Finished(acq) => {
                let success = acq.success;
                let why = if success { String::new() } else { acq.failure.clone() };
                self.acquisition = Some(acq);
                if !success {
                    self.set_state(AgState::Failed, format!("acquisition failed: {why}"), out);
                    self.end(tcs, out);
                } else if self.abort || self.stop {
                    self.end(tcs, out);
                } else if self.state == AgState::Paused {
                    // The frame exposed before the pause converged: nothing moves until resumed.
                    self.before_pause = AgState::Acquired;
                    if self.auto_guide {
                        self.held = Some(Held::CloseLoop);
                    }
                    out.push(Output::Notice(Notice::Warning {
                        message: "acquisition converged while paused; guiding waits for resume".into(),
                    }));
                } else if self.auto_guide {
                    self.set_state(AgState::Acquired, "acquisition converged", out);
                    self.close_loop(out);
                } else {
                    self.set_state(AgState::Acquired, "acquisition converged; waiting for start_guiding", out);
                }
            }
        }
    }

    /// An acquisition move or trim the gate refused: never sent, the mode hears it as refused.
    fn gate_refused(&mut self, what: &str, why: String, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        out.push(Output::Notice(Notice::Warning {
            message: format!("correction gate refused an acquisition {what}: {why}"),
        }));
        let refused = ag_devices::DeviceError { device: "correction gate", reason: why };
        let step = self.mode.acquisition(AcqInput::Moved(Err(refused)), tcs);
        self.acq_step(step, tcs, out);
    }

    /// Acquisition ends by command: the mode's rows kept, its result recorded, the OB ended.
    pub(super) fn cancel_acquisition(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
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

    pub(super) fn close_loop(&mut self, out: &mut Vec<Output>) {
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
            (Pending::AcqTrimLoop(c), Event::Done) => {
                self.guiding.loop_closed = true;
                self.request(Pending::AcqTrim, Request::Guide(c), out)
            }
            (Pending::AcqOffset { .. } | Pending::AcqRotate | Pending::AcqTrim, Event::Done) => {
                let step = self.mode.acquisition(AcqInput::Moved(Ok(())), tcs);
                self.acq_step(step, tcs, out);
            }
            (
                Pending::AcqOffset { .. } | Pending::AcqRotate | Pending::AcqTrimLoop(_) | Pending::AcqTrim,
                Event::DeviceError(e),
            ) => {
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
            (Pending::GuideExpose, Event::Frame(f)) => self.guide_frame_arrived(f, tcs, out),
            (Pending::GuideExpose, Event::DeviceError(e)) => self.camera_failed(&e.reason, tcs, out),
            (Pending::GuideRetry, Event::Timer) => self.next_guide_frame(tcs, out),
            (Pending::GuideSend, Event::DeviceError(e)) => self.correction_refused(&e.reason, tcs, out),
            (Pending::GuideWait, Event::Timer) => {
                let Some(g) = self.frame.as_ref() else { return self.next_guide_frame(tcs, out) };
                match g.correction {
                    Some(c) => match self.gate.pass(&mut self.sent, c.dx_arcsec, c.dy_arcsec, c.drot_deg) {
                        Ok(()) => self.request(Pending::GuideSend, Request::Guide(c), out),
                        Err(why) => {
                            // Never sent, and recorded so: nothing applied, the frame refused.
                            if let Some(g) = self.frame.as_mut() {
                                g.correction = None;
                                g.kind = super::GuideFrameKind::Refused;
                                g.row.status = ag_telemetry::FrameStatus::RefusedWild;
                                g.row.applied_dx_arcsec = 0.0;
                                g.row.applied_dy_arcsec = 0.0;
                                g.row.applied_drot_mdeg = 0.0;
                            }
                            self.warn(format!("correction gate refused a guide correction: {why}"), out);
                            self.guide_frame_done(tcs, out)
                        }
                    },
                    None => self.guide_frame_done(tcs, out),
                }
            }
            (Pending::GuideSend, Event::Done) => {
                self.trouble_over("TCS", tcs, out);
                self.guide_frame_done(tcs, out)
            }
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
                // Watchers see a planned dither as any other: dithering, then guiding again.
                self.set_state(
                    AgState::Dithering,
                    format!("planned dither of exposure {k}: ({dx:+.2}, {dy:+.2}) arcsec"),
                    out,
                );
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
    pub(super) fn next_guide_frame(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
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
        let Some(mut g) = self.frame.take() else { return self.next_guide_frame(tcs, out) };
        if let Some(n) = g.notice.take() {
            self.warn(n, out);
        }
        let status = g.row.status;
        // The guide star unmeasured on a guided frame (saturated or flagged: the others carried
        // the frame): said when it starts and when it ends.
        let (guide_unseen, n_stars) = (g.row.snr.is_nan(), g.row.n_stars);
        out.push(Output::Telemetry(Box::new(g.row)));
        match g.kind {
            GuideFrameKind::Guided => {
                self.stars_back(tcs, out);
                self.guiding.lost_run = 0;
                match (guide_unseen, self.guiding.guide_unseen) {
                    (true, 0) => self.warn(
                        format!("guide star not measured (saturated or flagged?): guiding on {n_stars} other stars"),
                        out,
                    ),
                    (false, n) if n > 0 => self.warn(format!("guide star measured again after {n} frames"), out),
                    _ => {}
                }
                self.guiding.guide_unseen = if guide_unseen { self.guiding.guide_unseen + 1 } else { 0 };
            }
            GuideFrameKind::Refused => {
                self.stars_back(tcs, out);
                // Measured, only not sent: the star is there, so the lost run ends.
                self.guiding.n_lost += 1;
                self.guiding.lost_run = 0;
            }
            GuideFrameKind::Lost if status == ag_telemetry::FrameStatus::NoStars => {
                // No star at all: cloud (or a blank frame), not a lost guide star.
                self.guiding.n_lost += 1;
                let now = tcs.time();
                if self.guiding.dark_since.is_none() {
                    self.guiding.dark_since = Some(now);
                    self.warn(
                        "no star on the guide frame: possible cloud; corrections paused, exposing on".into(),
                        out,
                    );
                }
                let dark = self.guiding.dark_since.map_or(0.0, |since| elapsed(&now, &since));
                if dark > self.resilience.dark_timeout_s {
                    self.guiding.failure = format!("no star on any guide frame for {dark:.0} s (cloud?)");
                    self.warn(self.guiding.failure.clone(), out);
                    self.set_state(AgState::Failed, self.guiding.failure.clone(), out);
                    return self.end(tcs, out);
                }
                return self.next_guide_frame(tcs, out);
            }
            GuideFrameKind::Lost => {
                self.stars_back(tcs, out);
                self.guiding.n_lost += 1;
                self.guiding.lost_run += 1;
                if self.guiding.lost_run >= self.mode.max_lost_frames() {
                    self.guiding.failure = self.mode.lost_message(self.guiding.lost_run);
                    self.warn(self.guiding.failure.clone(), out);
                    return self.end(tcs, out);
                }
            }
        }
        self.next_guide_frame(tcs, out);
    }

    /// A guide frame from the camera: measured, or an unusable one skipped.
    fn guide_frame_arrived(&mut self, f: ag_devices::Frame, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        match self.mode.guide_frame(f, self.guiding.exposure) {
            Ok(g) => {
                self.trouble_over("camera", tcs, out);
                self.guiding.n_frames += 1;
                self.frame = Some(g);
                let wait = self.mode.frame_overhead_s();
                self.request(Pending::GuideWait, Request::Wait(wait), out);
            }
            Err(e) => {
                if self.trouble("frame", &e.to_string(), tcs, out) {
                    self.next_guide_frame(tcs, out);
                }
            }
        }
    }

    /// The camera failed a guide exposure: retried after a backoff.
    fn camera_failed(&mut self, reason: &str, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if self.trouble("camera", reason, tcs, out) {
            let n = self.guiding.trouble.map_or(1, |t| t.1);
            let wait = self.resilience.backoff_s(n);
            self.request(Pending::GuideRetry, Request::Wait(wait), out);
        }
    }

    /// The TCS refused or failed a guide correction: not applied, recorded so, and taken back
    /// out of the gate's totals.
    fn correction_refused(&mut self, reason: &str, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if let Some(g) = self.frame.as_mut() {
            if let Some(c) = g.correction.take() {
                self.sent.dx_arcsec -= c.dx_arcsec;
                self.sent.dy_arcsec -= c.dy_arcsec;
                self.sent.drot_deg -= c.drot_deg;
            }
            g.row.applied_dx_arcsec = 0.0;
            g.row.applied_dy_arcsec = 0.0;
            g.row.applied_drot_mdeg = 0.0;
        }
        if self.trouble("TCS", reason, tcs, out) {
            self.guide_frame_done(tcs, out);
        } else if let Some(g) = self.frame.take() {
            out.push(Output::Telemetry(Box::new(g.row)));
        }
    }

    /// A warning while guiding: a notice, and kept for the OB's guiding result (the first
    /// [`MAX_KEPT_WARNINGS`], then a count).
    fn warn(&mut self, message: String, out: &mut Vec<Output>) {
        let w = &mut self.guiding.warnings;
        if w.len() < MAX_KEPT_WARNINGS {
            w.push(message.clone());
        } else {
            self.guiding.warnings_dropped += 1;
        }
        out.push(Output::Notice(Notice::Warning { message }));
    }

    /// A device or frame fault while guiding ([`super::Resilience`]): a warning, and whether to
    /// go on (false: it has lasted too long and the OB is ending, failed).
    fn trouble(&mut self, source: &'static str, reason: &str, tcs: &dyn Tcs, out: &mut Vec<Output>) -> bool {
        let now = tcs.time();
        let (since, n, _) = self.guiding.trouble.unwrap_or((now, 0, source));
        let n = n + 1;
        self.guiding.trouble = Some((since, n, source));
        let lasted = elapsed(&now, &since);
        let limit = self.resilience.device_timeout_s;
        if lasted > limit {
            self.guiding.failure = format!("{source}: {reason}: still failing after {lasted:.0} s ({n} attempts)");
            self.warn(self.guiding.failure.clone(), out);
            self.set_state(AgState::Failed, self.guiding.failure.clone(), out);
            self.end(tcs, out);
            return false;
        }
        self.warn(
            format!("{source}: {reason}: no correction sent; attempt {n}, going on (the OB ends after {limit:.0} s of this)"),
            out,
        );
        true
    }

    /// A fault of `source` is over, if one was under way: say so.
    fn trouble_over(&mut self, source: &'static str, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if let Some((since, n, s)) = self.guiding.trouble {
            // A frame that works ends a camera or frame fault; a correction taken ends a TCS one.
            if s == source || (source == "camera" && s == "frame") {
                self.guiding.trouble = None;
                self.warn(format!("{s}: back after {n} failed attempts ({:.0} s)", elapsed(&tcs.time(), &since)), out);
            }
        }
    }

    /// Stars seen again after frames without any: say so.
    fn stars_back(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
        if let Some(since) = self.guiding.dark_since.take() {
            let msg = format!("stars back after {:.0} s without any; guiding resumes", elapsed(&tcs.time(), &since));
            self.warn(msg, out);
        }
    }

    /// End the OB: open the loop if it is closed, then finish.
    pub(super) fn end(&mut self, tcs: &dyn Tcs, out: &mut Vec<Output>) {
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
                        handed_over_after_move: false,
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
            let mut warnings = std::mem::take(&mut self.guiding.warnings);
            if self.guiding.warnings_dropped > 0 {
                warnings.push(format!("... and {} more warnings", self.guiding.warnings_dropped));
            }
            Some(GuidingResult {
                n_frames: self.guiding.n_frames,
                n_lost: self.guiding.n_lost,
                failure,
                guide_star: self.mode.guide_star_id(),
                warnings,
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
        Pending::AcqTrimLoop(_) => "closing the guide loop for an acquisition trim",
        Pending::AcqTrim => "an acquisition trim",
        Pending::LoopClose => "closing the guide loop",
        Pending::DitherOpen { .. } => "suspending guiding for a dither",
        Pending::DitherMove => "dithering",
        Pending::DitherClose => "resuming guiding after a dither",
        Pending::EphemerisMove => "following the ephemeris",
        Pending::GuideRetry => "the wait before a camera retry",
        Pending::GuideWait => "the readout wait",
        Pending::GuideSend => "sending the guide correction",
        Pending::LoopOpen => "opening the guide loop",
    }
}
