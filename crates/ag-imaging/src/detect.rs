//! Star detection and measurement on a full frame (LIFU), and per-fibre measurement (MOS).
//!
//! Full frame: background mesh -> background-subtracted image (masked and automatically found
//! bright columns replaced by the background) -> PSF-matched Gaussian filter (separable) ->
//! local maxima above `threshold_sigma` times the filtered noise -> per candidate an iterative
//! Gaussian-windowed centroid, aperture flux, SNR, radial-profile Gaussian and Moffat FWHM,
//! and flags. Flags are data: a flagged source is reported, and the caller decides.

use crate::background::{Level, Mesh};
use crate::psf::{fit_gaussian, fit_moffat};
use crate::stats::sigma_clipped_stats;

/// Flag bits of a [`Source`] (0 = clean).
pub mod flags {
    /// A pixel within the core reaches the saturation level.
    pub const SATURATED: u32 = 1;
    /// Another source lies within the minimum separation.
    pub const CLOSE_NEIGHBOUR: u32 = 2;
    /// A masked (bad) pixel or a bright column lies within the core.
    pub const BAD_PIXEL: u32 = 4;
    /// Within the edge margin of the frame (or of the valid region).
    pub const EDGE: u32 = 8;
    /// Sharper than a PSF allows: a hot pixel or a cosmic ray.
    pub const SHARP: u32 = 16;
    /// The PSF fit failed or the centroid did not converge.
    pub const FIT_FAILED: u32 = 32;
}

/// Detection settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectConfig {
    /// Expected PSF FWHM (px), for the matched filter and the centroid window.
    pub fwhm_px: f64,
    /// Detection threshold in units of the filtered background noise.
    pub threshold_sigma: f64,
    /// Saturation level in raw ADU.
    pub saturation: f32,
    /// Sources closer than this are flagged as close neighbours (px).
    pub min_separation_px: f64,
    /// Sources closer than this to the edge of the valid region are flagged (px).
    pub edge_px: f64,
    /// Largest ratio of the peak pixel to the mean of its four neighbours for a star, or twice
    /// the ratio of a star of `fwhm_px` centred on a pixel when that is more (a PSF narrower than
    /// about 2 px is that sharp itself: 0.3 arcsec seeing on 0.23 arcsec pixels).
    pub max_sharpness: f64,
    /// Background mesh box (px).
    pub box_size: usize,
    /// Camera gain (e-/ADU) for the photon noise in the SNR.
    pub gain: f64,
    /// Valid region [x0, x1) x [y0, y1) (e.g. excluding overscan); `None` = whole frame.
    pub region: Option<[usize; 4]>,
    /// At most this many sources (the brightest by filtered peak).
    pub max_sources: usize,
    /// Candidates whose aperture SNR falls below this are dropped: a star at the filter
    /// threshold has an aperture SNR of about 8, a noise peak of about 2 (the second test plays
    /// the part of SEP's minimum area).
    pub min_snr: f64,
    /// Moffat profiles are fitted (iteratively) only from this aperture SNR up; fainter stars
    /// get the closed-form Gaussian width.
    pub moffat_min_snr: f64,
    /// Overscan column ranges [start, end) for the bias level (empty: no bias estimate).
    pub overscan_columns: Vec<[usize; 2]>,
}

impl Default for DetectConfig {
    fn default() -> Self {
        DetectConfig {
            fwhm_px: 3.5,
            threshold_sigma: 5.0,
            saturation: 65535.0,
            min_separation_px: 5.0,
            edge_px: 4.0,
            max_sharpness: 2.6,
            box_size: 64,
            gain: 1.0,
            region: None,
            max_sources: 2000,
            min_snr: 3.5,
            moffat_min_snr: 20.0,
            overscan_columns: Vec::new(),
        }
    }
}

/// A measured source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Source {
    /// Centroid x (px, 0-based pixel centres).
    pub x: f64,
    /// Centroid y (px).
    pub y: f64,
    /// 1-sigma centroid uncertainty in x (px).
    pub x_err: f64,
    /// 1-sigma centroid uncertainty in y (px).
    pub y_err: f64,
    /// Background-subtracted flux in an aperture of radius 2 FWHM (ADU).
    pub flux: f64,
    /// Peak pixel, background subtracted (ADU).
    pub peak: f64,
    /// FWHM (px): the Moffat fit's, or the Gaussian fit's for faint stars, Gaussian-like
    /// profiles (beta towards its bound) and failed Moffat fits.
    pub fwhm: f64,
    /// FWHM from the Gaussian fit (px).
    pub fwhm_gauss: f64,
    /// Moffat beta.
    pub moffat_beta: f64,
    /// Signal-to-noise ratio of the flux.
    pub snr: f64,
    /// Flag bits ([`flags`]).
    pub flags: u32,
}

impl Source {
    /// Instrumental magnitude, -2.5 log10(flux) (NaN for non-positive flux).
    pub fn instrumental_mag(&self) -> f64 {
        if self.flux > 0.0 {
            -2.5 * self.flux.log10()
        } else {
            f64::NAN
        }
    }
}

/// Why a frame yields no sources (not an error: the frame was read, but holds nothing usable).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmptyReason {
    /// No finite pixel at all.
    NoFinitePixels,
    /// Every pixel has the same value (no noise: a dead or blank readout).
    Flat,
    /// Every valid pixel is saturated.
    Saturated,
}

impl EmptyReason {
    /// In words.
    pub fn describe(&self) -> &'static str {
        match self {
            EmptyReason::NoFinitePixels => "the frame has no finite pixels",
            EmptyReason::Flat => "all pixels are equal (no signal, no noise)",
            EmptyReason::Saturated => "all pixels are saturated",
        }
    }
}

/// The outcome of detection on a frame.
#[derive(Debug, Clone)]
pub struct Detection {
    /// Sources, brightest first.
    pub sources: Vec<Source>,
    /// Background noise (ADU).
    pub background_sigma: f64,
    /// Columns found bright and excluded automatically.
    pub bright_columns: Vec<usize>,
    /// Set when the frame holds nothing usable.
    pub empty: Option<EmptyReason>,
    /// Bias level and read noise from the overscan columns ([`DetectConfig::overscan_columns`]),
    /// if any were given.
    pub bias: Option<Level>,
    /// Median sky level above the bias (ADU), when the bias is known.
    pub sky_level: Option<f64>,
}

/// Gaussian kernel taps for a FWHM, normalised to unit sum, radius ceil(2 sigma) (truncating
/// the matched filter there costs under 2 % of its signal-to-noise ratio).
fn kernel(fwhm: f64) -> Vec<f32> {
    let s = (fwhm / 2.354_820_045).max(0.5);
    let r = (2.0 * s).ceil() as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * s * s)).exp()).collect();
    let sum: f64 = k.iter().sum();
    k.iter().map(|v| (v / sum) as f32).collect()
}

/// Separable convolution with zero padding (small images: the MOS fibre crops), with the same
/// row kernels as the detector's streaming pass.
fn convolve(src: &[f32], nx: usize, ny: usize, k: &[f32]) -> Vec<f32> {
    let r = k.len() / 2;
    let mut h = vec![0.0f32; nx * ny];
    for (s, d) in src.chunks_exact(nx).zip(h.chunks_exact_mut(nx)) {
        hconv(s, d, k);
    }
    let mut out = vec![0.0f32; nx * ny];
    for (y, d) in out.chunks_exact_mut(nx).enumerate() {
        let rows: Vec<Option<&[f32]>> = (0..k.len())
            .map(|j| {
                let q = y as isize + j as isize - r as isize;
                (q >= 0 && q < ny as isize).then(|| &h[q as usize * nx..(q as usize + 1) * nx])
            })
            .collect();
        vconv(&rows, d, k);
    }
    out
}

/// The noise of rounding to whole ADU: 1/sqrt(12).
const QUANTISATION_SIGMA_ADU: f32 = 0.288_675_13;

/// Systematic floor of the centroid uncertainty (px), measured on the synthetic frames: the
/// normalised residuals of bright stars need it to have unit rms.
const CENTROID_FLOOR_PX: f64 = 0.01;

/// One row of the horizontal filter pass: `out[x] = sum_j k[j] src[x + j - r]`, zero padding.
/// The common kernel lengths are compiled with the length known, so the loop over x vectorises.
#[inline(always)]
fn hconv(src: &[f32], out: &mut [f32], k: &[f32]) {
    match k.len() {
        5 => hconv_n::<5>(src, out, k.try_into().unwrap_or(&[0.0; 5])),
        7 => hconv_n::<7>(src, out, k.try_into().unwrap_or(&[0.0; 7])),
        9 => hconv_n::<9>(src, out, k.try_into().unwrap_or(&[0.0; 9])),
        11 => hconv_n::<11>(src, out, k.try_into().unwrap_or(&[0.0; 11])),
        _ => {
            let r = k.len() / 2;
            let n = src.len();
            for (x, o) in out.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (j, &w) in k.iter().enumerate() {
                    let p = x as isize + j as isize - r as isize;
                    if p >= 0 && (p as usize) < n {
                        acc += w * src[p as usize];
                    }
                }
                *o = acc;
            }
        }
    }
}

#[inline(always)]
fn hconv_n<const K: usize>(src: &[f32], out: &mut [f32], k: &[f32; K]) {
    let r = K / 2;
    let n = src.len();
    if n < K {
        out.fill(0.0);
        for (x, o) in out.iter_mut().enumerate() {
            for (j, &w) in k.iter().enumerate() {
                let p = x as isize + j as isize - r as isize;
                if p >= 0 && (p as usize) < n {
                    *o += w * src[p as usize];
                }
            }
        }
        return;
    }
    // Interior: every tap in range.
    for (o, win) in out[r..n - r].iter_mut().zip(src.windows(K)) {
        let mut acc = 0.0;
        for j in 0..K {
            acc += k[j] * win[j];
        }
        *o = acc;
    }
    // Edges with zero padding.
    for x in (0..r).chain(n - r..n) {
        let mut acc = 0.0;
        for (j, &w) in k.iter().enumerate() {
            let p = x as isize + j as isize - r as isize;
            if p >= 0 && (p as usize) < n {
                acc += w * src[p as usize];
            }
        }
        out[x] = acc;
    }
}

/// The vertical pass for one output row from the kernel's rows (`None` = outside the frame).
#[inline(always)]
fn vconv(rows: &[Option<&[f32]>], out: &mut [f32], k: &[f32]) {
    if rows.iter().all(|r| r.is_some()) && rows.len() == 7 {
        let r: Vec<&[f32]> = rows.iter().map(|r| r.unwrap_or(&[])).collect();
        let n = out.len();
        let (r0, r1, r2, r3, r4, r5, r6) =
            (&r[0][..n], &r[1][..n], &r[2][..n], &r[3][..n], &r[4][..n], &r[5][..n], &r[6][..n]);
        for x in 0..n {
            out[x] =
                k[0] * r0[x] + k[1] * r1[x] + k[2] * r2[x] + k[3] * r3[x] + k[4] * r4[x] + k[5] * r5[x] + k[6] * r6[x];
        }
        return;
    }
    out.fill(0.0);
    for (row, &w) in rows.iter().zip(k) {
        if let Some(row) = row {
            for (a, b) in out.iter_mut().zip(row.iter()) {
                *a += w * b;
            }
        }
    }
}

/// Iterative Gaussian-windowed centroid (as SExtractor/SEP `winpos`): weights
/// `exp(-r^2 / (2 sw^2))` with `sw = FWHM / 2.355`, within 4 sw, until the shift is below 1e-4 px.
/// Returns (x, y, x_err, y_err, converged).
#[allow(clippy::too_many_arguments)]
fn window_centroid(
    sub: &[f32],
    nx: usize,
    ny: usize,
    x0: f64,
    y0: f64,
    fwhm: f64,
    sigma_bg: f64,
    gain: f64,
) -> (f64, f64, f64, f64, bool) {
    let sw = fwhm / 2.354_820_045;
    let rmax = 4.0 * sw;
    let inv2 = 1.0 / (2.0 * sw * sw);
    let (mut x, mut y) = (x0, y0);
    // The window is separable: exp(-(dx^2 + dy^2) / 2 sw^2) = ex[dx] ey[dy], so each iteration
    // needs two short rows of exponentials instead of one per pixel.
    let mut ex: Vec<f64> = Vec::with_capacity(2 * rmax as usize + 3);
    let mut ey: Vec<f64> = Vec::with_capacity(2 * rmax as usize + 3);
    let bounds =
        |c: f64, n: usize| (((c - rmax).floor().max(0.0)) as usize, ((c + rmax).ceil().max(0.0) as usize).min(n - 1));
    let fill = |e: &mut Vec<f64>, a: usize, b: usize, c: f64| {
        e.clear();
        e.extend((a..=b).map(|p| (-(p as f64 - c).powi(2) * inv2).exp()));
    };
    let mut converged = false;
    for _ in 0..16 {
        let ((xa, xb), (ya, yb)) = (bounds(x, nx), bounds(y, ny));
        fill(&mut ex, xa, xb, x);
        fill(&mut ey, ya, yb, y);
        let (mut sw_, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (j, py) in (ya..=yb).enumerate() {
            let dy = py as f64 - y;
            let row = &sub[py * nx..(py + 1) * nx];
            for (i, px) in (xa..=xb).enumerate() {
                let dx = px as f64 - x;
                if dx * dx + dy * dy > rmax * rmax {
                    continue;
                }
                let w = ex[i] * ey[j] * row[px] as f64;
                sw_ += w;
                sx += w * dx;
                sy += w * dy;
            }
        }
        if sw_ <= 0.0 {
            return (x, y, f64::NAN, f64::NAN, false);
        }
        // SExtractor's windowed update: factor 2 (the window is the PSF's own width).
        let (ddx, ddy) = (2.0 * sx / sw_, 2.0 * sy / sw_);
        x += ddx;
        y += ddy;
        if (x - x0).abs() > 3.0 * fwhm || (y - y0).abs() > 3.0 * fwhm || !x.is_finite() || !y.is_finite() {
            return (x0, y0, f64::NAN, f64::NAN, false);
        }
        if ddx.abs() < 1e-4 && ddy.abs() < 1e-4 {
            converged = true;
            break;
        }
    }
    // Uncertainty: propagate pixel variance (background + photon) through the windowed moments.
    let ((xa, xb), (ya, yb)) = (bounds(x, nx), bounds(y, ny));
    fill(&mut ex, xa, xb, x);
    fill(&mut ey, ya, yb, y);
    let (mut swi, mut vx, mut vy) = (0.0, 0.0, 0.0);
    for (j, py) in (ya..=yb).enumerate() {
        let dy = py as f64 - y;
        for (i, px) in (xa..=xb).enumerate() {
            let dx = px as f64 - x;
            if dx * dx + dy * dy > rmax * rmax {
                continue;
            }
            let w = ex[i] * ey[j];
            let v = sub[py * nx + px] as f64;
            let var = sigma_bg * sigma_bg + v.max(0.0) / gain;
            swi += w * v;
            vx += w * w * dx * dx * var;
            vy += w * w * dy * dy * var;
        }
    }
    let k = 2.0 / swi.max(1e-300);
    // Photon and background noise through the windowed moments (SExtractor's ERRX2_WIN), plus
    // a floor for what that formula leaves out (pixel phase, PSF asymmetry).
    let floor2 = CENTROID_FLOOR_PX * CENTROID_FLOOR_PX;
    (x, y, (k * k * vx + floor2).sqrt(), (k * k * vy + floor2).sqrt(), converged)
}

/// Above this peak-to-neighbours ratio a detection is a hot pixel or a cosmic ray (see
/// [`DetectConfig::max_sharpness`]).
fn sharpness_limit(cfg: &DetectConfig) -> f64 {
    cfg.max_sharpness.max(2.0 * psf_sharpness(cfg.fwhm_px))
}

/// The peak-to-neighbour ratio of a pixel-integrated Gaussian star of `fwhm_px` (at least 1)
/// centred on a pixel, the sharpest a star of that width looks: the share of its light in the
/// central pixel column over that in the next (midpoint sums of 32 steps per pixel).
fn psf_sharpness(fwhm_px: f64) -> f64 {
    let sigma = if fwhm_px.is_finite() { fwhm_px.max(1.0) } else { 1.0 } / (8.0 * std::f64::consts::LN_2).sqrt();
    let share =
        |k: f64| (0..32).map(|i| (-0.5 * ((k - 0.5 + (i as f64 + 0.5) / 32.0) / sigma).powi(2)).exp()).sum::<f64>();
    share(0.0) / share(1.0)
}

/// Measure one source at integer peak (px, py) in the background-subtracted image.
#[allow(clippy::too_many_arguments)]
fn measure(
    sub: &[f32],
    raw: &[f32],
    bad: &dyn Fn(usize) -> bool,
    nx: usize,
    ny: usize,
    px: usize,
    py: usize,
    sigma: f64,
    cfg: &DetectConfig,
    sharp_limit: f64,
) -> Source {
    let fwhm = cfg.fwhm_px;
    let mut fl = 0;
    let (x, y, xe, ye, ok) = window_centroid(sub, nx, ny, px as f64, py as f64, fwhm, sigma, cfg.gain);
    if !ok {
        fl |= flags::FIT_FAILED;
    }
    // Aperture flux, peak, saturation, bad pixels, radial profile.
    let rap = 2.0 * fwhm;
    let (xa, xb) = (((x - rap).floor().max(0.0)) as usize, ((x + rap).ceil().max(0.0) as usize).min(nx - 1));
    let (ya, yb) = (((y - rap).floor().max(0.0)) as usize, ((y + rap).ceil().max(0.0) as usize).min(ny - 1));
    let (mut flux, mut npix, mut peak) = (0.0f64, 0usize, f64::NEG_INFINITY);
    let mut prof: Vec<(f64, f64)> = Vec::with_capacity(((2.0 * rap + 2.0).powi(2)) as usize);
    for yy in ya..=yb {
        for xx in xa..=xb {
            let r2 = (xx as f64 - x).powi(2) + (yy as f64 - y).powi(2);
            if r2 > rap * rap {
                continue;
            }
            let i = yy * nx + xx;
            let v = sub[i] as f64;
            if r2 <= fwhm * fwhm {
                if raw[i] >= cfg.saturation {
                    fl |= flags::SATURATED;
                }
                if bad(i) {
                    fl |= flags::BAD_PIXEL;
                }
            }
            flux += v;
            npix += 1;
            peak = peak.max(v);
            // The core (1.5 FWHM) fixes the width; the far wings add cost, not information.
            if r2 <= 2.25 * fwhm * fwhm && raw[i] < cfg.saturation && !bad(i) {
                prof.push((r2, v));
            }
        }
    }
    // Sharpness: peak pixel over the mean of its four neighbours.
    let c = sub[py * nx + px] as f64;
    let nb = [(px.wrapping_sub(1), py), (px + 1, py), (px, py.wrapping_sub(1)), (px, py + 1)];
    let (mut s, mut n) = (0.0, 0);
    for (a, b) in nb {
        if a < nx && b < ny {
            s += sub[b * nx + a] as f64;
            n += 1;
        }
    }
    let mean_nb = s / n.max(1) as f64;
    if c > 0.0 && (mean_nb <= 0.0 || c / mean_nb > sharp_limit) {
        fl |= flags::SHARP;
    }
    let (x0, x1, y0, y1) = match cfg.region {
        Some([a, b, c, d]) => (a as f64, b as f64 - 1.0, c as f64, d as f64 - 1.0),
        None => (0.0, nx as f64 - 1.0, 0.0, ny as f64 - 1.0),
    };
    if x - x0 < cfg.edge_px || x1 - x < cfg.edge_px || y - y0 < cfg.edge_px || y1 - y < cfg.edge_px {
        fl |= flags::EDGE;
    }
    let noise = (flux.max(0.0) / cfg.gain + npix as f64 * sigma * sigma).sqrt();
    let snr = if noise > 0.0 { flux / noise } else { f64::NAN };
    let gauss = fit_gaussian(&prof, peak.max(1e-3), fwhm);
    // The iterative Moffat fit only where it can say more than the closed-form Gaussian one.
    let moffat = if snr >= cfg.moffat_min_snr { fit_moffat(&prof, peak.max(1e-3), fwhm) } else { None };
    if gauss.is_none() && moffat.is_none() {
        fl |= flags::FIT_FAILED;
    }
    // The fits see the PSF integrated over square pixels, which adds the variance of a unit box
    // (1/12 px^2 per axis) to the profile; remove it (exact for a Gaussian, within 0.5 % for a
    // Moffat of this width).
    let depixel = |f: f64| (f * f - 2.354_820_045f64.powi(2) / 12.0).max(0.0).sqrt();
    let fwhm_gauss = gauss.map(|g| depixel(g.fwhm)).unwrap_or(f64::NAN);
    let (fwhm_m, beta) = moffat.map(|m| (depixel(m.fwhm), m.beta)).unwrap_or((f64::NAN, f64::NAN));
    Source {
        x,
        y,
        x_err: xe,
        y_err: ye,
        flux,
        peak,
        // The Moffat width for real seeing; the Gaussian's when the Moffat's beta runs towards
        // its bound (a Gaussian is a Moffat of infinite beta, and there the Moffat width is
        // poorly determined).
        fwhm: match moffat {
            Some(m) if m.beta < 6.0 && fwhm_m.is_finite() => fwhm_m,
            _ if fwhm_gauss.is_finite() => fwhm_gauss,
            _ => fwhm_m,
        },
        fwhm_gauss,
        moffat_beta: beta,
        snr,
        flags: fl,
    }
}

/// Deblending by prominence: of `peaks` (value, x, y; brightest first), a peak near a brighter
/// kept one (within `reach` px) is kept only if the filtered image (`k` over `sub`, recomputed
/// where needed: the full filtered image is never stored) dips between them by at least `thr`;
/// otherwise it is a noise bump on the brighter star's wings (or its saturated plateau), not a
/// star. At most `max_sources` are kept.
#[allow(clippy::too_many_arguments)]
fn deblend(
    peaks: &[(f32, usize, usize)],
    sub: &[f32],
    nx: usize,
    ny: usize,
    k: &[f32],
    reach: f64,
    thr: f32,
    max_sources: usize,
) -> Vec<(f32, usize, usize)> {
    let r = k.len() / 2;
    let reach2 = (reach * 1.001).powi(2);
    let at = |x: f64, y: f64| -> f32 {
        let (cx, cy) = (x.round() as isize, y.round() as isize);
        let mut acc = 0.0f32;
        for (j, &wy) in k.iter().enumerate() {
            let q = cy + j as isize - r as isize;
            if q < 0 || q >= ny as isize {
                continue;
            }
            let row = &sub[q as usize * nx..(q as usize + 1) * nx];
            for (i, &wx) in k.iter().enumerate() {
                let p = cx + i as isize - r as isize;
                if p >= 0 && p < nx as isize {
                    acc += wy * wx * row[p as usize];
                }
            }
        }
        acc
    };
    let mut kept: Vec<(f32, usize, usize)> = Vec::with_capacity(peaks.len());
    for &(v, x, y) in peaks {
        let blended = kept.iter().any(|&(_, bx, by)| {
            let (dx, dy) = (bx as f64 - x as f64, by as f64 - y as f64);
            // Far beyond reach (a margin over the rounding of both sides): no square root.
            if dx * dx + dy * dy > reach2 {
                return false;
            }
            let d = dx.hypot(dy);
            if d > reach {
                return false;
            }
            let steps = (2.0 * d).ceil().max(1.0) as usize;
            let mut lowest = v;
            for step in 1..steps {
                let t = step as f64 / steps as f64;
                lowest = lowest.min(at(x as f64 + t * dx, y as f64 + t * dy));
                // The lowest point only falls: once the dip is deep enough it stays so.
                if v - lowest >= thr {
                    return false;
                }
            }
            v - lowest < thr
        });
        if !blended {
            kept.push((v, x, y));
            if kept.len() == max_sources {
                break;
            }
        }
    }
    kept
}

/// Detect and measure stars on a full frame. `mask`: known bad pixels (true = bad).
/// (Allocates fresh buffers; an AG taking frame after frame keeps a [`Detector`].)
pub fn detect(raw: &[f32], nx: usize, ny: usize, mask: Option<&[bool]>, cfg: &DetectConfig) -> Detection {
    Detector::new(cfg.clone()).detect(raw, nx, ny, mask)
}

/// A detector with its working buffers, reused from frame to frame (a 1072 x 977 frame needs
/// about 20 MB of them; allocating them afresh costs more than filtering the frame).
#[derive(Debug, Clone, Default)]
pub struct Detector {
    /// Settings.
    pub config: DetectConfig,
    level: Vec<f32>,
    sub: Vec<f32>,
    tmp: Vec<f32>,
    filtered: Vec<f32>,
}

impl Detector {
    /// A detector with these settings.
    pub fn new(config: DetectConfig) -> Self {
        Detector { config, ..Default::default() }
    }

    /// Detect and measure stars on a full frame. `mask`: known bad pixels (true = bad).
    pub fn detect(&mut self, raw: &[f32], nx: usize, ny: usize, mask: Option<&[bool]>) -> Detection {
        let Detector { config, level, sub, tmp, filtered } = self;
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                return unsafe { detect_avx2(raw, nx, ny, mask, config, level, sub, tmp, filtered) };
            }
        }
        detect_with(raw, nx, ny, mask, config, level, sub, tmp, filtered)
    }
}

/// The same code compiled for AVX2, chosen at run time where the CPU has it (the pixel loops
/// vectorise eight wide instead of four); results are identical.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn detect_avx2(
    raw: &[f32],
    nx: usize,
    ny: usize,
    mask: Option<&[bool]>,
    cfg: &DetectConfig,
    level: &mut Vec<f32>,
    sub: &mut Vec<f32>,
    tmp: &mut Vec<f32>,
    filtered: &mut Vec<f32>,
) -> Detection {
    detect_with(raw, nx, ny, mask, cfg, level, sub, tmp, filtered)
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn detect_with(
    raw: &[f32],
    nx: usize,
    ny: usize,
    mask: Option<&[bool]>,
    cfg: &DetectConfig,
    level: &mut Vec<f32>,
    sub: &mut Vec<f32>,
    tmp: &mut Vec<f32>,
    filtered: &mut Vec<f32>,
) -> Detection {
    let empty = |r| Detection {
        sources: vec![],
        background_sigma: f64::NAN,
        bright_columns: vec![],
        empty: Some(r),
        bias: None,
        sky_level: None,
    };
    let [rx0, rx1, ry0, ry1] = cfg.region.unwrap_or([0, nx, 0, ny]);
    let (rx0, rx1, ry0, ry1) = (rx0.min(nx), rx1.min(nx), ry0.min(ny), ry1.min(ny));
    if rx0 >= rx1 || ry0 >= ry1 || raw.len() != nx * ny {
        return empty(EmptyReason::NoFinitePixels);
    }
    // Frame-level sanity: finite, not flat, not all saturated (within the valid region). Every
    // eighth row first; only a frame that looks bad there is scanned whole.
    let scan = |step: usize| {
        let (mut n_fin, mut n_sat, mut lo, mut hi) = (0usize, 0usize, f32::INFINITY, f32::NEG_INFINITY);
        for y in (ry0..ry1).step_by(step) {
            for &v in &raw[y * nx + rx0..y * nx + rx1] {
                let f = v.is_finite();
                n_fin += f as usize;
                lo = lo.min(if f { v } else { f32::INFINITY });
                hi = hi.max(if f { v } else { f32::NEG_INFINITY });
                n_sat += (f && v >= cfg.saturation) as usize;
            }
        }
        (n_fin, n_sat, lo, hi)
    };
    let mut stats = scan(8);
    if stats.0 == 0 || stats.1 == stats.0 || stats.2 == stats.3 {
        stats = scan(1);
    }
    let (n_fin, n_sat, lo, hi) = stats;
    if n_fin == 0 {
        return empty(EmptyReason::NoFinitePixels);
    }
    if n_sat == n_fin {
        return empty(EmptyReason::Saturated);
    }
    if hi == lo {
        return empty(EmptyReason::Flat);
    }
    let user_mask = mask.filter(|m| m.len() == nx * ny);
    // Background from the unmasked pixels of the valid region (a bad-pixel map for the mesh
    // only when there is something to exclude).
    // (Non-finite pixels need no mask: the clipped statistics drop them.)
    let needs_mask = user_mask.is_some() || rx0 > 0 || ry0 > 0 || rx1 < nx || ry1 < ny;
    let mesh_mask: Option<Vec<bool>> = needs_mask.then(|| {
        let mut m = user_mask.map(|m| m.to_vec()).unwrap_or_else(|| vec![false; nx * ny]);
        for y in 0..ny {
            let row = &mut m[y * nx..(y + 1) * nx];
            if y < ry0 || y >= ry1 {
                row.fill(true);
            } else {
                row[..rx0].fill(true);
                row[rx1..].fill(true);
            }
        }
        m
    });
    let Some(mesh) = Mesh::estimate(raw, nx, ny, cfg.box_size, mesh_mask.as_deref()) else {
        return empty(EmptyReason::NoFinitePixels);
    };
    // Digitised data carry at least the quantisation noise of 1/sqrt(12) ADU: the floor that
    // keeps a noise-free (simulated) frame detectable.
    let bg_sigma = mesh.sigma.max(QUANTISATION_SIGMA_ADU);
    level.resize(nx, 0.0);
    let sigma = bg_sigma as f64;
    if !(sigma > 0.0) {
        return empty(EmptyReason::Flat);
    }
    let clip = 3.0 * bg_sigma;
    // Bright columns first, from every fourth row: a column whose clipped mean rises above the
    // background by more than 5 standard errors and 0.3 sigma, or more than half of whose
    // pixels are above 3 sigma, is a detector defect, not sky.
    let mut col_sum = vec![0.0f32; nx];
    let mut col_n = vec![0.0f32; nx];
    let mut col_hi = vec![0.0f32; nx];
    let mut rows_sampled = 0.0f32;
    for y in (ry0..ry1).step_by(4) {
        let o = y * nx;
        mesh.level_row(y, level);
        rows_sampled += 1.0;
        // Branch-free (NaN fails both comparisons; masked pixels are taken out by a NaN).
        let masked = |x: usize| user_mask.is_some_and(|m| m[o + x]);
        for x in rx0..rx1 {
            let v = raw[o + x] - level[x];
            let v = if user_mask.is_some() && masked(x) { f32::NAN } else { v };
            let inside = v.abs() < clip;
            col_sum[x] += if inside { v } else { 0.0 };
            col_n[x] += if inside { 1.0 } else { 0.0 };
            col_hi[x] += if v >= clip { 1.0 } else { 0.0 };
        }
    }
    let mut bright_columns = Vec::new();
    let mut col_bad = vec![false; nx];
    for x in rx0..rx1 {
        let n = col_n[x];
        let very_bright = col_hi[x] > 0.5 * rows_sampled;
        if n < 10.0 && !very_bright {
            continue;
        }
        // The standard error of a mean clipped at 3 sigma is about 0.99 sigma / sqrt(n).
        let se = sigma / (n.max(1.0) as f64).sqrt();
        if very_bright || col_sum[x] as f64 / n as f64 > (5.0 * se).max(0.3 * sigma) {
            bright_columns.push(x);
            col_bad[x] = true;
        }
    }
    let bad = BadPixels { nx, ny, region: [rx0, rx1, ry0, ry1], mask: user_mask, raw, columns: &bright_columns };
    let k = kernel(cfg.fwhm_px);
    let r = k.len() / 2;
    let kk = k.len();
    // Noise of the filtered image: sigma * sqrt(sum of the 2-D kernel squared).
    let k2: f64 = k.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().powi(2);
    let fsig = sigma * k2.sqrt();
    let thr = (cfg.threshold_sigma * fsig) as f32;
    // One streaming pass over the rows, everything but `sub` in small ring buffers that stay in
    // cache: background-subtracted row (zero where bad), its horizontal filter, the vertical
    // filter of the row r above, and the peak test of the row above that.
    sub.resize(nx * ny, 0.0);
    tmp.clear();
    tmp.resize(kk * nx, 0.0); // horizontally filtered rows, row q in slot q % kk
    filtered.clear();
    filtered.resize(3 * nx, 0.0); // vertically filtered rows, row q in slot q % 3
    let mut peaks: Vec<(f32, usize, usize)> = Vec::new();
    let (xa, xb) = (rx0.max(1), rx1.min(nx - 1));
    for y in 0..ny + r + 1 {
        if y < ny {
            let o = y * nx;
            let srow = &mut sub[o..o + nx];
            if y < ry0 || y >= ry1 {
                srow.fill(0.0);
            } else {
                mesh.level_row(y, level);
                // Branch-free so that it vectorises: NaN - level is NaN, replaced by zero.
                for ((s, &a), &b) in srow.iter_mut().zip(&raw[o..o + nx]).zip(level.iter()) {
                    let v = a - b;
                    *s = if v.is_finite() { v } else { 0.0 };
                }
                srow[..rx0].fill(0.0);
                srow[rx1..].fill(0.0);
                if let Some(m) = user_mask {
                    for (f, &b) in srow.iter_mut().zip(&m[o..o + nx]) {
                        if b {
                            *f = 0.0;
                        }
                    }
                }
                for &x in &bright_columns {
                    srow[x] = 0.0;
                }
            }
            // Horizontal pass into the ring.
            let hrow = &mut tmp[(y % kk) * nx..(y % kk + 1) * nx];
            hconv(&sub[o..o + nx], hrow, &k);
        } else {
            tmp[(y % kk) * nx..(y % kk + 1) * nx].fill(0.0);
        }
        // Vertical pass for row yo = y - r (rows above 0 and below ny count as zero).
        if y < r {
            continue;
        }
        let yo = y - r;
        if yo < ny {
            let frow = &mut filtered[(yo % 3) * nx..(yo % 3 + 1) * nx];
            // The kk ring rows yo - r ..= yo + r (zero outside the frame).
            let rows: Vec<Option<&[f32]>> = (0..kk)
                .map(|j| {
                    let q = yo as isize + j as isize - r as isize;
                    (q >= 0 && q < ny as isize).then(|| &tmp[(q as usize % kk) * nx..(q as usize % kk + 1) * nx])
                })
                .collect();
            vconv(&rows, frow, &k);
        }
        // Peak test for row yp = yo - 1 with its neighbours yo - 2 and yo.
        if yo < 2 {
            continue;
        }
        let yp = yo - 1;
        if yp < ry0.max(1) || yp >= ry1.min(ny - 1) {
            continue;
        }
        let row = &filtered[(yp % 3) * nx..(yp % 3 + 1) * nx];
        let up = &filtered[((yp - 1) % 3) * nx..((yp - 1) % 3 + 1) * nx];
        let dn = &filtered[((yp + 1) % 3) * nx..((yp + 1) % 3 + 1) * nx];
        let mut x = xa;
        while x < xb {
            // Skip runs of 16 pixels below the threshold with one vector comparison.
            if x + 16 <= xb && !row[x..x + 16].iter().fold(false, |any, &v| any | (v > thr)) {
                x += 16;
                continue;
            }
            let v = row[x];
            // Strictly greater than the earlier neighbours, at least the later ones.
            if v > thr
                && v > up[x - 1]
                && v > up[x]
                && v > up[x + 1]
                && v > row[x - 1]
                && v >= row[x + 1]
                && v >= dn[x - 1]
                && v >= dn[x]
                && v >= dn[x + 1]
            {
                peaks.push((v, x, yp));
            }
            x += 1;
        }
    }
    let sub: &[f32] = sub;
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0));
    let peaks = deblend(&peaks, sub, nx, ny, &k, 8.0 * cfg.fwhm_px, thr, cfg.max_sources);
    let sharp_limit = sharpness_limit(cfg);
    let mut sources: Vec<Source> = peaks
        .iter()
        .map(|&(_, x, y)| measure(sub, raw, &|i| bad.is_bad(i), nx, ny, x, y, sigma, cfg, sharp_limit))
        .filter(|s| !(s.snr < cfg.min_snr))
        .collect();
    // Close neighbours.
    let n = sources.len();
    let d2 = cfg.min_separation_px * cfg.min_separation_px;
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (sources[i], sources[j]);
            if (a.x - b.x).powi(2) + (a.y - b.y).powi(2) < d2 {
                sources[i].flags |= flags::CLOSE_NEIGHBOUR;
                sources[j].flags |= flags::CLOSE_NEIGHBOUR;
            }
        }
    }
    // Bias from the overscan (LIFU): the sigma-clipped median of those columns, every second row.
    let bias = (!cfg.overscan_columns.is_empty())
        .then(|| {
            let mut v = Vec::new();
            for y in (0..ny).step_by(2) {
                for r in &cfg.overscan_columns {
                    v.extend_from_slice(&raw[y * nx + r[0].min(nx)..y * nx + r[1].min(nx)]);
                }
            }
            sigma_clipped_stats(&mut v, 3.0).map(|(level, sigma)| Level { level, sigma })
        })
        .flatten();
    let sky_level = bias.map(|b| mesh.median_level() as f64 - b.level as f64);
    Detection { sources, background_sigma: sigma, bright_columns, empty: None, bias, sky_level }
}

/// Which pixels are bad, without a per-pixel map: outside the valid region, masked, non-finite,
/// or on a bright column.
struct BadPixels<'a> {
    nx: usize,
    ny: usize,
    region: [usize; 4],
    mask: Option<&'a [bool]>,
    raw: &'a [f32],
    columns: &'a [usize],
}

impl BadPixels<'_> {
    fn is_bad(&self, i: usize) -> bool {
        let (x, y) = (i % self.nx, i / self.nx);
        let [x0, x1, y0, y1] = self.region;
        y >= self.ny
            || x < x0
            || x >= x1
            || y < y0
            || y >= y1
            || !self.raw[i].is_finite()
            || self.mask.is_some_and(|m| m[i])
            || self.columns.contains(&x)
    }
}

/// One guide fibre on the MOS CCD: centre (px) and core radius (px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreRegion {
    /// Centre x.
    pub x: f64,
    /// Centre y.
    pub y: f64,
    /// Core radius.
    pub radius: f64,
}

/// A fibre's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreMeasurement {
    /// The star, if one stands above the threshold.
    pub source: Option<Source>,
    /// Sky level in the fibre (ADU, bias subtracted) and its noise.
    pub sky: Level,
}

/// MOS fibres (and LIFU regions of interest): the level outside all regions (bias; for LIFU,
/// bias and sky), then per region: crop, sky (sigma-clipped median with 1.5 FWHM about the
/// brightest point masked; the outside level when under a quarter of the region, or fewer than
/// 20 pixels, is left), and the star (window centroid, flux, FWHM, SNR) if its filtered peak
/// exceeds `threshold_sigma`. Returns the outside level and one measurement per region; none
/// when the pixels do not fill `nx` x `ny`.
pub fn measure_fibres(
    raw: &[f32],
    nx: usize,
    ny: usize,
    fibres: &[FibreRegion],
    cfg: &DetectConfig,
) -> Option<(Level, Vec<FibreMeasurement>)> {
    if raw.len() < nx.saturating_mul(ny) {
        return None;
    }
    let sharp_limit = sharpness_limit(cfg);
    // Subsample the outside for speed: every 12th pixel in x and y (7000 of a 1072 x 977 CCD)
    // fixes the level to 0.015 sigma. The regions are painted onto the subsample grid once
    // (cost proportional to their area, not to regions x samples).
    const STEP: usize = 12;
    let (gx, gy) = (nx.div_ceil(STEP), ny.div_ceil(STEP));
    let mut covered = vec![false; gx * gy];
    for f in fibres {
        let r = f.radius + 2.0;
        if !(f.x.is_finite() && f.y.is_finite() && r.is_finite()) {
            continue;
        }
        let j0 = ((f.y - r) / STEP as f64).ceil().max(0.0) as usize;
        let j1 = (((f.y + r) / STEP as f64).floor().max(-1.0) + 1.0) as usize;
        let i0 = ((f.x - r) / STEP as f64).ceil().max(0.0) as usize;
        let i1 = (((f.x + r) / STEP as f64).floor().max(-1.0) + 1.0) as usize;
        for j in j0..j1.min(gy) {
            for i in i0..i1.min(gx) {
                let (x, y) = ((i * STEP) as f64, (j * STEP) as f64);
                if (x - f.x).powi(2) + (y - f.y).powi(2) <= r * r {
                    covered[j * gx + i] = true;
                }
            }
        }
    }
    let mut outside = Vec::with_capacity(gx * gy);
    for j in 0..gy {
        for i in 0..gx {
            if !covered[j * gx + i] {
                outside.push(raw[j * STEP * nx + i * STEP]);
            }
        }
    }
    let (bias, bias_sigma) = sigma_clipped_stats(&mut outside, 3.0)?;
    let bias = Level { level: bias, sigma: bias_sigma };
    let mut out = Vec::with_capacity(fibres.len());
    for f in fibres {
        let r = f.radius;
        let (x0, x1) =
            (((f.x - r).floor().max(0.0)) as usize, ((f.x + r).ceil().max(0.0) as usize).min(nx.saturating_sub(1)));
        let (y0, y1) =
            (((f.y - r).floor().max(0.0)) as usize, ((f.y + r).ceil().max(0.0) as usize).min(ny.saturating_sub(1)));
        let (w, h) = (x1 + 1 - x0.min(x1 + 1), y1 + 1 - y0.min(y1 + 1));
        if w < 3 || h < 3 {
            out.push(FibreMeasurement { source: None, sky: Level { level: f32::NAN, sigma: f32::NAN } });
            continue;
        }
        // Crop, bias subtracted, pixels outside the core set to zero and marked bad.
        let mut crop = vec![0.0f32; w * h];
        let mut craw = vec![0.0f32; w * h];
        let mut bad = vec![true; w * h];
        for yy in 0..h {
            for xx in 0..w {
                let (gx, gy) = (x0 + xx, y0 + yy);
                let v = raw[gy * nx + gx];
                craw[yy * w + xx] = v;
                if (gx as f64 - f.x).powi(2) + (gy as f64 - f.y).powi(2) <= r * r && v.is_finite() {
                    crop[yy * w + xx] = v - bias.level;
                    bad[yy * w + xx] = false;
                }
            }
        }
        // Sky: mask a disc of 1.5 FWHM around the brightest smoothed pixel, clip the rest.
        let k = kernel(cfg.fwhm_px);
        let sm = convolve(&crop, w, h, &k);
        let (mut bi, mut bv) = (0usize, f32::NEG_INFINITY);
        for (i, v) in sm.iter().enumerate() {
            if !bad[i] && *v > bv {
                bv = *v;
                bi = i;
            }
        }
        let (bx, by) = ((bi % w) as f64, (bi / w) as f64);
        let mask_r = 1.5 * cfg.fwhm_px;
        let mut skyv: Vec<f32> = (0..w * h)
            .filter(|&i| !bad[i] && ((i % w) as f64 - bx).powi(2) + ((i / w) as f64 - by).powi(2) > mask_r * mask_r)
            .map(|i| crop[i])
            .collect();
        // Too few pixels beyond the star (a region hardly larger than the image) measure the
        // star's wings, not the sky: then the level outside all regions stands for it.
        let enough = skyv.len() >= 20 && skyv.len() * 4 >= bad.iter().filter(|b| !**b).count();
        let sky = match sigma_clipped_stats(&mut skyv, 3.0).filter(|_| enough) {
            Some((l, s)) => Level { level: l, sigma: s },
            None => Level { level: 0.0, sigma: bias.sigma },
        };
        for (i, v) in crop.iter_mut().enumerate() {
            if !bad[i] {
                *v -= sky.level;
            }
        }
        let noise = (sky.sigma as f64).max(bias.sigma as f64).max(1e-6);
        let k2: f64 = k.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().powi(2);
        let fpeak = (bv - sky.level) as f64;
        let source = if fpeak > cfg.threshold_sigma * noise * k2.sqrt() {
            let mut s = measure(
                &crop,
                &craw,
                &|i| bad[i],
                w,
                h,
                bi % w,
                bi / w,
                noise,
                &DetectConfig { region: None, edge_px: 0.0, ..cfg.clone() },
                sharp_limit,
            );
            // Near the fibre edge: part of the star is outside the core.
            if ((s.x + x0 as f64 - f.x).powi(2) + (s.y + y0 as f64 - f.y).powi(2)).sqrt() > r - cfg.fwhm_px {
                s.flags |= flags::EDGE;
            }
            s.flags &= !flags::BAD_PIXEL;
            s.x += x0 as f64;
            s.y += y0 as f64;
            Some(s)
        } else {
            None
        };
        out.push(FibreMeasurement { source, sky });
    }
    Some((bias, out))
}
