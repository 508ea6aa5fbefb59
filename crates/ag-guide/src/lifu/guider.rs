//! The LIFU AG loop: acquisition (solve, offset, repeat until converged) and guiding (keep the
//! guide stars on their guide pixels, with rotation from all stars through a Kalman filter and a
//! conditioning monitor), against the device traits only.

use ag_astrometry::{FrameAstrometry, InstrumentProfile, ObservingConditions, PixelXY, PlateXY, Pointing};
use ag_catalog::CatalogueSource;
use ag_devices::{Camera, Clock, ExposeRequest, GuideCorrection, Tcs};
use ag_imaging::{measure_fibres, FibreRegion};
use ag_match::{fit_rigid, PointPair, RigidConfig};
use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;

use super::solve::Solution;
use super::solve::{
    blend_shift_px, centroid_sigma_px, median, pa_rotation_sign, pointing_error_at_target, reference_stars,
    seeing_estimate, usable, FrameView, RefStar, SolveConfig, Solver,
};
use crate::context::{frame_context, FrameContext};
use crate::frame::header_of;
use crate::telemetry::TelemetryRow;

/// How guiding measures the error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Strategy {
    /// The paper's WEAVE algorithm: one guide star, x and y only, guide pixel recomputed per
    /// science exposure.
    Baseline,
    /// All matched stars, rotation through a Kalman filter with a conditioning monitor, guide
    /// positions recomputed every frame.
    Improved,
}

/// LIFU AG settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LifuConfig {
    /// The frame solver.
    pub solve: SolveConfig,
    /// First acquisition exposure (s).
    pub acq_exposure_s: f64,
    /// Longest acquisition exposure when stars are missing (clouds) (s).
    pub max_acq_exposure_s: f64,
    /// Once the error is within 4 x the convergence limits, the next frame is this many times
    /// longer (image motion averages as 1/sqrt(t)).
    pub final_exposure_factor: f64,
    /// Acquisition frames at most.
    pub max_iterations: usize,
    /// Acquisition is done when the pointing error is below this (arcsec)...
    pub converge_arcsec: f64,
    /// ... and the PA error below this (deg).
    pub converge_rot_deg: f64,
    /// Never offset the telescope by more than this (arcsec): a larger solution is refused.
    pub max_offset_arcsec: f64,
    /// A PA correction larger than this (deg) is reported as a possible rotator-encoder fault.
    pub encoder_fault_deg: f64,
    /// Guide exposure (s).
    pub guide_exposure_s: f64,
    /// Camera readout and processing between guide frames (s).
    pub frame_overhead_s: f64,
    /// Guiding strategy.
    pub strategy: Strategy,
    /// Gain the TCS applies to guide corrections (for the rotation filter's prediction).
    pub tcs_gain: f64,
    /// Rotation filter: random-walk process noise (deg^2 per s).
    pub rotation_process_deg2_per_s: f64,
    /// Rotation measurements worse than this (1 sigma, deg) are not used.
    pub rotation_max_sigma_deg: f64,
    /// Rotation is corrected only once the filter's sigma is below this (deg).
    pub rotation_enable_sigma_deg: f64,
    /// Improved guiding: gain of the AG's own integral of the measured error (removes the
    /// fixed-gain TCS loop's lag behind steady drifts; 0 disables).
    pub drift_gain: f64,
    /// Largest correction the integral may add (arcsec).
    pub drift_integral_limit_arcsec: f64,
    /// Guide stars are searched this far (arcsec) from their expected place.
    pub guide_search_arcsec: f64,
    /// Consecutive frames without a guide star before guiding gives up.
    pub max_lost_frames: usize,
    /// A field with fewer catalogue stars than this on the detector is sparse.
    pub sparse_min_stars: usize,
    /// Only stars this bright count for the sparse-field test (G).
    pub sparse_mag_limit: f64,
    /// The sparse-field search looks this far for a richer field (arcsec).
    pub sparse_search_arcsec: f64,
    /// Stars measured per guide frame at most (the brightest unblended).
    pub max_guide_stars: usize,
    /// Faintest guide star (G).
    pub guide_mag_limit: f64,
}

impl LifuConfig {
    /// Defaults for the profile.
    pub fn new(profile: &InstrumentProfile) -> Self {
        LifuConfig {
            solve: SolveConfig::lifu(profile),
            acq_exposure_s: 10.0,
            max_acq_exposure_s: 40.0,
            final_exposure_factor: 2.0,
            max_iterations: 8,
            converge_arcsec: 0.25,
            converge_rot_deg: 0.02,
            max_offset_arcsec: 120.0,
            encoder_fault_deg: 1.0,
            guide_exposure_s: 5.0,
            frame_overhead_s: 0.5,
            strategy: Strategy::Improved,
            tcs_gain: 0.3,
            rotation_process_deg2_per_s: 1e-8,
            rotation_max_sigma_deg: 0.1,
            rotation_enable_sigma_deg: 0.01,
            drift_gain: 0.05,
            drift_integral_limit_arcsec: 1.0,
            guide_search_arcsec: 2.5,
            max_lost_frames: 6,
            sparse_min_stars: 3,
            sparse_mag_limit: 20.0,
            sparse_search_arcsec: 180.0,
            max_guide_stars: 40,
            guide_mag_limit: 20.0,
        }
    }
}

/// What to observe.
#[derive(Debug, Clone, PartialEq)]
pub struct ObPlan {
    /// OB identifier (telemetry).
    pub ob_id: u64,
    /// Field (FLDRA, FLDDEC, sky PA): the target is at the field centre.
    pub field: Pointing,
    /// Guide star, or the AG's choice.
    pub guide_star: Option<i64>,
    /// Science exposures.
    pub exposures: u32,
    /// Science exposure time (s).
    pub exposure_s: f64,
    /// Readout gap between science exposures (s); guiding continues.
    pub readout_s: f64,
    /// Dither pattern: the field of exposure k is FLDRA/FLDDEC moved by `dithers[k - 1]`
    /// (arcsec East and North in the tangent plane); empty for no dithers.
    pub dithers: Vec<(f64, f64)>,
    /// A non-sidereal target's ephemeris (FLDRA/FLDDEC against time); `None` for a fixed one.
    pub ephemeris: Option<Ephemeris>,
}

/// An ephemeris table: (UTC, RA deg, Dec deg), in time order; linear interpolation between
/// rows, linear extrapolation from the two nearest rows outside them.
#[derive(Debug, Clone, PartialEq)]
pub struct Ephemeris {
    rows: Vec<(f64, f64, f64)>,
}

impl Ephemeris {
    /// A table from rows (time, RA, Dec). Needs two rows or more, in increasing time.
    pub fn new(rows: &[(ag_astrometry::UtcTime, f64, f64)]) -> Result<Self> {
        let mut out = Vec::with_capacity(rows.len());
        for (t, ra, dec) in rows {
            let (a, b) = t.jd();
            if !(ra.is_finite() && dec.is_finite() && (-90.0..=90.0).contains(dec)) {
                bail!("ephemeris row at {}: ({ra}, {dec}) is not a sky position", t.to_iso());
            }
            out.push(((a - 2_451_545.0) * 86400.0 + b * 86400.0, *ra, *dec));
        }
        if out.len() < 2 || out.windows(2).any(|w| w[1].0 <= w[0].0) {
            bail!("an ephemeris needs two or more rows in increasing time");
        }
        Ok(Ephemeris { rows: out })
    }

    /// A target moving uniformly from (ra, dec) at `t0` at the given rates (arcsec/s; RA rate
    /// on the sky, i.e. times cos Dec), over `hours`.
    pub fn uniform(
        t0: &ag_astrometry::UtcTime,
        ra: f64,
        dec: f64,
        rate_ra: f64,
        rate_dec: f64,
        hours: f64,
    ) -> Result<Self> {
        let n = (hours * 6.0).ceil().max(1.0) as usize;
        let mut rows = Vec::new();
        for k in 0..=n {
            let dt = k as f64 * 600.0;
            let d = dec + rate_dec * dt / 3600.0;
            rows.push((t0.plus_seconds(dt)?, ra + rate_ra * dt / 3600.0 / d.to_radians().cos(), d));
        }
        Ephemeris::new(&rows)
    }

    /// FLDRA/FLDDEC at `t`.
    pub fn at(&self, t: &ag_astrometry::UtcTime) -> Option<(f64, f64)> {
        let (a, b) = t.jd();
        let x = (a - 2_451_545.0) * 86400.0 + b * 86400.0;
        let k = self.rows.partition_point(|r| r.0 <= x).clamp(1, self.rows.len() - 1);
        let (p, q) = (self.rows[k - 1], self.rows[k]);
        let f = (x - p.0) / (q.0 - p.0);
        Some((p.1 + (q.1 - p.1) * f, p.2 + (q.2 - p.2) * f))
    }
}

/// `field` moved by (dx, dy) arcsec in its tangent plane (gnomonic).
pub fn dithered(field: &Pointing, dx_arcsec: f64, dy_arcsec: f64) -> Pointing {
    let r = std::f64::consts::PI / (180.0 * 3600.0);
    let (xi, eta) = (dx_arcsec * r, dy_arcsec * r);
    let (a0, d0) = (field.ra_deg.to_radians(), field.dec_deg.to_radians());
    let den = d0.cos() - eta * d0.sin();
    let ra = a0 + xi.atan2(den);
    let dec = (d0.sin() + eta * d0.cos()).atan2((xi * xi + den * den).sqrt());
    Pointing { ra_deg: ra.to_degrees().rem_euclid(360.0), dec_deg: dec.to_degrees(), sky_pa_deg: field.sky_pa_deg }
}

/// How acquisition ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcquisitionResult {
    /// Converged.
    pub success: bool,
    /// Acquisition frames taken.
    pub iterations: usize,
    /// From the first exposure to convergence (s).
    pub duration_s: f64,
    /// Why it failed ("" on success).
    pub failure: String,
    /// Warnings (encoder fault, clouds, sparse field).
    pub warnings: Vec<String>,
    /// Last measured pointing error (arcsec, East/North) and PA error (deg).
    pub last_error: Option<(f64, f64, f64)>,
    /// The first frame's context and solution (for the finding chart).
    #[serde(skip)]
    pub first: Option<(FrameContext, Solution)>,
}

/// How guiding went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GuidingResult {
    /// Guide frames.
    pub n_frames: usize,
    /// Frames without a usable measurement.
    pub n_lost: usize,
    /// Why guiding stopped early ("" if it completed).
    pub failure: String,
    /// The guide star.
    pub guide_star: i64,
}

/// Everything the guider prepared for an OB.
struct Prepared {
    refs: Vec<RefStar>,
    guide: usize,
}

/// The LIFU autoguider.
pub struct LifuGuider<'a> {
    profile: &'a InstrumentProfile,
    /// Settings.
    pub config: LifuConfig,
    solver: Solver,
    frame: u32,
}

fn seconds(a: &ag_astrometry::UtcTime, b: &ag_astrometry::UtcTime) -> f64 {
    match (a.tt(), b.tt()) {
        (Ok(x), Ok(y)) => x.years_since(&y) * 365.25 * 86400.0,
        _ => 0.0,
    }
}

/// The rotation Kalman filter (state: plate rotation error, rad).
#[derive(Debug, Clone, Copy)]
struct RotationFilter {
    x: f64,
    p: f64,
    initialised: bool,
}

impl<'a> LifuGuider<'a> {
    /// A guider for the profile's LIFU.
    pub fn new(profile: &'a InstrumentProfile, config: LifuConfig) -> Self {
        let solver = Solver::new(config.solve.clone());
        LifuGuider { profile, config, solver, frame: 0 }
    }

    fn conditions(&self, tcs: &dyn Tcs) -> Result<(ObservingConditions, Pointing)> {
        let s = tcs.state().context("reading the TCS state")?;
        let c = ObservingConditions {
            utc: s.utc,
            site: self.profile.site(),
            eop: tcs.earth_orientation(),
            weather: tcs.weather(),
        };
        Ok((c, s.field))
    }

    /// Catalogue stars around the detector, prepared for tonight, and the guide star.
    fn prepare(&self, tcs: &dyn Tcs, catalogue: &dyn CatalogueSource, plan: &ObPlan) -> Result<Prepared> {
        let (cond, field) = self.conditions(tcs)?;
        let geometry = self.profile.lifu.plate_geometry(&self.profile.optics);
        let fa = FrameAstrometry::new(&cond, &field, &geometry).context("astrometry of the field")?;
        let refs = reference_stars(
            self.profile,
            &fa,
            catalogue,
            self.config.solve.mag_range.1,
            self.config.max_offset_arcsec + self.config.sparse_search_arcsec,
        )?;
        let guide = match plan.guide_star {
            Some(id) => refs
                .iter()
                .position(|r| r.source_id == id)
                .ok_or_else(|| anyhow!("guide star {id} is not in the catalogue around the AG detector"))?,
            None => self.choose_guide_star(&fa, &refs).ok_or_else(|| {
                anyhow!(
                    "no guide star: no catalogue star with G <= {} falls on the AG detector",
                    self.config.guide_mag_limit
                )
            })?,
        };
        Ok(Prepared { refs, guide })
    }

    /// The brightest star on the detector (40 px from the edges) fainter than G = 12.5 (brighter
    /// ones saturate in good seeing), without a neighbour within 5 arcsec brighter than itself +
    /// 2.5 mag; failing that, the same down from G = 11.
    fn choose_guide_star(&self, fa: &FrameAstrometry, refs: &[RefStar]) -> Option<usize> {
        self.choose_guide_star_from(fa, refs, 12.5).or_else(|| self.choose_guide_star_from(fa, refs, 11.0))
    }

    fn choose_guide_star_from(&self, fa: &FrameAstrometry, refs: &[RefStar], g_min: f64) -> Option<usize> {
        let det = &self.profile.lifu.detector;
        let placed: Vec<(usize, PixelXY)> =
            refs.iter().enumerate().filter_map(|(i, r)| Some((i, det.pixel(fa.plate(&r.prepared)?)))).collect();
        let scale = self.profile.lifu.pixel_scale_arcsec;
        placed
            .iter()
            .filter(|(i, p)| {
                let g = refs[*i].g_mag;
                g >= g_min
                    && g <= self.config.guide_mag_limit
                    && p.x > 40.0
                    && p.y > 40.0
                    && p.x < det.nx as f64 - 40.0
                    && p.y < det.ny as f64 - 40.0
                    && !placed
                        .iter()
                        .any(|(j, q)| j != i && refs[*j].g_mag < g + 2.5 && (q.x - p.x).hypot(q.y - p.y) * scale < 5.0)
            })
            .min_by(|a, b| refs[a.0].g_mag.total_cmp(&refs[b.0].g_mag))
            .map(|(i, _)| *i)
    }

    /// The catalogue star on the detector closest to magnitude `g` (for choosing a guide star
    /// of a given brightness), or `None` if none is within 1 mag.
    pub fn star_near_magnitude(&self, tcs: &dyn Tcs, catalogue: &dyn CatalogueSource, g: f64) -> Result<Option<i64>> {
        let plan = ObPlan {
            ob_id: 0,
            field: tcs.state()?.field,
            guide_star: None,
            exposures: 0,
            exposure_s: 0.0,
            readout_s: 0.0,
            dithers: Vec::new(),
            ephemeris: None,
        };
        let prepared = self.prepare(tcs, catalogue, &plan)?;
        let (cond, field) = self.conditions(tcs)?;
        let fa = FrameAstrometry::new(&cond, &field, &self.profile.lifu.plate_geometry(&self.profile.optics))?;
        let det = &self.profile.lifu.detector;
        Ok(prepared
            .refs
            .iter()
            .filter(|r| {
                fa.plate(&r.prepared).map(|p| det.pixel(p)).is_some_and(|p| {
                    p.x > 40.0 && p.y > 40.0 && p.x < det.nx as f64 - 40.0 && p.y < det.ny as f64 - 40.0
                })
            })
            .filter(|r| (r.g_mag - g).abs() < 1.0)
            .min_by(|a, b| (a.g_mag - g).abs().total_cmp(&(b.g_mag - g).abs()))
            .map(|r| r.source_id))
    }

    fn expose(&mut self, camera: &mut dyn Camera, exposure_s: f64) -> Result<(ag_devices::Frame, FrameContext)> {
        let frame = camera.expose(&ExposeRequest { exposure_s, window: None }).context("camera")?;
        self.frame += 1;
        let ctx = frame_context(&header_of(&frame), self.profile, &format!("AG frame {}", self.frame))?;
        Ok((frame, ctx))
    }

    /// Acquire: returns the result and calls `record` for every frame.
    pub fn acquire(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        refs: &[RefStar],
        guide: Option<usize>,
        plan: &ObPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> AcquisitionResult {
        let t_start = tcs.time();
        let mut exposure = self.config.acq_exposure_s;
        let mut warnings = Vec::new();
        // Sparse field: acquire at a nearby offset with more stars, then return blind.
        let mut sparse = (0.0, 0.0);
        match self.sparse_offset(tcs, refs, guide) {
            Ok(Some((dx, dy, n0, n1))) => match tcs.offset(dx, dy) {
                Ok(()) => {
                    sparse = (dx, dy);
                    warnings.push(format!(
                        "sparse field: {n0} catalogue stars expected on the detector; acquiring at an offset of \
                         ({dx:+.0}, {dy:+.0}) arcsec where {n1} are, then returning blind"
                    ));
                }
                Err(e) => warnings.push(format!("sparse field: the offset to a richer field was refused: {e}")),
            },
            Ok(None) => {}
            Err(e) => warnings.push(format!("sparse-field check failed: {e:#}")),
        }
        let mut last = None;
        let mut ambiguous = 0;
        let mut first: Option<(FrameContext, Solution)> = None;
        let fail = |iterations, failure: String, warnings, last, t_end, first| AcquisitionResult {
            success: false,
            iterations,
            duration_s: seconds(&t_end, &t_start),
            failure,
            warnings,
            last_error: last,
            first,
        };
        let mut close = false;
        for iteration in 1..=self.config.max_iterations {
            // Close to the target, a longer exposure averages down the atmospheric image motion
            // that sets the floor of a single measurement.
            let t_exp = if close {
                (exposure * self.config.final_exposure_factor).min(self.config.max_acq_exposure_s)
            } else {
                exposure
            };
            let (frame, mut ctx) = match self.expose(camera, t_exp) {
                Ok(f) => f,
                Err(e) => return fail(iteration, format!("{e:#}"), warnings, last, tcs.time(), first),
            };
            if sparse != (0.0, 0.0) {
                // Where the telescope is meant to point now: the field plus the sparse offset.
                ctx.pointing = dithered(&ctx.pointing, sparse.0, sparse.1);
            }
            let view = FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: t_exp };
            let sol = self.solver.solve(self.profile, view, &ctx, refs);
            if first.is_none() {
                first = Some((ctx.clone(), sol.clone()));
            }
            let mut row = self.row(plan, 0, "acquisition", &ctx, sol.status);
            row.n_stars = sol.n_matched;
            row.fwhm_arcsec = sol.fwhm_arcsec.unwrap_or(f64::NAN);
            row.transparency = sol.transparency.unwrap_or(f64::NAN);
            row.snr = median(sol.matches.iter().map(|m| m.snr)).unwrap_or(f64::NAN);
            let Some(pe) = sol.pointing_error.filter(|_| sol.status == "matched") else {
                record(row, tcs);
                match sol.status {
                    "no_stars" | "no_match" | "sparse" if exposure < self.config.max_acq_exposure_s => {
                        warnings.push(format!(
                            "frame {}: {} ({}); lengthening the exposure to {:.0} s",
                            self.frame,
                            sol.status,
                            sol.message,
                            (exposure * 2.0).min(self.config.max_acq_exposure_s)
                        ));
                        exposure = (exposure * 2.0).min(self.config.max_acq_exposure_s);
                        continue;
                    }
                    "ambiguous" if ambiguous == 0 => {
                        ambiguous += 1;
                        continue;
                    }
                    _ => {
                        let why = match sol.status {
                            "sparse" => format!("sparse field: {}", sol.message),
                            "no_stars" => {
                                format!("no stars even in {exposure:.0} s exposures (cloud?): {}", sol.message)
                            }
                            _ => format!("{}: {}", sol.status, sol.message),
                        };
                        return fail(iteration, why, warnings, last, tcs.time(), first);
                    }
                }
            };
            last = Some((pe.east_arcsec, pe.north_arcsec, pe.pa_deg));
            row.dx_arcsec = pe.east_arcsec;
            row.dy_arcsec = pe.north_arcsec;
            row.drot_mdeg = pe.pa_deg * 1e3;
            let size = pe.east_arcsec.hypot(pe.north_arcsec);
            if size > self.config.max_offset_arcsec || !size.is_finite() {
                record(row, tcs);
                return fail(
                    iteration,
                    format!(
                        "solution asks for a {size:.0} arcsec offset, beyond the {:.0} arcsec limit: refused",
                        self.config.max_offset_arcsec
                    ),
                    warnings,
                    last,
                    tcs.time(),
                    first,
                );
            }
            if pe.pa_deg.abs() > self.config.encoder_fault_deg {
                warnings.push(format!(
                    "frame {}: rotation correction of {:.2} deg exceeds {:.1} deg: possible rotator-encoder fault",
                    self.frame, pe.pa_deg, self.config.encoder_fault_deg
                ));
            }
            let mut converged = size < self.config.converge_arcsec && pe.pa_deg.abs() < self.config.converge_rot_deg;
            // Tracking drift during the exposures can hold the error at the limit; from the
            // fourth frame, twice the limit is close enough for guiding to take over.
            if !converged
                && iteration >= 4
                && size < 2.0 * self.config.converge_arcsec
                && pe.pa_deg.abs() < 2.0 * self.config.converge_rot_deg
            {
                converged = true;
                warnings.push(format!(
                    "frame {}: error {size:.2} arcsec holds near the {:.2} arcsec limit (drift?); guiding takes over",
                    self.frame, self.config.converge_arcsec
                ));
            }
            close = size < 4.0 * self.config.converge_arcsec && pe.pa_deg.abs() < 4.0 * self.config.converge_rot_deg;
            // Apply the correction (the last, small one too: it costs nothing).
            let applied = tcs.offset(-pe.east_arcsec, -pe.north_arcsec).and_then(|_| {
                if pe.pa_deg.abs() > 1e-5 {
                    tcs.rotator_offset(-pe.pa_deg)
                } else {
                    Ok(())
                }
            });
            if let Err(e) = applied {
                record(row, tcs);
                return fail(iteration, format!("TCS refused the offset: {e}"), warnings, last, tcs.time(), first);
            }
            row.applied_dx_arcsec = -pe.east_arcsec;
            row.applied_dy_arcsec = -pe.north_arcsec;
            row.applied_drot_mdeg = -pe.pa_deg * 1e3;
            record(row, tcs);
            if converged && sparse != (0.0, 0.0) {
                if let Err(e) = tcs.offset(-sparse.0, -sparse.1) {
                    return fail(
                        iteration,
                        format!("acquired at the sparse-field offset, but the TCS refused the offset back: {e}"),
                        warnings,
                        last,
                        tcs.time(),
                        first,
                    );
                }
            }
            if converged {
                return AcquisitionResult {
                    success: true,
                    iterations: iteration,
                    duration_s: seconds(&tcs.time(), &t_start),
                    failure: String::new(),
                    warnings,
                    last_error: last,
                    first,
                };
            }
        }
        fail(
            self.config.max_iterations,
            format!("not converged after {} frames", self.config.max_iterations),
            warnings,
            last,
            tcs.time(),
            first,
        )
    }

    /// Whether the field is sparse (fewer than `sparse_min_stars` catalogue stars expected on the
    /// detector) and, if so, the telescope offset within `sparse_search_arcsec` (a 20-arcsec grid)
    /// that puts the most stars there while the guide star stays on the detector: (dx, dy, stars
    /// now, stars there). `None` when the field is not sparse or no offset does better.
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
            let on = |r: &RefStar| {
                fa.plate(&r.prepared).map(|p| det.pixel(p)).is_some_and(|p| {
                    p.x > 40.0 && p.y > 40.0 && p.x < det.nx as f64 - 40.0 && p.y < det.ny as f64 - 40.0
                })
            };
            (refs.iter().filter(|r| r.g_mag <= lim && on(r)).count(), guide.is_none_or(|g| on(&refs[g])))
        };
        let fa0 = FrameAstrometry::new(&cond, &field, &geometry)?;
        let (n0, _) = count(&fa0);
        if n0 >= self.config.sparse_min_stars {
            return Ok(None);
        }
        let step = 20.0;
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

    fn row(&self, plan: &ObPlan, exposure: u32, phase: &'static str, ctx: &FrameContext, status: &str) -> TelemetryRow {
        TelemetryRow {
            ob_id: plan.ob_id,
            exposure,
            frame: self.frame,
            time_utc: ctx.conditions.utc.to_iso(),
            mode: "LIFU",
            phase,
            dx_arcsec: f64::NAN,
            dy_arcsec: f64::NAN,
            drot_mdeg: f64::NAN,
            applied_dx_arcsec: 0.0,
            applied_dy_arcsec: 0.0,
            applied_drot_mdeg: 0.0,
            n_stars: 0,
            fwhm_arcsec: f64::NAN,
            transparency: f64::NAN,
            snr: f64::NAN,
            status: status.to_string(),
            zd_deg: ctx.zd_deg,
            rotator_deg: ctx.rotator_deg,
            wind_m_s: ctx.wind_m_s,
            true_dx_arcsec: f64::NAN,
            true_dy_arcsec: f64::NAN,
            true_drot_mdeg: f64::NAN,
        }
    }

    /// Run a whole OB: prepare, acquire, guide through the exposures. `record` receives every
    /// telemetry row (with the TCS, so a simulator can add its truth).
    pub fn run_ob(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
        catalogue: &dyn CatalogueSource,
        plan: &ObPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> Result<(AcquisitionResult, Option<GuidingResult>)> {
        let prepared = self.prepare(tcs, catalogue, plan)?;
        let acq = self.acquire(tcs, camera, &prepared.refs, Some(prepared.guide), plan, record);
        if !acq.success {
            return Ok((acq, None));
        }
        let guiding = self.guide(tcs, camera, clock, &prepared, plan, record)?;
        Ok((acq, Some(guiding)))
    }

    fn guide(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
        prepared: &Prepared,
        plan: &ObPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> Result<GuidingResult> {
        let refs = &prepared.refs;
        let profile = self.profile;
        let det = &profile.lifu.detector;
        let geometry = profile.lifu.plate_geometry(&profile.optics);
        let px_mm = det_px_mm(profile);
        tcs.set_guiding(true).context("closing the guide loop")?;
        let mut filter = RotationFilter { x: 0.0, p: 0.0, initialised: false };
        let mut rejected = 0;
        let mut integral = (0.0f64, 0.0f64, 0.0f64);
        let mut n_frames = 0;
        let mut n_lost = 0;
        let mut lost_run = 0;
        let mut shift_px = (0.0, 0.0);
        let mut last_sent_rot = 0.0f64; // plate rad
        let mut last_time = tcs.time();
        let mut failure = String::new();
        let mut c = self.config.clone();
        // The seeing as the acquisition measured it. (Not followed frame by frame: the FWHM
        // measured in a region depends on the filter it was measured with, and feeding it back
        // ran away in testing.)
        let fwhm_px = self.solver.fwhm_px();
        c.solve.set_fwhm_px(fwhm_px);
        let (strategy, gain) = (c.strategy, c.tcs_gain);
        'exposures: for exposure in 1..=plan.exposures {
            // A dither: guiding is suspended, the field coordinates change, guiding resumes on
            // the new expected positions (they follow from FLDRA/FLDDEC in every frame header).
            if let Some(&(dx, dy)) = plan.dithers.get(exposure as usize - 1) {
                let target = dithered(&plan.field, dx, dy);
                let now_field = tcs.state().context("reading the TCS state")?.field;
                if (target.ra_deg - now_field.ra_deg).abs() > 1e-12
                    || (target.dec_deg - now_field.dec_deg).abs() > 1e-12
                {
                    tcs.set_guiding(false).context("suspending guiding for a dither")?;
                    tcs.move_field(target).context("dithering")?;
                    tcs.set_guiding(true).context("resuming guiding after a dither")?;
                    shift_px = (0.0, 0.0);
                    last_sent_rot = 0.0;
                    integral = (0.0, 0.0, 0.0);
                }
            }
            let start = tcs.time();
            // Baseline: guide positions fixed for the exposure, from its start.
            let mut fixed: Option<FrameAstrometry> = None;
            if strategy == Strategy::Baseline {
                let (cond, field) = self.conditions(tcs)?;
                let cond = ObservingConditions { utc: cond.utc.plus_seconds(c.guide_exposure_s / 2.0)?, ..cond };
                fixed = Some(FrameAstrometry::new(&cond, &field, &geometry)?);
            }
            let span = plan.exposure_s + if exposure < plan.exposures { plan.readout_s } else { 0.0 };
            while seconds(&tcs.time(), &start) + c.guide_exposure_s <= span + 1e-9 {
                // A moving target: FLDRA/FLDDEC follow the ephemeris at the coming frame's
                // mid-exposure; the TCS moves with them (it tracks the target, not the sky).
                if let Some(eph) = &plan.ephemeris {
                    let t_mid = tcs.time().plus_seconds(c.guide_exposure_s / 2.0)?;
                    if let Some((ra, dec)) = eph.at(&t_mid) {
                        let here = tcs.state().context("reading the TCS state")?.field;
                        tcs.move_field(Pointing { ra_deg: ra, dec_deg: dec, sky_pa_deg: here.sky_pa_deg })
                            .context("following the ephemeris")?;
                    }
                }
                let (frame, ctx) = self.expose(camera, c.guide_exposure_s)?;
                clock.sleep(c.frame_overhead_s);
                n_frames += 1;
                let fa_now;
                let fa = match &fixed {
                    Some(f) => f,
                    None => {
                        fa_now = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry)?;
                        &fa_now
                    }
                };
                // Identify: each expected star is measured in a region of interest of the search
                // radius about its expected place (plus the last measured shift), as a guider
                // reads its boxes: no full-frame detection. A star with a catalogue neighbour
                // closer than the search radius is a blend and is not used (its centroid is not
                // the catalogue position), nor is a measurement claimed by two stars.
                // The region of interest: the search radius, and in bad seeing at least 1.5 FWHM
                // (a profile cut by its box pulls the centroid towards the box centre). A
                // catalogue neighbour inside it makes a blend.
                let search_px = (c.guide_search_arcsec / profile.lifu.pixel_scale_arcsec).max(1.5 * fwhm_px);
                let blend_px = search_px;
                let (x_lo, x_hi) = valid_columns(profile);
                let mut on: Vec<(usize, PlateXY, PixelXY)> = refs
                    .iter()
                    .enumerate()
                    .filter_map(|(i, r)| {
                        let plate = fa.plate(&r.prepared)?;
                        let e = det.pixel(plate);
                        let (ex, ey) = (e.x + shift_px.0, e.y + shift_px.1);
                        let inside = ex - search_px >= x_lo
                            && ex + search_px <= x_hi
                            && ey - search_px >= 0.0
                            && ey + search_px <= det.ny as f64 - 1.0;
                        inside.then_some((i, plate, e))
                    })
                    .collect();
                on.sort_by(|a, b| refs[a.0].g_mag.total_cmp(&refs[b.0].g_mag));
                let chosen: Vec<(usize, PlateXY, PixelXY)> = on
                    .iter()
                    .filter(|&&(i, _, e)| {
                        if strategy == Strategy::Baseline {
                            return i == prepared.guide;
                        }
                        let blended = on.iter().any(|&(j, _, f)| {
                            j != i && (f.x - e.x).hypot(f.y - e.y) < blend_px && refs[j].g_mag < refs[i].g_mag + 3.0
                        });
                        i == prepared.guide || !blended
                    })
                    .take(c.max_guide_stars)
                    .copied()
                    .collect();
                let regions: Vec<FibreRegion> = chosen
                    .iter()
                    .map(|&(_, _, e)| FibreRegion { x: e.x + shift_px.0, y: e.y + shift_px.1, radius: search_px })
                    .collect();
                let measured = measure_fibres(&frame.data, frame.nx, frame.ny, &regions, &c.solve.detect);
                // (ref index, expected plate, measured plate, sigma mm, snr, fwhm px, expected px, flux)
                let mut pairs = Vec::new();
                let neighbours: Vec<(PixelXY, f64)> = on.iter().map(|&(j, _, f)| (f, refs[j].g_mag)).collect();
                if let Some((_, ms)) = &measured {
                    for ((&(i, plate, e), m), region) in chosen.iter().zip(ms).zip(&regions) {
                        let Some(s) = m.source.as_ref().filter(|s| usable(s)) else { continue };
                        // A centroid at the region's rim is another star's wing coming in, not
                        // the star looked for.
                        if (s.x - region.x).hypot(s.y - region.y) > region.radius - 0.5 * fwhm_px {
                            continue;
                        }
                        let m = det.plate(PixelXY { x: s.x, y: s.y });
                        // The centroid error with its floor, and the pull of catalogue
                        // neighbours, which grows with the seeing.
                        let blend = blend_shift_px(e, refs[i].g_mag, &neighbours, fwhm_px);
                        let sigma = centroid_sigma_px(s).hypot(blend) * px_mm;
                        pairs.push((i, plate, m, sigma, s.snr, s.fwhm, e, s.flux));
                    }
                }
                // A star far brighter or fainter than its catalogue magnitude says (against the
                // frame's median ratio) is not the star looked for: a brighter neighbour, or a
                // fainter one in place of a missing star. Seen in testing: a G = 20 star
                // "measured" at SNR 50 in a corner set the field's rotation 0.23 deg wrong.
                let zp = c.solve.zero_point_g;
                let ratio = |p: &(usize, PlateXY, PlateXY, f64, f64, f64, PixelXY, f64)| {
                    p.7 / 10f64.powf(-0.4 * (refs[p.0].g_mag - zp))
                };
                if pairs.len() >= 5 {
                    if let Some(m) = median(pairs.iter().map(ratio)) {
                        pairs.retain(|p| {
                            let r = ratio(p) / m;
                            (0.25..=4.0).contains(&r) || p.0 == prepared.guide
                        });
                    }
                }
                // One star, one measurement: two regions that found the same star drop both.
                let same = |a: &PlateXY, b: &PlateXY| (a.x_mm - b.x_mm).hypot(a.y_mm - b.y_mm) < px_mm;
                let shared: Vec<bool> =
                    pairs.iter().map(|p| pairs.iter().filter(|q| same(&p.2, &q.2)).count() > 1).collect();
                let mut k = 0;
                pairs.retain(|p| {
                    k += 1;
                    !shared[k - 1] || p.0 == prepared.guide
                });
                let mut row = self.row(plan, exposure, "guiding", &ctx, "guiding");
                row.n_stars = pairs.len();
                row.fwhm_arcsec = seeing_estimate(pairs.iter().map(|p| (p.4, p.5 * profile.lifu.pixel_scale_arcsec)))
                    .unwrap_or(f64::NAN);
                let zp = c.solve.zero_point_g;
                row.transparency =
                    median(pairs.iter().map(|p| {
                        p.7 * c.solve.gain / (10f64.powf(-0.4 * (refs[p.0].g_mag - zp)) * c.guide_exposure_s)
                    }))
                    .unwrap_or(f64::NAN);
                row.snr = pairs.iter().find(|p| p.0 == prepared.guide).map(|p| p.4).unwrap_or(f64::NAN);
                let guide_seen = pairs.iter().any(|p| p.0 == prepared.guide);
                if pairs.is_empty() || (strategy == Strategy::Baseline && !guide_seen) {
                    n_lost += 1;
                    lost_run += 1;
                    row.status = if measured.is_none() { "no_stars".into() } else { "lost".into() };
                    record(row, tcs);
                    if lost_run >= c.max_lost_frames {
                        failure = format!("guide star lost for {lost_run} consecutive frames");
                        break 'exposures;
                    }
                    continue;
                }
                lost_run = 0;
                // Shift for the next frame's search.
                let n = pairs.len() as f64;
                shift_px = (
                    pairs.iter().map(|p| det.pixel(p.2).x - p.6.x).sum::<f64>() / n,
                    pairs.iter().map(|p| det.pixel(p.2).y - p.6.y).sum::<f64>() / n,
                );
                let now = ctx.conditions.utc;
                let dt = seconds(&now, &last_time).max(0.0);
                last_time = now;
                let sign = pa_rotation_sign(fa, &ctx.pointing, &geometry);
                let (rot, t_mm, status) = match strategy {
                    Strategy::Baseline => {
                        let p = pairs.iter().find(|p| p.0 == prepared.guide).unwrap_or(&pairs[0]);
                        (0.0, (p.2.x_mm - p.1.x_mm, p.2.y_mm - p.1.y_mm), "guiding")
                    }
                    Strategy::Improved => {
                        // Predict: the TCS removed gain x what was sent last time.
                        if filter.initialised {
                            filter.x -= gain * last_sent_rot;
                            filter.p += c.rotation_process_deg2_per_s.to_radians().to_radians() * dt;
                        }
                        let mut status = "guiding";
                        if pairs.len() >= 3 {
                            let pp: Vec<PointPair> = pairs
                                .iter()
                                .map(|p| PointPair {
                                    rx: p.1.x_mm,
                                    ry: p.1.y_mm,
                                    mx: p.2.x_mm,
                                    my: p.2.y_mm,
                                    wx: 1.0 / (p.3 * p.3),
                                    wy: 1.0 / (p.3 * p.3),
                                })
                                .collect();
                            let centre =
                                det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
                            let rc = RigidConfig {
                                centre: (centre.x_mm, centre.y_mm),
                                // Relative weights: the covariance is scaled by the reduced
                                // chi-square, so an optimistic centroid error does not make
                                // the filter overconfident.
                                weights_are_inverse_variances: false,
                                clip_sigma: Some(3.0),
                                ..RigidConfig::default()
                            };
                            if let Ok(fit) = fit_rigid(&pp, &rc) {
                                let var = fit.covariance[0][0];
                                let good = fit.rotation_solved
                                    && var.is_finite()
                                    && var.sqrt().to_degrees() < c.rotation_max_sigma_deg;
                                if good {
                                    let nu = fit.rotation_rad - filter.x;
                                    let gate = 16.0 * (filter.p + var);
                                    if filter.initialised && nu * nu > gate && rejected < 3 {
                                        // An outlier (a misidentified or blended star, a cosmic
                                        // ray): more than 4 sigma from the prediction. Three in a
                                        // row are believed: the rotator really moved.
                                        rejected += 1;
                                        status = "rot_outlier";
                                    } else if filter.initialised && rejected < 3 {
                                        let k = filter.p / (filter.p + var);
                                        filter.x += k * nu;
                                        filter.p *= 1.0 - k;
                                        rejected = 0;
                                    } else {
                                        filter = RotationFilter { x: fit.rotation_rad, p: var, initialised: true };
                                        rejected = 0;
                                    }
                                } else {
                                    status = "rot_degenerate";
                                }
                            }
                        } else {
                            status = "rot_off";
                        }
                        let rot = if filter.initialised { filter.x } else { 0.0 };
                        // Translation with the rotation fixed at the filtered value (weighted mean).
                        let (sn, cs) = rot.sin_cos();
                        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
                        for p in &pairs {
                            let w = 1.0 / (p.3 * p.3);
                            sx += w * (p.2.x_mm - (cs * p.1.x_mm - sn * p.1.y_mm));
                            sy += w * (p.2.y_mm - (sn * p.1.x_mm + cs * p.1.y_mm));
                            sw += w;
                        }
                        (rot, (sx / sw, sy / sw), status)
                    }
                };
                let pe = pointing_error_at_target(profile, fa, rot, t_mm, sign, filter.p);
                // Rotation is corrected only once the filter knows it well (conditioning monitor).
                let rot_enabled = strategy == Strategy::Improved
                    && filter.initialised
                    && filter.p.sqrt().to_degrees() < c.rotation_enable_sigma_deg;
                let drot_deg = if rot_enabled { pe.pa_deg } else { 0.0 };
                let wild = pe.east_arcsec.hypot(pe.north_arcsec) > c.guide_search_arcsec * 4.0 || drot_deg.abs() > 0.2;
                // Improved: a slow integral of the measured error on top of it, so that a steady
                // drift leaves no lag (the TCS's fixed-gain integrator alone trails a ramp by the
                // drift per frame over its gain: 0.1-0.2 arcsec for the drifts of Fig. 11).
                let mut correction =
                    GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg };
                if strategy == Strategy::Improved && !wild && c.drift_gain > 0.0 {
                    let lim = c.drift_integral_limit_arcsec / c.drift_gain;
                    integral.0 = (integral.0 + pe.east_arcsec).clamp(-lim, lim);
                    integral.1 = (integral.1 + pe.north_arcsec).clamp(-lim, lim);
                    integral.2 = (integral.2 + drot_deg).clamp(-0.05 / c.drift_gain, 0.05 / c.drift_gain);
                    correction.dx_arcsec += c.drift_gain * integral.0;
                    correction.dy_arcsec += c.drift_gain * integral.1;
                    correction.drot_deg += c.drift_gain * integral.2;
                }
                // What the TCS will remove of the rotation, in plate radians (the filter's prediction).
                last_sent_rot = if rot_enabled { sign * correction.drot_deg.to_radians() } else { 0.0 };
                row.dx_arcsec = pe.east_arcsec;
                row.dy_arcsec = pe.north_arcsec;
                // The baseline measures no rotation (one star): none is reported, not zero.
                row.drot_mdeg = if strategy == Strategy::Baseline { f64::NAN } else { pe.pa_deg * 1e3 };
                if wild {
                    row.status = "refused_wild".into();
                    n_lost += 1;
                    last_sent_rot = 0.0;
                } else {
                    tcs.guide(correction).context("sending the guide correction")?;
                    row.applied_dx_arcsec = correction.dx_arcsec;
                    row.applied_dy_arcsec = correction.dy_arcsec;
                    row.applied_drot_mdeg = correction.drot_deg * 1e3;
                    row.status = status.into();
                }
                record(row, tcs);
            }
        }
        tcs.set_guiding(false).ok();
        if n_frames == 0 {
            bail!("no guide frame fits in the exposures");
        }
        Ok(GuidingResult { n_frames, n_lost, failure, guide_star: refs[prepared.guide].source_id })
    }
}

/// The columns that can hold stars (the overscan excluded), as a closed range of centres.
fn valid_columns(profile: &InstrumentProfile) -> (f64, f64) {
    let d = &profile.lifu.detector;
    let os = &profile.lifu.overscan_columns;
    let lo = os.iter().filter(|r| r[0] == 0).map(|r| r[1]).max().unwrap_or(0);
    let hi = os.iter().filter(|r| r[1] == d.nx).map(|r| r[0]).min().unwrap_or(d.nx);
    (lo as f64, hi as f64 - 1.0)
}

/// Pixel size on the plate (mm).
fn det_px_mm(profile: &InstrumentProfile) -> f64 {
    let d = &profile.lifu.detector;
    let a = d.plate(PixelXY { x: 0.0, y: 0.0 });
    let b = d.plate(PixelXY { x: 1.0, y: 0.0 });
    (b.x_mm - a.x_mm).hypot(b.y_mm - a.y_mm)
}
