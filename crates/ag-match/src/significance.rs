//! False-alarm probabilities for candidate matches.
//!
//! A candidate transform "explains" k of n measured stars when k of them land within the match
//! radius `eps` of a reference star. For a transform drawn at random, each measured star has a
//! chance `p = 1 - exp(-rho pi eps^2)` of such a coincidence (rho: reference-star density), so the
//! count is Binomial(n, p). A matcher that searches `h` independent hypotheses (the volume of its
//! search space over the volume of one resolution element) finds a chance solution with at least
//! k matches with probability at most `h * P(X >= k)`: that bound is the false-alarm probability.

/// P(X >= k) for X ~ Binomial(n, p), summed in log space (stable for tiny p and large n).
pub(crate) fn binomial_tail(n: usize, k: usize, p: f64) -> f64 {
    if k == 0 {
        return 1.0;
    }
    if k > n || p <= 0.0 {
        return 0.0;
    }
    if p >= 1.0 {
        return 1.0;
    }
    let (lp, lq) = (p.ln(), (-p).ln_1p());
    let ln_choose = |n: usize, k: usize| -> f64 {
        ln_gamma(n as f64 + 1.0) - ln_gamma(k as f64 + 1.0) - ln_gamma((n - k) as f64 + 1.0)
    };
    let mut total = 0.0;
    for j in k..=n {
        let term = (ln_choose(n, j) + j as f64 * lp + (n - j) as f64 * lq).exp();
        total += term;
        if term < total * 1e-17 {
            break;
        }
    }
    total.min(1.0)
}

/// ln Gamma(x) for x >= 1 (Lanczos, g = 7, n = 9; relative error below 1e-14).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The false-alarm probability of k matches out of n, for a coincidence probability `p` per
/// star and `hypotheses` independent trials.
pub(crate) fn false_alarm(n: usize, k: usize, p: f64, hypotheses: f64) -> f64 {
    (hypotheses.max(1.0) * binomial_tail(n, k, p)).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binomial_tail_matches_direct_sums() {
        // n = 5, p = 0.3: P(X >= 3) = 0.16308.
        assert!((binomial_tail(5, 3, 0.3) - 0.16308).abs() < 1e-5);
        assert!((binomial_tail(10, 0, 0.3) - 1.0).abs() < 1e-15);
        // P(X >= 2 | n = 2) = p^2.
        assert!((binomial_tail(2, 2, 1e-4) / 1e-8 - 1.0).abs() < 1e-9);
        // Large n: P(X >= 300 | 300, 0.01) = 1e-600 underflows to 0 without NaN.
        assert_eq!(binomial_tail(300, 300, 0.01), 0.0);
    }
}
