//! The MOS autoguider on the engine: acquisition with the spiral search, guiding on every
//! fibre that shows its star.

use ag_catalog::GaiaStar;
use ag_devices::{Camera, Clock, DeviceError, Frame, GuideCorrection, Tcs};

use super::{solve_mos, spiral, FibreCalibration, MosConfig, MosPlan, MosSolution, NO_STARS_IN_FIBRES};
use crate::algorithms::{CorrectionLimits, DriftIntegral};
use crate::context::{frame_context, FrameContext};
use crate::engine::{
    drive, AcqInput, AcqStep, AcquisitionLog, ConeQuery, Engine, GuideFrame, GuideFrameKind, GuidePlan, ModeLogic,
};
use crate::error::{invalid, Result};
use crate::lifu::{median, AcquisitionResult, GuidingResult};
use crate::seeing::follow_fwhm;
use crate::telemetry::{FrameStatus, Mode, Phase, TelemetryRow};
use ag_astrometry::InstrumentProfile;

/// The widest filter FWHM guiding follows the seeing to, in fibre radii: the fibre's sky is
/// measured outside 1.5 FWHM of the star and needs a quarter of the fibre
/// (`ag_imaging::measure_fibres`), so a centred star leaves none beyond 0.577 radii.
pub const FOLLOW_MAX_FIBRE_RADII: f64 = 0.55;

/// What acquisition waits for after asking the telescope to move.
#[derive(Debug, Clone, Default)]
enum AcqWait {
    #[default]
    Nothing,
    /// A step of the spiral search, to this place (arcsec).
    Spiral((f64, f64)),
    /// A correction, with the frame's row (recorded once the move is done).
    /// `trim`: sent to the guide loop (the row records the correction sent, as guiding's do),
    /// not as an offset.
    Correction { row: Box<TelemetryRow>, pe: (f64, f64, f64), converged: bool, trim: bool },
}

/// Acquisition's state between frames.
#[derive(Debug, Clone, Default)]
struct Acquisition {
    log: AcquisitionLog,
    frames: usize,
    iteration: usize,
    path: std::vec::IntoIter<(f64, f64)>,
    spiral_at: (f64, f64),
    solved: usize,
    lone: usize,
    wait: AcqWait,
}

/// The MOS autoguider. It implements [`ModeLogic`], so an [`Engine`] runs its OBs; `run_ob`
/// does so to the end against devices.
pub struct MosGuider<'a> {
    profile: &'a InstrumentProfile,
    /// Settings.
    pub config: MosConfig,
    /// The fibre calibration in use.
    pub calibration: Vec<FibreCalibration>,
    frame: u32,
    plan: Option<MosPlan>,
    acq: Acquisition,
    /// Guiding: the settings of this OB, the drift integral, the gate.
    guide: Option<(MosConfig, DriftIntegral, CorrectionLimits)>,
    /// The last frame's detail, for a display.
    detail: Option<crate::engine::FrameDetail>,
}

impl<'a> MosGuider<'a> {
    /// A guider with the profile's default calibration.
    pub fn new(profile: &'a InstrumentProfile, config: MosConfig) -> Self {
        MosGuider {
            profile,
            config,
            calibration: super::default_calibration(profile),
            frame: 0,
            plan: None,
            acq: Acquisition::default(),
            guide: None,
            detail: None,
        }
    }

    fn plan(&self) -> &MosPlan {
        self.plan.as_ref().expect("an OB is loaded (MosGuider::engine)")
    }

    /// Load an OB (forgetting the last one's state); the science exposures to guide through.
    fn load(&mut self, plan: &MosPlan) -> GuidePlan {
        self.plan = Some(plan.clone());
        self.acq = Acquisition::default();
        self.guide = None;
        GuidePlan {
            field: plan.field,
            exposures: plan.exposures,
            exposure_s: plan.exposure_s,
            readout_s: plan.readout_s,
            dithers: Vec::new(),
        }
    }

    /// An engine for this OB (guiding starts by itself once acquired when `auto_guide`).
    pub fn engine(&mut self, plan: &MosPlan, auto_guide: bool) -> Engine<&mut Self> {
        let guide_plan = self.load(plan);
        Engine::new(self, guide_plan, auto_guide)
    }

    /// An engine that owns the guider (for a service whose guide thread keeps it).
    pub fn into_engine(mut self, plan: &MosPlan, auto_guide: bool) -> Engine<Self> {
        let guide_plan = self.load(plan);
        Engine::new(self, guide_plan, auto_guide)
    }

    /// Acquire, then guide through the exposures.
    pub fn run_ob(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
        plan: &MosPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> Result<(AcquisitionResult, Option<GuidingResult>)> {
        let mut engine = self.engine(plan, true);
        let out = drive(&mut engine, tcs, camera, clock, None, record)?;
        Ok((out.acquisition, out.guiding))
    }

    fn context_of(&mut self, frame: &Frame) -> Result<FrameContext> {
        self.frame += 1;
        frame_context(&crate::frame::header_of(frame), self.profile, &format!("AG frame {}", self.frame))
    }

    fn row(&self, exposure: u32, phase: Phase, ctx: &FrameContext, sol: &MosSolution) -> TelemetryRow {
        let pe = sol.pointing_error;
        let mut r = TelemetryRow::blank(self.plan().ob_id, Mode::Mos, phase);
        r.exposure = exposure;
        r.frame = self.frame;
        r.time_utc = ctx.conditions.utc.to_iso();
        r.dx_arcsec = pe.map(|p| p.east_arcsec).unwrap_or(f64::NAN);
        r.dy_arcsec = pe.map(|p| p.north_arcsec).unwrap_or(f64::NAN);
        r.drot_mdeg = pe.map(|p| p.pa_deg * 1e3).unwrap_or(f64::NAN);
        r.n_stars = sol.n_matched;
        r.fwhm_arcsec = sol.fwhm_arcsec.unwrap_or(f64::NAN);
        r.transparency = sol.transparency.unwrap_or(f64::NAN);
        r.snr = median(sol.matches.iter().map(|m| m.snr)).unwrap_or(f64::NAN);
        r.status = sol.status.parse().unwrap_or_default();
        r.zd_deg = ctx.zd_deg;
        r.rotator_deg = ctx.rotator_deg;
        r.wind_m_s = ctx.wind_m_s;
        r
    }

    fn solve(&mut self, frame: &Frame, ctx: &FrameContext, t: f64, config: &MosConfig) -> MosSolution {
        let view = crate::lifu::FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: t };
        let sol = solve_mos(self.profile, view, ctx, &self.plan().fibres, &self.calibration, config);
        self.detail = Some(self.detail_of(&sol));
        sol
    }

    /// Every fibre of the OB for a display: its calibrated image, its star's place on the sky
    /// about the field centre, and the measurement when there is one (else the expected place
    /// is the fibre's centre).
    fn detail_of(&self, sol: &MosSolution) -> crate::engine::FrameDetail {
        let plan = self.plan();
        let (a0, d0) = (plan.field.ra_deg.to_radians(), plan.field.dec_deg.to_radians());
        let diameter = self.profile.mos.fibre_diameter_px();
        let fibres = plan
            .fibres
            .iter()
            .filter_map(|f| {
                let cal = self.calibration.iter().find(|c| c.fibre_id == f.fibre_id)?;
                let m = sol.matches.iter().find(|m| m.fibre_id == f.fibre_id);
                // The gnomonic projection about the field centre, North up, East left.
                let (a, d) = (f.star.ra_deg.to_radians(), f.star.dec_deg.to_radians());
                let den = d.sin() * d0.sin() + d.cos() * d0.cos() * (a - a0).cos();
                let xi = d.cos() * (a - a0).sin() / den;
                let eta = (d.sin() * d0.cos() - d.cos() * d0.sin() * (a - a0).cos()) / den;
                Some(crate::engine::FibreMark {
                    fibre_id: f.fibre_id,
                    source_id: f.source_id,
                    ccd_x_px: cal.ccd.x,
                    ccd_y_px: cal.ccd.y,
                    diameter_px: diameter,
                    east_arcsec: xi.to_degrees() * 3600.0,
                    north_arcsec: eta.to_degrees() * 3600.0,
                    x_px: m.map(|m| m.x_px),
                    y_px: m.map(|m| m.y_px),
                    expected_x_px: m.map_or(cal.ccd.x, |m| m.expected_x_px),
                    expected_y_px: m.map_or(cal.ccd.y, |m| m.expected_y_px),
                    flux_adu: m.map(|m| m.flux),
                })
            })
            .collect();
        crate::engine::FrameDetail { frame: self.frame, fibres, ..Default::default() }
    }

    fn result(&mut self, success: bool, iterations: usize, failure: String, tcs: &dyn Tcs) -> AcqStep {
        AcqStep::Finished(self.acq.log.result(success, iterations, failure, tcs))
    }

    fn fail(&mut self, failure: String, tcs: &dyn Tcs) -> AcqStep {
        let it = self.acq.iteration;
        self.result(false, it, failure, tcs)
    }

    fn acquisition_start(&mut self, tcs: &dyn Tcs) -> AcqStep {
        if let Some(seeing) = self.plan().seeing_arcsec.filter(|s| s.is_finite() && *s > 0.1 && *s < 10.0) {
            self.config.detect.fwhm_px =
                seeing * self.profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * self.profile.mos.px_per_mm();
        }
        let c = &self.config;
        let path =
            if c.spiral_step_arcsec > 0.0 { spiral(c.spiral_step_arcsec, c.spiral_max_arcsec) } else { Vec::new() };
        self.acq = Acquisition {
            log: AcquisitionLog::starting(tcs),
            frames: c.max_iterations.max(1) + path.len() + 1,
            path: path.into_iter(),
            ..Acquisition::default()
        };
        self.next_exposure(tcs)
    }

    fn next_exposure(&mut self, tcs: &dyn Tcs) -> AcqStep {
        if self.acq.iteration >= self.acq.frames {
            let it = self.config.max_iterations;
            return self.result(false, it, "acquisition frame limit reached".into(), tcs);
        }
        self.acq.iteration += 1;
        AcqStep::Expose { exposure_s: self.config.acq_exposure_s }
    }

    fn acquisition_frame(&mut self, frame: Frame, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        let ctx = match self.context_of(&frame) {
            Ok(c) => c,
            Err(e) => return (Vec::new(), self.fail(format!("{e:#}"), tcs)),
        };
        let c = self.config.clone();
        let sol = self.solve(&frame, &ctx, c.acq_exposure_s, &c);
        let row = self.row(0, Phase::Acquisition, &ctx, &sol);
        // During the spiral search one star is not enough to hand over: a field star that
        // strays into one fibre would lead the telescope astray; at the right place every
        // fibre shows its star at once.
        let searching = self.acq.spiral_at != (0.0, 0.0) || self.acq.lone >= 2;
        let enough = !searching || sol.n_detected >= 2.min(sol.n_reference);
        let Some(pe) = sol.pointing_error.filter(|_| sol.status == "matched" && enough) else {
            return (vec![row], self.search_on(&sol, tcs));
        };
        if searching {
            self.acq.lone = 0;
        }
        if self.acq.spiral_at != (0.0, 0.0) {
            let at = self.acq.spiral_at;
            self.acq
                .log
                .warnings
                .push(format!("spiral search: a star appeared at ({:+.0}, {:+.0}) arcsec; handing over", at.0, at.1));
            self.acq.spiral_at = (0.0, 0.0);
            self.acq.path = Vec::new().into_iter();
        }
        self.acq.log.last = Some((pe.east_arcsec, pe.north_arcsec, pe.pa_deg));
        let size = pe.east_arcsec.hypot(pe.north_arcsec);
        if let Some(why) = AcquisitionLog::offset_refused(size, c.max_offset_arcsec) {
            return (vec![row], self.fail(why, tcs));
        }
        if pe.pa_deg.abs() > c.encoder_fault_deg {
            self.acq.log.warnings.push(format!(
                "frame {}: rotation correction of {:.2} deg: possible rotator-encoder fault",
                self.frame, pe.pa_deg
            ));
        }
        let converged = size < c.converge_arcsec
            && pe.pa_deg.abs() < c.converge_rot_deg
            && sol.rms_arcsec < c.converge_rms_arcsec
            && sol.n_detected >= 2.min(sol.n_reference);
        // One star centred, yet no other fibre lights up although `lone_min_fibres` or more
        // are deployed: it is a field star in a fibre, not a guide star. Search on.
        if sol.n_detected == 1 && sol.n_reference >= c.lone_min_fibres && size < c.converge_arcsec {
            self.acq.lone += 1;
            if self.acq.lone == 2 {
                self.acq.log.warnings.push(format!(
                    "frame {}: one fibre's star is centred but no other fibre shows one: probably a field star; spiral search",
                    self.frame
                ));
            }
        } else if sol.n_detected >= 2 {
            self.acq.lone = 0;
        }
        let rot = if sol.n_detected >= 2 { pe.pa_deg } else { 0.0 };
        let trim =
            pe.east_arcsec.abs().max(pe.north_arcsec.abs()) <= c.acquisition_trim_arcsec && rot.abs() <= c.gate_rot_deg;
        self.acq.wait =
            AcqWait::Correction { row: Box::new(row), pe: (pe.east_arcsec, pe.north_arcsec, rot), converged, trim };
        if trim {
            let sent = GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg: rot };
            return (Vec::new(), AcqStep::Trim(sent));
        }
        let drot_deg = if rot.abs() > 1e-5 { -rot } else { 0.0 };
        (Vec::new(), AcqStep::Move { dx_arcsec: -pe.east_arcsec, dy_arcsec: -pe.north_arcsec, drot_deg })
    }

    /// No usable solution on this frame: walk the spiral, or give up.
    fn search_on(&mut self, sol: &MosSolution, tcs: &dyn Tcs) -> AcqStep {
        if sol.status == "error" {
            return self.fail(sol.message.clone(), tcs);
        }
        if sol.status == "matched" {
            self.acq.log.warnings.push(format!(
                "spiral search: frame {} shows only {} star(s); searching on",
                self.frame, sol.n_detected
            ));
        }
        // No star in any fibre: warn at once, then walk the spiral.
        if self.acq.iteration == 1 {
            self.acq.log.warnings.push(format!("no signal in any fibre: {}", sol.message));
        }
        if self.config.spiral_step_arcsec <= 0.0 {
            return self.fail(format!("{NO_STARS_IN_FIBRES}: {}", sol.message), tcs);
        }
        match self.acq.path.next() {
            Some(p) => {
                let at = self.acq.spiral_at;
                self.acq.wait = AcqWait::Spiral(p);
                AcqStep::Move { dx_arcsec: p.0 - at.0, dy_arcsec: p.1 - at.1, drot_deg: 0.0 }
            }
            None => {
                let why = format!(
                    "no star in any fibre within the {:.0} arcsec spiral search",
                    self.config.spiral_max_arcsec
                );
                self.fail(why, tcs)
            }
        }
    }

    fn acquisition_moved(
        &mut self,
        result: std::result::Result<(), DeviceError>,
        tcs: &dyn Tcs,
    ) -> (Vec<TelemetryRow>, AcqStep) {
        match std::mem::take(&mut self.acq.wait) {
            AcqWait::Spiral(p) => match result {
                Ok(()) => {
                    self.acq.spiral_at = p;
                    (Vec::new(), self.next_exposure(tcs))
                }
                Err(e) => (Vec::new(), self.fail(format!("spiral search: TCS refused: {e}"), tcs)),
            },
            AcqWait::Correction { mut row, pe, converged, trim } => {
                if let Err(e) = result {
                    let what = if trim { "trim" } else { "offset" };
                    return (vec![*row], self.fail(format!("TCS refused the {what}: {e}"), tcs));
                }
                let sign = if trim { 1.0 } else { -1.0 };
                row.applied_dx_arcsec = sign * pe.0;
                row.applied_dy_arcsec = sign * pe.1;
                row.applied_drot_mdeg = sign * pe.2 * 1e3;
                if converged {
                    let it = self.acq.iteration;
                    return (vec![*row], self.result(true, it, String::new(), tcs));
                }
                self.acq.solved += 1;
                if self.acq.solved >= self.config.max_iterations {
                    let why = format!("not converged after {} solved frames", self.acq.solved);
                    return (vec![*row], self.fail(why, tcs));
                }
                (vec![*row], self.next_exposure(tcs))
            }
            AcqWait::Nothing => {
                (Vec::new(), self.fail("the telescope answered a move the AG did not ask for".into(), tcs))
            }
        }
    }

    fn measure_guide_frame(&mut self, frame: Frame, exposure: u32) -> Result<GuideFrame> {
        let ctx = self.context_of(&frame)?;
        let Some((mut c, mut integral, gate)) = self.guide.take() else {
            return Err(invalid!("a guide frame came before guiding began"));
        };
        let sol = self.solve(&frame, &ctx, c.guide_exposure_s, &c);
        let mut row = self.row(exposure, Phase::Guiding, &ctx, &sol);
        // Follow the seeing, as the LIFU guider does: a filter held at the DIMM's 0.52 arcsec
        // masked too little of a 1.0-arcsec star for the fibre's sky, which then took its
        // wings, and the stars were lost for minutes (seed 48 of the paper's MOS OBs). Never
        // wider than `FOLLOW_MAX_FIBRE_RADII` of the fibre: beyond it the star's mask leaves no
        // sky in the fibre, the sky's light is measured as the star's, which widens it, and the
        // filter ran away to 4.6 arcsec (seed 137).
        if let Some(f) = follow_fwhm(c.detect.fwhm_px, sol.matches.iter().map(|m| (m.snr, m.fwhm_px))) {
            c.detect.fwhm_px = f.min(FOLLOW_MAX_FIBRE_RADII * self.profile.mos.fibre_diameter_px() / 2.0);
        }
        let out = match sol.pointing_error.filter(|_| sol.status == "matched") {
            None => GuideFrame { row, correction: None, kind: GuideFrameKind::Lost, notice: None },
            Some(pe) => {
                let rot = if sol.n_detected >= 2 { pe.pa_deg } else { 0.0 };
                let mut corr = GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg: rot };
                if gate.refuses(pe.east_arcsec, pe.north_arcsec, rot) {
                    row.status = FrameStatus::RefusedWild;
                    GuideFrame { row, correction: None, kind: GuideFrameKind::Refused, notice: None }
                } else {
                    // As for LIFU: a slow integral removes the fixed-gain loop's lag behind drifts.
                    integral.apply(pe.east_arcsec, pe.north_arcsec, rot, &mut corr);
                    row.applied_dx_arcsec = corr.dx_arcsec;
                    row.applied_dy_arcsec = corr.dy_arcsec;
                    row.applied_drot_mdeg = corr.drot_deg * 1e3;
                    row.status = FrameStatus::Guiding;
                    GuideFrame { row, correction: Some(corr), kind: GuideFrameKind::Guided, notice: None }
                }
            }
        };
        self.guide = Some((c, integral, gate));
        Ok(out)
    }
}

impl ModeLogic for MosGuider<'_> {
    fn warnings(&self) -> &[String] {
        &self.acq.log.warnings
    }
    fn take_detail(&mut self) -> Option<crate::engine::FrameDetail> {
        self.detail.take()
    }
    fn prepare(&mut self, _tcs: &dyn Tcs) -> Result<Option<ConeQuery>> {
        // The fibre set-up carries the guide stars' astrometry: nothing to look up.
        Ok(None)
    }

    fn catalogue(&mut self, _stars: Vec<GaiaStar>, _tcs: &dyn Tcs) -> Result<()> {
        Err(invalid!("the MOS AG asked for no catalogue"))
    }

    fn acquisition(&mut self, input: AcqInput, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        match input {
            AcqInput::Start => (Vec::new(), self.acquisition_start(tcs)),
            AcqInput::Frame(Ok(f)) => self.acquisition_frame(f, tcs),
            AcqInput::Frame(Err(e)) => (Vec::new(), self.fail(format!("camera: {e}"), tcs)),
            AcqInput::Moved(r) => self.acquisition_moved(r, tcs),
            AcqInput::Cancelled(why) => {
                let rows = match std::mem::take(&mut self.acq.wait) {
                    AcqWait::Correction { row, .. } => vec![*row],
                    _ => Vec::new(),
                };
                (rows, self.fail(why, tcs))
            }
        }
    }

    fn guide_start(&mut self, _tcs: &dyn Tcs) -> Result<()> {
        let c = self.config.clone();
        let integral = DriftIntegral::new(c.drift_gain, c.drift_integral_limit_arcsec, c.drift_integral_limit_rot_deg);
        let gate =
            CorrectionLimits { max_arcsec: c.gate_arcsec, max_rot_deg: c.gate_rot_deg, max_rate_arcsec_per_s: None };
        self.guide = Some((c, integral, gate));
        Ok(())
    }

    fn exposure_start(&mut self, _tcs: &dyn Tcs) -> Result<()> {
        Ok(())
    }

    fn field_for_next_frame(&mut self, _tcs: &dyn Tcs, _exposure_s: f64) -> Result<Option<ag_astrometry::Pointing>> {
        Ok(None)
    }

    fn guide_frame(&mut self, frame: Frame, exposure: u32) -> Result<GuideFrame> {
        self.measure_guide_frame(frame, exposure)
    }

    fn dithered(&mut self) {
        if let Some((_, integral, _)) = self.guide.as_mut() {
            integral.reset();
        }
    }

    fn guide_exposure_s(&self) -> f64 {
        self.guide.as_ref().map_or(self.config.guide_exposure_s, |g| g.0.guide_exposure_s)
    }

    fn set_exposure(&mut self, phase: Phase, seconds: f64) {
        match phase {
            Phase::Acquisition => self.config.acq_exposure_s = seconds,
            Phase::Guiding => {
                self.config.guide_exposure_s = seconds;
                if let Some(g) = self.guide.as_mut() {
                    g.0.guide_exposure_s = seconds;
                }
            }
        }
    }

    fn acquisition_exposure_s(&self) -> f64 {
        self.config.acq_exposure_s
    }

    fn frame_overhead_s(&self) -> f64 {
        self.config.frame_overhead_s
    }

    fn max_lost_frames(&self) -> usize {
        self.config.max_lost_frames
    }

    fn lost_message(&self, n: usize) -> String {
        format!("no star in the fibres for {n} consecutive frames")
    }

    fn guide_star_id(&self) -> i64 {
        self.plan.as_ref().and_then(|p| p.fibres.first()).map(|f| f.source_id).unwrap_or(0)
    }

    fn set_guide_star(&mut self, _source_id: i64) -> std::result::Result<(), String> {
        Err("the MOS AG guides on every fibre's star; exclude fibres instead".into())
    }

    fn exclude_fibres(&mut self, fibres: &[u32]) -> std::result::Result<(), String> {
        let Some(plan) = self.plan.as_ref() else { return Err("no OB loaded".into()) };
        let unknown: Vec<u32> =
            fibres.iter().copied().filter(|f| !plan.fibres.iter().any(|t| t.fibre_id == *f)).collect();
        if !unknown.is_empty() {
            return Err(format!("fibres {unknown:?} are not deployed in this OB"));
        }
        if plan.fibres.iter().all(|t| fibres.contains(&t.fibre_id)) {
            return Err("that would exclude every deployed fibre".into());
        }
        self.config.exclude = fibres.to_vec();
        if let Some(g) = self.guide.as_mut() {
            g.0.exclude = fibres.to_vec();
        }
        Ok(())
    }
}
