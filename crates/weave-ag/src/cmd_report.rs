//! `weave-ag report INPUT... --out DIR`: the paper's per-OB statistics from telemetry CSV files
//! (equations 6-10) and their summary per mode, as DIR/report.json. Files that cannot be read
//! are reported by name and skipped; the rest is analysed. (Plots and the HTML page: to come.)

use std::path::{Path, PathBuf};

use ag_report::telemetry::{ob_stats, read_csv, Row};
use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::output::AtomicFile;

fn quantile(v: &[f64], q: f64) -> serde_json::Value {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    json!(v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f)
}

fn num(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

/// Run it.
pub fn run(inputs: &[PathBuf], out: &Path) -> Result<()> {
    let mut rows: Vec<Row> = Vec::new();
    let mut skipped = Vec::new();
    for p in inputs {
        match read_csv(p) {
            Ok(mut r) => rows.append(&mut r),
            Err(e) => {
                eprintln!("weave-ag: warning: skipping {e}");
                skipped.push(e);
            }
        }
    }
    if rows.is_empty() {
        bail!("no telemetry to analyse ({} file(s) skipped)", skipped.len());
    }
    let stats = ob_stats(&rows);
    let obs: Vec<serde_json::Value> = stats
        .iter()
        .map(|s| {
            json!({
                "ob_id": s.ob_id, "mode": s.mode, "n_frames": s.n_frames,
                "rms_x_arcsec": num(s.rms_x_arcsec), "rms_y_arcsec": num(s.rms_y_arcsec),
                "rms_xy_arcsec": num(s.rms_xy_arcsec), "rms_rot_mdeg": num(s.rms_rot_mdeg),
                "cumulative_x_arcsec": s.cumulative.0, "cumulative_y_arcsec": s.cumulative.1,
                "cumulative_rot_mdeg": s.cumulative.2,
                "acquisition_frames": s.acquisition.0, "acquisition_duration_s": num(s.acquisition.1),
                "psd": {"frequency_hz": s.psd.0, "x": s.psd.1, "y": s.psd.2},
            })
        })
        .collect();
    let mut summary = serde_json::Map::new();
    for mode in ["LIFU", "MOS"] {
        let m: Vec<_> = stats.iter().filter(|s| s.mode == mode).collect();
        if m.is_empty() {
            continue;
        }
        let xy: Vec<f64> = m.iter().map(|s| s.rms_xy_arcsec).collect();
        let fin: Vec<f64> = xy.iter().copied().filter(|v| v.is_finite()).collect();
        summary.insert(
            mode.to_string(),
            json!({
                "n_obs": m.len(),
                "rms_xy_median_arcsec": quantile(&xy, 0.5),
                "rms_xy_p90_arcsec": quantile(&xy, 0.9),
                "fraction_rms_xy_below_0.3": if fin.is_empty() { serde_json::Value::Null } else { json!(fin.iter().filter(|v| **v <= 0.3).count() as f64 / fin.len() as f64) },
                "acquisition_frames_median": quantile(&m.iter().map(|s| s.acquisition.0 as f64).collect::<Vec<_>>(), 0.5),
                "acquisition_frames_p90": quantile(&m.iter().map(|s| s.acquisition.0 as f64).collect::<Vec<_>>(), 0.9),
                "acquisition_duration_median_s": quantile(&m.iter().map(|s| s.acquisition.1).collect::<Vec<_>>(), 0.5),
            }),
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let report = json!({"summary": summary, "obs": obs, "skipped": skipped, "inputs": inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>()});
    let mut f = AtomicFile::create(&out.join("report.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &report)?;
    f.commit()?;
    crate::output::print_line(&serde_json::to_string_pretty(
        &json!({"summary": report["summary"], "skipped": report["skipped"]}),
    )?)?;
    Ok(())
}
