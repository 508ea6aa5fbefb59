//! The digital twin's calibration target (issue 17): the paper's algorithm, run in the
//! simulator, must reproduce the paper's on-sky Table 2. One [`Check`] per metric: the twin's
//! value, the paper's, the tolerance allowed, and whether it passes. The tolerances are the
//! issue's; where it gives none (the MOS hand-over errors and guiding rms, the figures with the
//! FPI, the R^2 of the robustness section, "about" 0.22 and 0.09 for both modes, Table 2's
//! guiding failure rate of 0 %) the check shows both values and neither passes nor fails.

use serde::Serialize;

use crate::table2::Table2;

/// One metric of the calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// What is compared.
    pub metric: &'static str,
    /// The twin's value (none: not measured).
    pub twin: Option<f64>,
    /// The paper's.
    pub paper: f64,
    /// Allowed difference (none: the paper's value is shown, no tolerance given).
    pub tolerance: Option<f64>,
    /// Within the tolerance (none: no tolerance, or nothing measured).
    pub pass: Option<bool>,
}

fn check(metric: &'static str, twin: Option<f64>, paper: f64, tolerance: Option<f64>) -> Check {
    let pass = match (twin, tolerance) {
        (Some(t), Some(tol)) => Some((t - paper).abs() <= tol),
        _ => None,
    };
    Check { metric, twin, paper, tolerance, pass }
}

/// The acquisitions split as the paper's Table 2 splits them: automatic (no FPI) and with the
/// operator's FPI acquisition (MOS only; LIFU has none). Taken from the OBs' summaries: the
/// acquisition's own success, whether or not guiding then held the star (Table 2's success is the
/// acquisition's; the report's `success_rate` counts the OBs that reached guiding).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AcquisitionSplit {
    /// Share of OBs acquired automatically, without the FPI.
    pub auto_success: f64,
    /// Iterations of every acquired OB, with the FPI or without (Table 2 does not split them):
    /// median, 90th percentile.
    pub iterations: (Option<f64>, Option<f64>),
    /// Duration without the FPI (s): median, 90th percentile.
    pub duration_s: (Option<f64>, Option<f64>),
    /// Duration with the FPI (s): median, 90th percentile.
    pub with_fpi_s: (Option<f64>, Option<f64>),
    /// Share of the acquired OBs whose guiding stopped early (its star lost, say): Table 2's
    /// "guiding failure rate", 0 % in both modes. None: no OB acquired.
    pub guiding_failure: Option<f64>,
}

/// The checks of one mode ("LIFU" or "MOS"; anything else: none) on the baseline's Table 2, with
/// the acquisition's success from `acq` (and for MOS its iterations, of all acquisitions, and
/// durations, without the FPI, as Table 2 gives them).
pub fn checks(mode: &str, t: &Table2, acq: Option<&AcquisitionSplit>) -> Vec<Check> {
    let pct = |x: f64| 100.0 * x;
    match mode {
        "LIFU" => vec![
            check("acquisition success (%)", acq.map(|a| pct(a.auto_success)), 96.0, Some(3.0)),
            check("iterations, median", t.acquisition_frames_median, 2.0, Some(0.0)),
            check("iterations, 90th percentile", t.acquisition_frames_p90, 6.0, Some(1.0)),
            check("duration, median (s)", t.acquisition_duration_median_s, 53.0, Some(10.0)),
            check("duration, 90th percentile (s)", t.acquisition_duration_p90_s, 128.0, Some(30.0)),
            check("error at hand-over, median (arcsec)", t.acquisition_error_median_arcsec, 0.19, Some(0.05)),
            check("error at hand-over, 90th (arcsec)", t.acquisition_error_p90_arcsec, 0.44, Some(0.1)),
            check("guiding rms, median (arcsec)", t.rms_xy_median_arcsec, 0.24, Some(0.03)),
            check("guiding rms, 90th (arcsec)", t.rms_xy_p90_arcsec, 0.36, Some(0.05)),
            check("requirement met (%)", t.fraction_rms_xy_below_0_3.map(pct), 75.0, Some(8.0)),
            check("R^2 of rms against DIMM seeing", t.r2_rms_xy_vs_seeing, 0.22, None),
            check("R^2 of rms against wind", t.r2_rms_xy_vs_wind, 0.09, None),
            check("guiding failure rate (%)", acq.and_then(|a| a.guiding_failure).map(pct), 0.0, None),
        ],
        "MOS" => vec![
            check("automatic success without the FPI (%)", acq.map(|m| pct(m.auto_success)), 72.0, Some(8.0)),
            check("iterations, median", acq.and_then(|m| m.iterations.0), 7.0, Some(1.0)),
            check("iterations, 90th percentile", acq.and_then(|m| m.iterations.1), 13.0, Some(2.0)),
            check("duration, median (s)", acq.and_then(|m| m.duration_s.0), 76.0, Some(15.0)),
            check("duration, 90th percentile (s)", acq.and_then(|m| m.duration_s.1), 309.0, Some(60.0)),
            check("duration with the FPI, median (s)", acq.and_then(|m| m.with_fpi_s.0), 309.0, None),
            check("duration with the FPI, 90th (s)", acq.and_then(|m| m.with_fpi_s.1), 756.0, None),
            check("error at hand-over, median (arcsec)", t.acquisition_error_median_arcsec, 0.16, None),
            check("error at hand-over, 90th (arcsec)", t.acquisition_error_p90_arcsec, 0.31, None),
            check("rotation at hand-over, median (mdeg)", t.acquisition_rotation_median_mdeg, 0.53, None),
            check("rotation at hand-over, 90th (mdeg)", t.acquisition_rotation_p90_mdeg, 1.55, None),
            check("guiding rms, median (arcsec)", t.rms_xy_median_arcsec, 0.21, None),
            check("guiding rms, 90th (arcsec)", t.rms_xy_p90_arcsec, 0.28, None),
            check("guiding rms rotation, median (mdeg)", t.rms_rot_median_mdeg, 0.77, None),
            check("guiding rms rotation, 90th (mdeg)", t.rms_rot_p90_mdeg, 1.71, None),
            check("requirement met (%)", t.fraction_rms_xy_below_0_3.map(pct), 96.0, Some(3.0)),
            check("R^2 of rms against DIMM seeing", t.r2_rms_xy_vs_seeing, 0.22, None),
            check("R^2 of rms against wind", t.r2_rms_xy_vs_wind, 0.09, None),
            check("guiding failure rate (%)", acq.and_then(|a| a.guiding_failure).map(pct), 0.0, None),
        ],
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_own_table_passes_every_check_it_has_a_tolerance_for() {
        let paper_split = AcquisitionSplit {
            auto_success: 0.72,
            iterations: (Some(7.0), Some(13.0)),
            duration_s: (Some(76.0), Some(309.0)),
            with_fpi_s: (Some(309.0), Some(756.0)),
            guiding_failure: Some(0.0),
        };
        let paper_lifu = AcquisitionSplit { auto_success: 0.96, iterations: (Some(2.0), Some(6.0)), ..paper_split };
        for (mode, t) in crate::table2::paper_table() {
            let cs = checks(mode, &t, Some(if mode == "MOS" { &paper_split } else { &paper_lifu }));
            assert!(!cs.is_empty());
            for c in &cs {
                assert!(c.pass != Some(false), "{mode}: {c:?}");
            }
        }
        // ... and a twin 4 % too kind on LIFU success fails it.
        let (_, t) = crate::table2::paper_table().remove(0);
        let kind = AcquisitionSplit { auto_success: 1.0, ..paper_split };
        assert_eq!(checks("LIFU", &t, Some(&kind))[0].pass, Some(false));
        assert_eq!(checks("LIFU", &t, None)[0].pass, None, "not measured: neither");
    }
}
