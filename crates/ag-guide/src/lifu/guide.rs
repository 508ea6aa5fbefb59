//! LIFU guiding, one frame at a time: the guide stars measured in regions of interest about
//! their expected places, the rotation through a Kalman filter with a conditioning monitor,
//! translation at the filtered rotation, the drift integral and the correction gate.

use ag_astrometry::{FrameAstrometry, InstrumentProfile, ObservingConditions, PixelXY, PlateXY};
use ag_devices::{GuideCorrection, Tcs};
use ag_imaging::{measure_fibres, FibreRegion};
use ag_match::{fit_rigid, PointPair, RigidConfig};

use super::guider::{LifuConfig, LifuGuider, Strategy};
use super::solve::{blend_shift_px, centroid_sigma_px, median, pa_rotation_sign, pointing_error_at_target};
use super::solve::{seeing_estimate, usable, RefStar};
use crate::algorithms::{CorrectionGate, DriftIntegral, RotationKalman, RotationUpdate};
use crate::engine::{GuideFrame, GuideFrameKind};
use crate::error::Result;
use crate::telemetry::{FrameStatus, Phase};

/// A guide star measured on a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct StarPair {
    /// Index in the reference stars.
    index: usize,
    /// Expected plate position (mm).
    expected: PlateXY,
    /// Measured plate position (mm).
    measured: PlateXY,
    /// Position error (mm, 1 sigma per axis, blending included).
    sigma_mm: f64,
    /// SNR.
    snr: f64,
    /// FWHM (px).
    fwhm_px: f64,
    /// Expected detector position (px).
    expected_px: PixelXY,
    /// Flux (e-).
    flux: f64,
}

/// Guiding's state between frames.
#[derive(Debug, Clone)]
pub(super) struct GuideState {
    /// The settings for this OB (the acquisition's seeing in the measuring filter).
    pub(super) c: LifuConfig,
    fwhm_px: f64,
    filter: RotationKalman,
    integral: DriftIntegral,
    gate: CorrectionGate,
    /// Last measured mean shift of the stars from their expected places (px).
    shift_px: (f64, f64),
    /// What the TCS will remove of the rotation, in plate radians (the filter's prediction).
    last_sent_rot: f64,
    last_time: ag_astrometry::UtcTime,
    /// Baseline: the guide positions' astrometry, fixed for the science exposure.
    fixed: Option<FrameAstrometry>,
}

impl GuideState {
    pub(super) fn dithered(&mut self) {
        self.shift_px = (0.0, 0.0);
        self.last_sent_rot = 0.0;
        self.integral.reset();
    }
}

impl LifuGuider<'_> {
    /// Guiding begins (the loop is closed).
    pub(super) fn start_guiding(&mut self, tcs: &dyn Tcs) {
        let mut c = self.config.clone();
        // The seeing as the acquisition measured it. (Not followed frame by frame: the FWHM
        // measured in a region depends on the filter it was measured with, and feeding it back
        // ran away in testing.)
        let fwhm_px = self.solver.fwhm_px();
        c.solve.set_fwhm_px(fwhm_px);
        let integral = DriftIntegral::new(
            if c.strategy == Strategy::Improved { c.drift_gain } else { 0.0 },
            c.drift_integral_limit_arcsec,
            c.drift_integral_limit_rot_deg,
        );
        let gate =
            CorrectionGate { max_arcsec: c.guide_search_arcsec * c.gate_search_factor, max_rot_deg: c.gate_rot_deg };
        self.guide = Some(GuideState {
            c,
            fwhm_px,
            filter: RotationKalman::default(),
            integral,
            gate,
            shift_px: (0.0, 0.0),
            last_sent_rot: 0.0,
            last_time: tcs.time(),
            fixed: None,
        });
    }

    /// A science exposure begins: the baseline fixes its guide positions from its start.
    pub(super) fn start_exposure(&mut self, tcs: &dyn Tcs) -> Result<()> {
        let geometry = self.profile.lifu.plate_geometry(&self.profile.optics);
        let (cond, field) = self.conditions(tcs)?;
        let Some(g) = self.guide.as_mut() else { return Ok(()) };
        g.fixed = None;
        if g.c.strategy == Strategy::Baseline {
            let cond = ObservingConditions { utc: cond.utc.plus_seconds(g.c.guide_exposure_s / 2.0)?, ..cond };
            g.fixed = Some(FrameAstrometry::new(&cond, &field, &geometry)?);
        }
        Ok(())
    }

    /// Measure one guide frame of science exposure `exposure`.
    pub(super) fn measure_guide_frame(&mut self, frame: ag_devices::Frame, exposure: u32) -> Result<GuideFrame> {
        let ctx = self.context_of(&frame)?;
        let profile = self.profile;
        let geometry = profile.lifu.plate_geometry(&profile.optics);
        let Some(mut g) = self.guide.take() else {
            return Err(crate::error::invalid!("a guide frame came before guiding began"));
        };
        let fixed = g.fixed.take();
        let fa_now;
        let fa = match &fixed {
            Some(f) => f,
            None => {
                fa_now = match FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry) {
                    Ok(f) => f,
                    Err(e) => {
                        self.guide = Some(g);
                        return Err(e.into());
                    }
                };
                &fa_now
            }
        };
        let refs = &self.prepared.refs;
        let guide = self.prepared.guide;
        let (pairs, found_any) = measure_stars(profile, &g, fa, refs, guide, &frame);
        let c = &g.c;
        let mut row = self.row(exposure, Phase::Guiding, &ctx, "guiding");
        row.n_stars = pairs.len();
        row.fwhm_arcsec = seeing_estimate(pairs.iter().map(|p| (p.snr, p.fwhm_px * profile.lifu.pixel_scale_arcsec)))
            .unwrap_or(f64::NAN);
        let zp = c.solve.zero_point_g;
        row.transparency = median(
            pairs
                .iter()
                .map(|p| p.flux * c.solve.gain / (10f64.powf(-0.4 * (refs[p.index].g_mag - zp)) * c.guide_exposure_s)),
        )
        .unwrap_or(f64::NAN);
        row.snr = pairs.iter().find(|p| p.index == guide).map(|p| p.snr).unwrap_or(f64::NAN);
        let strategy = c.strategy;
        let guide_seen = pairs.iter().any(|p| p.index == guide);
        if pairs.is_empty() || (strategy == Strategy::Baseline && !guide_seen) {
            row.status = if found_any { FrameStatus::Lost } else { FrameStatus::NoStars };
            g.fixed = fixed;
            self.guide = Some(g);
            return Ok(GuideFrame { row, correction: None, kind: GuideFrameKind::Lost });
        }
        // Shift for the next frame's search.
        let det = &profile.lifu.detector;
        let n = pairs.len() as f64;
        g.shift_px = (
            pairs.iter().map(|p| det.pixel(p.measured).x - p.expected_px.x).sum::<f64>() / n,
            pairs.iter().map(|p| det.pixel(p.measured).y - p.expected_px.y).sum::<f64>() / n,
        );
        let now = ctx.conditions.utc;
        let dt = now.seconds_since(&g.last_time).unwrap_or(0.0).max(0.0);
        g.last_time = now;
        let sign = pa_rotation_sign(fa, &ctx.pointing, &geometry);
        let (rot, t_mm, status) = match strategy {
            Strategy::Baseline => {
                let p = pairs.iter().find(|p| p.index == guide).unwrap_or(&pairs[0]);
                (0.0, (p.measured.x_mm - p.expected.x_mm, p.measured.y_mm - p.expected.y_mm), FrameStatus::Guiding)
            }
            Strategy::Improved => {
                let status = update_rotation(profile, &mut g, &pairs, dt);
                let rot = g.filter.rotation();
                (rot, weighted_translation(&pairs, rot), status)
            }
        };
        let c = &g.c;
        let pe = pointing_error_at_target(profile, fa, rot, t_mm, sign, g.filter.variance());
        // Rotation is corrected only once the filter knows it well (conditioning monitor).
        let rot_enabled = strategy == Strategy::Improved
            && g.filter.initialised()
            && g.filter.variance().sqrt().to_degrees() < c.rotation_enable_sigma_deg;
        let drot_deg = if rot_enabled { pe.pa_deg } else { 0.0 };
        let wild = g.gate.refuses(pe.east_arcsec, pe.north_arcsec, drot_deg);
        let mut correction = GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg };
        if !wild {
            g.integral.apply(pe.east_arcsec, pe.north_arcsec, drot_deg, &mut correction);
        }
        g.last_sent_rot = if rot_enabled { sign * correction.drot_deg.to_radians() } else { 0.0 };
        row.dx_arcsec = pe.east_arcsec;
        row.dy_arcsec = pe.north_arcsec;
        // The baseline measures no rotation (one star): none is reported, not zero.
        row.drot_mdeg = if strategy == Strategy::Baseline { f64::NAN } else { pe.pa_deg * 1e3 };
        let out = if wild {
            row.status = FrameStatus::RefusedWild;
            g.last_sent_rot = 0.0;
            GuideFrame { row, correction: None, kind: GuideFrameKind::Refused }
        } else {
            row.applied_dx_arcsec = correction.dx_arcsec;
            row.applied_dy_arcsec = correction.dy_arcsec;
            row.applied_drot_mdeg = correction.drot_deg * 1e3;
            row.status = status;
            GuideFrame { row, correction: Some(correction), kind: GuideFrameKind::Guided }
        };
        g.fixed = fixed;
        self.guide = Some(g);
        Ok(out)
    }
}

/// The rotation filter's predict and update from this frame's stars; the frame's status.
fn update_rotation(profile: &InstrumentProfile, g: &mut GuideState, pairs: &[StarPair], dt: f64) -> FrameStatus {
    let c = &g.c;
    // Predict: the TCS removed gain x what was sent last time.
    g.filter.predict(c.tcs_gain * g.last_sent_rot, c.rotation_process_deg2_per_s.to_radians().to_radians(), dt);
    if pairs.len() < c.rotation_min_stars {
        return FrameStatus::RotOff;
    }
    let det = &profile.lifu.detector;
    let pp: Vec<PointPair> = pairs
        .iter()
        .map(|p| PointPair {
            rx: p.expected.x_mm,
            ry: p.expected.y_mm,
            mx: p.measured.x_mm,
            my: p.measured.y_mm,
            wx: 1.0 / (p.sigma_mm * p.sigma_mm),
            wy: 1.0 / (p.sigma_mm * p.sigma_mm),
        })
        .collect();
    let centre = det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
    let rc = RigidConfig {
        centre: (centre.x_mm, centre.y_mm),
        // Relative weights: the covariance is scaled by the reduced chi-square, so an
        // optimistic centroid error does not make the filter overconfident.
        weights_are_inverse_variances: false,
        clip_sigma: Some(c.rotation_clip_sigma),
        ..RigidConfig::default()
    };
    let Ok(fit) = fit_rigid(&pp, &rc) else { return FrameStatus::Guiding };
    let var = fit.covariance[0][0];
    let good = fit.rotation_solved && var.is_finite() && var.sqrt().to_degrees() < c.rotation_max_sigma_deg;
    if !good {
        return FrameStatus::RotDegenerate;
    }
    match g.filter.update(fit.rotation_rad, var) {
        RotationUpdate::Used => FrameStatus::Guiding,
        RotationUpdate::Outlier => FrameStatus::RotOutlier,
    }
}

/// Translation with the rotation fixed at `rot` (weighted mean of the stars' offsets).
fn weighted_translation(pairs: &[StarPair], rot: f64) -> (f64, f64) {
    let (sn, cs) = rot.sin_cos();
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for p in pairs {
        let w = 1.0 / (p.sigma_mm * p.sigma_mm);
        sx += w * (p.measured.x_mm - (cs * p.expected.x_mm - sn * p.expected.y_mm));
        sy += w * (p.measured.y_mm - (sn * p.expected.x_mm + cs * p.expected.y_mm));
        sw += w;
    }
    (sx / sw, sy / sw)
}

/// Measure the expected stars in regions of interest; the accepted pairs, and whether any
/// region could be measured at all.
fn measure_stars(
    profile: &InstrumentProfile,
    g: &GuideState,
    fa: &FrameAstrometry,
    refs: &[RefStar],
    guide: usize,
    frame: &ag_devices::Frame,
) -> (Vec<StarPair>, bool) {
    let c = &g.c;
    let det = &profile.lifu.detector;
    let px_mm = det_px_mm(profile);
    let (shift_px, fwhm_px) = (g.shift_px, g.fwhm_px);
    // Identify: each expected star is measured in a region of interest of the search radius
    // about its expected place (plus the last measured shift), as a guider reads its boxes: no
    // full-frame detection. The region: the search radius, and in bad seeing at least
    // `roi_min_fwhm` FWHM (a profile cut by its box pulls the centroid towards the box centre).
    // A catalogue neighbour inside it, brighter than the star + `blend_delta_mag`, makes a
    // blend, which is not used (its centroid is not the catalogue position).
    let search_px = (c.guide_search_arcsec / profile.lifu.pixel_scale_arcsec).max(c.roi_min_fwhm * fwhm_px);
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
    let baseline = c.strategy == Strategy::Baseline;
    let chosen: Vec<(usize, PlateXY, PixelXY)> = on
        .iter()
        .filter(|&&(i, _, e)| {
            if baseline {
                return i == guide;
            }
            let blended = on.iter().any(|&(j, _, f)| {
                j != i && (f.x - e.x).hypot(f.y - e.y) < blend_px && refs[j].g_mag < refs[i].g_mag + c.blend_delta_mag
            });
            i == guide || !blended
        })
        .take(c.max_guide_stars)
        .copied()
        .collect();
    let regions: Vec<FibreRegion> = chosen
        .iter()
        .map(|&(_, _, e)| FibreRegion { x: e.x + shift_px.0, y: e.y + shift_px.1, radius: search_px })
        .collect();
    let measured = measure_fibres(&frame.data, frame.nx, frame.ny, &regions, &c.solve.detect);
    let mut pairs = Vec::new();
    let neighbours: Vec<(PixelXY, f64)> = on.iter().map(|&(j, _, f)| (f, refs[j].g_mag)).collect();
    if let Some((_, ms)) = &measured {
        for ((&(i, plate, e), m), region) in chosen.iter().zip(ms).zip(&regions) {
            let Some(s) = m.source.as_ref().filter(|s| usable(s)) else { continue };
            // A centroid at the region's rim is another star's wing coming in, not the star
            // looked for.
            if (s.x - region.x).hypot(s.y - region.y) > region.radius - c.rim_fwhm * fwhm_px {
                continue;
            }
            let m = det.plate(PixelXY { x: s.x, y: s.y });
            // The centroid error with its floor, and the pull of catalogue neighbours, which
            // grows with the seeing.
            let blend = blend_shift_px(e, refs[i].g_mag, &neighbours, fwhm_px);
            let sigma_mm = centroid_sigma_px(s).hypot(blend) * px_mm;
            pairs.push(StarPair {
                index: i,
                expected: plate,
                measured: m,
                sigma_mm,
                snr: s.snr,
                fwhm_px: s.fwhm,
                expected_px: e,
                flux: s.flux,
            });
        }
    }
    reject_impostors(&mut pairs, refs, guide, c, px_mm);
    (pairs, measured.is_some())
}

/// A star far brighter or fainter than its catalogue magnitude says (against the frame's
/// median ratio) is not the star looked for: a brighter neighbour, or a fainter one in place of
/// a missing star. Seen in testing: a G = 20 star "measured" at SNR 50 in a corner set the
/// field's rotation 0.23 deg wrong. And one star, one measurement: two regions that found the
/// same star drop both. The guide star is kept.
fn reject_impostors(pairs: &mut Vec<StarPair>, refs: &[RefStar], guide: usize, c: &LifuConfig, px_mm: f64) {
    let zp = c.solve.zero_point_g;
    let ratio = |p: &StarPair| p.flux / 10f64.powf(-0.4 * (refs[p.index].g_mag - zp));
    if pairs.len() >= c.flux_check_min_stars {
        if let Some(m) = median(pairs.iter().map(ratio)) {
            let (lo, hi) = c.flux_ratio_range;
            pairs.retain(|p| {
                let r = ratio(p) / m;
                (lo..=hi).contains(&r) || p.index == guide
            });
        }
    }
    let same = |a: &PlateXY, b: &PlateXY| (a.x_mm - b.x_mm).hypot(a.y_mm - b.y_mm) < px_mm;
    let shared: Vec<bool> =
        pairs.iter().map(|p| pairs.iter().filter(|q| same(&p.measured, &q.measured)).count() > 1).collect();
    let mut k = 0;
    pairs.retain(|p| {
        k += 1;
        !shared[k - 1] || p.index == guide
    });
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
