//! Invariants of the chain: the fused path equals the step-by-step composition, every inverse
//! closes, and differential refraction comes out of the chain as Appendix A says.

use ag_astrometry::refraction::{across_field, model_refraction_rad};
use ag_astrometry::*;
use proptest::prelude::*;

#[allow(clippy::too_many_arguments)]
fn conditions(
    year: i32,
    month: i32,
    day: i32,
    hour: i32,
    temp: f64,
    pressure: f64,
    rh: f64,
    wl: f64,
) -> ObservingConditions {
    ObservingConditions {
        utc: UtcTime::from_calendar(year, month, day, hour, 17, 23.25).unwrap(),
        site: Site::wht(),
        eop: EarthOrientation::from_arcsec(0.123, 0.21, 0.33),
        weather: Weather { temperature_c: temp, pressure_hpa: pressure, relative_humidity: rh, wavelength_um: wl },
    }
}

/// A pointing that is up at the given time: the ICRS place of the zenith, moved `dz_deg` south.
fn pointing_up(c: &ObservingConditions, dz_deg: f64, pa: f64) -> Pointing {
    let sky = SkyFrame::new(c).unwrap();
    // Local apparent sidereal time from a probe: RA + HA of any apparent place.
    let lat = c.site.latitude_rad;
    let probe = sky.apparent_from_ra_dec(0.0, lat);
    let (ha, _, _, _) = sky.observed_ha_dec_ra(&sky.observed(&probe));
    let (ra, dec) = sky.icrs_from_apparent(&sky.apparent_from_ra_dec(ha, lat));
    Pointing { ra_deg: ra.to_degrees(), dec_deg: (dec.to_degrees() - dz_deg).max(-89.0), sky_pa_deg: pa }
}

fn profile() -> InstrumentProfile {
    InstrumentProfile::weave()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, .. ProptestConfig::default() })]

    /// detector -> sky -> detector within 1e-6 px (issue 2), LIFU.
    #[test]
    fn lifu_pixel_sky_pixel_round_trip(
        year in 2020i32..=2030, month in 1i32..=12, day in 1i32..=28, hour in 0i32..24,
        temp in -10.0f64..25.0, pressure in prop_oneof![Just(0.0), 600.0f64..1050.0], rh in 0.0f64..1.0, wl in 0.35f64..1.0,
        dz in 0.0f64..60.0, pa in -180.0f64..180.0, x in 0.0f64..1071.0, y in 0.0f64..976.0,
    ) {
        let c = conditions(year, month, day, hour, temp, pressure, rh, wl);
        let p = profile();
        let frame = FrameAstrometry::new(&c, &pointing_up(&c, dz, pa), &p.lifu.plate_geometry(&p.optics)).unwrap();
        let pixel = PixelXY { x, y };
        let (ra, dec) = frame.icrs_of_plate(&p.lifu.detector.plate(pixel));
        let star = PreparedStar::fixed(ra, dec, frame.sky().tt());
        let back = p.lifu.detector.pixel(frame.plate(&star).unwrap());
        prop_assert!((back.x - x).abs() < 1e-6 && (back.y - y).abs() < 1e-6, "{:?} -> {:?}", pixel, back);
    }

    /// The same for a MOS guide fibre anywhere on the 2 deg plate.
    #[test]
    fn mos_fibre_pixel_sky_pixel_round_trip(
        hour in 0i32..24, dz in 0.0f64..55.0, pa in -180.0f64..180.0,
        fx in -200.0f64..200.0, fy in -200.0f64..200.0, rot in -10.0f64..10.0, orient in -180.0f64..180.0,
        dx in -12.0f64..12.0, dy in -12.0f64..12.0,
    ) {
        let c = conditions(2025, 11, 14, hour, 8.0, 775.0, 0.4, 0.65);
        let p = profile();
        let frame = FrameAstrometry::new(&c, &pointing_up(&c, dz, pa), &p.mos.plate_geometry(&p.optics)).unwrap();
        let fibre = p.mos.fibre_mapping(PlateXY { x_mm: fx, y_mm: fy }, rot, PixelXY { x: 420.5, y: 373.0 }, orient);
        let pixel = PixelXY { x: 420.5 + dx, y: 373.0 + dy };
        let (ra, dec) = frame.icrs_of_plate(&fibre.plate(pixel));
        let back = fibre.pixel(frame.plate(&PreparedStar::fixed(ra, dec, frame.sky().tt())).unwrap());
        prop_assert!((back.x - pixel.x).abs() < 1e-6 && (back.y - pixel.y).abs() < 1e-6, "{:?} -> {:?}", pixel, back);
    }

    /// The fused hot path equals the composition of the public steps.
    #[test]
    fn fused_path_equals_stepwise(
        hour in 0i32..24, dz in 0.0f64..60.0, pa in -180.0f64..180.0, ddec in -1.0f64..1.0, dra in -1.0f64..1.0,
        pmra in -5000.0f64..5000.0, pmdec in -5000.0f64..5000.0, plx in 0.0f64..500.0, rv in -200.0f64..200.0,
    ) {
        let c = conditions(2027, 3, 9, hour, 2.0, 760.0, 0.8, 0.5);
        let p = profile();
        let pointing = pointing_up(&c, dz, pa);
        let frame = FrameAstrometry::new(&c, &pointing, &p.mos.plate_geometry(&p.optics)).unwrap();
        let star = CatalogueStar { ra_deg: pointing.ra_deg + dra, dec_deg: (pointing.dec_deg + ddec).clamp(-90.0, 90.0), pmra_masyr: pmra, pmdec_masyr: pmdec, parallax_mas: plx, rv_kms: rv, ref_epoch_jyear: 2016.0 };
        let prepared = PreparedStar::propagate(&star, frame.sky().tt()).unwrap();
        let a = frame.plate(&prepared).unwrap();
        let b = frame.plate_stepwise(&prepared).unwrap();
        // 1e-9 mm = 1e-7 px: rounding only.
        prop_assert!((a.x_mm - b.x_mm).abs() < 1e-9 && (a.y_mm - b.y_mm).abs() < 1e-9, "{:?} {:?}", a, b);
    }

    /// Each inverse of the sky half closes to far below a micro-arcsecond.
    #[test]
    fn sky_steps_invert(hour in 0i32..24, ra in 0.0f64..360.0, dec in -30.0f64..89.0, pressure in 0.0f64..1050.0) {
        let c = conditions(2024, 6, 21, hour, 10.0, pressure, 0.3, 0.7);
        let sky = SkyFrame::new(&c).unwrap();
        let star = PreparedStar::fixed(ra.to_radians(), dec.to_radians(), sky.tt());
        let app = sky.apparent(&star);
        let obs = sky.observed(&app);
        prop_assume!(obs.zenith_distance_rad().to_degrees() < 80.0);
        let app2 = sky.apparent_from_observed(&obs);
        let (r1, d1) = sky.apparent_ra_dec(&app);
        let (r2, d2) = sky.apparent_ra_dec(&app2);
        let uas = 1e-6 / 206264.806;
        prop_assert!(((r1 - r2) * d1.cos()).abs() < uas && (d1 - d2).abs() < uas);
        let (ra2, dec2) = sky.icrs_from_apparent(&app);
        prop_assert!(((ra2 - ra.to_radians()) * dec2.cos()).abs() < uas && (dec2 - dec.to_radians()).abs() < uas);
    }
}

#[test]
fn distortion_inverse_closes_across_the_field() {
    let optics = profile().optics.optics();
    for i in 0..=100 {
        let rho = (i as f64) * 0.012f64.to_radians();
        let s = Standard { xi: rho * 0.6, eta: -rho * 0.8 };
        let back = optics.standard(&optics.focal_plane(&s));
        assert!((back.xi - s.xi).abs() < 1e-15 && (back.eta - s.eta).abs() < 1e-15, "{rho}");
    }
}

#[test]
fn field_centre_lands_on_the_optical_axis_and_the_ag_sits_94_mm_away() {
    let c = conditions(2025, 9, 13, 23, 5.8, 770.6, 0.367, 0.65);
    let p = profile();
    let pointing = pointing_up(&c, 20.0, 37.0);
    let frame = FrameAstrometry::new(&c, &pointing, &p.lifu.plate_geometry(&p.optics)).unwrap();
    let centre = PreparedStar::fixed(pointing.ra_deg.to_radians(), pointing.dec_deg.to_radians(), frame.sky().tt());
    let plate = frame.plate(&centre).unwrap();
    assert!(plate.x_mm.abs() < 1e-9 && (plate.y_mm - 20.0).abs() < 1e-9, "{plate:?}");
    // The plate point of the AG centre, 94 mm from the axis.
    let s = frame.standard_of_plate(&p.lifu.detector.centre_plate);
    let sep_arcsec = (s.xi.hypot(s.eta)).atan() * ARCSEC_PER_RAD;
    // 94 mm at 56.7 um/arcsec is 1657.8 arcsec; the illustrative distortion shrinks it by 0.1 %.
    assert!((sep_arcsec - 94000.0 / 56.7).abs() < 2.5, "{sep_arcsec}");
}

/// Appendix A, rebuilt: WHT mean weather, 2 deg field, z = 2..60 deg.
#[test]
fn differential_refraction_matches_the_refraction_model_and_grows_asymmetric() {
    let mut c = conditions(2025, 9, 13, 23, 5.8, 770.6, 0.367, 0.55);
    c.weather = Weather::wht_mean(0.55);
    let offsets = [-1.0, -0.5, 0.5, 1.0];
    let mut last_asym = 0.0;
    for z in [2.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0] {
        let prof = across_field(&c, z, &offsets).unwrap();
        for p in &prof {
            // The chain and the direct model agree to 1 mas: what remains is aberration and the
            // small departure of the probe stars from the exact vertical.
            assert!((p.chain_arcsec - p.model_arcsec).abs() < 1e-3, "z {z}: {p:?}");
        }
        let lower = prof[3].chain_arcsec;
        let upper = prof[0].chain_arcsec;
        assert!(lower > 0.0 && upper < 0.0);
        let asym = lower + upper;
        assert!(asym > last_asym, "asymmetry must grow with z: {asym} at {z}");
        last_asym = asym;
        if z == 2.0 {
            // ERFA's refco model: 0.79 arcsec at the lower edge (the figure).
            assert!((lower - 0.79).abs() < 0.01, "{lower}");
        }
        if z == 60.0 {
            assert!((lower - 3.20).abs() < 0.01, "{lower}");
        }
    }
}

#[test]
fn model_refraction_is_a_tan_z_at_small_z() {
    let (a, b) = (2.3e-4, -2.6e-7);
    let z: f64 = 0.1;
    let r = model_refraction_rad(z, a, b);
    assert!((r / (a * z.tan()) - 1.0).abs() < 1e-3);
}

#[test]
fn bad_weather_and_pointing_are_refused_by_name() {
    let mut c = conditions(2025, 1, 1, 0, 5.0, 770.0, 0.3, 0.6);
    c.weather.relative_humidity = f64::NAN;
    assert!(SkyFrame::new(&c).unwrap_err().to_string().contains("relative humidity"));
    let c = conditions(2025, 1, 1, 0, 5.0, 770.0, 0.3, 0.6);
    let p = profile();
    let e = FrameAstrometry::new(
        &c,
        &Pointing { ra_deg: 10.0, dec_deg: 95.0, sky_pa_deg: 0.0 },
        &p.lifu.plate_geometry(&p.optics),
    )
    .unwrap_err();
    assert!(e.to_string().contains("field Dec"), "{e}");
    // A field below the horizon: the anti-zenith.
    let up = pointing_up(&c, 0.0, 0.0);
    let down = Pointing { ra_deg: up.ra_deg + 180.0, dec_deg: -up.dec_deg, sky_pa_deg: 0.0 };
    let e = FrameAstrometry::new(&c, &down, &p.lifu.plate_geometry(&p.optics)).unwrap_err();
    assert!(e.to_string().contains("below the horizon"), "{e}");
}

#[test]
fn interpolated_sky_frames_equal_fresh_ones_through_a_night() {
    // Frames every 7 minutes for 12 hours: observed places from the cache and from a fresh
    // evaluation agree to 1 micro-arcsecond (the interpolation error estimate is 1e-4 mas).
    let mut cache = EphemerisCache::new();
    let start = UtcTime::parse_iso("2026-01-10T19:00:00Z").unwrap();
    let mut worst = 0.0f64;
    for i in 0..103 {
        let mut c = conditions(2026, 1, 10, 19, 3.0, 772.0, 0.5, 0.65);
        c.utc = start.plus_seconds(i as f64 * 420.0).unwrap();
        let fresh = SkyFrame::new(&c).unwrap();
        let cached = cache.sky_frame(&c).unwrap();
        for k in 0..12 {
            let star = PreparedStar::fixed((k as f64 * 30.0).to_radians(), 0.3 + k as f64 * 0.1, fresh.tt());
            let (a, b) = (fresh.observed(&fresh.apparent(&star)), cached.observed(&cached.apparent(&star)));
            let d = (a.zenith_distance_rad() - b.zenith_distance_rad())
                .abs()
                .max(((a.azimuth_rad() - b.azimuth_rad()) * a.zenith_distance_rad().sin()).abs());
            worst = worst.max(d * ARCSEC_PER_RAD * 1e6);
        }
    }
    println!("worst cached-vs-fresh difference: {worst:.3e} uas");
    assert!(worst < 1.0, "{worst} uas");
}
