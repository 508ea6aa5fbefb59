//! What a mode (LIFU, MOS) contributes to the engine: how a frame is solved, when acquisition
//! has converged, how a guide frame becomes a correction.

use ag_astrometry::Pointing;
use ag_catalog::GaiaStar;
use ag_devices::{DeviceError, Frame, GuideCorrection, Tcs};

use super::ConeQuery;
use crate::error::Result;
use crate::lifu::AcquisitionResult;
use crate::telemetry::{Phase, TelemetryRow};

/// What a mode's acquisition wants next.
#[derive(Debug, Clone, PartialEq)]
// One value per step, moved at once: boxing the large variant would buy nothing.
#[allow(clippy::large_enum_variant)]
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
    /// Send the measured error to the TCS's guide loop as a guide correction (closing the loop
    /// first if it is open), which the TCS integrates at its own gain as in guiding: the paper's
    /// MOS acquisition is its guiding loop, repeated until it converges (section 3.5). No offset,
    /// no settling. The mode is told with [`AcqInput::Moved`].
    Trim(ag_devices::GuideCorrection),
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

/// What every acquisition keeps for its result: when it began, its warnings, the last measured
/// error and the first frame's context and solution (LIFU: the finding chart).
#[derive(Debug, Clone, Default)]
pub struct AcquisitionLog {
    /// When the first exposure was asked for.
    pub t_start: Option<ag_astrometry::UtcTime>,
    /// Warnings so far.
    pub warnings: Vec<String>,
    /// Last measured pointing error (arcsec East, North) and PA error (deg).
    pub last: Option<(f64, f64, f64)>,
    /// The first frame's context and solution.
    pub first: Option<(crate::context::FrameContext, crate::lifu::Solution)>,
    /// Acquisition ends on a move, unconfirmed (see `AcquisitionResult::handed_over_after_move`).
    pub handed_over_after_move: bool,
}

impl AcquisitionLog {
    /// A log starting now.
    pub fn starting(tcs: &dyn Tcs) -> Self {
        AcquisitionLog { t_start: Some(tcs.time()), ..Default::default() }
    }

    /// Why an offset of `size` arcsec is refused, when it is beyond `max` (or not finite): the
    /// AG never moves the telescope further than its limit on one frame's word.
    pub fn offset_refused(size: f64, max: f64) -> Option<String> {
        (size > max || !size.is_finite())
            .then(|| format!("solution asks for a {size:.0} arcsec offset, beyond the {max:.0} arcsec limit: refused"))
    }

    /// The acquisition's result (the warnings and the first frame handed over).
    pub fn result(&mut self, success: bool, iterations: usize, failure: String, tcs: &dyn Tcs) -> AcquisitionResult {
        let t_start = self.t_start.unwrap_or_else(|| tcs.time());
        AcquisitionResult {
            success,
            iterations,
            duration_s: tcs.time().seconds_since(&t_start).unwrap_or(0.0),
            failure,
            warnings: std::mem::take(&mut self.warnings),
            last_error: self.last,
            handed_over_after_move: self.handed_over_after_move,
            first: self.first.take(),
        }
    }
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
    /// Something the operator should know from this frame on (the engine says it as a
    /// warning); `None` mostly.
    pub notice: Option<String>,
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

/// What the last frame showed, for a display (pixels 0-based on the frame as taken: the LIFU AG
/// detector, or the MOS CCD).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FrameDetail {
    /// The frame it belongs to.
    pub frame: u32,
    /// Catalogue stars at their expected pixel, with the measured pixel when matched.
    pub stars: Vec<StarMark>,
    /// Every detection on the frame (x, y px), matched or not (LIFU acquisition frames).
    pub detected: Vec<(f64, f64)>,
    /// LIFU guiding: the guide star and the guide pixel it is kept on.
    pub guide: Option<GuideMark>,
    /// MOS: the fibres.
    pub fibres: Vec<FibreMark>,
    /// LIFU: the detector's light-sensitive region [x0, y0, x1, y1) px (the overscan outside).
    pub valid: Option<[f64; 4]>,
    /// LIFU guiding: how far a fixed star moves on the detector (px) per arcsec of pointing
    /// offset, `[[dx/dEast, dx/dNorth], [dy/dEast, dy/dNorth]]`, from the frame's astrometry at
    /// the guide star (what turns sky offsets into detector pixels and back).
    pub px_per_arcsec: Option<[[f64; 2]; 2]>,
}

/// A catalogue star on a frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StarMark {
    /// Gaia source id.
    pub source_id: i64,
    /// Measured pixel (none: not found).
    pub x_px: Option<f64>,
    /// See `x_px`.
    pub y_px: Option<f64>,
    /// Expected pixel for the demanded pointing.
    pub expected_x_px: f64,
    /// See `expected_x_px`.
    pub expected_y_px: f64,
}

/// The LIFU guide star on a guide frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GuideMark {
    /// Gaia source id.
    pub source_id: i64,
    /// Measured pixel (none: lost).
    pub x_px: Option<f64>,
    /// See `x_px`.
    pub y_px: Option<f64>,
    /// The guide pixel: where the star belongs when the target is on the central fibre.
    pub guide_x_px: f64,
    /// See `guide_x_px`.
    pub guide_y_px: f64,
    /// Its measured flux (ADU above the sky; none: lost).
    pub flux_adu: Option<f64>,
}

/// A MOS guide fibre on a frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FibreMark {
    /// Fibre number.
    pub fibre_id: u32,
    /// Its guide star.
    pub source_id: i64,
    /// The fibre image's centre on the CCD (calibration, px).
    pub ccd_x_px: f64,
    /// See `ccd_x_px`.
    pub ccd_y_px: f64,
    /// The fibre core's diameter on the CCD (px).
    pub diameter_px: f64,
    /// The fibre's star on the sky from the field centre (arcsec East, North; tangent plane).
    pub east_arcsec: f64,
    /// See `east_arcsec`.
    pub north_arcsec: f64,
    /// Measured centroid (none: no star found).
    pub x_px: Option<f64>,
    /// See `x_px`.
    pub y_px: Option<f64>,
    /// Where the star should be for the demanded pointing (px).
    pub expected_x_px: f64,
    /// See `expected_x_px`.
    pub expected_y_px: f64,
    /// Its measured flux (ADU above the sky; none: no star found).
    pub flux_adu: Option<f64>,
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
    /// The acquisition's warnings so far.
    fn warnings(&self) -> &[String];
    /// The last frame's detail for a display, taken (none when the mode keeps none).
    fn take_detail(&mut self) -> Option<FrameDetail> {
        None
    }
}

impl<T: ModeLogic + ?Sized> ModeLogic for &mut T {
    fn warnings(&self) -> &[String] {
        (**self).warnings()
    }
    fn take_detail(&mut self) -> Option<FrameDetail> {
        (**self).take_detail()
    }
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
