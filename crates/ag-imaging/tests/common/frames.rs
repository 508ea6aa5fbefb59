//! Seeded synthetic AG frames with known truth (issue 3's acceptance frames): 1072 x 977 px,
//! Moffat beta 2.5 PSF of FWHM 3.5 px, bias 1000 ADU, read noise 5 ADU, sky 50 ADU/px, gain 1,
//! stars from peak SNR 5 to saturation at 65535.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};

pub const NX: usize = 1072;
pub const NY: usize = 977;
pub const BIAS: f32 = 1000.0;
pub const READ_NOISE: f64 = 5.0;
pub const SKY: f64 = 50.0;
pub const FWHM: f64 = 3.5;
pub const BETA: f64 = 2.5;
pub const SATURATION: f32 = 65535.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    Sparse,
    Typical,
    Crowded,
    /// Typical, with bright columns, bad and hot pixels, and flat-field structure.
    Lifu,
    /// Eight 21 px fibre images, one star each; bias only outside the fibres.
    Mos,
}

#[derive(Debug, Clone, Copy)]
pub struct Truth {
    pub x: f64,
    pub y: f64,
    pub flux: f64,
    pub peak: f64,
    pub peak_snr: f64,
}

pub struct Frame {
    pub data: Vec<f32>,
    pub mask: Vec<bool>,
    pub truth: Vec<Truth>,
    /// Fibre centres and radius for the MOS kind.
    pub fibres: Vec<(f64, f64, f64)>,
}

fn alpha() -> f64 {
    FWHM / (2.0 * (2f64.powf(1.0 / BETA) - 1.0).sqrt())
}

/// Peak (ADU above sky) of a star of unit flux.
pub fn peak_per_flux() -> f64 {
    let a = alpha();
    (BETA - 1.0) / (std::f64::consts::PI * a * a)
}

/// Add a Moffat star of total `flux` at (x, y), integrated over pixels with 5 x 5 subsamples.
pub fn add_star(img: &mut [f64], x: f64, y: f64, flux: f64) {
    let a2 = alpha() * alpha();
    let norm = flux * (BETA - 1.0) / (std::f64::consts::PI * a2);
    let r = if flux * peak_per_flux() > 2000.0 { 40 } else { 18 };
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for py in (cy - r).max(0)..=(cy + r).min(NY as i64 - 1) {
        for px in (cx - r).max(0)..=(cx + r).min(NX as i64 - 1) {
            let near = (px - cx).abs() <= 3 && (py - cy).abs() <= 3;
            let ns = if near { 5 } else { 1 };
            let mut s = 0.0;
            for sy in 0..ns {
                for sx in 0..ns {
                    let dx = px as f64 - 0.5 + (sx as f64 + 0.5) / ns as f64 - x;
                    let dy = py as f64 - 0.5 + (sy as f64 + 0.5) / ns as f64 - y;
                    s += (1.0 + (dx * dx + dy * dy) / a2).powf(-BETA);
                }
            }
            img[py as usize * NX + px as usize] += norm * s / (ns * ns) as f64;
        }
    }
}

/// Peak for a given peak SNR (gain 1): peak^2 = snr^2 (peak + sky + rn^2).
fn peak_for_snr(snr: f64) -> f64 {
    let b = SKY + READ_NOISE * READ_NOISE;
    let s2 = snr * snr;
    (s2 + (s2 * s2 + 4.0 * s2 * b).sqrt()) / 2.0
}

pub fn make(kind: Kind, seed: u64) -> Frame {
    let mut rng = ChaCha20Rng::seed_from_u64(seed ^ ((kind as u64 + 1) << 40));
    let mut img = vec![0.0f64; NX * NY];
    let mut truth = Vec::new();
    let mut fibres = Vec::new();
    let n_stars = match kind {
        Kind::Sparse => 5,
        Kind::Typical | Kind::Lifu => 40,
        Kind::Crowded => 400,
        Kind::Mos => 8,
    };
    // Peak SNR log-uniform from 5 to 400 (the top ones saturate).
    let place = |x: f64, y: f64, rng: &mut ChaCha20Rng, img: &mut [f64], truth: &mut Vec<Truth>| {
        let snr = (rng.gen_range(5f64.ln()..400f64.ln())).exp();
        let peak = peak_for_snr(snr);
        let flux = peak / peak_per_flux();
        add_star(img, x, y, flux);
        truth.push(Truth { x, y, flux, peak, peak_snr: snr });
    };
    if kind == Kind::Mos {
        let r = 270.0 / 13.0 / 2.0;
        for j in 0..2 {
            for i in 0..4 {
                let (fx, fy) = (190.5 + 230.0 * i as f64, 373.0 + 230.0 * j as f64);
                fibres.push((fx, fy, r));
                let (sx, sy) = (fx + rng.gen_range(-3.0..3.0), fy + rng.gen_range(-3.0..3.0));
                place(sx, sy, &mut rng, &mut img, &mut truth);
            }
        }
    } else {
        for _ in 0..n_stars {
            let (x, y) = (rng.gen_range(8.0..NX as f64 - 8.0), rng.gen_range(8.0..NY as f64 - 8.0));
            place(x, y, &mut rng, &mut img, &mut truth);
        }
    }
    let mut mask = vec![false; NX * NY];
    // Sky (only inside fibres for MOS) and flat field.
    for y in 0..NY {
        for x in 0..NX {
            let i = y * NX + x;
            let sky_here = if kind == Kind::Mos {
                if fibres.iter().any(|&(fx, fy, r)| (x as f64 - fx).powi(2) + (y as f64 - fy).powi(2) <= r * r) {
                    SKY
                } else {
                    img[i] = 0.0;
                    0.0
                }
            } else {
                SKY
            };
            let flat = if kind == Kind::Lifu {
                // A 6 % gradient, a 2 % ripple and two dust donuts.
                let g = 1.0 + 0.06 * (x as f64 / NX as f64 - 0.5) + 0.02 * (y as f64 / 90.0).sin();
                let d1 = ((x as f64 - 300.0).hypot(y as f64 - 700.0) - 14.0).abs() < 3.0;
                let d2 = ((x as f64 - 800.0).hypot(y as f64 - 200.0) - 18.0).abs() < 3.0;
                g * if d1 || d2 { 0.97 } else { 1.0 }
            } else {
                1.0
            };
            img[i] = (img[i] + sky_here) * flat;
        }
    }
    let normal = Normal::new(0.0, 1.0).unwrap();
    let mut data: Vec<f32> = img
        .iter()
        .map(|&e| {
            let v = BIAS as f64 + e + normal.sample(&mut rng) * (e.max(0.0) + READ_NOISE * READ_NOISE).sqrt();
            v.clamp(0.0, SATURATION as f64) as f32
        })
        .collect();
    if kind == Kind::Lifu {
        // Two bright columns (the first known from the mask, the second not), 30 bad pixels
        // (masked, dead or hot), and 20 unmasked hot pixels.
        for (col, add) in [(217usize, 400.0f32), (655, 120.0)] {
            for y in 0..NY {
                data[y * NX + col] = (data[y * NX + col] + add).min(SATURATION);
                if col == 217 {
                    mask[y * NX + col] = true;
                }
            }
        }
        for k in 0..50 {
            let (x, y) = (rng.gen_range(2..NX - 2), rng.gen_range(2..NY - 2));
            data[y * NX + x] = if k % 2 == 0 { 30000.0 } else { 0.0 };
            if k < 30 {
                mask[y * NX + x] = true;
            }
        }
    }
    Frame { data, mask, truth, fibres }
}

/// Match detections to truth within `radius` px: for each truth star the nearest detection.
pub fn associate(truth: &[Truth], det: &[(f64, f64)], radius: f64) -> Vec<Option<usize>> {
    let mut used = vec![false; det.len()];
    let mut order: Vec<usize> = (0..truth.len()).collect();
    order.sort_by(|&a, &b| truth[b].flux.total_cmp(&truth[a].flux));
    let mut out = vec![None; truth.len()];
    for i in order {
        let mut best = None;
        let mut bd = radius;
        for (j, d) in det.iter().enumerate() {
            if used[j] {
                continue;
            }
            let dd = (d.0 - truth[i].x).hypot(d.1 - truth[i].y);
            if dd < bd {
                bd = dd;
                best = Some(j);
            }
        }
        if let Some(j) = best {
            used[j] = true;
            out[i] = Some(j);
        }
    }
    out
}
