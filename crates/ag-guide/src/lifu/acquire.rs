//! LIFU acquisition, one frame at a time: the sparse-field check (and its offset to a richer
//! field), then solve, offset and rotate until the error is below the convergence limits,
//! lengthening the exposure when stars are missing (clouds) and once close to the target.

use ag_astrometry::FrameAstrometry;
use ag_devices::{DeviceError, Frame, Tcs};

use super::guider::{dithered, AcquisitionResult, LifuGuider};
use super::solve::{median, FrameView, RefStar};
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
    /// A correction, with the frame's row (recorded once the move is done) and its verdict.
    Correction { row: Box<TelemetryRow>, pe: (f64, f64, f64), converged: bool },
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
            exposure: self.config.acq_exposure_s,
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
        let Some(pe) = sol.pointing_error.filter(|_| sol.status == "matched") else {
            let exposure = self.acq.exposure;
            let max = self.config.max_acq_exposure_s;
            let step = match sol.status {
                "no_stars" | "no_match" | "sparse" if exposure < max => {
                    self.acq.log.warnings.push(format!(
                        "frame {}: {} ({}); lengthening the exposure to {:.0} s",
                        self.frame,
                        sol.status,
                        sol.message,
                        (exposure * 2.0).min(max)
                    ));
                    self.acq.exposure = (exposure * 2.0).min(max);
                    self.next_acquisition_exposure(tcs)
                }
                "ambiguous" if self.acq.ambiguous == 0 => {
                    self.acq.ambiguous += 1;
                    self.next_acquisition_exposure(tcs)
                }
                _ => {
                    let why = match sol.status {
                        "sparse" => format!("sparse field: {}", sol.message),
                        "no_stars" => format!("no stars even in {exposure:.0} s exposures (cloud?): {}", sol.message),
                        _ => format!("{}: {}", sol.status, sol.message),
                    };
                    self.fail(why, tcs)
                }
            };
            return (vec![row], step);
        };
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
        let f = c.close_factor;
        self.acq.close = size < f * c.converge_arcsec && rot_within(f);
        // Apply the correction (the last, small one too: it costs nothing).
        let drot_deg = if c.rotator && pe.pa_deg.abs() > 1e-5 { -pe.pa_deg } else { 0.0 };
        self.acq.wait =
            AcqWait::Correction { row: Box::new(row), pe: (pe.east_arcsec, pe.north_arcsec, pe.pa_deg), converged };
        (Vec::new(), AcqStep::Move { dx_arcsec: -pe.east_arcsec, dy_arcsec: -pe.north_arcsec, drot_deg })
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
            AcqWait::Correction { mut row, pe, converged } => {
                if let Err(e) = result {
                    return (vec![*row], self.fail(format!("TCS refused the offset: {e}"), tcs));
                }
                row.applied_dx_arcsec = -pe.0;
                row.applied_dy_arcsec = -pe.1;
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
        let det = &self.profile.lifu.detector;
        let lim = self.config.sparse_mag_limit;
        let count = |fa: &FrameAstrometry| -> (usize, bool) {
            let on = |r: &RefStar| fa.plate(&r.prepared).map(|p| det.pixel(p)).is_some_and(|p| self.on_detector(p));
            (refs.iter().filter(|r| r.g_mag <= lim && on(r)).count(), guide.is_none_or(|g| on(&refs[g])))
        };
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

    /// Acquisition ends by command: the row of a frame whose correction was pending is kept.
    pub(super) fn acquisition_cancelled(&mut self, why: String, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        let rows = match std::mem::take(&mut self.acq.wait) {
            AcqWait::Correction { row, .. } => vec![*row],
            _ => Vec::new(),
        };
        (rows, self.fail(why, tcs))
    }
}
