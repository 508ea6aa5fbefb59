//! Gaia DR3 CSV files as the archive writes them.

use std::io::{Read, Write};
use std::path::Path;

use ag_astrometry::CatalogueStar;

use crate::{check_cone, separation_deg, CatalogError, CatalogueSource, GaiaStar};

/// The columns, in the archive's order.
pub const GAIA_COLUMNS: [&str; 9] =
    ["source_id", "ra", "dec", "pmra", "pmdec", "parallax", "radial_velocity", "phot_g_mean_mag", "ref_epoch"];

/// A catalogue held in memory, read from a Gaia CSV file.
#[derive(Debug, Clone)]
pub struct GaiaCsv {
    name: String,
    stars: Vec<GaiaStar>,
}

impl GaiaCsv {
    /// Read a file.
    pub fn from_path(path: &Path) -> Result<Self, CatalogError> {
        let name = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|source| CatalogError::Io { path: name.clone(), source })?;
        Self::from_reader(file, &name)
    }

    /// Read from any reader (`origin` names it in errors).
    pub fn from_reader(reader: impl Read, origin: &str) -> Result<Self, CatalogError> {
        Ok(GaiaCsv { name: origin.to_string(), stars: parse(reader, origin)? })
    }

    /// Every star.
    pub fn stars(&self) -> &[GaiaStar] {
        &self.stars
    }
}

impl CatalogueSource for GaiaCsv {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn cone(
        &self,
        ra_deg: f64,
        dec_deg: f64,
        radius_deg: f64,
        g_max: Option<f64>,
    ) -> Result<Vec<GaiaStar>, CatalogError> {
        check_cone(ra_deg, dec_deg, radius_deg, g_max)?;
        Ok(self
            .stars
            .iter()
            .filter(|s| separation_deg(ra_deg, dec_deg, s.star.ra_deg, s.star.dec_deg) <= radius_deg)
            .filter(|s| g_max.is_none_or(|g| s.g_mag <= g))
            .copied()
            .collect())
    }
}

/// Parse Gaia CSV (header by name; other columns ignored; empty optional fields are zero).
pub(crate) fn parse(reader: impl Read, origin: &str) -> Result<Vec<GaiaStar>, CatalogError> {
    let mut rdr = csv::ReaderBuilder::new().trim(csv::Trim::All).comment(Some(b'#')).from_reader(reader);
    let headers = rdr
        .headers()
        .map_err(|e| CatalogError::Parse {
            origin: origin.into(),
            line: 1,
            column: "header".into(),
            reason: e.to_string(),
        })?
        .clone();
    let mut idx = [usize::MAX; 9];
    for (k, col) in GAIA_COLUMNS.iter().enumerate() {
        match headers.iter().position(|h| h.eq_ignore_ascii_case(col)) {
            Some(i) => idx[k] = i,
            // A catalogue without ref_epoch is taken to be Gaia DR3's 2016.0.
            None if *col == "ref_epoch" => {}
            None => return Err(CatalogError::MissingColumn { origin: origin.into(), column: col.to_string() }),
        }
    }
    let mut out = Vec::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|e| CatalogError::Parse {
            origin: origin.into(),
            line: e.position().map(|p| p.line()).unwrap_or(0),
            column: "-".into(),
            reason: e.to_string(),
        })?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        let field = |k: usize| if idx[k] == usize::MAX { "" } else { rec.get(idx[k]).unwrap_or("") };
        let bad = |k: usize, reason: String| CatalogError::Parse {
            origin: origin.into(),
            line,
            column: GAIA_COLUMNS[k].into(),
            reason,
        };
        // Required numbers, optional numbers (empty = default), and the integer id.
        let num = |k: usize, default: Option<f64>| -> Result<f64, CatalogError> {
            let t = field(k);
            if t.is_empty() || t.eq_ignore_ascii_case("null") || t.eq_ignore_ascii_case("nan") {
                return default.ok_or_else(|| bad(k, "empty, but required".into()));
            }
            let v: f64 = t.parse().map_err(|_| bad(k, format!("{t:?} is not a number")))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(bad(k, format!("{t:?} is not finite")))
            }
        };
        let source_id: i64 = field(0).parse().map_err(|_| bad(0, format!("{:?} is not an integer", field(0))))?;
        let star = CatalogueStar {
            ra_deg: num(1, None)?,
            dec_deg: num(2, None)?,
            pmra_masyr: num(3, Some(0.0))?,
            pmdec_masyr: num(4, Some(0.0))?,
            parallax_mas: num(5, Some(0.0))?,
            rv_kms: num(6, Some(0.0))?,
            ref_epoch_jyear: num(8, Some(2016.0))?,
        };
        star.validate().map_err(|e| bad(1, e.to_string()))?;
        let g_mag = num(7, Some(f64::NAN))?;
        out.push(GaiaStar { source_id, star, g_mag });
    }
    Ok(out)
}

/// Write stars as Gaia CSV (the archive's columns; zero proper motion etc. written as is).
pub fn write_gaia_csv(stars: &[GaiaStar], writer: impl Write) -> Result<(), std::io::Error> {
    let mut w = csv::Writer::from_writer(writer);
    w.write_record(GAIA_COLUMNS)?;
    for s in stars {
        let c = &s.star;
        let g = if s.g_mag.is_finite() { format!("{:.4}", s.g_mag) } else { String::new() };
        w.write_record([
            s.source_id.to_string(),
            format!("{:.12}", c.ra_deg),
            format!("{:.12}", c.dec_deg),
            format!("{:.4}", c.pmra_masyr),
            format!("{:.4}", c.pmdec_masyr),
            format!("{:.4}", c.parallax_mas),
            format!("{:.3}", c.rv_kms),
            g,
            format!("{:.1}", c.ref_epoch_jyear),
        ])?;
    }
    w.flush()
}
