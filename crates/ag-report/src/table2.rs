//! The paper's Table 2, rebuilt from telemetry (per mode: acquisition success, duration,
//! iterations, error at hand-over; guiding cadence and rms; the requirement met; the truth where
//! the simulator gives it; the correlations of Fig. 13; the flux loss of section 6.2), and the
//! paper's own numbers to set beside it.

use serde::{Deserialize, Serialize};

use crate::telemetry::{r_squared, ObStats};

/// The `q` quantile of the finite values (linear between order statistics; `None` if none).
pub fn quantile(v: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    Some(v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f)
}

/// The fraction of the finite values at or below `limit` (`None` if none).
pub fn fraction_below(v: &[f64], limit: f64) -> Option<f64> {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        None
    } else {
        Some(f.iter().filter(|x| **x <= limit).count() as f64 / f.len() as f64)
    }
}

/// A finite value, or none.
fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// A guiding cadence: measured (s), or as the paper gives it (a range in words).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Cadence {
    /// Measured median (s).
    Seconds(Option<f64>),
    /// As published ("8-10").
    Text(String),
}

/// Section 6.2's flux-loss estimate at the median guiding rms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FluxLossSummary {
    /// The median rms used as the offsets' sigma (arcsec).
    pub sigma_arcsec: f64,
    /// Seeing (arcsec).
    pub seeing_arcsec: f64,
    /// Fibre diameter (arcsec).
    pub fibre_arcsec: f64,
    /// Moffat beta.
    pub beta: f64,
    /// Captured fraction, centred.
    pub centred: f64,
    /// Median offset (arcsec).
    pub median_offset_arcsec: f64,
    /// Captured fraction at the median offset.
    pub median: f64,
    /// 90th-percentile offset (arcsec).
    pub p90_offset_arcsec: f64,
    /// Captured fraction there.
    pub p90: f64,
}

/// One column of Table 2 (one mode of one input, or the paper's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct Table2 {
    pub n_obs: usize,
    /// OBs that reached guiding / OBs.
    pub success_rate: f64,
    pub acquisition_duration_median_s: Option<f64>,
    pub acquisition_duration_p90_s: Option<f64>,
    pub acquisition_frames_median: Option<f64>,
    pub acquisition_frames_p90: Option<f64>,
    pub acquisition_error_median_arcsec: Option<f64>,
    pub acquisition_error_p90_arcsec: Option<f64>,
    pub acquisition_rotation_median_mdeg: Option<f64>,
    pub acquisition_rotation_p90_mdeg: Option<f64>,
    pub cadence_median_s: Cadence,
    pub rms_xy_median_arcsec: Option<f64>,
    pub rms_xy_p90_arcsec: Option<f64>,
    pub rms_rot_median_mdeg: Option<f64>,
    pub rms_rot_p90_mdeg: Option<f64>,
    #[serde(rename = "fraction_rms_xy_below_0.3")]
    pub fraction_rms_xy_below_0_3: Option<f64>,
    #[serde(default)]
    pub true_rms_xy_median_arcsec: Option<f64>,
    #[serde(default)]
    pub true_rms_xy_p90_arcsec: Option<f64>,
    #[serde(default, rename = "fraction_true_rms_xy_below_0.3")]
    pub fraction_true_rms_xy_below_0_3: Option<f64>,
    #[serde(default)]
    pub r2_rms_xy_vs_seeing: Option<f64>,
    #[serde(default)]
    pub r2_rms_xy_vs_wind: Option<f64>,
    #[serde(default)]
    pub r2_rms_xy_vs_zd: Option<f64>,
    #[serde(default)]
    pub r2_rms_xy_vs_airmass: Option<f64>,
    #[serde(default)]
    pub r2_rms_xy_vs_rotator: Option<f64>,
    #[serde(default)]
    pub flux_loss: Option<FluxLossSummary>,
}

/// The paper's Table 2 (on sky, 2024-2025): (mode, column). What the paper does not give is
/// none.
pub fn paper_table() -> Vec<(&'static str, Table2)> {
    let lifu = Table2 {
        n_obs: 592,
        success_rate: 0.96,
        acquisition_duration_median_s: Some(53.0),
        acquisition_duration_p90_s: Some(128.0),
        acquisition_frames_median: Some(2.0),
        acquisition_frames_p90: Some(6.0),
        acquisition_error_median_arcsec: Some(0.19),
        acquisition_error_p90_arcsec: Some(0.44),
        acquisition_rotation_median_mdeg: None,
        acquisition_rotation_p90_mdeg: None,
        cadence_median_s: Cadence::Text("8-10".into()),
        rms_xy_median_arcsec: Some(0.24),
        rms_xy_p90_arcsec: Some(0.36),
        rms_rot_median_mdeg: None,
        rms_rot_p90_mdeg: None,
        fraction_rms_xy_below_0_3: Some(0.75),
        true_rms_xy_median_arcsec: None,
        true_rms_xy_p90_arcsec: None,
        fraction_true_rms_xy_below_0_3: None,
        r2_rms_xy_vs_seeing: None,
        r2_rms_xy_vs_wind: None,
        r2_rms_xy_vs_zd: None,
        r2_rms_xy_vs_airmass: None,
        r2_rms_xy_vs_rotator: None,
        flux_loss: None,
    };
    let mos = Table2 {
        n_obs: 149,
        success_rate: 0.72,
        acquisition_duration_median_s: Some(76.0),
        acquisition_duration_p90_s: Some(309.0),
        acquisition_frames_median: Some(7.0),
        acquisition_frames_p90: Some(13.0),
        acquisition_error_median_arcsec: Some(0.16),
        acquisition_error_p90_arcsec: Some(0.31),
        acquisition_rotation_median_mdeg: Some(0.53),
        acquisition_rotation_p90_mdeg: Some(1.55),
        rms_xy_median_arcsec: Some(0.21),
        rms_xy_p90_arcsec: Some(0.28),
        rms_rot_median_mdeg: Some(0.77),
        rms_rot_p90_mdeg: Some(1.71),
        fraction_rms_xy_below_0_3: Some(0.96),
        ..lifu.clone()
    };
    vec![("LIFU", lifu), ("MOS", mos)]
}

/// The Table 2 statistics of one mode's OBs. Acquisition figures are over the OBs that reached
/// guiding; the errors at hand-over are the AG's own last acquisition measurement (as the
/// paper's).
pub fn mode_summary(m: &[&ObStats]) -> Table2 {
    let guided: Vec<&&ObStats> = m.iter().filter(|s| s.guided).collect();
    let col = |f: &dyn Fn(&ObStats) -> f64| guided.iter().map(|s| f(s)).collect::<Vec<f64>>();
    let frames = col(&|s| s.acquisition.0 as f64);
    let dur = col(&|s| s.acquisition.1);
    let err = col(&|s| s.final_acquisition.0.hypot(s.final_acquisition.1));
    let rot = col(&|s| s.final_acquisition.2.abs());
    let xy = col(&|s| s.rms_xy_arcsec);
    let rrot = col(&|s| s.rms_rot_mdeg);
    let truth = col(&|s| s.true_rms_xy_arcsec);
    let r2 = |f: &dyn Fn(&ObStats) -> f64| {
        finite(r_squared(&guided.iter().map(|s| (f(s), s.rms_xy_arcsec)).collect::<Vec<_>>()))
    };
    // Section 6.2: offsets Rayleigh-distributed with the median rms as sigma, 0.7-arcsec seeing,
    // Moffat beta 2.5, 1.3-arcsec fibres.
    let flux_loss = quantile(&xy, 0.5).map(|sigma| {
        let f = crate::flux_loss(sigma, 0.7, 1.3, 2.5);
        FluxLossSummary {
            sigma_arcsec: sigma,
            seeing_arcsec: 0.7,
            fibre_arcsec: 1.3,
            beta: 2.5,
            centred: f.centred,
            median_offset_arcsec: f.median_offset_arcsec,
            median: f.median,
            p90_offset_arcsec: f.p90_offset_arcsec,
            p90: f.p90,
        }
    });
    Table2 {
        n_obs: m.len(),
        success_rate: guided.len() as f64 / m.len().max(1) as f64,
        acquisition_duration_median_s: quantile(&dur, 0.5),
        acquisition_duration_p90_s: quantile(&dur, 0.9),
        acquisition_frames_median: quantile(&frames, 0.5),
        acquisition_frames_p90: quantile(&frames, 0.9),
        acquisition_error_median_arcsec: quantile(&err, 0.5),
        acquisition_error_p90_arcsec: quantile(&err, 0.9),
        acquisition_rotation_median_mdeg: quantile(&rot, 0.5),
        acquisition_rotation_p90_mdeg: quantile(&rot, 0.9),
        cadence_median_s: Cadence::Seconds(quantile(&col(&|s| s.cadence_s), 0.5)),
        rms_xy_median_arcsec: quantile(&xy, 0.5),
        rms_xy_p90_arcsec: quantile(&xy, 0.9),
        rms_rot_median_mdeg: quantile(&rrot, 0.5),
        rms_rot_p90_mdeg: quantile(&rrot, 0.9),
        fraction_rms_xy_below_0_3: fraction_below(&xy, 0.3),
        true_rms_xy_median_arcsec: quantile(&truth, 0.5),
        true_rms_xy_p90_arcsec: quantile(&truth, 0.9),
        fraction_true_rms_xy_below_0_3: fraction_below(&truth, 0.3),
        r2_rms_xy_vs_seeing: r2(&|s| s.seeing_arcsec),
        r2_rms_xy_vs_wind: r2(&|s| s.wind_m_s),
        r2_rms_xy_vs_zd: r2(&|s| s.zd_deg),
        r2_rms_xy_vs_airmass: r2(&|s| 1.0 / s.zd_deg.to_radians().cos()),
        r2_rms_xy_vs_rotator: r2(&|s| s.rotator_deg),
        flux_loss,
    }
}

/// Table 2 per mode present (LIFU, MOS), over the OBs of input `source` (all inputs: `None`).
pub fn summaries(stats: &[ObStats], source: Option<usize>) -> Vec<(&'static str, Table2)> {
    let mut out = Vec::new();
    for mode in ["LIFU", "MOS"] {
        let m: Vec<&ObStats> =
            stats.iter().filter(|s| s.mode.as_str() == mode && source.is_none_or(|k| s.source == k)).collect();
        if !m.is_empty() {
            out.push((mode, mode_summary(&m)));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_and_ignore_none() {
        assert_eq!(quantile(&[3.0, f64::NAN, 1.0, 2.0], 0.5), Some(2.0));
        assert_eq!(quantile(&[1.0, 2.0], 0.9), Some(1.9));
        assert_eq!(quantile(&[f64::NAN], 0.5), None);
        assert_eq!(fraction_below(&[0.1, 0.3, 0.5, f64::NAN], 0.3), Some(2.0 / 3.0));
        assert_eq!(fraction_below(&[], 0.3), None);
    }

    #[test]
    fn the_papers_table_serialises_with_its_published_keys() {
        let t = paper_table();
        let json = serde_json::to_value(&t[1].1).unwrap();
        assert_eq!(json["fraction_rms_xy_below_0.3"], serde_json::json!(0.96));
        assert_eq!(json["cadence_median_s"], serde_json::json!("8-10"));
        assert_eq!(json["acquisition_frames_median"], serde_json::json!(7.0));
        assert!(json["acquisition_rotation_median_mdeg"].is_number());
        let lifu = serde_json::to_value(&t[0].1).unwrap();
        assert!(lifu["rms_rot_median_mdeg"].is_null());
    }
}
