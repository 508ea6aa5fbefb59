//! Criterion benchmark of one MOS AG cycle's processing (issue 7 target: 8 fibres in at most
//! 2 ms): bias outside the fibres, sky and centroid per fibre, plate mapping, expected positions,
//! rigid fit. Run: `cargo bench -p ag-guide --bench mos`.

use std::sync::Arc;

use ag_astrometry::*;
use ag_catalog::CatalogueSource;
use ag_devices::{Camera, ExposeRequest, SimulatedClock, Tcs};
use ag_guide::context::frame_context;
use ag_guide::lifu::FrameView;
use ag_guide::mos::{default_calibration, solve_mos, FibreTarget, MosConfig};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::setup::{allocate_guide_fibres, fibre_setups};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let profile = InstrumentProfile::weave();
    let field = Pointing { ra_deg: 150.0, dec_deg: 30.0, sky_pa_deg: 20.0 };
    let start = UtcTime::parse_iso("2026-03-10T22:30:00Z").unwrap();
    let clock = Arc::new(SimulatedClock::new(start, None).unwrap());
    let mut tcs = SimTcs::new(SimTcsConfig { pointing_error_arcsec: (0.8, -0.5), ..SimTcsConfig::default() }, clock);
    tcs.slew(field).unwrap();
    let sky = SyntheticSky::default();
    let catalogue = sky.cone(field.ra_deg, field.dec_deg, 1.0, None).unwrap();
    let k = tcs.config();
    let cond = ObservingConditions { utc: start, site: k.site, eop: k.eop, weather: k.weather };
    let guides = allocate_guide_fibres(&profile, &cond, &field, &catalogue, (13.0, 17.0), 0.9).unwrap();
    let targets: Vec<FibreTarget> = guides
        .iter()
        .map(|g| {
            let s = catalogue.iter().find(|s| s.source_id == g.source_id).unwrap();
            FibreTarget { fibre_id: g.fibre_id, source_id: g.source_id, star: s.star, g_mag: s.g_mag, plate: g.plate }
        })
        .collect();
    let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 1.05, None).unwrap();
    let mut cam = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        CameraConfig::default(),
        CameraMode::Mos(fibre_setups(&profile, &guides)),
        truth,
        Seeing::Fixed(0.8),
        3,
    );
    let frame = cam.expose(&ExposeRequest { exposure_s: 5.0, window: None }).unwrap();
    let ctx = frame_context(&ag_guide::frame::header_of(&frame), &profile, "bench").unwrap();
    let cal = default_calibration(&profile);
    let config = MosConfig::new(&profile);
    let view = FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: 5.0 };
    let check = solve_mos(&profile, view, &ctx, &targets, &cal, &config);
    assert_eq!(check.status, "matched", "{}", check.message);
    eprintln!("MOS cycle: {} of {} fibres measured", check.n_detected, check.n_reference);
    c.bench_function("MOS cycle, 8 fibres", |b| {
        b.iter(|| solve_mos(&profile, black_box(view), &ctx, &targets, &cal, &config).n_matched)
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
