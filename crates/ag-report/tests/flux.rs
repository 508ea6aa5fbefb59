//! The flux-loss estimate against the paper (section 6.2) and an independent integration.

use ag_report::{captured_fraction, flux_loss, moffat_alpha};

/// Independent: a fine Cartesian grid over the fibre disc (pixels of fibre/2000, partial pixels
/// by their centre), the Moffat evaluated directly.
fn cartesian(seeing: f64, beta: f64, fibre: f64, offset: f64) -> f64 {
    let a = moffat_alpha(seeing, beta);
    let n = 2000;
    let h = fibre / n as f64;
    let r = fibre / 2.0;
    let mut s = 0.0;
    for j in 0..n {
        for i in 0..n {
            let (x, y) = (-r + (i as f64 + 0.5) * h, -r + (j as f64 + 0.5) * h);
            if x * x + y * y <= r * r {
                let (dx, dy) = (x - offset, y);
                s += (1.0 + (dx * dx + dy * dy) / (a * a)).powf(-beta);
            }
        }
    }
    s * h * h * (beta - 1.0) / (std::f64::consts::PI * a * a)
}

#[test]
fn centred_fibre_matches_the_closed_form_and_the_paper() {
    let f = captured_fraction(0.7, 2.5, 1.3, 0.0);
    // Paper: 0.672 (three decimals).
    assert!((f - 0.672).abs() < 5e-4, "{f}");
    let g = cartesian(0.7, 2.5, 1.3, 0.0);
    assert!((f - g).abs() < 2e-4, "{f} vs grid {g}");
}

#[test]
fn offsets_agree_with_an_independent_integration_and_show_the_papers_discrepancy() {
    let l = flux_loss(0.21, 0.7, 1.3, 2.5);
    assert!((l.median_offset_arcsec - 0.1748).abs() < 1e-4 && (l.p90_offset_arcsec - 0.3187).abs() < 1e-4);
    for (d, got) in [
        (l.median_offset_arcsec, l.median),
        (l.p90_offset_arcsec, l.p90),
        (0.33, captured_fraction(0.7, 2.5, 1.3, 0.33)),
    ] {
        let g = cartesian(0.7, 2.5, 1.3, d);
        // The grid's disc edge is good to about 1e-4 of the flux.
        assert!((got - g).abs() < 3e-4, "offset {d}: {got} vs grid {g}");
    }
    // The paper: 0.647 at the median; 0.582 at the 90th percentile, which this integration gives
    // at about 0.33 arcsec, not at the 0.319 arcsec the Rayleigh law implies (0.588 there).
    assert!((l.median - 0.647).abs() < 1e-3, "{}", l.median);
    assert!((l.p90 - 0.588).abs() < 1.5e-3, "{}", l.p90);
    assert!((captured_fraction(0.7, 2.5, 1.3, 0.33) - 0.582).abs() < 2e-3);
}

#[test]
fn r_squared_of_a_line_a_cloud_and_too_few_points() {
    use ag_report::telemetry::r_squared;
    let line: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 3.0 * i as f64 - 1.0)).collect();
    assert!((r_squared(&line) - 1.0).abs() < 1e-12);
    // y = x + alternating +-1 over x = 0..9: R^2 = sxy^2 / (sxx syy) by hand.
    let noisy: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64 + if i % 2 == 0 { 1.0 } else { -1.0 })).collect();
    // sxx = 82.5; sxy = 82.5 + sum (x - 4.5) e = 82.5 - 5; syy = 82.5 + 2 (-5) + 10.
    let (sxx, sxy, syy) = (82.5f64, 77.5f64, 82.5f64);
    assert!((r_squared(&noisy) - sxy * sxy / (sxx * syy)).abs() < 1e-12, "{}", r_squared(&noisy));
    assert!(r_squared(&line[..2]).is_nan());
}
