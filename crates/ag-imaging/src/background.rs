//! Bias and sky.
//!
//! - Bias ([`Level`]): the sigma-clipped median of the pixels outside the regions of interest
//!   (the overscan columns for LIFU, everything outside the fibres for MOS) and its standard
//!   deviation, taken by the detector (`detect`).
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

/// The coarse background mesh: a level and a sigma per box (3x3 median filtered), and the
/// global sigma. Full-resolution levels are produced a row at a time ([`Mesh::level_row`]),
/// so a detector never needs a full-frame background map.
#[derive(Debug, Clone)]
pub struct Mesh {
    nx: usize,
    ny: usize,
    mx: usize,
    my: usize,
    box_size: usize,
    levels: Vec<f32>,
    /// 0.0, 1.0, ... nx - 1 as f32 (so the interpolation loop vectorises without conversions).
    xf: Vec<f32>,
    /// Noise per box.
    pub sigma_mesh: Vec<f32>,
    /// Global noise (median of the box sigmas).
    pub sigma: f32,
}

impl Mesh {
    /// Estimate the mesh of an image (pixels where `mask` is true are ignored).
    pub fn estimate(data: &[f32], nx: usize, ny: usize, box_size: usize, mask: Option<&[bool]>) -> Option<Mesh> {
        let b = box_size.max(8);
        let (mx, my) = (nx.div_ceil(b), ny.div_ceil(b));
        let mut lev = vec![f32::NAN; mx * my];
        let mut sig = vec![f32::NAN; mx * my];
        let mut buf = Vec::with_capacity(b * b);
        // Every fourth pixel in x and y (256 of a 64 px box): enough for a clipped median
        // (standard error 0.08 sigma, halved by the 3x3 mesh filter) at a sixteenth of the cost.
        let stride = (b / 16).max(1);
        for j in 0..my {
            for i in 0..mx {
                buf.clear();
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
        Some(Mesh {
            nx,
            ny,
            mx,
            my,
            box_size: b,
            levels: median3(&lev, mx, my),
            xf: (0..nx).map(|x| x as f32).collect(),
            sigma_mesh: median3(&sig, mx, my),
            sigma: gsig,
        })
    }

    /// The full-resolution background map (row-major), for display and diagnostics; the
    /// detector itself only ever needs a row at a time.
    pub fn level_map(&self) -> Vec<f32> {
        let mut level = vec![0.0f32; self.nx * self.ny];
        for (y, row) in level.chunks_exact_mut(self.nx).enumerate() {
            self.level_row(y, row);
        }
        level
    }

    /// Median of the box levels.
    pub fn median_level(&self) -> f32 {
        let mut v = self.levels.clone();
        median_in_place(&mut v)
    }

    /// Centre of box k along an axis of n pixels.
    fn centre(&self, k: usize, n: usize) -> f32 {
        let b = self.box_size;
        ((k * b) as f32 + ((k + 1) * b).min(n) as f32) / 2.0 - 0.5
    }

    /// The background of row `y`, bilinear between box centres (constant beyond the outer
    /// centres), written into `out` (length nx).
    #[inline(always)]
    pub fn level_row(&self, y: usize, out: &mut [f32]) {
        let (mx, my) = (self.mx, self.my);
        // Along y: the two mesh rows around y and the weight.
        let yf = y as f32;
        let (j0, j1, fy) = if my == 1 || yf <= self.centre(0, self.ny) {
            (0, 0, 0.0)
        } else if yf >= self.centre(my - 1, self.ny) {
            (my - 1, my - 1, 0.0)
        } else {
            let mut k = 0;
            while k + 1 < my - 1 && self.centre(k + 1, self.ny) <= yf {
                k += 1;
            }
            let (c0, c1) = (self.centre(k, self.ny), self.centre(k + 1, self.ny));
            (k, k + 1, (yf - c0) / (c1 - c0))
        };
        let m = |i: usize| self.levels[j0 * mx + i] * (1.0 - fy) + self.levels[j1 * mx + i] * fy;
        // Along x: constant to the first centre, linear segments, constant after the last.
        let first = (self.centre(0, self.nx).max(0.0) as usize + 1).min(self.nx);
        out[..first].fill(m(0));
        let mut x = first;
        for k in 0..mx.saturating_sub(1) {
            let (c0, c1) = (self.centre(k, self.nx), self.centre(k + 1, self.nx));
            let end = ((c1.floor() as usize) + 1).min(self.nx);
            let (a, bb) = (m(k), m(k + 1));
            let slope = (bb - a) / (c1 - c0);
            for (o, &xf) in out[x..end].iter_mut().zip(&self.xf[x..end]) {
                *o = a + (xf - c0) * slope;
            }
            x = end;
        }
        out[x..].fill(m(mx - 1));
    }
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
