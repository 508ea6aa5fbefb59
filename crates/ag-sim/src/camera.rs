//! The simulated AG camera (begun): LIFU frames rendered through the project's own astrometric
//! chain at the telescope's ACTUAL pointing, so that pointing errors, drifts and dithers appear
//! on the detector as they would on the sky.
//!
//! A star of Gaia magnitude G gives `10^(-0.4 (G - zero_point)) x exposure x transparency`
//! electrons, spread by a circular Moffat PSF (beta 2.5 by default) of the seeing FWHM and
//! integrated over each pixel (5 x 5 sub-samples within 3 px of the centre); then sky, photon
//! and read noise (seeded), bias and saturation. The overscan columns of the profile hold bias
//! and read noise only. Deterministic for a seed.

use ag_astrometry::{AstrometryError, FrameAstrometry, InstrumentProfile, ObservingConditions, Pointing, PreparedStar};
use ag_catalog::GaiaStar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Camera and sky settings. Values not given by the paper are ILLUSTRATIVE.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    /// Bias level (ADU).
    pub bias_adu: f64,
    /// Read noise (ADU).
    pub read_noise_adu: f64,
    /// Gain (e- per ADU).
    pub gain: f64,
    /// Saturation (ADU).
    pub saturation_adu: f64,
    /// Sky (e- per pixel per second). ILLUSTRATIVE: dark sky.
    pub sky_e_per_px_s: f64,
    /// G magnitude giving 1 e- per second. ILLUSTRATIVE.
    pub zero_point_g: f64,
    /// Moffat beta of the PSF.
    pub moffat_beta: f64,
    /// Fraction of light that reaches the detector (thin cloud < 1).
    pub transparency: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            bias_adu: 1000.0,
            read_noise_adu: 5.0,
            gain: 1.0,
            saturation_adu: 65535.0,
            sky_e_per_px_s: 5.0,
            zero_point_g: 25.0,
            moffat_beta: 2.5,
            transparency: 1.0,
        }
    }
}

/// One exposure's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Mid-exposure conditions.
    pub conditions: ObservingConditions,
    /// Where the telescope really points.
    pub actual: Pointing,
    /// Exposure time (s).
    pub exposure_s: f64,
    /// Seeing FWHM (arcsec).
    pub seeing_arcsec: f64,
    /// Noise seed; `None` renders without noise.
    pub seed: Option<u64>,
}

/// A star as rendered (the truth file's row).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderedStar {
    /// Gaia source identifier.
    pub source_id: i64,
    /// Position on the detector (px).
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Electrons received.
    pub flux_e: f64,
    /// G magnitude.
    pub g_mag: f64,
}

/// Render a LIFU AG frame (ADU, row-major, profile size) and the truth list of stars that fall
/// on (or within 20 px of) the detector.
pub fn render_lifu(
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    stars: &[GaiaStar],
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    let det = &profile.lifu.detector;
    let (nx, ny) = (det.nx, det.ny);
    let fa =
        FrameAstrometry::new(&exposure.conditions, &exposure.actual, &profile.lifu.plate_geometry(&profile.optics))?;
    let fwhm_px = exposure.seeing_arcsec / profile.lifu.pixel_scale_arcsec;
    let beta = camera.moffat_beta;
    let alpha = fwhm_px / (2.0 * (2f64.powf(1.0 / beta) - 1.0).sqrt());
    let table = MoffatTable::new(alpha, beta);
    let mut electrons = vec![0.0f64; nx * ny];
    let mut truth = Vec::new();
    for s in stars {
        let prepared = PreparedStar::propagate(&s.star, fa.sky().tt())?;
        let Some(plate) = fa.plate(&prepared) else { continue };
        let p = det.pixel(plate);
        if p.x < -20.0 || p.y < -20.0 || p.x > nx as f64 + 20.0 || p.y > ny as f64 + 20.0 || !s.g_mag.is_finite() {
            continue;
        }
        let flux = 10f64.powf(-0.4 * (s.g_mag - camera.zero_point_g)) * exposure.exposure_s * camera.transparency;
        add_moffat(&mut electrons, nx, ny, p.x, p.y, flux, alpha, beta, &table);
        truth.push(RenderedStar { source_id: s.source_id, x_px: p.x, y_px: p.y, flux_e: flux, g_mag: s.g_mag });
    }
    let sky = camera.sky_e_per_px_s * exposure.exposure_s;
    let overscan_col: Vec<bool> =
        (0..nx).map(|x| profile.lifu.overscan_columns.iter().any(|r| x >= r[0] && x < r[1])).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(exposure.seed.unwrap_or(0));
    let normal = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!("unit normal"));
    let rn2 = camera.read_noise_adu * camera.read_noise_adu;
    let mut data = vec![0.0f32; nx * ny];
    for (row_e, row_d) in electrons.chunks_exact(nx).zip(data.chunks_exact_mut(nx)) {
        for ((&e, d), &os) in row_e.iter().zip(row_d.iter_mut()).zip(&overscan_col) {
            let e = if os { 0.0 } else { e + sky };
            let mut adu = camera.bias_adu + e / camera.gain;
            if exposure.seed.is_some() {
                let var = e.max(0.0) / (camera.gain * camera.gain) + rn2;
                adu += normal.sample(&mut rng) * var.sqrt();
            }
            *d = adu.clamp(0.0, camera.saturation_adu) as f32;
        }
    }
    Ok((data, truth))
}

/// The Moffat profile `(1 + r^2/alpha^2)^-beta` tabulated in r^2 (linear interpolation; 8192
/// steps out to the radius where it falls to 1e-6 of the peak: relative error below 1e-7).
struct MoffatTable {
    step: f64,
    values: Vec<f64>,
}

impl MoffatTable {
    fn new(alpha: f64, beta: f64) -> Self {
        let r2_max = alpha * alpha * (1e6f64.powf(1.0 / beta) - 1.0);
        let n = 8192;
        let step = r2_max / (n - 1) as f64;
        let values = (0..n).map(|i| (1.0 + i as f64 * step / (alpha * alpha)).powf(-beta)).collect();
        MoffatTable { step, values }
    }

    #[inline]
    fn at(&self, r2: f64) -> f64 {
        let u = r2 / self.step;
        let i = u as usize;
        if i + 1 >= self.values.len() {
            return 0.0;
        }
        let f = u - i as f64;
        self.values[i] * (1.0 - f) + self.values[i + 1] * f
    }

    /// Radius (px) beyond which the profile times `norm` stays below `floor`.
    fn radius(&self, norm: f64, floor: f64) -> f64 {
        let mut i = self.values.len() - 1;
        while i > 0 && norm * self.values[i] < floor {
            i /= 2;
        }
        // Refine upwards to the first index below the floor.
        while i + 1 < self.values.len() && norm * self.values[i + 1] >= floor {
            i += 1;
        }
        ((i + 1) as f64 * self.step).sqrt()
    }
}

/// Add a Moffat star of `flux` at (x, y), pixel-integrated (5 x 5 sub-samples within 3 px),
/// out to where it falls below 0.1 e- per pixel (1 % of the sky noise of a typical frame) or to
/// 40 px.
#[allow(clippy::too_many_arguments)]
fn add_moffat(
    img: &mut [f64],
    nx: usize,
    ny: usize,
    x: f64,
    y: f64,
    flux: f64,
    alpha: f64,
    beta: f64,
    table: &MoffatTable,
) {
    let a2 = alpha * alpha;
    let norm = flux * (beta - 1.0) / (std::f64::consts::PI * a2);
    let r = table.radius(norm, 0.1).min(40.0).ceil() as i64;
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for py in (cy - r).max(0)..=(cy + r).min(ny as i64 - 1) {
        for px in (cx - r).max(0)..=(cx + r).min(nx as i64 - 1) {
            let ns = if (px - cx).abs() <= 3 && (py - cy).abs() <= 3 { 5 } else { 1 };
            let mut s = 0.0;
            for sy in 0..ns {
                for sx in 0..ns {
                    let dx = px as f64 - 0.5 + (sx as f64 + 0.5) / ns as f64 - x;
                    let dy = py as f64 - 0.5 + (sy as f64 + 0.5) / ns as f64 - y;
                    s += table.at(dx * dx + dy * dy);
                }
            }
            img[py as usize * nx + px as usize] += norm * s / (ns * ns) as f64;
        }
    }
}
