//! Bias and sky.
//!
//! - Bias: the sigma-clipped median of the pixels outside the regions of interest (the overscan
//!   columns for LIFU, everything outside the fibres for MOS), with its standard deviation.
//! - LIFU sky: a coarse mesh (boxes of `box_size` pixels), the sigma-clipped median and
//!   standard deviation in each box, a 3x3 median filter over the mesh (so one bright star or a
//!   bad column does not raise its box), and bilinear interpolation between box centres; smooth
//!   gradients and flat-field structure larger than a box therefore create no false sources.
//! - MOS sky: per fibre, by the caller, with `sigma_clipped_stats` on the fibre's pixels with the
//!   star masked.

use crate::stats::{median_in_place, sigma_clipped_stats};

/// A level and its noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Level {
    /// Sigma-clipped median.
    pub level: f32,
    /// Standard deviation about it.
    pub sigma: f32,
}

/// Bias from the pixels for which `select(x, y)` is true.
pub fn bias_from(data: &[f32], nx: usize, select: impl Fn(usize, usize) -> bool) -> Option<Level> {
    let mut v = Vec::new();
    for (i, &p) in data.iter().enumerate() {
        if select(i % nx, i / nx) {
            v.push(p);
        }
    }
    sigma_clipped_stats(&mut v, 3.0).map(|(level, sigma)| Level { level, sigma })
}

/// A background map: level per pixel (interpolated from a mesh) and the noise.
#[derive(Debug, Clone)]
pub struct Background {
    /// Background level per pixel.
    pub level: Vec<f32>,
    /// Global background noise (median of the mesh sigmas).
    pub sigma: f32,
    /// Noise per mesh box, row-major (`mesh_nx` boxes per row).
    pub sigma_mesh: Vec<f32>,
    /// Boxes per mesh row.
    pub mesh_nx: usize,
    /// Box size (px).
    pub box_size: usize,
}

/// Estimate the background of an image with a mesh of `box_size` boxes. Pixels where `mask` is
/// true are ignored. `None` if the image has no finite unmasked pixels.
pub fn mesh_background(
    data: &[f32],
    nx: usize,
    ny: usize,
    box_size: usize,
    mask: Option<&[bool]>,
) -> Option<Background> {
    let mut level = Vec::new();
    let (sigma, sigma_mesh, mesh_nx, box_size) = mesh_background_into(data, nx, ny, box_size, mask, &mut level)?;
    Some(Background { level, sigma, sigma_mesh, mesh_nx, box_size })
}

/// As [`mesh_background`], writing the level map into `level` (reused between frames) and
/// returning (sigma, sigma per box, boxes per row, box size).
pub fn mesh_background_into(
    data: &[f32],
    nx: usize,
    ny: usize,
    box_size: usize,
    mask: Option<&[bool]>,
    level: &mut Vec<f32>,
) -> Option<(f32, Vec<f32>, usize, usize)> {
    let b = box_size.max(8);
    let (mx, my) = (nx.div_ceil(b), ny.div_ceil(b));
    let mut lev = vec![f32::NAN; mx * my];
    let mut sig = vec![f32::NAN; mx * my];
    let mut buf = Vec::with_capacity(b * b);
    for j in 0..my {
        for i in 0..mx {
            buf.clear();
            // Every third pixel in x and y (441 of a 64 px box): plenty for a clipped median
            // (standard error 0.06 sigma before the 3x3 mesh filter) at a ninth of the cost.
            let stride = (b / 21).max(1);
            for y in (j * b..((j + 1) * b).min(ny)).step_by(stride) {
                let row = &data[y * nx..(y + 1) * nx];
                let mrow = mask.map(|m| &m[y * nx..(y + 1) * nx]);
                for x in (i * b..((i + 1) * b).min(nx)).step_by(stride) {
                    if mrow.is_none_or(|m| !m[x]) {
                        buf.push(row[x]);
                    }
                }
            }
            if buf.len() >= 12 {
                if let Some((m, s)) = sigma_clipped_stats(&mut buf, 3.0) {
                    lev[j * mx + i] = m;
                    sig[j * mx + i] = s;
                }
            }
        }
    }
    // Fill empty boxes from the global median.
    let mut good: Vec<f32> = lev.iter().copied().filter(|v| v.is_finite()).collect();
    if good.is_empty() {
        return None;
    }
    let gmed = median_in_place(&mut good);
    let mut gs: Vec<f32> = sig.iter().copied().filter(|v| v.is_finite()).collect();
    let gsig = median_in_place(&mut gs);
    for (l, s) in lev.iter_mut().zip(sig.iter_mut()) {
        if !l.is_finite() {
            *l = gmed;
            *s = gsig;
        }
    }
    let lev = median3(&lev, mx, my);
    let sig = median3(&sig, mx, my);
    // Bilinear interpolation between box centres.
    let centre = |k: usize, n: usize| -> f32 { ((k * b) as f32 + ((k + 1) * b).min(n) as f32) / 2.0 - 0.5 };
    let interp_axis = |p: usize, m: usize, n: usize| -> (usize, usize, f32) {
        let pf = p as f32;
        if m == 1 || pf <= centre(0, n) {
            return (0, 0, 0.0);
        }
        if pf >= centre(m - 1, n) {
            return (m - 1, m - 1, 0.0);
        }
        let k = ((pf + 0.5) / b as f32 - 0.5).floor().max(0.0) as usize;
        let k = k.min(m - 2);
        let (c0, c1) = (centre(k, n), centre(k + 1, n));
        (k, k + 1, ((pf - c0) / (c1 - c0)).clamp(0.0, 1.0))
    };
    let xs: Vec<(usize, usize, f32)> = (0..nx).map(|x| interp_axis(x, mx, nx)).collect();
    level.resize(nx * ny, 0.0);
    let mut mesh_row = vec![0.0f32; mx];
    for y in 0..ny {
        // Interpolate the mesh along y once per row, then along x per pixel.
        let (j0, j1, fy) = interp_axis(y, my, ny);
        for (i, m) in mesh_row.iter_mut().enumerate() {
            *m = lev[j0 * mx + i] * (1.0 - fy) + lev[j1 * mx + i] * fy;
        }
        let out = &mut level[y * nx..(y + 1) * nx];
        for (o, &(i0, i1, fx)) in out.iter_mut().zip(&xs) {
            *o = mesh_row[i0] * (1.0 - fx) + mesh_row[i1] * fx;
        }
    }
    Some((gsig, sig, mx, b))
}

fn median3(g: &[f32], mx: usize, my: usize) -> Vec<f32> {
    let mut out = g.to_vec();
    let mut w = Vec::with_capacity(9);
    for j in 0..my {
        for i in 0..mx {
            w.clear();
            for dj in -1i64..=1 {
                for di in -1i64..=1 {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a >= 0 && b >= 0 && (a as usize) < mx && (b as usize) < my {
                        w.push(g[b as usize * mx + a as usize]);
                    }
                }
            }
            out[j * mx + i] = median_in_place(&mut w);
        }
    }
    out
}
