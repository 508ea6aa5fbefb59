//! Criterion benchmark of one LIFU AG frame's processing (issue 6 target: detection, match and
//! solve in at most 20 ms typical). Frames are rendered by the simulator at a typical high- and a
//! low-latitude field with a pointing error of 15 arcsec and a rotator error of 0.1 deg.
//! Run: `cargo bench -p ag-guide --bench lifu`.

use std::sync::Arc;

use ag_astrometry::*;
use ag_devices::{Camera, ExposeRequest, SimulatedClock, Tcs};
use ag_guide::context::frame_context;
use ag_guide::lifu::{reference_stars, FrameView, SolveConfig, Solver};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let profile = InstrumentProfile::weave();
    for (name, field) in [
        ("typical (b = 62 deg)", Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 }),
        ("crowded (b = 11 deg)", Pointing { ra_deg: 100.0, dec_deg: 10.0, sky_pa_deg: 40.0 }),
    ] {
        let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2026-03-10T21:30:00Z").unwrap(), None).unwrap());
        let config =
            SimTcsConfig { pointing_error_arcsec: (12.0, -9.0), rotator_error_deg: 0.1, ..SimTcsConfig::default() };
        let mut tcs = SimTcs::new(config, clock);
        tcs.slew(field).unwrap();
        let sky = SyntheticSky::default();
        let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None).unwrap();
        let mut cam = SimCamera::new(
            tcs.clone(),
            profile.clone(),
            CameraConfig::default(),
            CameraMode::Lifu,
            truth,
            Seeing::Fixed(0.8),
            3,
        );
        let frame = cam.expose(&ExposeRequest { exposure_s: 10.0, window: None }).unwrap();
        let ctx = frame_context(&ag_guide::frame::header_of(&frame), &profile, "bench").unwrap();
        let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &profile.lifu.plate_geometry(&profile.optics))
            .unwrap();
        let refs = reference_stars(&profile, &fa, &sky, 20.5, 150.0).unwrap();
        let mut solver = Solver::new(SolveConfig::lifu(&profile));
        let view = FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: 10.0 };
        let check = solver.solve(&profile, view, &ctx, &refs);
        assert_eq!(check.status, "matched", "{}", check.message);
        eprintln!(
            "{name}: {} detected, {} reference stars, {} matched",
            check.n_detected, check.n_reference, check.n_matched
        );
        c.bench_function(&format!("LIFU frame solve, {name}"), |b| {
            b.iter(|| solver.solve(&profile, black_box(view), &ctx, &refs).n_matched)
        });
    }
}

/// The closed loop in simulated time: slew, acquisition and 300 s of guiding (the AG, the
/// simulated TCS and camera together). The simulated span is printed; divide by the time.
fn closed_loop(c: &mut Criterion) {
    use ag_guide::lifu::{LifuConfig, LifuGuider, ObPlan};
    let profile = InstrumentProfile::weave();
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let sky = SyntheticSky::default();
    let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None).unwrap();
    let run = || {
        let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(), None).unwrap());
        let config = SimTcsConfig {
            pointing_error_arcsec: (12.0, -9.0),
            rotator_error_deg: 0.1,
            drift_arcsec_per_hour: (20.0, 10.0),
            ..SimTcsConfig::default()
        };
        let mut tcs = SimTcs::new(config, clock.clone());
        tcs.slew(field).unwrap();
        let mut cam = SimCamera::new(
            tcs.clone(),
            profile.clone(),
            CameraConfig::default(),
            CameraMode::Lifu,
            truth.clone(),
            Seeing::Fixed(0.8),
            3,
        );
        let mut guider = LifuGuider::new(&profile, LifuConfig::new(&profile));
        let plan = ObPlan {
            ob_id: 1,
            field,
            guide_star: None,
            exposures: 1,
            exposure_s: 300.0,
            readout_s: 0.0,
            dithers: Vec::new(),
            ephemeris: None,
        };
        let t0 = clock.elapsed_s();
        let (acq, g) = guider.run_ob(&mut tcs, &mut cam, clock.as_ref(), &sky, &plan, &mut |_, _| {}).unwrap();
        assert!(acq.success);
        (clock.elapsed_s() - t0, g.map(|g| g.n_frames).unwrap_or(0))
    };
    let (span, frames) = run();
    eprintln!("closed loop: {span:.1} simulated seconds, {frames} guide frames per iteration");
    c.bench_function("closed loop: acquisition + 300 s guiding (simulated time)", |b| b.iter(|| black_box(run())));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench, closed_loop
}
criterion_main!(benches);
