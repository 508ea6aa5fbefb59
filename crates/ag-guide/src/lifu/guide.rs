//! LIFU guiding, one frame at a time: the guide stars measured in regions of interest about
//! their expected places, the rotation through a Kalman filter with a conditioning monitor,
//! translation at the filtered rotation, the drift integral and the correction gate.

use ag_astrometry::{FrameAstrometry, InstrumentProfile, ObservingConditions, PixelXY, PlateXY};
use ag_devices::{GuideCorrection, Tcs};
use ag_imaging::{measure_fibres, FibreRegion};

use super::guider::{GuidePositions, LifuConfig, LifuGuider};
use super::solve::{blend_shift_px, centroid_sigma_px, median, pa_rotation_sign, pointing_error_at_target};
use super::solve::{usable, RefStar};
use crate::algorithms::{CorrectionLimits, DriftIntegral, GuideAlgorithm, KalmanSettings, StarPair};
use crate::engine::{GuideFrame, GuideFrameKind};
use crate::error::Result;
use crate::seeing::{follow_fwhm, seeing_estimate};
use crate::telemetry::{FrameStatus, Phase};

/// Guiding's state between frames.
#[derive(Debug)]
pub(super) struct GuideState {
    /// The settings for this OB (the acquisition's seeing in the measuring filter).
    pub(super) c: LifuConfig,
    fwhm_px: f64,
    /// The guide algorithm chosen by name in the configuration.
    algorithm: Box<dyn GuideAlgorithm>,
    integral: DriftIntegral,
    limits: CorrectionLimits,
    /// Last measured mean shift of the stars from their expected places (px).
    shift_px: (f64, f64),
    last_time: ag_astrometry::UtcTime,
    /// Baseline: the guide positions' astrometry, fixed for the science exposure.
    fixed: Option<FrameAstrometry>,
}

impl GuideState {
    pub(super) fn dithered(&mut self) {
        self.shift_px = (0.0, 0.0);
        self.algorithm.dithered();
        self.integral.reset();
    }
}

impl LifuGuider<'_> {
    /// Guiding begins (the loop is closed).
    pub(super) fn start_guiding(&mut self, tcs: &dyn Tcs) {
        let mut c = self.config.clone();
        // The seeing as the acquisition measured it, followed from there a little each frame
        // (`follow_fwhm`: the FWHM measured in a region depends on the filter it was measured
        // with, and fed back whole it ran away in testing).
        let fwhm_px = self.solver.fwhm_px();
        c.solve.set_fwhm_px(fwhm_px);
        let integral = DriftIntegral::new(c.drift_gain, c.drift_integral_limit_arcsec, c.drift_integral_limit_rot_deg);
        let limits = CorrectionLimits {
            max_arcsec: c.guide_search_arcsec * c.gate_search_factor,
            max_rot_deg: c.gate_rot_deg,
            max_rate_arcsec_per_s: c.max_rate_arcsec_per_s,
        };
        let algorithm = c.guide_algorithm.build(KalmanSettings {
            tcs_gain: c.tcs_gain,
            process_rad2_per_s: c.rotation_process_deg2_per_s.to_radians().to_radians(),
            min_stars: c.rotation_min_stars,
            clip_sigma: c.rotation_clip_sigma,
            max_sigma_deg: c.rotation_max_sigma_deg,
            enable_sigma_deg: c.rotation_enable_sigma_deg,
            start_sigma_deg: self.acq.pa.sigma_deg().or(Some(c.converge_rot_deg)),
            systematic_mm: c.rotation_systematic_arcsec * self.profile.optics.focal_plane_scale_um_per_arcsec * 1e-3,
        });
        self.guide = Some(GuideState {
            c,
            fwhm_px,
            algorithm,
            integral,
            limits,
            shift_px: (0.0, 0.0),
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
        if g.c.guide_positions == GuidePositions::PerExposure {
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
        let det = &profile.lifu.detector;
        let mark = |p: &StarPair| {
            let m = det.pixel(p.measured);
            crate::engine::StarMark {
                source_id: refs[p.index].source_id,
                x_px: Some(m.x),
                y_px: Some(m.y),
                expected_x_px: p.expected_px.x,
                expected_y_px: p.expected_px.y,
            }
        };
        let valid = self.valid_region();
        let px_per_arcsec = px_per_arcsec(&ctx, &geometry, det, &refs[guide].prepared);
        self.detail = Some(crate::engine::FrameDetail {
            frame: self.frame,
            valid,
            px_per_arcsec,
            stars: pairs.iter().map(mark).collect(),
            guide: pairs.iter().find(|p| p.index == guide).map(|p| {
                let m = mark(p);
                crate::engine::GuideMark {
                    source_id: m.source_id,
                    x_px: m.x_px,
                    y_px: m.y_px,
                    guide_x_px: m.expected_x_px,
                    guide_y_px: m.expected_y_px,
                    flux_adu: Some(p.flux),
                }
            }),
            ..Default::default()
        });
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
        // Follow the seeing: it wanders by up to a factor of two within an OB (Racine 1996), and
        // a filter held at acquisition's 0.98 arcsec lost the stars at 0.4 (seed 239 of the
        // paper's LIFU OBs in the twin).
        if let Some(f) = follow_fwhm(g.fwhm_px, pairs.iter().map(|p| (p.snr, p.fwhm_px))) {
            g.fwhm_px = f;
            g.c.solve.set_fwhm_px(f);
        }
        let guide_seen = pairs.iter().any(|p| p.index == guide);
        if pairs.is_empty() || (g.algorithm.guide_star_only() && !guide_seen) {
            row.status = if found_any { FrameStatus::Lost } else { FrameStatus::NoStars };
            g.fixed = fixed;
            self.guide = Some(g);
            return Ok(GuideFrame { row, correction: None, kind: GuideFrameKind::Lost, notice: None });
        }
        // Shift for the next frame's search.
        let n = pairs.len() as f64;
        g.shift_px = (
            pairs.iter().map(|p| det.pixel(p.measured).x - p.expected_px.x).sum::<f64>() / n,
            pairs.iter().map(|p| det.pixel(p.measured).y - p.expected_px.y).sum::<f64>() / n,
        );
        let now = ctx.conditions.utc;
        let dt = now.seconds_since(&g.last_time).unwrap_or(0.0).max(0.0);
        g.last_time = now;
        let sign = pa_rotation_sign(fa, &ctx.pointing, &geometry);
        let centre = det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
        let est = g.algorithm.estimate(&pairs, guide, dt, (centre.x_mm, centre.y_mm));
        let notice = g.algorithm.notice();
        let pe =
            pointing_error_at_target(profile, fa, est.rotation_rad, est.translation_mm, sign, est.rotation_variance);
        // Rotation is corrected only once the algorithm knows it well (conditioning monitor).
        let drot_deg = if est.rotation_usable && self.config.rotator { pe.pa_deg } else { 0.0 };
        let wild = g.limits.refuses(pe.east_arcsec, pe.north_arcsec, drot_deg);
        let mut correction = GuideCorrection { dx_arcsec: pe.east_arcsec, dy_arcsec: pe.north_arcsec, drot_deg };
        if !wild {
            // A slow integral of the measured error on top of it, so that a steady drift
            // leaves no lag (the TCS's fixed-gain integrator alone trails a ramp by the drift
            // per frame over its gain: 0.1-0.2 arcsec for the drifts of Fig. 11).
            g.integral.apply(pe.east_arcsec, pe.north_arcsec, drot_deg, &mut correction);
            g.limits.limit_rate(&mut correction, dt);
        }
        // What the TCS will remove of the rotation, in plate radians (the filter's prediction).
        let sent_rot = if est.rotation_usable && !wild { sign * correction.drot_deg.to_radians() } else { 0.0 };
        g.algorithm.sent(sent_rot);
        let status = est.status;
        row.dx_arcsec = pe.east_arcsec;
        row.dy_arcsec = pe.north_arcsec;
        // An algorithm that measures no rotation (one star) reports none, not zero; nor does one
        // whose rotation is not yet known well enough to use (its pointing error is then taken
        // at acquisition's rotation, 0, which is no measurement).
        row.drot_mdeg = if g.algorithm.measures_rotation() && est.rotation_usable { pe.pa_deg * 1e3 } else { f64::NAN };
        let out = if wild {
            row.status = FrameStatus::RefusedWild;
            GuideFrame { row, correction: None, kind: GuideFrameKind::Refused, notice }
        } else {
            row.applied_dx_arcsec = correction.dx_arcsec;
            row.applied_dy_arcsec = correction.dy_arcsec;
            row.applied_drot_mdeg = correction.drot_deg * 1e3;
            row.status = status;
            GuideFrame { row, correction: Some(correction), kind: GuideFrameKind::Guided, notice }
        };
        g.fixed = fixed;
        self.guide = Some(g);
        Ok(out)
    }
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
    let baseline = g.algorithm.guide_star_only();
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
    // Did any star show (the star looked for lost among visible stars), or none (a dark frame:
    // thick cloud, a blank frame)? When the regions measured saw nothing, the brightest other
    // stars expected on the detector (up to five) are looked at too.
    let usable_in = |ms: &[ag_imaging::FibreMeasurement]| ms.iter().any(|m| m.source.as_ref().is_some_and(usable));
    let mut seen = measured.as_ref().is_some_and(|(_, ms)| usable_in(ms));
    if !seen {
        let others: Vec<FibreRegion> = on
            .iter()
            .filter(|&&(i, _, _)| !chosen.iter().any(|&(j, _, _)| j == i))
            .take(5)
            .map(|&(_, _, e)| FibreRegion { x: e.x + shift_px.0, y: e.y + shift_px.1, radius: search_px })
            .collect();
        if !others.is_empty() {
            if let Some((_, ms)) = measure_fibres(&frame.data, frame.nx, frame.ny, &others, &c.solve.detect) {
                seen = usable_in(&ms);
            }
        }
    }
    reject_impostors(&mut pairs, refs, guide, c, px_mm);
    (pairs, seen)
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

/// The guide star's pixel shift per arcsec of pointing offset East and North (by finite
/// differences of 1 arcsec through the frame's astrometry); none when a step fails.
fn px_per_arcsec(
    ctx: &crate::context::FrameContext,
    geometry: &ag_astrometry::PlateGeometry,
    det: &ag_astrometry::LifuDetector,
    star: &ag_astrometry::PreparedStar,
) -> Option<[[f64; 2]; 2]> {
    let at = |dx: f64, dy: f64| -> Option<PixelXY> {
        let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing.offset_by(dx, dy), geometry).ok()?;
        Some(det.pixel(fa.plate(star)?))
    };
    let (p0, pe, pn) = (at(0.0, 0.0)?, at(1.0, 0.0)?, at(0.0, 1.0)?);
    Some([[pe.x - p0.x, pn.x - p0.x], [pe.y - p0.y, pn.y - p0.y]])
}
