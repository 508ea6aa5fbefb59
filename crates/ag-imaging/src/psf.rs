//! PSF widths: Gaussian and Moffat fits to a star's radial profile (Levenberg-Marquardt on at
//! most three parameters), giving the FWHM that seeing and focus need.

/// Result of a profile fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileFit {
    /// Amplitude.
    pub amplitude: f64,
    /// FWHM (px).
    pub fwhm: f64,
    /// Moffat beta (NaN for the Gaussian).
    pub beta: f64,
    /// Rms of the residuals relative to the amplitude.
    pub rel_rms: f64,
}

/// Levenberg-Marquardt for a model with up to 3 parameters over points (r2, value). The model's
/// values and gradients at the accepted parameters are kept from the cost that accepted them
/// (the same numbers a fresh evaluation would give), so each iteration's normal equations cost no
/// model evaluation of their own: for the Moffat, half the exponentials and logarithms.
fn levmar<const N: usize>(
    pts: &[(f64, f64)],
    mut p: [f64; N],
    model: impl Fn(f64, &[f64; N]) -> (f64, [f64; N]),
    ok: impl Fn(&[f64; N]) -> bool,
) -> Option<([f64; N], f64)> {
    // The cost at `p`, the model's values and gradients left in `eval`.
    let cost = |p: &[f64; N], eval: &mut Vec<(f64, [f64; N])>| {
        eval.clear();
        eval.extend(pts.iter().map(|&(r2, _)| model(r2, p)));
        pts.iter().zip(eval.iter()).map(|(&(_, v), &(m, _))| (v - m).powi(2)).sum::<f64>()
    };
    let (mut at_p, mut at_q) = (Vec::with_capacity(pts.len()), Vec::with_capacity(pts.len()));
    let mut c = cost(&p, &mut at_p);
    let mut lambda = 1e-3;
    for _ in 0..30 {
        let mut jtj = [[0.0; N]; N];
        let mut jtr = [0.0; N];
        for (&(_, v), &(m, g)) in pts.iter().zip(at_p.iter()) {
            let res = v - m;
            for a in 0..N {
                jtr[a] += g[a] * res;
                for b in 0..N {
                    jtj[a][b] += g[a] * g[b];
                }
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut m = jtj;
            for (a, row) in m.iter_mut().enumerate() {
                row[a] *= 1.0 + lambda;
            }
            let Some(step) = solve(&m, &jtr) else {
                lambda *= 10.0;
                continue;
            };
            let mut q = p;
            for a in 0..N {
                q[a] += step[a];
            }
            if ok(&q) {
                let cq = cost(&q, &mut at_q);
                if cq < c {
                    let rel = (c - cq) / c.max(1e-300);
                    p = q;
                    c = cq;
                    std::mem::swap(&mut at_p, &mut at_q);
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = true;
                    if rel < 1e-10 {
                        return Some((p, c));
                    }
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some((p, c))
}

/// Gaussian elimination with partial pivoting for N <= 3.
fn solve<const N: usize>(m: &[[f64; N]; N], b: &[f64; N]) -> Option<[f64; N]> {
    let mut a = *m;
    let mut x = *b;
    for col in 0..N {
        let piv = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, piv);
        x.swap(col, piv);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            for k in col..N {
                a[row][k] -= f * a[col][k];
            }
            x[row] -= f * x[col];
        }
    }
    for col in (0..N).rev() {
        let mut s = x[col];
        for k in col + 1..N {
            s -= a[col][k] * x[k];
        }
        x[col] = s / a[col][col];
    }
    Some(x)
}

/// Circular Gaussian fit to (r^2, value) points: `ln v = ln A - r^2 / (2 sigma^2)` by linear
/// least squares weighted by v^2 (the inverse variance of ln v for constant noise), over the
/// points above 5 % of the peak. Closed form; `fwhm_guess` is unused but kept for symmetry.
pub fn fit_gaussian(pts: &[(f64, f64)], peak: f64, _fwhm_guess: f64) -> Option<ProfileFit> {
    if pts.len() < 4 || !(peak > 0.0) {
        return None;
    }
    let floor = 0.05 * peak;
    let (mut sw, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(r2, v) in pts {
        if v > floor {
            let (w, l) = (v * v, v.ln());
            sw += w;
            sx += w * r2;
            sy += w * l;
            sxx += w * r2 * r2;
            sxy += w * r2 * l;
        }
    }
    let det = sw * sxx - sx * sx;
    if !(det > 0.0) {
        return None;
    }
    let slope = (sw * sxy - sx * sy) / det;
    let intercept = (sy - slope * sx) / sw;
    if !(slope < 0.0) {
        return None;
    }
    let sigma = (-1.0 / (2.0 * slope)).sqrt();
    let a = intercept.exp();
    let model = |r2: f64| a * (-r2 / (2.0 * sigma * sigma)).exp();
    let rms = (pts.iter().map(|&(r2, v)| (v - model(r2)).powi(2)).sum::<f64>() / pts.len() as f64).sqrt();
    Some(ProfileFit { amplitude: a, fwhm: 2.354_820_045 * sigma, beta: f64::NAN, rel_rms: rms / a })
}

/// Circular Moffat fit `A (1 + r^2/alpha^2)^-beta`, beta free in [1.2, 10].
pub fn fit_moffat(pts: &[(f64, f64)], peak: f64, fwhm_guess: f64) -> Option<ProfileFit> {
    if pts.len() < 5 || !(peak > 0.0) {
        return None;
    }
    let beta0 = 2.5f64;
    let alpha0 = fwhm_guess / (2.0 * (2f64.powf(1.0 / beta0) - 1.0).sqrt());
    // Parameters: amplitude, 1/alpha^2, beta.
    let model = |r2: f64, p: &[f64; 3]| {
        let u = 1.0 + r2 * p[1];
        let lu = u.ln();
        let f = (-p[2] * lu).exp();
        (p[0] * f, [f, -p[0] * p[2] * f * r2 / u, -p[0] * f * lu])
    };
    let (p, c) = levmar(pts, [peak, 1.0 / (alpha0 * alpha0), beta0], model, |p| {
        p[0] > 0.0 && p[1] > 1e-5 && p[1] < 100.0 && p[2] > 1.2 && p[2] < 10.0
    })?;
    let alpha = (1.0 / p[1]).sqrt();
    let fwhm = 2.0 * alpha * (2f64.powf(1.0 / p[2]) - 1.0).sqrt();
    Some(ProfileFit { amplitude: p[0], fwhm, beta: p[2], rel_rms: (c / pts.len() as f64).sqrt() / p[0] })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(f: impl Fn(f64) -> f64) -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        for y in -6i32..=6 {
            for x in -6i32..=6 {
                let r2 = ((x as f64) - 0.3).powi(2) + ((y as f64) + 0.2).powi(2);
                if r2 <= 2.25 * 3.5 * 3.5 {
                    pts.push((r2, f(r2)));
                }
            }
        }
        pts
    }

    #[test]
    fn noise_free_profiles_give_their_fwhm() {
        let s: f64 = 3.5 / 2.354_820_045;
        let g = profile(|r2| 1000.0 * (-r2 / (2.0 * s * s)).exp());
        let fit = fit_gaussian(&g, 1000.0, 3.5).unwrap();
        assert!((fit.fwhm - 3.5).abs() < 1e-9, "{}", fit.fwhm);
        let alpha = 3.5 / (2.0 * (2f64.powf(1.0 / 2.5) - 1.0).sqrt());
        let m = profile(|r2| 1000.0 * (1.0 + r2 / (alpha * alpha)).powf(-2.5));
        let fit = fit_moffat(&m, 1000.0, 3.0).unwrap();
        assert!((fit.fwhm - 3.5).abs() < 1e-6 && (fit.beta - 2.5).abs() < 1e-5, "{fit:?}");
    }
}
