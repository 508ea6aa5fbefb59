//! `weave-ag campaign`: many simulated OBs (seeds S, S+1, ...) in parallel on all cores, each
//! with conditions drawn as `simulate` draws them (by default spread like the paper's dataset),
//! then the statistics the paper's Table 2 gives: acquisition success, iterations, final error,
//! guiding rms (the AG's and the truth), and the report of the telemetry. `--compare` runs the
//! same OBs with both algorithms and reports them side by side with the paper.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde_json::{json, Value};

use crate::cmd_simulate::{draw, run_scenario, Conditions, SimulateOptions};
use crate::output::AtomicFile;
use ag_guide::telemetry::CsvWriter;

/// Options of a campaign.
#[derive(Debug, Clone, Copy)]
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
    /// How conditions are drawn.
    pub conditions: Conditions,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

use ag_report::table2::{fraction_below, quantile};

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut v = v;
    for p in path {
        v = &v[*p];
    }
    v.as_f64().unwrap_or(f64::NAN)
}

/// Both algorithms on the same seeds: DIR/improved and DIR/baseline (each a whole campaign with
/// its report), then DIR/report with the two side by side and the paper's Table 2 beside them.
pub fn compare(o: &CampaignOptions, out: &Path) -> Result<()> {
    let mut both = serde_json::Map::new();
    for (name, baseline) in [("improved", false), ("baseline", true)] {
        let stats = run_quiet(&CampaignOptions { baseline, ..*o }, &out.join(name))?;
        both.insert(name.to_string(), stats);
    }
    let inputs = [out.join("improved").join("telemetry.csv"), out.join("baseline").join("telemetry.csv")];
    let report = crate::cmd_report::write_report(&inputs, &out.join("report"))?;
    crate::output::print_line(&serde_json::to_string_pretty(
        &json!({"campaigns": both, "report": report["summary_by_input"]}),
    )?)
}

/// Run the campaign into `out` and print its statistics (campaign.json).
pub fn run(o: &CampaignOptions, out: &Path) -> Result<Value> {
    let stats = run_quiet(o, out)?;
    crate::output::print_line(&serde_json::to_string_pretty(&stats)?)?;
    Ok(stats)
}

/// Run the campaign into `out`: telemetry.csv (all OBs), obs.json (each OB's summary),
/// campaign.json (the statistics) and report/ (`weave-ag report` of the telemetry).
fn run_quiet(o: &CampaignOptions, out: &Path) -> Result<Value> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let done = AtomicUsize::new(0);
    let wall = std::time::Instant::now();
    let bar = if o.progress { indicatif::ProgressBar::new(o.obs as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:40} {pos}/{len} OBs, {per_sec}, about {eta} left",
        )
        .map_err(|e| anyhow::anyhow!("progress bar: {e}"))?,
    );
    bar.set_prefix(format!(
        "campaign {} {}",
        if o.mos { "MOS" } else { "LIFU" },
        if o.baseline { "baseline" } else { "improved" }
    ));
    let results: Vec<Result<(Value, Vec<ag_guide::telemetry::TelemetryRow>)>> = (0..o.obs)
        .into_par_iter()
        .map(|k| {
            let seed = o.seed + k as u64;
            let sc = draw(&SimulateOptions {
                conditions: o.conditions,
                seed,
                exposures: o.exposures,
                exposure_time: o.exposure_time,
                baseline: o.baseline,
                mos: o.mos,
                ..SimulateOptions::default()
            })?;
            let outcome = run_scenario(&sc, k as u64 + 1, &mut |_| Ok(()))
                .with_context(|| format!("OB {} (seed {seed}): {}", k + 1, sc.to_line()))?;
            done.fetch_add(1, Ordering::Relaxed);
            bar.inc(1);
            Ok((outcome.summary, outcome.rows))
        })
        .collect();
    bar.finish_and_clear();
    if o.progress {
        eprintln!(
            "campaign: {} OBs in {:.1} s ({} failed to run)",
            done.load(Ordering::Relaxed),
            wall.elapsed().as_secs_f64(),
            results.iter().filter(|r| r.is_err()).count()
        );
    }
    let file = std::fs::File::create(out.join("telemetry.csv"))
        .with_context(|| format!("creating {}", out.join("telemetry.csv").display()))?;
    let mut csv = CsvWriter::new(std::io::BufWriter::new(file))?;
    // The AG log of every OB in order: its replay line, a line per frame, its result.
    let log_path = out.join("ag.log");
    let mut log = std::io::BufWriter::new(
        std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?,
    );
    let mut summaries = Vec::new();
    let mut errors = Vec::new();
    for (k, r) in results.into_iter().enumerate() {
        match r {
            Ok((s, rows)) => {
                writeln!(log, "{}", s["replay"].as_str().unwrap_or("weave-ag-replay ?"))?;
                for row in &rows {
                    csv.write(row)?;
                    writeln!(log, "{}", ag_guide::telemetry::log_line(row))?;
                }
                writeln!(log, "{}", crate::cmd_simulate::ob_line(k as u64 + 1, &s))?;
                summaries.push(s);
            }
            Err(e) => {
                writeln!(log, "weave-ag-ob v1 ob={} error={:?}", k + 1, format!("{e:#}"))?;
                errors.push(format!("{e:#}"));
            }
        }
    }
    log.flush()?;
    let acq_ok: Vec<&Value> = summaries.iter().filter(|s| s["acquisition"]["success"] == json!(true)).collect();
    let iterations: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "iterations"])).collect();
    let final_err: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "final_error_arcsec"])).collect();
    let duration: Vec<f64> = acq_ok.iter().map(|s| num(s, &["acquisition", "duration_s"])).collect();
    let true_rms: Vec<f64> = acq_ok.iter().map(|s| num(s, &["guiding", "true_rms_xy_arcsec"])).collect();
    let ag_rms: Vec<f64> = acq_ok.iter().map(|s| num(s, &["guiding", "rms_xy_arcsec"])).collect();
    let failures: Vec<Value> = summaries
        .iter()
        .filter(|s| s["acquisition"]["success"] != json!(true))
        .map(|s| json!({"seed": s["seed"], "failure": s["acquisition"]["failure"], "replay": s["replay"]}))
        .collect();
    let stats = json!({
        "obs": o.obs,
        "mode": if o.mos { "MOS" } else { "LIFU" },
        "strategy": if o.baseline { "baseline" } else { "improved" },
        "conditions": if o.conditions == Conditions::Paper { "paper" } else { "nominal" },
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
            "fraction_true_rms_below_0.3": fraction_below(&true_rms, 0.3),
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
    Ok(stats)
}
