//! The rigid-transformation solver of the paper's Appendix C, and a similarity variant.
//!
//! Model: `measured = R(phi) (reference - c) + c + t'`, with `R` the counter-clockwise rotation
//! and `c` the rotation centre (the plate origin by default). Results are always also reported as
//! the equivalent transform about the coordinate origin, `measured = R(phi) reference + t`.
//!
//! Each iteration linearises the model at the current estimate and solves the 3x3 weighted
//! normal equations for the increments `(dphi, dtx, dty)` analytically (Cramer's rule on the
//! symmetric matrix, no SVD). That is Gauss-Newton on the exact non-linear problem: two or three
//! iterations reach full accuracy for rotations of several degrees. The covariance is the inverse
//! normal matrix, scaled by the reduced chi-square when the weights are only relative.
//!
//! The conditioning of the rotation is reported as the variance inflation factor (how much the
//! rotation variance grows because rotation and translation are correlated: 1 for points spread
//! around the centre; about (offset / spread)^2 for the compact off-axis cluster of the LIFU AG)
//! and as the lever arm (the weighted radius of gyration of the points about their centroid).

use crate::MatchError;

/// A correspondence: a reference (expected) point, its measured counterpart, and per-axis
/// weights (inverse variances, or relative weights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPair {
    /// Reference point x.
    pub rx: f64,
    /// Reference point y.
    pub ry: f64,
    /// Measured point x.
    pub mx: f64,
    /// Measured point y.
    pub my: f64,
    /// Weight of the x residual.
    pub wx: f64,
    /// Weight of the y residual.
    pub wy: f64,
}

impl PointPair {
    /// A pair with unit weights.
    pub fn new(rx: f64, ry: f64, mx: f64, my: f64) -> Self {
        PointPair { rx, ry, mx, my, wx: 1.0, wy: 1.0 }
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidConfig {
    /// Rotation centre (same units as the points).
    pub centre: (f64, f64),
    /// Gauss-Newton iterations at most (stops earlier on convergence).
    pub max_iterations: usize,
    /// Whether the weights are true inverse variances (covariance taken as is) or relative
    /// (covariance scaled by the reduced chi-square).
    pub weights_are_inverse_variances: bool,
    /// Sigma clipping: reject points whose residual exceeds `clip_sigma` times the rms, and refit,
    /// until nothing changes. `None` disables clipping.
    pub clip_sigma: Option<f64>,
    /// Never clip below this many points.
    pub min_points_after_clip: usize,
}

impl Default for RigidConfig {
    fn default() -> Self {
        RigidConfig {
            centre: (0.0, 0.0),
            max_iterations: 5,
            weights_are_inverse_variances: false,
            clip_sigma: None,
            min_points_after_clip: 3,
        }
    }
}

/// The result of a rigid fit.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidFit {
    /// Rotation, counter-clockwise (radians).
    pub rotation_rad: f64,
    /// Translation of the model about the coordinate origin: `m = R r + t`.
    pub tx: f64,
    /// See `tx`.
    pub ty: f64,
    /// Covariance of (rotation rad, tx, ty), translation about the origin.
    pub covariance: [[f64; 3]; 3],
    /// Unweighted rms of the residual vector lengths of the points kept.
    pub rms: f64,
    /// Per-pair residual length (`NaN` for clipped pairs).
    pub residuals: Vec<f64>,
    /// Which pairs were kept (not clipped).
    pub used: Vec<bool>,
    /// Whether rotation was solved (false for a single point: translation only).
    pub rotation_solved: bool,
    /// Rotation variance inflation factor (>= 1; large = rotation degenerate with translation).
    pub rotation_vif: f64,
    /// Weighted radius of gyration of the reference points about their centroid.
    pub lever_arm: f64,
    /// Gauss-Newton iterations performed.
    pub iterations: usize,
}

impl RigidFit {
    /// Apply the fitted transform to a reference point.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.rotation_rad.sin_cos();
        (c * x - s * y + self.tx, s * x + c * y + self.ty)
    }
}

/// Solve the 3x3 symmetric system `n x = b`; `None` if singular.
fn solve3(n: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let inv = invert3(n)?;
    Some([
        inv[0][0] * b[0] + inv[0][1] * b[1] + inv[0][2] * b[2],
        inv[1][0] * b[0] + inv[1][1] * b[1] + inv[1][2] * b[2],
        inv[2][0] * b[0] + inv[2][1] * b[1] + inv[2][2] * b[2],
    ])
}

/// Analytic inverse of a 3x3 matrix (adjugate over determinant).
pub(crate) fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1];
    let c01 = m[1][2] * m[2][0] - m[1][0] * m[2][2];
    let c02 = m[1][0] * m[2][1] - m[1][1] * m[2][0];
    let det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02;
    // Singular relative to the diagonal (scale-free: the normal matrix of an off-axis cluster has
    // entries of very different sizes but is far from singular).
    let diag = (m[0][0] * m[1][1] * m[2][2]).abs();
    if !det.is_finite() || diag == 0.0 || det.abs() <= 1e-13 * diag {
        return None;
    }
    let inv_det = 1.0 / det;
    Some([
        [
            c00 * inv_det,
            (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * inv_det,
            (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * inv_det,
        ],
        [
            c01 * inv_det,
            (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * inv_det,
            (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * inv_det,
        ],
        [
            c02 * inv_det,
            (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * inv_det,
            (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * inv_det,
        ],
    ])
}

fn validate(pairs: &[PointPair]) -> Result<(), MatchError> {
    if pairs.is_empty() {
        return Err(MatchError::NotEnoughPoints { needed: 1, got: 0 });
    }
    for (i, p) in pairs.iter().enumerate() {
        if ![p.rx, p.ry, p.mx, p.my].iter().all(|v| v.is_finite()) {
            return Err(MatchError::NonFinite { what: "point coordinate", index: i });
        }
        if !(p.wx.is_finite() && p.wy.is_finite() && p.wx >= 0.0 && p.wy >= 0.0) {
            return Err(MatchError::NonFinite { what: "weight (finite, >= 0)", index: i });
        }
    }
    Ok(())
}

/// Fit the rigid transform to `pairs`.
pub fn fit_rigid(pairs: &[PointPair], config: &RigidConfig) -> Result<RigidFit, MatchError> {
    validate(pairs)?;
    let mut used = vec![true; pairs.len()];
    loop {
        let fit = fit_used(pairs, &used, config)?;
        let Some(k) = config.clip_sigma else { return Ok(fit) };
        let n_used = used.iter().filter(|u| **u).count();
        if n_used <= config.min_points_after_clip.max(2) || fit.rms == 0.0 {
            return Ok(fit);
        }
        // Reject the worst point beyond k * rms, one at a time (the rms shrinks as outliers go).
        let worst =
            (0..pairs.len()).filter(|&i| used[i]).max_by(|&a, &b| fit.residuals[a].total_cmp(&fit.residuals[b]));
        match worst {
            Some(i) if fit.residuals[i] > k * fit.rms => used[i] = false,
            _ => return Ok(fit),
        }
    }
}

fn fit_used(pairs: &[PointPair], used: &[bool], config: &RigidConfig) -> Result<RigidFit, MatchError> {
    let (cx, cy) = config.centre;
    let sel = || pairs.iter().zip(used).filter(|(_, u)| **u).map(|(p, _)| p);
    let n_used = sel().count();
    let wsum_x: f64 = sel().map(|p| p.wx).sum();
    let wsum_y: f64 = sel().map(|p| p.wy).sum();
    if wsum_x <= 0.0 || wsum_y <= 0.0 {
        return Err(MatchError::NotEnoughPoints { needed: 1, got: 0 });
    }
    // Lever arm: weighted radius of gyration of the reference points.
    let wsum = wsum_x + wsum_y;
    let (gx, gy) = (sel().map(|p| p.wx * p.rx).sum::<f64>() / wsum_x, sel().map(|p| p.wy * p.ry).sum::<f64>() / wsum_y);
    let lever_arm = (sel().map(|p| p.wy * (p.rx - gx).powi(2) + p.wx * (p.ry - gy).powi(2)).sum::<f64>() / wsum).sqrt();
    // A single point, or coincident points: translation only.
    let solve_rotation = n_used >= 2 && lever_arm > 0.0;

    let reach = sel().map(|p| (p.rx - cx).hypot(p.ry - cy)).fold(0.0f64, f64::max);
    let (mut phi, mut tpx, mut tpy) = (0.0f64, 0.0f64, 0.0f64); // t' about the centre
    let mut normal = [[0.0; 3]; 3];
    let mut iterations = 0;
    for _ in 0..config.max_iterations.max(1) {
        iterations += 1;
        let (s, c) = phi.sin_cos();
        let mut n = [[0.0; 3]; 3];
        let mut b = [0.0; 3];
        for p in sel() {
            let (ux, uy) = (p.rx - cx, p.ry - cy);
            let (qx, qy) = (c * ux - s * uy, s * ux + c * uy); // rotated about the centre
            let (dx, dy) = (p.mx - (qx + cx + tpx), p.my - (qy + cy + tpy));
            // Jacobian rows: d/dphi, d/dtx, d/dty.
            let jx = [-qy, 1.0, 0.0];
            let jy = [qx, 0.0, 1.0];
            for a in 0..3 {
                for bb in 0..3 {
                    n[a][bb] += p.wx * jx[a] * jx[bb] + p.wy * jy[a] * jy[bb];
                }
                b[a] += p.wx * jx[a] * dx + p.wy * jy[a] * dy;
            }
        }
        normal = n;
        let step = if solve_rotation {
            solve3(&n, &b).ok_or(MatchError::Degenerate)?
        } else {
            [0.0, b[1] / n[1][1], b[2] / n[2][2]]
        };
        phi += step[0];
        tpx += step[1];
        tpy += step[2];
        // Converged when the step moves no point by more than 1e-12 of the configuration's size.
        if step[0].abs() * reach + step[1].abs() + step[2].abs() <= 1e-12 * reach.max(1.0) {
            break;
        }
    }
    // Residuals at the solution.
    let (s, c) = phi.sin_cos();
    let mut residuals = vec![f64::NAN; pairs.len()];
    let (mut chi2, mut sum_r2) = (0.0, 0.0);
    for (i, p) in pairs.iter().enumerate() {
        let (ux, uy) = (p.rx - cx, p.ry - cy);
        let dx = p.mx - (c * ux - s * uy + cx + tpx);
        let dy = p.my - (s * ux + c * uy + cy + tpy);
        if used[i] {
            residuals[i] = (dx * dx + dy * dy).sqrt();
            chi2 += p.wx * dx * dx + p.wy * dy * dy;
            sum_r2 += dx * dx + dy * dy;
        } else {
            residuals[i] = (dx * dx + dy * dy).sqrt();
        }
    }
    let n_par = if solve_rotation { 3 } else { 2 };
    let dof = 2 * n_used as i64 - n_par;
    // Covariance about the centre, then propagated to the origin: t = t' + c - R c.
    let mut cov_c = if solve_rotation {
        invert3(&normal).ok_or(MatchError::Degenerate)?
    } else {
        [[0.0, 0.0, 0.0], [0.0, 1.0 / normal[1][1], 0.0], [0.0, 0.0, 1.0 / normal[2][2]]]
    };
    if !config.weights_are_inverse_variances {
        let s2 = if dof > 0 { chi2 / dof as f64 } else { f64::NAN };
        for row in cov_c.iter_mut() {
            for v in row.iter_mut() {
                *v *= s2;
            }
        }
    }
    let rotation_vif = if solve_rotation {
        invert3(&normal).map(|inv| inv[0][0] * normal[0][0]).unwrap_or(f64::INFINITY)
    } else {
        f64::INFINITY
    };
    // t = t' + c - R c; Jacobian of (phi, tx, ty) w.r.t. (phi, t'x, t'y).
    let (rcx, rcy) = (c * cx - s * cy, s * cx + c * cy);
    let tx = tpx + cx - rcx;
    let ty = tpy + cy - rcy;
    let j = [[1.0, 0.0, 0.0], [rcy, 1.0, 0.0], [-rcx, 0.0, 1.0]];
    let mut covariance = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut v = 0.0;
            for k in 0..3 {
                for l in 0..3 {
                    v += j[a][k] * cov_c[k][l] * j[b][l];
                }
            }
            covariance[a][b] = v;
        }
    }
    Ok(RigidFit {
        rotation_rad: phi,
        tx,
        ty,
        covariance,
        rms: (sum_r2 / n_used as f64).sqrt(),
        residuals,
        used: used.to_vec(),
        rotation_solved: solve_rotation,
        rotation_vif,
        lever_arm,
        iterations,
    })
}

/// A similarity transform `m = s R(phi) r + t` (diagnostics: the scale should be 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimilarityFit {
    /// Scale factor.
    pub scale: f64,
    /// Rotation (radians, counter-clockwise).
    pub rotation_rad: f64,
    /// Translation.
    pub tx: f64,
    /// Translation.
    pub ty: f64,
    /// Rms of the residual lengths.
    pub rms: f64,
}

/// Least-squares similarity transform (exactly linear in `a = s cos, b = s sin, tx, ty`),
/// unit weights. Needs two distinct points.
pub fn fit_similarity(pairs: &[PointPair]) -> Result<SimilarityFit, MatchError> {
    validate(pairs)?;
    if pairs.len() < 2 {
        return Err(MatchError::NotEnoughPoints { needed: 2, got: pairs.len() });
    }
    let n = pairs.len() as f64;
    let (rxm, rym) = (pairs.iter().map(|p| p.rx).sum::<f64>() / n, pairs.iter().map(|p| p.ry).sum::<f64>() / n);
    let (mxm, mym) = (pairs.iter().map(|p| p.mx).sum::<f64>() / n, pairs.iter().map(|p| p.my).sum::<f64>() / n);
    let (mut sxx, mut sa, mut sb) = (0.0, 0.0, 0.0);
    for p in pairs {
        let (ux, uy) = (p.rx - rxm, p.ry - rym);
        let (vx, vy) = (p.mx - mxm, p.my - mym);
        sxx += ux * ux + uy * uy;
        sa += ux * vx + uy * vy;
        sb += ux * vy - uy * vx;
    }
    if sxx <= 0.0 {
        return Err(MatchError::Degenerate);
    }
    let (a, b) = (sa / sxx, sb / sxx);
    let tx = mxm - (a * rxm - b * rym);
    let ty = mym - (b * rxm + a * rym);
    let rms = (pairs
        .iter()
        .map(|p| (p.mx - (a * p.rx - b * p.ry + tx)).powi(2) + (p.my - (b * p.rx + a * p.ry + ty)).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(SimilarityFit { scale: (a * a + b * b).sqrt(), rotation_rad: b.atan2(a), tx, ty, rms })
}
