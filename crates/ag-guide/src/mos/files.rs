//! The fibre set-up (FIBRES.csv) and fibre calibration (CAL.csv) files.

use ag_astrometry::{CatalogueStar, InstrumentProfile, PixelXY, PlateXY};

use super::{FibreCalibration, FibreTarget};
use crate::error::{bail, Context, Result};

/// The columns of a fibre set-up file (FIBRES.csv, issue 7 contract): each fibre, whether it
/// is deployed, its plate position and rotation, then the guide star's Gaia astrometry.
pub const FIBRE_COLUMNS: [&str; 14] = [
    "fibre_id",
    "deployed",
    "plate_x_mm",
    "plate_y_mm",
    "plate_rot_deg",
    "source_id",
    "ra",
    "dec",
    "pmra",
    "pmdec",
    "parallax",
    "radial_velocity",
    "phot_g_mean_mag",
    "ref_epoch",
];

/// The columns of a fibre calibration file (CAL.csv). A star displaced by (u, v) mm along the
/// fibre's own plate axes (the plate axes turned by plate_rot_deg) appears at
/// `ccd + R(orientation) Flip s (u, v)` px, where `s` = relay magnification / pixel size, `Flip`
/// negates u when the profile's `mos.flip_x` is set, and `R` turns counter-clockwise.
pub const CALIBRATION_COLUMNS: [&str; 5] = ["fibre_id", "ccd_x_px", "ccd_y_px", "orientation_deg", "diameter_px"];

/// Write a fibre set-up: the deployed fibres, then the profile's other fibres as parked.
pub fn write_fibres(profile: &InstrumentProfile, targets: &[FibreTarget], w: impl std::io::Write) -> Result<()> {
    let mut w = csv::Writer::from_writer(w);
    w.write_record(FIBRE_COLUMNS)?;
    for f in &profile.mos.fibres {
        match targets.iter().find(|t| t.fibre_id == f.id) {
            Some(t) => {
                let s = &t.star;
                w.write_record([
                    t.fibre_id.to_string(),
                    "1".into(),
                    format!("{:.6}", t.plate.x_mm),
                    format!("{:.6}", t.plate.y_mm),
                    "0.0".into(),
                    t.source_id.to_string(),
                    format!("{:.12}", s.ra_deg),
                    format!("{:.12}", s.dec_deg),
                    format!("{:.6}", s.pmra_masyr),
                    format!("{:.6}", s.pmdec_masyr),
                    format!("{:.6}", s.parallax_mas),
                    format!("{:.3}", s.rv_kms),
                    format!("{:.5}", t.g_mag),
                    format!("{:.1}", s.ref_epoch_jyear),
                ])?;
            }
            None => {
                let mut rec = vec![f.id.to_string(), "0".into()];
                rec.extend(std::iter::repeat_n(String::new(), FIBRE_COLUMNS.len() - 2));
                w.write_record(rec)?;
            }
        }
    }
    w.flush()?;
    Ok(())
}

/// Write a calibration.
pub fn write_calibration(profile: &InstrumentProfile, cal: &[FibreCalibration], w: impl std::io::Write) -> Result<()> {
    let mut w = csv::Writer::from_writer(w);
    w.write_record(CALIBRATION_COLUMNS)?;
    for c in cal {
        w.write_record([
            c.fibre_id.to_string(),
            format!("{:.4}", c.ccd.x),
            format!("{:.4}", c.ccd.y),
            format!("{:.4}", c.orientation_deg),
            format!("{:.3}", profile.mos.fibre_diameter_px()),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// Rows of a CSV by column name; errors name the file, line and column.
fn rows(path: &std::path::Path, columns: &[&str]) -> Result<Vec<Vec<f64>>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header: Vec<String> = r
        .headers()
        .with_context(|| format!("{}: header", path.display()))?
        .iter()
        .map(|h| h.trim().to_string())
        .collect();
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| header.iter().position(|h| h == c).with_context(|| format!("{}: no column {c:?}", path.display())))
        .collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (n, rec) in r.records().enumerate() {
        let rec = rec.with_context(|| format!("{} line {}", path.display(), n + 2))?;
        let mut row = Vec::with_capacity(idx.len());
        for (&i, c) in idx.iter().zip(columns) {
            let text = rec.get(i).unwrap_or("").trim();
            let v: f64 = if text.is_empty() && matches!(*c, "pmra" | "pmdec" | "parallax" | "radial_velocity") {
                0.0
            } else {
                text.parse().ok().with_context(|| {
                    format!("{} line {}, column {c}: {text:?} is not a number", path.display(), n + 2)
                })?
            };
            if !v.is_finite() {
                bail!("{} line {}, column {c}: {text:?} is not finite", path.display(), n + 2);
            }
            row.push(v);
        }
        out.push(row);
    }
    Ok(out)
}

/// Read a fibre set-up (FIBRES.csv): the deployed fibres (parked ones are skipped).
pub fn read_fibres(path: &std::path::Path) -> Result<Vec<FibreTarget>> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    parse_fibres(std::io::BufReader::new(f), &path.display().to_string())
}

/// [`read_fibres`] from any reader (`origin` names it in errors).
pub fn parse_fibres(reader: impl std::io::Read, origin: &str) -> Result<Vec<FibreTarget>> {
    let mut r = csv::Reader::from_reader(reader);
    let header: Vec<String> = r.headers()?.iter().map(|h| h.trim().to_string()).collect();
    let col = |c: &str| header.iter().position(|h| h == c).with_context(|| format!("{}: no column {c:?}", origin));
    let idx: Vec<usize> = FIBRE_COLUMNS.iter().map(|c| col(c)).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (n, rec) in r.records().enumerate() {
        let line = n + 2;
        let rec = rec.with_context(|| format!("{} line {line}", origin))?;
        let field = |k: usize| rec.get(idx[k]).unwrap_or("").trim().to_string();
        let num = |k: usize, default: Option<f64>| -> Result<f64> {
            let t = field(k);
            if t.is_empty() {
                if let Some(d) = default {
                    return Ok(d);
                }
            }
            let v: f64 = t.parse().ok().with_context(|| {
                format!("{} line {line}, column {}: {t:?} is not a number", origin, FIBRE_COLUMNS[k])
            })?;
            if !v.is_finite() {
                bail!("{} line {line}, column {}: {t:?} is not finite", origin, FIBRE_COLUMNS[k]);
            }
            Ok(v)
        };
        let deployed = num(1, None)?;
        if deployed == 0.0 {
            continue;
        }
        let id_text = field(5);
        let source_id: i64 =
            id_text.parse().ok().with_context(|| format!("{} line {line}, column source_id: {id_text:?}", origin))?;
        let rot = num(4, Some(0.0))?;
        if rot != 0.0 {
            bail!(
                "{} line {line}: plate_rot_deg {rot} is not supported yet (fibre ends are assumed plate-aligned)",
                origin
            );
        }
        let fibre_id = num(0, None)?;
        if fibre_id.fract() != 0.0 || !(0.0..=u32::MAX as f64).contains(&fibre_id) {
            bail!("{origin} line {line}, column fibre_id: {fibre_id} is not a fibre number");
        }
        out.push(FibreTarget {
            fibre_id: fibre_id as u32,
            source_id,
            star: CatalogueStar {
                ra_deg: num(6, None)?,
                dec_deg: num(7, None)?,
                pmra_masyr: num(8, Some(0.0))?,
                pmdec_masyr: num(9, Some(0.0))?,
                parallax_mas: num(10, Some(0.0))?,
                rv_kms: num(11, Some(0.0))?,
                ref_epoch_jyear: num(13, Some(2016.0))?,
            },
            g_mag: num(12, None)?,
            plate: PlateXY { x_mm: num(2, None)?, y_mm: num(3, None)? },
        });
    }
    if out.is_empty() {
        bail!("{}: no deployed fibres", origin);
    }
    Ok(out)
}

/// Read a fibre calibration (CAL.csv).
pub fn read_calibration(path: &std::path::Path) -> Result<Vec<FibreCalibration>> {
    let out: Vec<FibreCalibration> = rows(path, &CALIBRATION_COLUMNS[..4])?
        .iter()
        .map(|v| FibreCalibration { fibre_id: v[0] as u32, ccd: PixelXY { x: v[1], y: v[2] }, orientation_deg: v[3] })
        .collect();
    if out.is_empty() {
        bail!("{}: no fibres", path.display());
    }
    Ok(out)
}
