//! One MOS frame: each fibre measured, mapped to the plate, the rigid transform fitted.

use std::time::Instant;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY, PreparedStar};
use ag_imaging::{measure_fibres, FibreRegion};
use ag_match::{fit_rigid, PointPair, RigidConfig, RigidFit};

use super::{FibreCalibration, FibreMatch, FibreTarget, MosConfig, MosSolution};
use crate::context::FrameContext;
use crate::lifu::{median, pa_rotation_sign, pointing_error_at, Solution};
use crate::seeing::seeing_estimate;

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
    let px_arcsec = 1.0 / (profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * mos.px_per_mm());
    let mut matches = Vec::new();
    let mut pairs = Vec::new();
    // Fibres whose star is expected far outside them: (fibre, arcsec).
    let mut misfit: Vec<(u32, f64)> = Vec::new();
    for ((t, cal), m) in used.iter().zip(&measured) {
        let map = mos.fibre_mapping(t.plate, 0.0, cal.ccd, cal.orientation_deg);
        let Ok(prepared) = PreparedStar::propagate(&t.star, tt) else { continue };
        let Some(expected_plate) = fa.plate(&prepared) else { continue };
        let expected_px = map.pixel(expected_plate);
        let expected_off = (expected_px.x - cal.ccd.x).hypot(expected_px.y - cal.ccd.y) * px_arcsec;
        if expected_off.is_nan() || expected_off > config.max_expected_offset_arcsec {
            misfit.push((t.fibre_id, expected_off));
            continue;
        }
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
    if pairs.is_empty() && !misfit.is_empty() {
        let (id, off) = misfit.iter().copied().fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        return MosSolution {
            n_reference: n_ref,
            ..fail(
                "no_match",
                format!(
                    "{} of {n_ref} fibres expect their star beyond {} arcsec of the fibre (fibre {id}: {off:.0} arcsec): \
                     the fibre table does not fit this field, or its plate positions are wrong",
                    misfit.len(),
                    config.max_expected_offset_arcsec
                ),
                n_ref,
            )
        };
    }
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
    let scale = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3;
    let (fit, rejected) = match consistent_fit(&mut pairs, &mut matches, &rc, scale, config.max_rms_arcsec) {
        Ok(f) => f,
        Err((status, why)) => return MosSolution { n_reference: n_ref, ..fail(status, why, n_ref) },
    };
    let sign = pa_rotation_sign(&fa, &ctx.pointing, &geometry);
    // The error at the optical axis (the field centre).
    let pe = pointing_error_at(&fa, mos.axis_plate, fit.rotation_rad, (fit.tx, fit.ty), sign, fit.covariance[0][0]);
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
            "{n} of {n_ref} fibres show their star{}{}{}",
            if fit.rotation_solved { "" } else { " (one star: translation only)" },
            if edges > 0 { format!("; {edges} off-centre (flagged)") } else { String::new() },
            rejected_note(&rejected)
        ),
        fwhm_arcsec: seeing_estimate(matches.iter().map(|m| (m.snr, m.fwhm_px * px_arcsec))),
        transparency,
        matches,
        pointing_error: Some(pe),
        rotation_vif: Some(fit.rotation_vif),
        chi2_dof: None,
    }
}

/// A solution refused: its status and why.
type Refused = (&'static str, String);

/// Fit; while the residuals are far above what centroids allow (`max_rms` arcsec), drop the
/// worst fibre (from `pairs` and `matches` alike) and fit again, keeping two at least. The fit
/// and the fibres dropped (id, residual arcsec), or the status and why it was refused.
fn consistent_fit(
    pairs: &mut Vec<PointPair>,
    matches: &mut Vec<FibreMatch>,
    rc: &RigidConfig,
    scale: f64,
    max_rms: f64,
) -> Result<(RigidFit, Vec<(u32, f64)>), Refused> {
    let mut rejected: Vec<(u32, f64)> = Vec::new();
    loop {
        let fit = fit_rigid(pairs, rc).map_err(|e| ("error", format!("rigid fit: {e}")))?;
        let rms = fit.rms / scale;
        if rms <= max_rms {
            return Ok((fit, rejected));
        }
        if pairs.len() <= 2 {
            return Err((
                "no_match",
                format!(
                    "residuals of {rms:.2} arcsec rms, far above the centroid errors, with {} fibres left{}: \
                     mispositioned fibres or a wrong fibre table",
                    pairs.len(),
                    rejected_note(&rejected)
                ),
            ));
        }
        let (sn, cs) = fit.rotation_rad.sin_cos();
        let resid = |p: &PointPair| {
            let (ex, ey) = (cs * p.rx - sn * p.ry + fit.tx, sn * p.rx + cs * p.ry + fit.ty);
            (p.mx - ex).hypot(p.my - ey) / scale
        };
        let worst = (0..pairs.len()).max_by(|&a, &b| resid(&pairs[a]).total_cmp(&resid(&pairs[b]))).unwrap_or(0);
        rejected.push((matches[worst].fibre_id, resid(&pairs[worst])));
        pairs.remove(worst);
        matches.remove(worst);
    }
}

/// The fibres a fit left out, in words ("" when none).
fn rejected_note(rejected: &[(u32, f64)]) -> String {
    if rejected.is_empty() {
        return String::new();
    }
    let list: Vec<String> = rejected.iter().map(|(id, r)| format!("fibre {id} ({r:.1} arcsec)")).collect();
    format!("; rejected as inconsistent with the others: {}", list.join(", "))
}
