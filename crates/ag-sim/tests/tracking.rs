//! The RK4 tracker against the astrometric chain over an hour (issue 5: within 0.05 arcsec in
//! zenith distance, azimuth and parallactic angle).

use ag_astrometry::*;
use ag_sim::tracking::Tracker;

fn conditions(utc: UtcTime) -> ObservingConditions {
    ObservingConditions {
        utc,
        site: Site::wht(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather::wht_mean(0.65),
    }
}

fn arcsec(rad: f64) -> f64 {
    rad.to_degrees() * 3600.0
}

#[test]
fn rk4_tracking_follows_the_chain_for_an_hour() {
    let start = UtcTime::parse_iso("2025-09-13T21:30:00Z").unwrap();
    // Targets east of, near and west of the meridian, from near the zenith to low altitude.
    for (ra, dec) in [(330.0, 40.0), (300.0, 10.0), (350.0, 60.0), (280.0, -15.0), (20.0, 28.0)] {
        let sky0 = SkyFrame::new(&conditions(start)).unwrap();
        let target = PreparedStar::fixed(f64::to_radians(ra), f64::to_radians(dec), sky0.tt());
        let mut tracker = Tracker::new(&conditions(start), &target).unwrap();
        let mut worst = [0.0f64; 3];
        for minute in (0..=60).step_by(5) {
            if minute > 0 {
                tracker.advance(300.0, 10.0);
            }
            let t = start.plus_seconds(minute as f64 * 60.0).unwrap();
            let sky = SkyFrame::new(&conditions(t)).unwrap();
            let obs = sky.observed(&sky.apparent(&target));
            let (zd, az, pa) = tracker.zd_az_pa();
            if obs.zenith_distance_rad().to_degrees() > 75.0 {
                continue;
            }
            let (ha, dec_o, _, _) = sky.observed_ha_dec_ra(&obs);
            let pa_chain = sofars::coords::hd2pa(ha, dec_o, Site::wht().latitude_rad);
            let wrap = |d: f64| (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            let d = [
                arcsec(zd - obs.zenith_distance_rad()),
                arcsec(wrap(az - obs.azimuth_rad())) * zd.sin(),
                arcsec(wrap(pa - pa_chain)),
            ];
            if std::env::var("TRACE").is_ok() {
                println!("  {minute} min: {d:?}");
            }
            for (w, x) in worst.iter_mut().zip(d) {
                *w = w.max(x.abs());
            }
        }
        println!("RA {ra} Dec {dec}: worst over an hour: zd {:.1e} arcsec, az sin zd {:.1e} arcsec, parallactic angle {:.1e} arcsec", worst[0], worst[1], worst[2]);
        assert!(worst[0] < 0.05 && worst[1] < 0.05, "{worst:?}");
        // The parallactic angle is an angle at the target: 0.05 arcsec of it.
        assert!(worst[2] < 0.05, "{worst:?}");
    }
}
