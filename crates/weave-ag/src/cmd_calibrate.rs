//! `weave-ag calibrate positions|orientations --simulate`: the MOS fibre calibrations run end to
//! end against the simulated TCS and camera (`ag_harness::calibration`). The comparison is
//! printed as JSON; the new CAL.csv is written only when every fibre was measured (accepted).

use std::path::Path;

use ag_astrometry::InstrumentProfile;
use ag_harness::calibration::{run_calibration, CalibrationKind};
use anyhow::{bail, Result};
use serde_json::json;

use crate::output::AtomicFile;

/// Run it.
pub fn run(what: &str, seed: u64, output: &Path) -> Result<()> {
    let kind: CalibrationKind = what.parse().map_err(|e| anyhow::anyhow!("calibrate {e}"))?;
    let run = run_calibration(kind, seed)?;
    if run.accepted {
        let mut f = AtomicFile::create(output)?;
        ag_guide::mos::write_calibration(&InstrumentProfile::weave(), &run.new_calibration, f.writer())?;
        f.commit()?;
    }
    let rows: Vec<serde_json::Value> = run
        .fibres
        .iter()
        .map(|f| {
            let u = &f.update;
            json!({"fibre_id": u.fibre_id, "old": [u.old.0, u.old.1], "new": [u.new.0, u.new.1], "change": u.change,
                   "quality": u.quality, "truth_error": f.truth_error})
        })
        .collect();
    let report = json!({
        "calibration": what,
        "simulated": true,
        "accepted": run.accepted,
        "written": if run.accepted { json!(output.display().to_string()) } else { serde_json::Value::Null },
        "fibres": rows,
    });
    crate::output::print_line(&serde_json::to_string_pretty(&report)?)?;
    if !run.accepted {
        bail!("only {} of {} fibres measured: calibration not written", run.fibres.len(), run.new_calibration.len());
    }
    Ok(())
}
