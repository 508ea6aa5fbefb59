//! Fast standard-normal deviates for the camera's per-pixel noise: the Marsaglia-Tsang
//! ziggurat (J. Stat. Softw. 5(8), 2000) with 128 layers, exact (the tails and wedges are
//! sampled by rejection, not approximated). Each deviate takes one 64-bit random number: the
//! value from its upper 32 bits, the layer from 7 separate low bits, which avoids the original's
//! known correlation between layer and value (Leong et al., J. Stat. Softw. 12(7), 2005).

use std::sync::OnceLock;

use rand::{Rng, RngCore, SeedableRng};

struct Tables {
    k: [u32; 128],
    w: [f32; 128],
    f: [f32; 128],
}

const R: f64 = 3.442_619_855_899;

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| {
        let m1 = 2_147_483_648.0f64;
        let vn = 9.912_563_035_262_17e-3f64;
        let (mut dn, mut tn) = (R, R);
        let q = vn / (-0.5 * dn * dn).exp();
        let mut k = [0u32; 128];
        let mut w = [0f32; 128];
        let mut f = [0f32; 128];
        k[0] = ((dn / q) * m1) as u32;
        k[1] = 0;
        w[0] = (q / m1) as f32;
        w[127] = (dn / m1) as f32;
        f[0] = 1.0;
        f[127] = (-0.5 * dn * dn).exp() as f32;
        for i in (1..=126).rev() {
            dn = (-2.0 * (vn / dn + (-0.5 * dn * dn).exp()).ln()).sqrt();
            k[i + 1] = ((dn / tn) * m1) as u32;
            tn = dn;
            f[i] = (-0.5 * dn * dn).exp() as f32;
            w[i] = (dn / m1) as f32;
        }
        Tables { k, w, f }
    })
}

/// A standard-normal deviate.
#[inline]
pub fn standard_normal<G: RngCore>(rng: &mut G) -> f32 {
    let t = tables();
    loop {
        let u = rng.next_u64();
        let hz = (u >> 32) as u32 as i32;
        let iz = (u & 127) as usize;
        if hz.unsigned_abs() < t.k[iz] {
            return hz as f32 * t.w[iz];
        }
        let x = hz as f32 * t.w[iz];
        if iz == 0 {
            // The tail beyond R (Marsaglia's method).
            loop {
                let a: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
                let b: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
                let xt = -a.ln() / R;
                let yt = -b.ln();
                if yt + yt >= xt * xt {
                    return if hz > 0 { (R + xt) as f32 } else { -(R + xt) as f32 };
                }
            }
        }
        // The wedge between layers: accept under the density.
        let uni: f32 = rng.gen();
        if t.f[iz] + uni * (t.f[iz - 1] - t.f[iz]) < (-0.5 * x * x).exp() {
            return x;
        }
    }
}

/// Entries in the table behind [`fill_row`] (4 MiB of f32).
const TABLE_LEN: usize = 1 << 20;

/// 2^20 standard-normal deviates from the ziggurat, drawn once with a fixed seed and rescaled to
/// exactly zero mean and unit variance.
fn normal_table() -> &'static [f32] {
    static T: OnceLock<Vec<f32>> = OnceLock::new();
    T.get_or_init(|| {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(0x05EE_D0F7_AB1E);
        let mut t: Vec<f64> = (0..TABLE_LEN).map(|_| standard_normal(&mut rng) as f64).collect();
        let n = t.len() as f64;
        let mean = t.iter().sum::<f64>() / n;
        let sd = (t.iter().map(|z| (z - mean) * (z - mean)).sum::<f64>() / n).sqrt();
        t.iter_mut().for_each(|z| *z = (*z - mean) / sd);
        t.into_iter().map(|z| z as f32).collect()
    })
}

/// Fill `out` with standard-normal deviates for one image row, about ten times faster than
/// drawing each from the ziggurat (the camera's noise was half of a closed-loop simulation).
///
/// Each value is `(a[i] + b[i]) / sqrt 2`, where `a` and `b` are runs of the fixed table starting at
/// two offsets drawn from `seed`: the sum of two independent standard normals over sqrt 2 is an
/// exact standard normal, and the loop vectorises. A row repeats another row's values only if
/// both offsets differ by the same shift, less than the row length: for 1000 rows of 1000
/// pixels, about once in a thousand frames.
pub fn fill_row(seed: u64, out: &mut [f32]) {
    let t = normal_table();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let mut done = 0;
    while done < out.len() {
        let (a, b) = (rng.gen_range(0..TABLE_LEN), rng.gen_range(0..TABLE_LEN));
        let n = (out.len() - done).min(TABLE_LEN - a).min(TABLE_LEN - b);
        sum_runs(&mut out[done..done + n], &t[a..a + n], &t[b..b + n]);
        done += n;
    }
}

/// `out = (a + b) / sqrt 2`, 8 lanes wide where the CPU has AVX2 (the same bits either way).
fn sum_runs(out: &mut [f32], a: &[f32], b: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { sum_runs_avx2(out, a, b) };
        return;
    }
    sum_runs_kernel(out, a, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sum_runs_avx2(out: &mut [f32], a: &[f32], b: &[f32]) {
    sum_runs_kernel(out, a, b);
}

#[inline(always)]
fn sum_runs_kernel(out: &mut [f32], a: &[f32], b: &[f32]) {
    let n = out.len();
    let (a, b) = (&a[..n], &b[..n]);
    for i in 0..n {
        out[i] = (a[i] + b[i]) * std::f32::consts::FRAC_1_SQRT_2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;

    #[test]
    fn moments_and_tails_are_gaussian() {
        let mut rng = SmallRng::seed_from_u64(1);
        let n = 4_000_000;
        let (mut s1, mut s2, mut s4) = (0.0f64, 0.0f64, 0.0f64);
        let (mut t2, mut t3, mut t4) = (0usize, 0usize, 0usize);
        for _ in 0..n {
            let z = standard_normal(&mut rng) as f64;
            s1 += z;
            s2 += z * z;
            s4 += z * z * z * z;
            t2 += (z.abs() > 2.0) as usize;
            t3 += (z.abs() > 3.0) as usize;
            t4 += (z.abs() > 4.0) as usize;
        }
        let nf = n as f64;
        // Standard errors: mean 1/sqrt(n) = 5e-4, variance sqrt(2/n) = 7e-4, kurtosis sqrt(96/n) = 5e-3.
        assert!((s1 / nf).abs() < 3e-3, "mean {}", s1 / nf);
        assert!((s2 / nf - 1.0).abs() < 4e-3, "variance {}", s2 / nf);
        assert!((s4 / nf - 3.0).abs() < 0.03, "fourth moment {}", s4 / nf);
        // Two-sided tail probabilities erfc(k / sqrt 2): 4.550e-2, 2.700e-3, 6.334e-5; tolerances
        // of 5 binomial sigma.
        for (count, p) in [(t2, 4.550_026e-2), (t3, 2.699_796e-3), (t4, 6.334_248e-5)] {
            let expected = p * nf;
            assert!((count as f64 - expected).abs() < 5.0 * expected.sqrt(), "{count} vs {expected}");
        }
    }

    #[test]
    fn table_rows_are_gaussian_and_independent_of_each_other() {
        // Moments and tails over 4000 rows of 1000 (4e6 values, the tolerances above).
        let (mut s1, mut s2, mut s4, mut t3) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        let mut row = vec![0f32; 1000];
        let mut prev = vec![0f32; 1000];
        let mut lag0 = 0.0f64;
        for y in 0..4000u64 {
            fill_row(y.wrapping_mul(0x9E37_79B9_7F4A_7C15), &mut row);
            for (&z, &p) in row.iter().zip(&prev) {
                let z = z as f64;
                s1 += z;
                s2 += z * z;
                s4 += z * z * z * z;
                t3 += (z.abs() > 3.0) as usize;
                lag0 += z * p as f64;
            }
            prev.copy_from_slice(&row);
        }
        let nf = 4.0e6;
        assert!((s1 / nf).abs() < 3e-3, "mean {}", s1 / nf);
        assert!((s2 / nf - 1.0).abs() < 4e-3, "variance {}", s2 / nf);
        assert!((s4 / nf - 3.0).abs() < 0.03, "fourth moment {}", s4 / nf);
        let expected = 2.699_796e-3 * nf;
        assert!((t3 as f64 - expected).abs() < 5.0 * expected.sqrt(), "{t3} vs {expected}");
        // Neighbouring rows uncorrelated: standard error 1/sqrt(n) = 5e-4.
        assert!((lag0 / nf).abs() < 3e-3, "row-to-row correlation {}", lag0 / nf);
        // Within a row, neighbouring pixels uncorrelated.
        fill_row(7, &mut row);
        let lag1: f64 = row.windows(2).map(|w| w[0] as f64 * w[1] as f64).sum::<f64>() / 999.0;
        assert!(lag1.abs() < 0.13, "pixel-to-pixel correlation {lag1}");
        // Deterministic per seed; different seeds differ.
        let mut again = vec![0f32; 1000];
        fill_row(7, &mut again);
        assert_eq!(row, again);
        fill_row(8, &mut again);
        assert_ne!(row, again);
        // Rows longer than the table wrap without panicking.
        let mut long = vec![0f32; TABLE_LEN + 17];
        fill_row(3, &mut long);
        assert!(long.iter().all(|z| z.is_finite()));
    }
}
