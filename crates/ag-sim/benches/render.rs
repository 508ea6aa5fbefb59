//! Criterion benchmark of the LIFU renderer (issue 5 target: a 1072 x 977 frame with 200 stars
//! in at most 10 ms). Run: `cargo bench -p ag-sim --bench render`.

use ag_astrometry::*;
use ag_catalog::GaiaStar;
use ag_sim::camera::{render_lifu_on, CameraConfig, Exposure, LifuCcd};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let profile = InstrumentProfile::weave();
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00Z").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::default(),
        weather: Weather::wht_mean(0.65),
    };
    let actual = Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 25.0 };
    let fa = FrameAstrometry::new(&conditions, &actual, &profile.lifu.plate_geometry(&profile.optics)).unwrap();
    let mut state = 99u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let stars: Vec<GaiaStar> = (0..200)
        .map(|k| {
            let (ra, dec) = fa.icrs_of_plate(
                &profile.lifu.detector.plate(PixelXY { x: 30.0 + next() * 1010.0, y: 10.0 + next() * 955.0 }),
            );
            GaiaStar {
                source_id: k,
                star: CatalogueStar::fixed(ra.to_degrees(), dec.to_degrees()),
                g_mag: 13.0 + 7.0 * next(),
            }
        })
        .collect();
    let exposure = Exposure::still(conditions, actual, 10.0, 0.8, Some(1));
    let camera = CameraConfig::default();
    // The camera device builds its CCD model once and renders every frame on it.
    let ccd = LifuCcd::new(&profile, &camera);
    c.bench_function("render_lifu 200 stars with noise", |b| {
        b.iter(|| render_lifu_on(&ccd, &profile, &camera, black_box(&exposure), &stars).unwrap().0.len())
    });
    c.bench_function("render_lifu empty frame without noise (fixed cost)", |b| {
        let quiet = Exposure { seed: None, ..exposure };
        b.iter(|| render_lifu_on(&ccd, &profile, &camera, black_box(&quiet), &[]).unwrap().0.len())
    });
    let quiet = Exposure { seed: None, ..exposure };
    c.bench_function("render_lifu 200 stars without noise", |b| {
        b.iter(|| render_lifu_on(&ccd, &profile, &camera, black_box(&quiet), &stars).unwrap().0.len())
    });
    c.bench_function("LifuCcd::new (once per camera)", |b| b.iter(|| LifuCcd::new(&profile, black_box(&camera))));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
