//! `weave-ag calibrate positions|orientations --simulate`: the MOS fibre calibrations run end to
//! end against the simulated TCS and camera, whose fibres sit (seeded) up to 2 px and 3 deg away
//! from the stored calibration. The comparison is printed as JSON; the new CAL.csv is written
//! only when every fibre was measured (accepted).

use std::path::Path;
use std::sync::Arc;

use ag_astrometry::{InstrumentProfile, ObservingConditions, PixelXY, Pointing, UtcTime};
use ag_catalog::CatalogueSource;
use ag_devices::{SimulatedClock, Tcs};
use ag_guide::mos::{default_calibration, FibreCalibration};
use ag_guide::mos_calib::{lamp_positions, streak_orientations};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::setup::{allocate_guide_fibres, fibre_setups};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use serde_json::json;

use crate::output::AtomicFile;

/// Run it.
pub fn run(what: &str, seed: u64, output: &Path) -> Result<()> {
    let positions = match what {
        "positions" => true,
        "orientations" => false,
        other => bail!("calibrate {other:?}: expected positions or orientations"),
    };
    let profile = InstrumentProfile::weave();
    let field = Pointing { ra_deg: 150.0, dec_deg: 30.0, sky_pa_deg: 20.0 };
    let start = UtcTime::parse_iso("2026-03-10T22:30:00Z")?;
    let clock = Arc::new(SimulatedClock::new(start, None)?);
    let mut tcs = SimTcs::new(SimTcsConfig { seed, ..SimTcsConfig::default() }, clock);
    tcs.slew(field)?;
    let sky = SyntheticSky::default();
    let catalogue = sky.cone(field.ra_deg, field.dec_deg, 1.0, None)?;
    let c = tcs.config();
    let cond = ObservingConditions { utc: start, site: c.site, eop: c.eop, weather: c.weather };
    let guides = allocate_guide_fibres(&profile, &cond, &field, &catalogue, (13.0, 17.0), 0.9)?;
    // The truth: the fibres moved since the stored calibration.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut setups = fibre_setups(&profile, &guides);
    for s in &mut setups {
        s.ccd = PixelXY { x: s.ccd.x + rng.gen_range(-2.0..2.0), y: s.ccd.y + rng.gen_range(-2.0..2.0) };
        s.orientation_deg += rng.gen_range(-3.0..3.0);
    }
    let truth: Vec<(u32, PixelXY, f64)> = setups.iter().map(|s| (s.id, s.ccd, s.orientation_deg)).collect();
    let mut camera = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        CameraConfig::default(),
        CameraMode::Mos(setups),
        sky.truth_cone(field.ra_deg, field.dec_deg, 1.05, None)?,
        Seeing::Fixed(0.8),
        seed,
    );
    camera.set_image_motion(false);
    let stored = default_calibration(&profile);
    let targets = ag_harness::run::fibre_targets(&guides, &catalogue);
    // Orientation streaks need positions right first (the fibre images are found there).
    let mut cal: Vec<FibreCalibration> = stored.clone();
    if !positions {
        for c in &mut cal {
            if let Some(t) = truth.iter().find(|t| t.0 == c.fibre_id) {
                c.ccd = t.1;
            }
        }
    }
    let updates = if positions {
        lamp_positions(&profile, &mut camera, &cal, 1.0, 5.0)?
    } else {
        streak_orientations(&profile, &mut tcs, &mut camera, &targets, &cal, 10.0, 60.0)?
    };
    let rows: Vec<serde_json::Value> = updates
        .iter()
        .map(|u| {
            let t = truth.iter().find(|t| t.0 == u.fibre_id);
            let err =
                t.map(|t| if positions { (u.new.0 - t.1.x).hypot(u.new.1 - t.1.y) } else { (u.new.0 - t.2).abs() });
            json!({"fibre_id": u.fibre_id, "old": [u.old.0, u.old.1], "new": [u.new.0, u.new.1], "change": u.change,
                   "quality": u.quality, "truth_error": err})
        })
        .collect();
    let accepted = updates.len() == cal.len();
    let mut new_cal = cal.clone();
    for u in &updates {
        if let Some(c) = new_cal.iter_mut().find(|c| c.fibre_id == u.fibre_id) {
            if positions {
                c.ccd = PixelXY { x: u.new.0, y: u.new.1 };
            } else {
                c.orientation_deg = u.new.0;
            }
        }
    }
    if accepted {
        let mut f = AtomicFile::create(output)?;
        ag_guide::mos::write_calibration(&profile, &new_cal, f.writer())?;
        f.commit()?;
    }
    let report = json!({
        "calibration": what,
        "simulated": true,
        "accepted": accepted,
        "written": if accepted { json!(output.display().to_string()) } else { serde_json::Value::Null },
        "fibres": rows,
    });
    crate::output::print_line(&serde_json::to_string_pretty(&report)?)?;
    if !accepted {
        bail!("only {} of {} fibres measured: calibration not written", updates.len(), cal.len());
    }
    Ok(())
}
