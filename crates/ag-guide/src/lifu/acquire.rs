//! LIFU acquisition, one frame at a time: the sparse-field check (and its offset to a richer
//! field), then solve, offset and rotate until the error is below the convergence limits,
//! lengthening the exposure when stars are missing (clouds) and once close to the target.

use ag_astrometry::{FrameAstrometry, UtcTime};
use ag_devices::{DeviceError, Frame, Tcs};

use super::guider::{dithered, AcquisitionResult, LifuGuider};
use super::solve::{median, FrameView, PointingError, RefStar, Solution};
use crate::algorithms::RotationKalman;
use crate::engine::{AcqStep, AcquisitionLog};
use crate::error::Result;
use crate::telemetry::{Phase, TelemetryRow};

/// What acquisition waits for after asking the telescope to move.
#[derive(Debug, Clone, Default)]
pub(super) enum AcqWait {
    #[default]
    Nothing,
    /// The offset to a richer field of a sparse one: (dx, dy, stars here, stars there).
    Sparse(f64, f64, usize, usize),
    /// A correction, with the frame's row (recorded once the move is done), its verdict, the
    /// move sent (arcsec E, N), the frame's mid-exposure and whether its rotation move was
    /// small enough for the drift estimate.
    Correction {
        row: Box<TelemetryRow>,
        pe: (f64, f64, f64),
        converged: bool,
        moved: (f64, f64),
        mid: UtcTime,
        clean: bool,
        /// The rotator move sent (deg).
        drot: f64,
    },
    /// The blind offset back from the sparse-field offset.
    Back,
}

/// Acquisition's state between frames.
#[derive(Debug, Clone, Default)]
pub(super) struct Acquisition {
    pub(super) log: AcquisitionLog,
    pub(super) exposure: f64,
    pub(super) sparse: (f64, f64),
    pub(super) ambiguous: usize,
    pub(super) close: bool,
    pub(super) iteration: usize,
    pub(super) t_exp: f64,
    pub(super) wait: AcqWait,
    /// Since when the longest exposures have shown no stars (waiting for a cloud to pass).
    pub(super) cloud_since: Option<UtcTime>,
    pub(super) drift: DriftLead,
    pub(super) pa: PaFilter,
}

/// The PA error as acquisition follows it from frame to frame (the improved AG): a Kalman
/// filter ([`RotationKalman`], in deg of PA) predicted by the rotator moves sent and updated by
/// each matched frame's PA and its sigma from the fit; the frame's pointing error is then taken
/// at the filtered PA, its translation moved along the fit's own coupling
/// ([`PointingError::at_pa`]). One frame of a sparse field knows the rotation poorly, and the
/// LIFU centre's 94 mm from the AG detector turns that into the target's error (10 mdeg, 0.29
/// arcsec); the frames of one acquisition share the rotator, so their PA errors differ only by
/// what was sent. The filter's 4-sigma gate keeps a misidentified frame's rotation out.
#[derive(Debug, Clone, Default)]
pub(super) struct PaFilter {
    k: RotationKalman,
    /// The last update's mid-exposure.
    last: Option<UtcTime>,
    /// Rotator moves sent since (deg).
    sent: f64,
    /// The last frame's stars' shared error as a PA variance (deg^2): what no number of frames
    /// of the same stars averages away.
    shared_deg2: f64,
}

impl PaFilter {
    /// The rotator's accuracy the AG assumes, 1 sigma as a fraction of the move. ILLUSTRATIVE
    /// (no measurement at hand; the twin's rotator moves exactly).
    pub(super) const MOVE_SIGMA_FRACTION: f64 = 0.01;

    /// A frame's pointing error `pe` at `mid`, at the filtered PA; `q_deg2_per_s`: the PA's
    /// random walk (deg^2/s). Without a usable sigma the frame's own.
    pub(super) fn filter(&mut self, pe: PointingError, mid: UtcTime, q_deg2_per_s: f64) -> PointingError {
        let var = pe.pa_sigma_deg.powi(2);
        if !(var.is_finite() && var > 0.0 && pe.pa_deg.is_finite()) {
            return pe;
        }
        let dt = self.last.and_then(|t| mid.seconds_since(&t).ok()).unwrap_or(0.0).max(0.0);
        // Sending d turns the PA error by d (sending -error removes it).
        let grown = q_deg2_per_s.max(0.0) * dt + (Self::MOVE_SIGMA_FRACTION * self.sent).powi(2);
        self.k.predict(-self.sent, grown, 1.0);
        self.sent = 0.0;
        self.last = Some(mid);
        self.k.update(pe.pa_deg, var);
        pe.at_pa(self.k.rotation(), self.k.variance().sqrt())
    }

    /// The filtered PA's 1 sigma (deg), once a frame has been taken.
    pub(super) fn sigma_deg(&self) -> Option<f64> {
        let moved = (Self::MOVE_SIGMA_FRACTION * self.sent).powi(2);
        self.k.initialised().then(|| (self.k.variance() + moved + self.shared_deg2).sqrt())
    }

    /// The stars of the frame just filtered share an error of `sigma_px` each: their fit's PA
    /// is that much less certain than the frames' average says (the sigma handed to guiding).
    pub(super) fn shared(&mut self, matches: &[super::solve::MatchRow], sigma_px: f64) {
        let pairs: Vec<ag_match::PointPair> = matches
            .iter()
            .map(|m| {
                let w = 2.0 / (m.err_px.0.powi(2) + m.err_px.1.powi(2));
                let (x, y) = (m.expected_x_px, m.expected_y_px);
                ag_match::PointPair { rx: x, ry: y, mx: x, my: y, wx: w, wy: w }
            })
            .filter(|p| p.wx.is_finite() && p.wx > 0.0)
            .collect();
        let v = crate::algorithms::systematic_rotation_variance(&pairs, &vec![true; pairs.len()], sigma_px);
        self.shared_deg2 = if v.is_finite() { v.to_degrees().to_degrees() } else { 0.0 };
    }

    /// A rotator move of `drot_deg` was made.
    pub(super) fn sent(&mut self, drot_deg: f64) {
        if drot_deg.is_finite() {
            self.sent += drot_deg;
        }
    }
}

/// A correction as the drift estimate keeps it (see [`DriftLead`]'s `last`).
type Sent = (UtcTime, (f64, f64), (f64, f64), bool);

/// The tracking drift as acquisition sees it: what each correction left, over time.
#[derive(Debug, Clone, Default)]
pub(super) struct DriftLead {
    /// The last correction: its frame's mid-exposure, the error measured there (E, N), the move
    /// sent after it (E, N) and whether its rotation move was small.
    last: Option<Sent>,
    /// Residuals summed (arcsec E, N) over this much time (s).
    residual: (f64, f64),
    time_s: f64,
    /// The last cycle (s).
    cycle_s: f64,
}

impl DriftLead {
    /// A rotation move of this much (deg) moves the LIFU's error by up to 0.14 arcsec at its
    /// 94 mm from the axis: larger ones leave a residual that is not drift.
    const CLEAN_ROT_DEG: f64 = 0.005;

    /// A frame measured `m` at `mid`: what the last correction left is drift.
    fn observe(&mut self, mid: UtcTime, m: (f64, f64)) {
        let Some((t0, m0, moved, clean)) = self.last else { return };
        let Ok(dt) = mid.seconds_since(&t0) else { return };
        if clean && dt > 0.0 {
            self.residual.0 += m.0 - m0.0 - moved.0;
            self.residual.1 += m.1 - m0.1 - moved.1;
            self.time_s += dt;
            self.cycle_s = dt;
        }
    }

    /// The drift expected over one more cycle (arcsec E, N), if at least `min` and clamped
    /// to `limit` per axis; none before an estimate.
    fn lead(&self, min: f64, limit: f64) -> (f64, f64) {
        if !(min > 0.0 && self.time_s > 0.0) {
            return (0.0, 0.0);
        }
        let l = (self.residual.0 / self.time_s * self.cycle_s, self.residual.1 / self.time_s * self.cycle_s);
        if l.0.hypot(l.1) < min || !l.0.is_finite() || !l.1.is_finite() {
            return (0.0, 0.0);
        }
        (l.0.clamp(-limit, limit), l.1.clamp(-limit, limit))
    }

    /// The correction after the frame of `mid` (which measured `m`) moved the telescope by
    /// `moved`; `clean`: with a rotation move below [`Self::CLEAN_ROT_DEG`].
    fn sent(&mut self, mid: UtcTime, m: (f64, f64), moved: (f64, f64), clean: bool) {
        self.last = Some((mid, m, moved, clean));
    }
}

/// How much the direction of North turns (deg) between the field's centre at declination
/// `dec_deg` and a point `east_arcsec` East of it: E tan(dec), to first order in E (the
/// meridians converge towards the pole). The telescope holds the field's PA about where it
/// points; a frame taken `east_arcsec` East of the field, measured against the field's own
/// prediction, shows the rotator's error less this, and the offset back takes it away. Without
/// it, a first frame 20 arcsec East at declination 60 deg sends the rotator 9.6 mdeg wrong.
pub(super) fn meridian_convergence_deg(east_arcsec: f64, dec_deg: f64) -> f64 {
    east_arcsec * dec_deg.to_radians().tan() / 3600.0
}

impl LifuGuider<'_> {
    fn acq_result(&mut self, success: bool, iterations: usize, failure: String, tcs: &dyn Tcs) -> AcquisitionResult {
        self.acq.log.result(success, iterations, failure, tcs)
    }

    pub(super) fn fail(&mut self, failure: String, tcs: &dyn Tcs) -> AcqStep {
        let it = self.acq.iteration;
        AcqStep::Finished(self.acq_result(false, it, failure, tcs))
    }

    /// Acquisition begins: the sparse-field check (and its offset), then the first frame.
    pub(super) fn acquisition_start(&mut self, tcs: &dyn Tcs) -> AcqStep {
        self.acq = Acquisition {
            log: AcquisitionLog::starting(tcs),
            exposure: self.first_exposure(tcs),
            ..Acquisition::default()
        };
        // Sparse field: acquire at a nearby offset with more stars, then return blind.
        match self.sparse_offset(tcs, &self.prepared.refs, Some(self.prepared.guide)) {
            Ok(Some((dx, dy, n0, n1))) => {
                self.acq.wait = AcqWait::Sparse(dx, dy, n0, n1);
                return AcqStep::Move { dx_arcsec: dx, dy_arcsec: dy, drot_deg: 0.0 };
            }
            Ok(None) => {}
            Err(e) => self.acq.log.warnings.push(format!("sparse-field check failed: {e:#}")),
        }
        self.next_acquisition_exposure(tcs)
    }

    fn next_acquisition_exposure(&mut self, tcs: &dyn Tcs) -> AcqStep {
        if self.acq.iteration >= self.config.max_iterations {
            self.acq.iteration = self.config.max_iterations;
            return self.fail(format!("not converged after {} frames", self.config.max_iterations), tcs);
        }
        self.acq.iteration += 1;
        // Close to the target, a longer exposure averages down the atmospheric image motion
        // that sets the floor of a single measurement.
        let exposure = self.acq.exposure;
        self.acq.t_exp = if self.acq.close {
            (exposure * self.config.final_exposure_factor).min(self.config.max_acq_exposure_s)
        } else {
            exposure
        };
        AcqStep::Expose { exposure_s: self.acq.t_exp }
    }

    /// An acquisition frame: solve; retry, fail, or move.
    pub(super) fn acquisition_frame(&mut self, frame: Frame, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        let mut ctx = match self.context_of(&frame) {
            Ok(c) => c,
            Err(e) => return (Vec::new(), self.fail(format!("{e:#}"), tcs)),
        };
        let t_exp = self.acq.t_exp;
        let sparse = self.acq.sparse;
        if sparse != (0.0, 0.0) {
            // Where the telescope is meant to point now: the field plus the sparse offset.
            ctx.pointing = dithered(&ctx.pointing, sparse.0, sparse.1);
        }
        let view = FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: t_exp };
        let sol = self.solver.solve(self.profile, view, &ctx, &self.prepared.refs);
        let seen = self.solver.seen.take().unwrap_or_default();
        let mut stars: Vec<crate::engine::StarMark> = sol
            .matches
            .iter()
            .map(|m| crate::engine::StarMark {
                source_id: m.source_id,
                x_px: Some(m.x_px),
                y_px: Some(m.y_px),
                expected_x_px: m.expected_x_px,
                expected_y_px: m.expected_y_px,
            })
            .collect();
        // The catalogue stars expected but not matched, at their expected places.
        for &(source_id, x, y) in &seen.expected {
            if !stars.iter().any(|s| s.source_id == source_id) {
                stars.push(crate::engine::StarMark {
                    source_id,
                    x_px: None,
                    y_px: None,
                    expected_x_px: x,
                    expected_y_px: y,
                });
            }
        }
        self.detail = Some(crate::engine::FrameDetail {
            frame: self.frame,
            stars,
            detected: seen.detected,
            valid: self.valid_region(),
            ..Default::default()
        });
        if self.acq.log.first.is_none() {
            self.acq.log.first = Some((ctx.clone(), sol.clone()));
        }
        let mut row = self.row(0, Phase::Acquisition, &ctx, sol.status);
        row.n_stars = sol.n_matched;
        row.fwhm_arcsec = sol.fwhm_arcsec.unwrap_or(f64::NAN);
        row.transparency = sol.transparency.unwrap_or(f64::NAN);
        row.snr = median(sol.matches.iter().map(|m| m.snr)).unwrap_or(f64::NAN);
        let Some(mut pe) = sol.pointing_error.filter(|_| sol.status == "matched") else {
            return (vec![row], self.unmatched_frame(&sol, tcs));
        };
        if self.config.pa_at_actual_pointing {
            pe.pa_deg += meridian_convergence_deg(pe.east_arcsec, ctx.pointing.dec_deg);
        }
        if self.config.filter_acquisition_pa {
            pe = self.acq.pa.filter(pe, ctx.conditions.utc, self.config.rotation_process_deg2_per_s);
            let sigma_px = self.config.rotation_systematic_arcsec / self.profile.lifu.pixel_scale_arcsec;
            self.acq.pa.shared(&sol.matches, sigma_px);
        }
        let reset = self.config.exposure_reset_stars;
        if reset > 0 && sol.n_matched >= reset {
            self.acq.exposure = self.config.acq_exposure_s;
        }
        self.acq.log.last = Some((pe.east_arcsec, pe.north_arcsec, pe.pa_deg));
        row.dx_arcsec = pe.east_arcsec;
        row.dy_arcsec = pe.north_arcsec;
        row.drot_mdeg = pe.pa_deg * 1e3;
        let size = pe.east_arcsec.hypot(pe.north_arcsec);
        let c = &self.config;
        if let Some(why) = AcquisitionLog::offset_refused(size, c.max_offset_arcsec) {
            return (vec![row], self.fail(why, tcs));
        }
        if pe.pa_deg.abs() > c.encoder_fault_deg {
            self.acq.log.warnings.push(format!(
                "frame {}: rotation correction of {:.2} deg exceeds {:.1} deg: possible rotator-encoder fault",
                self.frame, pe.pa_deg, c.encoder_fault_deg
            ));
        }
        // Without a rotator, rotation cannot be corrected and does not hold convergence back.
        let rot_within = |k: f64| !c.rotator || pe.pa_deg.abs() < k * c.converge_rot_deg;
        let mut converged = size < c.converge_arcsec && rot_within(1.0);
        // Tracking drift during the exposures can hold the error at the limit; from frame
        // `hold_after_frames`, `hold_factor` times the limit is close enough for guiding.
        if !converged
            && self.acq.iteration >= c.hold_after_frames
            && size < c.hold_factor * c.converge_arcsec
            && rot_within(c.hold_factor)
        {
            converged = true;
            self.acq.log.warnings.push(format!(
                "frame {}: error {size:.2} arcsec holds near the {:.2} arcsec limit (drift?); guiding takes over",
                self.frame, c.converge_arcsec
            ));
        }
        if !converged {
            if let Some(why) = self.handover_after_move(&sol, &pe, size) {
                converged = true;
                self.acq.log.handed_over_after_move = true;
                self.acq.log.warnings.push(why);
            }
        }
        let c = &self.config;
        let f = c.close_factor;
        self.acq.close = size < f * c.converge_arcsec && rot_within(f);
        // Apply the correction (the last, small one too: it costs nothing), leading the drift
        // over the next cycle when it is large.
        let drot_deg = if c.rotator && pe.pa_deg.abs() > 1e-5 { -pe.pa_deg } else { 0.0 };
        let mid = ctx.conditions.utc;
        self.acq.drift.observe(mid, (pe.east_arcsec, pe.north_arcsec));
        let lead = if converged {
            (0.0, 0.0)
        } else {
            self.acq.drift.lead(c.drift_lead_min_arcsec, c.drift_lead_limit_arcsec)
        };
        if lead != (0.0, 0.0) {
            self.acq.log.warnings.push(format!(
                "frame {}: leading the tracking drift by ({:+.2}, {:+.2}) arcsec over the next cycle",
                self.frame, lead.0, lead.1
            ));
        }
        let moved = (-pe.east_arcsec - lead.0, -pe.north_arcsec - lead.1);
        let clean = drot_deg.abs() < DriftLead::CLEAN_ROT_DEG;
        self.acq.wait = AcqWait::Correction {
            row: Box::new(row),
            pe: (pe.east_arcsec, pe.north_arcsec, pe.pa_deg),
            converged,
            moved,
            mid,
            clean,
            drot: drot_deg,
        };
        (Vec::new(), AcqStep::Move { dx_arcsec: moved.0, dy_arcsec: moved.1, drot_deg })
    }

    /// A frame without a match: lengthen the exposure, wait for a cloud to pass, look once more
    /// at an ambiguous field, or give up saying why.
    fn unmatched_frame(&mut self, sol: &Solution, tcs: &dyn Tcs) -> AcqStep {
        let exposure = self.acq.exposure;
        let max = self.config.max_acq_exposure_s;
        let ambiguous_again =
            sol.status == "ambiguous" && self.acq.ambiguous > 0 && self.config.lengthen_when_ambiguous;
        match sol.status {
            "ambiguous" if self.acq.ambiguous == 0 => {
                self.acq.ambiguous += 1;
                self.next_acquisition_exposure(tcs)
            }
            "no_stars" | "no_match" | "sparse" if exposure < max => self.lengthen(sol, exposure, max, tcs),
            "ambiguous" if ambiguous_again && exposure < max => self.lengthen(sol, exposure, max, tcs),
            "no_stars" | "no_match" | "sparse" if self.cloud_wait_left(tcs) => {
                // This frame does not count against the iteration limit.
                self.acq.iteration -= 1;
                self.next_acquisition_exposure(tcs)
            }
            "ambiguous" if ambiguous_again && self.cloud_wait_left(tcs) => {
                self.acq.iteration -= 1;
                self.next_acquisition_exposure(tcs)
            }
            _ => {
                let why = match sol.status {
                    "sparse" => format!("sparse field: {}", sol.message),
                    "no_stars" if self.acq.cloud_since.is_some() => format!(
                        "no stars even in {exposure:.0} s exposures for {:.0} s (cloud?): {}",
                        self.config.cloud_wait_s, sol.message
                    ),
                    "no_stars" => format!("no stars even in {exposure:.0} s exposures (cloud?): {}", sol.message),
                    _ => format!("{}: {}", sol.status, sol.message),
                };
                self.fail(why, tcs)
            }
        }
    }

    /// Double the exposure (to `max`) after a frame without a match, saying so.
    fn lengthen(&mut self, sol: &Solution, exposure: f64, max: f64, tcs: &dyn Tcs) -> AcqStep {
        self.acq.log.warnings.push(format!(
            "frame {}: {} ({}); lengthening the exposure to {:.0} s",
            self.frame,
            sol.status,
            sol.message,
            (exposure * 2.0).min(max)
        ));
        self.acq.exposure = (exposure * 2.0).min(max);
        if !self.config.count_unmatched_frames {
            self.acq.iteration -= 1;
        }
        self.next_acquisition_exposure(tcs)
    }

    /// Why this frame's move may end acquisition unconfirmed, if it may (see
    /// [`crate::lifu::HandoverAfterMove`]).
    fn handover_after_move(&self, sol: &Solution, pe: &PointingError, size: f64) -> Option<String> {
        let c = &self.config;
        let h = c.handover_after_move?;
        if sol.n_matched < h.min_stars.max(3) || pe.pa_sigma_deg > 0.1 * c.converge_rot_deg {
            return None;
        }
        let lifu = &self.profile.lifu;
        let lever_arcsec = (lifu.central_fibre_plate.x_mm - lifu.detector.centre_plate.x_mm)
            .hypot(lifu.central_fibre_plate.y_mm - lifu.detector.centre_plate.y_mm)
            * 1000.0
            / self.profile.optics.focal_plane_scale_um_per_arcsec;
        let fit = (sol.rms_arcsec.powi(2) / sol.n_matched as f64
            + (pe.pa_sigma_deg.to_radians() * lever_arcsec).powi(2))
        .sqrt();
        let offset = std::f64::consts::SQRT_2 * (h.offset_sigma_fraction * size + h.offset_sigma_arcsec);
        let predicted = fit.hypot(offset);
        (predicted.is_finite() && predicted < c.converge_arcsec).then(|| {
            format!(
                "frame {}: the {size:.2} arcsec move leaves {predicted:.2} arcsec expected ({} stars; offsets {:.1} % + {:.2} arcsec): handed over to guiding without a confirming frame",
                self.frame,
                sol.n_matched,
                h.offset_sigma_fraction * 100.0,
                h.offset_sigma_arcsec
            )
        })
    }

    /// Whether acquisition may go on waiting for a cloud to pass (the first such frame starts
    /// the wait and says so).
    fn cloud_wait_left(&mut self, tcs: &dyn Tcs) -> bool {
        let wait = self.config.cloud_wait_s;
        if wait.is_nan() || wait <= 0.0 {
            return false;
        }
        let now = tcs.time();
        let Some(since) = self.acq.cloud_since else {
            self.acq.cloud_since = Some(now);
            self.acq.log.warnings.push(format!(
                "frame {}: nothing to match even in {:.0} s exposures (cloud?); waiting up to {wait:.0} s for it to pass",
                self.frame, self.acq.exposure
            ));
            return true;
        };
        now.seconds_since(&since).is_ok_and(|s| s < wait)
    }

    /// The telescope moved (or refused to).
    pub(super) fn acquisition_moved(
        &mut self,
        result: std::result::Result<(), DeviceError>,
        tcs: &dyn Tcs,
    ) -> (Vec<TelemetryRow>, AcqStep) {
        match std::mem::take(&mut self.acq.wait) {
            AcqWait::Sparse(dx, dy, n0, n1) => {
                match result {
                    Ok(()) => {
                        self.acq.sparse = (dx, dy);
                        self.acq.log.warnings.push(format!(
                            "sparse field: {n0} catalogue stars expected on the detector; acquiring at an offset \
                             of ({dx:+.0}, {dy:+.0}) arcsec where {n1} are, then returning blind"
                        ));
                    }
                    Err(e) => self
                        .acq
                        .log
                        .warnings
                        .push(format!("sparse field: the offset to a richer field was refused: {e}")),
                }
                (Vec::new(), self.next_acquisition_exposure(tcs))
            }
            AcqWait::Correction { mut row, pe, converged, moved, mid, clean, drot } => {
                if let Err(e) = result {
                    return (vec![*row], self.fail(format!("TCS refused the offset: {e}"), tcs));
                }
                self.acq.pa.sent(drot);
                row.applied_dx_arcsec = moved.0;
                row.applied_dy_arcsec = moved.1;
                self.acq.drift.sent(mid, (pe.0, pe.1), moved, clean);
                row.applied_drot_mdeg = -pe.2 * 1e3;
                let sparse = self.acq.sparse;
                let step = if converged && sparse != (0.0, 0.0) {
                    self.acq.wait = AcqWait::Back;
                    AcqStep::Move { dx_arcsec: -sparse.0, dy_arcsec: -sparse.1, drot_deg: 0.0 }
                } else if converged {
                    let it = self.acq.iteration;
                    AcqStep::Finished(self.acq_result(true, it, String::new(), tcs))
                } else {
                    self.next_acquisition_exposure(tcs)
                };
                (vec![*row], step)
            }
            AcqWait::Back => match result {
                Ok(()) => {
                    // Unconfirmed: what the return left is seen by the first guide frame.
                    self.acq.log.handed_over_after_move = true;
                    let it = self.acq.iteration;
                    (Vec::new(), AcqStep::Finished(self.acq_result(true, it, String::new(), tcs)))
                }
                Err(e) => {
                    let why = format!("acquired at the sparse-field offset, but the TCS refused the offset back: {e}");
                    (Vec::new(), self.fail(why, tcs))
                }
            },
            AcqWait::Nothing => {
                (Vec::new(), self.fail("the telescope answered a move the AG did not ask for".into(), tcs))
            }
        }
    }

    /// Whether the field is sparse (fewer than `sparse_min_stars` catalogue stars expected on the
    /// detector) and, if so, the telescope offset within `sparse_search_arcsec` (a grid of
    /// `sparse_grid_arcsec`) that puts the most stars there while the guide star stays on the
    /// detector: (dx, dy, stars now, stars there). `None` when the field is not sparse or no
    /// offset does better.
    fn sparse_offset(
        &self,
        tcs: &dyn Tcs,
        refs: &[RefStar],
        guide: Option<usize>,
    ) -> Result<Option<(f64, f64, usize, usize)>> {
        let (cond, field) = self.conditions(tcs)?;
        let geometry = self.profile.lifu.plate_geometry(&self.profile.optics);
        let count = |fa: &FrameAstrometry| self.expected_on_detector(fa, refs, guide);
        let fa0 = FrameAstrometry::new(&cond, &field, &geometry)?;
        let (n0, _) = count(&fa0);
        if n0 >= self.config.sparse_min_stars {
            return Ok(None);
        }
        let step = self.config.sparse_grid_arcsec;
        let k = (self.config.sparse_search_arcsec / step).floor() as i32;
        let mut best: Option<(f64, f64, usize)> = None;
        for i in -k..=k {
            for j in -k..=k {
                let (dx, dy) = (i as f64 * step, j as f64 * step);
                if dx.hypot(dy) > self.config.sparse_search_arcsec || (i, j) == (0, 0) {
                    continue;
                }
                let fa = FrameAstrometry::with_sky(fa0.sky().clone(), &dithered(&field, dx, dy), &geometry)?;
                let (n, guide_ok) = count(&fa);
                let better = best.is_none_or(|b| n > b.2 || (n == b.2 && dx.hypot(dy) < b.0.hypot(b.1)));
                if guide_ok && n > n0 && better {
                    best = Some((dx, dy, n));
                }
            }
        }
        Ok(best.map(|(dx, dy, n)| (dx, dy, n0, n)))
    }

    /// The catalogue stars of `refs` no fainter than `sparse_mag_limit` that fall on the detector
    /// through `fa`, and whether the guide star `guide` (if any) does.
    fn expected_on_detector(&self, fa: &FrameAstrometry, refs: &[RefStar], guide: Option<usize>) -> (usize, bool) {
        let det = &self.profile.lifu.detector;
        let lim = self.config.sparse_mag_limit;
        let on = |r: &RefStar| fa.plate(&r.prepared).map(|p| det.pixel(p)).is_some_and(|p| self.on_detector(p));
        (refs.iter().filter(|r| r.g_mag <= lim && on(r)).count(), guide.is_none_or(|g| on(&refs[g])))
    }

    /// The first acquisition exposure: `short_first_exposure`'s when the catalogue expects
    /// enough stars on the detector, else `acq_exposure_s`.
    fn first_exposure(&self, tcs: &dyn Tcs) -> f64 {
        let c = &self.config;
        let Some((min_stars, seconds)) = c.short_first_exposure else { return c.acq_exposure_s };
        let expected = self.conditions(tcs).ok().and_then(|(cond, field)| {
            let fa =
                FrameAstrometry::new(&cond, &field, &self.profile.lifu.plate_geometry(&self.profile.optics)).ok()?;
            Some(self.expected_on_detector(&fa, &self.prepared.refs, None).0)
        });
        if expected.is_some_and(|n| n >= min_stars) {
            seconds
        } else {
            c.acq_exposure_s
        }
    }

    /// Acquisition ends by command: the row of a frame whose correction was pending is kept.
    pub(super) fn acquisition_cancelled(&mut self, why: String, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        let rows = match std::mem::take(&mut self.acq.wait) {
            AcqWait::Correction { row, .. } => vec![*row],
            _ => Vec::new(),
        };
        (rows, self.fail(why, tcs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(s: f64) -> UtcTime {
        UtcTime::parse_iso("2026-03-10T22:30:00Z").unwrap().plus_seconds(s).unwrap()
    }

    /// Four frames of one acquisition, each measuring the PA error with 5 mdeg noise, the
    /// rotator sent the estimate's opposite each time: over 400 acquisitions the error the last
    /// move leaves is about half the noise with the filter (the mean of four), the noise itself
    /// without. A frame 100 mdeg off (a misidentification) is gated out, and the translation
    /// moves with the PA along the frame's coupling.
    #[test]
    fn the_pa_filter_averages_the_frames_of_one_acquisition() {
        let mut rng = 0x2545_f491_4f6c_dd1d_u64;
        let mut normal = || crate::algorithms::test_normal(&mut rng);
        let sigma = 5e-3;
        let pe = |pa: f64| PointingError {
            east_arcsec: 0.0,
            north_arcsec: 0.0,
            pa_deg: pa,
            pa_sigma_deg: sigma,
            translation_per_pa: (10.0, -28.0),
        };
        let (mut raw, mut filtered) = (0.0, 0.0);
        for _ in 0..400 {
            let (mut truth_raw, mut truth_f) = (0.15, 0.15);
            let mut f = PaFilter::default();
            for frame in 0..4 {
                let noise = sigma * normal();
                truth_raw -= truth_raw + noise;
                let est = f.filter(pe(truth_f + noise), at(30.0 * frame as f64), 0.0);
                f.sent(-est.pa_deg);
                truth_f -= est.pa_deg;
            }
            raw += truth_raw * truth_raw / 400.0;
            filtered += truth_f * truth_f / 400.0;
        }
        let (raw, filtered) = (raw.sqrt(), filtered.sqrt());
        assert!((raw / sigma - 1.0).abs() < 0.15, "raw {raw}");
        // The first frame carries the large error; the three after it average with it.
        assert!(filtered < 0.6 * sigma && filtered > 0.4 * sigma, "filtered {filtered}, raw {raw}");
        // A wild frame after two good ones: not believed, and the translation moves with the PA.
        let mut f = PaFilter::default();
        f.filter(pe(0.002), at(0.0), 0.0);
        f.filter(pe(-0.001), at(30.0), 0.0);
        let wild = f.filter(pe(0.1), at(60.0), 0.0);
        assert!(wild.pa_deg.abs() < 0.005, "{wild:?}");
        assert!((wild.east_arcsec - 10.0 * (wild.pa_deg - 0.1)).abs() < 1e-9, "{wild:?}");
        assert!((wild.north_arcsec + 28.0 * (wild.pa_deg - 0.1)).abs() < 1e-9, "{wild:?}");
    }

    /// A drift of 18 arcsec/h East (0.005 arcsec/s) over 100-s cycles: each correction leaves
    /// 0.5 arcsec, which the lead then sends ahead; small, unclean or clamped cases as documented.
    #[test]
    fn the_drift_lead_is_what_the_corrections_left_over_one_more_cycle() {
        let mut d = DriftLead::default();
        assert_eq!(d.lead(0.3, 2.0), (0.0, 0.0), "no estimate before a second frame");
        d.sent(at(0.0), (3.0, -1.0), (-3.0, 1.0), true);
        d.observe(at(100.0), (0.5, 0.0));
        let (e, n) = d.lead(0.3, 2.0);
        assert!((e - 0.5).abs() < 1e-9 && n.abs() < 1e-9, "{e} {n}");
        assert_eq!(d.lead(0.6, 2.0), (0.0, 0.0), "below the minimum: no lead");
        assert_eq!(d.lead(0.3, 0.2), (0.2, 0.0), "clamped per axis");
        // After a large rotation move, what is left is not drift: not used.
        let mut r = DriftLead::default();
        r.sent(at(0.0), (3.0, -1.0), (-3.0, 1.0), false);
        r.observe(at(100.0), (2.0, 0.0));
        assert_eq!(r.lead(0.3, 2.0), (0.0, 0.0));
    }
}
