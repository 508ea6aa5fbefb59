//! `weave-ag diffrefr`: the paper's Appendix A figure, rebuilt from the chain.
//!
//! For field centres at zenith distances 2..60 deg (WHT mean weather: 5.8 C, 770.6 hPa, 36.7 %),
//! the differential refraction of points along the vertical across the field, relative to the
//! centre, as the chain produces it (`ag_astrometry::refraction::across_field`).

use std::path::Path;

use ag_astrometry::refraction::across_field;
use ag_astrometry::{EarthOrientation, ObservingConditions, Site, UtcTime, Weather};
use anyhow::{bail, Context, Result};
use plotters::prelude::*;

use crate::output::AtomicFile;
use crate::plot::{init_fonts, FONT_FAMILY};

/// Zenith distances of the figure's curves (deg).
pub const ZENITH_DISTANCES: [f64; 7] = [2.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0];

/// Run the command.
pub fn run(dir: &Path, wavelength_um: f64, radius_deg: f64) -> Result<()> {
    if !(radius_deg > 0.0 && radius_deg <= 2.0) {
        bail!("--radius must be in (0, 2] deg, got {radius_deg}");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let conditions = ObservingConditions {
        utc: UtcTime::parse_iso("2025-07-07T23:30:00Z")?,
        site: Site::wht(),
        eop: EarthOrientation::default(),
        weather: Weather::wht_mean(wavelength_um),
    };
    let n = 41;
    let offsets: Vec<f64> = (0..n).map(|i| -radius_deg + 2.0 * radius_deg * i as f64 / (n - 1) as f64).collect();
    let mut curves = Vec::new();
    for z in ZENITH_DISTANCES {
        curves.push((z, across_field(&conditions, z, &offsets)?));
    }

    let mut csv_out = AtomicFile::create(&dir.join("diffrefr.csv"))?;
    {
        let mut w = csv::Writer::from_writer(csv_out.writer());
        w.write_record(["zd_deg", "airmass", "offset_deg", "chain_arcsec", "model_arcsec"])?;
        for (z, curve) in &curves {
            for p in curve {
                w.write_record([
                    format!("{z}"),
                    format!("{:.4}", 1.0 / z.to_radians().cos()),
                    format!("{:.4}", p.offset_deg),
                    format!("{:.5}", p.chain_arcsec),
                    format!("{:.5}", p.model_arcsec),
                ])?;
            }
        }
        w.flush()?;
    }
    csv_out.commit()?;

    let png = dir.join("diffrefr.png");
    draw(&png, &curves, wavelength_um, radius_deg)?;
    for (z, curve) in &curves {
        let lower = curve.last().map(|p| p.chain_arcsec).unwrap_or(f64::NAN);
        let upper = curve.first().map(|p| p.chain_arcsec).unwrap_or(f64::NAN);
        println!("z = {z:>4.1} deg: dR(lower edge, +{radius_deg} deg) = {lower:+.3} arcsec, dR(upper edge) = {upper:+.3} arcsec");
    }
    println!("wrote {} and {}", dir.join("diffrefr.csv").display(), png.display());
    Ok(())
}

type Curve = (f64, Vec<ag_astrometry::refraction::DifferentialRefraction>);

fn draw(path: &Path, curves: &[Curve], wavelength_um: f64, radius_deg: f64) -> Result<()> {
    let tmp = crate::output::TempPath::for_png(path)?;
    draw_into(&tmp, curves, wavelength_um, radius_deg)?;
    tmp.persist()
}

fn draw_into(path: &Path, curves: &[Curve], wavelength_um: f64, radius_deg: f64) -> Result<()> {
    init_fonts();
    let ymax = curves.iter().flat_map(|(_, c)| c.iter().map(|p| p.chain_arcsec.abs())).fold(0.0f64, f64::max) * 1.1;
    let root = BitMapBackend::new(path, (900, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("Differential refraction across the field (WHT mean weather, {wavelength_um} um)"),
            (FONT_FAMILY, 20),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(-radius_deg..radius_deg, -ymax..ymax)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("offset from field centre along the vertical, dz (deg; + towards horizon)")
        .y_desc("dR relative to centre (arcsec)")
        .label_style((FONT_FAMILY, 14))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (i, (z, curve)) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(curve.iter().map(|p| (p.offset_deg, p.chain_arcsec)), color.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(format!("z = {z:.0} deg (AM {:.2})", 1.0 / z.to_radians().cos()))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font((FONT_FAMILY, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}
