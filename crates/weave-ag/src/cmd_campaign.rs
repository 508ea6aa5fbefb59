//! `weave-ag campaign`: many simulated OBs (seeds S, S+1, ...) in parallel on all cores, each
//! with conditions drawn as `simulate` draws them, then the statistics the paper's Table 2 gives:
//! acquisition success, iterations, final error, guiding rms (the AG's and the truth).

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde_json::{json, Value};

use crate::cmd_simulate::{draw, run_scenario, SimulateOptions};
use crate::output::AtomicFile;
use ag_guide::telemetry::CsvTelemetry;

/// Options of a campaign.
pub struct CampaignOptions {
    /// OBs.
    pub obs: usize,
    /// First seed.
    pub seed: u64,
    /// The paper's algorithm.
    pub baseline: bool,
    /// Science exposures per OB.
    pub exposures: u32,
    /// Their length (s).
    pub exposure_time: f64,
    /// MOS instead of LIFU.
    pub mos: bool,
}

fn quantile(v: &[f64], q: f64) -> Value {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return Value::Null;
    }
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    json!(v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f)
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut v = v;
    for p in path {
        v = &v[*p];
    }
    v.as_f64().unwrap_or(f64::NAN)
}

/// Run the campaign into `out`: telemetry.csv (all OBs), obs.json (each OB's summary),
/// campaign.json (the statistics) and report/ (`weave-ag report` of the telemetry).
pub fn run(o: &CampaignOptions, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let done = AtomicUsize::new(0);
    let wall = std::time::Instant::now();
    let results: Vec<Result<(Value, Vec<ag_guide::telemetry::TelemetryRow>)>> = (0..o.obs)
        .into_par_iter()
        .map(|k| {
            let seed = o.seed + k as u64;
            let sc = draw(&SimulateOptions {
                seed,
                exposures: o.exposures,
                exposure_time: o.exposure_time,
                baseline: o.baseline,
                mos: o.mos,
                ..SimulateOptions::default()
            })?;
            let outcome = run_scenario(&sc, k as u64 + 1, &mut |_| Ok(()))
                .with_context(|| format!("OB {} (seed {seed}): {}", k + 1, sc.to_line()))?;
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            if n % 10 == 0 || n == o.obs {
                eprintln!("campaign: {n}/{} OBs ({:.0} s)", o.obs, wall.elapsed().as_secs_f64());
            }
            Ok((outcome.summary, outcome.rows))
        })
        .collect();
    let file = std::fs::File::create(out.join("telemetry.csv"))
        .with_context(|| format!("creating {}", out.join("telemetry.csv").display()))?;
    let mut csv = CsvTelemetry::new(std::io::BufWriter::new(file))?;
    let mut summaries = Vec::new();
    let mut errors = Vec::new();
    for r in results {
        match r {
            Ok((s, rows)) => {
                for row in &rows {
                    csv.write(row)?;
                }
                summaries.push(s);
            }
            Err(e) => errors.push(format!("{e:#}")),
        }
    }
    let acq_ok: Vec<&Value> = summaries.iter().filter(|s| s["acquisition"]["success"] == json!(true)).collect();
    let iterations: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "iterations"])).collect();
    let final_err: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "final_error_arcsec"])).collect();
    let duration: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "duration_s"])).collect();
    let true_rms: Vec<f64> = acq_ok.iter().map(|s| num(s, &["guiding", "true_rms_xy_arcsec"])).collect();
    let ag_rms: Vec<f64> = acq_ok.iter().map(|s| num(s, &["guiding", "rms_xy_arcsec"])).collect();
    let below = |v: &[f64], t: f64| {
        let f: Vec<&f64> = v.iter().filter(|x| x.is_finite()).collect();
        if f.is_empty() {
            Value::Null
        } else {
            json!(f.iter().filter(|x| ***x < t).count() as f64 / f.len() as f64)
        }
    };
    let failures: Vec<Value> = summaries
        .iter()
        .filter(|s| s["acquisition"]["success"] != json!(true))
        .map(|s| json!({"seed": s["seed"], "failure": s["acquisition"]["failure"], "replay": s["replay"]}))
        .collect();
    let stats = json!({
        "obs": o.obs,
        "mode": if o.mos { "MOS" } else { "LIFU" },
        "strategy": if o.baseline { "baseline" } else { "improved" },
        "first_seed": o.seed,
        "exposures": o.exposures,
        "exposure_time_s": o.exposure_time,
        "errors": errors,
        "acquisition": {
            "success_rate": acq_ok.len() as f64 / summaries.len().max(1) as f64,
            "iterations_median": quantile(&iterations, 0.5),
            "iterations_p90": quantile(&iterations, 0.9),
            "duration_median_s": quantile(&duration, 0.5),
            "final_error_median_arcsec": quantile(&final_err, 0.5),
            "final_error_p90_arcsec": quantile(&final_err, 0.9),
            "failures": failures,
        },
        "guiding": {
            "true_rms_xy_median_arcsec": quantile(&true_rms, 0.5),
            "true_rms_xy_p90_arcsec": quantile(&true_rms, 0.9),
            "fraction_true_rms_below_0.3": below(&true_rms, 0.3),
            "ag_rms_xy_median_arcsec": quantile(&ag_rms, 0.5),
        },
        "wall_s": wall.elapsed().as_secs_f64(),
    });
    let mut f = AtomicFile::create(&out.join("obs.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &summaries)?;
    f.commit()?;
    let mut f = AtomicFile::create(&out.join("campaign.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &stats)?;
    f.writer().flush()?;
    f.commit()?;
    drop(csv);
    // The report of the whole campaign, from its telemetry.
    crate::cmd_report::write_report(&[out.join("telemetry.csv")], &out.join("report"))?;
    crate::output::print_line(&serde_json::to_string_pretty(&stats)?)?;
    Ok(())
}
