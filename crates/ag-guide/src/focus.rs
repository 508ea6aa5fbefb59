//! Focus (paper section 3.7): drive a focus element through a series of positions, measure every
//! guide star's FWHM by a Gaussian profile fit at each, fit a parabola to FWHM against focus per
//! star (the vertex is its best focus), combine the stars, and for MOS fit a plane to the
//! per-fibre best foci against their plate positions (the focal-plane tilt). The same method for
//! the telescope focus (MOS or LIFU images) and the AG relay's internal focus; only the element
//! moved and the image source differ.

use crate::error::{bail, Context, Result};
use ag_astrometry::{InstrumentProfile, PixelXY};
use ag_devices::{Camera, ExposeRequest, Tcs};
use ag_imaging::{measure_fibres, DetectConfig, Detector, FibreRegion};
use serde::Serialize;

use crate::mos::{FibreCalibration, FibreTarget};

/// What the sweep moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum FocusElement {
    /// The telescope focus (the prime-focus translation).
    Telescope,
    /// The MOS AG relay's internal actuator.
    Internal,
}

/// A parabola `y = a (x - x0)^2 + c` fitted to FWHM against focus.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Parabola {
    /// Curvature (arcsec per mm^2).
    pub a: f64,
    /// Vertex: the best focus (mm).
    pub vertex_mm: f64,
    /// 1-sigma of the vertex (mm), from the fit's residuals.
    pub vertex_err_mm: f64,
    /// FWHM at the vertex (arcsec).
    pub min_fwhm_arcsec: f64,
    /// Rms of the residuals (arcsec).
    pub rms_arcsec: f64,
}

#[allow(clippy::needless_range_loop)]
/// Least-squares parabola through (x, y); `None` with fewer than 4 points or no minimum.
pub fn fit_parabola(points: &[(f64, f64)]) -> Option<Parabola> {
    let n = points.len();
    if n < 4 {
        return None;
    }
    let xm = points.iter().map(|p| p.0).sum::<f64>() / n as f64;
    // Normal equations of y = c0 + c1 u + c2 u^2, u = x - xm.
    let mut m = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for &(x, y) in points {
        let u = x - xm;
        let basis = [1.0, u, u * u];
        for i in 0..3 {
            v[i] += basis[i] * y;
            for j in 0..3 {
                m[i][j] += basis[i] * basis[j];
            }
        }
    }
    let inv = invert3(&m)?;
    let c: Vec<f64> = (0..3).map(|i| (0..3).map(|j| inv[i][j] * v[j]).sum()).collect();
    if c[2].is_nan() || c[2] <= 0.0 {
        return None;
    }
    let resid: Vec<f64> = points.iter().map(|&(x, y)| y - (c[0] + c[1] * (x - xm) + c[2] * (x - xm).powi(2))).collect();
    let dof = (n as f64 - 3.0).max(1.0);
    let s2 = resid.iter().map(|r| r * r).sum::<f64>() / dof;
    let u0 = -c[1] / (2.0 * c[2]);
    // Vertex variance by propagation: du0/dc1 = -1/(2 c2), du0/dc2 = c1/(2 c2^2).
    let (d1, d2) = (-1.0 / (2.0 * c[2]), c[1] / (2.0 * c[2] * c[2]));
    let var = s2 * (d1 * d1 * inv[1][1] + d2 * d2 * inv[2][2] + 2.0 * d1 * d2 * inv[1][2]);
    Some(Parabola {
        a: c[2],
        vertex_mm: xm + u0,
        vertex_err_mm: var.max(0.0).sqrt(),
        min_fwhm_arcsec: c[0] + c[1] * u0 + c[2] * u0 * u0,
        rms_arcsec: (resid.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt(),
    })
}

#[allow(clippy::needless_range_loop)] // index notation is the clearest for a 3x3 adjugate
fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if det.abs() < 1e-300 || !det.is_finite() {
        return None;
    }
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let (a, b) = ((j + 1) % 3, (j + 2) % 3);
            let (c, d) = ((i + 1) % 3, (i + 2) % 3);
            r[i][j] = (m[a][c] * m[b][d] - m[a][d] * m[b][c]) / det;
        }
    }
    Some(r)
}

#[allow(clippy::needless_range_loop)]
/// Least-squares plane `z = z0 + gx x + gy y`: (z0, gx, gy, rms); `None` with fewer than 3 points.
pub fn fit_plane(points: &[(f64, f64, f64)]) -> Option<(f64, f64, f64, f64)> {
    if points.len() < 3 {
        return None;
    }
    let mut m = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for &(x, y, z) in points {
        let b = [1.0, x, y];
        for i in 0..3 {
            v[i] += b[i] * z;
            for j in 0..3 {
                m[i][j] += b[i] * b[j];
            }
        }
    }
    let inv = invert3(&m)?;
    let c: Vec<f64> = (0..3).map(|i| (0..3).map(|j| inv[i][j] * v[j]).sum()).collect();
    let rms = (points.iter().map(|&(x, y, z)| (z - c[0] - c[1] * x - c[2] * y).powi(2)).sum::<f64>()
        / points.len() as f64)
        .sqrt();
    Some((c[0], c[1], c[2], rms))
}

/// One star's focus curve.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StarCurve {
    /// Fibre number (MOS) or star number (LIFU).
    pub id: String,
    /// Plate position (MOS fibres).
    pub plate_mm: Option<(f64, f64)>,
    /// (focus mm, FWHM arcsec) measured.
    pub points: Vec<(f64, f64)>,
    /// The fit, if any.
    pub fit: Option<Parabola>,
    /// Whether it counts for the best focus and the plane.
    pub used: bool,
    /// What is wrong with it.
    pub warnings: Vec<String>,
}

/// A focus run's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FocusResult {
    /// Element moved.
    pub element: FocusElement,
    /// Best focus (mm), combined over the stars.
    pub best_focus_mm: Option<f64>,
    /// Its 1-sigma (mm).
    pub best_focus_err_mm: Option<f64>,
    /// Per star.
    pub per_star: Vec<StarCurve>,
    /// Focal-plane tilt (deg), MOS with three or more fibres.
    pub tilt_deg: Option<f64>,
    /// Direction of steepest rise of the best focus on the plate (deg from plate +x to +y).
    pub tilt_direction_deg: Option<f64>,
    /// Rms of the best foci about the plane (um).
    pub plane_rms_um: Option<f64>,
    /// Warnings with reasons (and recommendations).
    pub warnings: Vec<String>,
}

/// Settings of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct FocusConfig {
    /// Focus positions (mm).
    pub positions: Vec<f64>,
    /// Exposure per position (s).
    pub exposure_s: f64,
    /// Element moved.
    pub element: FocusElement,
    /// Stars below this SNR at a position are not used there.
    pub min_snr: f64,
    /// Measurement settings (FWHM in px).
    pub detect: DetectConfig,
}

/// Judge one curve: fit and diagnostics.
fn judge(mut c: StarCurve, positions: &[f64], fibre_limit_arcsec: Option<f64>) -> StarCurve {
    let step = if positions.len() > 1 {
        (positions[positions.len() - 1] - positions[0]).abs() / (positions.len() - 1) as f64
    } else {
        0.0
    };
    let mut pts = c.points.clone();
    if let Some(lim) = fibre_limit_arcsec {
        let before = pts.len();
        pts.retain(|p| p.1 < lim);
        if pts.len() < before {
            c.warnings.push(format!(
                "{} point(s) with FWHM >= {lim:.2} arcsec left out: the PSF approaches the fibre diameter (fibre-limited)",
                before - pts.len()
            ));
        }
    }
    // The vertex is fitted on FWHM^2: for seeing and a defocus blur adding in quadrature it is
    // exactly quadratic in focus, so an off-centre sweep does not bias it (a parabola through
    // FWHM itself, a hyperbola, does). The curve reported is the parabola through FWHM.
    let squared: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.1 * p.1)).collect();
    let Some(fit) = fit_parabola(&pts).map(|f| match fit_parabola(&squared) {
        Some(q) => Parabola { vertex_mm: q.vertex_mm, vertex_err_mm: q.vertex_err_mm, ..f },
        None => f,
    }) else {
        c.warnings.push("no parabola with a minimum through the points: repeat with a wider sweep".into());
        return c;
    };
    let (lo, hi) = (
        positions.iter().copied().fold(f64::INFINITY, f64::min),
        positions.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    c.used = true;
    if fit.vertex_mm < lo || fit.vertex_mm > hi {
        c.warnings.push(format!(
            "the sweep {lo:.3}..{hi:.3} mm does not bracket the focus (vertex at {:.3} mm): repeat centred there",
            fit.vertex_mm
        ));
        c.used = false;
    }
    if let Some(best) = pts.iter().min_by(|a, b| a.1.total_cmp(&b.1)) {
        if step > 0.0 && (best.0 - fit.vertex_mm).abs() > 1.5 * step {
            c.warnings.push(format!(
                "vertex {:.3} mm is far from the smallest measured FWHM at {:.3} mm",
                fit.vertex_mm, best.0
            ));
        }
    }
    let near: Vec<f64> = pts
        .iter()
        .filter(|p| (p.0 - fit.vertex_mm).abs() <= 2.0 * step.max(1e-9))
        .map(|p| p.1 - (fit.a * (p.0 - fit.vertex_mm).powi(2) + fit.min_fwhm_arcsec))
        .collect();
    if !near.is_empty() {
        let r = (near.iter().map(|v| v * v).sum::<f64>() / near.len() as f64).sqrt();
        if r > 0.05 * fit.min_fwhm_arcsec {
            c.warnings.push(format!("residuals of {r:.3} arcsec near the vertex: repeat the sweep"));
        }
    }
    c.fit = Some(fit);
    c
}

fn combine(element: FocusElement, mut per_star: Vec<StarCurve>, mut warnings: Vec<String>) -> FocusResult {
    let good: Vec<&Parabola> = per_star.iter().filter(|c| c.used).filter_map(|c| c.fit.as_ref()).collect();
    let (best, err) = if good.is_empty() {
        warnings.push("no star gave a usable focus curve: no best focus".into());
        (None, None)
    } else {
        let w: Vec<f64> = good.iter().map(|f| 1.0 / f.vertex_err_mm.max(1e-4).powi(2)).collect();
        let sw: f64 = w.iter().sum();
        let mean = good.iter().zip(&w).map(|(f, w)| f.vertex_mm * w).sum::<f64>() / sw;
        let scatter = if good.len() > 1 {
            (good.iter().map(|f| (f.vertex_mm - mean).powi(2)).sum::<f64>() / (good.len() - 1) as f64).sqrt()
                / (good.len() as f64).sqrt()
        } else {
            0.0
        };
        (Some(mean), Some((1.0 / sw.sqrt()).max(scatter)))
    };
    let plane_pts: Vec<(f64, f64, f64)> = per_star
        .iter()
        .filter(|c| c.used)
        .filter_map(|c| Some((c.plate_mm?.0, c.plate_mm?.1, c.fit?.vertex_mm)))
        .collect();
    let plane = if plane_pts.len() >= 3 { fit_plane(&plane_pts) } else { None };
    // With a plane, the best focus is its value on the optical axis (plate centre): the mean of
    // the fibres' foci would carry the tilt times the fibres' mean position.
    let (best, err) = match plane {
        Some((z0, _, _, rms)) => {
            let n = plane_pts.len() as f64;
            (Some(z0), err.map(|e| e.max(rms / (n - 3.0).max(1.0).sqrt())))
        }
        None => (best, err),
    };
    if plane_pts.len() >= 3 && plane_pts.len() < 4 {
        warnings.push("only three fibres for the plane: its rms says nothing".into());
    }
    for c in &mut per_star {
        if !c.warnings.is_empty() {
            warnings.extend(c.warnings.iter().map(|w| format!("star {}: {w}", c.id)));
        }
    }
    FocusResult {
        element,
        best_focus_mm: best,
        best_focus_err_mm: err,
        tilt_deg: plane.map(|p| p.1.hypot(p.2).atan().to_degrees()),
        tilt_direction_deg: plane.map(|p| p.2.atan2(p.1).to_degrees()),
        plane_rms_um: plane.map(|p| p.3 * 1000.0),
        per_star,
        warnings,
    }
}

fn move_to(tcs: &mut dyn Tcs, camera: &mut dyn Camera, element: FocusElement, f: f64) -> Result<()> {
    match element {
        FocusElement::Telescope => tcs.set_focus(f).context("moving the telescope focus"),
        FocusElement::Internal => camera.set_internal_focus(f).context("moving the internal AG focus"),
    }
}

/// A MOS focus sweep over the deployed fibres (analysed together; each fibre its own curve).
pub fn sweep_mos(
    profile: &InstrumentProfile,
    tcs: &mut dyn Tcs,
    camera: &mut dyn Camera,
    targets: &[FibreTarget],
    calibration: &[FibreCalibration],
    config: &FocusConfig,
) -> Result<FocusResult> {
    let r = profile.mos.fibre_diameter_px() / 2.0;
    let px_arcsec = 1.0 / (profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * profile.mos.px_per_mm());
    let used: Vec<(&FibreTarget, &FibreCalibration)> =
        targets.iter().filter_map(|t| calibration.iter().find(|c| c.fibre_id == t.fibre_id).map(|c| (t, c))).collect();
    if used.is_empty() {
        bail!("no calibrated fibre deployed");
    }
    let regions: Vec<FibreRegion> =
        used.iter().map(|(_, c)| FibreRegion { x: c.ccd.x, y: c.ccd.y, radius: r }).collect();
    let mut points: Vec<Vec<(f64, f64)>> = vec![Vec::new(); used.len()];
    let mut offsets: Vec<Vec<f64>> = vec![Vec::new(); used.len()];
    for &f in &config.positions {
        move_to(tcs, camera, config.element, f)?;
        let frame =
            camera.expose(&ExposeRequest { exposure_s: config.exposure_s, window: None }).context("focus frame")?;
        let Some((_, ms)) = measure_fibres(&frame.data, frame.nx, frame.ny, &regions, &config.detect) else { continue };
        for (k, m) in ms.iter().enumerate() {
            if let Some(s) = m.source.as_ref().filter(|s| s.snr >= config.min_snr && s.fwhm_gauss.is_finite()) {
                points[k].push((f, s.fwhm_gauss * px_arcsec));
                offsets[k].push((s.x - used[k].1.ccd.x).hypot(s.y - used[k].1.ccd.y) / r);
            }
        }
    }
    let fibre_limit = Some(0.6 * profile.mos.fibre_core_um / profile.optics.focal_plane_scale_um_per_arcsec);
    let per_star = used
        .iter()
        .zip(points)
        .zip(offsets)
        .map(|(((t, _), pts), off)| {
            let mut c = StarCurve {
                id: format!("fibre {}", t.fibre_id),
                plate_mm: Some((t.plate.x_mm, t.plate.y_mm)),
                points: pts,
                fit: None,
                used: false,
                warnings: Vec::new(),
            };
            let mean_off = if off.is_empty() { 0.0 } else { off.iter().sum::<f64>() / off.len() as f64 };
            if mean_off > 0.6 {
                c.warnings.push(format!(
                    "the star sits at {:.0} % of the fibre radius: profile fits near the edge are biased",
                    mean_off * 100.0
                ));
            }
            judge(c, &config.positions, fibre_limit)
        })
        .collect();
    Ok(combine(config.element, per_star, Vec::new()))
}

/// A LIFU focus sweep: the stars of the first frame (SNR >= 20, unflagged) followed by position.
pub fn sweep_lifu(
    profile: &InstrumentProfile,
    tcs: &mut dyn Tcs,
    camera: &mut dyn Camera,
    config: &FocusConfig,
) -> Result<FocusResult> {
    let mut det = Detector::new(config.detect.clone());
    let px = profile.lifu.pixel_scale_arcsec;
    let mut frames = Vec::new();
    for &f in &config.positions {
        move_to(tcs, camera, config.element, f)?;
        let frame =
            camera.expose(&ExposeRequest { exposure_s: config.exposure_s, window: None }).context("focus frame")?;
        frames.push((f, det.detect(&frame.data, frame.nx, frame.ny, None)));
    }
    // The stars: those of the sharpest frame (the most SNR >= 20 detections), followed by
    // position through the others (a focus change does not move them).
    let good = |d: &ag_imaging::Detection| d.sources.iter().filter(|s| s.flags == 0 && s.snr >= 20.0).count();
    let reference = frames.iter().max_by_key(|(_, d)| good(d)).map(|(_, d)| d);
    let mut stars: Vec<PixelXY> = Vec::new();
    if let Some(d) = reference {
        let mut g: Vec<_> = d.sources.iter().filter(|s| s.flags == 0 && s.snr >= 20.0).collect();
        g.sort_by(|a, b| b.snr.total_cmp(&a.snr));
        stars = g.iter().take(30).map(|s| PixelXY { x: s.x, y: s.y }).collect();
    }
    let mut points: Vec<Vec<(f64, f64)>> = vec![Vec::new(); stars.len()];
    for (f, d) in &frames {
        for (k, p) in stars.iter().enumerate() {
            if let Some(s) = d
                .sources
                .iter()
                .filter(|s| s.flags & (1 | 32) == 0 && s.snr >= config.min_snr)
                .find(|s| (s.x - p.x).hypot(s.y - p.y) < 3.0)
            {
                if s.fwhm_gauss.is_finite() {
                    points[k].push((*f, s.fwhm_gauss * px));
                }
            }
        }
    }
    if stars.is_empty() {
        bail!("no star with SNR >= 20 in any focus frame: the sweep is far from focus or the sky is clouded");
    }
    let per_star = stars
        .iter()
        .zip(points)
        .enumerate()
        .map(|(k, (p, pts))| {
            let c = StarCurve {
                id: format!("star {} ({:.0}, {:.0})", k + 1, p.x, p.y),
                plate_mm: None,
                points: pts,
                fit: None,
                used: false,
                warnings: Vec::new(),
            };
            judge(c, &config.positions, None)
        })
        .collect();
    Ok(combine(config.element, per_star, Vec::new()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parabola_and_plane_fits_recover_what_they_were_given() {
        let pts: Vec<(f64, f64)> = (0..9)
            .map(|i| {
                let x = -0.2 + 0.05 * i as f64;
                (x, 3.0 * (x - 0.037).powi(2) + 0.8)
            })
            .collect();
        let p = fit_parabola(&pts).unwrap();
        assert!(
            (p.vertex_mm - 0.037).abs() < 1e-12 && (p.min_fwhm_arcsec - 0.8).abs() < 1e-12 && (p.a - 3.0).abs() < 1e-9
        );
        assert!(fit_parabola(&pts[..3]).is_none());
        let down: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, -p.1)).collect();
        assert!(fit_parabola(&down).is_none(), "no minimum");
        let plane: Vec<(f64, f64, f64)> = [(0.0, 0.0), (100.0, 0.0), (0.0, 100.0), (-80.0, -60.0)]
            .iter()
            .map(|&(x, y)| (x, y, 0.01 + 2e-4 * x - 1e-4 * y))
            .collect();
        let (z0, gx, gy, rms) = fit_plane(&plane).unwrap();
        assert!((z0 - 0.01).abs() < 1e-12 && (gx - 2e-4).abs() < 1e-12 && (gy + 1e-4).abs() < 1e-12 && rms < 1e-12);
    }
}
