//! Per-frame telemetry: one row per AG frame, written as CSV (flushed per frame, so nothing is
//! lost when the process is interrupted) and, at the end, as a FITS binary table.

use std::io::Write;

use ag_imaging::{Column, Table};
use serde::Serialize;

/// One AG frame's record (issue 9 contract columns, plus simulator truth when known).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TelemetryRow {
    /// Observing block.
    pub ob_id: u64,
    /// Science exposure (0 during acquisition).
    pub exposure: u32,
    /// AG frame number within the OB (1-based).
    pub frame: u32,
    /// UTC at mid-exposure (ISO).
    pub time_utc: String,
    /// "LIFU" or "MOS".
    pub mode: &'static str,
    /// "acquisition" or "guiding".
    pub phase: &'static str,
    /// Measured pointing error towards East (arcsec).
    pub dx_arcsec: f64,
    /// Towards North (arcsec).
    pub dy_arcsec: f64,
    /// Measured PA error (millidegrees).
    pub drot_mdeg: f64,
    /// What was sent to the TCS: offset or guide correction (arcsec, East).
    pub applied_dx_arcsec: f64,
    /// See `applied_dx_arcsec` (North).
    pub applied_dy_arcsec: f64,
    /// Rotation sent (millidegrees).
    pub applied_drot_mdeg: f64,
    /// Stars used.
    pub n_stars: usize,
    /// Median FWHM (arcsec); NaN if none.
    pub fwhm_arcsec: f64,
    /// Measured / expected flux; NaN if unknown.
    pub transparency: f64,
    /// SNR of the guide star (or the median of the stars used).
    pub snr: f64,
    /// Frame status ("matched", "guiding", "no_stars", ...).
    pub status: String,
    /// Conditions from the frame header (NaN when absent): zenith distance (deg).
    pub zd_deg: f64,
    /// Rotator mechanical angle (deg).
    pub rotator_deg: f64,
    /// Wind speed (m/s).
    pub wind_m_s: f64,
    /// Simulator truth: displacement of the target from the LIFU fibre (arcsec East; NaN on sky).
    pub true_dx_arcsec: f64,
    /// See `true_dx_arcsec` (North).
    pub true_dy_arcsec: f64,
    /// Simulator truth: PA error (millidegrees).
    pub true_drot_mdeg: f64,
}

/// The CSV header, in the column order of [`TelemetryRow`].
pub const CSV_COLUMNS: [&str; 23] = [
    "ob_id",
    "exposure",
    "frame",
    "time_utc",
    "mode",
    "phase",
    "dx_arcsec",
    "dy_arcsec",
    "drot_mdeg",
    "applied_dx_arcsec",
    "applied_dy_arcsec",
    "applied_drot_mdeg",
    "n_stars",
    "fwhm_arcsec",
    "transparency",
    "snr",
    "status",
    "zd_deg",
    "rotator_deg",
    "wind_m_s",
    "true_dx_arcsec",
    "true_dy_arcsec",
    "true_drot_mdeg",
];

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.6}")
    } else {
        String::new()
    }
}

/// The AG log's line for a frame: compact `key=value` words, the same numbers as the telemetry
/// row (`weave-ag-frame v1 ob=.. frame=.. t=.. phase=.. status=.. n=.. dx=.. dy=.. drot=..
/// adx=.. ady=.. adrot=.. fwhm=.. transp=.. snr=.. zd=.. rot=.. wind=..`, arcsec, mdeg, deg,
/// m/s; `-` for none). Together with the OB's replay line it says what each frame saw.
pub fn log_line(r: &TelemetryRow) -> String {
    let v = |x: f64, d: usize| if x.is_finite() { format!("{x:.d$}") } else { "-".into() };
    format!(
        "weave-ag-frame v1 ob={} exp={} frame={} t={} mode={} phase={} status={} n={} dx={} dy={} drot={} adx={} ady={} \
         adrot={} fwhm={} transp={} snr={} zd={} rot={} wind={}",
        r.ob_id,
        r.exposure,
        r.frame,
        r.time_utc,
        r.mode,
        r.phase,
        r.status.replace(char::is_whitespace, "_"),
        r.n_stars,
        v(r.dx_arcsec, 4),
        v(r.dy_arcsec, 4),
        v(r.drot_mdeg, 3),
        v(r.applied_dx_arcsec, 4),
        v(r.applied_dy_arcsec, 4),
        v(r.applied_drot_mdeg, 3),
        v(r.fwhm_arcsec, 3),
        v(r.transparency, 3),
        v(r.snr, 1),
        v(r.zd_deg, 3),
        v(r.rotator_deg, 3),
        v(r.wind_m_s, 2),
    )
}

/// A CSV telemetry writer that flushes every row.
pub struct CsvTelemetry<W: Write> {
    out: W,
}

impl<W: Write> CsvTelemetry<W> {
    /// Start a file (writes the header).
    pub fn new(mut out: W) -> std::io::Result<Self> {
        writeln!(out, "{}", CSV_COLUMNS.join(","))?;
        out.flush()?;
        Ok(CsvTelemetry { out })
    }

    /// Append (and flush) one row.
    pub fn write(&mut self, r: &TelemetryRow) -> std::io::Result<()> {
        let fields = [
            r.ob_id.to_string(),
            r.exposure.to_string(),
            r.frame.to_string(),
            r.time_utc.clone(),
            r.mode.to_string(),
            r.phase.to_string(),
            num(r.dx_arcsec),
            num(r.dy_arcsec),
            num(r.drot_mdeg),
            num(r.applied_dx_arcsec),
            num(r.applied_dy_arcsec),
            num(r.applied_drot_mdeg),
            r.n_stars.to_string(),
            num(r.fwhm_arcsec),
            num(r.transparency),
            num(r.snr),
            r.status.replace([',', '\n'], ";"),
            num(r.zd_deg),
            num(r.rotator_deg),
            num(r.wind_m_s),
            num(r.true_dx_arcsec),
            num(r.true_dy_arcsec),
            num(r.true_drot_mdeg),
        ];
        writeln!(self.out, "{}", fields.join(","))?;
        self.out.flush()
    }
}

/// The rows as a FITS binary table (EXTNAME AGTELEM), as WEAVE science files carry it.
pub fn fits_table(rows: &[TelemetryRow]) -> Table {
    let f = |g: fn(&TelemetryRow) -> f64| Column::F64(rows.iter().map(g).collect());
    let s = |g: fn(&TelemetryRow) -> String, w: usize| Column::Str(rows.iter().map(g).collect(), w);
    Table {
        name: "AGTELEM".into(),
        columns: vec![
            ("OB_ID".into(), Column::I64(rows.iter().map(|r| r.ob_id as i64).collect())),
            ("EXPOSURE".into(), Column::I32(rows.iter().map(|r| r.exposure as i32).collect())),
            ("FRAME".into(), Column::I32(rows.iter().map(|r| r.frame as i32).collect())),
            ("TIME_UTC".into(), s(|r| r.time_utc.clone(), 24)),
            ("MODE".into(), s(|r| r.mode.to_string(), 4)),
            ("PHASE".into(), s(|r| r.phase.to_string(), 11)),
            ("DX".into(), f(|r| r.dx_arcsec)),
            ("DY".into(), f(|r| r.dy_arcsec)),
            ("DROT".into(), f(|r| r.drot_mdeg)),
            ("APPL_DX".into(), f(|r| r.applied_dx_arcsec)),
            ("APPL_DY".into(), f(|r| r.applied_dy_arcsec)),
            ("APPL_DROT".into(), f(|r| r.applied_drot_mdeg)),
            ("N_STARS".into(), Column::I32(rows.iter().map(|r| r.n_stars as i32).collect())),
            ("FWHM".into(), f(|r| r.fwhm_arcsec)),
            ("TRANSP".into(), f(|r| r.transparency)),
            ("SNR".into(), f(|r| r.snr)),
            ("STATUS".into(), s(|r| r.status.chars().take(16).collect(), 16)),
            ("ZD".into(), f(|r| r.zd_deg)),
            ("ROTANGLE".into(), f(|r| r.rotator_deg)),
            ("WINDSPD".into(), f(|r| r.wind_m_s)),
        ],
        header: Default::default(),
    }
}
