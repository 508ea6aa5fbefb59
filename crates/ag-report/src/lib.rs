//! Telemetry analysis (issue 9, begun): the flux-loss estimate of the paper's section 6.2, and
//! per-OB statistics from telemetry ([`telemetry`]: equations 6-10).
//!
//! A Moffat PSF `I(r) ~ (1 + r^2/alpha^2)^-beta` of FWHM `seeing` falls on a fibre of diameter
//! `fibre`, its centre `d` from the fibre's. The captured fraction is the PSF integrated over the
//! fibre disc (normalised to the whole PSF). With the paper's convention for the guiding rms
//! `sigma`, offsets R over the fibres follow `C(>R) = exp(-R^2 / sigma^2)`, so the median offset
//! is `sigma sqrt(ln 2)` and the 90th percentile `sigma sqrt(ln 10)`.
//!
//! The paper (0.7 arcsec seeing, beta 2.5, 1.3 arcsec fibres, sigma 0.21 arcsec) quotes 0.672,
//! 0.647 and 0.582. The first two agree with this integration; the third does not: at the
//! 90th-percentile offset of 0.319 arcsec the fibre captures 0.588, and 0.582 belongs to an
//! offset of about 0.33 arcsec (tested against an independent Cartesian integration).
#![deny(missing_docs)]

pub mod calibration;
pub mod table2;
pub mod telemetry;

/// Gauss-Legendre nodes and weights on [-1, 1] (n = 48), computed by Newton iteration.
fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        out.push((x, 2.0 / ((1.0 - x * x) * dp * dp)));
    }
    out
}

/// Moffat alpha of a FWHM.
pub fn moffat_alpha(fwhm: f64, beta: f64) -> f64 {
    fwhm / (2.0 * (2f64.powf(1.0 / beta) - 1.0).sqrt())
}

/// The fraction of a Moffat PSF (FWHM `seeing`, `beta`) that a fibre of diameter `fibre`
/// captures when the PSF's centre is `offset` from the fibre's (all in arcsec). Integrated over
/// the fibre disc in polar coordinates about the fibre centre (Gauss-Legendre, 48 x 96 nodes;
/// exact for offset 0 to 1e-12, checked in the tests against the closed form and an independent
/// Cartesian integration).
pub fn captured_fraction(seeing: f64, beta: f64, fibre: f64, offset: f64) -> f64 {
    let alpha = moffat_alpha(seeing, beta);
    let a2 = alpha * alpha;
    let norm = (beta - 1.0) / (std::f64::consts::PI * a2);
    let r_f = fibre / 2.0;
    if offset == 0.0 {
        return 1.0 - (1.0 + r_f * r_f / a2).powf(1.0 - beta);
    }
    let gr = gauss_legendre(48);
    let gt = gauss_legendre(96);
    let mut sum = 0.0;
    for &(xr, wr) in &gr {
        let r = r_f * (xr + 1.0) / 2.0;
        for &(xt, wt) in &gt {
            let t = std::f64::consts::PI * (xt + 1.0);
            let (px, py) = (r * t.cos() - offset, r * t.sin());
            let v = norm * (1.0 + (px * px + py * py) / a2).powf(-beta);
            sum += wr * wt * v * r;
        }
    }
    sum * (r_f / 2.0) * std::f64::consts::PI
}

/// The flux-loss summary of the paper's section 6.2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FluxLoss {
    /// Captured by a centred fibre.
    pub centred: f64,
    /// Median offset (arcsec).
    pub median_offset_arcsec: f64,
    /// Captured at the median offset.
    pub median: f64,
    /// 90th-percentile offset (arcsec).
    pub p90_offset_arcsec: f64,
    /// Captured at the 90th-percentile offset.
    pub p90: f64,
}

/// Flux loss for guiding rms `sigma` (the paper's Rayleigh convention), seeing, fibre diameter.
pub fn flux_loss(sigma: f64, seeing: f64, fibre: f64, beta: f64) -> FluxLoss {
    let (m, p) = (sigma * 2f64.ln().sqrt(), sigma * 10f64.ln().sqrt());
    FluxLoss {
        centred: captured_fraction(seeing, beta, fibre, 0.0),
        median_offset_arcsec: m,
        median: captured_fraction(seeing, beta, fibre, m),
        p90_offset_arcsec: p,
        p90: captured_fraction(seeing, beta, fibre, p),
    }
}
