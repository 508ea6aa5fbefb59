//! Per-OB statistics from AG telemetry CSV (the columns `weave-ag simulate` and `campaign` write):
//! the paper's equations 6-10 over the guiding phase of each OB.

use std::collections::BTreeMap;
use std::path::Path;

pub use ag_telemetry::{FrameStatus, Mode, Phase};

/// One telemetry row (the columns the statistics need).
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Which input file (rows of different files never belong to one OB).
    pub source: usize,
    /// OB.
    pub ob_id: u64,
    /// LIFU or MOS.
    pub mode: Mode,
    /// Acquisition or guiding.
    pub phase: Phase,
    /// Seconds since 2000-01-01T12:00 UTC (from time_utc).
    pub t_s: f64,
    /// Measured residuals (arcsec, arcsec, mdeg); NaN when the frame had none.
    pub dx: f64,
    /// See `dx`.
    pub dy: f64,
    /// See `dx`.
    pub drot: f64,
    /// Seeing estimate of the frame (arcsec; NaN if none).
    pub fwhm: f64,
    /// Conditions (optional columns zd_deg, rotator_deg, wind_m_s; NaN when absent).
    pub zd_deg: f64,
    /// See `zd_deg`.
    pub rotator_deg: f64,
    /// See `zd_deg`.
    pub wind_m_s: f64,
    /// Stars used (optional column n_stars; 0 when absent).
    pub n_stars: usize,
    /// Frame status (optional column status).
    pub status: FrameStatus,
    /// Simulator truth (optional columns true_dx_arcsec, true_dy_arcsec; NaN when absent).
    pub true_dx: f64,
    /// See `true_dx`.
    pub true_dy: f64,
    /// What was sent for the frame (`applied_*`: during guiding the correction sent to the TCS
    /// loop; arcsec, arcsec, mdeg; NaN when the column is absent).
    pub sent_dx: f64,
    /// See `sent_dx`.
    pub sent_dy: f64,
    /// See `sent_dx`.
    pub sent_drot: f64,
}

/// Parse an ISO UTC time (YYYY-MM-DDTHH:MM:SS[.fff][Z]) to seconds since J2000 (UTC, no leap
/// seconds: only differences within an OB matter).
fn iso_seconds(t: &str) -> Option<f64> {
    let t = t.trim().trim_end_matches('Z');
    let (date, time) = t.split_once('T')?;
    let d: Vec<i64> = date.split('-').map(|v| v.parse().ok()).collect::<Option<_>>()?;
    let tm: Vec<f64> = time.split(':').map(|v| v.parse().ok()).collect::<Option<_>>()?;
    let (y, m, day) = (*d.first()?, *d.get(1)?, *d.get(2)?);
    // Days from civil (Howard Hinnant's algorithm).
    let y2 = if m <= 2 { y - 1 } else { y };
    let era = if y2 >= 0 { y2 } else { y2 - 399 } / 400;
    let yoe = y2 - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146097 + doe - 719468 - 10957;
    Some(days as f64 * 86400.0 + tm.first()? * 3600.0 + tm.get(1)? * 60.0 + tm.get(2)? - 43200.0)
}

/// Longest an OB may last (s): a row further than this from its OB's median time is refused.
pub const MAX_OB_SPAN_S: f64 = 2.0 * 86400.0;

/// Every row within [`MAX_OB_SPAN_S`] of its OB's median time: a far-future (or far-past)
/// timestamp would otherwise make the per-OB time grids years long.
fn check_times(path: &Path, rows: &[(u64, ag_telemetry::TelemetryRow)]) -> Result<(), String> {
    let mut by: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for (_, r) in rows {
        if let Some(t) = iso_seconds(&r.time_utc) {
            by.entry(r.ob_id).or_default().push(t);
        }
    }
    let medians: BTreeMap<u64, f64> = by
        .into_iter()
        .map(|(ob, mut t)| {
            t.sort_by(f64::total_cmp);
            (ob, t[t.len() / 2])
        })
        .collect();
    for (line, r) in rows {
        let (Some(t), Some(m)) = (iso_seconds(&r.time_utc), medians.get(&r.ob_id)) else { continue };
        if (t - m).abs() > MAX_OB_SPAN_S {
            return Err(format!(
                "{} line {line}: time_utc {} is {:.1} days from the rest of OB {}: a timestamp outside its OB",
                path.display(),
                r.time_utc,
                (t - m).abs() / 86400.0,
                r.ob_id
            ));
        }
    }
    Ok(())
}

/// Read a telemetry CSV (rows tagged with `source`) through the telemetry schema
/// ([`ag_telemetry::read_csv`]). A malformed file is an error naming it and the line. A last
/// line cut short (the writer was interrupted) is left out with a warning.
pub fn read_csv(path: &Path, source: usize) -> Result<(Vec<Row>, Vec<String>), String> {
    let outcome = ag_telemetry::read_csv(path).map_err(|e| e.to_string())?;
    check_times(path, &outcome.rows)?;
    let mut out = Vec::with_capacity(outcome.rows.len());
    for (line, r) in outcome.rows {
        let t_s = iso_seconds(&r.time_utc)
            .ok_or_else(|| format!("{} line {line}: time_utc {:?} is not an ISO time", path.display(), r.time_utc))?;
        out.push(Row {
            source,
            ob_id: r.ob_id,
            mode: r.mode,
            phase: r.phase,
            t_s,
            dx: r.dx_arcsec,
            dy: r.dy_arcsec,
            drot: r.drot_mdeg,
            fwhm: r.fwhm_arcsec,
            zd_deg: r.zd_deg,
            rotator_deg: r.rotator_deg,
            wind_m_s: r.wind_m_s,
            n_stars: r.n_stars,
            status: r.status,
            true_dx: r.true_dx_arcsec,
            true_dy: r.true_dy_arcsec,
            sent_dx: r.applied_dx_arcsec,
            sent_dy: r.applied_dy_arcsec,
            sent_drot: r.applied_drot_mdeg,
        });
    }
    Ok((out, outcome.warnings))
}

/// One OB's statistics over its guiding phase.
#[derive(Debug, Clone, PartialEq)]
pub struct ObStats {
    /// Input file.
    pub source: usize,
    /// OB.
    pub ob_id: u64,
    /// Mode.
    pub mode: Mode,
    /// Guiding frames with a measurement.
    pub n_frames: usize,
    /// Equation 6 (arcsec, arcsec, mdeg).
    pub rms_x_arcsec: f64,
    /// See `rms_x_arcsec`.
    pub rms_y_arcsec: f64,
    /// Equation 7.
    pub rms_xy_arcsec: f64,
    /// Equation 6 for rotation (mdeg).
    pub rms_rot_mdeg: f64,
    /// Equation 8 at the end of the OB: X_N, Y_N (arcsec), Theta_N (mdeg), the sums of the
    /// measured offsets x_i. In WEAVE the measured offset is what is sent, so this is also the
    /// sum of the corrections sent; not so for an AG that adds its own integral.
    pub cumulative: (f64, f64, f64),
    /// The sums of the corrections actually sent to the TCS loop (`applied_*`) over the guiding
    /// frames (arcsec, arcsec, mdeg): what the paper's Fig. 11 means by the total corrections
    /// (the TCS applies its gain, 0.3 at the WHT, to each).
    pub cumulative_sent: (f64, f64, f64),
    /// Equations 9-10: frequencies (Hz) and PSD of x and y on the 10-s grid, one-sided and
    /// normalised so that its integral over frequency is the mean square (arcsec^2/Hz; see
    /// [`psd`]).
    pub psd: (Vec<f64>, Vec<f64>, Vec<f64>),
    /// Acquisition frames, and the duration (s) from the first acquisition frame to the first
    /// guiding frame (mid-exposure times; NaN if the OB never guided).
    pub acquisition: (usize, f64),
    /// Median interval between guiding frames (s).
    pub cadence_s: f64,
    /// Simulator truth: rms of the true displacement over the guiding frames (arcsec; NaN for
    /// real data).
    pub true_rms_xy_arcsec: f64,
    /// Median seeing over the guiding frames (arcsec).
    pub seeing_arcsec: f64,
    /// Medians over the guiding frames: zenith distance (deg), rotator angle (deg), wind (m/s).
    pub zd_deg: f64,
    /// See `zd_deg`.
    pub rotator_deg: f64,
    /// See `zd_deg`.
    pub wind_m_s: f64,
    /// Whether the OB reached guiding (a guiding frame with a measurement).
    pub guided: bool,
    /// The last acquisition frame's measured residual (arcsec East, North; mdeg): the error the
    /// AG handed over with.
    pub final_acquisition: (f64, f64, f64),
}

/// The coefficient of determination of a least-squares line through (x, y) (finite pairs only;
/// NaN with fewer than three).
pub fn r_squared(pairs: &[(f64, f64)]) -> f64 {
    let p: Vec<&(f64, f64)> = pairs.iter().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    if p.len() < 3 {
        return f64::NAN;
    }
    let n = p.len() as f64;
    let (mx, my) = (p.iter().map(|q| q.0).sum::<f64>() / n, p.iter().map(|q| q.1).sum::<f64>() / n);
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let syy: f64 = p.iter().map(|q| (q.1 - my).powi(2)).sum();
    if sxx <= 0.0 || syy <= 0.0 {
        return f64::NAN;
    }
    sxy * sxy / (sxx * syy)
}

/// The median of the finite values (the upper one of an even count); NaN if none.
fn median(v: impl Iterator<Item = f64>) -> f64 {
    let mut w: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    w.sort_by(f64::total_cmp);
    if w.is_empty() {
        f64::NAN
    } else {
        w[w.len() / 2]
    }
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Linear interpolation of (t, v) onto a uniform grid of `step` s from the first sample.
pub fn regrid(t: &[f64], v: &[f64], step: f64) -> Vec<f64> {
    if t.len() < 2 {
        return v.to_vec();
    }
    let n = ((t[t.len() - 1] - t[0]) / step).floor() as usize + 1;
    let mut out = Vec::with_capacity(n);
    let mut j = 0;
    for k in 0..n {
        let x = t[0] + k as f64 * step;
        while j + 2 < t.len() && t[j + 1] < x {
            j += 1;
        }
        let f = ((x - t[j]) / (t[j + 1] - t[j])).clamp(0.0, 1.0);
        out.push(v[j] + (v[j + 1] - v[j]) * f);
    }
    out
}

/// The power spectral density of a series sampled every `dt` s (equations 9-10: |H(f_n)|^2 of
/// the real DFT), one-sided at f_n = n / (N dt), n = 0..N/2, and normalised to a density:
/// `P_n = c_n dt / N |H(f_n)|^2` with c_n = 2 except at n = 0 and (N even) n = N/2, where
/// c_n = 1. By Parseval, `sum_n P_n / (N dt)` (the integral over frequency) is the mean square
/// of the series, its variance about zero: the units are arcsec^2/Hz and a spectrum no longer
/// grows with the length of the OB, as the paper's bare |H|^2 does.
pub fn psd(x: &[f64], dt: f64) -> Vec<f64> {
    let n = x.len();
    (0..=n / 2)
        .map(|k| {
            let (mut re, mut im) = (0.0, 0.0);
            for (j, v) in x.iter().enumerate() {
                let a = -2.0 * std::f64::consts::PI * (k * j % n.max(1)) as f64 / n as f64;
                re += v * a.cos();
                im += v * a.sin();
            }
            let c = if k == 0 || 2 * k == n { 1.0 } else { 2.0 };
            c * dt / n as f64 * (re * re + im * im)
        })
        .collect()
}

/// Statistics per OB (rows in any order; an OB is its file and its id; sorted by both).
pub fn ob_stats(rows: &[Row]) -> Vec<ObStats> {
    let mut by: BTreeMap<(usize, u64), Vec<&Row>> = BTreeMap::new();
    for r in rows {
        by.entry((r.source, r.ob_id)).or_default().push(r);
    }
    by.into_iter()
        .map(|((source, ob_id), mut rs)| {
            rs.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
            let g: Vec<&&Row> =
                rs.iter().filter(|r| r.phase == Phase::Guiding && r.dx.is_finite() && r.dy.is_finite()).collect();
            let (x, y): (Vec<f64>, Vec<f64>) = g.iter().map(|r| (r.dx, r.dy)).unzip();
            let rot: Vec<f64> = g.iter().map(|r| r.drot).filter(|v| v.is_finite()).collect();
            let t: Vec<f64> = g.iter().map(|r| r.t_s).collect();
            // An OB lasts hours, not days: a longer span means a malformed file; no PSD then.
            let span = t.last().copied().unwrap_or(0.0) - t.first().copied().unwrap_or(0.0);
            let (gx, gy) =
                if span <= 86400.0 { (regrid(&t, &x, 10.0), regrid(&t, &y, 10.0)) } else { (Vec::new(), Vec::new()) };
            let nn = gx.len().max(1);
            let freqs: Vec<f64> = (0..=gx.len() / 2).map(|k| k as f64 / (nn as f64 * 10.0)).collect();
            let acq: Vec<&&Row> = rs.iter().filter(|r| r.phase == Phase::Acquisition).collect();
            let acq_dur = match (acq.first(), g.first()) {
                (Some(a), Some(b)) => b.t_s - a.t_s,
                _ => f64::NAN,
            };
            let truth: Vec<f64> = g
                .iter()
                .filter(|r| r.true_dx.is_finite() && r.true_dy.is_finite())
                .map(|r| r.true_dx.hypot(r.true_dy))
                .collect();
            let (rx, ry) = (rms(&x), rms(&y));
            ObStats {
                source,
                ob_id,
                mode: rs.first().map_or(Mode::Lifu, |r| r.mode),
                n_frames: g.len(),
                rms_x_arcsec: rx,
                rms_y_arcsec: ry,
                rms_xy_arcsec: (rx * rx + ry * ry).sqrt(),
                rms_rot_mdeg: rms(&rot),
                cumulative: (x.iter().sum(), y.iter().sum(), rot.iter().sum()),
                cumulative_sent: (
                    g.iter().map(|r| r.sent_dx).filter(|v| v.is_finite()).sum(),
                    g.iter().map(|r| r.sent_dy).filter(|v| v.is_finite()).sum(),
                    g.iter().map(|r| r.sent_drot).filter(|v| v.is_finite()).sum(),
                ),
                psd: (freqs, psd(&gx, 10.0), psd(&gy, 10.0)),
                acquisition: (acq.len(), acq_dur),
                cadence_s: median(t.windows(2).map(|w| w[1] - w[0])),
                true_rms_xy_arcsec: rms(&truth),
                seeing_arcsec: median(g.iter().map(|r| r.fwhm)),
                zd_deg: median(g.iter().map(|r| r.zd_deg)),
                rotator_deg: median(g.iter().map(|r| r.rotator_deg)),
                wind_m_s: median(g.iter().map(|r| r.wind_m_s)),
                guided: !g.is_empty(),
                final_acquisition: acq
                    .iter()
                    .rev()
                    .find(|r| r.dx.is_finite() && r.dy.is_finite())
                    .map_or((f64::NAN, f64::NAN, f64::NAN), |r| (r.dx, r.dy, r.drot)),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::psd;

    #[test]
    fn a_timestamp_far_outside_its_ob_is_refused_with_its_line() {
        use ag_telemetry::{CsvWriter, Mode, Phase, TelemetryRow};
        let dir = std::env::temp_dir().join(format!("ag-report-times-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.csv");
        let mut w = CsvWriter::new(std::fs::File::create(&path).unwrap()).unwrap();
        for (k, t) in [
            "2026-03-10T23:00:00.000Z",
            "2026-03-10T23:00:10.000Z",
            "99999-03-10T23:00:20.000Z",
            "2026-03-10T23:00:30.000Z",
        ]
        .iter()
        .enumerate()
        {
            let mut r = TelemetryRow::blank(4, Mode::Lifu, Phase::Guiding);
            r.frame = k as u32 + 1;
            r.time_utc = t.to_string();
            w.write(&r).unwrap();
        }
        drop(w);
        let e = super::read_csv(&path, 0).unwrap_err();
        assert!(e.contains("line 4") && e.contains("outside its OB"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_psd_integrates_to_the_mean_square_parseval() {
        // Odd and even lengths, a sine, a drift and noise from a fixed LCG.
        for n in [7usize, 64, 361] {
            let mut state = 12345u64;
            let x: Vec<f64> = (0..n)
                .map(|k| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    let u = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                    0.3 * (k as f64 * 0.7).sin() + 0.002 * k as f64 + 0.1 * u
                })
                .collect();
            let dt = 10.0;
            let p = psd(&x, dt);
            let integral: f64 = p.iter().sum::<f64>() / (n as f64 * dt);
            let mean_square = x.iter().map(|v| v * v).sum::<f64>() / n as f64;
            assert!((integral - mean_square).abs() < 1e-12 * mean_square, "n {n}: {integral} vs {mean_square}");
        }
        // A pure tone at bin 5 of 64 puts all its power there: amplitude^2 / 2 over one bin.
        let x: Vec<f64> = (0..64).map(|k| (2.0 * std::f64::consts::PI * 5.0 * k as f64 / 64.0).cos()).collect();
        let p = psd(&x, 1.0);
        assert!((p[5] / 64.0 - 0.5).abs() < 1e-12);
        assert!(p.iter().enumerate().all(|(k, v)| k == 5 || *v < 1e-20));
    }
}
