//! Diagnostic behind BENCHMARKS.md ("LIFU autoguider", bad seeing): the rotation the LIFU solver
//! measures on a noise-free frame rendered at the exact pointing (no pointing, rotator or
//! tracking error, no wind), against seeing. Any rotation it reports is the solver's bias.
//!
//! Run: `cargo run --release -p ag-guide --example rotation_bias -- RA DEC PA [UTC]`, e.g. the
//! field of the paper-spread campaign's seed 62:
//! `cargo run --release -p ag-guide --example rotation_bias -- 228.75666107282643 8.88220434333428 341.05129723037976`.

use std::sync::Arc;

use ag_astrometry::*;
use ag_devices::{Camera, ExposeRequest, SimulatedClock, Tcs};
use ag_guide::context::frame_context;
use ag_guide::lifu::{reference_stars, FrameView, SolveConfig, Solver};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err("usage: rotation_bias RA DEC PA [UTC]".into());
    }
    let num = |i: usize| args[i].parse::<f64>().map_err(|e| format!("argument {}: {e}", i + 1));
    let field = Pointing { ra_deg: num(0)?, dec_deg: num(1)?, sky_pa_deg: num(2)? };
    let utc = args.get(3).map(String::as_str).unwrap_or("2026-04-01T23:45:00Z");
    let profile = InstrumentProfile::weave();
    let sky = SyntheticSky::default();
    for seeing in [0.7, 1.5, 2.5] {
        let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso(utc)?, None)?);
        let config = SimTcsConfig {
            pointing_error_arcsec: (0.0, 0.0),
            rotator_error_deg: 0.0,
            wind_speed_m_s: 0.0,
            ..SimTcsConfig::default()
        };
        let mut tcs = SimTcs::new(config, clock);
        tcs.slew(field)?;
        let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None)?;
        let mut cam = SimCamera::new(
            tcs.clone(),
            profile.clone(),
            CameraConfig::default(),
            CameraMode::Lifu,
            truth,
            Seeing::Fixed(seeing),
            3,
        );
        cam.set_noise(false);
        let frame = cam.expose(&ExposeRequest { exposure_s: 10.0, window: None })?;
        let ctx = frame_context(&ag_guide::frame::header_of(&frame), &profile, "noise-free frame")?;
        let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &profile.lifu.plate_geometry(&profile.optics))?;
        let refs = reference_stars(&profile, &fa, &sky, 20.5, 150.0)?;
        let mut sc = SolveConfig::lifu(&profile);
        sc.set_fwhm_arcsec(seeing, &profile);
        let mut solver = Solver::new(sc);
        let view = FrameView { data: &frame.data, nx: frame.nx, ny: frame.ny, exposure_s: 10.0 };
        let s = solver.solve(&profile, view, &ctx, &refs);
        let (tx, ty, tr) = tcs.pointing_error().ok_or("no truth")?;
        let pe = s.pointing_error;
        println!(
            "seeing {seeing}: {} ({} matched), rotation {:.2} mdeg (sigma {:.2}), error ({:.3}, {:.3}) arcsec; truth ({tx:.3}, {ty:.3}) arcsec, {:.2} mdeg",
            s.status,
            s.n_matched,
            s.drot_deg * 1e3,
            pe.map_or(f64::NAN, |p| p.pa_sigma_deg * 1e3),
            pe.map_or(f64::NAN, |p| p.east_arcsec),
            pe.map_or(f64::NAN, |p| p.north_arcsec),
            tr * 1e3
        );
    }
    Ok(())
}
