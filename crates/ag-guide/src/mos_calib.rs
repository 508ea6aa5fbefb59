//! MOS fibre calibrations (paper section 3.6): where each fibre's image sits on the CCD, from a
//! lamp flat; which way it is turned, from streaks of stars driven across the fibres. Both
//! return proposals; the caller writes them only when accepted.

use crate::error::{bail, Context, Result};
use ag_astrometry::{FrameAstrometry, InstrumentProfile, PreparedStar};
use ag_devices::{Camera, ExposeRequest, Tcs};
use ag_imaging::stats::sigma_clipped_stats;
use serde::Serialize;

use crate::context::frame_context;
use crate::lifu::dithered;
use crate::mos::{FibreCalibration, FibreTarget};

/// A fibre's calibration: stored and measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationUpdate {
    /// Fibre number.
    pub fibre_id: u32,
    /// Stored value (px or deg).
    pub old: (f64, f64),
    /// Measured value.
    pub new: (f64, f64),
    /// Size of the change (px for positions, deg for orientations).
    pub change: f64,
    /// Quality: SNR of the lamp image, or the streak's elongation (major / minor axis).
    pub quality: f64,
}

/// The bias level from pixels far from every fibre (every 8th pixel).
fn bias_level(data: &[f32], nx: usize, ny: usize, cal: &[FibreCalibration], keep_out: f64) -> Option<(f32, f32)> {
    let mut v = Vec::new();
    for y in (0..ny).step_by(8) {
        for x in (0..nx).step_by(8) {
            if cal.iter().all(|c| (x as f64 - c.ccd.x).hypot(y as f64 - c.ccd.y) > keep_out) {
                v.push(data[y * nx + x]);
            }
        }
    }
    sigma_clipped_stats(&mut v, 3.0)
}

/// Fibre positions from a lamp flat: the lamp lights every fibre uniformly; each fibre's centre
/// is the centroid of its lit pixels (each weighted by its lit fraction), within `search_px` of
/// the stored position.
pub fn lamp_positions(
    profile: &InstrumentProfile,
    camera: &mut dyn Camera,
    calibration: &[FibreCalibration],
    exposure_s: f64,
    search_px: f64,
) -> Result<Vec<CalibrationUpdate>> {
    camera.set_lamp(true).context("switching the lamp on")?;
    let frame = camera.expose(&ExposeRequest { exposure_s, window: None });
    camera.set_lamp(false).context("switching the lamp off")?;
    let frame = frame.context("lamp flat")?;
    let (nx, ny) = (frame.nx, frame.ny);
    let r = profile.mos.fibre_diameter_px() / 2.0;
    let (bias, noise) = bias_level(&frame.data, nx, ny, calibration, r + search_px + 4.0)
        .context("no pixels outside the fibres for the bias level")?;
    let mut out = Vec::new();
    for c in calibration {
        let reach = r + search_px;
        let (x0, x1) = ((c.ccd.x - reach).floor().max(0.0) as usize, ((c.ccd.x + reach).ceil() as usize).min(nx - 1));
        let (y0, y1) = ((c.ccd.y - reach).floor().max(0.0) as usize, ((c.ccd.y + reach).ceil() as usize).min(ny - 1));
        let mut vals = Vec::new();
        for y in y0..=y1 {
            for x in x0..=x1 {
                vals.push((x, y, frame.data[y * nx + x] - bias));
            }
        }
        if vals.len() < 9 {
            bail!("fibre {}: stored position ({:.1}, {:.1}) is off the {nx} x {ny} CCD", c.fibre_id, c.ccd.x, c.ccd.y);
        }
        let mut levels: Vec<f32> = vals.iter().map(|v| v.2).collect();
        levels.sort_by(f32::total_cmp);
        // The lit level: the median of the brightest third (well inside the disc).
        let lit = levels[levels.len() - levels.len() / 6 - 1];
        if lit.is_nan() || lit <= 10.0 * noise.max(1e-3) {
            bail!(
                "fibre {}: no lamp light near ({:.1}, {:.1}) (level {lit:.1} ADU over noise {noise:.1})",
                c.fibre_id,
                c.ccd.x,
                c.ccd.y
            );
        }
        // Each pixel weighs what of it is lit (edge pixels are partly covered): the centroid of
        // a uniformly lit disc is its centre to a small fraction of a pixel.
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for &(x, y, v) in &vals {
            if v > 0.1 * lit {
                let w = (v / lit).min(1.0) as f64;
                sx += w * x as f64;
                sy += w * y as f64;
                sw += w;
            }
        }
        let new = (sx / sw, sy / sw);
        out.push(CalibrationUpdate {
            fibre_id: c.fibre_id,
            old: (c.ccd.x, c.ccd.y),
            new,
            change: (new.0 - c.ccd.x).hypot(new.1 - c.ccd.y),
            quality: lit as f64 / noise.max(1e-3) as f64,
        });
    }
    Ok(out)
}

/// Fibre orientations from streaks: with the guide stars acquired, the telescope is offset by
/// `length_arcsec / 2` West, then moved East at a constant rate during one exposure, so that
/// every star crosses its fibre. The streak's principal axis in each fibre, against the
/// direction the star moves on the plate (from the astrometry, so sky PA and the optics are
/// accounted for) and the relay's mirror, gives the orientation; the 180-degree ambiguity of a
/// line is resolved by the value closest to the stored one.
pub fn streak_orientations(
    profile: &InstrumentProfile,
    tcs: &mut dyn Tcs,
    camera: &mut dyn Camera,
    targets: &[FibreTarget],
    calibration: &[FibreCalibration],
    length_arcsec: f64,
    exposure_s: f64,
) -> Result<Vec<CalibrationUpdate>> {
    let mos = &profile.mos;
    let state = tcs.state().context("reading the TCS")?;
    let cond = ag_astrometry::ObservingConditions {
        utc: state.utc,
        site: profile.site(),
        eop: tcs.earth_orientation(),
        weather: tcs.weather(),
    };
    let geometry = mos.plate_geometry(&profile.optics);
    let fa = FrameAstrometry::new(&cond, &state.field, &geometry)?;
    // Where the stars fall with the telescope 1 arcsec East (the streak's direction, up to sign).
    let fb = FrameAstrometry::with_sky(fa.sky().clone(), &dithered(&state.field, 1.0, 0.0), &geometry)?;
    let half = length_arcsec / 2.0;
    tcs.offset(-half, 0.0).context("offsetting the stars out of the fibres")?;
    tcs.set_offset_rate(length_arcsec / exposure_s, 0.0).context("starting the streak")?;
    let frame = camera.expose(&ExposeRequest { exposure_s, window: None });
    let stop = tcs.set_offset_rate(0.0, 0.0);
    // Back where we were. The rate ran on while the frame was read out, so the distance moved
    // is the TCS's, not length_arcsec.
    let back = tcs.state().map_err(crate::GuideError::from).and_then(|now| {
        let (dx, dy) = (state.offset_arcsec.0 - now.offset_arcsec.0, state.offset_arcsec.1 - now.offset_arcsec.1);
        tcs.offset(dx, dy).map_err(crate::GuideError::from)
    });
    let frame = frame.context("streak exposure")?;
    stop.context("stopping the streak")?;
    back.context("offsetting back")?;
    let _ = frame_context(&crate::frame::header_of(&frame), profile, "streak frame")?;
    let (nx, ny) = (frame.nx, frame.ny);
    let r = mos.fibre_diameter_px() / 2.0;
    let (bias, noise) = bias_level(&frame.data, nx, ny, calibration, r + 6.0).context("no pixels for the bias")?;
    let tt = fa.sky().tt();
    let mut out = Vec::new();
    for t in targets {
        let Some(c) = calibration.iter().find(|c| c.fibre_id == t.fibre_id) else { continue };
        let p = PreparedStar::propagate(&t.star, tt)?;
        let (Some(a), Some(b)) = (fa.plate(&p), fb.plate(&p)) else { continue };
        // The star's motion on the plate when the telescope moves East.
        let psi = (b.y_mm - a.y_mm).atan2(b.x_mm - a.x_mm);
        // Second moments of the streak (sky subtracted by the fibre's median, above 3 sigma).
        let mut pix = Vec::new();
        for y in ((c.ccd.y - r).floor().max(0.0) as usize)..=((c.ccd.y + r).ceil() as usize).min(ny - 1) {
            for x in ((c.ccd.x - r).floor().max(0.0) as usize)..=((c.ccd.x + r).ceil() as usize).min(nx - 1) {
                if (x as f64 - c.ccd.x).hypot(y as f64 - c.ccd.y) <= r - 1.0 {
                    pix.push((x as f64, y as f64, (frame.data[y * nx + x] - bias) as f64));
                }
            }
        }
        let mut lv: Vec<f32> = pix.iter().map(|p| p.2 as f32).collect();
        let Some((sky, _)) = sigma_clipped_stats(&mut lv, 2.5) else { continue };
        let thr = sky as f64 + 5.0 * noise as f64;
        let sel: Vec<(f64, f64, f64)> =
            pix.iter().filter(|p| p.2 > thr).map(|p| (p.0, p.1, p.2 - sky as f64)).collect();
        if sel.len() < 8 {
            continue;
        }
        let w: f64 = sel.iter().map(|p| p.2).sum();
        let (mx, my) = (sel.iter().map(|p| p.0 * p.2).sum::<f64>() / w, sel.iter().map(|p| p.1 * p.2).sum::<f64>() / w);
        let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
        for p in &sel {
            sxx += p.2 * (p.0 - mx).powi(2);
            syy += p.2 * (p.1 - my).powi(2);
            sxy += p.2 * (p.0 - mx) * (p.1 - my);
        }
        let phi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let tr = sxx + syy;
        let det = (sxx * syy - sxy * sxy).max(0.0);
        let l1 = tr / 2.0 + ((tr * tr / 4.0 - det).max(0.0)).sqrt();
        let l2 = (tr / 2.0 - ((tr * tr / 4.0 - det).max(0.0)).sqrt()).max(1e-9);
        let elongation = (l1 / l2).sqrt();
        // CCD direction = orientation + (mirrored ? pi - psi : psi).
        let base = if mos.flip_x { std::f64::consts::PI - psi } else { psi };
        let raw = (phi - base).to_degrees();
        // Resolve the 180 deg ambiguity towards the stored value.
        let mut best = raw;
        for k in -3..=3 {
            let cand = raw + 180.0 * k as f64;
            if (cand - c.orientation_deg).abs() < (best - c.orientation_deg).abs() {
                best = cand;
            }
        }
        out.push(CalibrationUpdate {
            fibre_id: t.fibre_id,
            old: (c.orientation_deg, 0.0),
            new: (best, 0.0),
            change: (best - c.orientation_deg).abs(),
            quality: elongation,
        });
    }
    if out.is_empty() {
        bail!("no fibre showed a streak (stars not acquired, or too faint)");
    }
    Ok(out)
}
