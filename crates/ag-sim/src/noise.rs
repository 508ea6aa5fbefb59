//! Fast standard-normal deviates for the camera's per-pixel noise: the Marsaglia-Tsang
//! ziggurat (J. Stat. Softw. 5(8), 2000) with 128 layers, exact (the tails and wedges are
//! sampled by rejection, not approximated). Each deviate takes one 64-bit random number: the
//! value from its upper 32 bits, the layer from 7 separate low bits, which avoids the original's
//! known correlation between layer and value (Leong et al., J. Stat. Softw. 12(7), 2005).

use std::sync::OnceLock;

use rand::{Rng, RngCore};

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
}
