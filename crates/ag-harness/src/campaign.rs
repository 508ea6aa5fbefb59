//! Many simulated OBs (seeds S, S+1, ...) in parallel, each drawn as `simulate` draws it, and
//! the statistics the paper's Table 2 gives.

use ag_report::table2::{fraction_below, quantile};
use ag_telemetry::{Mode, TelemetryRow};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{draw, run_scenario, Conditions, Context, ObSummary, Result, SimulateOptions};

/// Options of a campaign.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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
}

/// One OB that did not acquire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedOb {
    /// Its seed.
    pub seed: u64,
    /// Why.
    pub failure: Option<String>,
    /// Its replay line.
    pub replay: String,
}

/// Acquisition statistics over the OBs that acquired.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct AcquisitionStats {
    /// Acquired / run.
    pub success_rate: f64,
    pub iterations_median: Option<f64>,
    pub iterations_p90: Option<f64>,
    pub duration_median_s: Option<f64>,
    pub final_error_median_arcsec: Option<f64>,
    pub final_error_p90_arcsec: Option<f64>,
    pub failures: Vec<FailedOb>,
}

/// Guiding statistics over the OBs that acquired.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct GuidingStats {
    pub true_rms_xy_median_arcsec: Option<f64>,
    pub true_rms_xy_p90_arcsec: Option<f64>,
    #[serde(rename = "fraction_true_rms_below_0.3")]
    pub fraction_true_rms_below_0_3: Option<f64>,
    pub ag_rms_xy_median_arcsec: Option<f64>,
}

/// A campaign's statistics (campaign.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignStats {
    /// OBs asked for.
    pub obs: usize,
    /// LIFU or MOS.
    pub mode: Mode,
    /// improved or baseline.
    pub strategy: String,
    /// nominal or paper.
    pub conditions: String,
    /// The first seed.
    pub first_seed: u64,
    /// Science exposures per OB.
    pub exposures: u32,
    /// Their length (s).
    pub exposure_time_s: f64,
    /// OBs that could not be run (set-up or device errors), each with its reason.
    pub errors: Vec<String>,
    /// Acquisition.
    pub acquisition: AcquisitionStats,
    /// Guiding.
    pub guiding: GuidingStats,
    /// Wall time (s), set by whoever timed it.
    pub wall_s: f64,
}

/// One OB of a campaign: its summary and rows, or why it could not be run.
pub type ObRun = Result<(ObSummary, Vec<TelemetryRow>), String>;

/// Run the OBs in parallel (on rayon's pool), taking those `kept` already has (OB index from 0) instead of running them
/// again, and telling `finished` of each as it ends (to keep it: a campaign killed midway
/// resumes from what it kept).
pub fn run_obs_kept(
    o: &CampaignOptions,
    kept: &(dyn Fn(usize) -> Option<ObRun> + Sync),
    finished: &(dyn Fn(usize, &ObRun) + Sync),
) -> Vec<ObRun> {
    (0..o.obs)
        .into_par_iter()
        .map(|k| {
            if let Some(r) = kept(k) {
                finished(k, &r);
                return r;
            }
            let seed = o.seed + k as u64;
            let r = (|| -> Result<(ObSummary, Vec<TelemetryRow>)> {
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
                Ok((outcome.summary, outcome.rows))
            })();
            let r = r.map_err(|e| e.to_string());
            finished(k, &r);
            r
        })
        .collect()
}

/// The statistics of the OBs run (`errors`: those that could not be run).
pub fn statistics(o: &CampaignOptions, summaries: &[ObSummary], errors: Vec<String>) -> CampaignStats {
    let acq_ok: Vec<&ObSummary> = summaries.iter().filter(|s| s.acquisition.success).collect();
    let col = |f: &dyn Fn(&ObSummary) -> Option<f64>| -> Vec<f64> {
        acq_ok.iter().map(|s| f(s).unwrap_or(f64::NAN)).collect()
    };
    let iterations = col(&|s| Some(s.acquisition.iterations as f64));
    let final_err = col(&|s| s.acquisition.final_error_arcsec);
    let duration = col(&|s| Some(s.acquisition.duration_s));
    let true_rms = col(&|s| s.guiding.as_ref().and_then(|g| g.true_rms_xy_arcsec));
    let ag_rms = col(&|s| s.guiding.as_ref().and_then(|g| g.rms_xy_arcsec));
    let failures = summaries
        .iter()
        .filter(|s| !s.acquisition.success)
        .map(|s| FailedOb { seed: s.seed, failure: s.acquisition.failure.clone(), replay: s.replay.clone() })
        .collect();
    CampaignStats {
        obs: o.obs,
        mode: if o.mos { Mode::Mos } else { Mode::Lifu },
        strategy: if o.baseline { "baseline" } else { "improved" }.into(),
        conditions: o.conditions.as_str().into(),
        first_seed: o.seed,
        exposures: o.exposures,
        exposure_time_s: o.exposure_time,
        errors,
        acquisition: AcquisitionStats {
            success_rate: acq_ok.len() as f64 / summaries.len().max(1) as f64,
            iterations_median: quantile(&iterations, 0.5),
            iterations_p90: quantile(&iterations, 0.9),
            duration_median_s: quantile(&duration, 0.5),
            final_error_median_arcsec: quantile(&final_err, 0.5),
            final_error_p90_arcsec: quantile(&final_err, 0.9),
            failures,
        },
        guiding: GuidingStats {
            true_rms_xy_median_arcsec: quantile(&true_rms, 0.5),
            true_rms_xy_p90_arcsec: quantile(&true_rms, 0.9),
            fraction_true_rms_below_0_3: fraction_below(&true_rms, 0.3),
            ag_rms_xy_median_arcsec: quantile(&ag_rms, 0.5),
        },
        wall_s: 0.0,
    }
}

/// The acquisitions of a campaign split as Table 2 splits them (automatic, or with the operator's
/// FPI acquisition), and the share of the acquired OBs whose guiding stopped early, for the
/// twin's calibration check.
pub fn acquisition_split(summaries: &[ObSummary]) -> ag_report::calibration::AcquisitionSplit {
    let auto: Vec<&ObSummary> =
        summaries.iter().filter(|s| s.acquisition.success && s.acquisition.fpi_s.is_none()).collect();
    let fpi: Vec<f64> = summaries
        .iter()
        .filter(|s| s.acquisition.success && s.acquisition.fpi_s.is_some())
        .map(|s| s.acquisition.duration_s)
        .collect();
    // Table 2 gives the MOS durations without and with the FPI, its iterations for all MOS
    // acquisitions ("for the MOS acquisitions, the median number of iterations was 7", section
    // 5.2): an FPI acquisition counts the frames before the FPI and after it.
    let acquired: Vec<&ObSummary> = summaries.iter().filter(|s| s.acquisition.success).collect();
    let it: Vec<f64> = acquired.iter().map(|s| s.acquisition.iterations as f64).collect();
    let du: Vec<f64> = auto.iter().map(|s| s.acquisition.duration_s).collect();
    let q = |v: &[f64]| (quantile(v, 0.5), quantile(v, 0.9));
    ag_report::calibration::AcquisitionSplit {
        auto_success: auto.len() as f64 / summaries.len().max(1) as f64,
        iterations: q(&it),
        duration_s: q(&du),
        with_fpi_s: q(&fpi),
        guiding_failure: (!acquired.is_empty()).then(|| {
            let failed = acquired.iter().filter(|s| s.guiding.as_ref().is_some_and(|g| g.failure.is_some())).count();
            failed as f64 / acquired.len() as f64
        }),
    }
}
