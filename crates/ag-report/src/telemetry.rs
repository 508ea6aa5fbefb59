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

/// Read a telemetry CSV (rows tagged with `source`) through the telemetry schema
/// ([`ag_telemetry::read_csv`]). A malformed file is an error naming it and the line. A last
/// line cut short (the writer was interrupted) is left out with a warning.
pub fn read_csv(path: &Path, source: usize) -> Result<(Vec<Row>, Vec<String>), String> {
    let outcome = ag_telemetry::read_csv(path).map_err(|e| e.to_string())?;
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
    /// Equation 8 at the end of the OB: X_N, Y_N (arcsec), Theta_N (mdeg).
    pub cumulative: (f64, f64, f64),
    /// Equations 9-10: frequencies (Hz) and PSD of x and y on the 10-s grid.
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

/// |H(f_n)|^2 of the real DFT (equation 9-10), n = 0..N/2.
pub fn psd(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    (0..=n / 2)
        .map(|k| {
            let (mut re, mut im) = (0.0, 0.0);
            for (j, v) in x.iter().enumerate() {
                let a = -2.0 * std::f64::consts::PI * (k * j % n.max(1)) as f64 / n as f64;
                re += v * a.cos();
                im += v * a.sin();
            }
            re * re + im * im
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
                psd: (freqs, psd(&gx), psd(&gy)),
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
