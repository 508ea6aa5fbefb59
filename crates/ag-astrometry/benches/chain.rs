//! Criterion benchmarks of the astrometric chain (issue 2 targets: per-frame context at most
//! 50 us; per-star ICRS -> detector at most 0.3 us with the context amortised).
//!
//! Run: `cargo bench -p ag-astrometry --bench chain`.

use ag_astrometry::*;
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

fn conditions() -> ObservingConditions {
    ObservingConditions {
        utc: UtcTime::parse_iso("2025-07-07T23:30:00Z").unwrap(),
        site: Site::wht(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather::wht_mean(0.65),
    }
}

const POINTING: Pointing = Pointing { ra_deg: 280.0, dec_deg: 35.0, sky_pa_deg: 12.0 };

/// 1000 Gaia-like stars scattered over the 2 deg field, with proper motions and parallaxes.
fn stars(epoch: TtEpoch) -> Vec<PreparedStar> {
    let mut state = 12345u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..1000)
        .map(|_| {
            let s = CatalogueStar {
                ra_deg: POINTING.ra_deg + (next() - 0.5) * 2.4,
                dec_deg: POINTING.dec_deg + (next() - 0.5) * 2.0,
                pmra_masyr: (next() - 0.5) * 40.0,
                pmdec_masyr: (next() - 0.5) * 40.0,
                parallax_mas: next() * 5.0,
                rv_kms: 0.0,
                ref_epoch_jyear: 2016.0,
            };
            PreparedStar::propagate(&s, epoch).unwrap()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let profile = InstrumentProfile::weave();
    let geometry = profile.lifu.plate_geometry(&profile.optics);
    let cond = conditions();

    c.bench_function("frame_context (SkyFrame + pointing)", |b| {
        b.iter(|| FrameAstrometry::new(black_box(&cond), black_box(&POINTING), black_box(&geometry)).unwrap())
    });

    // The AG's way: frames every 10 s through an interpolating ephemeris cache (one full
    // evaluation per hour of frames, amortised). 4000 frames cover 11 hours, so the field is
    // circumpolar (Dec 75).
    let polar = Pointing { dec_deg: 75.0, ..POINTING };
    let frames: Vec<ObservingConditions> = (0..4000)
        .map(|i| ObservingConditions { utc: cond.utc.plus_seconds(i as f64 * 10.0).unwrap(), ..cond })
        .collect();
    let mut cache = EphemerisCache::new();
    let mut i = 0usize;
    c.bench_function("frame_context_cached (10 s cadence, amortised)", |b| {
        b.iter(|| {
            i = (i + 1) % frames.len();
            let sky = cache.sky_frame(black_box(&frames[i])).unwrap();
            FrameAstrometry::with_sky(sky, black_box(&polar), black_box(&geometry)).unwrap()
        })
    });

    let frame = FrameAstrometry::new(&cond, &POINTING, &geometry).unwrap();
    let prepared = stars(frame.sky().tt());
    let detector = profile.lifu.detector;
    let mut group = c.benchmark_group("per_star");
    group.throughput(Throughput::Elements(prepared.len() as u64));
    group.bench_function("icrs_to_lifu_pixel x1000", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for s in black_box(&prepared) {
                if let Some(p) = frame.plate(s) {
                    let px = detector.pixel(p);
                    acc += px.x + px.y;
                }
            }
            acc
        })
    });
    group.bench_function("icrs_to_plate_stepwise x1000", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for s in black_box(&prepared) {
                if let Some(p) = frame.plate_stepwise(s) {
                    acc += p.x_mm + p.y_mm;
                }
            }
            acc
        })
    });
    let catalogue: Vec<CatalogueStar> = (0..1000)
        .map(|i| CatalogueStar {
            ra_deg: 280.0 + i as f64 * 1e-3,
            dec_deg: 35.0,
            pmra_masyr: 5.0,
            pmdec_masyr: -3.0,
            parallax_mas: 1.2,
            rv_kms: 0.0,
            ref_epoch_jyear: 2016.0,
        })
        .collect();
    group.bench_function("propagate_rigorous x1000 (once per OB)", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for s in black_box(&catalogue) {
                acc += PreparedStar::propagate(s, frame.sky().tt()).unwrap().ra_dec_rad().0;
            }
            acc
        })
    });
    group.bench_function("pixel_to_icrs x1000", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for i in 0..1000 {
                let px = PixelXY { x: (i % 40) as f64 * 26.0, y: (i / 40) as f64 * 39.0 };
                acc += frame.icrs_of_plate(&detector.plate(black_box(px))).0;
            }
            acc
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
