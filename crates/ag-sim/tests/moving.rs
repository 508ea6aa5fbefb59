//! Asteroids in the synthetic sky: the surface density along the celestial equator is Ivezic et
//! al. (2001, AJ 122, 2749)'s 20 per square degree (10 000 in 500 deg^2 with 14 < r* < 21.5),
//! they crowd the ecliptic, one night's asteroids are the same asteroids hours apart, moved by
//! their motion, and the camera draws them where they have got to.

use ag_astrometry::*;
use ag_catalog::GaiaStar;
use ag_sim::camera::{render_lifu, CameraConfig, Exposure};
use ag_sim::moving::{self, density_per_deg2, ecliptic_latitude_deg, is_asteroid};
use ag_sim::sky::SyntheticSky;

mod common;

#[test]
fn the_density_along_the_equator_is_ivezic_s_and_peaks_on_the_ecliptic() {
    // The mean along the celestial equator, sampled at other points than the normalisation's.
    let n = 997;
    let mean = (0..n).map(|k| density_per_deg2(k as f64 * 360.0 / n as f64 + 0.123, 0.0, 21.5)).sum::<f64>() / n as f64;
    assert!((mean - 20.0).abs() < 0.2, "mean along the equator {mean:.2} per deg^2");
    // The ecliptic pole has none to speak of; the ecliptic crosses the equator at RA 0.
    assert!((ecliptic_latitude_deg(270.0, 66.56) - 90.0).abs() < 0.01);
    assert!(ecliptic_latitude_deg(0.0, 0.0).abs() < 1e-9);
    assert!(density_per_deg2(270.0, 66.56, 21.5) < 1e-6);
    // Fainter than the break, a magnitude brighter has 10^-0.26 as many.
    let r = density_per_deg2(0.0, 0.0, 20.5) / density_per_deg2(0.0, 0.0, 21.5);
    assert!((r - 10f64.powf(-0.26)).abs() < 1e-9, "{r}");
}

#[test]
fn a_night_s_asteroids_are_drawn_at_the_published_density_and_move_on() {
    let sky = SyntheticSky::default();
    let t0 = UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap();
    let r: f64 = 1.0;
    let area = std::f64::consts::TAU * (1.0 - r.to_radians().cos()) * (180.0 / std::f64::consts::PI).powi(2);
    // On the ecliptic (RA 180, Dec 0) over four nights.
    let mut n = 0.0;
    for night in 0..4 {
        let t = t0.plus_seconds(86_400.0 * night as f64).unwrap();
        let a = sky.asteroids_cone(180.0, 0.0, r, None, &t).unwrap();
        assert!(a.iter().all(|s| is_asteroid(s.source_id)));
        n += a.len() as f64;
    }
    let expected = 4.0 * density_per_deg2(180.0, 0.0, 21.5) * area;
    assert!((n - expected).abs() < 5.0 * expected.sqrt() + 0.05 * expected, "{n} drawn, {expected:.0} expected");
    // Two hours later the same night: the same asteroids, each moved by its motion.
    let early = sky.asteroids_cone(180.0, 0.0, 0.5, None, &t0).unwrap();
    let t1 = t0.plus_seconds(7200.0).unwrap();
    let later = sky.asteroids_cone(180.0, 0.0, 0.6, None, &t1).unwrap();
    let mut matched = 0;
    for e in &early {
        let l = later.iter().find(|l| l.source_id == e.source_id).expect("still in the wider cone");
        let (ve, vn) = moving::motion(e.source_id, e.star.ra_deg, e.star.dec_deg);
        let rate = ve.hypot(vn) * 3600.0;
        assert!((10.0..=40.0).contains(&rate), "{rate} arcsec/h");
        let moved = ag_catalog::separation_deg(e.star.ra_deg, e.star.dec_deg, l.star.ra_deg, l.star.dec_deg) * 3600.0;
        assert!((moved - rate * 2.0).abs() < 0.5, "moved {moved:.2} arcsec in 2 h at {rate:.1} arcsec/h");
        assert_eq!(e.g_mag, l.g_mag);
        matched += 1;
    }
    assert!(matched > 3, "{matched} asteroids to follow");
    // None without them; none in the catalogue.
    assert!(SyntheticSky { asteroids: false, ..sky }.asteroids_cone(180.0, 0.0, r, None, &t0).unwrap().is_empty());
    use ag_catalog::CatalogueSource;
    assert!(sky.cone(180.0, 0.0, 0.3, None).unwrap().iter().all(|s| !is_asteroid(s.source_id)));
}

/// The camera draws an asteroid where its motion has taken it: ag-imaging's detector finds it,
/// 10 minutes after its reference epoch, at the chain's pixel of its moved place (0.05 px), while
/// a star beside it stays put.
#[test]
fn the_camera_draws_an_asteroid_where_it_has_got_to() {
    let profile = InstrumentProfile::weave();
    let utc = UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap();
    let conditions = ObservingConditions {
        utc,
        site: profile.site(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: -10.0, sky_pa_deg: 25.0 };
    let fa = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let place = |x: f64, y: f64| {
        let (ra, dec) = fa.icrs_of_plate(&profile.lifu.detector.plate(PixelXY { x, y }));
        (ra.to_degrees(), dec.to_degrees())
    };
    let (ra_a, dec_a) = place(500.3, 480.6);
    let (ra_s, dec_s) = place(300.1, 700.2);
    let id = moving::ID_BASE - 12_345;
    // An asteroid is not a galaxy (both have negative ids): the camera must not spread it.
    assert!(is_asteroid(id) && !ag_sim::extended::is_galaxy(id) && ag_sim::extended::is_galaxy(-12_345));
    let asteroid = GaiaStar {
        source_id: id,
        star: CatalogueStar { ref_epoch_jyear: moving_epoch(&utc), ..CatalogueStar::fixed(ra_a, dec_a) },
        g_mag: 16.0,
    };
    let star = GaiaStar { source_id: 7, star: CatalogueStar::fixed(ra_s, dec_s), g_mag: 16.0 };
    let later = ObservingConditions { utc: utc.plus_seconds(600.0).unwrap(), ..conditions };
    let exposure = Exposure::still(later, actual, 5.0, 0.8, None);
    let (data, _) = render_lifu(&profile, &CameraConfig::ideal(), &exposure, &[asteroid, star]).unwrap();
    let det = common::detect_lifu(&profile, &data);
    let fa_later = FrameAstrometry::new(&later, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let pixel = |ra: f64, dec: f64| {
        let p = PreparedStar::propagate(&CatalogueStar::fixed(ra, dec), later.utc.tt().unwrap()).unwrap();
        profile.lifu.detector.pixel(fa_later.plate(&p).unwrap())
    };
    let (ve, vn) = moving::motion(id, ra_a, dec_a);
    let moved = (ve * 600.0, vn * 600.0);
    let dec_m = dec_a + moved.1 / 3600.0;
    let ra_m = ra_a + moved.0 / 3600.0 / dec_a.to_radians().cos();
    let want = pixel(ra_m, dec_m);
    let near = |p: PixelXY| det.sources.iter().map(|s| (s.x - p.x).hypot(s.y - p.y)).fold(f64::INFINITY, f64::min);
    let shift = (want.x - 500.3).hypot(want.y - 480.6);
    assert!(shift > 4.0, "the asteroid moved {shift:.1} px in 10 min");
    assert!(near(want) < 0.05, "asteroid {:.3} px from its moved place", near(want));
    assert!(near(pixel(ra_s, dec_s)) < 0.05, "the star moved");
}

/// The Julian year of a UTC time, as the sky labels an asteroid's entry.
fn moving_epoch(utc: &UtcTime) -> f64 {
    let (a, b) = utc.jd();
    2000.0 + ((a - 2_451_545.0) + b) / 365.25
}
