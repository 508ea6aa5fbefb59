//! The rigid solver against an independent SVD (Umeyama/Kabsch) solution, its covariance against
//! Monte Carlo, its iterations, and its handling of degenerate and bad input.

use ag_match::{fit_rigid, fit_similarity, MatchError, PointPair, RigidConfig};
use nalgebra::{Matrix2, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};

/// Least-squares rotation + translation by SVD of the cross-covariance (Kabsch/Umeyama without
/// scale): the textbook closed form, independent of the Gauss-Newton solver under test.
fn umeyama(pairs: &[PointPair]) -> (f64, f64, f64) {
    let n = pairs.len() as f64;
    let rc = Vector2::new(pairs.iter().map(|p| p.rx).sum::<f64>() / n, pairs.iter().map(|p| p.ry).sum::<f64>() / n);
    let mc = Vector2::new(pairs.iter().map(|p| p.mx).sum::<f64>() / n, pairs.iter().map(|p| p.my).sum::<f64>() / n);
    let mut h = Matrix2::zeros();
    for p in pairs {
        h += (Vector2::new(p.rx, p.ry) - rc) * (Vector2::new(p.mx, p.my) - mc).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix2::new(1.0, 0.0, 0.0, d) * u.transpose();
    let t = mc - r * rc;
    (r[(1, 0)].atan2(r[(0, 0)]), t.x, t.y)
}

fn random_pairs(
    rng: &mut ChaCha20Rng,
    n: usize,
    centre: (f64, f64),
    spread: f64,
    phi: f64,
    t: (f64, f64),
    noise: f64,
) -> Vec<PointPair> {
    let g = Normal::new(0.0, noise).unwrap();
    let (s, c) = phi.sin_cos();
    (0..n)
        .map(|_| {
            let (rx, ry) = (centre.0 + rng.gen_range(-spread..spread), centre.1 + rng.gen_range(-spread..spread));
            PointPair::new(rx, ry, c * rx - s * ry + t.0 + g.sample(rng), s * rx + c * ry + t.1 + g.sample(rng))
        })
        .collect()
}

#[test]
fn agrees_with_svd_solution_on_random_configurations() {
    let mut rng = ChaCha20Rng::seed_from_u64(1);
    for trial in 0..2000 {
        // Half the trials are the compact off-axis LIFU cluster: 7 mm across at plate y = -74 mm.
        let (centre, spread) = if trial % 2 == 0 {
            ((0.0, -74.0), 7.0)
        } else {
            ((rng.gen_range(-50.0..50.0), rng.gen_range(-50.0..50.0)), rng.gen_range(1.0..150.0))
        };
        let n = rng.gen_range(2..40);
        let phi = rng.gen_range(-5.0f64..5.0).to_radians();
        let t = (rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0));
        let pairs = random_pairs(&mut rng, n, centre, spread, phi, t, 0.01);
        let fit = fit_rigid(&pairs, &RigidConfig::default()).unwrap();
        let (p2, tx2, ty2) = umeyama(&pairs);
        // Both are the exact least-squares optimum: they agree to rounding (1e-9 rad, 1e-7 mm
        // given translations amplified by the 74 mm lever).
        assert!((fit.rotation_rad - p2).abs() < 1e-9, "trial {trial}: {} vs {}", fit.rotation_rad, p2);
        assert!((fit.tx - tx2).abs() < 1e-7 && (fit.ty - ty2).abs() < 1e-7, "trial {trial}");
    }
}

#[test]
fn converges_for_rotations_of_several_degrees_in_two_or_three_iterations() {
    // Gauss-Newton converges quadratically here: two iterations suffice for acquisition-sized
    // rotations, three for several degrees (the paper: "two iterations always converge").
    let mut rng = ChaCha20Rng::seed_from_u64(2);
    for (deg, iterations, tol) in [(0.3, 2, 1e-12), (1.0, 2, 1e-9), (5.0, 3, 1e-12), (10.0, 3, 1e-9)] {
        let pairs = random_pairs(&mut rng, 10, (0.0, -74.0), 7.0, f64::to_radians(deg), (1.0, -2.0), 0.0);
        let cfg = RigidConfig { max_iterations: iterations, ..RigidConfig::default() };
        let fit = fit_rigid(&pairs, &cfg).unwrap();
        assert!((fit.rotation_rad - deg.to_radians()).abs() < tol, "{deg}: {:e}", fit.rotation_rad - deg.to_radians());
    }
}

#[test]
fn covariance_matches_monte_carlo_scatter() {
    // 3000 noise realisations of the off-axis cluster: the spread of the fitted parameters equals
    // the covariance from the inverse normal matrix (within 10 %, the sampling error of a variance
    // from 3000 draws being 2.6 %).
    let mut rng = ChaCha20Rng::seed_from_u64(3);
    let noise = 0.02;
    let base = random_pairs(&mut rng, 8, (0.0, -74.0), 6.0, 0.0, (0.0, 0.0), 0.0);
    let cfg = RigidConfig { weights_are_inverse_variances: true, ..RigidConfig::default() };
    let g = Normal::new(0.0, noise).unwrap();
    let mut samples = Vec::new();
    let mut cov_model = [[0.0; 3]; 3];
    for _ in 0..3000 {
        let pairs: Vec<PointPair> = base
            .iter()
            .map(|p| PointPair {
                mx: p.mx + g.sample(&mut rng),
                my: p.my + g.sample(&mut rng),
                wx: 1.0 / (noise * noise),
                wy: 1.0 / (noise * noise),
                ..*p
            })
            .collect();
        let fit = fit_rigid(&pairs, &cfg).unwrap();
        cov_model = fit.covariance;
        samples.push([fit.rotation_rad, fit.tx, fit.ty]);
    }
    for k in 0..3 {
        let m = samples.iter().map(|s| s[k]).sum::<f64>() / samples.len() as f64;
        let var = samples.iter().map(|s| (s[k] - m).powi(2)).sum::<f64>() / (samples.len() - 1) as f64;
        assert!((var / cov_model[k][k] - 1.0).abs() < 0.1, "param {k}: MC {var} vs model {}", cov_model[k][k]);
    }
    // Rotation and tx are strongly correlated for the off-axis cluster.
    let corr = cov_model[0][1] / (cov_model[0][0] * cov_model[1][1]).sqrt();
    assert!(corr.abs() > 0.99, "{corr}");
}

#[test]
fn conditioning_flags_the_off_axis_degeneracy() {
    let mut rng = ChaCha20Rng::seed_from_u64(4);
    let centred =
        fit_rigid(&random_pairs(&mut rng, 10, (0.0, 0.0), 100.0, 0.001, (0.0, 0.0), 0.01), &RigidConfig::default())
            .unwrap();
    let off_axis =
        fit_rigid(&random_pairs(&mut rng, 10, (0.0, -74.0), 3.5, 0.001, (0.0, 0.0), 0.01), &RigidConfig::default())
            .unwrap();
    assert!(centred.rotation_vif < 1.5, "{}", centred.rotation_vif);
    // (74 / ~2)^2 ~ 1000.
    assert!(off_axis.rotation_vif > 300.0, "{}", off_axis.rotation_vif);
    // About the cluster centre the same data is well conditioned.
    let cfg = RigidConfig { centre: (0.0, -74.0), ..RigidConfig::default() };
    let about_centre =
        fit_rigid(&random_pairs(&mut rng, 10, (0.0, -74.0), 3.5, 0.001, (0.0, 0.0), 0.01), &cfg).unwrap();
    assert!(about_centre.rotation_vif < 1.5, "{}", about_centre.rotation_vif);
}

#[test]
fn rotation_centre_does_not_change_the_transform_about_the_origin() {
    let mut rng = ChaCha20Rng::seed_from_u64(5);
    let pairs = random_pairs(&mut rng, 12, (10.0, -60.0), 20.0, 0.02, (0.3, -0.2), 0.01);
    let a = fit_rigid(&pairs, &RigidConfig::default()).unwrap();
    let b = fit_rigid(&pairs, &RigidConfig { centre: (5.0, -70.0), ..RigidConfig::default() }).unwrap();
    assert!(
        (a.rotation_rad - b.rotation_rad).abs() < 1e-12 && (a.tx - b.tx).abs() < 1e-9 && (a.ty - b.ty).abs() < 1e-9
    );
    for i in 0..3 {
        for j in 0..3 {
            let scale = (a.covariance[i][i] * a.covariance[j][j]).sqrt();
            assert!((a.covariance[i][j] - b.covariance[i][j]).abs() < 1e-6 * scale, "{i}{j}");
        }
    }
}

#[test]
fn one_point_gives_translation_only() {
    let fit = fit_rigid(&[PointPair::new(3.0, 4.0, 3.5, 3.0)], &RigidConfig::default()).unwrap();
    assert!(!fit.rotation_solved);
    assert_eq!((fit.rotation_rad, fit.tx, fit.ty), (0.0, 0.5, -1.0));
}

#[test]
fn clipping_removes_an_outlier() {
    let mut rng = ChaCha20Rng::seed_from_u64(6);
    let mut pairs = random_pairs(&mut rng, 12, (0.0, 0.0), 50.0, 0.01, (1.0, 1.0), 0.05);
    pairs[3].mx += 5.0; // a mis-centred fibre image
    let plain = fit_rigid(&pairs, &RigidConfig::default()).unwrap();
    let clipped = fit_rigid(&pairs, &RigidConfig { clip_sigma: Some(3.0), ..RigidConfig::default() }).unwrap();
    assert!(!clipped.used[3] && clipped.used.iter().filter(|u| **u).count() == 11);
    assert!((clipped.tx - 1.0).abs() < 0.05 && (plain.tx - 1.0).abs() > 0.2, "{} {}", clipped.tx, plain.tx);
}

#[test]
fn similarity_recovers_scale() {
    let pairs: Vec<PointPair> = (0..6)
        .map(|i| {
            let (x, y) = (i as f64 * 3.0, (i * i) as f64 - 4.0);
            let (s, c) = (0.3f64).sin_cos();
            PointPair::new(x, y, 1.01 * (c * x - s * y) + 2.0, 1.01 * (s * x + c * y) - 1.0)
        })
        .collect();
    let f = fit_similarity(&pairs).unwrap();
    assert!((f.scale - 1.01).abs() < 1e-12 && (f.rotation_rad - 0.3).abs() < 1e-12 && f.rms < 1e-12);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    assert_eq!(fit_rigid(&[], &RigidConfig::default()).unwrap_err(), MatchError::NotEnoughPoints { needed: 1, got: 0 });
    let nan = PointPair::new(f64::NAN, 0.0, 0.0, 0.0);
    assert!(matches!(fit_rigid(&[nan], &RigidConfig::default()), Err(MatchError::NonFinite { .. })));
    // Coincident points: rotation undefined, translation still fine.
    let same = [PointPair::new(1.0, 1.0, 2.0, 2.0), PointPair::new(1.0, 1.0, 2.0, 2.0)];
    let fit = fit_rigid(&same, &RigidConfig::default()).unwrap();
    assert!(!fit.rotation_solved && fit.tx == 1.0);
}
