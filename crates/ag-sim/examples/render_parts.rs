//! Where the time of a LIFU render goes (a diagnostic, not a benchmark: see benches/render.rs).
use ag_astrometry::*;
use ag_sim::camera::{render_lifu_on, CameraConfig, Exposure, LifuCcd};
use std::time::Instant;

fn main() {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::default(),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 25.0 };
    let camera = CameraConfig::default();
    let ccd = LifuCcd::new(&profile, &camera);
    let quiet = Exposure::still(conditions, actual, 10.0, 0.8, None);
    for _ in 0..3 {
        let t = Instant::now();
        let _ = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
        let a = t.elapsed();
        let t = Instant::now();
        let v = vec![0.0f32; 1072 * 977];
        let b = t.elapsed();
        let t = Instant::now();
        let _ = render_lifu_on(&ccd, &profile, &camera, &quiet, &[]).unwrap();
        let c = t.elapsed();
        println!("FrameAstrometry::new {a:?}, alloc {b:?} ({}), empty render {c:?}", v.len());
    }
}
