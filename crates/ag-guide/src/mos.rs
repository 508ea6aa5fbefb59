//! The MOS/mIFU AG (paper section 3): up to eight coherent guide-fibre bundles imaged on one CCD.
//! Every cycle: measure each fibre (bias outside the fibres, sky per fibre with the star masked,
//! centroid and SNR), map the centroid to the plate through the fibre's calibrated CCD position
//! and orientation and its plate position, compare with the guide star's expected plate
//! position (full astrometry for the frame's time, weather and FLDRA/FLDDEC), solve the rigid
//! transform (one star: translation only) and correct. No star in any fibre: an optional spiral
//! search hands over as soon as one shows.

use std::time::Instant;

use crate::error::{bail, Context, Result};
use ag_astrometry::{CatalogueStar, FrameAstrometry, InstrumentProfile, PixelXY, PlateXY, PreparedStar};
use ag_devices::{Camera, Clock, ExposeRequest, GuideCorrection, Tcs};
use ag_imaging::{measure_fibres, DetectConfig, FibreRegion};
use ag_match::{fit_rigid, PointPair, RigidConfig};
use serde::Serialize;

use crate::context::{frame_context, FrameContext};
use crate::lifu::{
    median, pa_rotation_sign, seeing_estimate, AcquisitionResult, GuidingResult, PointingError, Solution,
};
use crate::telemetry::TelemetryRow;
use ag_astrometry::{Pointing, ARCSEC_PER_RAD};

/// A guide fibre as configured: which star it was placed on, and where on the plate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreTarget {
    /// Fibre number.
    pub fibre_id: u32,
    /// The guide star.
    pub source_id: i64,
    /// Its catalogue astrometry.
    pub star: CatalogueStar,
    /// G magnitude.
    pub g_mag: f64,
    /// Plate position of the fibre (mm).
    pub plate: PlateXY,
}

/// A fibre's calibration on the MOS AG CCD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreCalibration {
    /// Fibre number.
    pub fibre_id: u32,
    /// Centre of the fibre image (px).
    pub ccd: PixelXY,
    /// Orientation of the fibre image (deg).
    pub orientation_deg: f64,
}

/// The profile's default calibration.
pub fn default_calibration(profile: &InstrumentProfile) -> Vec<FibreCalibration> {
    profile
        .mos
        .fibres
        .iter()
        .map(|f| FibreCalibration {
            fibre_id: f.id,
            ccd: PixelXY { x: f.ccd_x_px, y: f.ccd_y_px },
            orientation_deg: f.orientation_deg,
        })
        .collect()
}

/// MOS AG settings.
#[derive(Debug, Clone, PartialEq)]
pub struct MosConfig {
    /// Measurement settings (FWHM in CCD px).
    pub detect: DetectConfig,
    /// Stars below this SNR are not used (configurable down to 2).
    pub min_snr: f64,
    /// Fibres the user excluded.
    pub exclude: Vec<u32>,
    /// Acquisition exposure (s).
    pub acq_exposure_s: f64,
    /// Acquisition frames at most.
    pub max_iterations: usize,
    /// Done when the pointing error is below this (arcsec)...
    pub converge_arcsec: f64,
    /// ... the PA error below this (deg)...
    pub converge_rot_deg: f64,
    /// ... and the fit rms below this (arcsec).
    pub converge_rms_arcsec: f64,
    /// Never offset by more than this (arcsec).
    pub max_offset_arcsec: f64,
    /// Spiral search step (arcsec, larger than the fibre's 4.8); 0 disables the search.
    pub spiral_step_arcsec: f64,
    /// Spiral search radius (arcsec).
    pub spiral_max_arcsec: f64,
    /// A star this far (in fibre radii) from the fibre centre, or this asymmetric, is flagged.
    pub edge_fraction: f64,
    /// Guide exposure (s).
    pub guide_exposure_s: f64,
    /// Readout and processing between guide frames (s).
    pub frame_overhead_s: f64,
    /// Rotation corrections larger than this (deg) are reported as possible encoder faults.
    pub encoder_fault_deg: f64,
    /// G magnitude giving 1 e- per second (transparency estimate). ILLUSTRATIVE.
    pub zero_point_g: f64,
    /// A fibre's star must give at least this fraction of the guide star's expected flux.
    pub min_flux_fraction: f64,
    /// Gain of the AG's integral of the measured error while guiding (0 disables).
    pub drift_gain: f64,
}

impl MosConfig {
    /// Defaults for the profile.
    pub fn new(profile: &InstrumentProfile) -> Self {
        let px_per_arcsec = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * profile.mos.px_per_mm();
        MosConfig {
            detect: DetectConfig { fwhm_px: 0.8 * px_per_arcsec, ..DetectConfig::default() },
            min_snr: 5.0,
            exclude: Vec::new(),
            acq_exposure_s: 5.0,
            max_iterations: 10,
            converge_arcsec: 0.25,
            converge_rot_deg: 0.01,
            converge_rms_arcsec: 0.5,
            max_offset_arcsec: 60.0,
            spiral_step_arcsec: 4.0,
            spiral_max_arcsec: 40.0,
            edge_fraction: 0.7,
            guide_exposure_s: 5.0,
            frame_overhead_s: 0.5,
            encoder_fault_deg: 1.0,
            zero_point_g: 25.0,
            min_flux_fraction: 0.05,
            drift_gain: 0.05,
        }
    }
}

/// A fibre's result in the contract's JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FibreMatch {
    /// Fibre number.
    pub fibre_id: u32,
    /// The guide star.
    pub source_id: i64,
    /// Measured centroid (CCD px).
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Where the star should be (CCD px) for the demanded pointing.
    pub expected_x_px: f64,
    /// See `expected_x_px`.
    pub expected_y_px: f64,
    /// SNR (bias and sky noise).
    pub snr: f64,
    /// Flagged: off-centre (near the fibre edge) star.
    pub edge: bool,
    /// FWHM (px).
    #[serde(skip)]
    pub fwhm_px: f64,
    /// Flux (e-).
    #[serde(skip)]
    pub flux: f64,
    /// G magnitude.
    #[serde(skip)]
    pub g_mag: f64,
}

/// One MOS frame's result: the LIFU solve's fields, matches per fibre; `method` is "fibres"
/// (identification is by construction: each fibre holds its star).
pub type MosSolution = Solution<FibreMatch>;

/// Solve one MOS frame.
pub fn solve_mos(
    profile: &InstrumentProfile,
    frame: crate::lifu::FrameView,
    ctx: &FrameContext,
    targets: &[FibreTarget],
    calibration: &[FibreCalibration],
    config: &MosConfig,
) -> MosSolution {
    let t0 = Instant::now();
    let mos = &profile.mos;
    let fail = |status: &'static str, message: String, n_ref: usize| MosSolution {
        method: "fibres",
        ..Solution::failed_in("MOS", status, message, 0, n_ref, t0)
    };
    if (frame.nx, frame.ny) != (mos.nx, mos.ny) {
        return fail(
            "error",
            format!("frame is {} x {} px; the MOS AG CCD is {} x {}", frame.nx, frame.ny, mos.nx, mos.ny),
            0,
        );
    }
    let geometry = mos.plate_geometry(&profile.optics);
    let fa = match FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry) {
        Ok(f) => f,
        Err(e) => return fail("error", format!("astrometry: {e}"), 0),
    };
    // The fibres in use: deployed, calibrated, not excluded.
    let mut used = Vec::new();
    for t in targets.iter().filter(|t| !config.exclude.contains(&t.fibre_id)) {
        let Some(cal) = calibration.iter().find(|c| c.fibre_id == t.fibre_id) else {
            return fail("error", format!("fibre {} has no calibration", t.fibre_id), 0);
        };
        used.push((t, cal));
    }
    if used.is_empty() {
        return fail("error", "no fibre deployed (or all excluded)".into(), 0);
    }
    let radius = mos.fibre_diameter_px() / 2.0;
    let regions: Vec<FibreRegion> = used.iter().map(|(_, c)| FibreRegion { x: c.ccd.x, y: c.ccd.y, radius }).collect();
    let Some((bias, measured)) = measure_fibres(frame.data, frame.nx, frame.ny, &regions, &config.detect) else {
        return fail("no_stars", "no usable pixels outside the fibres for the bias level".into(), used.len());
    };
    let tt = fa.sky().tt();
    let mut matches = Vec::new();
    let mut pairs = Vec::new();
    for ((t, cal), m) in used.iter().zip(&measured) {
        let map = mos.fibre_mapping(t.plate, 0.0, cal.ccd, cal.orientation_deg);
        let Ok(prepared) = PreparedStar::propagate(&t.star, tt) else { continue };
        let Some(expected_plate) = fa.plate(&prepared) else { continue };
        let expected_px = map.pixel(expected_plate);
        let Some(s) = m.source.as_ref().filter(|s| s.snr >= config.min_snr && s.flags & (1 | 32) == 0) else {
            continue;
        };
        // A star far fainter than the guide star is a field star that wandered into the
        // fibre, not the guide star (thin cloud passes: the limit is 5 % of the expected flux).
        let expected_flux = 10f64.powf(-0.4 * (t.g_mag - config.zero_point_g)) * frame.exposure_s;
        if s.flux < config.min_flux_fraction * expected_flux {
            continue;
        }
        let off = (s.x - cal.ccd.x).hypot(s.y - cal.ccd.y) / radius;
        let edge = off > config.edge_fraction || s.flags & 8 != 0;
        let measured_plate = map.plate(PixelXY { x: s.x, y: s.y });
        let sigma_mm = (s.x_err.hypot(s.y_err) / std::f64::consts::SQRT_2).max(0.02) / map.px_per_mm;
        matches.push(FibreMatch {
            fibre_id: t.fibre_id,
            source_id: t.source_id,
            x_px: s.x,
            y_px: s.y,
            expected_x_px: expected_px.x,
            expected_y_px: expected_px.y,
            snr: s.snr,
            edge,
            fwhm_px: s.fwhm,
            flux: s.flux,
            g_mag: t.g_mag,
        });
        let w = 1.0 / (sigma_mm * sigma_mm);
        pairs.push(PointPair {
            rx: expected_plate.x_mm,
            ry: expected_plate.y_mm,
            mx: measured_plate.x_mm,
            my: measured_plate.y_mm,
            wx: w,
            wy: w,
        });
    }
    let n_ref = used.len();
    if pairs.is_empty() {
        return MosSolution {
            n_reference: n_ref,
            ..fail(
                "no_stars",
                format!(
                    "no star above SNR {} in any of {n_ref} fibres (bias {:.1} ADU, noise {:.1})",
                    config.min_snr, bias.level, bias.sigma
                ),
                n_ref,
            )
        };
    }
    let rc = RigidConfig { weights_are_inverse_variances: true, clip_sigma: Some(4.0), ..RigidConfig::default() };
    let fit = match fit_rigid(&pairs, &rc) {
        Ok(f) => f,
        Err(e) => return fail("error", format!("rigid fit: {e}"), n_ref),
    };
    let scale = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3;
    let sign = pa_rotation_sign(&fa, &ctx.pointing, &geometry);
    // The error at the optical axis (the field centre).
    let a = mos.axis_plate;
    let (sn, cs) = fit.rotation_rad.sin_cos();
    let moved = PlateXY { x_mm: cs * a.x_mm - sn * a.y_mm + fit.tx, y_mm: sn * a.x_mm + cs * a.y_mm + fit.ty };
    let (s, s0) = (fa.standard_of_plate(&moved), fa.standard_of_plate(&a));
    let pe = PointingError {
        east_arcsec: -(s.xi - s0.xi) * ARCSEC_PER_RAD,
        north_arcsec: -(s.eta - s0.eta) * ARCSEC_PER_RAD,
        pa_deg: sign * fit.rotation_rad.to_degrees(),
        pa_sigma_deg: fit.covariance[0][0].max(0.0).sqrt().to_degrees(),
    };
    let px_arcsec = 1.0 / (profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * mos.px_per_mm());
    let n = matches.len();
    let transparency = median(
        matches.iter().map(|m| m.flux / (10f64.powf(-0.4 * (m.g_mag - config.zero_point_g)) * frame.exposure_s)),
    );
    let edges = matches.iter().filter(|m| m.edge).count();
    MosSolution {
        status: "matched",
        mode: "MOS",
        n_detected: n,
        n_reference: n_ref,
        n_matched: fit.used.iter().filter(|u| **u).count(),
        tx_mm: fit.tx,
        ty_mm: fit.ty,
        dx_arcsec: fit.tx / scale,
        dy_arcsec: fit.ty / scale,
        drot_deg: fit.rotation_rad.to_degrees(),
        rms_arcsec: fit.rms / scale,
        method: "fibres",
        elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
        message: format!(
            "{n} of {n_ref} fibres show their star{}{}",
            if fit.rotation_solved { "" } else { " (one star: translation only)" },
            if edges > 0 { format!("; {edges} off-centre (flagged)") } else { String::new() }
        ),
        fwhm_arcsec: seeing_estimate(matches.iter().map(|m| (m.snr, m.fwhm_px * px_arcsec))),
        transparency,
        matches,
        pointing_error: Some(pe),
        rotation_vif: Some(fit.rotation_vif),
    }
}

/// What to observe in MOS mode.
#[derive(Debug, Clone, PartialEq)]
pub struct MosPlan {
    /// OB identifier.
    pub ob_id: u64,
    /// Field.
    pub field: Pointing,
    /// The configured guide fibres.
    pub fibres: Vec<FibreTarget>,
    /// Science exposures.
    pub exposures: u32,
    /// Their length (s).
    pub exposure_s: f64,
    /// Readout gap (s).
    pub readout_s: f64,
    /// The site monitor's (DIMM) seeing at the start of the OB (arcsec): the measuring filter's
    /// starting width. None: the configuration's.
    pub seeing_arcsec: Option<f64>,
}

/// The MOS autoguider.
pub struct MosGuider<'a> {
    profile: &'a InstrumentProfile,
    /// Settings.
    pub config: MosConfig,
    /// The fibre calibration in use.
    pub calibration: Vec<FibreCalibration>,
    frame: u32,
}

fn seconds(a: &ag_astrometry::UtcTime, b: &ag_astrometry::UtcTime) -> f64 {
    match (a.tt(), b.tt()) {
        (Ok(x), Ok(y)) => x.years_since(&y) * 365.25 * 86400.0,
        _ => 0.0,
    }
}

/// Offsets of a hexagonal spiral (arcsec): rings of 6k points at k x `step`, out to `max` (at
/// most 50 rings). A hexagonal lattice covers the plane with fewer points than a square one for
/// the same largest gap (the fibre must catch the star somewhere), so a pointing error is found in
/// fewer frames.
pub fn spiral(step: f64, max: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    if !(step > 0.0 && max >= 0.0 && max / step <= 50.0) {
        return out;
    }
    let rings = (max / step).floor() as i32;
    // The six corner directions of a hexagon, walked along its sides.
    let dirs: [(f64, f64); 6] = std::array::from_fn(|k| {
        let a = std::f64::consts::PI / 3.0 * k as f64;
        (a.cos(), a.sin())
    });
    for k in 1..=rings {
        for side in 0..6 {
            let (c0, c1) = (dirs[side], dirs[(side + 1) % 6]);
            for j in 0..k {
                let f = j as f64 / k as f64;
                let x = (c0.0 + (c1.0 - c0.0) * f) * k as f64 * step;
                let y = (c0.1 + (c1.1 - c0.1) * f) * k as f64 * step;
                out.push((x, y));
            }
        }
    }
    out
}

impl<'a> MosGuider<'a> {
    /// A guider with the profile's default calibration.
    pub fn new(profile: &'a InstrumentProfile, config: MosConfig) -> Self {
        MosGuider { profile, config, calibration: default_calibration(profile), frame: 0 }
    }

    fn expose(&mut self, camera: &mut dyn Camera, t: f64) -> Result<(ag_devices::Frame, FrameContext)> {
        let frame = camera.expose(&ExposeRequest { exposure_s: t, window: None }).context("camera")?;
        self.frame += 1;
        let ctx = frame_context(&crate::frame::header_of(&frame), self.profile, &format!("AG frame {}", self.frame))?;
        Ok((frame, ctx))
    }

    fn row(
        &self,
        plan: &MosPlan,
        exposure: u32,
        phase: &'static str,
        ctx: &FrameContext,
        sol: &MosSolution,
    ) -> TelemetryRow {
        let pe = sol.pointing_error;
        TelemetryRow {
            ob_id: plan.ob_id,
            exposure,
            frame: self.frame,
            time_utc: ctx.conditions.utc.to_iso(),
            mode: ag_telemetry::Mode::Mos,
            phase: if phase == "acquisition" { ag_telemetry::Phase::Acquisition } else { ag_telemetry::Phase::Guiding },
            dx_arcsec: pe.map(|p| p.east_arcsec).unwrap_or(f64::NAN),
            dy_arcsec: pe.map(|p| p.north_arcsec).unwrap_or(f64::NAN),
            drot_mdeg: pe.map(|p| p.pa_deg * 1e3).unwrap_or(f64::NAN),
            applied_dx_arcsec: 0.0,
            applied_dy_arcsec: 0.0,
            applied_drot_mdeg: 0.0,
            n_stars: sol.n_matched,
            fwhm_arcsec: sol.fwhm_arcsec.unwrap_or(f64::NAN),
            transparency: sol.transparency.unwrap_or(f64::NAN),
            snr: median(sol.matches.iter().map(|m| m.snr)).unwrap_or(f64::NAN),
            status: sol.status.parse().unwrap_or_default(),
            zd_deg: ctx.zd_deg,
            rotator_deg: ctx.rotator_deg,
            wind_m_s: ctx.wind_m_s,
            true_dx_arcsec: f64::NAN,
            true_dy_arcsec: f64::NAN,
            true_drot_mdeg: f64::NAN,
        }
    }

    fn solve(&self, frame: &ag_devices::Frame, ctx: &FrameContext, t: f64, plan: &MosPlan) -> MosSolution {
        let view = crate::lifu::FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: t };
        solve_mos(self.profile, view, ctx, &plan.fibres, &self.calibration, &self.config)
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
        let acq = self.acquire(tcs, camera, plan, record);
        if !acq.success {
            return Ok((acq, None));
        }
        let g = self.guide(tcs, camera, clock, plan, record)?;
        Ok((acq, Some(g)))
    }

    /// Acquisition (with the spiral search when no fibre shows a star).
    pub fn acquire(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        plan: &MosPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> AcquisitionResult {
        if let Some(seeing) = plan.seeing_arcsec.filter(|s| s.is_finite() && *s > 0.1 && *s < 10.0) {
            self.config.detect.fwhm_px =
                seeing * self.profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * self.profile.mos.px_per_mm();
        }
        let t_start = tcs.time();
        let c = self.config.clone();
        let mut warnings = Vec::new();
        let mut last = None;
        let done = |success: bool, iterations, failure: String, warnings, last, t: &ag_astrometry::UtcTime| {
            AcquisitionResult {
                success,
                iterations,
                duration_s: seconds(t, &t_start),
                failure,
                warnings,
                last_error: last,
                first: None,
            }
        };
        let path =
            if c.spiral_step_arcsec > 0.0 { spiral(c.spiral_step_arcsec, c.spiral_max_arcsec) } else { Vec::new() };
        let frames = c.max_iterations.max(1) + path.len() + 1;
        let mut spiral_path = path.into_iter();
        let mut spiral_at = (0.0, 0.0);
        let mut solved = 0;
        let mut lone = 0;
        for iteration in 1..=frames {
            let (frame, ctx) = match self.expose(camera, c.acq_exposure_s) {
                Ok(f) => f,
                Err(e) => return done(false, iteration, format!("{e:#}"), warnings, last, &tcs.time()),
            };
            let sol = self.solve(&frame, &ctx, c.acq_exposure_s, plan);
            let mut row = self.row(plan, 0, "acquisition", &ctx, &sol);
            // During the spiral search one star is not enough to hand over: a field star that
            // strays into one fibre would lead the telescope astray; at the right place every
            // fibre shows its star at once.
            let searching = spiral_at != (0.0, 0.0) || lone >= 2;
            let enough = !searching || sol.n_detected >= 2.min(sol.n_reference);
            let Some(pe) = sol.pointing_error.filter(|_| sol.status == "matched" && enough) else {
                record(row, tcs);
                if sol.status == "error" {
                    return done(false, iteration, sol.message, warnings, last, &tcs.time());
                }
                if sol.status == "matched" {
                    warnings.push(format!(
                        "spiral search: frame {} shows only {} star(s); searching on",
                        self.frame, sol.n_detected
                    ));
                }
                // No star in any fibre: warn at once, then walk the spiral.
                if iteration == 1 {
                    warnings.push(format!("no signal in any fibre: {}", sol.message));
                }
                if c.spiral_step_arcsec <= 0.0 {
                    return done(
                        false,
                        iteration,
                        format!("no stars in the fibres: {}", sol.message),
                        warnings,
                        last,
                        &tcs.time(),
                    );
                }
                match spiral_path.next() {
                    Some(p) => {
                        if let Err(e) = tcs.offset(p.0 - spiral_at.0, p.1 - spiral_at.1) {
                            return done(
                                false,
                                iteration,
                                format!("spiral search: TCS refused: {e}"),
                                warnings,
                                last,
                                &tcs.time(),
                            );
                        }
                        spiral_at = p;
                        continue;
                    }
                    None => {
                        return done(
                            false,
                            iteration,
                            format!("no star in any fibre within the {:.0} arcsec spiral search", c.spiral_max_arcsec),
                            warnings,
                            last,
                            &tcs.time(),
                        )
                    }
                }
            };
            if searching {
                lone = 0;
            }
            if spiral_at != (0.0, 0.0) {
                warnings.push(format!(
                    "spiral search: a star appeared at ({:+.0}, {:+.0}) arcsec; handing over",
                    spiral_at.0, spiral_at.1
                ));
                spiral_at = (0.0, 0.0);
                spiral_path = Vec::new().into_iter();
            }
            last = Some((pe.east_arcsec, pe.north_arcsec, pe.pa_deg));
            let size = pe.east_arcsec.hypot(pe.north_arcsec);
            if size > c.max_offset_arcsec || !size.is_finite() {
                record(row, tcs);
                return done(
                    false,
                    iteration,
                    format!(
                        "solution asks for a {size:.0} arcsec offset, beyond the {:.0} arcsec limit: refused",
                        c.max_offset_arcsec
                    ),
                    warnings,
                    last,
                    &tcs.time(),
                );
            }
            if pe.pa_deg.abs() > c.encoder_fault_deg {
                warnings.push(format!(
                    "frame {}: rotation correction of {:.2} deg: possible rotator-encoder fault",
                    self.frame, pe.pa_deg
                ));
            }
            let converged = size < c.converge_arcsec
                && pe.pa_deg.abs() < c.converge_rot_deg
                && sol.rms_arcsec < c.converge_rms_arcsec
                && sol.n_detected >= 2.min(sol.n_reference);
            // One star centred, yet no other fibre lights up although three or more are
            // deployed: it is a field star in a fibre, not a guide star. Search on.
            if sol.n_detected == 1 && sol.n_reference >= 3 && size < c.converge_arcsec {
                lone += 1;
                if lone == 2 {
                    warnings.push(format!(
                        "frame {}: one fibre's star is centred but no other fibre shows one: probably a field star; spiral search",
                        self.frame
                    ));
                }
            } else if sol.n_detected >= 2 {
                lone = 0;
            }
            let rot = if sol.n_detected >= 2 { pe.pa_deg } else { 0.0 };
            if let Err(e) = tcs.offset(-pe.east_arcsec, -pe.north_arcsec).and_then(|_| {
                if rot.abs() > 1e-5 {
                    tcs.rotator_offset(-rot)
                } else {
                    Ok(())
                }
            }) {
                record(row, tcs);
                return done(false, iteration, format!("TCS refused the offset: {e}"), warnings, last, &tcs.time());
            }
            row.applied_dx_arcsec = -pe.east_arcsec;
            row.applied_dy_arcsec = -pe.north_arcsec;
            row.applied_drot_mdeg = -rot * 1e3;
            record(row, tcs);
            if converged {
                return done(true, iteration, String::new(), warnings, last, &tcs.time());
            }
            solved += 1;
            if solved >= c.max_iterations {
                return done(
                    false,
                    iteration,
                    format!("not converged after {solved} solved frames"),
                    warnings,
                    last,
                    &tcs.time(),
                );
            }
        }
        done(false, c.max_iterations, "acquisition frame limit reached".into(), warnings, last, &tcs.time())
    }

    fn guide(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
        plan: &MosPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> Result<GuidingResult> {
        let c = self.config.clone();
        tcs.set_guiding(true).context("closing the guide loop")?;
        let (mut n_frames, mut n_lost, mut lost_run) = (0, 0, 0);
        let mut integral = (0.0f64, 0.0f64, 0.0f64);
        let mut failure = String::new();
        'exposures: for exposure in 1..=plan.exposures {
            let start = tcs.time();
            let span = plan.exposure_s + if exposure < plan.exposures { plan.readout_s } else { 0.0 };
            while seconds(&tcs.time(), &start) + c.guide_exposure_s <= span + 1e-9 {
                let (frame, ctx) = self.expose(camera, c.guide_exposure_s)?;
                clock.sleep(c.frame_overhead_s);
                n_frames += 1;
                let sol = self.solve(&frame, &ctx, c.guide_exposure_s, plan);
                let mut row = self.row(plan, exposure, "guiding", &ctx, &sol);
                let Some(pe) = sol.pointing_error.filter(|_| sol.status == "matched") else {
                    n_lost += 1;
                    lost_run += 1;
                    record(row, tcs);
                    if lost_run >= 6 {
                        failure = format!("no star in the fibres for {lost_run} consecutive frames");
                        break 'exposures;
                    }
                    continue;
                };
                lost_run = 0;
                let rot = if sol.n_detected >= 2 { pe.pa_deg } else { 0.0 };
                let wild = pe.east_arcsec.hypot(pe.north_arcsec) > 5.0 || rot.abs() > 0.2;
                let mut corr = GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg: rot };
                // As for LIFU: a slow integral removes the fixed-gain loop's lag behind drifts.
                if !wild && c.drift_gain > 0.0 {
                    let lim = 1.0 / c.drift_gain;
                    integral.0 = (integral.0 + pe.east_arcsec).clamp(-lim, lim);
                    integral.1 = (integral.1 + pe.north_arcsec).clamp(-lim, lim);
                    integral.2 = (integral.2 + rot).clamp(-0.05 / c.drift_gain, 0.05 / c.drift_gain);
                    corr.dx_arcsec += c.drift_gain * integral.0;
                    corr.dy_arcsec += c.drift_gain * integral.1;
                    corr.drot_deg += c.drift_gain * integral.2;
                }
                if wild {
                    row.status = ag_telemetry::FrameStatus::RefusedWild;
                    n_lost += 1;
                } else {
                    tcs.guide(corr).context("sending the guide correction")?;
                    row.applied_dx_arcsec = corr.dx_arcsec;
                    row.applied_dy_arcsec = corr.dy_arcsec;
                    row.applied_drot_mdeg = corr.drot_deg * 1e3;
                    row.status = ag_telemetry::FrameStatus::Guiding;
                }
                record(row, tcs);
            }
        }
        tcs.set_guiding(false).ok();
        if n_frames == 0 {
            bail!("no guide frame fits in the exposures");
        }
        let guide_star = plan.fibres.first().map(|f| f.source_id).unwrap_or(0);
        Ok(GuidingResult { n_frames, n_lost, failure, guide_star })
    }
}

/// The columns of a fibre set-up file (FIBRES.csv, issue 7 contract): each fibre, whether it
/// is deployed, its plate position and rotation, then the guide star's Gaia astrometry.
pub const FIBRE_COLUMNS: [&str; 14] = [
    "fibre_id",
    "deployed",
    "plate_x_mm",
    "plate_y_mm",
    "plate_rot_deg",
    "source_id",
    "ra",
    "dec",
    "pmra",
    "pmdec",
    "parallax",
    "radial_velocity",
    "phot_g_mean_mag",
    "ref_epoch",
];

/// The columns of a fibre calibration file (CAL.csv). A star displaced by (u, v) mm along the
/// fibre's own plate axes (the plate axes turned by plate_rot_deg) appears at
/// `ccd + R(orientation) Flip s (u, v)` px, where `s` = relay magnification / pixel size, `Flip`
/// negates u when the profile's `mos.flip_x` is set, and `R` turns counter-clockwise.
pub const CALIBRATION_COLUMNS: [&str; 5] = ["fibre_id", "ccd_x_px", "ccd_y_px", "orientation_deg", "diameter_px"];

/// Write a fibre set-up: the deployed fibres, then the profile's other fibres as parked.
pub fn write_fibres(profile: &InstrumentProfile, targets: &[FibreTarget], w: impl std::io::Write) -> Result<()> {
    let mut w = csv::Writer::from_writer(w);
    w.write_record(FIBRE_COLUMNS)?;
    for f in &profile.mos.fibres {
        match targets.iter().find(|t| t.fibre_id == f.id) {
            Some(t) => {
                let s = &t.star;
                w.write_record([
                    t.fibre_id.to_string(),
                    "1".into(),
                    format!("{:.6}", t.plate.x_mm),
                    format!("{:.6}", t.plate.y_mm),
                    "0.0".into(),
                    t.source_id.to_string(),
                    format!("{:.12}", s.ra_deg),
                    format!("{:.12}", s.dec_deg),
                    format!("{:.6}", s.pmra_masyr),
                    format!("{:.6}", s.pmdec_masyr),
                    format!("{:.6}", s.parallax_mas),
                    format!("{:.3}", s.rv_kms),
                    format!("{:.5}", t.g_mag),
                    format!("{:.1}", s.ref_epoch_jyear),
                ])?;
            }
            None => {
                let mut rec = vec![f.id.to_string(), "0".into()];
                rec.extend(std::iter::repeat_n(String::new(), FIBRE_COLUMNS.len() - 2));
                w.write_record(rec)?;
            }
        }
    }
    w.flush()?;
    Ok(())
}

/// Write a calibration.
pub fn write_calibration(profile: &InstrumentProfile, cal: &[FibreCalibration], w: impl std::io::Write) -> Result<()> {
    let mut w = csv::Writer::from_writer(w);
    w.write_record(CALIBRATION_COLUMNS)?;
    for c in cal {
        w.write_record([
            c.fibre_id.to_string(),
            format!("{:.4}", c.ccd.x),
            format!("{:.4}", c.ccd.y),
            format!("{:.4}", c.orientation_deg),
            format!("{:.3}", profile.mos.fibre_diameter_px()),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// Rows of a CSV by column name; errors name the file, line and column.
fn rows(path: &std::path::Path, columns: &[&str]) -> Result<Vec<Vec<f64>>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header: Vec<String> = r
        .headers()
        .with_context(|| format!("{}: header", path.display()))?
        .iter()
        .map(|h| h.trim().to_string())
        .collect();
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| header.iter().position(|h| h == c).with_context(|| format!("{}: no column {c:?}", path.display())))
        .collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (n, rec) in r.records().enumerate() {
        let rec = rec.with_context(|| format!("{} line {}", path.display(), n + 2))?;
        let mut row = Vec::with_capacity(idx.len());
        for (&i, c) in idx.iter().zip(columns) {
            let text = rec.get(i).unwrap_or("").trim();
            let v: f64 = if text.is_empty() && matches!(*c, "pmra" | "pmdec" | "parallax" | "radial_velocity") {
                0.0
            } else {
                text.parse().ok().with_context(|| {
                    format!("{} line {}, column {c}: {text:?} is not a number", path.display(), n + 2)
                })?
            };
            if !v.is_finite() {
                bail!("{} line {}, column {c}: {text:?} is not finite", path.display(), n + 2);
            }
            row.push(v);
        }
        out.push(row);
    }
    Ok(out)
}

/// Read a fibre set-up (FIBRES.csv): the deployed fibres (parked ones are skipped).
pub fn read_fibres(path: &std::path::Path) -> Result<Vec<FibreTarget>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header: Vec<String> = r.headers()?.iter().map(|h| h.trim().to_string()).collect();
    let col =
        |c: &str| header.iter().position(|h| h == c).with_context(|| format!("{}: no column {c:?}", path.display()));
    let idx: Vec<usize> = FIBRE_COLUMNS.iter().map(|c| col(c)).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (n, rec) in r.records().enumerate() {
        let line = n + 2;
        let rec = rec.with_context(|| format!("{} line {line}", path.display()))?;
        let field = |k: usize| rec.get(idx[k]).unwrap_or("").trim().to_string();
        let num = |k: usize, default: Option<f64>| -> Result<f64> {
            let t = field(k);
            if t.is_empty() {
                if let Some(d) = default {
                    return Ok(d);
                }
            }
            let v: f64 = t.parse().ok().with_context(|| {
                format!("{} line {line}, column {}: {t:?} is not a number", path.display(), FIBRE_COLUMNS[k])
            })?;
            if !v.is_finite() {
                bail!("{} line {line}, column {}: {t:?} is not finite", path.display(), FIBRE_COLUMNS[k]);
            }
            Ok(v)
        };
        let deployed = num(1, None)?;
        if deployed == 0.0 {
            continue;
        }
        let id_text = field(5);
        let source_id: i64 = id_text
            .parse()
            .ok()
            .with_context(|| format!("{} line {line}, column source_id: {id_text:?}", path.display()))?;
        let rot = num(4, Some(0.0))?;
        if rot != 0.0 {
            bail!(
                "{} line {line}: plate_rot_deg {rot} is not supported yet (fibre ends are assumed plate-aligned)",
                path.display()
            );
        }
        out.push(FibreTarget {
            fibre_id: num(0, None)? as u32,
            source_id,
            star: CatalogueStar {
                ra_deg: num(6, None)?,
                dec_deg: num(7, None)?,
                pmra_masyr: num(8, Some(0.0))?,
                pmdec_masyr: num(9, Some(0.0))?,
                parallax_mas: num(10, Some(0.0))?,
                rv_kms: num(11, Some(0.0))?,
                ref_epoch_jyear: num(13, Some(2016.0))?,
            },
            g_mag: num(12, None)?,
            plate: PlateXY { x_mm: num(2, None)?, y_mm: num(3, None)? },
        });
    }
    if out.is_empty() {
        bail!("{}: no deployed fibres", path.display());
    }
    Ok(out)
}

/// Read a fibre calibration (CAL.csv).
pub fn read_calibration(path: &std::path::Path) -> Result<Vec<FibreCalibration>> {
    let out: Vec<FibreCalibration> = rows(path, &CALIBRATION_COLUMNS[..4])?
        .iter()
        .map(|v| FibreCalibration { fibre_id: v[0] as u32, ccd: PixelXY { x: v[1], y: v[2] }, orientation_deg: v[3] })
        .collect();
    if out.is_empty() {
        bail!("{}: no fibres", path.display());
    }
    Ok(out)
}
