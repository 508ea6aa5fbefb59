//! Star counts from a Galactic model: how many stars per square degree are brighter than G in
//! the direction (l, b). The synthetic sky draws its stars from these counts.
//!
//! # The model
//! Stars per square degree brighter than G towards (l, b):
//!
//! `N(<G) = Omega x sum over components c, integral r^2 dr, integral dM  rho_c(r, l, b) phi_c(M) [G(M, r) < G]`
//!
//! - Structure (Juric et al. 2008, ApJ 673, 864, Table 10, bias-corrected values): a thin disc
//!   (scale height 300 pc), a thick disc (900 pc, 12 % of the thin disc at the Sun), an oblate
//!   power-law halo (axis ratio 0.64, index 2.77); the Sun at R0 = 8 kpc in the plane. ADJUSTED
//!   to the Gaia counts: the scale lengths (thin 3500 pc, Bahcall & Soneira's value, for Juric's
//!   2600; thick 4500 for 3600) and the halo's share at the Sun (0.2 % for 0.51 %): with
//!   Juric's values the counts towards the inner Galaxy at |b| = 15-45 deg were up to 2.4 times
//!   Gaia's. Bright stars sit in a thinner disc: the thin disc's
//!   scale height rises from 90 pc for M_V < 2.3 to 300 pc for M_V > 5.1 (Bahcall & Soneira 1980,
//!   ApJS 44, 73, who use 90 and 325 pc).
//! - Luminosity function: Bahcall & Soneira (1980)'s analytic form in M_V,
//!   `phi = n* 10^(beta dM) / (1 + 10^(-(alpha - beta) delta dM))^(1/delta)`, dM = M - M*, with
//!   n* = 4.03e-3 pc^-3 mag^-1, M* = 1.28, alpha = 0.74, beta = 0.04, 1/delta = 3.40, for
//!   -6 <= M_V <= 16.5. The halo is old: it has no main-sequence stars brighter than its turn-off
//!   (M_V < 3.5 keeps one tenth, its giants; ILLUSTRATIVE).
//! - Colours: V - I along the main sequence from M_V (a piecewise-linear run, 0.5 at M_V <= 3 to
//!   3.8 at 16.5, ILLUSTRATIVE), then G - V = -0.0176 - 0.00686 (V - I) - 0.1732 (V - I)^2
//!   (Evans et al. 2018, A&A 616, A4, Table A.2): M dwarfs are a magnitude and more brighter in G
//!   than in V, which is why Gaia counts so many faint stars.
//! - Extinction: a dust disc of scale height 134 pc and scale length 2260 pc (Drimmel & Spergel
//!   2001, ApJ 556, 181) with `EXTINCTION_V_PER_KPC` at the Sun (A_G = 0.83 A_V), integrated
//!   along the line of sight.
//! - `NORMALISATION` scales the whole (ADJUSTED, 1.1): the sky average to G = 20.7 is then within
//!   4 % of Gaia DR3's 1 811 709 771 sources (Gaia Collaboration, Vallenari et al. 2023, A&A 674,
//!   A1) and the G < 10 counts match at the poles.
//!
//! The ADJUSTED values (extinction, scale lengths, halo share, normalisation) were set against the Gaia DR3 counts in
//! `tests/data/gaia_counts.csv` and `gaia_nn_grid.csv` (made by `scripts/gaia_counts.py`);
//! the comparison is a test (`tests/sky.rs`) and BENCHMARKS.md lists it field by field. Without
//! spiral arms, clusters, the bulge or patchy dust the model is smooth: within |b| < 10 deg
//! towards the inner Galaxy it is a rough guide only.

use std::sync::OnceLock;

/// Faintest magnitude of the count grid.
pub const G_GRID_MAX: f64 = 22.0;
/// Brightest magnitude of the count grid.
pub const G_GRID_MIN: f64 = 4.0;
/// Step of the count grid (mag).
pub const G_GRID_STEP: f64 = 0.1;

/// Extinction at the Sun (V mag per kpc): ADJUSTED to the Gaia counts at |b| = 10-20 deg.
pub const EXTINCTION_V_PER_KPC: f64 = 1.0;
/// Dust scale height and length (pc): Drimmel & Spergel (2001, ApJ 556, 181).
const DUST_H_PC: f64 = 134.0;
const DUST_L_PC: f64 = 2260.0;
/// The overall scale: the sky average to G = 20.7 equal to Gaia DR3's.
pub const NORMALISATION: f64 = 1.1;

const R0_PC: f64 = 8000.0;
const THIN_H_FAINT: f64 = 300.0;
const THIN_H_BRIGHT: f64 = 90.0;
const THIN_L: f64 = 3500.0;
const THICK_H: f64 = 900.0;
const THICK_L: f64 = 4500.0;
const THICK_F: f64 = 0.12;
const HALO_F: f64 = 0.002;
const HALO_Q: f64 = 0.64;
const HALO_N: f64 = 2.77;

/// Luminosity-function grid in M_V.
const M_MIN: f64 = -6.0;
const M_MAX: f64 = 16.5;
const M_STEP: f64 = 0.1;

/// Bahcall & Soneira (1980) luminosity function (stars pc^-3 mag^-1) at M_V.
pub fn luminosity_function(m_v: f64) -> f64 {
    let (n_star, m_star, alpha, beta, inv_delta) = (4.03e-3, 1.28, 0.74, 0.04, 3.40);
    let dm = m_v - m_star;
    let delta = 1.0 / inv_delta;
    n_star * 10f64.powf(beta * dm) / (1.0 + 10f64.powf(-(alpha - beta) * delta * dm)).powf(inv_delta)
}

/// V - I along the main sequence at M_V (ILLUSTRATIVE run through typical dwarfs: the Sun
/// M_V 4.8 at 0.70, K5 V 7.3 at 1.4, M0 V 9.0 at 1.8, M4 V 12.5 at 2.7, M6 V 16 at 3.7).
fn v_minus_i(m_v: f64) -> f64 {
    const RUN: [(f64, f64); 6] = [(3.0, 0.5), (4.8, 0.7), (7.3, 1.4), (9.0, 1.8), (12.5, 2.7), (16.5, 3.8)];
    if m_v <= RUN[0].0 {
        return RUN[0].1;
    }
    for w in RUN.windows(2) {
        if m_v <= w[1].0 {
            return w[0].1 + (w[1].1 - w[0].1) * (m_v - w[0].0) / (w[1].0 - w[0].0);
        }
    }
    RUN[RUN.len() - 1].1
}

/// G - V from V - I (Evans et al. 2018, Table A.2).
fn g_minus_v(vi: f64) -> f64 {
    -0.01760 - 0.006860 * vi - 0.1732 * vi * vi
}

/// One luminosity bin: M_G, and the stars per pc^3 in each component at the Sun.
struct Bin {
    m_g: f64,
    thin: f64,
    /// Index into the thin disc's scale heights ([`Bins::heights`]).
    h: usize,
    thick: f64,
    halo: f64,
}

/// The luminosity bins and the distinct thin-disc scale heights they use (the exponentials are
/// taken once per height and distance, not once per bin).
struct Bins {
    bins: Vec<Bin>,
    heights: Vec<f64>,
}

fn bins() -> &'static Bins {
    static BINS: OnceLock<Bins> = OnceLock::new();
    BINS.get_or_init(|| {
        let n = ((M_MAX - M_MIN) / M_STEP).round() as usize;
        let mut heights: Vec<f64> = Vec::new();
        let bins = (0..n)
            .map(|k| {
                let m_v = M_MIN + (k as f64 + 0.5) * M_STEP;
                let phi = luminosity_function(m_v) * M_STEP * NORMALISATION;
                let thin_h =
                    THIN_H_BRIGHT + (THIN_H_FAINT - THIN_H_BRIGHT) * ((m_v - 2.3) / (5.1 - 2.3)).clamp(0.0, 1.0);
                let h = match heights.iter().position(|&x| (x - thin_h).abs() < 1e-9) {
                    Some(i) => i,
                    None => {
                        heights.push(thin_h);
                        heights.len() - 1
                    }
                };
                let halo_bright = if m_v < 3.5 { 0.1 } else { 1.0 };
                Bin {
                    m_g: m_v + g_minus_v(v_minus_i(m_v)),
                    thin: phi,
                    h,
                    thick: phi * THICK_F,
                    halo: phi * HALO_F * halo_bright,
                }
            })
            .collect();
        Bins { bins, heights }
    })
}

/// Number of magnitudes on the count grid.
pub fn grid_len() -> usize {
    ((G_GRID_MAX - G_GRID_MIN) / G_GRID_STEP).round() as usize + 1
}

/// Cumulative counts per square degree towards Galactic (l, b) (deg) at the grid magnitudes
/// `G_GRID_MIN + k G_GRID_STEP`, k = 0 .. grid_len(): stars brighter than each (those brighter
/// than G_GRID_MIN included in the first).
pub fn cumulative_counts(l_deg: f64, b_deg: f64) -> Vec<f64> {
    let n_grid = grid_len();
    let mut hist = vec![0.0; n_grid];
    let (l, b) = (l_deg.to_radians(), b_deg.to_radians());
    let (cb, sb, cl) = (b.cos(), b.sin(), l.cos());
    let omega = (std::f64::consts::PI / 180.0).powi(2);
    // Distances log-spaced from 5 pc to 150 kpc; the extinction accumulated along the way.
    let steps = 260;
    let (ln0, ln1) = (5f64.ln(), 150_000f64.ln());
    let dln = (ln1 - ln0) / steps as f64;
    let mut a_v = 0.0;
    let mut prev_r = 0.0;
    let table = bins();
    let mut vertical = Vec::with_capacity(table.heights.len());
    for s in 0..steps {
        let r = (ln0 + (s as f64 + 0.5) * dln).exp();
        let z = r * sb;
        let d = r * cb;
        let rg = (R0_PC * R0_PC + d * d - 2.0 * R0_PC * d * cl).max(0.0).sqrt();
        a_v += dust_v_per_pc(z, rg) * (r - prev_r);
        prev_r = r;
        let thick = (-(z.abs()) / THICK_H - (rg - R0_PC) / THICK_L).exp();
        let halo = (R0_PC / (rg * rg + (z / HALO_Q).powi(2)).sqrt().max(100.0)).powf(HALO_N);
        let thin_radial = (-(rg - R0_PC) / THIN_L).exp();
        // Stars in the shell: r^2 dr Omega (dr = r dln).
        let vol = omega * r * r * r * dln;
        let modulus = 5.0 * (r / 10.0).log10() + 0.83 * a_v;
        vertical.clear();
        vertical.extend(table.heights.iter().map(|h| thin_radial * (-(z.abs()) / h).exp()));
        for bin in &table.bins {
            let g = bin.m_g + modulus;
            if g > G_GRID_MAX {
                continue;
            }
            let rho = bin.thin * vertical[bin.h] + bin.thick * thick + bin.halo * halo;
            let k = ceil_index((g - G_GRID_MIN) / G_GRID_STEP);
            hist[k.min(n_grid - 1)] += rho * vol;
        }
    }
    let mut acc = 0.0;
    for h in hist.iter_mut() {
        acc += *h;
        *h = acc;
    }
    hist
}

/// `t.ceil().max(0.0) as usize` without the library's `ceil`, which this target (no SSE4.1)
/// computes in software: it was a third of the count grid's time.
fn ceil_index(t: f64) -> usize {
    if t.is_nan() || t <= 0.0 {
        return 0;
    }
    let f = t as usize;
    if (f as f64) < t {
        f + 1
    } else {
        f
    }
}

/// Dust extinction in V per parsec at height `z_pc` and Galactocentric radius `rg_pc`.
fn dust_v_per_pc(z_pc: f64, rg_pc: f64) -> f64 {
    EXTINCTION_V_PER_KPC / 1000.0 * (-(z_pc.abs()) / DUST_H_PC - (rg_pc - R0_PC) / DUST_L_PC).exp()
}

/// The whole Galaxy's extinction in G (mag) towards Galactic (l, b) (deg): the model's dust
/// integrated to 150 kpc, what a background galaxy shines through.
pub fn extinction_g_through(l_deg: f64, b_deg: f64) -> f64 {
    let (l, b) = (l_deg.to_radians(), b_deg.to_radians());
    let (cb, sb, cl) = (b.cos(), b.sin(), l.cos());
    let steps = 2000;
    let (ln0, ln1) = (1f64.ln(), 150_000f64.ln());
    let dln = (ln1 - ln0) / steps as f64;
    let mut a_v = 0.0;
    let mut prev_r = 0.0;
    for s in 0..steps {
        let r = (ln0 + (s as f64 + 0.5) * dln).exp();
        let (z, d) = (r * sb, r * cb);
        let rg = (R0_PC * R0_PC + d * d - 2.0 * R0_PC * d * cl).max(0.0).sqrt();
        a_v += dust_v_per_pc(z, rg) * (r - prev_r);
        prev_r = r;
    }
    0.83 * a_v
}

/// Stars per square degree brighter than `g` towards Galactic (l, b) (deg), interpolated in
/// log N on the grid.
pub fn density_lb(l_deg: f64, b_deg: f64, g: f64) -> f64 {
    interpolate(&cumulative_counts(l_deg, b_deg), g)
}

/// The value of a cumulative count grid at `g` (log-linear between grid points).
pub fn interpolate(grid: &[f64], g: f64) -> f64 {
    let x = ((g - G_GRID_MIN) / G_GRID_STEP).clamp(0.0, (grid.len() - 1) as f64);
    let k = (x.floor() as usize).min(grid.len().saturating_sub(2));
    let f = x - k as f64;
    let (a, b) = (grid[k].max(1e-300), grid[k + 1].max(1e-300));
    (a.ln() + f * (b.ln() - a.ln())).exp()
}

/// Galactic longitude and latitude (deg) of an ICRS direction (deg), with the IAU rotation (as
/// SOFA icrs2g).
pub fn galactic_deg(ra_deg: f64, dec_deg: f64) -> (f64, f64) {
    const R: [[f64; 3]; 3] = [
        [-0.054_875_560_416_215_37, -0.873_437_090_234_885, -0.483_835_015_548_713_2],
        [0.494_109_427_875_583_7, -0.444_829_629_960_011_2, 0.746_982_244_497_219],
        [-0.867_666_149_019_004_7, -0.198_076_373_431_201_53, 0.455_983_776_175_066_9],
    ];
    let (a, d) = (ra_deg.to_radians(), dec_deg.to_radians());
    let v = [d.cos() * a.cos(), d.cos() * a.sin(), d.sin()];
    let g: Vec<f64> = R.iter().map(|row| row[0] * v[0] + row[1] * v[1] + row[2] * v[2]).collect();
    let l = g[1].atan2(g[0]).to_degrees().rem_euclid(360.0);
    (l, g[2].clamp(-1.0, 1.0).asin().to_degrees())
}

#[cfg(test)]
mod tests {
    use super::ceil_index;

    /// The grid index is the library's ceiling, clamped at zero, on the grid's own values
    /// (whole and fractional steps, signed zeros, below the grid, NaN).
    #[test]
    fn ceil_index_is_the_clamped_ceiling() {
        let mut values = vec![0.0, -0.0, -1.5, f64::NAN, 179.999_999_999, 180.0, 1e-300, 0.1, 0.9, 1.0];
        values.extend((0..20_000).map(|i| (i as f64 - 1000.0) * 0.013_7));
        values.extend((0..200).map(|i| ((4.0 + i as f64 * 0.1) - 4.0) / 0.1));
        for t in values {
            assert_eq!(ceil_index(t), t.ceil().max(0.0) as usize, "{t}");
        }
    }
}
