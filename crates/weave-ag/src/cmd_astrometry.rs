//! `weave-ag astrometry`: apparent and observed places for a CSV of stars and conditions.

use std::path::Path;

use ag_astrometry::{
    CatalogueStar, EarthOrientation, EphemerisCache, ObservingConditions, PreparedStar, Site, UtcTime, Weather,
};
use anyhow::{bail, Context, Result};

use crate::output::AtomicFile;

const COLUMNS: [&str; 19] = [
    "case_id",
    "utc_iso",
    "dut1_s",
    "xp_arcsec",
    "yp_arcsec",
    "lon_deg",
    "lat_deg",
    "height_m",
    "temp_c",
    "pressure_hpa",
    "rh",
    "wavelength_um",
    "ra_icrs_deg",
    "dec_icrs_deg",
    "pmra_masyr",
    "pmdec_masyr",
    "parallax_mas",
    "rv_kms",
    "epoch_jyear",
];

/// The output columns, in order.
pub const OUTPUT_COLUMNS: [&str; 8] =
    ["case_id", "ra_app_deg", "dec_app_deg", "az_deg", "zd_deg", "ha_deg", "ra_obs_deg", "dec_obs_deg"];

/// One input row, parsed.
struct Row {
    case_id: String,
    conditions: ObservingConditions,
    star: CatalogueStar,
}

fn parse_row(record: &csv::StringRecord, index: &[usize; 19], line: u64) -> Result<Row> {
    let field = |k: usize| record.get(index[k]).unwrap_or("").trim();
    let num = |k: usize| -> Result<f64> {
        let text = field(k);
        let v: f64 = text
            .parse()
            .map_err(|_| anyhow::anyhow!("line {line}, column {}: {text:?} is not a number", COLUMNS[k]))?;
        if !v.is_finite() {
            bail!("line {line}, column {}: {text:?} is not a finite number", COLUMNS[k]);
        }
        Ok(v)
    };
    let utc = UtcTime::parse_iso(field(1)).map_err(|e| anyhow::anyhow!("line {line}, column utc_iso: {e}"))?;
    let conditions = ObservingConditions {
        utc,
        site: Site::from_degrees(num(5)?, num(6)?, num(7)?),
        eop: EarthOrientation::from_arcsec(num(2)?, num(3)?, num(4)?),
        weather: Weather {
            temperature_c: num(8)?,
            pressure_hpa: num(9)?,
            relative_humidity: num(10)?,
            wavelength_um: num(11)?,
        },
    };
    let star = CatalogueStar {
        ra_deg: num(12)?,
        dec_deg: num(13)?,
        pmra_masyr: num(14)?,
        pmdec_masyr: num(15)?,
        parallax_mas: num(16)?,
        rv_kms: num(17)?,
        ref_epoch_jyear: num(18)?,
    };
    Ok(Row { case_id: field(0).to_string(), conditions, star })
}

/// Run the command.
pub fn run(input: &Path, output: &Path) -> Result<()> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(input)
        .with_context(|| format!("opening {}", input.display()))?;
    let headers = reader.headers().with_context(|| format!("reading the header of {}", input.display()))?.clone();
    let mut index = [0usize; 19];
    for (k, name) in COLUMNS.iter().enumerate() {
        index[k] = headers
            .iter()
            .position(|h| h == *name)
            .with_context(|| format!("{}: the header has no column {name:?}", input.display()))?;
    }
    let mut out = AtomicFile::create(output)?;
    {
        let mut writer = csv::Writer::from_writer(out.writer());
        writer.write_record(OUTPUT_COLUMNS)?;
        let mut cache = EphemerisCache::new();
        for record in reader.records() {
            let record = record.with_context(|| format!("reading {}", input.display()))?;
            let line = record.position().map(|p| p.line()).unwrap_or(0);
            let row = parse_row(&record, &index, line)?;
            let sky = cache.sky_frame(&row.conditions).map_err(|e| anyhow::anyhow!("line {line}: {e}"))?;
            let star = PreparedStar::propagate(&row.star, sky.tt()).map_err(|e| anyhow::anyhow!("line {line}: {e}"))?;
            let apparent = sky.apparent(&star);
            let (ra_app, dec_app) = sky.apparent_ra_dec(&apparent);
            let observed = sky.observed(&apparent);
            let (ha, dec_obs, _ra_cio, ra_obs) = sky.observed_ha_dec_ra(&observed);
            let deg = |r: f64| format!("{:.12}", r.to_degrees());
            writer.write_record([
                row.case_id,
                deg(ra_app),
                deg(dec_app),
                deg(observed.azimuth_rad()),
                deg(observed.zenith_distance_rad()),
                deg(ha),
                deg(ra_obs),
                deg(dec_obs),
            ])?;
        }
        writer.flush().with_context(|| format!("writing {}", output.display()))?;
    }
    out.commit()
}
