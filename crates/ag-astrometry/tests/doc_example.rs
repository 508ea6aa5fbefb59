//! The crate documentation's example, as a test (the test command has no doc-test pass).

use ag_astrometry::*;

#[test]
fn the_crate_example_places_a_star_on_the_lifu_detector() {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-07-07T23:30:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::default(),
        weather: Weather { temperature_c: 5.8, pressure_hpa: 770.6, relative_humidity: 0.367, wavelength_um: 0.65 },
    };
    let pointing = Pointing { ra_deg: 280.0, dec_deg: 30.0, sky_pa_deg: 0.0 };
    let frame = FrameAstrometry::new(&conditions, &pointing, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let star = CatalogueStar::fixed(280.0, 29.0 - 74.0 / 56.7 * 1000.0 / 3600.0 + 1.0);
    let prepared = PreparedStar::propagate(&star, frame.sky().tt()).unwrap();
    let plate = frame.plate(&prepared).unwrap();
    let pixel = profile.lifu.detector.pixel(plate);
    assert!(pixel.x.is_finite() && pixel.y.is_finite());
}
