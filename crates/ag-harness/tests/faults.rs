//! The fault plan (issue 18): each fault injected between the AG and its simulated devices
//! while guiding, and what the AG does about it, checked in the telemetry and the OB's result.
//! None may produce a correction beyond the gate, a panic, or a lost row.

use ag_harness::{draw, run_scenario, Conditions, SimulateOptions};
use ag_telemetry::{FrameStatus, Phase, TelemetryRow};

/// A nominal OB of 1800 s with `faults`; its summary and rows.
fn run(faults: &str, mos: bool, seed: u64) -> (ag_harness::ObSummary, Vec<TelemetryRow>) {
    let sc = draw(&SimulateOptions {
        conditions: Conditions::Nominal,
        seed,
        exposures: 1,
        exposure_time: 1800.0,
        mos,
        faults: faults.parse().unwrap(),
        ..Default::default()
    })
    .unwrap();
    if !faults.is_empty() {
        assert!(sc.to_line().contains(&format!("faults={}", sc.faults)), "the replay line carries the plan");
        assert_eq!(ag_harness::Scenario::from_line(&sc.to_line()).unwrap(), sc, "and replays it");
    }
    let mut sink = |_: &TelemetryRow| Ok(());
    let out = run_scenario(&sc, 1, &mut sink).unwrap_or_else(|e| panic!("{faults}: {e}"));
    let gate = ag_guide::engine::CorrectionGate::default();
    for r in out.rows.iter().filter(|r| r.phase == Phase::Guiding) {
        assert!(r.applied_dx_arcsec.abs() <= gate.max_step_arcsec && r.applied_dy_arcsec.abs() <= gate.max_step_arcsec);
        assert!(r.applied_drot_mdeg.abs() <= gate.max_step_rot_deg * 1000.0, "{r:?}");
    }
    let frames: Vec<u32> = out.rows.iter().map(|r| r.frame).collect();
    assert!(frames.windows(2).all(|w| w[1] == w[0] + 1), "every frame recorded, in order: {frames:?}");
    (out.summary, out.rows)
}

fn statuses(rows: &[TelemetryRow]) -> Vec<FrameStatus> {
    rows.iter().filter(|r| r.phase == Phase::Guiding).map(|r| r.status).collect()
}

fn describe(s: &ag_harness::ObSummary, rows: &[TelemetryRow]) -> String {
    format!(
        "acq {} {:?}; guiding {:?}; statuses {:?}",
        s.acquisition.success,
        s.acquisition.failure,
        s.guiding.as_ref().map(|g| (g.n_frames, g.n_lost, g.failure.clone(), g.rms_xy_arcsec)),
        statuses(rows)
    )
}

fn warned(s: &ag_harness::ObSummary, what: &str) -> bool {
    s.guiding.as_ref().is_some_and(|g| g.warnings.iter().any(|w| w.contains(what)))
}

/// Ridden through: the OB guided to its end, with the warnings that say what happened.
fn ridden(faults: &str, mos: bool, says: &[&str]) -> (ag_harness::ObSummary, Vec<TelemetryRow>) {
    let (s, rows) = run(faults, mos, 3);
    let g = s.guiding.as_ref().unwrap_or_else(|| panic!("{faults}: {}", describe(&s, &rows)));
    assert_eq!(g.failure, None, "{faults}: {}", describe(&s, &rows));
    for w in says {
        assert!(warned(&s, w), "{faults}: no warning with {w:?}: {:?}", g.warnings);
    }
    assert!(g.rms_xy_arcsec.unwrap() < 0.5, "{faults}: {}", describe(&s, &rows));
    (s, rows)
}

#[test]
fn the_camera_timing_out_or_restarting_is_retried_with_backoff_and_guiding_resumes() {
    let clean = run("", false, 3).0.guiding.unwrap().n_frames;
    let (s, _) = ridden("camera_timeout@600+60", false, &["camera timed out", "attempt 1", "camera: back after"]);
    let n = s.guiding.unwrap().n_frames;
    assert!(n < clean && n > clean - 20, "frames {n} (clean {clean})");
    ridden("camera_restart@600+45", false, &["restarting", "camera: back after"]);
    ridden("camera_timeout@600+60", true, &["camera timed out", "camera: back after"]);
}

#[test]
fn a_camera_dead_for_longer_than_the_timeout_ends_the_ob_failed_with_the_reason() {
    let (s, rows) = run("camera_restart@600+3000", false, 3);
    let f = s.guiding.as_ref().and_then(|g| g.failure.clone()).unwrap_or_default();
    assert!(f.contains("camera") && f.contains("still failing after"), "{}", describe(&s, &rows));
}

#[test]
fn blank_and_cut_short_frames_are_skipped_and_guiding_goes_on() {
    let (_, rows) = ridden("blank_frame@600+60", false, &["possible cloud", "stars back after"]);
    assert!(statuses(&rows).iter().filter(|s| **s == FrameStatus::NoStars).count() >= 5);
    // A frame a third short of its size never reaches the measurement (it panicked there once).
    ridden("corrupt_frame@600+30", false, &["cut short", "camera: back after"]);
}

#[test]
fn a_tcs_that_refuses_or_drops_corrections_gets_none_recorded_as_applied_and_guiding_goes_on() {
    let (_, rows) = ridden("tcs_refuses@600+60", false, &["TCS refused", "TCS: back after"]);
    let t0 = ag_astrometry::UtcTime::parse_iso(&rows[0].time_utc).unwrap();
    let in_window = |r: &&TelemetryRow| {
        let t = ag_astrometry::UtcTime::parse_iso(&r.time_utc).unwrap().seconds_since(&t0).unwrap();
        r.phase == Phase::Guiding && (625.0..650.0).contains(&t)
    };
    let refused: Vec<&TelemetryRow> = rows.iter().filter(in_window).collect();
    assert!(!refused.is_empty());
    for r in refused {
        assert_eq!((r.applied_dx_arcsec, r.applied_dy_arcsec), (0.0, 0.0), "refused, so none applied: {r:?}");
    }
    ridden("tcs_drop@600+60", false, &["TCS connection lost", "TCS: back after"]);
    ridden("tcs_refuses@600+60", true, &["TCS refused"]);
}

#[test]
fn clouds_pause_corrections_and_guiding_resumes_when_the_stars_are_back_or_ends_after_ten_minutes() {
    let (_, rows) = ridden("cloud@600+240", false, &["possible cloud", "stars back after"]);
    let dark = statuses(&rows).iter().filter(|s| **s == FrameStatus::NoStars).count();
    assert!(dark >= 20, "{dark} frames without a star");
    for r in rows.iter().filter(|r| r.status == FrameStatus::NoStars) {
        assert_eq!((r.applied_dx_arcsec, r.applied_dy_arcsec), (0.0, 0.0), "nothing sent blind: {r:?}");
    }
    ridden("cloud@600+240", true, &["possible cloud", "stars back after"]);
    let (s, rows) = run("cloud@600+1100", false, 3);
    let f = s.guiding.as_ref().and_then(|g| g.failure.clone()).unwrap_or_default();
    assert!(f.contains("no star on any guide frame"), "{}", describe(&s, &rows));
}

#[test]
fn a_trail_a_saturated_star_and_a_rotator_glitch_in_the_header_are_measured_through_and_saturation_said() {
    ridden("trail@600+8", false, &[]);
    ridden("saturated@600+60", false, &["guide star not measured (saturated", "guide star measured again"]);
    ridden("rotator_glitch@600+30", false, &[]);
}

/// The largest change (arcsec) a fault made to the measured error of a guide frame, against
/// the same OB without it (same seed: the same sky, noise and telescope), frame for frame, over
/// guide frames from `t0_s` to `t1_s` after the first row (the fault plan's clock starts at the
/// set-up, some seconds before the first frame); and how many frames were compared.
fn largest_change(faulted: &[TelemetryRow], clean: &[TelemetryRow], t0_s: f64, t1_s: f64) -> (f64, usize) {
    let start = ag_astrometry::UtcTime::parse_iso(&clean[0].time_utc).unwrap();
    let mut worst = (0.0f64, 0);
    for c in clean.iter().filter(|r| r.phase == Phase::Guiding && r.dx_arcsec.is_finite()) {
        let t = ag_astrometry::UtcTime::parse_iso(&c.time_utc).unwrap().seconds_since(&start).unwrap();
        if !(t0_s..t1_s).contains(&t) {
            continue;
        }
        if let Some(f) = faulted.iter().find(|f| f.frame == c.frame && f.dx_arcsec.is_finite()) {
            worst = (worst.0.max((f.dx_arcsec - c.dx_arcsec).hypot(f.dy_arcsec - c.dy_arcsec)), worst.1 + 1);
        }
    }
    worst
}

/// A cosmic ray on the guide star in every frame for a minute, and an aircraft across it (a
/// broad band and its lights): guiding holds, every correction within the gate, and no frame's
/// measured error moves by more than 0.2 arcsec (two thirds of the 0.3 arcsec requirement)
/// against the same OB without the fault (LIFU and MOS). The change includes the closed loop's:
/// once one correction differs, the telescope is elsewhere for every later frame.
#[test]
fn a_cosmic_ray_on_the_guide_star_and_an_aircraft_across_it_do_not_throw_guiding() {
    for mos in [false, true] {
        let (_, clean) = run("", mos, 3);
        for plan in ["cosmic@600+60", "aircraft@600+8"] {
            let (_, rows) = ridden(plan, mos, &[]);
            let (change, n) = largest_change(&rows, &clean, 580.0, 700.0);
            let mode = if mos { "MOS" } else { "LIFU" };
            eprintln!("{plan} ({mode}): largest change of a frame's measured error {change:.3} arcsec over {n} frames");
            assert!(n >= 5 && change > 0.0, "{plan} ({mode}): the fault reached no frame compared ({n})");
            assert!(change < 0.2, "{plan} ({mode}): a frame's error moved by {change:.3} arcsec");
        }
    }
}
