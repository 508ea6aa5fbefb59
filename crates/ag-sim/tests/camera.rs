//! The simulated LIFU camera: in a noise-free render, stars appear where the chain puts them,
//! checked by an independent centroid measurement (ag-imaging's detector, not the renderer's
//! own numbers), to 0.02 px.

use ag_astrometry::*;
use ag_catalog::GaiaStar;
use ag_sim::camera::{render_lifu, CameraConfig, Exposure};

mod common;

/// Seven stars placed on a grid of detector pixels (well apart), given as ICRS positions, and a
/// noise-free exposure of them.
fn grid() -> (InstrumentProfile, Vec<GaiaStar>, Vec<(f64, f64)>, Exposure) {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 25.0 };
    let fa = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let mut stars = Vec::new();
    let mut expected = Vec::new();
    for (k, (x, y)) in
        [(100.3, 120.7), (300.6, 500.2), (520.1, 250.9), (760.4, 800.5), (930.8, 130.3), (450.5, 900.6), (610.2, 610.8)]
            .iter()
            .enumerate()
    {
        let (ra, dec) = fa.icrs_of_plate(&profile.lifu.detector.plate(PixelXY { x: *x, y: *y }));
        stars.push(GaiaStar {
            source_id: k as i64,
            star: CatalogueStar::fixed(ra.to_degrees(), dec.to_degrees()),
            g_mag: 16.0 + 0.2 * k as f64,
        });
        expected.push((*x, *y));
    }
    let exposure = Exposure::still(conditions, actual, 10.0, 0.8, None);
    (profile, stars, expected, exposure)
}

/// Sources measured by ag-imaging's detector in a rendered frame.
fn measured(profile: &InstrumentProfile, data: &[f32]) -> Vec<(f64, f64)> {
    common::detect_lifu(profile, data).sources.iter().map(|s| (s.x, s.y)).collect()
}

fn nearest(sources: &[(f64, f64)], x: f64, y: f64) -> (f64, f64) {
    *sources.iter().min_by(|a, b| (a.0 - x).hypot(a.1 - y).total_cmp(&(b.0 - x).hypot(b.1 - y))).unwrap()
}

#[test]
fn noise_free_stars_land_where_the_chain_says() {
    let (profile, stars, expected, exposure) = grid();
    let (data, truth) = render_lifu(&profile, &CameraConfig::ideal(), &exposure, &stars).unwrap();
    assert_eq!(truth.len(), 7);
    // Overscan columns hold the bias only.
    assert_eq!(data[0], 1000.0);
    let sources = measured(&profile, &data);
    assert_eq!(sources.len(), 7, "{sources:?}");
    let mut worst = 0.0f64;
    for (x, y) in expected {
        let (mx, my) = nearest(&sources, x, y);
        let d = (mx - x).hypot(my - y);
        worst = worst.max(d);
        assert!(d < 0.02, "star at ({x}, {y}) measured at ({mx}, {my}): {d} px");
    }
    println!("worst render-vs-chain offset: {worst:.4} px");
}

/// The differential image motion is a linear field about the detector's centre: with a pure
/// rotation of 2e-3 rad (1 px at 500 px from the centre), each star is measured (by ag-imaging,
/// not the renderer's numbers) where that rotation about the centre puts it, to 0.02 px.
#[test]
fn a_tilt_gradient_moves_each_star_by_its_distance_from_the_centre() {
    let (profile, stars, expected, mut exposure) = grid();
    let e = 2e-3;
    exposure.tilt_gradient = [[0.0, -e], [e, 0.0]];
    let (data, _) = render_lifu(&profile, &CameraConfig::ideal(), &exposure, &stars).unwrap();
    let sources = measured(&profile, &data);
    assert_eq!(sources.len(), 7, "{sources:?}");
    let c = profile.lifu.detector.centre_px;
    let mut largest = 0.0f64;
    for (x, y) in expected {
        let (u, v) = (x - c.x, y - c.y);
        let (xe, ye) = (x - e * v, y + e * u);
        largest = largest.max((xe - x).hypot(ye - y));
        let (mx, my) = nearest(&sources, xe, ye);
        let d = (mx - xe).hypot(my - ye);
        assert!(d < 0.02, "star at ({x}, {y}) should have moved to ({xe:.3}, {ye:.3}), measured at ({mx:.3}, {my:.3})");
    }
    assert!(largest > 0.9, "the grid reaches {largest:.2} px of motion");
}

#[test]
fn noise_is_seeded_and_saturation_clips() {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::default(),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 0.0 };
    let fa = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let (ra, dec) = fa.icrs_of_plate(&profile.lifu.detector.plate(PixelXY { x: 500.0, y: 500.0 }));
    let bright = [GaiaStar { source_id: 1, star: CatalogueStar::fixed(ra.to_degrees(), dec.to_degrees()), g_mag: 8.0 }];
    let e = |seed| Exposure::still(conditions, actual, 10.0, 0.8, seed);
    let (a, _) = render_lifu(&profile, &CameraConfig::default(), &e(Some(7)), &bright).unwrap();
    let (b, _) = render_lifu(&profile, &CameraConfig::default(), &e(Some(7)), &bright).unwrap();
    let (c, _) = render_lifu(&profile, &CameraConfig::default(), &e(Some(8)), &bright).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(a[500 * 1072 + 500], 65535.0, "a G = 8 star saturates in 10 s");
}

/// A galaxy ([`ag_sim::extended`]) renders as its profile convolved with the seeing: ag-imaging's
/// detector finds it where it was put (to 0.15 px: its light points' mean lies a few per cent of
/// its half-light radius from the centre), with the light of a star of its magnitude, wider than
/// the stars and with a lower peak.
#[test]
fn a_galaxy_is_found_where_it_is_wider_than_a_star_and_as_bright() {
    let (profile, mut stars, expected, exposure) = grid();
    // Star 3 becomes a galaxy: the first negative id whose shape is round enough and 1.0-1.5
    // arcsec in half-light radius (a typical G = 18 galaxy).
    let g = stars[3].g_mag;
    let id = (1..10_000i64)
        .map(|k| -k)
        .find(|&id| {
            let s = ag_sim::extended::shape(id, g);
            (1.0..1.5).contains(&s.r_e_arcsec) && s.axis_ratio > 0.8
        })
        .unwrap();
    stars[3].source_id = id;
    let (data, _) = render_lifu(&profile, &CameraConfig::ideal(), &exposure, &stars).unwrap();
    let det = common::detect_lifu(&profile, &data);
    let near = |x: f64, y: f64| {
        det.sources
            .iter()
            .min_by(|a, b| (a.x - x).hypot(a.y - y).total_cmp(&(b.x - x).hypot(b.y - y)))
            .copied()
            .unwrap()
    };
    let gal = near(expected[3].0, expected[3].1);
    let offset = (gal.x - expected[3].0).hypot(gal.y - expected[3].1);
    assert!(offset < 0.15, "the galaxy's centroid is {offset:.3} px from where it was put");
    // Star 2 (0.2 mag brighter) and star 4 (0.2 mag fainter) bracket it.
    let (s2, s4) = (near(expected[2].0, expected[2].1), near(expected[4].0, expected[4].1));
    assert!(
        gal.fwhm > 1.5 * s2.fwhm.max(s4.fwhm),
        "galaxy FWHM {:.2} px, stars {:.2} and {:.2}",
        gal.fwhm,
        s2.fwhm,
        s4.fwhm
    );
    assert!(gal.peak < 0.5 * s4.peak, "galaxy peak {:.0}, star {:.0}", gal.peak, s4.peak);
    // Its flux, in the detector's aperture, lies between the two stars' fluxes or below (an
    // aperture misses more of an extended source), but not by more than a factor 3.
    assert!(gal.flux < s2.flux && gal.flux > s4.flux / 3.0, "fluxes {:.0} {:.0} {:.0}", s2.flux, gal.flux, s4.flux);
}

/// A large bright galaxy (half-light radius 8-15 arcsec) renders as one smooth disc, not its
/// light points as stars of their own: the noise-free frame has a single local maximum within
/// 30 arcsec of its centre, there, and carries its flux.
#[test]
fn a_large_galaxy_is_one_smooth_disc() {
    let (profile, stars, expected, exposure) = grid();
    let id = (1..100_000i64)
        .map(|k| -k)
        .find(|&id| (8.0..15.0).contains(&ag_sim::extended::shape(id, 14.0).r_e_arcsec))
        .unwrap();
    let galaxy = GaiaStar { source_id: id, g_mag: 14.0, ..stars[3] };
    let camera = CameraConfig { sky_e_per_px_s: 0.0, ..CameraConfig::ideal() };
    let (data, _) = render_lifu(&profile, &camera, &exposure, &[galaxy]).unwrap();
    let nx = profile.lifu.detector.nx;
    let (x0, y0) = (expected[3].0.round() as usize, expected[3].1.round() as usize);
    let reach = (30.0 / 0.229) as usize;
    let at = |x: usize, y: usize| data[y * nx + x];
    let mut maxima = Vec::new();
    for y in y0 - reach..=y0 + reach {
        for x in x0 - reach..=x0 + reach {
            let v = at(x, y);
            let neighbours = [(0, 1), (2, 1), (1, 0), (1, 2), (0, 0), (2, 2), (0, 2), (2, 0)];
            if neighbours.iter().all(|&(i, j)| v > at(x + i - 1, y + j - 1)) {
                maxima.push((x, y));
            }
        }
    }
    assert_eq!(maxima.len(), 1, "local maxima {maxima:?}");
    assert!((maxima[0].0 as f64 - expected[3].0).abs() <= 1.0 && (maxima[0].1 as f64 - expected[3].1).abs() <= 1.0);
    // Its light above the bias: 10^(-0.4 (14 - 25)) e-/s x 10 s (gain 1).
    let bias = camera.bias_adu as f32;
    let sum: f64 = data.iter().map(|&v| f64::from(v - bias)).sum();
    let want = 10f64.powf(-0.4 * (14.0 - camera.zero_point_g)) * 10.0;
    assert!((sum / want - 1.0).abs() < 0.02, "flux {sum:.0} e- against {want:.0}");
}
