//! The LIFU AG against the simulated TCS and camera: the solver recovers known pointing and
//! rotator errors at any sky PA, acquisition converges, and failures stop with a reason and
//! without moving the telescope.

use std::sync::Arc;

use ag_astrometry::*;
use ag_devices::{Camera, ExposeRequest, SimulatedClock, Tcs};
use ag_guide::context::frame_context;
use ag_guide::frame::to_image;
use ag_guide::lifu::{reference_stars, FrameView, LifuConfig, LifuGuider, ObPlan, SolveConfig, Solver, Strategy};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};

struct Rig {
    tcs: SimTcs,
    camera: SimCamera,
    clock: Arc<SimulatedClock>,
    sky: SyntheticSky,
    profile: InstrumentProfile,
}

fn rig(config: SimTcsConfig, field: Pointing, transparency: f64) -> Rig {
    let profile = InstrumentProfile::weave();
    let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(), None).unwrap());
    let mut tcs = SimTcs::new(config, clock.clone());
    tcs.slew(field).unwrap();
    let sky = SyntheticSky::default();
    let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None).unwrap();
    let camera = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        CameraConfig { transparency, ..CameraConfig::default() },
        CameraMode::Lifu,
        truth,
        Seeing::Fixed(0.8),
        11,
    );
    Rig { tcs, camera, clock, sky, profile }
}

/// A 10-s frame from the rig's camera, solved by `solver` against the catalogue to G = 20.5.
fn solve_a_frame(r: &mut Rig, solver: &mut Solver) -> ag_guide::lifu::Solution {
    let frame = r.camera.expose(&ExposeRequest { exposure_s: 10.0, window: None }).unwrap();
    let image = to_image(&frame);
    let ctx = frame_context(&image.header, &r.profile, "test").unwrap();
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &r.profile.lifu.plate_geometry(&r.profile.optics))
        .unwrap();
    let refs = reference_stars(&r.profile, &fa, &r.sky, 20.5, 150.0).unwrap();
    solver.solve(&r.profile, FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: 10.0 }, &ctx, &refs)
}

#[test]
fn the_solver_recovers_known_pointing_and_rotator_errors_at_any_sky_pa() {
    for pa in [0.0, 90.0, 213.0] {
        let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: pa };
        let config =
            SimTcsConfig { pointing_error_arcsec: (12.0, -7.0), rotator_error_deg: 0.2, ..SimTcsConfig::default() };
        let mut r = rig(config, field, 1.0);
        r.camera.set_image_motion(false);
        let mut solver = Solver::new(SolveConfig::lifu(&r.profile));
        let sol = solve_a_frame(&mut r, &mut solver);
        assert_eq!(sol.status, "matched", "PA {pa}: {}", sol.message);
        let pe = sol.pointing_error.unwrap();
        // The simulator's errors are in the ICRS tangent plane, the AG measures in the observed
        // one: they differ by the precession since J2000 (0.36 deg), 0.09 arcsec on 14 arcsec.
        assert!(
            (pe.east_arcsec - 12.0).abs() < 0.3 && (pe.north_arcsec + 7.0).abs() < 0.3,
            "PA {pa}: measured ({:.3}, {:.3}) arcsec",
            pe.east_arcsec,
            pe.north_arcsec
        );
        assert!((pe.pa_deg - 0.2).abs() < 0.01, "PA {pa}: rotation {:.4} deg", pe.pa_deg);
        assert!(sol.n_matched >= 10 && sol.rms_arcsec < 0.1, "{} matched, rms {}", sol.n_matched, sol.rms_arcsec);
    }
}

fn plan(field: Pointing) -> ObPlan {
    ObPlan {
        ob_id: 7,
        field,
        guide_star: None,
        exposures: 1,
        // 23 guide frames at the 8.5 s cadence (5 s exposures, 3 s camera readout).
        exposure_s: 200.0,
        readout_s: 0.0,
        dithers: Vec::new(),
        ephemeris: None,
    }
}

#[test]
fn acquisition_converges_and_guiding_holds_the_target() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    for strategy in [Strategy::Improved, Strategy::Baseline] {
        let config = SimTcsConfig {
            pointing_error_arcsec: (-18.0, 9.0),
            rotator_error_deg: -0.25,
            drift_arcsec_per_hour: (25.0, -10.0),
            wind_speed_m_s: 6.0,
            ..SimTcsConfig::default()
        };
        let mut r = rig(config, field, 1.0);
        let mut lifu = LifuConfig::new(&r.profile);
        lifu.apply(strategy);
        let mut guider = LifuGuider::new(&r.profile, lifu);
        let mut rows = Vec::new();
        let (acq, guiding) = guider
            .run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |row, _| rows.push(row))
            .unwrap();
        assert!(acq.success, "{strategy:?}: {}", acq.failure);
        assert!(acq.iterations <= 3, "{strategy:?}: {} iterations", acq.iterations);
        let g = guiding.unwrap();
        assert!(g.n_frames >= 20 && g.n_lost == 0, "{g:?}");
        // Truth: the telescope's remaining error (the simulator's, not the AG's).
        let (dx, dy, drot) = r.tcs.pointing_error().unwrap();
        assert!(dx.hypot(dy) < 0.5, "{strategy:?}: true error after guiding ({dx:.3}, {dy:.3}) arcsec");
        if strategy == Strategy::Improved {
            assert!(drot.abs() < 0.01, "rotation held: {drot} deg");
        }
        assert!(
            rows.iter().any(|r| r.phase == ag_guide::telemetry::Phase::Acquisition)
                && rows.iter().any(|r| r.phase == ag_guide::telemetry::Phase::Guiding)
        );
        assert!(rows.windows(2).all(|w| w[1].frame == w[0].frame + 1), "frames numbered in order");
    }
}

/// The improved AG hands over to guiding right after a move that its frame says will land
/// within the limit (20 arcsec off, 0.25 deg turned, the twin's offset accuracy): one frame, and
/// the telescope's true error at the first guide frame within the 0.25 arcsec limit. When the
/// AG is told the telescope's offsets are ten times worse, the same move is confirmed by a frame.
#[test]
fn a_move_the_frame_trusts_ends_acquisition_and_a_doubtful_one_is_confirmed() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    for fraction in [ag_guide::lifu::OFFSET_SIGMA_FRACTION, 10.0 * ag_guide::lifu::OFFSET_SIGMA_FRACTION] {
        let config = SimTcsConfig {
            pointing_error_arcsec: (-18.0, 9.0),
            rotator_error_deg: -0.25,
            offset_error: ag_sim::twin::OFFSET_ERROR,
            seed: 3,
            ..SimTcsConfig::default()
        };
        let mut r = rig(config, field, 1.0);
        let mut lifu = LifuConfig::new(&r.profile);
        lifu.apply(Strategy::Improved);
        if let Some(h) = lifu.handover_after_move.as_mut() {
            h.offset_sigma_fraction = fraction;
        }
        let mut guider = LifuGuider::new(&r.profile, lifu);
        let truth = r.tcs.clone();
        let mut at_handover = None;
        let (acq, guiding) = guider
            .run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |row, _| {
                if row.phase == ag_guide::telemetry::Phase::Guiding && at_handover.is_none() {
                    at_handover = truth.pointing_error();
                }
            })
            .unwrap();
        assert!(acq.success && guiding.is_some(), "{}", acq.failure);
        let (dx, dy, _) = at_handover.unwrap();
        if fraction == ag_guide::lifu::OFFSET_SIGMA_FRACTION {
            assert!(acq.handed_over_after_move && acq.iterations == 1, "{acq:?}");
            assert!(acq.warnings.iter().any(|w| w.contains("without a confirming frame")), "{:?}", acq.warnings);
            assert!(dx.hypot(dy) < 0.25, "true error at the first guide frame ({dx:.3}, {dy:.3}) arcsec");
        } else {
            assert!(!acq.handed_over_after_move && acq.iterations >= 2, "{acq:?}");
        }
    }
}

/// The twin's telescope holds the field's PA about where it points. A first frame 25 arcsec
/// East of a field at declination 70 deg, measured against the field's prediction, shows the
/// rotator's error less the meridians' convergence over those 25 arcsec (25 tan 70 deg arcsec,
/// 19.1 mdeg); the offset back takes that away again. The improved AG's first rotator move
/// leaves almost nothing; the paper's, as the twin models it, the 19 mdeg (0.55 arcsec at the
/// LIFU centre, 94 mm away, until a second frame finds it).
#[test]
fn the_pa_error_is_taken_where_the_telescope_points() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 70.0, sky_pa_deg: 40.0 };
    let convergence_deg = 25.0 * 70f64.to_radians().tan() / 3600.0;
    for at_actual in [true, false] {
        let config =
            SimTcsConfig { pointing_error_arcsec: (25.0, 0.0), rotator_error_deg: 0.1, ..SimTcsConfig::default() };
        let mut r = rig(config, field, 1.0);
        r.camera.set_image_motion(false);
        let mut lifu = LifuConfig::new(&r.profile);
        lifu.apply(Strategy::Improved);
        lifu.pa_at_actual_pointing = at_actual;
        // One 40-s frame and its correction, then stop: what the first rotator move left.
        lifu.max_iterations = 1;
        lifu.handover_after_move = None;
        lifu.short_first_exposure = None;
        lifu.acq_exposure_s = 40.0;
        let mut guider = LifuGuider::new(&r.profile, lifu);
        let truth = r.tcs.clone();
        let mut after_first = None;
        guider
            .run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |row, _| {
                if row.phase == ag_guide::telemetry::Phase::Acquisition && after_first.is_none() {
                    after_first = truth.pointing_error();
                }
            })
            .unwrap();
        let (_, _, drot) = after_first.expect("a first acquisition frame");
        let expected = if at_actual { 0.0 } else { convergence_deg };
        // 4 mdeg: the rotation one 40-s frame in 0.8 arcsec seeing measures to (1.1-2.9 mdeg off
        // for rotator errors of 0, 0.1 and 0.2 deg).
        assert!(
            (drot - expected).abs() < 0.004,
            "PA at the actual pointing {at_actual}: the rotator is left {:.2} mdeg off, expected {:.2}",
            drot * 1e3,
            expected * 1e3
        );
    }
}

#[test]
fn clouds_stop_acquisition_with_a_reason_and_the_telescope_untouched() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let config = SimTcsConfig { pointing_error_arcsec: (5.0, 5.0), ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1e-4);
    let mut guider = LifuGuider::new(&r.profile, LifuConfig::new(&r.profile));
    let (acq, guiding) =
        guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |_, _| {}).unwrap();
    assert!(!acq.success && guiding.is_none());
    assert!(acq.failure.contains("cloud"), "{}", acq.failure);
    assert!(acq.warnings.iter().any(|w| w.contains("lengthening the exposure")), "{:?}", acq.warnings);
    assert_eq!(r.tcs.state().unwrap().offset_arcsec, (0.0, 0.0), "no offset sent");
}

#[test]
fn a_solution_beyond_the_offset_limit_is_refused_and_an_encoder_fault_reported() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let config = SimTcsConfig { pointing_error_arcsec: (20.0, 0.0), ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    let mut lifu = LifuConfig::new(&r.profile);
    lifu.max_offset_arcsec = 5.0;
    let mut guider = LifuGuider::new(&r.profile, lifu);
    let (acq, _) =
        guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |_, _| {}).unwrap();
    assert!(!acq.success && acq.failure.contains("beyond the 5 arcsec limit"), "{}", acq.failure);
    assert_eq!(r.tcs.state().unwrap().offset_arcsec, (0.0, 0.0), "no offset sent");
    // A 1.5 deg rotator error: acquired, and reported as a possible encoder fault.
    let config = SimTcsConfig { rotator_error_deg: 1.5, ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    let mut guider = LifuGuider::new(&r.profile, LifuConfig::new(&r.profile));
    let (acq, _) =
        guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan(field), &mut |_, _| {}).unwrap();
    assert!(acq.success, "{}", acq.failure);
    assert!(acq.warnings.iter().any(|w| w.contains("rotator-encoder fault")), "{:?}", acq.warnings);
}

#[test]
fn empty_and_corrupt_frames_give_a_status_that_names_the_problem() {
    let profile = InstrumentProfile::weave();
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let r = rig(SimTcsConfig::default(), field, 1.0);
    let mut camera = r.camera;
    let frame = camera.expose(&ExposeRequest { exposure_s: 5.0, window: None }).unwrap();
    let ctx = frame_context(&to_image(&frame).header, &profile, "test").unwrap();
    let mut solver = Solver::new(SolveConfig::lifu(&profile));
    let flat = vec![1000.0f32; frame.nx * frame.ny];
    let sol = solver.solve(&profile, FrameView { data: &flat, nx: frame.nx, ny: frame.ny, exposure_s: 5.0 }, &ctx, &[]);
    assert_eq!(sol.status, "no_stars");
    assert!(sol.message.contains("all pixels are equal"), "{}", sol.message);
    let nan = vec![f32::NAN; frame.nx * frame.ny];
    let sol = solver.solve(&profile, FrameView { data: &nan, nx: frame.nx, ny: frame.ny, exposure_s: 5.0 }, &ctx, &[]);
    assert_eq!(sol.status, "no_stars", "{}", sol.message);
    let sol = solver.solve(&profile, FrameView { data: &flat[..100], nx: 10, ny: 10, exposure_s: 5.0 }, &ctx, &[]);
    assert_eq!(sol.status, "error");
    assert!(sol.message.contains("10 x 10"), "{}", sol.message);
}

#[test]
fn dithers_move_the_field_and_guiding_follows_without_losing_the_stars() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let config = SimTcsConfig { pointing_error_arcsec: (6.0, 4.0), rotator_error_deg: 0.05, ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    let mut guider = LifuGuider::new(&r.profile, LifuConfig::new(&r.profile));
    let plan = ObPlan {
        ob_id: 3,
        field,
        guide_star: None,
        exposures: 3,
        exposure_s: 60.0,
        readout_s: 10.0,
        dithers: vec![(0.0, 0.0), (8.0, 0.0), (0.0, -8.0)],
        ephemeris: None,
    };
    let (acq, g) = guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan, &mut |_, _| {}).unwrap();
    assert!(acq.success, "{}", acq.failure);
    let g = g.unwrap();
    assert_eq!(g.n_lost, 0, "{g:?}");
    // The TCS has the third exposure's field, and the telescope points at it.
    let s = r.tcs.state().unwrap();
    let want = ag_guide::lifu::dithered(&field, 0.0, -8.0);
    assert!((s.field.dec_deg - want.dec_deg).abs() < 1e-12 && (s.field.ra_deg - want.ra_deg).abs() < 1e-12);
    let (dx, dy, _) = r.tcs.pointing_error().unwrap();
    assert!(dx.hypot(dy) < 0.5, "true error after the dithers ({dx:.3}, {dy:.3}) arcsec");
}

#[test]
fn a_sparse_field_is_acquired_at_an_offset_and_the_telescope_returns_to_the_target() {
    // A shallow catalogue (G <= 15.5) at high latitude: a LIFU field with one or two stars.
    let sky = SyntheticSky { catalogue_limit_g: 15.5, ..SyntheticSky::default() };
    let profile = InstrumentProfile::weave();
    let mut tried = 0;
    for k in 0..200 {
        let field = Pointing { ra_deg: 150.0 + 0.2 * k as f64, dec_deg: 38.0, sky_pa_deg: 0.0 };
        let config = SimTcsConfig { pointing_error_arcsec: (4.0, -3.0), ..SimTcsConfig::default() };
        let mut r = rig(config, field, 1.0);
        r.sky = sky;
        let mut lifu = LifuConfig::new(&profile);
        lifu.solve.mag_range.1 = 15.5;
        let mut guider = LifuGuider::new(&profile, lifu);
        let plan = ObPlan {
            ob_id: 1,
            field,
            guide_star: None,
            exposures: 1,
            exposure_s: 30.0,
            readout_s: 0.0,
            dithers: Vec::new(),
            ephemeris: None,
        };
        let Ok((acq, _)) = guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan, &mut |_, _| {})
        else {
            continue; // no guide star at all on the detector: not this test's case
        };
        if !acq.warnings.iter().any(|w| w.starts_with("sparse field")) {
            continue;
        }
        tried += 1;
        assert!(acq.success, "field {k}: {} ({:?})", acq.failure, acq.warnings);
        // Back at the target: the offset was undone exactly, the pointing error is gone.
        let (dx, dy, _) = r.tcs.pointing_error().unwrap();
        assert!(dx.hypot(dy) < 0.6, "field {k}: true error ({dx:.2}, {dy:.2}) arcsec after returning");
        if tried == 3 {
            return;
        }
    }
    panic!("only {tried} sparse fields found in 200");
}

#[test]
fn a_moving_target_is_followed_through_its_ephemeris() {
    // 60 arcsec/h East and 30 arcsec/h South: a slow asteroid.
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let config = SimTcsConfig { pointing_error_arcsec: (5.0, -3.0), ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    let t0 = r.tcs.time();
    let eph = ag_guide::lifu::Ephemeris::uniform(&t0, field.ra_deg, field.dec_deg, 60.0 / 3600.0, -30.0 / 3600.0, 1.0)
        .unwrap();
    let mut guider = LifuGuider::new(&r.profile, LifuConfig::new(&r.profile));
    let plan = ObPlan {
        ob_id: 9,
        field,
        guide_star: None,
        exposures: 1,
        exposure_s: 600.0,
        readout_s: 0.0,
        dithers: Vec::new(),
        ephemeris: Some(eph.clone()),
    };
    let (acq, g) = guider.run_ob(&mut r.tcs, &mut r.camera, r.clock.as_ref(), &r.sky, &plan, &mut |_, _| {}).unwrap();
    assert!(acq.success, "{}", acq.failure);
    assert_eq!(g.unwrap().n_lost, 0);
    // The TCS's field is the ephemeris now (to one frame's motion), and the telescope points at it.
    let s = r.tcs.state().unwrap();
    let (ra, dec) = eph.at(&s.utc).unwrap();
    let sep = ag_catalog::separation_deg(ra, dec, s.field.ra_deg, s.field.dec_deg) * 3600.0;
    assert!(sep < 0.2, "field {sep:.3} arcsec from the ephemeris");
    let moved = ag_catalog::separation_deg(field.ra_deg, field.dec_deg, s.field.ra_deg, s.field.dec_deg) * 3600.0;
    assert!(moved > 8.0, "the target moved {moved:.1} arcsec");
    let (dx, dy, _) = r.tcs.pointing_error().unwrap();
    assert!(dx.hypot(dy) < 0.5, "true error ({dx:.2}, {dy:.2})");
    assert!(ag_guide::lifu::Ephemeris::new(&[(t0, 1.0, 2.0)]).is_err());
}

#[test]
fn the_free_scale_fit_sees_a_catalogue_one_per_cent_too_large() {
    use ag_guide::lifu::{free_scale, MatchRow};
    // Stars over the detector; measured where a catalogue scaled by 1 % about the centre (and
    // turned by 0.1 deg, shifted by 3 px) puts them.
    let (c, s) = (0.1f64.to_radians().cos(), 0.1f64.to_radians().sin());
    let rows = |scale: f64| -> Vec<MatchRow> {
        (0..12)
            .map(|k| {
                let (ex, ey) = (100.0 + 73.0 * k as f64, 900.0 - 61.0 * ((k * 7) % 12) as f64);
                let (u, v) = (ex - 536.0, ey - 488.0);
                MatchRow {
                    source_id: k,
                    x_px: 536.0 + 3.0 + (c * u - s * v) / scale,
                    y_px: 488.0 + (s * u + c * v) / scale,
                    expected_x_px: ex,
                    expected_y_px: ey,
                    err_px: (0.05, 0.05),
                    flux: 1e5,
                    g_mag: 15.0,
                    fwhm_px: 3.5,
                    snr: 100.0,
                }
            })
            .collect()
    };
    let s1 = free_scale(&rows(1.01)).unwrap();
    assert!((s1 - 1.0 / 1.01).abs() < 1e-9, "{s1}");
    assert!((free_scale(&rows(1.0)).unwrap() - 1.0).abs() < 1e-9);
    assert_eq!(free_scale(&rows(1.01)[..5]), None, "fewer than six stars: unknown");
}

/// A catalogue whose stars are shifted at random by `sigma_arcsec` in each axis (poor
/// astrometry, as the older catalogues' 0.3-1 arcsec), from the synthetic sky.
struct PoorAstrometry(SyntheticSky, f64);

impl ag_catalog::CatalogueSource for PoorAstrometry {
    fn name(&self) -> String {
        "synthetic sky, shifted".into()
    }
    fn cone(
        &self,
        ra: f64,
        dec: f64,
        radius: f64,
        g_max: Option<f64>,
    ) -> Result<Vec<ag_catalog::GaiaStar>, ag_catalog::CatalogError> {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = rand_distr::Normal::new(0.0, self.1 / 3600.0).unwrap();
        let mut stars = self.0.cone(ra, dec, radius, g_max)?;
        for s in &mut stars {
            s.star.ra_deg += n.sample(&mut rng) / s.star.dec_deg.to_radians().cos();
            s.star.dec_deg += n.sample(&mut rng);
        }
        Ok(stars)
    }
}

/// Residuals and fluxes tested before a LIFU solution is believed (issue 18): on a simulated
/// frame, the right catalogue fits (chi-square per degree of freedom near or below 1, the
/// fluxes following the magnitudes to a few hundredths); the same catalogue with its stars
/// shifted by 1 arcsec rms is refused by the chi-square; with its ids (and magnitudes) shuffled
/// among the positions, the positions fit but the fluxes do not follow the magnitudes, and the
/// solution is refused rather than naming the wrong stars.
#[test]
fn a_catalogue_with_poor_astrometry_or_shuffled_ids_is_refused_not_matched() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 0.0 };
    let config =
        SimTcsConfig { pointing_error_arcsec: (12.0, -7.0), rotator_error_deg: 0.2, ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    let frame = r.camera.expose(&ExposeRequest { exposure_s: 10.0, window: None }).unwrap();
    let image = to_image(&frame);
    let ctx = frame_context(&image.header, &r.profile, "test").unwrap();
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &r.profile.lifu.plate_geometry(&r.profile.optics))
        .unwrap();
    let solve = |refs: &[ag_guide::lifu::RefStar]| {
        Solver::new(SolveConfig::lifu(&r.profile)).solve(
            &r.profile,
            FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: 10.0 },
            &ctx,
            refs,
        )
    };
    let refs = reference_stars(&r.profile, &fa, &r.sky, 20.5, 150.0).unwrap();
    let good = solve(&refs);
    assert_eq!(good.status, "matched", "{}", good.message);
    let chi2 = good.chi2_dof.unwrap();
    let phot = ag_guide::lifu::photometric_scatter(&good.matches).unwrap();
    eprintln!("right catalogue: {} matched, chi2/dof {chi2:.3}, photometric scatter {phot:.3} mag", good.n_matched);
    assert!(chi2 < 1.5 && phot < 0.2, "chi2/dof {chi2}, scatter {phot} mag");
    let poor = reference_stars(&r.profile, &fa, &PoorAstrometry(r.sky, 1.0), 20.5, 150.0).unwrap();
    let s = solve(&poor);
    eprintln!("1 arcsec catalogue: {} {}", s.status, s.message);
    assert_ne!(s.status, "matched", "a catalogue 1 arcsec rms off was believed: rms {} arcsec", s.rms_arcsec);
    assert!(s.message.contains("chi-square"), "{}", s.message);
    // Ids and magnitudes moved one place along (sorted by brightness, so each star takes a
    // neighbour's name and magnitude, and the bright ones the faint ones').
    let mut shuffled = refs.clone();
    let n = shuffled.len();
    for k in 0..n {
        shuffled[k].source_id = refs[(k + n / 2) % n].source_id;
        shuffled[k].g_mag = refs[(k + n / 2) % n].g_mag;
    }
    let s = solve(&shuffled);
    eprintln!("shuffled ids: {} {}", s.status, s.message);
    assert_ne!(s.status, "matched", "shuffled ids were believed: {:?}", s.matches.iter().take(3).collect::<Vec<_>>());
}

/// A detection filter far narrower than the stars fails every star's fit, and then no usable
/// star is left to re-measure the seeing: the solver follows the widths of the failed fits
/// instead (2.5-arcsec seeing against the filter for 0.8 arcsec it starts with) and matches.
/// Before that fallback this frame gave `no_stars`: "only 1 usable star detected where 18 were
/// expected (115 sources in all)".
#[test]
fn a_filter_far_narrower_than_the_stars_still_follows_the_seeing() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let config = SimTcsConfig { pointing_error_arcsec: (12.0, -7.0), ..SimTcsConfig::default() };
    let mut r = rig(config, field, 1.0);
    r.camera.set_sky(1.0, CameraConfig::default().sky_e_per_px_s, Seeing::Fixed(2.5));
    let mut solver = Solver::new(SolveConfig::lifu(&r.profile));
    let start = solver.fwhm_px();
    let sol = solve_a_frame(&mut r, &mut solver);
    assert_eq!(sol.status, "matched", "{}", sol.message);
    // 2.5 arcsec is 10.9 px; the filter started at 3.5.
    assert!(solver.fwhm_px() > 2.0 * start, "filter {start:.1} -> {:.1} px", solver.fwhm_px());
    let pe = sol.pointing_error.unwrap();
    assert!((pe.east_arcsec - 12.0).abs() < 0.5 && (pe.north_arcsec + 7.0).abs() < 0.5, "{pe:?}");
}

/// A guide star of a given brightness is isolated as the AG's own choice is: no catalogue star
/// within `guide_isolation_arcsec` brighter than it + 2.5 mag. Seed 77 of the paper run's LIFU
/// OBs asked for G = 17.24 and was given a binary's companion (G = 17.50) 2 arcsec from its
/// G = 16.01 primary, which the baseline's box took for it: lost in every guide frame.
#[test]
fn a_guide_star_of_a_given_brightness_has_no_bright_neighbour() {
    let field = Pointing { ra_deg: 157.97464904537924, dec_deg: 64.99794369327502, sky_pa_deg: 289.75943861879546 };
    let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2026-11-27T03:28:53.169Z").unwrap(), None).unwrap());
    let mut tcs = SimTcs::new(SimTcsConfig::default(), clock);
    tcs.slew(field).unwrap();
    let profile = InstrumentProfile::weave();
    let sky = SyntheticSky::default();
    let config = LifuConfig::new(&profile);
    let iso = config.guide_isolation_arcsec;
    let guider = LifuGuider::new(&profile, config);
    let catalogue = ag_catalog::CatalogueSource::cone(&sky, 159.03, 64.84, 0.6, None).unwrap();
    let companion = 27_232_715_321_376_795;
    assert!(catalogue.iter().any(|s| s.source_id == companion), "the case's companion is in the catalogue");
    let mut chosen = 0;
    for k in 0..=20 {
        let g = 15.0 + 0.25 * k as f64;
        let Some(id) = guider.star_near_magnitude(&tcs, &sky, g).unwrap() else { continue };
        chosen += 1;
        let s = catalogue.iter().find(|s| s.source_id == id).expect("the chosen star in the catalogue");
        assert!((s.g_mag - g).abs() < 1.0, "G = {g}: chose G = {}", s.g_mag);
        for n in catalogue.iter().filter(|n| n.source_id != id && n.g_mag < s.g_mag + 2.5) {
            let d = ag_catalog::separation_deg(s.star.ra_deg, s.star.dec_deg, n.star.ra_deg, n.star.dec_deg) * 3600.0;
            assert!(
                d >= iso,
                "G = {g}: star {id} (G {:.2}) has {} (G {:.2}) {d:.1} arcsec away",
                s.g_mag,
                n.source_id,
                n.g_mag
            );
        }
    }
    assert!(chosen >= 15, "a guide star for {chosen} of 21 magnitudes");
    assert_ne!(guider.star_near_magnitude(&tcs, &sky, 17.2421045409329).unwrap(), Some(companion));
}
