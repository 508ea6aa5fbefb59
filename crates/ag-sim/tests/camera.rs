//! The simulated LIFU camera: in a noise-free render, stars appear where the chain puts them,
//! checked by an independent centroid measurement (ag-imaging's detector, not the renderer's
//! own numbers), to 0.02 px.

use ag_astrometry::*;
use ag_catalog::GaiaStar;
use ag_imaging::{DetectConfig, Detector};
use ag_sim::camera::{render_lifu, CameraConfig, Exposure};

#[test]
fn noise_free_stars_land_where_the_chain_says() {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 25.0 };
    let fa = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    // Stars placed on a grid of detector pixels (well apart), given as ICRS positions.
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
    let (data, truth) = render_lifu(&profile, &CameraConfig::ideal(), &exposure, &stars).unwrap();
    assert_eq!(truth.len(), 7);
    // Overscan columns hold the bias only.
    assert_eq!(data[0], 1000.0);
    let region = Some([24, profile.lifu.detector.nx - 24, 0, profile.lifu.detector.ny]);
    let det = Detector::new(DetectConfig { fwhm_px: 0.8 / 0.229, region, ..DetectConfig::default() }).detect(
        &data,
        profile.lifu.detector.nx,
        profile.lifu.detector.ny,
        None,
    );
    assert_eq!(det.sources.len(), 7, "{:?}", det.sources);
    let mut worst = 0.0f64;
    for (x, y) in expected {
        let s =
            det.sources.iter().min_by(|a, b| (a.x - x).hypot(a.y - y).total_cmp(&(b.x - x).hypot(b.y - y))).unwrap();
        let d = (s.x - x).hypot(s.y - y);
        worst = worst.max(d);
        assert!(d < 0.02, "star at ({x}, {y}) measured at ({}, {}): {d} px", s.x, s.y);
    }
    println!("worst render-vs-chain offset: {worst:.4} px");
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
