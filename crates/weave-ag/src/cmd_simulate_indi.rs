//! `weave-ag simulate --devices indi`: one OB on a CCD and a mount on an INDI server (INDI's own
//! simulators, or real devices), run by `ag_service::indi::observe` as the service runs one;
//! this file only writes what it gave: telemetry.csv and ag.log as the frames come,
//! telemetry.fits and summary.json at the end.

use std::io::Write;
use std::path::Path;

use ag_astrometry::Pointing;
use ag_guide::telemetry::CsvWriter;
use ag_service::indi::{observe, IndiOptions, IndiRig};
use ag_telemetry::{Phase, TelemetryRow};
use anyhow::{Context, Result};
use serde_json::json;

/// What the OB asks: the field, the pointing error to rehearse with (arcsec East, North off
/// the field; zero: the mount's own), the science exposures.
pub struct IndiOb {
    /// The field.
    pub field: Pointing,
    /// See the struct.
    pub error: (f64, f64),
    /// Exposures and their length (s): guiding lasts their sum.
    pub exposures: (u32, f64),
}

fn rms(v: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = v.collect();
    (!v.is_empty()).then(|| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt())
}

/// Run the OB and write its files in `out`.
pub fn run(o: &IndiOptions, ob: &IndiOb, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("telemetry.csv");
    let file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut csv = CsvWriter::new(std::io::BufWriter::new(file))?;
    let log_path = out.join("ag.log");
    let mut log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let catalogue = o.open_catalogue().map_err(anyhow::Error::msg)?;
    let mut rig = IndiRig::connect(o).map_err(anyhow::Error::msg)?;
    writeln!(
        log,
        "weave-ag INDI OB: server {} camera {:?} mount {:?} field {} {} error {:?} arcsec",
        o.server, o.camera, o.mount, ob.field.ra_deg, ob.field.dec_deg, ob.error
    )?;
    let wall = std::time::Instant::now();
    let mut rows: Vec<TelemetryRow> = Vec::new();
    let mut failed: Option<String> = None;
    let mut record = |row: TelemetryRow| {
        let written = csv
            .write(&row)
            .map_err(|e| e.to_string())
            .and_then(|_| writeln!(log, "{}", ag_guide::telemetry::log_line(&row)).map_err(|e| e.to_string()));
        if let (Err(e), None) = (written, &failed) {
            failed = Some(e);
        }
        rows.push(row);
    };
    let observed =
        observe(&mut rig, &*catalogue, ob.field, ob.error, ob.exposures, &mut record).map_err(anyhow::Error::msg)?;
    if let Some(e) = failed {
        anyhow::bail!("writing the telemetry in {}: {e}", out.display());
    }
    let scale = observed.scale_arcsec;
    let setup = &rig.setup().orientations()[observed.prepared.orientation];
    let acq = &observed.acquisition;
    let guided: Vec<&TelemetryRow> =
        rows.iter().filter(|r| r.phase == Phase::Guiding && r.dx_arcsec.is_finite()).collect();
    let (rx, ry) = (rms(guided.iter().map(|r| r.dx_arcsec)), rms(guided.iter().map(|r| r.dy_arcsec)));
    let rxy = rx.zip(ry).map(|(x, y)| x.hypot(y));
    let final_error = acq.last_error.map(|(x, y, _)| x.hypot(y));
    let summary = json!({
        "devices": "indi", "server": o.server, "camera": o.camera, "mount": o.mount,
        "field": {"ra_deg": ob.field.ra_deg, "dec_deg": ob.field.dec_deg},
        "pointing_error_given_arcsec": [ob.error.0, ob.error.1],
        "setup": {"focal_length_mm": setup.focal_length_mm, "pixel_um": setup.pixel_um, "nx": setup.nx, "ny": setup.ny,
                  "scale_arcsec": scale, "target_px": [setup.target_px.0, setup.target_px.1],
                  "orientation_deg": setup.orientation_deg, "flip_x": setup.flip_x},
        "calibration": observed.prepared.calibration,
        "acquisition": {"success": acq.success, "iterations": acq.iterations, "duration_s": acq.duration_s,
                        "final_error_arcsec": final_error, "final_error_px": final_error.map(|e| e / scale),
                        "failure": (!acq.success).then(|| acq.failure.clone()), "warnings": acq.warnings},
        "guiding": observed.guiding.as_ref().map(|g| json!({
            "n_frames": g.n_frames, "n_lost": g.n_lost, "failure": (!g.failure.is_empty()).then(|| g.failure.clone()),
            "warnings": g.warnings, "rms_x_arcsec": rx, "rms_y_arcsec": ry, "rms_xy_arcsec": rxy,
            "rms_xy_px": rxy.map(|r| r / scale)})),
        "wall_s": wall.elapsed().as_secs_f64(),
    });
    writeln!(log, "weave-ag INDI OB end: {}", summary["acquisition"])?;
    crate::cmd_simulate::write_ob_end(out, &rows, &summary)
}
